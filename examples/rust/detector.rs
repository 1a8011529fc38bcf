//! A Rust detector that publishes its logits to `gmmdet serve` over iceoryx2.
//!
//! `cargo run --example detector -- SERVICE DIM FRAMES` publishes FRAMES frames of
//! three detections at 30 Hz, each detection's DIM logits favouring one class, once a scorer
//! serves SERVICE. A real detector fills the same arrays from its network's output.

use std::time::Duration;

use gmmdet_core::kernel::MAX_DIM;
use gmmdet_core::model::Head;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Frame, Qos};

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("detector: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [service, dim, frames] = args.as_slice() else {
        return Err("usage: detector SERVICE DIM FRAMES".into());
    };
    let dim: usize = dim.parse().map_err(|e| format!("DIM {dim:?}: {e}"))?;
    let frames: u64 = frames
        .parse()
        .map_err(|e| format!("FRAMES {frames:?}: {e}"))?;
    if !(2..=MAX_DIM).contains(&dim) {
        return Err(format!("DIM {dim}: a softmax head has 2 to {MAX_DIM} logits").into());
    }

    let detector = DetectorPublisher::new(service, 1, Head::Softmax, dim as u32, Qos::default())?;
    if !detector.wait_for_scorer(Duration::from_secs(5)) {
        return Err(format!("no scorer serves {service:?} (start `gmmdet serve` first)").into());
    }

    // Three detections; detection i is confident in class i (its logit +5, the others -5).
    let n = 3;
    let boxes = [
        [10.0, 10.0, 50.0, 80.0],
        [60.0, 20.0, 90.0, 70.0],
        [5.0, 5.0, 20.0, 20.0],
    ];
    let scores = [0.9, 0.8, 0.7];
    let labels: Vec<u32> = (0..n as u32).map(|i| i % (dim as u32 - 1)).collect();
    let mut logits = vec![-5.0f32; n * dim];
    for (i, &c) in labels.iter().enumerate() {
        logits[i * dim + c as usize] = 5.0;
    }

    for frame_id in 0..frames {
        let frame = Frame {
            frame_id,
            capture_ns: monotonic_ns(),
            boxes: &boxes,
            scores: &scores,
            labels: &labels,
            logits: &logits,
        };
        detector.publish(&frame)?;
        std::thread::sleep(Duration::from_millis(33));
    }
    println!("published {frames} frames to {service:?}");
    Ok(())
}

//! `gmmdet synthetic-detector`: a detector process publishing synthetic frames.

use std::time::{Duration, Instant};

use gmmdet::ipc::schema::HEAD_SOFTMAX;
use gmmdet::ipc::{monotonic_ns, DetectorPublisher, Frame};
use gmmdet::synthetic::{FrameArrays, World};

use super::say;
use super::serve::QosArgs;
use super::value::{count, finite_in};
use gmmdet::ipc::schema::MAX_DETECTIONS;

#[derive(clap::Args)]
pub struct Args {
    /// Service name (NAME/logits).
    #[arg(long, default_value = "gmmdet")]
    pub service: String,
    /// Known classes of the synthetic world (logit dimension = classes + 1, softmax head), 2 to 1000.
    #[arg(long, default_value_t = 15, value_parser = count(2, 1000))]
    pub classes: usize,
    /// Detections per frame (1 to 65536).
    #[arg(long, default_value_t = 20, value_parser = count(1, MAX_DETECTIONS as u64))]
    pub detections: usize,
    /// Frames to publish (0: until Ctrl-C).
    #[arg(long, default_value_t = 0)]
    pub frames: u64,
    /// First frame id (a restarted detector may continue its ids, so no frame goes uncounted).
    #[arg(long, default_value_t = 0)]
    pub first_frame: u64,
    /// Frames per second, 0.01 to 1000000.
    #[arg(long, default_value_t = 100.0, value_parser = finite_in(0.01, 1e6))]
    pub rate: f64,
    /// Detector id written into every batch.
    #[arg(long, default_value_t = 1)]
    pub detector_id: u64,
    /// Seed of the synthetic world.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub qos: QosArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    gmmdet::ipc::quiet_iceoryx_logs();
    let mut world = World::new(a.classes, a.seed);
    let d = world.dim();
    let det = DetectorPublisher::new(
        &a.service,
        a.detector_id,
        HEAD_SOFTMAX,
        d as u32,
        a.qos.qos(),
    )?;
    let period = Duration::from_secs_f64(1.0 / a.rate);
    let mut next = Instant::now();
    let mut frame_id = a.first_frame;
    let mut published = 0u64;
    say(&format!(
        "ready: publishing on {}/logits, D = {d}",
        a.service
    ));
    while a.frames == 0 || published < a.frames {
        let f = FrameArrays::new(&world.frame(a.detections));
        det.publish(&Frame {
            frame_id,
            capture_ns: monotonic_ns(),
            boxes: &f.boxes,
            scores: &f.scores,
            labels: &f.labels,
            logits: &f.logits,
        })?;
        frame_id = frame_id.wrapping_add(1);
        published += 1;
        next += period;
        if !det.wait(next.saturating_duration_since(Instant::now())) {
            break;
        }
    }
    say(&format!("published {published} frames"));
    Ok(())
}

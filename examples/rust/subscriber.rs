//! A Rust consumer of `gmmdet serve`'s verdicts (a planner, a logger, a monitor).
//!
//! `cargo run --example subscriber -- SERVICE FRAMES` prints each detection's
//! verdict for FRAMES verdict batches, then what was lost on the way; it exits 1 when fewer
//! arrive within 10 s of the last one. Any number of subscribers may read one service.

use std::time::Duration;

use gmmdet_ipc::{Qos, VerdictSubscriber};

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("subscriber: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [service, frames] = args.as_slice() else {
        return Err("usage: subscriber SERVICE FRAMES".into());
    };
    let frames: u64 = frames
        .parse()
        .map_err(|e| format!("FRAMES {frames:?}: {e}"))?;

    let mut subscriber = VerdictSubscriber::new(service, Qos::default())?;
    let mut received = 0;
    while received < frames {
        let Some(batch) = subscriber.wait(Duration::from_secs(10))? else {
            return Err(format!("{received} of {frames} verdict batches within 10 s").into());
        };
        let h = batch.header();
        for (i, v) in batch.verdicts().iter().enumerate() {
            let verdict = if v.accept() { "accept" } else { "reject" };
            println!(
                "detector {} frame {} detection {i}: {verdict} (class {}, log-likelihood {:.2})",
                h.detector_id, h.frame_id, v.best_class, v.max_log_likelihood
            );
        }
        received += 1;
    }
    println!(
        "{received} verdict batches; lost {} batches, {} scorer restarts",
        subscriber.lost_batches(),
        subscriber.scorer_restarts()
    );
    Ok(())
}

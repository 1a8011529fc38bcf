//! One frame through a scorer: what the tests publish when any frame will do.

use std::time::{Duration, Instant};

use gmmdet_core::Frame;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, VerdictSubscriber};

/// Publishes frame `frame_id` of one detection, a confident class 0 (D = 7, the tests' models).
pub fn publish_one(det: &DetectorPublisher, frame_id: u64) {
    let logits = [5.0f32, -5.0, -5.0, -5.0, -5.0, -5.0, -5.0];
    det.publish(&Frame {
        frame_id,
        capture_ns: monotonic_ns(),
        boxes: &[[0.0, 0.0, 1.0, 1.0]],
        scores: &[0.9],
        labels: &[0],
        logits: &logits,
    })
    .expect("publishing a frame");
}

/// Publishes one frame ([`publish_one`]) and waits up to 10 s for its verdict batch.
pub fn round_trip(det: &DetectorPublisher, sub: &mut VerdictSubscriber, frame_id: u64) -> bool {
    publish_one(det, frame_id);
    let end = Instant::now() + Duration::from_secs(10);
    while Instant::now() < end {
        let batch = sub
            .wait(Duration::from_millis(50))
            .expect("waiting for verdicts");
        if batch.is_some_and(|b| b.header().frame_id == frame_id) {
            return true;
        }
    }
    false
}

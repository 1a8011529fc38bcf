//! The benches' traffic: a pool of synthetic frames, and histograms of their latencies.

use gmmdet_core::Frame;
use gmmdet_ipc::monotonic_ns;
use gmmdet_toolkit::synthetic::World;
use hdrhistogram::Histogram;

/// 64 frames of synthetic detections (one world, seed 5), sent round-robin: a pool larger than
/// the transport's so no frame is sent twice in a row.
pub struct Frames {
    /// Logits per detection.
    pub d: usize,
    /// Per frame, its logits, row-major `[detections, d]`.
    pub pool: Vec<Vec<f32>>,
    pub boxes: Vec<[f32; 4]>,
    pub scores: Vec<f32>,
    pub labels: Vec<u32>,
}

impl Frames {
    pub fn new(classes: usize, detections: usize) -> Self {
        let mut w = World::new(classes, 5);
        Self {
            d: classes + 1,
            pool: (0..64)
                .map(|_| {
                    w.frame(detections)
                        .iter()
                        .flat_map(|d| d.logits.clone())
                        .collect()
                })
                .collect(),
            boxes: vec![[0.0, 0.0, 10.0, 10.0]; detections],
            scores: vec![0.9; detections],
            labels: vec![0; detections],
        }
    }

    /// Frame `i` of the stream, captured now.
    pub fn frame(&self, i: u64) -> Frame<'_> {
        Frame {
            frame_id: i,
            capture_ns: monotonic_ns(),
            boxes: &self.boxes,
            scores: &self.scores,
            labels: &self.labels,
            logits: &self.pool[i as usize % self.pool.len()],
        }
    }
}

/// Nanoseconds from 1 ns to 60 s, three significant digits.
pub fn hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds")
}

/// The quantile `q` of a histogram of nanoseconds, in microseconds.
pub fn us(h: &Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1000.0
}

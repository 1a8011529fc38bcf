//! The scorer's input record: one frame's detections, as a detector hands them over.

/// One frame's detections, borrowed from the detector's own buffers.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    pub frame_id: u64,
    /// CLOCK_MONOTONIC ns of capture (the clock of every timestamp on the wire).
    pub capture_ns: u64,
    /// One `[x1, y1, x2, y2]` per detection.
    pub boxes: &'a [[f32; 4]],
    pub scores: &'a [f32],
    pub labels: &'a [u32],
    /// Row-major `[n, logit_dim]`.
    pub logits: &'a [f32],
}

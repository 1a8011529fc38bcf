//! The message contract, as `docs/schema.md` specifies it; `bindings/c/include/gmmdet_ipc.h`
//! and `python/gmmdet/schema.py` are its other bindings (tests/service/ipc_schema.rs keeps the
//! three identical). iceoryx2 checks only type names, sizes and alignments, so every header
//! carries [`SCHEMA_VERSION`].
//!
//! Both payloads are slices of 4-byte [`Word`]s holding a block of fixed records followed by a
//! row-major f32 matrix, so the logits reach the scorer (and numpy) as one contiguous array:
//!
//! - logit batch: `n` x [`DetectionMeta`] (6 words each), then `n x logit_dim` logits;
//! - verdict batch: `n` x [`Verdict`] (4 words each), then `n x num_classes` log-likelihoods
//!   (present only when the scorer runs with `--per-class`).

use iceoryx2::prelude::ZeroCopySend;

use gmmdet_core::model::Head;

pub use gmmdet_core::verdict::{Verdict, ACCEPT, CLASS_DISAGREES, DIM_MISMATCH, INVALID_INPUT};

/// Bumped on any change of layout or meaning; a reader refuses other versions.
pub const SCHEMA_VERSION: u32 = 1;

/// `LogitBatchHeader::head`: softmax head (D = N + 1, background last).
pub const HEAD_SOFTMAX: u32 = 0;
/// `LogitBatchHeader::head`: sigmoid head (D = N).
pub const HEAD_SIGMOID: u32 = 1;

/// The wire code of a head ([`HEAD_SOFTMAX`] or [`HEAD_SIGMOID`]) in `LogitBatchHeader::head`.
pub fn head_code(head: Head) -> u32 {
    match head {
        Head::Softmax => HEAD_SOFTMAX,
        Head::Sigmoid => HEAD_SIGMOID,
    }
}

/// The head of a wire code, `None` for a code that names none.
pub fn head_of_code(code: u32) -> Option<Head> {
    match code {
        HEAD_SOFTMAX => Some(Head::Softmax),
        HEAD_SIGMOID => Some(Head::Sigmoid),
        _ => None,
    }
}

/// Batch flag: logit dimension differs from the model's; every record has [`DIM_MISMATCH`].
pub const BATCH_DIM_MISMATCH: u32 = 1 << 0;
/// Batch flag: head differs from the model's; every record has [`DIM_MISMATCH`].
pub const BATCH_HEAD_MISMATCH: u32 = 1 << 1;
/// Batch flag: the header claims more than the payload holds; no records (nothing read past).
pub const BATCH_MALFORMED: u32 = 1 << 2;
/// Batch flag: unknown schema version; no records.
pub const BATCH_VERSION_MISMATCH: u32 = 1 << 3;
/// Batch flag: the model has no threshold, so [`ACCEPT`] only says "valid".
pub const BATCH_NO_THRESHOLD: u32 = 1 << 4;

/// Largest detection count a batch may claim; more is [`BATCH_MALFORMED`].
pub const MAX_DETECTIONS: u32 = 1 << 16;

/// Words per [`DetectionMeta`] and per [`Verdict`].
pub const META_WORDS: usize = 6;
pub const VERDICT_WORDS: usize = 4;

/// The element type of both slices: 4 bytes, read as f32 or u32 by position.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[type_name("gmmdet::Word")]
pub struct Word {
    pub bits: u32,
}

/// User header of a logit batch (detector -> scorer). Times are CLOCK_MONOTONIC nanoseconds.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("gmmdet::LogitBatchHeader")]
pub struct LogitBatchHeader {
    pub schema_version: u32,
    /// [`HEAD_SOFTMAX`] or [`HEAD_SIGMOID`].
    pub head: u32,
    pub detector_id: u64,
    pub frame_id: u64,
    /// When the frame was captured.
    pub capture_ns: u64,
    /// When the detector published the batch.
    pub publish_ns: u64,
    pub num_detections: u32,
    pub logit_dim: u32,
}

/// One detection's box (pixels, x1 y1 x2 y2), confidence and predicted class.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct DetectionMeta {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
    pub score: f32,
    pub label: u32,
}

/// User header of a verdict batch (scorer -> subscribers).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("gmmdet::VerdictBatchHeader")]
pub struct VerdictBatchHeader {
    pub schema_version: u32,
    /// `BATCH_*` flags.
    pub batch_flags: u32,
    /// Echoed from the logit batch.
    pub detector_id: u64,
    pub frame_id: u64,
    /// Identifies the model file (FNV-1a of its bytes).
    pub model_id: u64,
    /// Identifies the scorer process; a new value means the scorer restarted.
    pub scorer_id: u64,
    /// 0, 1, 2, ... per scorer_id, one per verdict batch: a gap is a lost batch.
    pub sequence: u64,
    /// Echoed from the logit batch.
    pub capture_ns: u64,
    pub detector_publish_ns: u64,
    /// When the scorer received the logit batch and published this one.
    pub receive_ns: u64,
    pub publish_ns: u64,
    pub num_detections: u32,
    pub num_rejected: u32,
    pub num_invalid: u32,
    /// Length of each per-class vector after the records; 0 when absent.
    pub num_classes: u32,
}

/// Words a logit batch of `n` detections with dimension `d` occupies, if it fits in usize.
pub fn logit_batch_words(n: u32, d: u32) -> Option<usize> {
    (n as usize).checked_mul(META_WORDS.checked_add(d as usize)?)
}

/// Words a verdict batch occupies.
pub fn verdict_batch_words(n: usize, num_classes: usize) -> usize {
    n * (VERDICT_WORDS + num_classes)
}

/// FNV-1a, 64 bit: the model id in every verdict header (defined with the model file).
pub use gmmdet_core::model::fnv1a;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_are_what_the_spec_says() {
        assert_eq!(std::mem::size_of::<Word>(), 4);
        assert_eq!(std::mem::size_of::<LogitBatchHeader>(), 48);
        assert_eq!(std::mem::size_of::<DetectionMeta>(), 4 * META_WORDS);
        assert_eq!(std::mem::size_of::<Verdict>(), 4 * VERDICT_WORDS);
        assert_eq!(std::mem::size_of::<VerdictBatchHeader>(), 96);
        assert!(
            logit_batch_words(u32::MAX, u32::MAX).is_none(),
            "overflow is caught"
        );
        assert_eq!(fnv1a(b""), 0xcbf29ce484222325);
        assert_eq!(fnv1a(b"a"), 0xaf63dc4c8601ec8c);
    }
}

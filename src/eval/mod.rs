//! Evaluation: how well an uncertainty score separates detections to keep from errors.

pub mod ap;
pub mod associate;
pub mod measures;
pub mod plots;
pub mod report;
pub mod roc;

pub use roc::{auroc, roc_curve, threshold_for_tpr, Roc, RocError};

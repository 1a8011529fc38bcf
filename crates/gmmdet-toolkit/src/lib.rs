//! gmmdet's offline side: everything between a detector's outputs on disk and a calibrated
//! model file, and the evaluation after.
//!
//! [`data`] reads detection sets (the authors' JSON, `.npz`), [`dataset`] the ground truth
//! (COCO, Pascal VOC) and the open-set splits, [`eval`] associates detections with ground truth
//! and measures (AUROC, AP, open-set errors), [`fit`] fits and selects the class GMMs, and
//! [`synthetic`] is a seeded detector for demos, tests and benchmarks.

pub mod data;
pub mod dataset;
pub mod eval;
pub mod fit;
pub mod synthetic;

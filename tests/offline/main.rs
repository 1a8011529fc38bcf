//! The offline side, end to end through the `gmmdet` binary and the toolkit: datasets,
//! association, fitting against scikit-learn, calibration, evaluation, outputs, the demo, and
//! the fuzz targets' kept inputs.

#[path = "../common/mod.rs"]
mod common;

mod ap;
mod associate;
mod bench_peak;
mod chain;
mod cli;
mod demo;
mod eval;
mod fuzz_regressions;
mod outputs;
mod sklearn_parity;
mod voc;

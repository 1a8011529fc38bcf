//! Times the scorer on a model file and a logits file, for `bench/python_side_by_side.py`.
//!
//! `cargo bench --bench score_file -- MODEL LOGITS(.npz|.json) BATCH SECONDS` prints one JSON
//! object: per-frame median, p99, p99.9 (us) of `Scorer::score` on consecutive BATCH-row frames.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_toolkit::data::Detections;
use hdrhistogram::Histogram;

#[derive(Debug, clap::Parser)]
#[command(about = "Times Scorer::score on consecutive BATCH-row frames of a logits file")]
struct Args {
    /// The model file.
    model: PathBuf,
    /// The logits (.npz or .json).
    logits: PathBuf,
    /// Rows per frame.
    #[arg(value_parser = clap::value_parser!(u64).range(1..))]
    batch: u64,
    /// How long to time, at least 20 frames.
    seconds: f64,
    /// Added by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

/// The error, and exit 2.
fn fail(what: &str, e: impl std::fmt::Display) -> ! {
    eprintln!("score_file: {what}: {e}");
    std::process::exit(2)
}

fn main() {
    let a = <Args as clap::Parser>::parse();
    let model = Model::load(&a.model).unwrap_or_else(|e| fail("the model", e));
    let data = Detections::load(&a.logits).unwrap_or_else(|e| fail("the logits", e));
    let batch = a.batch as usize;
    if !(a.seconds.is_finite() && a.seconds >= 0.0) {
        fail("SECONDS", format!("{} is not a duration", a.seconds));
    }
    let budget = Duration::from_secs_f64(a.seconds);
    let x: Vec<f32> = data.logits.iter().map(|&v| v as f32).collect();
    let d = model.dim();
    let frames = data.len() / batch;
    if frames == 0 || data.dim != d {
        fail(
            "the logits",
            format!(
                "{} rows of D = {}: not one frame of {batch} rows of the model's D = {d}",
                data.len(),
                data.dim
            ),
        );
    }
    let mut scorer = Scorer::new(&model).unwrap_or_else(|e| fail("the kernel", e));
    let mut out = vec![Verdict::default(); batch];
    let mut h = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).expect("bounds");
    let start = Instant::now();
    let mut i = 0;
    while i < 20 || start.elapsed() < budget {
        let f = &x[(i % frames) * batch * d..((i % frames) + 1) * batch * d];
        let t = Instant::now();
        scorer.score(f, &mut out, None).expect("shape");
        h.saturating_record(t.elapsed().as_nanos().max(1) as u64);
        i += 1;
    }
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1000.0;
    println!(
        "{}",
        serde_json::json!({"kernel": scorer.isa().name(), "batch": batch, "median_us": us(0.5), "p99_us": us(0.99), "p999_us": us(0.999), "frames": i,
                           "max_log_likelihood_first": out[0].max_log_likelihood})
    );
}

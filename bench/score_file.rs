//! Times the scorer on a model file and a logits file, for `bench/python_side_by_side.py`.
//!
//! `cargo bench --bench score_file -- MODEL LOGITS(.npz|.json) BATCH SECONDS` prints one JSON
//! object: per-frame median, p99, p99.9 (us) of `Scorer::score` on consecutive BATCH-row frames.

use std::path::Path;
use std::time::{Duration, Instant};

use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_toolkit::data::Detections;
use hdrhistogram::Histogram;

fn main() {
    let a: Vec<String> = std::env::args()
        .skip(1)
        .filter(|s| s != "--bench")
        .collect();
    let [model, logits, batch, seconds] = &a[..] else {
        eprintln!("usage: score_file MODEL LOGITS BATCH SECONDS");
        std::process::exit(2);
    };
    let model = Model::load(Path::new(model)).expect("model");
    let data = Detections::load(Path::new(logits)).expect("logits");
    let batch: usize = batch.parse().expect("batch");
    let budget = Duration::from_secs_f64(seconds.parse().expect("seconds"));
    let x: Vec<f32> = data.logits.iter().map(|&v| v as f32).collect();
    let d = model.dim();
    let frames = data.len() / batch;
    assert!(
        frames > 0 && data.dim == d,
        "need at least one frame of the model's dimension"
    );
    let mut scorer = Scorer::new(&model).expect("kernel");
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

//! `gmmdet score`

use std::path::PathBuf;

use anyhow::Context;
use gmmdet_core::output::OutputFile;
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_toolkit::data::Detections;
use serde::Serialize;

#[derive(clap::Args)]
pub struct Args {
    /// Model file written by `gmmdet fit` (or the Python exporter).
    #[arg(long)]
    model: PathBuf,
    /// Detections to score (.json or .npz with a "logits" key); rows with NaN/Inf are reported invalid.
    #[arg(long)]
    input: PathBuf,
    /// Where to write the scores (JSON, one list per key, in input order); replaced atomically.
    #[arg(long)]
    out: PathBuf,
    /// Also write every class's log-likelihood (`per_class`, null for classes without a GMM).
    #[arg(long)]
    per_class: bool,
}

#[derive(Serialize)]
struct Output {
    max_log_likelihood: Vec<Option<f64>>,
    best_class: Vec<Option<u32>>,
    valid: Vec<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    accept: Option<Vec<bool>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    per_class: Option<Vec<Vec<Option<f64>>>>,
}

fn finite(v: f32) -> Option<f64> {
    v.is_finite().then_some(v as f64)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    // Check the output first: a bad path fails before any work.
    let file = OutputFile::check(&a.out, &[&a.model, &a.input]).context("--out")?;
    let model = Model::load(&a.model)?;
    let mut scorer = Scorer::new(&model)?;
    let input = Detections::load(&a.input).context("reading the detections to score")?;
    anyhow::ensure!(
        input.dim == model.dim(),
        "{}: logit dimension {} does not match the model's {}",
        input.file.display(),
        input.dim,
        model.dim()
    );
    let n = input.len();
    let logits: Vec<f32> = input.logits.iter().map(|&v| v as f32).collect();
    let mut verdicts = vec![Verdict::default(); n];
    let classes = model.num_classes();
    let mut pc = a.per_class.then(|| vec![0f32; n * classes]);
    scorer.score(&logits, &mut verdicts, pc.as_deref_mut())?;
    let invalid = verdicts.iter().filter(|v| !v.valid()).count();
    if invalid > 0 {
        tracing::warn!(invalid, "rows with non-finite logits are reported invalid");
    }
    let out = Output {
        max_log_likelihood: verdicts
            .iter()
            .map(|v| finite(v.max_log_likelihood))
            .collect(),
        best_class: verdicts
            .iter()
            .map(|v| v.valid().then_some(v.best_class))
            .collect(),
        valid: verdicts.iter().map(|v| v.valid()).collect(),
        accept: scorer
            .has_threshold()
            .then(|| verdicts.iter().map(|v| v.accept()).collect()),
        per_class: pc.map(|pc| {
            pc.chunks_exact(classes)
                .zip(&verdicts)
                .map(|(row, v)| {
                    row.iter()
                        .map(|&x| if v.valid() { finite(x) } else { None })
                        .collect()
                })
                .collect()
        }),
    };
    file.write_with(|w| Ok(serde_json::to_writer(w, &out)?))?;
    let accepted = verdicts.iter().filter(|v| v.accept()).count();
    match scorer.has_threshold() {
        true => out!("scored {n} detections ({invalid} invalid): {accepted} accepted, {} rejected", n - accepted),
        false => out!("scored {n} detections ({invalid} invalid); the model has no threshold, so no accept/reject"),
    }
    Ok(())
}

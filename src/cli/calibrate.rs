//! `gmmdet calibrate`

use std::path::PathBuf;

use anyhow::{bail, Context};
use gmmdet_core::output::OutputFile;
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_toolkit::data::{scores_of, DetectionType, Detections};
use gmmdet_toolkit::eval::{roc_curve, threshold_for_tpr};

use super::value::unit_interval;

#[derive(clap::Args)]
pub struct Args {
    /// Model file; the threshold is written into it (or into --out): read whole, then replaced
    /// atomically.
    #[arg(long)]
    model: PathBuf,
    /// Associated validation detections (logits, type).
    #[arg(long)]
    val: PathBuf,
    /// Highest fraction of open-set errors (or their proxy) that may be accepted; in [0, 1].
    #[arg(
        long,
        conflicts_with = "target_tpr",
        required_unless_present = "target_tpr",
        allow_negative_numbers = true,
        value_parser = unit_interval
    )]
    target_osr: Option<f64>,
    /// Lowest fraction of correct detections that must be accepted; in [0, 1].
    #[arg(long, allow_negative_numbers = true, value_parser = unit_interval)]
    target_tpr: Option<f64>,
    /// Write the calibrated model here instead of over --model (never over --val).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    // Over --model is the documented default: it is read whole before the replacement.
    let out = match &a.out {
        Some(p) => OutputFile::check(p, &[&a.val]).context("--out")?,
        None => OutputFile::check(&a.model, &[&a.val]).context("--model, written in place")?,
    };
    let mut model = Model::load(&a.model)?;
    let val = Detections::load(&a.val).context("reading the validation set")?;
    anyhow::ensure!(
        val.dim == model.dim(),
        "{}: logit dimension {} does not match the model's {}",
        val.file.display(),
        val.dim,
        model.dim()
    );
    val.require_finite_logits()?;
    let types = val.require_types()?;
    // The same f32 scorer as `serve`, so the threshold means exactly what the service applies.
    let mut scorer = Scorer::new(&model)?;
    let x: Vec<f32> = val.logits.iter().map(|&v| v as f32).collect();
    let mut v = vec![Verdict::default(); val.len()];
    scorer.score(&x, &mut v, None)?;
    let lls: Vec<f64> = v.iter().map(|v| v.max_log_likelihood as f64).collect();
    require_finite_log_likelihoods(&lls, types, &val)?;
    let pick = |t| scores_of(&lls, types, t);
    let pos = pick(DetectionType::Correct);
    let (neg, what) = match pick(DetectionType::OpenSet) {
        n if !n.is_empty() => (n, "open-set errors (type 2)"),
        _ => (
            pick(DetectionType::Misclassified),
            "misclassified detections (type 1) as the proxy for open-set errors",
        ),
    };
    if pos.is_empty() || neg.is_empty() {
        bail!("{}: calibration needs correct (type 0) detections and open-set (type 2) or misclassified (type 1) ones", val.file.display());
    }
    let accepted =
        |t: f64, s: &[f64]| s.iter().filter(|&&x| x >= t).count() as f64 / s.len() as f64;
    let threshold = match (a.target_osr, a.target_tpr) {
        (Some(osr), _) => {
            // The most permissive ROC point whose open-set rate stays within the target.
            let roc = roc_curve(&pos, &neg)?;
            let i = (0..roc.fpr.len())
                .filter(|&i| roc.fpr[i] <= osr)
                .max_by(|&a, &b| roc.tpr[a].total_cmp(&roc.tpr[b]).then(b.cmp(&a)))
                .expect("(0, 0) qualifies");
            // The first point is +inf (accept nothing); use just above the top score then.
            if roc.thresholds[i].is_finite() {
                roc.thresholds[i]
            } else {
                pos.iter()
                    .chain(&neg)
                    .copied()
                    .fold(f64::NEG_INFINITY, f64::max)
                    + 1.0
            }
        }
        (None, Some(tpr)) => {
            // The target is in [0, 1] and there are positives: only a non-finite score is left.
            threshold_for_tpr(&pos, tpr).context("--target-tpr: no finite threshold")?
        }
        (None, None) => unreachable!("clap requires one"),
    };
    model
        .set_threshold(Some(threshold))
        .map_err(anyhow::Error::msg)?;
    model.save_to(&out)?;
    out!(
        "calibrated on {} correct detections against {} {what}",
        pos.len(),
        neg.len()
    );
    out!(
        "threshold {threshold:.4}: expected TPR {:.4}, open-set error rate {:.4}; written to {}",
        accepted(threshold, &pos),
        accepted(threshold, &neg),
        out.path().display()
    );
    Ok(())
}

/// Refuses a calibration row whose best log-likelihood is not finite (finite logits so large,
/// 1e30 say, that the f32 scorer overflows), naming the file and the row, as every input
/// error does: a threshold cannot be placed among such scores.
fn require_finite_log_likelihoods(
    lls: &[f64],
    types: &[DetectionType],
    val: &Detections,
) -> anyhow::Result<()> {
    let used = [
        DetectionType::Correct,
        DetectionType::Misclassified,
        DetectionType::OpenSet,
    ];
    match lls
        .iter()
        .zip(types)
        .position(|(ll, t)| !ll.is_finite() && used.contains(t))
    {
        Some(row) => bail!(
            "{}: row {row} (type {}): its log-likelihood under the model is {} (logits too large \
             for the f32 scorer); such a detection cannot be calibrated on",
            val.file.display(),
            types[row] as u8,
            lls[row]
        ),
        None => Ok(()),
    }
}

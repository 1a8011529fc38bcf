//! Open-set evaluation of a measure: ROC of correct (type 0, positives) against open-set errors
//! (type 2, negatives), AUROC, TPR at fixed open-set error rates, minimum uncertainty error.
//!
//! TPR at an OSR target: the authors take the ROC point whose FPR is nearest the target (`nearest`,
//! ties to the earlier point); `interpolated` is the TPR linearly interpolated at exactly the
//! target FPR between the two ROC points around it.

use std::collections::BTreeMap;

use serde::Serialize;

use super::roc::{roc_curve, Roc, RocError};

/// Open-set error rates reported by default (the paper's).
pub const OSR_TARGETS: [f64; 3] = [0.05, 0.10, 0.20];

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Counts {
    /// Correct detections accepted at that point.
    pub correct: u64,
    /// Open-set errors accepted at that point.
    pub open_set: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MeasureReport {
    pub auroc: f64,
    /// Keyed "0.05", "0.1", "0.2" (stable).
    pub tpr_at_osr: BTreeMap<String, f64>,
    pub tpr_at_osr_interpolated: BTreeMap<String, f64>,
    pub counts_at_osr: BTreeMap<String, Counts>,
    /// min over thresholds of (1 - TPR + FPR) / 2.
    pub min_uncertainty_error: f64,
    pub positives: usize,
    pub negatives: usize,
    pub roc: Roc,
}

/// The authors' rule: index of the ROC point with FPR nearest `target`.
pub fn nearest_point(roc: &Roc, target: f64) -> usize {
    let mut best = 0;
    for (i, f) in roc.fpr.iter().enumerate() {
        if (f - target).abs() < (roc.fpr[best] - target).abs() {
            best = i;
        }
    }
    best
}

/// TPR interpolated at FPR = `target`.
pub fn interpolated_tpr(roc: &Roc, target: f64) -> f64 {
    let i = roc.fpr.partition_point(|&f| f < target);
    if i == 0 {
        return roc.tpr[0];
    }
    if i >= roc.fpr.len() {
        return *roc.tpr.last().expect("non-empty");
    }
    let (f0, f1, t0, t1) = (roc.fpr[i - 1], roc.fpr[i], roc.tpr[i - 1], roc.tpr[i]);
    if f1 == f0 {
        t1
    } else {
        t0 + (t1 - t0) * (target - f0) / (f1 - f0)
    }
}

pub fn report(
    positives: &[f64],
    negatives: &[f64],
    targets: &[f64],
) -> Result<MeasureReport, RocError> {
    let roc = roc_curve(positives, negatives)?;
    let auroc = roc.area();
    let (np, nn) = (positives.len(), negatives.len());
    let mut tpr_at_osr = BTreeMap::new();
    let mut tpr_interp = BTreeMap::new();
    let mut counts = BTreeMap::new();
    for &t in targets {
        let i = nearest_point(&roc, t);
        let key = format!("{t}");
        tpr_at_osr.insert(key.clone(), roc.tpr[i]);
        tpr_interp.insert(key.clone(), interpolated_tpr(&roc, t));
        counts.insert(
            key,
            Counts {
                correct: (roc.tpr[i] * np as f64).round() as u64,
                open_set: (roc.fpr[i] * nn as f64).round() as u64,
            },
        );
    }
    let mue = roc
        .fpr
        .iter()
        .zip(&roc.tpr)
        .map(|(f, t)| 0.5 * (1.0 - t + f))
        .fold(f64::INFINITY, f64::min);
    Ok(MeasureReport {
        auroc,
        tpr_at_osr,
        tpr_at_osr_interpolated: tpr_interp,
        counts_at_osr: counts,
        min_uncertainty_error: mue,
        positives: np,
        negatives: nn,
        roc,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_and_interpolated_on_a_small_curve() {
        // positives 0.9 0.8 0.7 0.3; negatives 0.85 0.4 0.2 0.1 0.05
        let r = report(
            &[0.9, 0.8, 0.7, 0.3],
            &[0.85, 0.4, 0.2, 0.1, 0.05],
            &[0.1, 0.2],
        )
        .unwrap();
        let roc = &r.roc;
        assert_eq!(roc.fpr, vec![0.0, 0.0, 0.2, 0.2, 0.4, 0.4, 1.0]);
        // FPR 0.2 exists: both rules agree on the first point at 0.2 (TPR 0.25).
        assert_eq!(r.tpr_at_osr["0.2"], 0.25);
        assert_eq!(
            r.counts_at_osr["0.2"],
            Counts {
                correct: 1,
                open_set: 1
            }
        );
        // FPR 0.1 lies halfway between (0, 0.25) and (0.2, 0.25).
        assert_eq!(r.tpr_at_osr_interpolated["0.1"], 0.25);
        // min over points of (1 - TPR + FPR) / 2 is at (FPR 0.4, TPR 1): 0.2.
        assert!((r.min_uncertainty_error - 0.2).abs() < 1e-12);
    }
}

//! Uncertainty measures for a detection, higher = more certain (docs/method.md, "Baselines"):
//! GMM-Det's max class log-likelihood, and the baselines computed from the logits alone.

use crate::data::Detections;
use gmmdet_core::model::Head;

/// A measure `gmmdet eval` reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Measure {
    /// GMM-Det: max over classes of the GMM log-likelihood.
    Gmm,
    /// The detector's confidence: the file's `scores`, else max known-class softmax/sigmoid.
    Score,
    /// Negative entropy of the softmax (softmax head) or of the per-class sigmoids.
    Entropy,
    /// One spherical Gaussian per class (the paper's ablation); needs the training set.
    Simple,
    /// Negative free energy: log-sum-exp of the known-class logits.
    Energy,
    /// Max known-class logit.
    MaxLogit,
}

impl Measure {
    pub fn key(self) -> &'static str {
        match self {
            Measure::Gmm => "gmm",
            Measure::Score => "score",
            Measure::Entropy => "entropy",
            Measure::Simple => "simple",
            Measure::Energy => "energy",
            Measure::MaxLogit => "max-logit",
        }
    }
}

fn known(head: Head, row: &[f64]) -> &[f64] {
    &row[..head.known_classes(row.len())]
}

fn log_sum_exp(v: &[f64]) -> f64 {
    let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

/// Max known-class confidence computed from logits (when the file has no `scores`).
pub fn confidence(head: Head, row: &[f64]) -> f64 {
    match head {
        Head::Softmax => {
            let z = log_sum_exp(row);
            known(head, row)
                .iter()
                .map(|&l| (l - z).exp())
                .fold(0.0, f64::max)
        }
        Head::Sigmoid => row
            .iter()
            .map(|&l| 1.0 / (1.0 + (-l).exp()))
            .fold(0.0, f64::max),
    }
}

/// Negative entropy.
pub fn neg_entropy(head: Head, row: &[f64]) -> f64 {
    match head {
        Head::Softmax => {
            let z = log_sum_exp(row);
            row.iter().map(|&l| (l - z).exp() * (l - z)).sum()
        }
        Head::Sigmoid => row
            .iter()
            .map(|&l| {
                // log s = -log(1 + e^-l), log(1 - s) = -log(1 + e^l), stably.
                let (ls, l1s) = (-softplus(-l), -softplus(l));
                ls.exp() * ls + l1s.exp() * l1s
            })
            .sum(),
    }
}

fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

pub fn energy(head: Head, row: &[f64]) -> f64 {
    log_sum_exp(known(head, row))
}

pub fn max_logit(head: Head, row: &[f64]) -> f64 {
    known(head, row)
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max)
}

/// The 'simple' ablation: per class a mean and one variance (spherical), from its correct
/// training detections.
#[derive(Debug, Clone)]
pub struct Spherical {
    classes: Vec<(Vec<f64>, f64)>,
}

impl Spherical {
    /// Fits on a training set's rows with `labels`; classes with fewer than 2 rows are skipped.
    pub fn fit(train: &Detections, labels: &[usize], classes: usize) -> Self {
        let d = train.dim;
        let classes = (0..classes)
            .filter_map(|c| {
                let rows: Vec<&[f64]> = (0..train.len())
                    .filter(|&r| labels[r] == c)
                    .map(|r| train.row(r))
                    .collect();
                if rows.len() < 2 {
                    return None;
                }
                let n = rows.len() as f64;
                let mean: Vec<f64> = (0..d)
                    .map(|j| rows.iter().map(|r| r[j]).sum::<f64>() / n)
                    .collect();
                let var = rows
                    .iter()
                    .map(|r| {
                        r.iter()
                            .zip(&mean)
                            .map(|(x, m)| (x - m) * (x - m))
                            .sum::<f64>()
                    })
                    .sum::<f64>()
                    / (n * d as f64);
                Some((mean, var.max(1e-6)))
            })
            .collect();
        Self { classes }
    }

    /// Max over classes of `log N(x; mu_c, var_c I)`.
    pub fn score(&self, x: &[f64]) -> f64 {
        let d = x.len() as f64;
        self.classes
            .iter()
            .map(|(m, v)| {
                -0.5 * (d * (2.0 * std::f64::consts::PI * v).ln()
                    + x.iter().zip(m).map(|(a, b)| (a - b) * (a - b)).sum::<f64>() / v)
            })
            .fold(f64::NEG_INFINITY, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_measures_by_hand() {
        // Two known classes + background, logits (ln 2, 0, 0): p = (1/2, 1/4, 1/4).
        let row = [2f64.ln(), 0.0, 0.0];
        assert!((confidence(Head::Softmax, &row) - 0.5).abs() < 1e-12);
        let h = -(0.5 * 0.5f64.ln() + 2.0 * 0.25 * 0.25f64.ln());
        assert!((neg_entropy(Head::Softmax, &row) + h).abs() < 1e-12);
        assert!((energy(Head::Softmax, &row) - 3f64.ln()).abs() < 1e-12);
        assert_eq!(max_logit(Head::Softmax, &row), 2f64.ln());
    }

    #[test]
    fn sigmoid_measures_by_hand() {
        let row = [0.0, 100.0];
        assert!((confidence(Head::Sigmoid, &row) - 1.0).abs() < 1e-12);
        // s = 1/2 contributes -ln 2 of negative entropy, s ~ 1 contributes ~0.
        assert!((neg_entropy(Head::Sigmoid, &row) + 2f64.ln()).abs() < 1e-9);
        assert_eq!(max_logit(Head::Sigmoid, &row), 100.0);
    }
}

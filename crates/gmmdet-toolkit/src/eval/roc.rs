//! ROC curve and its area, as scikit-learn's `roc_curve` (with `drop_intermediate=True`) and
//! `roc_auc_score`: higher score = more confidently positive, ties handled as one threshold.

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RocError {
    #[error("ROC needs at least one positive and one negative (got {positives} and {negatives})")]
    OneClass { positives: usize, negatives: usize },
    #[error("score {0} is not finite")]
    NotFinite(f64),
}

/// Points of the curve, from (0, 0) at threshold +inf to (1, 1).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Roc {
    pub fpr: Vec<f64>,
    pub tpr: Vec<f64>,
    /// A detection is called positive when its score is >= the threshold.
    pub thresholds: Vec<f64>,
}

/// The curve for scores of `positives` against scores of `negatives`.
pub fn roc_curve(positives: &[f64], negatives: &[f64]) -> Result<Roc, RocError> {
    let (np, nn) = (positives.len(), negatives.len());
    if np == 0 || nn == 0 {
        return Err(RocError::OneClass {
            positives: np,
            negatives: nn,
        });
    }
    if let Some(&v) = positives.iter().chain(negatives).find(|v| !v.is_finite()) {
        return Err(RocError::NotFinite(v));
    }
    let mut all: Vec<(f64, bool)> = positives
        .iter()
        .map(|&s| (s, true))
        .chain(negatives.iter().map(|&s| (s, false)))
        .collect();
    all.sort_by(|a, b| b.0.total_cmp(&a.0));
    // Cumulative counts at the last index of every distinct score.
    let (mut tps, mut fps, mut thr) = (Vec::new(), Vec::new(), Vec::new());
    let (mut tp, mut fp) = (0.0, 0.0);
    for (i, &(s, p)) in all.iter().enumerate() {
        if p {
            tp += 1.0;
        } else {
            fp += 1.0;
        }
        if i + 1 == all.len() || all[i + 1].0 != s {
            tps.push(tp);
            fps.push(fp);
            thr.push(s);
        }
    }
    // Drop points on a straight line between their neighbours (zero second difference).
    let keep: Vec<usize> = (0..tps.len())
        .filter(|&i| {
            i == 0
                || i + 1 == tps.len()
                || fps[i + 1] - 2.0 * fps[i] + fps[i - 1] != 0.0
                || tps[i + 1] - 2.0 * tps[i] + tps[i - 1] != 0.0
        })
        .collect();
    let mut roc = Roc {
        fpr: vec![0.0],
        tpr: vec![0.0],
        thresholds: vec![f64::INFINITY],
    };
    for i in keep {
        roc.fpr.push(fps[i] / nn as f64);
        roc.tpr.push(tps[i] / np as f64);
        roc.thresholds.push(thr[i]);
    }
    Ok(roc)
}

impl Roc {
    /// Area under the curve by the trapezoidal rule (ties count one half).
    pub fn area(&self) -> f64 {
        self.fpr
            .windows(2)
            .zip(self.tpr.windows(2))
            .map(|(f, t)| (f[1] - f[0]) * (t[1] + t[0]) / 2.0)
            .sum()
    }
}

/// Area under the ROC curve of `positives` against `negatives`.
pub fn auroc(positives: &[f64], negatives: &[f64]) -> Result<f64, RocError> {
    Ok(roc_curve(positives, negatives)?.area())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The probability that a random positive outranks a random negative, ties one half.
    fn pairwise(pos: &[f64], neg: &[f64]) -> f64 {
        let mut s = 0.0;
        for p in pos {
            for n in neg {
                s += if p > n {
                    1.0
                } else if p == n {
                    0.5
                } else {
                    0.0
                };
            }
        }
        s / (pos.len() * neg.len()) as f64
    }

    #[test]
    fn equals_pairwise_probability_with_ties() {
        let pos = [0.9, 0.8, 0.8, 0.3, 0.1, 0.5];
        let neg = [0.8, 0.2, 0.3, 0.3, 0.05];
        assert!((auroc(&pos, &neg).unwrap() - pairwise(&pos, &neg)).abs() < 1e-15);
    }

    #[test]
    fn perfect_and_reversed() {
        assert_eq!(auroc(&[2.0, 3.0], &[0.0, 1.0]).unwrap(), 1.0);
        assert_eq!(auroc(&[0.0, 1.0], &[2.0, 3.0]).unwrap(), 0.0);
    }

    #[test]
    fn curve_matches_scikit_learn_example() {
        // sklearn docs: y = [1, 1, 2, 2], scores = [0.1, 0.4, 0.35, 0.8], pos_label=2
        let roc = roc_curve(&[0.35, 0.8], &[0.1, 0.4]).unwrap();
        assert_eq!(roc.fpr, vec![0.0, 0.0, 0.5, 0.5, 1.0]);
        assert_eq!(roc.tpr, vec![0.0, 0.5, 0.5, 1.0, 1.0]);
        assert_eq!(roc.thresholds[1..], [0.8, 0.4, 0.35, 0.1]);
    }

    #[test]
    fn needs_both_classes_and_finite_scores() {
        assert!(matches!(auroc(&[1.0], &[]), Err(RocError::OneClass { .. })));
        assert!(matches!(
            auroc(&[f64::NAN], &[1.0]),
            Err(RocError::NotFinite(_))
        ));
    }
}

/// The highest threshold that accepts at least a fraction `tpr` of `positives` (score >= t).
pub fn threshold_for_tpr(positives: &[f64], tpr: f64) -> Option<f64> {
    if positives.is_empty()
        || !(0.0..=1.0).contains(&tpr)
        || positives.iter().any(|v| !v.is_finite())
    {
        return None;
    }
    let mut s = positives.to_vec();
    s.sort_by(|a, b| b.total_cmp(a));
    let k = ((tpr * s.len() as f64).ceil() as usize).clamp(1, s.len());
    Some(s[k - 1])
}

#[cfg(test)]
mod threshold_tests {
    use super::threshold_for_tpr;

    #[test]
    fn accepts_at_least_the_fraction() {
        let s = [5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(threshold_for_tpr(&s, 0.6), Some(3.0)); // 3 of 5 are >= 3
        assert_eq!(threshold_for_tpr(&s, 1.0), Some(1.0));
        assert_eq!(threshold_for_tpr(&s, 0.0), Some(5.0));
        assert_eq!(threshold_for_tpr(&[], 0.5), None);
    }
}

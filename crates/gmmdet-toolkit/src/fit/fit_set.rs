//! Which training detections each class GMM is fitted on (docs/method.md, "Fitting").

use super::{FitSettings, Training};
use gmmdet_core::model::FitSetRule;

/// The rows of one class's fit set.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassFitSet {
    /// Correct training detections of the class.
    pub n_correct: usize,
    /// Rows to fit on; empty when the class gets no GMM.
    pub rows: Vec<usize>,
    pub rule: FitSetRule,
}

/// The authors' rule for every known class at component count `k`: correct detections with
/// IoU >= theta_iou and score >= theta_conf; if fewer than k + 2 pass, all correct detections;
/// if the class has fewer than k + 2 correct detections at all, no GMM.
pub fn fit_sets(t: &Training, k: usize, s: &FitSettings) -> Vec<ClassFitSet> {
    let need = k + 2;
    (0..t.classes)
        .map(|c| {
            let correct: Vec<usize> = (0..t.labels.len()).filter(|&r| t.labels[r] == c).collect();
            let n_correct = correct.len();
            if n_correct < need {
                return ClassFitSet {
                    n_correct,
                    rows: Vec::new(),
                    rule: FitSetRule::TooFew,
                };
            }
            let passing: Vec<usize> = correct
                .iter()
                .copied()
                .filter(|&r| t.ious[r] >= s.iou_thresh && t.scores[r] >= s.conf_thresh)
                .collect();
            if passing.len() < need {
                ClassFitSet {
                    n_correct,
                    rows: correct,
                    rule: FitSetRule::AllCorrect,
                }
            } else {
                ClassFitSet {
                    n_correct,
                    rows: passing,
                    rule: FitSetRule::Thresholds,
                }
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Detections;
    use gmmdet_core::model::Head;

    #[test]
    fn thresholds_then_fallbacks() {
        // Sigmoid head, D = 3 classes. k = 1 -> a GMM needs 3 detections.
        // class 0: 4 correct, 3 pass -> thresholds; class 1: 3 correct, 1 passes -> all correct;
        // class 2: 2 correct -> no GMM.
        let labels = vec![0, 0, 0, 0, 1, 1, 1, 2, 2];
        let ious = vec![0.9, 0.6, 0.95, 0.59, 0.9, 0.5, 0.9, 0.9, 0.9];
        let scores = vec![0.9, 0.7, 0.8, 0.99, 0.9, 0.9, 0.69, 0.9, 0.9];
        let rows: Vec<Vec<f64>> = (0..9).map(|i| vec![i as f64, 0.0, 1.0]).collect();
        let d = Detections::from_rows("t", &rows, Some(labels), None, Some(scores), Some(ious))
            .unwrap();
        let s = FitSettings {
            head: Head::Sigmoid,
            ..Default::default()
        };
        let t = Training::check(&d, s.head).unwrap();
        let sets = fit_sets(&t, 1, &s);
        assert_eq!(
            sets[0],
            ClassFitSet {
                n_correct: 4,
                rows: vec![0, 1, 2],
                rule: FitSetRule::Thresholds
            }
        );
        assert_eq!(
            sets[1],
            ClassFitSet {
                n_correct: 3,
                rows: vec![4, 5, 6],
                rule: FitSetRule::AllCorrect
            }
        );
        assert_eq!(
            sets[2],
            ClassFitSet {
                n_correct: 2,
                rows: vec![],
                rule: FitSetRule::TooFew
            }
        );
    }
}

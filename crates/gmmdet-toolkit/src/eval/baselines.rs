//! Every measure `gmmdet eval` compares, over one test set: GMM-Det's max class log-likelihood
//! (scored as the service scores, in f32) and the baselines from the logits alone
//! (docs/method.md, "Baselines"). Higher = more certain for each.

use std::path::PathBuf;

use super::measures::{self, Measure, Spherical};
use crate::data::{DataError, DetectionType, Detections};
use gmmdet_core::kernel::KernelError;
use gmmdet_core::model::{Head, Model};
use gmmdet_core::scorer::{ScoreError, Scorer};
use gmmdet_core::Verdict;

/// Why a set cannot be scored.
#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    #[error("{}: logit dimension {got} does not match the model's {expected}", file.display())]
    ModelDim {
        file: PathBuf,
        got: usize,
        expected: usize,
    },
    #[error("{}: logit dimension {got} does not match {expected}", file.display())]
    TrainDim {
        file: PathBuf,
        got: usize,
        expected: usize,
    },
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Kernel(#[from] KernelError),
    #[error(transparent)]
    Score(#[from] ScoreError),
}

/// Checks a test set against the model (its dimension, finite logits) and returns its types.
pub fn check_test_set<'a>(
    model: &Model,
    test: &'a Detections,
) -> Result<&'a [DetectionType], BaselineError> {
    if test.dim != model.dim() {
        return Err(BaselineError::ModelDim {
            file: test.file.clone(),
            got: test.dim,
            expected: model.dim(),
        });
    }
    test.require_finite_logits()?;
    Ok(test.require_types()?)
}

/// Each measure's scores of `test` (checked by [`check_test_set`]), in the report's order: gmm,
/// score, entropy, simple (only with a training set), energy, max-logit.
pub fn all_measures(
    model: &Model,
    test: &Detections,
    train: Option<&Detections>,
) -> Result<Vec<(Measure, Vec<f64>)>, BaselineError> {
    let head = model.meta().head;
    let mut scores = vec![
        (Measure::Gmm, gmm_scores(model, test)?),
        (Measure::Score, confidence_scores(head, test)?),
        (
            Measure::Entropy,
            per_row(test, |r| measures::neg_entropy(head, r)),
        ),
    ];
    if let Some(train) = train {
        scores.push((Measure::Simple, simple_scores(model, train, test)?));
    }
    scores.push((
        Measure::Energy,
        per_row(test, |r| measures::energy(head, r)),
    ));
    scores.push((
        Measure::MaxLogit,
        per_row(test, |r| measures::max_logit(head, r)),
    ));
    Ok(scores)
}

/// GMM-Det: each row's max class log-likelihood from the scorer (f32, as served).
pub fn gmm_scores(model: &Model, test: &Detections) -> Result<Vec<f64>, BaselineError> {
    let mut scorer = Scorer::new(model)?;
    let x: Vec<f32> = test.logits.iter().map(|&v| v as f32).collect();
    let mut v = vec![Verdict::default(); test.len()];
    scorer.score(&x, &mut v, None)?;
    Ok(v.iter().map(|v| v.max_log_likelihood as f64).collect())
}

/// The detector's confidence: the file's `scores` when it has them, else the max known-class
/// softmax or sigmoid of the logits.
pub fn confidence_scores(head: Head, test: &Detections) -> Result<Vec<f64>, BaselineError> {
    Ok(match test.scores.as_deref() {
        Some(s) => {
            test.require_column("scores")?;
            s.to_vec()
        }
        None => per_row(test, |r| measures::confidence(head, r)),
    })
}

/// The `simple` ablation: one spherical Gaussian per class, fitted on `train`'s labelled rows.
pub fn simple_scores(
    model: &Model,
    train: &Detections,
    test: &Detections,
) -> Result<Vec<f64>, BaselineError> {
    if train.dim != test.dim {
        return Err(BaselineError::TrainDim {
            file: train.file.clone(),
            got: train.dim,
            expected: test.dim,
        });
    }
    train.require_finite_logits()?;
    let labels = train.require_labels(model.num_classes())?;
    let s = Spherical::fit(train, labels, model.num_classes());
    Ok(per_row(test, |r| s.score(r)))
}

/// `f` of every logit row.
fn per_row(set: &Detections, f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    (0..set.len()).map(|i| f(set.row(i))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::World;

    #[test]
    fn every_measure_in_report_order_one_score_a_row() {
        let mut w = World::new(3, 1);
        let model = crate::fit::fit_model(
            &w.training_set(60),
            2,
            &crate::fit::FitSettings::default(),
            &|| {},
        )
        .unwrap();
        let test = w.evaluation_set("t", [20, 5, 5, 5]);
        check_test_set(&model, &test).unwrap();
        let train = w.training_set(30);
        let all = all_measures(&model, &test, Some(&train)).unwrap();
        let keys: Vec<_> = all.iter().map(|(m, _)| m.key()).collect();
        assert_eq!(
            keys,
            ["gmm", "score", "entropy", "simple", "energy", "max-logit"]
        );
        for (m, s) in &all {
            assert_eq!(s.len(), test.len(), "{}", m.key());
            assert!(s.iter().all(|v| v.is_finite()), "{}", m.key());
        }
        let head = model.meta().head;
        assert_eq!(all[4].1[3], measures::energy(head, test.row(3)));
        // The f32 scorer against the model's f64 log-likelihood.
        let exact = model.max_log_likelihood(test.row(2)).0;
        assert!((all[0].1[2] - exact).abs() < 1e-3 * exact.abs().max(1.0));
        let without = all_measures(&model, &test, None).unwrap();
        assert_eq!(without.len(), 5);
    }

    #[test]
    fn mismatched_sets_are_refused() {
        let mut w = World::new(3, 1);
        let model = gmmdet_core::random_model(4, 2, 0); // D = 5, the world's is 4
        let test = w.evaluation_set("t", [5, 0, 5, 0]);
        assert!(matches!(
            check_test_set(&model, &test),
            Err(BaselineError::ModelDim {
                got: 4,
                expected: 5,
                ..
            })
        ));
        let other = World::new(4, 1).training_set(10);
        assert!(matches!(
            simple_scores(&model, &other, &test),
            Err(BaselineError::TrainDim { .. })
        ));
    }
}

//! Table III's mAPs at IoU 0.5 over the known classes: on the closed-set images with every
//! detection, on all images with every detection, and on all images with only the detections
//! GMM-Det accepts.

use std::collections::HashSet;

use super::ap::{ap50, voc07_ap50, ApDetection};
use super::associate::Detection;
use crate::dataset::{split::known_only, GroundTruth};
use gmmdet_core::kernel::KernelError;
use gmmdet_core::model::Model;
use gmmdet_core::scorer::{ScoreError, Scorer};
use gmmdet_core::Verdict;

/// How AP is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ApMetric {
    /// COCOeval's 101-point AP, at most 100 detections an image.
    Coco,
    /// Pascal VOC2007's 11-point AP.
    Voc07,
}

impl ApMetric {
    pub fn key(self) -> &'static str {
        match self {
            ApMetric::Coco => "coco",
            ApMetric::Voc07 => "voc07",
        }
    }
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct MeanAp {
    /// The test images without unknown-class objects, every detection (the closed-set test set).
    pub closed_set: f64,
    /// All test images, every detection.
    pub open_set: f64,
    /// All test images, the detections GMM-Det accepts.
    pub open_set_after_rejection: f64,
    pub threshold: f64,
    /// "coco" (COCOeval's 101-point AP) or "voc07" (11-point).
    pub metric: &'static str,
}

#[derive(Debug, thiserror::Error)]
pub enum MeanApError {
    #[error("detections have {got} logits, the model {expected}")]
    Dim { got: usize, expected: usize },
    #[error(transparent)]
    Kernel(#[from] KernelError),
    #[error(transparent)]
    Score(#[from] ScoreError),
}

/// The three mAPs of `detections` on `gt`, rejecting below `theta` (GMM-Det's log-likelihood).
pub fn known_class_map(
    model: &Model,
    gt: &GroundTruth,
    detections: &[Detection],
    metric: ApMetric,
    theta: f64,
) -> Result<MeanAp, MeanApError> {
    let known = model.num_classes();
    let (all, accepted) = accepted_detections(model, detections, theta)?;
    let (closed, closed_dets) = closed_set(gt, known, &all);
    Ok(MeanAp {
        closed_set: mean_known_ap(&closed, &closed_dets, metric, known),
        open_set: mean_known_ap(gt, &all, metric, known),
        open_set_after_rejection: mean_known_ap(gt, &accepted, metric, known),
        threshold: theta,
        metric: metric.key(),
    })
}

/// Every detection, and those whose score is valid and at least `theta`, as AP detections.
fn accepted_detections(
    model: &Model,
    detections: &[Detection],
    theta: f64,
) -> Result<(Vec<ApDetection>, Vec<ApDetection>), MeanApError> {
    let mut scorer = Scorer::new(model)?;
    let mut one = [Verdict::default()];
    let mut all = Vec::with_capacity(detections.len());
    let mut accepted = Vec::new();
    for d in detections {
        if d.logits.len() != model.dim() {
            return Err(MeanApError::Dim {
                got: d.logits.len(),
                expected: model.dim(),
            });
        }
        let ap = ApDetection {
            image_id: d.image_id,
            class: d.label,
            bbox: d.bbox,
            score: d.score,
        };
        let x: Vec<f32> = d.logits.iter().map(|&v| v as f32).collect();
        scorer.score(&x, &mut one, None)?;
        if one[0].valid() && one[0].max_log_likelihood as f64 >= theta {
            accepted.push(ap.clone());
        }
        all.push(ap);
    }
    Ok((all, accepted))
}

/// The ground truth cut to the images without unknown-class objects, and the detections on them.
fn closed_set(
    gt: &GroundTruth,
    known: usize,
    all: &[ApDetection],
) -> (GroundTruth, Vec<ApDetection>) {
    let (clean, _) = known_only(gt, known);
    let clean: HashSet<u64> = clean.into_iter().collect();
    let closed = GroundTruth {
        images: gt
            .images
            .iter()
            .filter(|im| clean.contains(&im.id))
            .cloned()
            .collect(),
        ..gt.clone()
    };
    let dets = all
        .iter()
        .filter(|d| clean.contains(&d.image_id))
        .cloned()
        .collect();
    (closed, dets)
}

/// The mean of the first `known` classes' APs (classes without objects left out; 0 if none).
fn mean_known_ap(gt: &GroundTruth, d: &[ApDetection], metric: ApMetric, known: usize) -> f64 {
    let (_, per) = match metric {
        ApMetric::Coco => ap50(gt, d, 100),
        ApMetric::Voc07 => voc07_ap50(gt, d),
    };
    let v: Vec<f64> = per.iter().take(known).flatten().copied().collect();
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Image, Object};

    /// Image 1 holds one known object (class 0), image 2 one unknown (class 2): only image 1 is
    /// closed-set.
    fn gt() -> GroundTruth {
        let object = |class| Object {
            bbox: [0.0, 0.0, 10.0, 10.0],
            class,
            ignore: false,
        };
        GroundTruth {
            classes: vec!["a".into(), "b".into(), "unknown".into()],
            class_ids: vec![1, 2, 3],
            images: vec![
                Image {
                    id: 1,
                    file_name: "1.jpg".into(),
                    objects: vec![object(0)],
                },
                Image {
                    id: 2,
                    file_name: "2.jpg".into(),
                    objects: vec![object(2)],
                },
            ],
        }
    }

    #[test]
    fn rejection_removes_detections_from_the_open_set_map_only() {
        let model = gmmdet_core::random_model(2, 1, 0); // D = 3, two known classes
        let det = |image_id, bbox| Detection {
            image_id,
            bbox,
            score: 0.9,
            label: 0,
            logits: vec![1.0, 0.0, 0.0],
        };
        // A hit on image 1, and a false positive on the unknown object of image 2 at a lower
        // score, so it costs nothing: AP 1 either way.
        let dets = [
            det(1, [0.0, 0.0, 10.0, 10.0]),
            Detection {
                score: 0.5,
                ..det(2, [0.0, 0.0, 10.0, 10.0])
            },
        ];
        let keep_all =
            known_class_map(&model, &gt(), &dets, ApMetric::Coco, f64::NEG_INFINITY).unwrap();
        // COCOeval's precision divides by tp + fp + eps: one below 1 by an ulp.
        for m in [
            keep_all.closed_set,
            keep_all.open_set,
            keep_all.open_set_after_rejection,
        ] {
            assert!((m - 1.0).abs() < 1e-12, "{m}");
        }
        let reject_all =
            known_class_map(&model, &gt(), &dets, ApMetric::Voc07, f64::INFINITY).unwrap();
        assert_eq!(reject_all.metric, "voc07");
        assert_eq!(reject_all.open_set_after_rejection, 0.0);
        assert!(reject_all.closed_set > 0.0);
        let short = [Detection {
            logits: vec![1.0],
            ..dets[0].clone()
        }];
        assert!(matches!(
            known_class_map(&model, &gt(), &short, ApMetric::Coco, 0.0),
            Err(MeanApError::Dim {
                got: 1,
                expected: 3
            })
        ));
    }
}

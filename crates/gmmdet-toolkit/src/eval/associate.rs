//! Associating detections with ground truth (docs/method.md, "Evaluation"), per image, detections
//! in descending score order, below `score_thresh` dropped:
//!
//! 1. known ground truth: the highest-IoU untaken known object with IoU >= `iou_thresh` is taken
//!    (each once): type 0 if the predicted class is its class, else type 1;
//! 2. a detection still unmatched that overlaps an ignored known object (crowd / difficult) with
//!    IoU >= `iou_thresh` is dropped;
//! 3. one overlapping an unknown-class object (class >= `known`; an object may take several) with
//!    IoU >= `iou_thresh` is type 2, an open-set error;
//! 4. the rest are type 3.
//!
//! Unknown means class index >= `known`. The authors' code selects unknown objects with
//! `label > cutoff`, so their first unknown class (VOC's pottedplant) counted as neither; gmmdet
//! does not reproduce that.
//!
//! Training association (`associate_train`): a detection is correct for its predicted class when
//! a known object of that class overlaps it with IoU > `iou_thresh`; its IoU is the best such.

use crate::data::DetectionType;
use crate::dataset::{GroundTruth, Object};

pub use crate::data::detections::Detection;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AssociateSettings {
    /// Known classes are the first `known` of the dataset's order.
    pub known: usize,
    pub score_thresh: f64,
    pub iou_thresh: f64,
    /// The authors' +1 pixel convention: `(x2 - x1 + 1) * (y2 - y1 + 1)`.
    pub plus_one: bool,
}

impl AssociateSettings {
    pub fn new(known: usize) -> Self {
        Self {
            known,
            score_thresh: 0.2,
            iou_thresh: 0.5,
            plus_one: false,
        }
    }
}

pub fn iou(a: &[f64; 4], b: &[f64; 4], plus_one: bool) -> f64 {
    let e = if plus_one { 1.0 } else { 0.0 };
    let w = (a[2].min(b[2]) - a[0].max(b[0]) + e).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1]) + e).max(0.0);
    let inter = w * h;
    let area = |r: &[f64; 4]| (r[2] - r[0] + e).max(0.0) * (r[3] - r[1] + e).max(0.0);
    let union = area(a) + area(b) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// An evaluation verdict for a kept detection: index into the input, its type and IoU with the
/// object that decided it (0 for type 3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Associated {
    pub detection: usize,
    pub kind: DetectionType,
    pub iou: f64,
}

/// Evaluation association of every detection; dropped ones (low score, ignored objects) are absent.
/// Output in input order.
pub fn associate_eval(
    gt: &GroundTruth,
    dets: &[Detection],
    s: &AssociateSettings,
) -> Vec<Associated> {
    let mut out = Vec::new();
    let per_image = super::by_image(dets, |d| d.image_id);
    for image in &gt.images {
        let mut idx: Vec<usize> = per_image
            .get(&image.id)
            .into_iter()
            .flatten()
            .copied()
            .filter(|&i| dets[i].score >= s.score_thresh)
            .collect();
        idx.sort_by(|&a, &b| dets[b].score.total_cmp(&dets[a].score));
        let objs = &image.objects;
        let known = |o: &Object| o.class < s.known;
        let mut taken = vec![false; objs.len()];
        for i in idx {
            let d = &dets[i];
            let ious: Vec<f64> = objs
                .iter()
                .map(|o| iou(&d.bbox, &o.bbox, s.plus_one))
                .collect();
            let best = (0..objs.len())
                .filter(|&j| {
                    known(&objs[j]) && !objs[j].ignore && !taken[j] && ious[j] >= s.iou_thresh
                })
                .max_by(|&a, &b| ious[a].total_cmp(&ious[b]).then(b.cmp(&a)));
            if let Some(j) = best {
                taken[j] = true;
                let kind = if d.label == objs[j].class {
                    DetectionType::Correct
                } else {
                    DetectionType::Misclassified
                };
                out.push(Associated {
                    detection: i,
                    kind,
                    iou: ious[j],
                });
                continue;
            }
            if (0..objs.len()).any(|j| known(&objs[j]) && objs[j].ignore && ious[j] >= s.iou_thresh)
            {
                continue; // on an ignored object: neither right nor an error
            }
            let unknown = (0..objs.len())
                .filter(|&j| !known(&objs[j]) && ious[j] >= s.iou_thresh)
                .map(|j| ious[j])
                .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))));
            match unknown {
                Some(v) => out.push(Associated {
                    detection: i,
                    kind: DetectionType::OpenSet,
                    iou: v,
                }),
                None => out.push(Associated {
                    detection: i,
                    kind: DetectionType::Background,
                    iou: 0.0,
                }),
            }
        }
    }
    out.sort_by_key(|a| a.detection);
    out
}

/// Training association: `(detection, its best IoU)` for every correct detection, input order.
pub fn associate_train(
    gt: &GroundTruth,
    dets: &[Detection],
    s: &AssociateSettings,
) -> Vec<(usize, f64)> {
    let mut out = Vec::new();
    let per_image = super::by_image(dets, |d| d.image_id);
    for image in &gt.images {
        let mine = per_image
            .get(&image.id)
            .into_iter()
            .flatten()
            .map(|&i| (i, &dets[i]));
        for (i, d) in mine.filter(|(_, d)| d.score >= s.score_thresh && d.label < s.known) {
            let best = image
                .objects
                .iter()
                .filter(|o| o.class == d.label && !o.ignore)
                .map(|o| iou(&d.bbox, &o.bbox, s.plus_one))
                .fold(0.0, f64::max);
            if best > s.iou_thresh {
                out.push((i, best));
            }
        }
    }
    out.sort_by_key(|a| a.0);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Image;
    use DetectionType::*;

    fn obj(x: f64, class: usize, ignore: bool) -> Object {
        Object {
            bbox: [x, 0.0, x + 10.0, 10.0],
            class,
            ignore,
        }
    }
    fn det(image_id: u64, x: f64, score: f64, label: usize) -> Detection {
        Detection {
            image_id,
            bbox: [x, 0.0, x + 10.0, 10.0],
            score,
            label,
            logits: vec![0.0; 3],
        }
    }
    fn gt(objects: Vec<Vec<Object>>) -> GroundTruth {
        GroundTruth {
            classes: vec!["a".into(), "b".into(), "u".into(), "v".into()],
            class_ids: vec![1, 2, 3, 4],
            images: objects
                .into_iter()
                .enumerate()
                .map(|(i, o)| Image {
                    id: i as u64,
                    file_name: String::new(),
                    objects: o,
                })
                .collect(),
        }
    }
    fn kinds(g: &GroundTruth, d: &[Detection]) -> Vec<(usize, DetectionType)> {
        associate_eval(g, d, &AssociateSettings::new(2))
            .iter()
            .map(|a| (a.detection, a.kind))
            .collect()
    }

    #[test]
    fn each_known_object_is_taken_once_highest_score_first() {
        let g = gt(vec![vec![obj(0.0, 0, false)]]);
        // Both overlap the object; the higher-scoring one (listed second) takes it.
        let d = [det(0, 1.0, 0.6, 0), det(0, 0.0, 0.9, 0)];
        assert_eq!(kinds(&g, &d), vec![(0, Background), (1, Correct)]);
    }

    #[test]
    fn the_highest_iou_untaken_object_is_taken() {
        // Objects at x=0 and x=4; the first detection (x=3) overlaps the second better.
        let g = gt(vec![vec![obj(0.0, 0, false), obj(4.0, 1, false)]]);
        let d = [det(0, 3.0, 0.9, 1), det(0, 0.0, 0.8, 1)];
        let a = associate_eval(&g, &d, &AssociateSettings::new(2));
        assert_eq!(
            (a[0].kind, a[1].kind),
            (Correct, Misclassified),
            "the second takes the one left, class differs"
        );
        assert!(
            (a[0].iou - iou(&[3.0, 0.0, 13.0, 10.0], &[4.0, 0.0, 14.0, 10.0], false)).abs() < 1e-12
        );
    }

    #[test]
    fn ignored_known_objects_drop_detections_unknown_ones_take_several() {
        let g = gt(vec![vec![
            obj(0.0, 1, true),
            obj(50.0, 2, false),
            obj(100.0, 3, true),
        ]]);
        let d = [
            det(0, 0.0, 0.9, 1),
            det(0, 50.0, 0.9, 0),
            det(0, 51.0, 0.8, 1),
            det(0, 100.0, 0.7, 0),
            det(0, 200.0, 0.5, 0),
        ];
        // On the crowd: dropped. Two on the unknown object: both open-set. An ignored unknown
        // object is still unknown. Nothing there: background.
        assert_eq!(
            kinds(&g, &d),
            vec![(1, OpenSet), (2, OpenSet), (3, OpenSet), (4, Background)]
        );
    }

    #[test]
    fn low_scores_empty_images_and_the_first_unknown_class() {
        // Class 2 is the first unknown (known = 2): open-set, not background (the authors' bug).
        let g = gt(vec![vec![obj(0.0, 2, false)], vec![]]);
        let d = [
            det(0, 0.0, 0.19, 0),
            det(0, 0.0, 0.5, 0),
            det(1, 0.0, 0.9, 0),
        ];
        assert_eq!(kinds(&g, &d), vec![(1, OpenSet), (2, Background)]);
    }

    #[test]
    fn iou_with_and_without_the_plus_one_convention() {
        let (a, b) = ([0.0, 0.0, 9.0, 9.0], [5.0, 0.0, 14.0, 9.0]);
        assert!((iou(&a, &b, false) - 36.0 / 126.0).abs() < 1e-12); // 4x9 over 81+81-36
        assert!((iou(&a, &b, true) - 50.0 / 150.0).abs() < 1e-12); // 5x10 over 100+100-50
    }

    #[test]
    fn training_keeps_correct_detections_with_their_best_iou() {
        let g = gt(vec![vec![
            obj(0.0, 0, false),
            obj(1.0, 0, false),
            obj(30.0, 1, false),
        ]]);
        let d = [
            det(0, 0.5, 0.9, 0),
            det(0, 30.0, 0.9, 0),
            det(0, 30.0, 0.1, 1),
        ];
        let t = associate_train(&g, &d, &AssociateSettings::new(2));
        assert_eq!(t.len(), 1, "wrong class and low score are not correct");
        assert_eq!(t[0].0, 0);
        assert!(
            (t[0].1 - iou(&[0.5, 0.0, 10.5, 10.0], &[1.0, 0.0, 11.0, 10.0], false)).abs() < 1e-12
        );
    }
}

//! Average precision at IoU 0.5 as pycocotools' `COCOeval` computes it (`stats[1]`, area "all",
//! 100 detections per image and class): per image and class, detections in descending score
//! order (stable) take the best-IoU unmatched object (crowds: IoU over the detection's area, may be
//! taken again, and detections on them are ignored); precision made monotone and read at 101
//! recall points; mean over the classes that have objects.

use crate::dataset::{GroundTruth, Image, Object};

/// A detection for AP: `[x1, y1, x2, y2]` box, class index in the ground truth's order.
#[derive(Debug, Clone, PartialEq)]
pub struct ApDetection {
    pub image_id: u64,
    pub class: usize,
    pub bbox: [f64; 4],
    pub score: f64,
}

fn area(b: &[f64; 4]) -> f64 {
    (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0)
}

/// COCO's box IoU; against a crowd, intersection over the detection's area.
fn coco_iou(d: &[f64; 4], g: &[f64; 4], crowd: bool) -> f64 {
    let w = (d[2].min(g[2]) - d[0].max(g[0])).max(0.0);
    let h = (d[3].min(g[3]) - d[1].max(g[1])).max(0.0);
    let inter = w * h;
    let union = if crowd {
        area(d)
    } else {
        area(d) + area(g) - inter
    };
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// AP at IoU 0.5 per class (`None` for a class without objects) and their mean.
pub fn ap50(gt: &GroundTruth, dets: &[ApDetection], max_dets: usize) -> (f64, Vec<Option<f64>>) {
    let per_image = super::by_image(dets, |d| d.image_id);
    let mut images: Vec<&Image> = gt.images.iter().collect();
    images.sort_by_key(|im| im.id); // COCOeval walks image ids in sorted order
    let per_class: Vec<Option<f64>> = (0..gt.classes.len())
        .map(|class| {
            // (score, true positive, ignored) of every detection, image by image.
            let mut scored: Vec<(f64, bool, bool)> = Vec::new();
            let mut n_objects = 0usize;
            for im in &images {
                // Objects: non-crowd first (stable), as COCOeval sorts by its ignore flag.
                let mut objs: Vec<_> = im.objects.iter().filter(|o| o.class == class).collect();
                objs.sort_by_key(|o| o.ignore);
                n_objects += objs.iter().filter(|o| !o.ignore).count();
                let mut ds: Vec<&ApDetection> = per_image
                    .get(&im.id)
                    .into_iter()
                    .flatten()
                    .map(|&i| &dets[i])
                    .filter(|d| d.class == class)
                    .collect();
                ds.sort_by(|a, b| b.score.total_cmp(&a.score));
                ds.truncate(max_dets);
                match_image(&objs, &ds, &mut scored);
            }
            (n_objects > 0).then(|| coco_ap_101(scored, n_objects))
        })
        .collect();
    (mean_of_present(&per_class), per_class)
}

/// COCOeval's greedy matching in one image and class: each detection of `ds` (descending
/// score) takes the unmatched object of best IoU >= 0.5 (`objs` non-crowd first; a crowd may be
/// taken again and stops the search once a non-crowd matched). Pushes (score, true positive,
/// ignored) per detection onto `scored`.
fn match_image(objs: &[&Object], ds: &[&ApDetection], scored: &mut Vec<(f64, bool, bool)>) {
    let mut taken = vec![false; objs.len()];
    for d in ds {
        let mut best: Option<usize> = None;
        let mut best_iou = 0.5f64.min(1.0 - 1e-10);
        for (j, o) in objs.iter().enumerate() {
            if taken[j] && !o.ignore {
                continue;
            }
            if best.is_some_and(|m| !objs[m].ignore && o.ignore) {
                break;
            }
            let v = coco_iou(&d.bbox, &o.bbox, o.ignore);
            if v < best_iou {
                continue;
            }
            best_iou = v;
            best = Some(j);
        }
        match best {
            Some(j) => {
                taken[j] = true;
                scored.push((d.score, !objs[j].ignore, objs[j].ignore));
            }
            None => scored.push((d.score, false, false)),
        }
    }
}

/// One class's AP from its matched detections (`n_objects` > 0 non-ignored objects): the
/// precision made monotone and read at 101 recall points.
fn coco_ap_101(mut scored: Vec<(f64, bool, bool)>, n_objects: usize) -> f64 {
    // Stable descending sort across images, as np.argsort(-scores, kind='mergesort').
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut fp) = (0.0f64, 0.0f64);
    let mut rc = Vec::new();
    let mut pr = Vec::new();
    for &(_, is_tp, ignored) in &scored {
        if ignored {
            continue;
        }
        if is_tp {
            tp += 1.0;
        } else {
            fp += 1.0;
        }
        rc.push(tp / n_objects as f64);
        pr.push(tp / (fp + tp + f64::EPSILON));
    }
    for i in (1..pr.len()).rev() {
        if pr[i] > pr[i - 1] {
            pr[i - 1] = pr[i];
        }
    }
    let q: f64 = (0..=100)
        .map(|r| {
            let thr = if r == 100 { 1.0 } else { r as f64 * 0.01 };
            let i = rc.partition_point(|&x| x < thr);
            pr.get(i).copied().unwrap_or(0.0)
        })
        .sum();
    q / 101.0
}

/// The mean over the classes that have an AP; 0 when none has.
fn mean_of_present(per_class: &[Option<f64>]) -> f64 {
    let valid: Vec<f64> = per_class.iter().flatten().copied().collect();
    if valid.is_empty() {
        0.0
    } else {
        valid.iter().sum::<f64>() / valid.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Image, Object};

    #[test]
    fn a_perfect_and_a_half_detector() {
        let o = |x: f64| Object {
            bbox: [x, 0.0, x + 10.0, 10.0],
            class: 0,
            ignore: false,
        };
        let gt = GroundTruth {
            classes: vec!["a".into()],
            class_ids: vec![1],
            images: vec![Image {
                id: 1,
                file_name: String::new(),
                objects: vec![o(0.0), o(20.0)],
            }],
        };
        let d = |x: f64, s: f64| ApDetection {
            image_id: 1,
            class: 0,
            bbox: [x, 0.0, x + 10.0, 10.0],
            score: s,
        };
        assert!((ap50(&gt, &[d(0.0, 0.9), d(20.0, 0.8)], 100).0 - 1.0).abs() < 1e-12);
        // One hit then one miss: recall reaches 0.5 at precision 1: 51 of 101 points.
        assert!((ap50(&gt, &[d(0.0, 0.9), d(50.0, 0.8)], 100).0 - 51.0 / 101.0).abs() < 1e-12);
    }
}

/// Pascal VOC AP at IoU 0.5 per class and its mean, as the VOC devkit computes it (VOC2007's
/// 11-point interpolation): per class, detections in descending score order over the whole set;
/// each takes its image's best-overlap object of the class (IoU > 0.5, +1 pixel convention); on a
/// difficult object it counts neither way, on one already taken it is a false positive.
pub fn voc07_ap50(gt: &GroundTruth, dets: &[ApDetection]) -> (f64, Vec<Option<f64>>) {
    let images: std::collections::HashMap<u64, &crate::dataset::Image> =
        gt.images.iter().map(|im| (im.id, im)).collect();
    let per_class: Vec<Option<f64>> = (0..gt.classes.len())
        .map(|class| {
            let n_pos = gt
                .images
                .iter()
                .flat_map(|im| &im.objects)
                .filter(|o| o.class == class && !o.ignore)
                .count();
            if n_pos == 0 {
                return None;
            }
            let mut ds: Vec<&ApDetection> = dets.iter().filter(|d| d.class == class).collect();
            ds.sort_by(|a, b| b.score.total_cmp(&a.score));
            let mut taken: std::collections::HashMap<(u64, usize), bool> =
                std::collections::HashMap::new();
            let (mut tp, mut fp) = (0.0, 0.0);
            let mut curve = Vec::new();
            for d in ds {
                let objs: Vec<(usize, &crate::dataset::Object)> = images
                    .get(&d.image_id)
                    .into_iter()
                    .flat_map(|im| im.objects.iter().enumerate())
                    .filter(|(_, o)| o.class == class)
                    .collect();
                let best = objs
                    .iter()
                    .map(|(j, o)| (*j, o.ignore, super::associate::iou(&d.bbox, &o.bbox, true)))
                    .max_by(|a, b| a.2.total_cmp(&b.2));
                match best {
                    Some((_, true, v)) if v > 0.5 => continue, // difficult: ignored
                    Some((j, false, v))
                        if v > 0.5 && !taken.get(&(d.image_id, j)).copied().unwrap_or(false) =>
                    {
                        taken.insert((d.image_id, j), true);
                        tp += 1.0;
                    }
                    _ => fp += 1.0,
                }
                curve.push((tp / n_pos as f64, tp / (tp + fp)));
            }
            let ap: f64 = (0..=10)
                .map(|t| {
                    let t = t as f64 / 10.0;
                    curve
                        .iter()
                        .filter(|(r, _)| *r >= t)
                        .map(|(_, p)| *p)
                        .fold(0.0, f64::max)
                })
                .sum::<f64>()
                / 11.0;
            Some(ap)
        })
        .collect();
    (mean_of_present(&per_class), per_class)
}

#[cfg(test)]
mod voc_tests {
    use super::*;
    use crate::dataset::{Image, Object};

    #[test]
    fn voc07_ap_on_a_hand_worked_case() {
        // One class, three objects (one difficult), five detections:
        //   0.9 on A (TP), 0.8 on A again (FP: taken), 0.7 on the difficult one (ignored),
        //   0.6 on nothing (FP), 0.5 on B (TP).
        // Curve (recall, precision): (0.5, 1), (0.5, 0.5), (0.5, 1/3), (1, 0.5).
        // 11-point: t = 0..0.5 -> max p = 1 (6 points); t = 0.6..1 -> 0.5 (5 points): AP = 8.5 / 11.
        let o = |x: f64, ignore: bool| Object {
            bbox: [x, 0.0, x + 9.0, 9.0],
            class: 0,
            ignore,
        };
        let gt = GroundTruth {
            classes: vec!["a".into()],
            class_ids: vec![0],
            images: vec![Image {
                id: 0,
                file_name: String::new(),
                objects: vec![o(0.0, false), o(50.0, false), o(100.0, true)],
            }],
        };
        let d = |x: f64, score: f64| ApDetection {
            image_id: 0,
            class: 0,
            bbox: [x, 0.0, x + 9.0, 9.0],
            score,
        };
        let (ap, per) = voc07_ap50(
            &gt,
            &[
                d(0.0, 0.9),
                d(0.5, 0.8),
                d(100.0, 0.7),
                d(300.0, 0.6),
                d(50.0, 0.5),
            ],
        );
        assert!((ap - 8.5 / 11.0).abs() < 1e-12, "{ap}");
        assert_eq!(per.len(), 1);
    }
}

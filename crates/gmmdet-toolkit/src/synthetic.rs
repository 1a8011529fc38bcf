//! A synthetic detector's logit space for demos, tests and benchmarks: N known classes with a
//! softmax head (D = N + 1), each class a multi-modal, correlated cloud around its Anchor-loss
//! anchor point (+a in its own dimension, -a elsewhere), plus misclassified, open-set and
//! background detections drawn the way `tests/fixtures/gen_sklearn.py` draws them.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::data::{DetectionType, Detections};

use gmmdet_core::random_model::ANCHOR;
const MODES: usize = 3;

/// One synthetic detection.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticDetection {
    pub logits: Vec<f32>,
    /// What the detector predicts (argmax over known classes).
    pub label: u32,
    pub score: f32,
    pub truth: DetectionType,
}

/// A frame's detections as the arrays a publisher takes (see `ipc::Frame`).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameArrays {
    pub boxes: Vec<[f32; 4]>,
    pub scores: Vec<f32>,
    pub labels: Vec<u32>,
    /// Row-major `[n, D]`.
    pub logits: Vec<f32>,
}

impl FrameArrays {
    /// Boxes are laid out side by side (the scorer does not look at them).
    pub fn new(dets: &[SyntheticDetection]) -> Self {
        Self {
            boxes: (0..dets.len())
                .map(|i| [i as f32 * 10.0, 0.0, i as f32 * 10.0 + 8.0, 8.0])
                .collect(),
            scores: dets.iter().map(|d| d.score).collect(),
            labels: dets.iter().map(|d| d.label).collect(),
            logits: dets.iter().flat_map(|d| d.logits.iter().copied()).collect(),
        }
    }

    /// The frame a publisher sends, borrowing these arrays.
    pub fn frame(&self, frame_id: u64, capture_ns: u64) -> gmmdet_core::Frame<'_> {
        gmmdet_core::Frame {
            frame_id,
            capture_ns,
            boxes: &self.boxes,
            scores: &self.scores,
            labels: &self.labels,
            logits: &self.logits,
        }
    }
}

pub struct World {
    classes: usize,
    /// Per class and mode: offset `[D]` and lower-triangular covariance factor `[D, D]`.
    modes: Vec<Vec<(Vec<f64>, Vec<f64>)>>,
    rng: ChaCha8Rng,
}

impl World {
    pub fn new(classes: usize, seed: u64) -> Self {
        let d = classes + 1;
        let mut shape_rng = ChaCha8Rng::seed_from_u64(1000 + seed);
        let modes = (0..classes)
            .map(|_| {
                (0..MODES)
                    .map(|_| {
                        let offset = (0..d).map(|_| 1.5 * normal(&mut shape_rng)).collect();
                        // A random lower-triangular factor with a positive diagonal.
                        let mut l = vec![0.0; d * d];
                        for i in 0..d {
                            for j in 0..=i {
                                l[i * d + j] = if i == j {
                                    0.5 + 0.5 * shape_rng.random::<f64>()
                                } else {
                                    0.25 * normal(&mut shape_rng)
                                };
                            }
                        }
                        (offset, l)
                    })
                    .collect()
            })
            .collect();
        Self {
            classes,
            modes,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    pub fn classes(&self) -> usize {
        self.classes
    }
    pub fn dim(&self) -> usize {
        self.classes + 1
    }

    fn anchor(&self, c: usize) -> Vec<f64> {
        (0..self.dim())
            .map(|j| if j == c { ANCHOR } else { -ANCHOR })
            .collect()
    }

    fn correct_logits(&mut self, c: usize) -> Vec<f64> {
        let d = self.dim();
        let m = [0, 0, 0, 0, 0, 1, 1, 1, 2, 2][self.rng.random_range(0..10)];
        let z: Vec<f64> = (0..d).map(|_| normal(&mut self.rng)).collect();
        let (offset, l) = &self.modes[c][m];
        (0..d)
            .map(|i| {
                let noise: f64 = (0..=i).map(|j| l[i * d + j] * z[j]).sum();
                self.anchor(c)[i] + offset[i] + noise
            })
            .collect()
    }

    /// One detection of the given kind for class `c`.
    pub fn detection(&mut self, c: usize, truth: DetectionType) -> SyntheticDetection {
        let d = self.dim();
        let logits: Vec<f64> = match truth {
            DetectionType::Correct => self.correct_logits(c),
            DetectionType::Misclassified => {
                let other = (c + 1 + self.rng.random_range(0..self.classes - 1)) % self.classes;
                let (a, b) = (self.anchor(c), self.anchor(other));
                (0..d)
                    .map(|j| 0.55 * a[j] + 0.45 * b[j] + 1.5 * normal(&mut self.rng))
                    .collect()
            }
            DetectionType::OpenSet => {
                // An unknown object that resembles class c: a class-c logit vector, less confident
                // (shrunk towards 0) and noisier. Some are indistinguishable from class c.
                let base = self.correct_logits(c);
                let shrink = self.rng.random_range(0.55..1.0);
                base.iter()
                    .map(|v| shrink * v + 0.7 * normal(&mut self.rng))
                    .collect()
            }
            DetectionType::Background => {
                let a = self.anchor(d - 1);
                (0..d)
                    .map(|j| 0.8 * a[j] + 2.0 * normal(&mut self.rng))
                    .collect()
            }
        };
        let known = &logits[..self.classes];
        let label = known
            .iter()
            .enumerate()
            .fold(0, |b, (j, v)| if *v > known[b] { j } else { b });
        let m = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = logits.iter().map(|v| (v - m).exp()).sum();
        SyntheticDetection {
            logits: logits.iter().map(|&v| v as f32).collect(),
            label: label as u32,
            score: ((logits[label] - m).exp() / z) as f32,
            truth,
        }
    }

    /// A frame's detections: mostly correct, some misclassified, open-set and background.
    pub fn frame(&mut self, n: usize) -> Vec<SyntheticDetection> {
        (0..n)
            .map(|_| {
                let c = self.rng.random_range(0..self.classes);
                let t = match self.rng.random_range(0..20) {
                    0..=13 => DetectionType::Correct,
                    14..=15 => DetectionType::Misclassified,
                    16..=18 => DetectionType::OpenSet,
                    _ => DetectionType::Background,
                };
                self.detection(c, t)
            })
            .collect()
    }

    /// A training set: `per_class` correct detections of every class with IoUs in [0.5, 1).
    pub fn training_set(&mut self, per_class: usize) -> Detections {
        let mut rows = Vec::new();
        let (mut labels, mut scores, mut ious) = (Vec::new(), Vec::new(), Vec::new());
        for c in 0..self.classes {
            for _ in 0..per_class {
                let det = self.detection(c, DetectionType::Correct);
                rows.push(det.logits.iter().map(|&v| v as f64).collect());
                labels.push(c);
                scores.push(det.score as f64);
                ious.push(0.5 + 0.5 * self.rng.random::<f64>());
            }
        }
        Detections::from_rows(
            "synthetic-train",
            &rows,
            Some(labels),
            None,
            Some(scores),
            Some(ious),
        )
        .expect("well-formed by construction")
    }

    /// An evaluation set with `per_type[t]` detections of type t per class (background: total).
    pub fn evaluation_set(&mut self, name: &str, per_type: [usize; 4]) -> Detections {
        let mut rows = Vec::new();
        let (mut types, mut scores) = (Vec::new(), Vec::new());
        let kinds = [
            DetectionType::Correct,
            DetectionType::Misclassified,
            DetectionType::OpenSet,
        ];
        for (t, &kind) in kinds.iter().enumerate() {
            for c in 0..self.classes {
                for _ in 0..per_type[t] {
                    let det = self.detection(c, kind);
                    rows.push(det.logits.iter().map(|&v| v as f64).collect());
                    types.push(kind);
                    scores.push(det.score as f64);
                }
            }
        }
        for _ in 0..per_type[3] {
            let det = self.detection(0, DetectionType::Background);
            rows.push(det.logits.iter().map(|&v| v as f64).collect());
            types.push(DetectionType::Background);
            scores.push(det.score as f64);
        }
        let ious = vec![0.5; rows.len()];
        Detections::from_rows(name, &rows, None, Some(types), Some(scores), Some(ious))
            .expect("well-formed by construction")
    }
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_and_shaped() {
        let (mut a, mut b) = (World::new(4, 1), World::new(4, 1));
        assert_eq!(a.frame(10), b.frame(10));
        let t = a.training_set(5);
        assert_eq!((t.len(), t.dim), (20, 5));
        let v = a.evaluation_set("v", [2, 1, 1, 3]);
        assert_eq!(v.len(), 4 * 4 + 3);
    }

    #[test]
    fn correct_detections_predict_their_class_mostly() {
        let mut w = World::new(5, 2);
        let hits = (0..500)
            .filter(|i| w.detection(i % 5, DetectionType::Correct).label as usize == i % 5)
            .count();
        assert!(hits > 450, "{hits}");
    }
}

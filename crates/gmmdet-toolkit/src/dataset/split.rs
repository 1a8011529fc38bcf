//! The paper's open-set dataset method: training and validation keep only images without any
//! unknown-class object (ignored / crowd / difficult ones included); the test set stays whole.
//! Reported per known class: the share of its instances that survive, flagged below
//! |K_K| / |K| as the paper recommends.

use serde::Serialize;

use super::GroundTruth;

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ClassKept {
    pub class: String,
    pub instances: usize,
    pub kept: usize,
    pub ratio: f64,
    /// Kept ratio below |K_K| / |K|.
    pub below_recommended: bool,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SplitReport {
    pub images: usize,
    pub kept_images: usize,
    pub recommended_ratio: f64,
    pub classes: Vec<ClassKept>,
}

/// Ids of the images with no object of class >= `known`, and the per-class report.
pub fn known_only(gt: &GroundTruth, known: usize) -> (Vec<u64>, SplitReport) {
    let mut instances = vec![0usize; known];
    let mut kept = vec![0usize; known];
    let mut ids = Vec::new();
    for im in &gt.images {
        let clean = im.objects.iter().all(|o| o.class < known);
        for o in im.objects.iter().filter(|o| o.class < known) {
            instances[o.class] += 1;
            kept[o.class] += clean as usize;
        }
        if clean {
            ids.push(im.id);
        }
    }
    let recommended = known as f64 / gt.classes.len() as f64;
    let classes = (0..known)
        .map(|c| {
            let ratio = if instances[c] == 0 {
                0.0
            } else {
                kept[c] as f64 / instances[c] as f64
            };
            ClassKept {
                class: gt.classes[c].clone(),
                instances: instances[c],
                kept: kept[c],
                ratio,
                below_recommended: ratio < recommended,
            }
        })
        .collect();
    let report = SplitReport {
        images: gt.images.len(),
        kept_images: ids.len(),
        recommended_ratio: recommended,
        classes,
    };
    (ids, report)
}

/// A seeded split of `ids` into (train, val) with `val_fraction` of them (rounded) in val.
pub fn train_val(ids: &[u64], val_fraction: f64, seed: u64) -> (Vec<u64>, Vec<u64>) {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let mut shuffled = ids.to_vec();
    shuffled.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    let n_val = (val_fraction * ids.len() as f64).round() as usize;
    let (val, train) = shuffled.split_at(n_val.min(ids.len()));
    let (mut train, mut val) = (train.to_vec(), val.to_vec());
    train.sort_unstable();
    val.sort_unstable();
    (train, val)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Image, Object};

    fn o(class: usize, ignore: bool) -> Object {
        Object {
            bbox: [0.0, 0.0, 1.0, 1.0],
            class,
            ignore,
        }
    }

    #[test]
    fn images_with_any_unknown_object_go_and_ratios_are_reported() {
        // Classes a, b known (2 of 4: recommended ratio 0.5); c, d unknown.
        let gt = GroundTruth {
            classes: ["a", "b", "c", "d"].map(String::from).to_vec(),
            class_ids: vec![1, 2, 3, 4],
            images: vec![
                Image {
                    id: 1,
                    file_name: String::new(),
                    objects: vec![o(0, false), o(1, false)],
                },
                Image {
                    id: 2,
                    file_name: String::new(),
                    objects: vec![o(0, false), o(2, true)],
                }, // a crowd of c still counts
                Image {
                    id: 3,
                    file_name: String::new(),
                    objects: vec![o(1, false), o(3, false)],
                },
                Image {
                    id: 4,
                    file_name: String::new(),
                    objects: vec![],
                },
                Image {
                    id: 5,
                    file_name: String::new(),
                    objects: vec![o(1, false)],
                },
            ],
        };
        let (ids, r) = known_only(&gt, 2);
        assert_eq!(ids, vec![1, 4, 5]);
        assert_eq!((r.images, r.kept_images, r.recommended_ratio), (5, 3, 0.5));
        assert_eq!((r.classes[0].instances, r.classes[0].kept), (2, 1));
        assert_eq!((r.classes[1].instances, r.classes[1].kept), (3, 2));
        assert!(!r.classes[0].below_recommended, "1/2 is not below 0.5");
        assert!(!r.classes[1].below_recommended);
        // Known = {a}: b is unknown now, so image 1 goes too and a keeps 0 of 2 (< 0.25: flagged).
        let (ids1, r1) = known_only(&gt, 1);
        assert_eq!(ids1, vec![4]);
        assert_eq!(r1.classes[0].ratio, 0.0);
        assert!(r1.classes[0].below_recommended);
    }

    #[test]
    fn the_train_val_split_is_seeded_and_sized() {
        let ids: Vec<u64> = (0..100).collect();
        let (t, v) = train_val(&ids, 0.2, 0);
        assert_eq!((t.len(), v.len()), (80, 20));
        assert_eq!(train_val(&ids, 0.2, 0), (t.clone(), v.clone()));
        assert_ne!(train_val(&ids, 0.2, 1).1, v);
        let mut all: Vec<u64> = t.into_iter().chain(v).collect();
        all.sort_unstable();
        assert_eq!(all, ids, "a partition");
    }
}

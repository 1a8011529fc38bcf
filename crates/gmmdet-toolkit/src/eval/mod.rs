//! Evaluation: how well an uncertainty score separates detections to keep from errors.

pub mod ap;
pub mod associate;
pub mod baselines;
pub mod mean_ap;
pub mod measures;
pub mod plots;
pub mod report;
pub mod roc;

pub use roc::{auroc, roc_curve, threshold_for_tpr, Roc, RocError};

/// Positions of `items` grouped by image id, each group in input order (so stable sorts on a
/// group break ties as they would on the whole list). One pass instead of a scan per image.
pub(crate) fn by_image<T>(
    items: &[T],
    image_of: impl Fn(&T) -> u64,
) -> std::collections::HashMap<u64, Vec<usize>> {
    let mut map: std::collections::HashMap<u64, Vec<usize>> = std::collections::HashMap::new();
    for (i, t) in items.iter().enumerate() {
        map.entry(image_of(t)).or_default().push(i);
    }
    map
}

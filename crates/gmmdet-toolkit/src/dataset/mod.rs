//! Ground truth of labelled datasets, in one shape for association and splitting.

pub mod coco;
pub mod split;
pub mod voc;

/// A labelled object. Boxes are `[x1, y1, x2, y2]` in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    pub bbox: [f64; 4],
    /// Position in the dataset's class order (known classes first: index < number known).
    pub class: usize,
    /// COCO `iscrowd`, VOC `difficult`: never matched, but detections on them are not errors.
    pub ignore: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub id: u64,
    pub file_name: String,
    pub objects: Vec<Object>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Class names in the dataset's order.
    pub classes: Vec<String>,
    /// The dataset's own id of each class (COCO `category_id`), same order.
    pub class_ids: Vec<u64>,
    pub images: Vec<Image>,
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{}: {source}", file.display())]
    Io {
        file: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}", file.display())]
    Format {
        file: std::path::PathBuf,
        message: String,
    },
}

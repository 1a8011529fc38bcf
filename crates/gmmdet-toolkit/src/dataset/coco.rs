//! COCO instances JSON (`images`, `annotations`, `categories`). Class order is the order of
//! `categories` in the file; boxes `[x, y, w, h]` become `[x1, y1, x2, y2]`; `iscrowd` objects
//! are ignored ones.

use std::collections::HashMap;
use std::path::Path;

use serde::Deserialize;

use super::{DatasetError, GroundTruth, Image, Object};

#[derive(Deserialize)]
pub(crate) struct RawImage {
    pub id: u64,
    #[serde(default)]
    pub file_name: String,
}

#[derive(Deserialize)]
pub(crate) struct RawAnnotation {
    pub image_id: u64,
    pub category_id: u64,
    pub bbox: [f64; 4],
    #[serde(default)]
    pub iscrowd: u8,
}

#[derive(Deserialize)]
pub(crate) struct RawCategory {
    pub id: u64,
    pub name: String,
}

#[derive(Deserialize)]
pub(crate) struct RawCoco {
    pub images: Vec<RawImage>,
    pub annotations: Vec<RawAnnotation>,
    pub categories: Vec<RawCategory>,
}

pub fn load(path: &Path) -> Result<GroundTruth, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
        file: path.to_owned(),
        source,
    })?;
    parse(path, &bytes)
}

/// Parses instances JSON already read; `path` only names the source in errors.
pub fn parse(path: &Path, bytes: &[u8]) -> Result<GroundTruth, DatasetError> {
    let raw: RawCoco = serde_json::from_slice(bytes).map_err(|e| DatasetError::Format {
        file: path.to_owned(),
        message: format!("not COCO instances JSON: {e}"),
    })?;
    from_raw(path, raw)
}

pub(crate) fn from_raw(path: &Path, raw: RawCoco) -> Result<GroundTruth, DatasetError> {
    let err = |message: String| DatasetError::Format {
        file: path.to_owned(),
        message,
    };
    let class_of: HashMap<u64, usize> = raw
        .categories
        .iter()
        .enumerate()
        .map(|(i, c)| (c.id, i))
        .collect();
    if class_of.len() != raw.categories.len() {
        return Err(err("duplicate category ids".into()));
    }
    let mut index: HashMap<u64, usize> = HashMap::new();
    let mut images: Vec<Image> = Vec::with_capacity(raw.images.len());
    for im in raw.images {
        if index.insert(im.id, images.len()).is_some() {
            return Err(err(format!("image id {} appears twice", im.id)));
        }
        images.push(Image {
            id: im.id,
            file_name: im.file_name,
            objects: Vec::new(),
        });
    }
    for (k, a) in raw.annotations.iter().enumerate() {
        let &class = class_of.get(&a.category_id).ok_or_else(|| {
            err(format!(
                "annotation {k}: unknown category_id {}",
                a.category_id
            ))
        })?;
        let &i = index
            .get(&a.image_id)
            .ok_or_else(|| err(format!("annotation {k}: unknown image_id {}", a.image_id)))?;
        let [x, y, w, h] = a.bbox;
        if !(x.is_finite() && y.is_finite() && w >= 0.0 && h >= 0.0) {
            return Err(err(format!("annotation {k}: bad bbox {:?}", a.bbox)));
        }
        images[i].objects.push(Object {
            bbox: [x, y, x + w, y + h],
            class,
            ignore: a.iscrowd != 0,
        });
    }
    Ok(GroundTruth {
        class_ids: raw.categories.iter().map(|c| c.id).collect(),
        classes: raw.categories.into_iter().map(|c| c.name).collect(),
        images,
    })
}

//! Detection files with logits, in either form: COCO results JSON (an array of objects with
//! image_id, category_id, bbox [x, y, w, h], score, logits) or the authors' raw form (an object
//! from image id, file name or VOC id to rows [logits..., x1, y1, x2, y2, score]; the predicted
//! class is the argmax over the known-class logits).
//!
//! Invariant: every detection returned lies on an image of the ground truth and has finite
//! logits, all of one length; detections on other images are counted, not returned.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::dataset::GroundTruth;

/// One detection of the detector, `[x1, y1, x2, y2]` box.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    pub image_id: u64,
    pub bbox: [f64; 4],
    pub score: f64,
    /// Predicted class (index in the dataset's class order).
    pub label: usize,
    pub logits: Vec<f64>,
}

/// Why a detection file cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum DetectionsError {
    #[error("reading {}: {message}", file.display())]
    Io { file: PathBuf, message: String },
    #[error("{}: not JSON: {message}", file.display())]
    NotJson { file: PathBuf, message: String },
    #[error("{}: image {key:?}: not a list of rows", file.display())]
    NotRows { file: PathBuf, key: String },
    #[error("{}: image {key:?}, row {row}: expected {expected} finite numbers (logits, x1, y1, x2, y2, score)", file.display())]
    BadRow {
        file: PathBuf,
        key: String,
        row: usize,
        expected: usize,
    },
    #[error("{}: not a COCO results JSON array with logits: {message}", file.display())]
    NotCocoResults { file: PathBuf, message: String },
    #[error("{}: detection {index}: unknown category_id {category_id}", file.display())]
    UnknownCategory {
        file: PathBuf,
        index: usize,
        category_id: u64,
    },
    #[error("{}: detection {index}: logits must be {dim} finite values, got {got}", file.display())]
    BadLogits {
        file: PathBuf,
        index: usize,
        dim: usize,
        got: usize,
    },
}

/// The detections on images of `gt`, and how many were on other images (skipped: a detector run
/// over a whole pool, ground truth of one split). `known`: the known classes, the first of the
/// ground truth's order (the raw form's predicted class is the argmax over them).
pub fn load(
    file: &Path,
    gt: &GroundTruth,
    known: usize,
) -> Result<(Vec<Detection>, usize), DetectionsError> {
    let text = std::fs::read(file).map_err(|e| DetectionsError::Io {
        file: file.to_path_buf(),
        message: e.to_string(),
    })?;
    parse(&text, file, gt, known)
}

/// [`load`] on the file's bytes; `file` names it in errors.
pub fn parse(
    text: &[u8],
    file: &Path,
    gt: &GroundTruth,
    known: usize,
) -> Result<(Vec<Detection>, usize), DetectionsError> {
    let v: serde_json::Value =
        serde_json::from_slice(text).map_err(|e| DetectionsError::NotJson {
            file: file.to_path_buf(),
            message: e.to_string(),
        })?;
    match v {
        serde_json::Value::Object(m) => raw_form(&m, gt, known, file),
        v => coco_results(v, gt, file),
    }
}

#[derive(Deserialize)]
struct CocoResult {
    image_id: u64,
    category_id: u64,
    bbox: [f64; 4],
    score: f64,
    logits: Vec<f64>,
}

/// The raw form's image keys: each image's id, file name and file stem (a VOC id).
fn image_keys(gt: &GroundTruth) -> HashMap<String, u64> {
    let mut by_key = HashMap::new();
    for im in &gt.images {
        by_key.insert(im.id.to_string(), im.id);
        by_key.insert(im.file_name.clone(), im.id);
        if let Some(stem) = Path::new(&im.file_name)
            .file_stem()
            .and_then(|s| s.to_str())
        {
            by_key.insert(stem.to_string(), im.id);
        }
    }
    by_key
}

/// The authors' raw form: image key -> rows `[logits..., x1, y1, x2, y2, score]`.
fn raw_form(
    v: &serde_json::Map<String, serde_json::Value>,
    gt: &GroundTruth,
    known: usize,
    file: &Path,
) -> Result<(Vec<Detection>, usize), DetectionsError> {
    let by_key = image_keys(gt);
    let (mut dets, mut elsewhere, mut width) = (Vec::new(), 0, None);
    for (key, rows) in v {
        let rows = rows.as_array().ok_or_else(|| DetectionsError::NotRows {
            file: file.to_path_buf(),
            key: key.clone(),
        })?;
        let Some(&image_id) = by_key.get(key) else {
            elsewhere += rows.len();
            continue;
        };
        for (r, row) in rows.iter().enumerate() {
            let vals: Vec<f64> = row
                .as_array()
                .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                .unwrap_or_default();
            let w = *width.get_or_insert(vals.len());
            if vals.len() != w || w < 5 + known || vals.iter().any(|x| !x.is_finite()) {
                return Err(DetectionsError::BadRow {
                    file: file.to_path_buf(),
                    key: key.clone(),
                    row: r,
                    expected: w.max(5 + known),
                });
            }
            dets.push(raw_row(image_id, vals, known));
        }
    }
    Ok((dets, elsewhere))
}

/// One checked raw row (`vals.len() >= 5 + known`, all finite) as a detection.
fn raw_row(image_id: u64, mut vals: Vec<f64>, known: usize) -> Detection {
    let d = vals.len() - 5;
    let tail: [f64; 5] = vals[d..].try_into().expect("five trailing values");
    vals.truncate(d);
    let label = (0..known).fold(0, |b, j| if vals[j] > vals[b] { j } else { b });
    Detection {
        image_id,
        bbox: [tail[0], tail[1], tail[2], tail[3]],
        score: tail[4],
        label,
        logits: vals,
    }
}

/// COCO results with logits.
fn coco_results(
    v: serde_json::Value,
    gt: &GroundTruth,
    file: &Path,
) -> Result<(Vec<Detection>, usize), DetectionsError> {
    let raw: Vec<CocoResult> =
        serde_json::from_value(v).map_err(|e| DetectionsError::NotCocoResults {
            file: file.to_path_buf(),
            message: e.to_string(),
        })?;
    // COCO results name categories by id; classes are positions in the ground truth's order.
    let class_of: HashMap<u64, usize> = gt
        .class_ids
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i))
        .collect();
    let images: HashSet<u64> = gt.images.iter().map(|i| i.id).collect();
    let dim = raw.first().map_or(0, |d| d.logits.len());
    let (mut dets, mut elsewhere) = (Vec::with_capacity(raw.len()), 0);
    for (k, d) in raw.into_iter().enumerate() {
        let Some(&label) = class_of.get(&d.category_id) else {
            return Err(DetectionsError::UnknownCategory {
                file: file.to_path_buf(),
                index: k,
                category_id: d.category_id,
            });
        };
        if !images.contains(&d.image_id) {
            // Detections run over a whole pool, ground truth of one split: not an error.
            elsewhere += 1;
            continue;
        }
        if d.logits.len() != dim || dim == 0 || d.logits.iter().any(|v| !v.is_finite()) {
            return Err(DetectionsError::BadLogits {
                file: file.to_path_buf(),
                index: k,
                dim,
                got: d.logits.len(),
            });
        }
        let [x, y, w, h] = d.bbox;
        dets.push(Detection {
            image_id: d.image_id,
            bbox: [x, y, x + w, y + h],
            score: d.score,
            label,
            logits: d.logits,
        });
    }
    Ok((dets, elsewhere))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Image;

    /// Two classes (COCO ids 7 and 9), images 1 (`a.jpg`) and 2 (`b.jpg`).
    fn gt() -> GroundTruth {
        let image = |id, name: &str| Image {
            id,
            file_name: name.into(),
            objects: vec![],
        };
        GroundTruth {
            classes: vec!["cat".into(), "dog".into()],
            class_ids: vec![7, 9],
            images: vec![image(1, "a.jpg"), image(2, "b.jpg")],
        }
    }

    fn parse_str(text: &str) -> Result<(Vec<Detection>, usize), DetectionsError> {
        parse(text.as_bytes(), Path::new("d.json"), &gt(), 2)
    }

    #[test]
    fn coco_results_boxes_become_corners_and_categories_positions() {
        let (d, elsewhere) = parse_str(
            r#"[{"image_id": 1, "category_id": 9, "bbox": [1, 2, 3, 4], "score": 0.5, "logits": [0, 1, 2]},
                {"image_id": 5, "category_id": 7, "bbox": [0, 0, 1, 1], "score": 0.1, "logits": [0, 1, 2]}]"#,
        )
        .unwrap();
        assert_eq!(elsewhere, 1, "image 5 is not in the ground truth");
        assert_eq!(
            d,
            vec![Detection {
                image_id: 1,
                bbox: [1.0, 2.0, 4.0, 6.0],
                score: 0.5,
                label: 1,
                logits: vec![0.0, 1.0, 2.0],
            }]
        );
    }

    #[test]
    fn raw_rows_by_id_name_or_stem_label_by_known_argmax() {
        let (mut d, elsewhere) = parse_str(
            r#"{"1": [[3, 1, 9, 10, 20, 30, 40, 0.7]], "b": [[0, 2, 0, 1, 1, 2, 2, 0.2]], "zz": [[0, 0, 0, 0, 0, 0, 0, 0]]}"#,
        )
        .unwrap();
        d.sort_by_key(|x| x.image_id);
        assert_eq!(elsewhere, 1);
        assert_eq!(
            (d[0].image_id, d[0].label),
            (1, 0),
            "the background logit 9 is not known"
        );
        assert_eq!(d[0].bbox, [10.0, 20.0, 30.0, 40.0]);
        assert_eq!(
            (d[0].score, d[0].logits.clone()),
            (0.7, vec![3.0, 1.0, 9.0])
        );
        assert_eq!((d[1].image_id, d[1].label), (2, 1));
    }

    #[test]
    fn errors_name_the_file_and_the_place() {
        let e = parse_str(
            r#"[{"image_id": 1, "category_id": 99, "bbox": [0, 0, 1, 1], "score": 0.5, "logits": [1]}]"#,
        );
        assert!(matches!(
            e,
            Err(DetectionsError::UnknownCategory {
                index: 0,
                category_id: 99,
                ..
            })
        ));
        let e = parse_str(
            r#"[{"image_id": 1, "category_id": 7, "bbox": [0, 0, 1, 1], "score": 0.5, "logits": [1, null]}]"#,
        );
        assert!(matches!(e, Err(DetectionsError::NotCocoResults { .. })));
        let e = parse_str(r#"{"a": [[1, 2, 0, 0, 1, 1, 0.5], [1, 2, 0, 0, 1, 1]]}"#).unwrap_err();
        assert_eq!(
            e.to_string(),
            "d.json: image \"a\", row 1: expected 7 finite numbers (logits, x1, y1, x2, y2, score)"
        );
        let e = parse_str(r#"{"a": 3}"#).unwrap_err();
        assert!(matches!(e, DetectionsError::NotRows { .. }));
        assert!(matches!(
            parse_str("{"),
            Err(DetectionsError::NotJson { .. })
        ));
    }
}

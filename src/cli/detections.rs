//! Detection files with logits, in either form: COCO results JSON (an array of objects with
//! image_id, category_id, bbox [x, y, w, h], score, logits) or the authors' raw form (an object
//! from image id, file name or VOC id to rows [logits..., x1, y1, x2, y2, score]; the predicted
//! class is the argmax over the known-class logits).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context};
use gmmdet::dataset::GroundTruth;
use gmmdet::eval::associate::Detection;
use serde::Deserialize;

/// The detections on images of `gt`, and how many were on other images (skipped: a detector run
/// over a whole pool, ground truth of one split).
pub fn load(
    file: &Path,
    gt: &GroundTruth,
    known: usize,
) -> anyhow::Result<(Vec<Detection>, usize)> {
    let text = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
    let v: serde_json::Value =
        serde_json::from_slice(&text).with_context(|| format!("{}: not JSON", file.display()))?;
    match v {
        serde_json::Value::Object(m) => raw_form(&m, gt, known, file),
        v => coco_results(v, gt, file),
    }
}

#[derive(Deserialize)]
struct RawDetection {
    image_id: u64,
    category_id: u64,
    bbox: [f64; 4],
    score: f64,
    logits: Vec<f64>,
}

/// The authors' raw form: image key -> rows `[logits..., x1, y1, x2, y2, score]`.
fn raw_form(
    v: &serde_json::Map<String, serde_json::Value>,
    gt: &gmmdet::dataset::GroundTruth,
    known: usize,
    file: &std::path::Path,
) -> anyhow::Result<(Vec<Detection>, usize)> {
    let mut by_key: HashMap<String, u64> = HashMap::new();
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
    let (mut dets, mut elsewhere, mut width) = (Vec::new(), 0, None);
    for (key, rows) in v {
        let rows = rows
            .as_array()
            .with_context(|| format!("{}: image {key:?}: not a list of rows", file.display()))?;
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
                bail!("{}: image {key:?}, row {r}: expected {} finite numbers (logits, x1, y1, x2, y2, score)", file.display(), w.max(5 + known));
            }
            let d = w - 5;
            let logits = vals[..d].to_vec();
            let label = (0..known).fold(0, |b, j| if logits[j] > logits[b] { j } else { b });
            dets.push(Detection {
                image_id,
                bbox: [vals[d], vals[d + 1], vals[d + 2], vals[d + 3]],
                score: vals[d + 4],
                label,
                logits,
            });
        }
    }
    Ok((dets, elsewhere))
}

/// COCO results with logits.
fn coco_results(
    v: serde_json::Value,
    gt: &gmmdet::dataset::GroundTruth,
    file: &std::path::Path,
) -> anyhow::Result<(Vec<Detection>, usize)> {
    let raw: Vec<RawDetection> = serde_json::from_value(v).with_context(|| {
        format!(
            "{}: not a COCO results JSON array with logits",
            file.display()
        )
    })?;
    // COCO results name categories by id; classes are positions in the ground truth's order.
    let class_of: HashMap<u64, usize> = gt
        .class_ids
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i))
        .collect();
    let images: std::collections::HashSet<u64> = gt.images.iter().map(|i| i.id).collect();
    let dim = raw.first().map_or(0, |d| d.logits.len());
    let (mut dets, mut elsewhere) = (Vec::with_capacity(raw.len()), 0);
    for (k, d) in raw.into_iter().enumerate() {
        let Some(&label) = class_of.get(&d.category_id) else {
            bail!(
                "{}: detection {k}: unknown category_id {}",
                file.display(),
                d.category_id
            )
        };
        if !images.contains(&d.image_id) {
            // Detections run over a whole pool, ground truth of one split: not an error.
            elsewhere += 1;
            continue;
        }
        if d.logits.len() != dim || dim == 0 || d.logits.iter().any(|v| !v.is_finite()) {
            bail!(
                "{}: detection {k}: logits must be {dim} finite values, got {}",
                file.display(),
                d.logits.len()
            );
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

//! `gmmdet associate`

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use gmmdet::dataset::{coco, voc};
use gmmdet::eval::associate::{associate_eval, associate_train, AssociateSettings, Detection};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Mode {
    /// Correct detections with labels and IoUs: the input of `gmmdet fit --train`.
    Train,
    /// Every kept detection with its type 0-3: the input of `fit --val`, `calibrate`, `eval`.
    Eval,
}

#[derive(clap::Args)]
pub struct Args {
    /// Ground truth: COCO instances JSON (class order = its `categories` order).
    #[arg(
        long,
        conflicts_with = "voc_root",
        required_unless_present = "voc_root"
    )]
    gt: Option<PathBuf>,
    /// Ground truth: a Pascal VOC root (Annotations XML), with --image-set.
    #[arg(long)]
    voc_root: Option<PathBuf>,
    /// The VOC image set (ImageSets/Main/<set>.txt).
    #[arg(long, default_value = "test")]
    image_set: String,
    /// Detections: COCO results JSON with a "logits" array per detection, or the authors' raw
    /// form, an object from image (id, file name or VOC id) to rows [logits..., x1, y1, x2, y2, score].
    #[arg(long)]
    detections: PathBuf,
    /// Known classes: the first N of the class order; the rest are unknown.
    #[arg(long)]
    known: usize,
    #[arg(long, value_enum)]
    mode: Mode,
    /// Where to write the associated detections (the authors' JSON format).
    #[arg(long)]
    out: PathBuf,
    /// Detections scoring below this are not valid detections.
    #[arg(long, default_value_t = 0.2)]
    score_thresh: f64,
    /// IoU needed to match an object.
    #[arg(long, default_value_t = 0.5)]
    iou_thresh: f64,
    /// Use the authors' +1 pixel IoU convention ((x2 - x1 + 1)(y2 - y1 + 1)); COCO uses none.
    #[arg(long)]
    iou_plus_one: bool,
}

#[derive(Deserialize)]
struct RawDetection {
    image_id: u64,
    category_id: u64,
    bbox: [f64; 4],
    score: f64,
    logits: Vec<f64>,
}

#[derive(Serialize)]
struct Out {
    logits: Vec<Vec<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    labels: Option<Vec<usize>>,
    #[serde(rename = "type", skip_serializing_if = "Option::is_none")]
    types: Option<Vec<u8>>,
    scores: Vec<f64>,
    ious: Vec<f64>,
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
        if let Some(stem) = std::path::Path::new(&im.file_name)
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

pub fn run(a: Args) -> anyhow::Result<()> {
    let (gt, source) = match (&a.gt, &a.voc_root) {
        (Some(g), _) => (coco::load(g)?, g.clone()),
        (None, Some(root)) => (voc::load(root, &a.image_set)?, root.clone()),
        (None, None) => unreachable!("clap requires one"),
    };
    anyhow::ensure!(
        a.known >= 1 && a.known <= gt.classes.len(),
        "--known {} but {} has {} classes",
        a.known,
        source.display(),
        gt.classes.len()
    );
    let text = std::fs::read(&a.detections)
        .with_context(|| format!("reading {}", a.detections.display()))?;
    let v: serde_json::Value = serde_json::from_slice(&text)
        .with_context(|| format!("{}: not JSON", a.detections.display()))?;
    let (dets, elsewhere) = match v {
        serde_json::Value::Object(m) => raw_form(&m, &gt, a.known, &a.detections)?,
        v => coco_results(v, &gt, &a.detections)?,
    };
    if elsewhere > 0 {
        println!(
            "{elsewhere} detections on images not in {} skipped",
            source.display()
        );
    }
    let s = AssociateSettings {
        known: a.known,
        score_thresh: a.score_thresh,
        iou_thresh: a.iou_thresh,
        plus_one: a.iou_plus_one,
    };
    let out = match a.mode {
        Mode::Train => {
            let kept = associate_train(&gt, &dets, &s);
            Out {
                logits: kept.iter().map(|&(i, _)| dets[i].logits.clone()).collect(),
                labels: Some(kept.iter().map(|&(i, _)| dets[i].label).collect()),
                types: None,
                scores: kept.iter().map(|&(i, _)| dets[i].score).collect(),
                ious: kept.iter().map(|&(_, u)| u).collect(),
            }
        }
        Mode::Eval => {
            let kept = associate_eval(&gt, &dets, &s);
            let mut counts = [0usize; 4];
            for k in &kept {
                counts[k.kind as usize] += 1;
            }
            println!(
                "types: {} correct, {} misclassified, {} open-set, {} background",
                counts[0], counts[1], counts[2], counts[3]
            );
            Out {
                logits: kept
                    .iter()
                    .map(|k| dets[k.detection].logits.clone())
                    .collect(),
                labels: Some(kept.iter().map(|k| dets[k.detection].label).collect()),
                types: Some(kept.iter().map(|k| k.kind as u8).collect()),
                scores: kept.iter().map(|k| dets[k.detection].score).collect(),
                ious: kept.iter().map(|k| k.iou).collect(),
            }
        }
    };
    let file =
        std::fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    serde_json::to_writer(std::io::BufWriter::new(file), &out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "wrote {} detections to {}",
        out.logits.len(),
        a.out.display()
    );
    Ok(())
}

//! `gmmdet associate`

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use gmmdet::dataset::coco;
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
    #[arg(long)]
    gt: PathBuf,
    /// Detections: COCO results JSON with a "logits" array per detection.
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

pub fn run(a: Args) -> anyhow::Result<()> {
    let gt = coco::load(&a.gt)?;
    anyhow::ensure!(
        a.known >= 1 && a.known <= gt.classes.len(),
        "--known {} but {} has {} classes",
        a.known,
        a.gt.display(),
        gt.classes.len()
    );
    let text = std::fs::read(&a.detections)
        .with_context(|| format!("reading {}", a.detections.display()))?;
    let raw: Vec<RawDetection> = serde_json::from_slice(&text).with_context(|| {
        format!(
            "{}: not a COCO results JSON array with logits",
            a.detections.display()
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
    let mut dets = Vec::with_capacity(raw.len());
    let mut elsewhere = 0usize;
    for (k, d) in raw.into_iter().enumerate() {
        let where_ = || format!("{}: detection {k}", a.detections.display());
        let Some(&label) = class_of.get(&d.category_id) else {
            bail!("{}: unknown category_id {}", where_(), d.category_id)
        };
        if !images.contains(&d.image_id) {
            // Detections run over a whole pool, ground truth of one split: not an error.
            elsewhere += 1;
            continue;
        }
        if d.logits.len() != dim || dim == 0 || d.logits.iter().any(|v| !v.is_finite()) {
            bail!(
                "{}: logits must be {dim} finite values, got {}",
                where_(),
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
    if elsewhere > 0 {
        println!(
            "{elsewhere} detections on images not in {} skipped",
            a.gt.display()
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

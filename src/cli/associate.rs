//! `gmmdet associate`

use std::path::PathBuf;

use anyhow::Context;
use gmmdet_core::kernel::MAX_DIM;
use gmmdet_core::output::OutputFile;
use gmmdet_toolkit::dataset::{coco, voc};
use gmmdet_toolkit::eval::associate::{associate_eval, associate_train, AssociateSettings};
use serde::Serialize;

use super::value::{count, unit_interval};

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
    /// Known classes: the first N of the class order; the rest are unknown. At most 4096 (the
    /// scorer's logit dimension limit).
    #[arg(long, allow_negative_numbers = true, value_parser = count(1, MAX_DIM as u64))]
    known: usize,
    #[arg(long, value_enum)]
    mode: Mode,
    /// Where to write the associated detections (the authors' JSON format); replaced atomically.
    #[arg(long)]
    out: PathBuf,
    /// Detections scoring below this are not valid detections; in [0, 1].
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.2, value_parser = unit_interval)]
    score_thresh: f64,
    /// IoU needed to match an object; in [0, 1].
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.5, value_parser = unit_interval)]
    iou_thresh: f64,
    /// Use the authors' +1 pixel IoU convention ((x2 - x1 + 1)(y2 - y1 + 1)); COCO uses none.
    #[arg(long)]
    iou_plus_one: bool,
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
    let image_set = a
        .voc_root
        .as_ref()
        .map(|r| voc::image_set_file(r, &a.image_set));
    let inputs: Vec<&std::path::Path> = [a.gt.as_deref(), image_set.as_deref()]
        .into_iter()
        .flatten()
        .chain([a.detections.as_path()])
        .collect();
    let file = OutputFile::check(&a.out, &inputs).context("--out")?;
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
    let (dets, elsewhere) = gmmdet_toolkit::data::detections::load(&a.detections, &gt, a.known)?;
    if elsewhere > 0 {
        out!(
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
            out!(
                "types: {} correct, {} misclassified, {} open-set, {} background",
                counts[0],
                counts[1],
                counts[2],
                counts[3]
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
    file.write_with(|w| Ok(serde_json::to_writer(w, &out)?))?;
    out!(
        "wrote {} detections to {}",
        out.logits.len(),
        a.out.display()
    );
    Ok(())
}

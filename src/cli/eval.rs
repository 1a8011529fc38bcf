//! `gmmdet eval`

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use gmmdet::data::{scores_of, DetectionType, Detections};
use gmmdet::eval::measures::{self, Measure, Spherical};
use gmmdet::eval::plots::Figures;
use gmmdet::eval::report::{report, MeasureReport, OSR_TARGETS};
use gmmdet::output::OutputFile;
use gmmdet::{Model, Scorer, Verdict};

#[derive(clap::Args)]
pub struct Args {
    /// Model file.
    #[arg(long)]
    model: PathBuf,
    /// Associated test detections (logits, type; scores for the `score` measure).
    #[arg(long)]
    test: PathBuf,
    /// Associated training detections: enables the `simple` ablation (one spherical Gaussian per class).
    #[arg(long)]
    train: Option<PathBuf>,
    /// Also write the results as JSON (stable keys, ROC curves included); replaced atomically.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Ground truth of the test images, COCO instances JSON: with --detections, reports mAP at
    /// IoU 0.5 over the known classes (COCOeval's AP).
    #[arg(long, requires = "detections", conflicts_with = "voc_root")]
    gt: Option<PathBuf>,
    /// Ground truth of the test images, a Pascal VOC root (VOC2007's 11-point AP).
    #[arg(long, requires = "detections")]
    voc_root: Option<PathBuf>,
    /// The VOC image set of the test images.
    #[arg(long, default_value = "test")]
    image_set: String,
    /// The detector's raw detections on the test images, with logits (COCO results JSON or the
    /// authors' raw form).
    #[arg(long)]
    detections: Option<PathBuf>,
    /// Write the figures here: roc.png (all measures' ROC curves) and accepted.png (accepted
    /// correct detections against accepted open-set errors as the threshold varies); each
    /// replaced atomically.
    #[arg(long)]
    plots: Option<PathBuf>,
}

/// Every file eval reads.
fn inputs(a: &Args) -> Vec<std::path::PathBuf> {
    let image_set = a
        .voc_root
        .as_ref()
        .map(|r| gmmdet::dataset::voc::image_set_file(r, &a.image_set));
    [
        Some(&a.model),
        Some(&a.test),
        a.train.as_ref(),
        a.gt.as_ref(),
    ]
    .into_iter()
    .flatten()
    .cloned()
    .chain(image_set)
    .chain(a.detections.clone())
    .collect()
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let inputs = inputs(&a);
    let inputs: Vec<&std::path::Path> = inputs.iter().map(|p| p.as_path()).collect();
    let json = a
        .json
        .as_ref()
        .map(|p| OutputFile::check(p, &inputs).context("--json"))
        .transpose()?;
    let figures = a
        .plots
        .as_ref()
        .map(|d| Figures::prepare(d, &inputs).context("--plots"))
        .transpose()?;
    let model = Model::load(&a.model)?;
    let head = model.meta().head;
    let test = Detections::load(&a.test).context("reading the test set")?;
    anyhow::ensure!(
        test.dim == model.dim(),
        "{}: logit dimension {} does not match the model's {}",
        test.file.display(),
        test.dim,
        model.dim()
    );
    test.require_finite_logits()?;
    let types = test.require_types()?;
    let n = test.len();

    let mut scores: Vec<(Measure, Vec<f64>)> = Vec::new();
    let mut scorer = Scorer::new(&model)?;
    let x: Vec<f32> = test.logits.iter().map(|&v| v as f32).collect();
    let mut v = vec![Verdict::default(); n];
    scorer.score(&x, &mut v, None)?;
    scores.push((
        Measure::Gmm,
        v.iter().map(|v| v.max_log_likelihood as f64).collect(),
    ));
    let conf = match test.scores.as_deref() {
        Some(s) => {
            test.require_column("scores")?;
            s.to_vec()
        }
        None => (0..n)
            .map(|i| measures::confidence(head, test.row(i)))
            .collect(),
    };
    scores.push((Measure::Score, conf));
    scores.push((
        Measure::Entropy,
        (0..n)
            .map(|i| measures::neg_entropy(head, test.row(i)))
            .collect(),
    ));
    if let Some(train) = &a.train {
        let train = Detections::load(train).context("reading the training set")?;
        anyhow::ensure!(
            train.dim == test.dim,
            "{}: logit dimension {} does not match {}",
            train.file.display(),
            train.dim,
            test.dim
        );
        train.require_finite_logits()?;
        let labels = train.require_labels(model.num_classes())?;
        let s = Spherical::fit(&train, labels, model.num_classes());
        scores.push((
            Measure::Simple,
            (0..n).map(|i| s.score(test.row(i))).collect(),
        ));
    }
    scores.push((
        Measure::Energy,
        (0..n)
            .map(|i| measures::energy(head, test.row(i)))
            .collect(),
    ));
    scores.push((
        Measure::MaxLogit,
        (0..n)
            .map(|i| measures::max_logit(head, test.row(i)))
            .collect(),
    ));

    let mut reports: BTreeMap<&str, MeasureReport> = BTreeMap::new();
    let mut order = Vec::new();
    for (m, s) in &scores {
        let pick = |t| scores_of(s, types, t);
        let (pos, neg) = (pick(DetectionType::Correct), pick(DetectionType::OpenSet));
        if neg.is_empty() {
            bail!(
                "{}: no open-set errors (type 2) to evaluate against",
                test.file.display()
            );
        }
        reports.insert(
            m.key(),
            report(&pos, &neg, &OSR_TARGETS).with_context(|| format!("measure {}", m.key()))?,
        );
        order.push(m.key());
    }
    let r0 = &reports[order[0]];
    out!(
        "{} correct detections (type 0) against {} open-set errors (type 2)",
        r0.positives,
        r0.negatives
    );
    out!(
        "{:<10} {:>7} {:>13} {:>13} {:>13} {:>7}",
        "measure",
        "AUROC",
        "TPR@5%OSR",
        "TPR@10%OSR",
        "TPR@20%OSR",
        "MUE"
    );
    for key in &order {
        let r = &reports[key];
        let t = |k: &str| {
            format!(
                "{:.3} ({:.3})",
                r.tpr_at_osr[k], r.tpr_at_osr_interpolated[k]
            )
        };
        out!(
            "{key:<10} {:>7.4} {:>13} {:>13} {:>13} {:>7.4}",
            r.auroc,
            t("0.05"),
            t("0.1"),
            t("0.2"),
            r.min_uncertainty_error
        );
    }
    out!("TPR at the ROC point nearest each OSR (the authors' rule); interpolated in parentheses.");
    if let Some(figures) = &figures {
        let series: Vec<_> = order.iter().map(|k| (*k, &reports[k])).collect();
        gmmdet::eval::plots::write_figures(figures, &series)?;
        out!(
            "figures: {}, {}",
            figures.roc().display(),
            figures.accepted().display()
        );
    }
    let map = match &a.detections {
        Some(dets) => {
            // The rejection threshold: the model's, else the GMM's ROC point nearest 20% OSR.
            let g = &reports["gmm"];
            let theta = model.threshold().unwrap_or_else(|| {
                g.roc.thresholds[gmmdet::eval::report::nearest_point(&g.roc, 0.2)]
            });
            let m = mean_ap(&model, &a, dets, theta)?;
            out!(
                "mAP@0.5 over the {} known classes: closed-set images {:.4}; all images {:.4} with every detection, {:.4} after rejecting below {theta:.3}",
                model.num_classes(),
                m.closed_set,
                m.open_set,
                m.open_set_after_rejection
            );
            Some(m)
        }
        None => None,
    };
    if let Some(json) = &json {
        let mut v = serde_json::to_value(&reports)?;
        if let Some(m) = map {
            v["map50"] = serde_json::to_value(m)?;
        }
        json.write_with(|w| Ok(serde_json::to_writer_pretty(w, &v)?))?;
    }
    Ok(())
}

#[derive(serde::Serialize)]
struct MeanAp {
    /// The test images without unknown-class objects, every detection (the closed-set test set).
    closed_set: f64,
    /// All test images, every detection.
    open_set: f64,
    /// All test images, the detections GMM-Det accepts.
    open_set_after_rejection: f64,
    threshold: f64,
    /// "coco" (COCOeval's 101-point AP) or "voc07" (11-point).
    metric: &'static str,
}

/// Table III's mAPs over the known classes.
fn mean_ap(model: &Model, a: &Args, dets: &std::path::Path, theta: f64) -> anyhow::Result<MeanAp> {
    use gmmdet::eval::ap::{ap50, voc07_ap50, ApDetection};
    let known = model.num_classes();
    let (gt, metric) = match (&a.gt, &a.voc_root) {
        (Some(g), _) => (gmmdet::dataset::coco::load(g)?, "coco"),
        (None, Some(r)) => (gmmdet::dataset::voc::load(r, &a.image_set)?, "voc07"),
        (None, None) => {
            anyhow::bail!("--detections needs the test ground truth: --gt or --voc-root")
        }
    };
    let (detections, _) = super::detections::load(dets, &gt, known)?;
    let mut scorer = Scorer::new(model)?;
    let mut one = [Verdict::default()];
    let mut all = Vec::with_capacity(detections.len());
    let mut accepted = Vec::new();
    for d in &detections {
        anyhow::ensure!(
            d.logits.len() == model.dim(),
            "{}: detections have {} logits, the model {}",
            dets.display(),
            d.logits.len(),
            model.dim()
        );
        let ap = ApDetection {
            image_id: d.image_id,
            class: d.label,
            bbox: d.bbox,
            score: d.score,
        };
        let x: Vec<f32> = d.logits.iter().map(|&v| v as f32).collect();
        scorer.score(&x, &mut one, None)?;
        if one[0].valid() && one[0].max_log_likelihood as f64 >= theta {
            accepted.push(ap.clone());
        }
        all.push(ap);
    }
    let mean_known = |gt: &gmmdet::dataset::GroundTruth, d: &[ApDetection]| {
        let (_, per) = if metric == "coco" {
            ap50(gt, d, 100)
        } else {
            voc07_ap50(gt, d)
        };
        let v: Vec<f64> = per.iter().take(known).flatten().copied().collect();
        if v.is_empty() {
            0.0
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let (clean, _) = gmmdet::dataset::split::known_only(&gt, known);
    let clean: std::collections::HashSet<u64> = clean.into_iter().collect();
    let closed = gmmdet::dataset::GroundTruth {
        images: gt
            .images
            .iter()
            .filter(|im| clean.contains(&im.id))
            .cloned()
            .collect(),
        ..gt.clone()
    };
    let closed_dets: Vec<ApDetection> = all
        .iter()
        .filter(|d| clean.contains(&d.image_id))
        .cloned()
        .collect();
    Ok(MeanAp {
        closed_set: mean_known(&closed, &closed_dets),
        open_set: mean_known(&gt, &all),
        open_set_after_rejection: mean_known(&gt, &accepted),
        threshold: theta,
        metric,
    })
}

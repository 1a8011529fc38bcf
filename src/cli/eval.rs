//! `gmmdet eval`

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use gmmdet_core::output::OutputFile;
use gmmdet_core::Model;
use gmmdet_toolkit::data::{scores_of, DetectionType, Detections};
use gmmdet_toolkit::eval::baselines;
use gmmdet_toolkit::eval::mean_ap::{known_class_map, ApMetric, MeanAp};
use gmmdet_toolkit::eval::measures::Measure;
use gmmdet_toolkit::eval::plots::Figures;
use gmmdet_toolkit::eval::report::{report, MeasureReport, OSR_TARGETS};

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
        .map(|r| gmmdet_toolkit::dataset::voc::image_set_file(r, &a.image_set));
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
    let test = Detections::load(&a.test).context("reading the test set")?;
    let types = baselines::check_test_set(&model, &test)?;
    let train = a
        .train
        .as_ref()
        .map(|t| Detections::load(t).context("reading the training set"))
        .transpose()?;
    let scores = baselines::all_measures(&model, &test, train.as_ref())?;
    let (reports, order) = measure_reports(&test, types, &scores)?;
    print_reports(&reports, &order);
    if let Some(figures) = &figures {
        let series: Vec<_> = order.iter().map(|k| (*k, &reports[k])).collect();
        gmmdet_toolkit::eval::plots::write_figures(figures, &series)?;
        out!(
            "figures: {}, {}",
            figures.roc().display(),
            figures.accepted().display()
        );
    }
    let map = match &a.detections {
        Some(dets) => Some(report_mean_ap(&model, &a, dets, &reports["gmm"])?),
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

/// Each measure's report (correct detections against open-set errors), by key, and the keys in
/// the measures' order.
fn measure_reports<'m>(
    test: &Detections,
    types: &[DetectionType],
    scores: &'m [(Measure, Vec<f64>)],
) -> anyhow::Result<(BTreeMap<&'m str, MeasureReport>, Vec<&'m str>)> {
    let mut reports: BTreeMap<&str, MeasureReport> = BTreeMap::new();
    let mut order = Vec::new();
    for (m, s) in scores {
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
    Ok((reports, order))
}

/// The table: a measure a line, AUROC, TPR at 5, 10 and 20% OSR, minimum uncertainty error.
fn print_reports(reports: &BTreeMap<&str, MeasureReport>, order: &[&str]) {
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
    for key in order {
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
}

/// Table III's mAPs over the known classes, printed; the rejection threshold is the model's,
/// else the GMM's ROC point nearest 20% OSR.
fn report_mean_ap(
    model: &Model,
    a: &Args,
    dets: &std::path::Path,
    gmm: &MeasureReport,
) -> anyhow::Result<MeanAp> {
    let theta = model.threshold().unwrap_or_else(|| {
        gmm.roc.thresholds[gmmdet_toolkit::eval::report::nearest_point(&gmm.roc, 0.2)]
    });
    let (gt, metric) = match (&a.gt, &a.voc_root) {
        (Some(g), _) => (gmmdet_toolkit::dataset::coco::load(g)?, ApMetric::Coco),
        (None, Some(r)) => (
            gmmdet_toolkit::dataset::voc::load(r, &a.image_set)?,
            ApMetric::Voc07,
        ),
        (None, None) => {
            anyhow::bail!("--detections needs the test ground truth: --gt or --voc-root")
        }
    };
    let (detections, _) = gmmdet_toolkit::data::detections::load(dets, &gt, model.num_classes())?;
    let m = known_class_map(model, &gt, &detections, metric, theta)
        .with_context(|| dets.display().to_string())?;
    out!(
        "mAP@0.5 over the {} known classes: closed-set images {:.4}; all images {:.4} with every detection, {:.4} after rejecting below {theta:.3}",
        model.num_classes(),
        m.closed_set,
        m.open_set,
        m.open_set_after_rejection
    );
    Ok(m)
}

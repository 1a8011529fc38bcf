//! `gmmdet dataset split`

use std::collections::HashSet;
use std::path::PathBuf;

use anyhow::Context;
use gmmdet_core::kernel::MAX_DIM;
use gmmdet_core::output::OutputFile;
use gmmdet_toolkit::dataset::split::{known_only, train_val, SplitReport};
use gmmdet_toolkit::dataset::{coco, voc, GroundTruth};

use super::value::{count, fraction_below_one};

#[derive(clap::Subcommand)]
pub enum Command {
    /// The paper's open-set split: keep only images without unknown-class objects for training
    /// and validation (the test set stays whole); report each known class's kept ratio.
    Split(SplitArgs),
}

#[derive(clap::Args)]
pub struct SplitArgs {
    /// COCO instances JSON to split (e.g. instances_train2017.json); writes DIR/train.json.
    #[arg(
        long,
        conflicts_with = "voc_root",
        required_unless_present = "voc_root"
    )]
    annotations: Option<PathBuf>,
    /// Pascal VOC roots (e.g. VOCdevkit/VOC2007; several for VOC07+12); writes DIR/<image set>.txt,
    /// or DIR/<root name>/<image set>.txt with several roots.
    #[arg(long, num_args = 1..)]
    voc_root: Vec<PathBuf>,
    /// The VOC image set to split (ImageSets/Main/<set>.txt).
    #[arg(long, default_value = "trainval")]
    image_set: String,
    /// Known classes: the first N in the dataset's class order (default: 15 for VOC, 50 for COCO).
    /// At most 4096 (the scorer's logit dimension limit).
    #[arg(long, allow_negative_numbers = true, conflicts_with = "known_classes", value_parser = count(1, MAX_DIM as u64))]
    known: Option<usize>,
    /// Known classes by name, comma-separated, instead of the first N.
    #[arg(long, value_delimiter = ',')]
    known_classes: Option<Vec<String>>,
    /// COCO: also split the kept images into train and val with this fraction in val (the paper:
    /// 0.2); in [0, 1).
    #[arg(long, allow_negative_numbers = true, value_parser = fraction_below_one)]
    val_fraction: Option<f64>,
    /// Seed of the train/val split.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory; created if needed, its files replaced atomically (never over an input).
    #[arg(long)]
    out: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(c: Command) -> anyhow::Result<()> {
    match c {
        Command::Split(a) => split(a),
    }
}

/// Reorders classes so that the named ones come first, in the given order.
fn known_first(
    mut gt: GroundTruth,
    names: &[String],
    file: &std::path::Path,
) -> anyhow::Result<(GroundTruth, usize)> {
    let mut order: Vec<usize> = Vec::new();
    for n in names {
        let i = gt
            .classes
            .iter()
            .position(|c| c == n)
            .with_context(|| format!("{}: no class named {n:?}", file.display()))?;
        anyhow::ensure!(!order.contains(&i), "class {n:?} named twice");
        order.push(i);
    }
    let known = order.len();
    let rest: Vec<usize> = (0..gt.classes.len())
        .filter(|i| !order.contains(i))
        .collect();
    order.extend(rest);
    let mut new_of = vec![0; order.len()];
    for (new, &old) in order.iter().enumerate() {
        new_of[old] = new;
    }
    for im in &mut gt.images {
        for o in &mut im.objects {
            o.class = new_of[o.class];
        }
    }
    gt.classes = order.iter().map(|&i| gt.classes[i].clone()).collect();
    gt.class_ids = order.iter().map(|&i| gt.class_ids[i]).collect();
    Ok((gt, known))
}

/// The files a split writes, checked before any input is read.
enum Outputs {
    Coco {
        train: OutputFile,
        val: Option<OutputFile>,
    },
    /// One image-set list per VOC root.
    Voc(Vec<OutputFile>),
}

/// Creates the output directories and checks every output against the inputs.
fn check_outputs(a: &SplitArgs) -> anyhow::Result<Outputs> {
    let dir = |d: &std::path::Path| {
        std::fs::create_dir_all(d).with_context(|| format!("--out: creating {}", d.display()))
    };
    dir(&a.out)?;
    let check =
        |p: PathBuf, inputs: &[&std::path::Path]| OutputFile::check(&p, inputs).context("--out");
    if let Some(ann) = &a.annotations {
        return Ok(Outputs::Coco {
            train: check(a.out.join("train.json"), &[ann])?,
            val: match a.val_fraction {
                Some(_) => Some(check(a.out.join("val.json"), &[ann])?),
                None => None,
            },
        });
    }
    let lists: Vec<PathBuf> = a
        .voc_root
        .iter()
        .map(|r| voc::image_set_file(r, &a.image_set))
        .collect();
    let inputs: Vec<&std::path::Path> = lists.iter().map(|p| p.as_path()).collect();
    let mut outs: Vec<OutputFile> = Vec::with_capacity(a.voc_root.len());
    for root in &a.voc_root {
        let d = match a.voc_root.len() > 1 {
            true => a.out.join(root.file_name().unwrap_or(root.as_os_str())),
            false => a.out.clone(),
        };
        dir(&d)?;
        let out = check(d.join(format!("{}.txt", a.image_set)), &inputs)?;
        if let Some(i) = outs.iter().position(|o| o.target() == out.target()) {
            anyhow::bail!(
                "--voc-root {} and {} would both write {}",
                a.voc_root[i].display(),
                root.display(),
                out.path().display()
            );
        }
        outs.push(out);
    }
    Ok(Outputs::Voc(outs))
}

fn split(a: SplitArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.annotations.is_some() || a.val_fraction.is_none(),
        "--val-fraction is for COCO; VOC has its own val lists"
    );
    let outputs = check_outputs(&a)?;
    // VOC roots merge into one ground truth; `origin[i]` says which root and id image i was.
    // The COCO file is read once: parsed here, written back filtered below.
    let mut coco_bytes = Vec::new();
    let (gt, origin, default_known) = match &a.annotations {
        Some(ann) => {
            coco_bytes =
                std::fs::read(ann).with_context(|| format!("reading {}", ann.display()))?;
            (coco::parse(ann, &coco_bytes)?, Vec::new(), 50)
        }
        None => {
            let (gt, origin) = merge_voc_roots(&a.voc_root, &a.image_set)?;
            (gt, origin, 15)
        }
    };
    let source = a
        .annotations
        .clone()
        .unwrap_or_else(|| a.voc_root[0].clone());
    let (gt, known) = match &a.known_classes {
        Some(names) => known_first(gt, names, &source)?,
        None => {
            let n = a.known.unwrap_or(default_known);
            anyhow::ensure!(
                n >= 1 && n <= gt.classes.len(),
                "--known {n} but {} has {} classes",
                source.display(),
                gt.classes.len()
            );
            (gt, n)
        }
    };
    let (ids, report) = known_only(&gt, known);
    match &outputs {
        Outputs::Coco { train, val } => write_coco(
            &source,
            &coco_bytes,
            train,
            a.val_fraction.zip(val.as_ref()),
            &ids,
            a.seed,
            &report,
        )?,
        Outputs::Voc(outs) => write_voc_lists(&a.voc_root, outs, &ids, &origin)?,
    }
    print_report(&report, a.json)
}

/// The VOC roots' image sets as one ground truth, images numbered in order; `origin[i]` is the
/// root and VOC id image i came from.
fn merge_voc_roots(
    roots: &[std::path::PathBuf],
    image_set: &str,
) -> anyhow::Result<(GroundTruth, Vec<(usize, String)>)> {
    let mut merged: Option<GroundTruth> = None;
    let mut origin = Vec::new();
    for (r, root) in roots.iter().enumerate() {
        let g = voc::load(root, image_set)?;
        let m = merged.get_or_insert_with(|| GroundTruth {
            images: Vec::new(),
            ..g.clone()
        });
        for mut im in g.images {
            origin.push((r, im.file_name.clone()));
            im.id = m.images.len() as u64;
            m.images.push(im);
        }
    }
    Ok((merged.context("no --voc-root")?, origin))
}

/// Per VOC root, the ids of its kept images (`ids`, numbered as by [`merge_voc_roots`]), one a
/// line.
fn write_voc_lists(
    roots: &[std::path::PathBuf],
    outs: &[OutputFile],
    ids: &[u64],
    origin: &[(usize, String)],
) -> anyhow::Result<()> {
    for (r, (root, out)) in roots.iter().zip(outs).enumerate() {
        let lines: Vec<&str> = ids
            .iter()
            .map(|&i| &origin[i as usize])
            .filter(|(rr, _)| *rr == r)
            .map(|(_, id)| id.as_str())
            .collect();
        out.write_bytes((lines.join("\n") + "\n").as_bytes())?;
        eprintln!(
            "{}: {} of its images kept -> {}",
            root.display(),
            lines.len(),
            out.path().display()
        );
    }
    Ok(())
}

/// Writes the COCO input back filtered, so every field the file has (info, licenses, ...) survives.
fn write_coco(
    ann: &std::path::Path,
    bytes: &[u8],
    train_out: &OutputFile,
    val: Option<(f64, &OutputFile)>,
    ids: &[u64],
    seed: u64,
    report: &SplitReport,
) -> anyhow::Result<()> {
    let raw: serde_json::Value =
        serde_json::from_slice(bytes).with_context(|| format!("{}: not JSON", ann.display()))?;
    let write = |out: &OutputFile, keep: &[u64]| -> anyhow::Result<()> {
        let keep: HashSet<u64> = keep.iter().copied().collect();
        let mut v = raw.clone();
        let kept =
            |x: &serde_json::Value, key: &str| x[key].as_u64().is_some_and(|id| keep.contains(&id));
        if let Some(images) = v["images"].as_array_mut() {
            images.retain(|im| kept(im, "id"));
        }
        if let Some(anns) = v["annotations"].as_array_mut() {
            anns.retain(|an| kept(an, "image_id"));
        }
        Ok(out.write_with(|w| Ok(serde_json::to_writer(w, &v)?))?)
    };
    match val {
        Some((f, val_out)) => {
            let (train, val) = train_val(ids, f, seed);
            write(train_out, &train)?;
            write(val_out, &val)?;
            eprintln!(
                "{} images: {} kept, {} train + {} val",
                report.images,
                report.kept_images,
                train.len(),
                val.len()
            );
        }
        None => {
            write(train_out, ids)?;
            eprintln!("{} images: {} kept", report.images, report.kept_images);
        }
    }
    Ok(())
}

fn print_report(r: &SplitReport, json: bool) -> anyhow::Result<()> {
    if json {
        out!("{}", serde_json::to_string_pretty(r)?);
        return Ok(());
    }
    out!(
        "{:<24} {:>9} {:>9} {:>7}",
        "known class",
        "instances",
        "kept",
        "ratio"
    );
    for c in &r.classes {
        let flag = if c.below_recommended {
            format!("  < {:.3} (|K_K|/|K|)", r.recommended_ratio)
        } else {
            String::new()
        };
        out!(
            "{:<24} {:>9} {:>9} {:>7.3}{flag}",
            c.class,
            c.instances,
            c.kept,
            c.ratio
        );
    }
    Ok(())
}

//! `gmmdet dataset split`

use std::collections::HashSet;
use std::path::PathBuf;

use anyhow::Context;
use gmmdet::dataset::split::{known_only, train_val, SplitReport};
use gmmdet::dataset::{coco, GroundTruth};

#[derive(clap::Subcommand)]
pub enum Command {
    /// The paper's open-set split: keep only images without unknown-class objects for training
    /// and validation (the test set stays whole); report each known class's kept ratio.
    Split(SplitArgs),
}

#[derive(clap::Args)]
pub struct SplitArgs {
    /// COCO instances JSON to split (e.g. instances_train2017.json).
    #[arg(long)]
    annotations: PathBuf,
    /// Known classes: the first N in the file's category order (COCO-OS: 50).
    #[arg(
        long,
        conflicts_with = "known_classes",
        required_unless_present = "known_classes"
    )]
    known: Option<usize>,
    /// Known classes by name, comma-separated, instead of the first N.
    #[arg(long, value_delimiter = ',')]
    known_classes: Option<Vec<String>>,
    /// Also split the kept images into train and val with this fraction in val (the paper: 0.2).
    #[arg(long)]
    val_fraction: Option<f64>,
    /// Seed of the train/val split.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory: train.json (and val.json), in the input's format.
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

fn split(a: SplitArgs) -> anyhow::Result<()> {
    let gt = coco::load(&a.annotations)?;
    let (gt, known) = match (&a.known_classes, a.known) {
        (Some(names), _) => known_first(gt, names, &a.annotations)?,
        (None, Some(n)) => {
            anyhow::ensure!(
                n >= 1 && n <= gt.classes.len(),
                "--known {n} but {} has {} classes",
                a.annotations.display(),
                gt.classes.len()
            );
            (gt, n)
        }
        (None, None) => unreachable!("clap requires one"),
    };
    if let Some(f) = a.val_fraction {
        anyhow::ensure!((0.0..1.0).contains(&f), "--val-fraction must be in [0, 1)");
    }
    let (ids, report) = known_only(&gt, known);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    // Write the input back filtered, so every field the file has (info, licenses, ...) survives.
    let raw: serde_json::Value = serde_json::from_slice(&std::fs::read(&a.annotations)?)?;
    let write = |name: &str, keep: &[u64]| -> anyhow::Result<()> {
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
        let path = a.out.join(name);
        std::fs::write(&path, serde_json::to_vec(&v)?)
            .with_context(|| format!("writing {}", path.display()))
    };
    match a.val_fraction {
        Some(f) => {
            let (train, val) = train_val(&ids, f, a.seed);
            write("train.json", &train)?;
            write("val.json", &val)?;
            eprintln!(
                "{} images: {} kept, {} train + {} val",
                report.images,
                report.kept_images,
                train.len(),
                val.len()
            );
        }
        None => {
            write("train.json", &ids)?;
            eprintln!("{} images: {} kept", report.images, report.kept_images);
        }
    }
    print_report(&report, a.json)
}

fn print_report(r: &SplitReport, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(r)?);
        return Ok(());
    }
    println!(
        "{:<24} {:>9} {:>9} {:>7}",
        "known class", "instances", "kept", "ratio"
    );
    for c in &r.classes {
        let flag = if c.below_recommended {
            format!("  < {:.3} (|K_K|/|K|)", r.recommended_ratio)
        } else {
            String::new()
        };
        println!(
            "{:<24} {:>9} {:>9} {:>7.3}{flag}",
            c.class, c.instances, c.kept, c.ratio
        );
    }
    Ok(())
}

//! `gmmdet fit`

use std::path::PathBuf;

use anyhow::{bail, Context};
use gmmdet::data::Detections;
use gmmdet::fit::{self, FitSettings};
use gmmdet::gmm::EmSettings;
use gmmdet::model::{Head, Model};
use gmmdet::output::OutputFile;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum HeadArg {
    /// Faster R-CNN style: D = N + 1 logits, background last.
    Softmax,
    /// RetinaNet / FCOS style: D = N logits.
    Sigmoid,
}

impl From<HeadArg> for Head {
    fn from(h: HeadArg) -> Self {
        match h {
            HeadArg::Softmax => Head::Softmax,
            HeadArg::Sigmoid => Head::Sigmoid,
        }
    }
}

#[derive(clap::Args)]
pub struct Args {
    /// Associated training detections (.json or .npz): logits, labels, scores, ious.
    #[arg(long)]
    train: PathBuf,
    /// Associated validation detections (.json or .npz): logits, type. Required to choose k.
    #[arg(long)]
    val: Option<PathBuf>,
    /// Where to write the model (safetensors); replaced atomically, checked before fitting.
    #[arg(long)]
    out: PathBuf,
    /// Components per class GMM: one k ("5"), an inclusive range ("3..15") or a list ("3,5,8").
    /// With more than one, the k with the best validation AUROC (type 0 vs 1) is kept.
    #[arg(long, default_value = "3..15", value_parser = parse_components)]
    components: Components,
    /// theta_iou: fit only on detections whose IoU with their ground truth is at least this.
    #[arg(long, default_value_t = 0.6)]
    iou_thresh: f64,
    /// theta_conf: fit only on detections whose score is at least this.
    #[arg(long, default_value_t = 0.7)]
    conf_thresh: f64,
    /// Classification head of the detector: fixes how many logits are classes.
    #[arg(long, value_enum, default_value_t = HeadArg::Softmax)]
    head: HeadArg,
    /// Seed of the k-means initialisation (numpy RandomState seed, as scikit-learn's random_state).
    #[arg(long, default_value_t = 0)]
    seed: u32,
    /// EM starts per GMM; the one with the best lower bound is kept.
    #[arg(long, default_value_t = 2)]
    n_init: usize,
    /// EM iterations at most per start.
    #[arg(long, default_value_t = 200)]
    max_iter: usize,
    /// Stop EM when the mean log-likelihood changes by less than this.
    #[arg(long, default_value_t = 1e-3)]
    tol: f64,
    /// Added to every covariance diagonal; raise it for ill-conditioned classes.
    #[arg(long, default_value_t = 1e-6)]
    reg_covar: f64,
    /// Class names, comma-separated, one per known class (stored in the model).
    #[arg(long, value_delimiter = ',')]
    class_names: Option<Vec<String>>,
}

#[derive(Clone, Debug, PartialEq)]
struct Components(Vec<usize>);

/// "5", "3..15" (inclusive) or "3,5,8".
fn parse_components(s: &str) -> Result<Components, String> {
    let num = |t: &str| {
        t.trim()
            .parse::<usize>()
            .map_err(|_| format!("\"{t}\" is not a whole number"))
    };
    let ks: Vec<usize> = if let Some((a, b)) = s.split_once("..") {
        let (a, b) = (num(a)?, num(b.trim_start_matches('='))?);
        if a > b {
            return Err(format!("empty range {s}"));
        }
        (a..=b).collect()
    } else {
        s.split(',').map(num).collect::<Result<_, _>>()?
    };
    if ks.contains(&0) {
        return Err("k must be at least 1".into());
    }
    Ok(Components(ks))
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let ks = a.components.0.clone();
    let settings = FitSettings {
        head: a.head.into(),
        iou_thresh: a.iou_thresh,
        conf_thresh: a.conf_thresh,
        em: EmSettings {
            n_init: a.n_init,
            max_iter: a.max_iter,
            tol: a.tol,
            reg_covar: a.reg_covar,
            seed: a.seed,
        },
    };
    let inputs: Vec<&std::path::Path> = [Some(&a.train), a.val.as_ref()]
        .into_iter()
        .flatten()
        .map(|p| p.as_path())
        .collect();
    // Before the fit: a long fit must not fail at the end on its output.
    let out = OutputFile::check(&a.out, &inputs).context("--out")?;
    let train = Detections::load(&a.train).context("reading the training set")?;
    fit::check_scorable(&train)?;
    let classes = settings.head.known_classes(train.dim);
    tracing::info!(rows = train.len(), dim = train.dim, classes, "training set");
    let bar = super::progress_bar((ks.len() * classes) as u64, "fitting class GMMs");
    let tick = || bar.inc(1);
    let mut model = match (&a.val, ks.len()) {
        (None, 1) => fit::fit_model(&train, ks[0], &settings, &tick)?,
        (None, _) => bail!(
            "choosing among {} component counts needs --val (or give one, e.g. --components 5)",
            ks.len()
        ),
        (Some(val_path), _) => {
            let val = Detections::load(val_path).context("reading the validation set")?;
            let sel = fit::select(&train, &val, &ks, &settings, &tick)?;
            bar.finish_and_clear();
            println!("{:>4}  {:>10}", "k", "val AUROC");
            for row in &sel.table {
                let mark = if row.k == sel.best_k {
                    "  <- chosen"
                } else {
                    ""
                };
                println!("{:>4}  {:>10.4}{mark}", row.k, row.val_auroc);
            }
            sel.model
        }
    };
    bar.finish_and_clear();
    if let Some(names) = a.class_names {
        model = with_names(model, names)?;
    }
    for (i, c) in model.meta().classes.iter().enumerate() {
        if !c.has_gmm {
            tracing::warn!(
                class = i,
                correct = c.n_correct,
                "class has too few correct detections: no GMM, left out of the max"
            );
        }
    }
    model.save_to(&out)?;
    println!(
        "wrote {} (k = {}, {} of {} classes with a GMM)",
        a.out.display(),
        model.meta().components.unwrap_or(0),
        model.gmms().iter().filter(|g| g.is_some()).count(),
        model.num_classes()
    );
    Ok(())
}

fn with_names(model: Model, names: Vec<String>) -> anyhow::Result<Model> {
    if names.len() != model.num_classes() {
        bail!(
            "--class-names has {} names for {} known classes",
            names.len(),
            model.num_classes()
        );
    }
    let mut meta = model.meta().clone();
    for (c, n) in meta.classes.iter_mut().zip(names) {
        c.name = Some(n);
    }
    Model::new(meta, model.gmms().to_vec()).map_err(anyhow::Error::msg)
}

#[cfg(test)]
mod tests {
    use super::{parse_components, Components};

    #[test]
    fn component_forms() {
        assert_eq!(parse_components("5"), Ok(Components(vec![5])));
        assert_eq!(parse_components("3..6"), Ok(Components(vec![3, 4, 5, 6])));
        assert_eq!(parse_components("3,8"), Ok(Components(vec![3, 8])));
        assert!(parse_components("6..3").is_err());
        assert!(parse_components("0").is_err());
        assert!(parse_components("x").is_err());
    }
}

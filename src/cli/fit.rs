//! `gmmdet fit`

use std::path::PathBuf;

use anyhow::{bail, Context};
use gmmdet_core::gmm::EmSettings;
use gmmdet_core::kernel::MAX_COMPONENTS;
use gmmdet_core::model::{Head, Model};
use gmmdet_core::output::OutputFile;
use gmmdet_toolkit::data::Detections;
use gmmdet_toolkit::fit::{self, FitSettings};

use super::value::{count, non_negative_finite, positive_finite, unit_interval};

/// Most EM starts per GMM: each is a whole EM run.
const MAX_N_INIT: u64 = 100;
/// Most EM iterations per start.
const MAX_ITER: u64 = 100_000;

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
    /// k is at most 64: the most components per class the scoring kernel takes.
    #[arg(long, default_value = "3..15", value_parser = parse_components)]
    components: Components,
    /// theta_iou: fit only on detections whose IoU with their ground truth is at least this; in [0, 1].
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.6, value_parser = unit_interval)]
    iou_thresh: f64,
    /// theta_conf: fit only on detections whose score is at least this; in [0, 1].
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.7, value_parser = unit_interval)]
    conf_thresh: f64,
    /// Classification head of the detector: fixes how many logits are classes.
    #[arg(long, value_enum, default_value_t = HeadArg::Softmax)]
    head: HeadArg,
    /// Seed of the k-means initialisation (numpy RandomState seed, as scikit-learn's random_state).
    #[arg(long, default_value_t = 0)]
    seed: u32,
    /// EM starts per GMM; the one with the best lower bound is kept. 1 to 100.
    #[arg(long, allow_negative_numbers = true, default_value_t = 2, value_parser = count(1, MAX_N_INIT))]
    n_init: usize,
    /// EM iterations at most per start. 1 to 100000.
    #[arg(long, allow_negative_numbers = true, default_value_t = 200, value_parser = count(1, MAX_ITER))]
    max_iter: usize,
    /// Stop EM when the mean log-likelihood changes by less than this; finite, above 0.
    #[arg(long, allow_negative_numbers = true, default_value_t = 1e-3, value_parser = positive_finite)]
    tol: f64,
    /// Added to every covariance diagonal; raise it for ill-conditioned classes. Finite, at least 0.
    #[arg(long, allow_negative_numbers = true, default_value_t = 1e-6, value_parser = non_negative_finite)]
    reg_covar: f64,
    /// Class names, comma-separated, one per known class (stored in the model).
    #[arg(long, value_delimiter = ',')]
    class_names: Option<Vec<String>>,
}

#[derive(Clone, Debug, PartialEq)]
struct Components(Vec<usize>);

/// "5", "3..15" (inclusive) or "3,5,8"; every k in 1..=MAX_COMPONENTS, checked before a range
/// is expanded.
fn parse_components(s: &str) -> Result<Components, String> {
    let num = |t: &str| {
        let k = t
            .trim()
            .parse::<usize>()
            .map_err(|_| format!("\"{t}\" is not a whole number"))?;
        match k {
            0 => Err("k must be at least 1".to_string()),
            k if k > MAX_COMPONENTS => Err(format!(
                "k = {k} is more than {MAX_COMPONENTS}, the most components per class the scorer takes"
            )),
            k => Ok(k),
        }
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
    if let Some(k) = ks
        .iter()
        .enumerate()
        .find_map(|(i, k)| ks[..i].contains(k).then_some(k))
    {
        return Err(format!("k = {k} is listed twice"));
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
            out!("{:>4}  {:>10}", "k", "val AUROC");
            for row in &sel.table {
                let mark = if row.k == sel.best_k {
                    "  <- chosen"
                } else {
                    ""
                };
                out!("{:>4}  {:>10.4}{mark}", row.k, row.val_auroc);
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
    out!(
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
        assert_eq!(parse_components("64"), Ok(Components(vec![64])));
        assert!(parse_components("65").is_err(), "the cap the help states");
        assert!(parse_components("3..18446744073709551615").is_err());
        assert!(parse_components("3,5,3").is_err());
    }
}

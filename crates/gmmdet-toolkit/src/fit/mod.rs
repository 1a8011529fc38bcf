//! From associated training detections to a [`Model`]: the authors' fit sets and fallbacks, one
//! GMM per known class, and the choice of the component count on the validation set.

mod fit_set;
mod select;

pub use fit_set::{fit_sets, ClassFitSet};
// `Training` is the checked view of a training set that the fit-set rules read.
pub use select::{select, validation_auroc, Selection};

use rayon::prelude::*;

use crate::data::{DataError, Detections};
use gmmdet_core::gmm::{self, EmSettings, FitError, Gmm};
use gmmdet_core::model::{ClassInfo, FitRecord, Head, Model, ModelMeta, FORMAT_VERSION};

/// Everything `gmmdet fit` takes besides its files; defaults are the authors' settings.
#[derive(Debug, Clone, PartialEq)]
pub struct FitSettings {
    pub head: Head,
    /// theta_iou: a fit detection's IoU with its ground truth is at least this.
    pub iou_thresh: f64,
    /// theta_conf: a fit detection's score is at least this.
    pub conf_thresh: f64,
    pub em: EmSettings,
}

impl FitSettings {
    /// Refuses thresholds outside [0, 1] (NaN included): a NaN threshold selects nothing and
    /// cannot be written to the model's JSON metadata. EM's own settings are checked by EM.
    pub fn check(&self) -> Result<(), PipelineError> {
        let unit = |x: f64| (0.0..=1.0).contains(&x);
        match unit(self.iou_thresh) && unit(self.conf_thresh) {
            true => Ok(()),
            false => Err(PipelineError::Settings(
                "iou_thresh and conf_thresh must be within [0, 1]",
            )),
        }
    }
}

impl Default for FitSettings {
    fn default() -> Self {
        Self {
            head: Head::Softmax,
            iou_thresh: 0.6,
            conf_thresh: 0.7,
            em: EmSettings::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("class {class}, k = {k}: {source}")]
    Class {
        class: usize,
        k: usize,
        source: FitError,
    },
    #[error("logit dimension {dim} leaves no known class for a {head:?} head")]
    NoClasses { dim: usize, head: Head },
    #[error("no class has the k + 2 = {need} correct training detections a GMM needs")]
    NoGmm { need: usize },
    #[error("{}: logit dimension {got}, but the training set has {expected}", file.display())]
    Dimension {
        file: std::path::PathBuf,
        got: usize,
        expected: usize,
    },
    #[error("{}: {message}", file.display())]
    Validation {
        file: std::path::PathBuf,
        message: String,
    },
    #[error("no component count to try")]
    NoComponents,
    #[error("invalid settings: {0}")]
    Settings(&'static str),
    #[error("the scoring kernel: {0}")]
    Kernel(gmmdet_core::kernel::KernelError),
    #[error("{}: {source}; a model of it could not be scored", file.display())]
    Unscorable {
        file: std::path::PathBuf,
        source: gmmdet_core::kernel::KernelError,
    },
}

/// Refuses a training set whose logit dimension the scorer cannot take: before fitting, which
/// at such a dimension would run for many minutes only to make an unusable model.
pub fn check_scorable(set: &Detections) -> Result<(), PipelineError> {
    gmmdet_core::kernel::check_dim(set.dim).map_err(|source| PipelineError::Unscorable {
        file: set.file.clone(),
        source,
    })
}

/// Called once per fitted (class, k) GMM, from any thread; drives a progress bar.
pub type Progress<'a> = &'a (dyn Fn() + Sync);

/// Known-class count and checked columns of a training set.
pub struct Training<'a> {
    pub set: &'a Detections,
    pub classes: usize,
    pub labels: &'a [usize],
    pub scores: &'a [f64],
    pub ious: &'a [f64],
}

impl<'a> Training<'a> {
    pub fn check(set: &'a Detections, head: Head) -> Result<Self, PipelineError> {
        check_scorable(set)?;
        let classes = head.known_classes(set.dim);
        if classes == 0 {
            return Err(PipelineError::NoClasses { dim: set.dim, head });
        }
        set.require_finite_logits()?;
        Ok(Self {
            set,
            classes,
            labels: set.require_labels(classes)?,
            scores: set.require_column("scores")?,
            ious: set.require_column("ious")?,
        })
    }
}

/// The fit sets and class GMMs at one k (`None` where a class gets no GMM).
pub(crate) struct FittedK {
    pub sets: Vec<ClassFitSet>,
    pub gmms: Vec<Option<Gmm>>,
}

/// Fits one class GMM per fit set for each k in `ks`, in parallel over (k, class).
pub(crate) fn fit_all(
    train: &Training,
    ks: &[usize],
    s: &FitSettings,
    progress: Progress,
) -> Result<Vec<FittedK>, PipelineError> {
    let sets: Vec<Vec<ClassFitSet>> = ks.iter().map(|&k| fit_sets(train, k, s)).collect();
    let jobs: Vec<(usize, usize)> = (0..ks.len())
        .flat_map(|ki| (0..train.classes).map(move |c| (ki, c)))
        .filter(|&(ki, c)| !sets[ki][c].rows.is_empty())
        .collect();
    let fitted: Vec<Result<(usize, usize, Gmm), PipelineError>> = jobs
        .par_iter()
        .map(|&(ki, c)| {
            let k = ks[ki];
            let points: Vec<f64> = sets[ki][c]
                .rows
                .iter()
                .flat_map(|&r| train.set.row(r))
                .copied()
                .collect();
            let r =
                gmm::fit(&points, train.set.dim, k, &s.em).map_err(|source| PipelineError::Class {
                    class: c,
                    k,
                    source,
                });
            progress();
            r.map(|r| (ki, c, r.gmm))
        })
        .collect();
    let mut out: Vec<FittedK> = sets
        .into_iter()
        .map(|sets| FittedK {
            sets,
            gmms: vec![None; train.classes],
        })
        .collect();
    for r in fitted {
        let (ki, c, g) = r?;
        out[ki].gmms[c] = Some(g);
    }
    for (ki, f) in out.iter().enumerate() {
        if f.gmms.iter().all(Option::is_none) {
            return Err(PipelineError::NoGmm { need: ks[ki] + 2 });
        }
    }
    Ok(out)
}

/// Fits every class at one `k`.
pub fn fit_model(
    train: &Detections,
    k: usize,
    s: &FitSettings,
    progress: Progress,
) -> Result<Model, PipelineError> {
    s.check()?;
    let t = Training::check(train, s.head)?;
    let f = fit_all(&t, &[k], s, progress)?.pop().expect("one k");
    Ok(build_model(&t, k, &[k], f, s, Vec::new()))
}

pub(crate) fn build_model(
    t: &Training,
    k: usize,
    tried: &[usize],
    FittedK { sets, gmms }: FittedK,
    s: &FitSettings,
    selection: Vec<gmmdet_core::model::SelectionRow>,
) -> Model {
    let classes = sets
        .iter()
        .zip(&gmms)
        .map(|(set, g)| ClassInfo {
            name: None,
            has_gmm: g.is_some(),
            n_correct: Some(set.n_correct),
            n_fit: Some(set.rows.len()),
            fit_set: Some(set.rule),
        })
        .collect();
    let meta = ModelMeta {
        format_version: FORMAT_VERSION,
        head: s.head,
        dim: t.set.dim,
        num_classes: t.classes,
        classes,
        components: Some(k),
        fit: Some(FitRecord {
            iou_thresh: s.iou_thresh,
            conf_thresh: s.conf_thresh,
            em: s.em,
            components_tried: tried.to_vec(),
        }),
        selection,
        threshold: None,
        producer: format!("gmmdet {}", env!("CARGO_PKG_VERSION")),
    };
    Model::new(meta, gmms).expect("the pipeline builds consistent models")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thresholds_outside_the_unit_interval_are_refused() {
        assert!(FitSettings::default().check().is_ok());
        for x in [f64::NAN, -0.1, 1.5, f64::INFINITY] {
            for s in [
                FitSettings {
                    iou_thresh: x,
                    ..Default::default()
                },
                FitSettings {
                    conf_thresh: x,
                    ..Default::default()
                },
            ] {
                assert!(matches!(s.check(), Err(PipelineError::Settings(_))), "{x}");
            }
        }
    }
}

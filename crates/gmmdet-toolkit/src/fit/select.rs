//! Choosing k: fit every class for every candidate k, score the validation set, keep the k whose
//! max-log-likelihood best separates correct (type 0) from misclassified (type 1) detections.

use nalgebra::DMatrix;
use rayon::prelude::*;

use super::{build_model, fit_all, FitSettings, PipelineError, Progress, Training};
use crate::data::{scores_of, DetectionType, Detections};
use crate::eval::auroc;
use gmmdet_core::kernel::{Kernel, KernelError};
use gmmdet_core::model::{Model, SelectionRow};
use gmmdet_core::verdict::Verdict;

/// The selection table and the model at the chosen k.
#[derive(Debug, Clone)]
pub struct Selection {
    pub table: Vec<SelectionRow>,
    pub best_k: usize,
    pub model: Model,
}

/// Validation AUROC of a model: type 0 positives, type 1 negatives, scored by the f32 kernel
/// `serve` uses (so k is chosen on the scores that will be deployed; within 1e-3 + 1e-5 |ll| of
/// the f64 reference), rows in parallel. Models the kernel cannot take (too many components, too
/// large a D) fall back to the batched f64 reference; a kernel that cannot run here (a bad or
/// unsupported `GMMDET_ISA`) is an error, not a silent switch to other scores.
pub fn validation_auroc(model: &Model, val: &Detections) -> Result<f64, PipelineError> {
    let types = val.require_types()?;
    let rows: Vec<usize> = (0..val.len())
        .filter(|&i| {
            matches!(
                types[i],
                DetectionType::Correct | DetectionType::Misclassified
            )
        })
        .collect();
    let scores = match Kernel::new(model) {
        Ok(kernel) => kernel_scores(kernel, val, &rows),
        Err(KernelError::TooManyComponents { .. } | KernelError::TooLarge(_)) => {
            reference_scores(model, val, &rows)
        }
        Err(e) => return Err(PipelineError::Kernel(e)),
    };
    let row_types: Vec<DetectionType> = rows.iter().map(|&i| types[i]).collect();
    let pick = |t| scores_of(&scores, &row_types, t);
    auroc(
        &pick(DetectionType::Correct),
        &pick(DetectionType::Misclassified),
    )
    .map_err(|e| PipelineError::Validation {
        file: val.file.clone(),
        message: format!("type 0 against type 1: {e}"),
    })
}

/// Max log-likelihood of each row by the f32 kernel, chunks of rows in parallel.
fn kernel_scores(kernel: Kernel, val: &Detections, rows: &[usize]) -> Vec<f64> {
    const ROWS: usize = 512;
    let mut scores = vec![0.0; rows.len()];
    scores
        .par_chunks_mut(ROWS)
        .zip(rows.par_chunks(ROWS))
        .for_each_init(
            || (kernel.clone(), Vec::new(), Vec::new()),
            |(kernel, x, out), (scores, rows)| {
                x.clear();
                x.extend(rows.iter().flat_map(|&i| val.row(i)).map(|&v| v as f32));
                out.resize(rows.len(), Verdict::default());
                kernel.score(x, f32::NEG_INFINITY, out, None);
                for (s, o) in scores.iter_mut().zip(out.iter()) {
                    *s = o.max_log_likelihood as f64;
                }
            },
        );
    scores
}

/// Max log-likelihood of each row by the f64 reference, batched (one GEMM per component over
/// all rows), classes in parallel; first class on ties, as `Model::max_log_likelihood`.
fn reference_scores(model: &Model, val: &Detections, rows: &[usize]) -> Vec<f64> {
    let x = DMatrix::from_fn(rows.len(), val.dim, |r, j| val.row(rows[r])[j]);
    let per_class: Vec<Option<Vec<f64>>> = model
        .gmms()
        .par_iter()
        .map(|g| g.as_ref().map(|g| g.log_likelihood_rows(&x)))
        .collect();
    let mut scores = vec![f64::NEG_INFINITY; rows.len()];
    for ll in per_class.iter().flatten() {
        for (s, &v) in scores.iter_mut().zip(ll) {
            if v > *s || *s == f64::NEG_INFINITY {
                *s = v;
            }
        }
    }
    scores
}

/// Fits all `ks` and keeps the best; ties go to the smaller k.
pub fn select(
    train: &Detections,
    val: &Detections,
    ks: &[usize],
    s: &FitSettings,
    progress: Progress,
) -> Result<Selection, PipelineError> {
    if ks.is_empty() {
        return Err(PipelineError::NoComponents);
    }
    s.check()?;
    let t = Training::check(train, s.head)?;
    if val.dim != train.dim {
        return Err(PipelineError::Dimension {
            file: val.file.clone(),
            got: val.dim,
            expected: train.dim,
        });
    }
    val.require_finite_logits()?;
    val.require_types()?;
    let mut best: Option<(f64, usize, Model)> = None;
    let mut table = Vec::with_capacity(ks.len());
    for (&k, fitted) in ks.iter().zip(fit_all(&t, ks, s, progress)?) {
        let model = build_model(&t, k, ks, fitted, s, Vec::new());
        let val_auroc = validation_auroc(&model, val)?;
        table.push(SelectionRow { k, val_auroc });
        if best.as_ref().is_none_or(|b| val_auroc > b.0) {
            best = Some((val_auroc, k, model));
        }
    }
    let (_, best_k, model) = best.expect("ks is not empty");
    let mut meta = model.meta().clone();
    meta.selection = table.clone();
    let model = Model::new(meta, model.gmms().to_vec()).expect("only the table changed");
    Ok(Selection {
        table,
        best_k,
        model,
    })
}

//! The scoring kernel: every class GMM evaluated for one detection, in f32, from parameters
//! precomputed once per model. Error bound against the f64 reference (`Gmm::log_likelihood`):
//! at most 1e-3 + 1e-5 |log-likelihood| (tested), since f32 keeps 24 bits and the largest term,
//! the squared Mahalanobis norm, is summed from D(D+1)/2 products of centred values.

mod portable;

use crate::model::Model;

/// Largest component count per class the kernel takes (the authors use at most 15).
pub const MAX_COMPONENTS: usize = 64;
/// Largest logit dimension (LVIS has 1204 with background).
pub const MAX_DIM: usize = 4096;

/// One class's components, laid out for streaming: component-major, each component's mean,
/// then its upper-triangular precision-Cholesky factor packed column by column
/// (column j holds rows 0..=j), so `y_j = sum_{i<=j} (x_i - mu_i) P_ij` reads memory in order.
#[derive(Debug, Clone)]
struct ClassParams {
    class: u32,
    k: usize,
    means: Vec<f32>,
    chol: Vec<f32>,
    /// `ln pi_c + sum ln diag P_c - D/2 ln 2pi`, rounded to f32 once from f64.
    consts: Vec<f32>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum KernelError {
    #[error("class {class} has {k} components; the kernel takes at most {MAX_COMPONENTS}")]
    TooManyComponents { class: usize, k: usize },
    #[error("logit dimension {0} is larger than the kernel's {MAX_DIM}")]
    TooLarge(usize),
}

/// Precomputed f32 parameters of a whole model.
#[derive(Debug, Clone)]
pub struct Kernel {
    dim: usize,
    num_classes: usize,
    classes: Vec<ClassParams>,
}

pub(crate) fn packed_len(d: usize) -> usize {
    d * (d + 1) / 2
}

impl Kernel {
    pub fn new(model: &Model) -> Result<Self, KernelError> {
        let d = model.dim();
        if d > MAX_DIM {
            return Err(KernelError::TooLarge(d));
        }
        let half_log_2pi = 0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln();
        let mut classes = Vec::new();
        for (class, g) in model.gmms().iter().enumerate() {
            let Some(g) = g else { continue };
            let k = g.n_components();
            if k > MAX_COMPONENTS {
                return Err(KernelError::TooManyComponents { class, k });
            }
            let mut chol = Vec::with_capacity(k * packed_len(d));
            let mut consts = Vec::with_capacity(k);
            for c in 0..k {
                let p = g.precision_cholesky(c);
                for j in 0..d {
                    chol.extend((0..=j).map(|i| p[i * d + j] as f32));
                }
                let log_det: f64 = (0..d).map(|j| p[j * d + j].ln()).sum();
                consts.push((g.weights()[c].ln() + log_det - half_log_2pi) as f32);
            }
            classes.push(ClassParams {
                class: class as u32,
                k,
                means: g.means().iter().map(|&m| m as f32).collect(),
                chol,
                consts,
            });
        }
        Ok(Self {
            dim: d,
            num_classes: model.num_classes(),
            classes,
        })
    }

    pub fn dim(&self) -> usize {
        self.dim
    }
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// Scores one detection: returns `(max_i log p(x; G_i), argmax)` and, if asked, writes
    /// every class's log-likelihood (`-inf` where a class has no GMM). A non-finite input makes
    /// the result NaN; the caller masks it (no branch on the values here).
    #[inline]
    pub fn score_row(&self, x: &[f32], per_class: Option<&mut [f32]>) -> (f32, u32) {
        portable::score_row(self, x, per_class)
    }
}

//! The math: a full-covariance Gaussian mixture, its f64 reference likelihood, and its fit by EM
//! with k-means initialisation (scikit-learn's `GaussianMixture(covariance_type='full')`).
//!
//! Parameters are kept the way scikit-learn keeps them: weights `[k]`, means `[k, d]` and the
//! upper-triangular precision-Cholesky factors `[k, d, d]` (row-major), so that
//! `log N(x; mu, Sigma) = -0.5 * (d ln 2pi + |(x - mu) P|^2) + sum(ln diag P)`.

mod batch;
mod cholesky;
pub mod em;
pub mod kmeans;
mod numpy_random;

pub use em::{fit, EmSettings, FitError, FitReport};

use std::f64::consts::PI;

/// One fitted mixture. Invariants (checked by [`Gmm::new`]): shapes agree, every value finite,
/// weights non-negative summing to 1, each precision-Cholesky factor upper triangular with a
/// positive diagonal.
#[derive(Debug, Clone, PartialEq)]
pub struct Gmm {
    dim: usize,
    weights: Vec<f64>,
    means: Vec<f64>,
    precisions_cholesky: Vec<f64>,
}

/// Why a set of parameters is not a valid mixture.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GmmError {
    #[error("a mixture needs at least one component and dimension >= 1")]
    Empty,
    #[error("{what} has {got} values, expected {expected}")]
    Shape {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("{what}[{index}] is not finite")]
    NotFinite { what: &'static str, index: usize },
    #[error("weights must be >= 0 and sum to 1 (sum is {sum})")]
    Weights { sum: f64 },
    #[error("precision-Cholesky factor of component {component} is not upper triangular with a positive diagonal")]
    NotTriangular { component: usize },
}

impl Gmm {
    pub fn new(
        dim: usize,
        weights: Vec<f64>,
        means: Vec<f64>,
        precisions_cholesky: Vec<f64>,
    ) -> Result<Self, GmmError> {
        let k = weights.len();
        if k == 0 || dim == 0 {
            return Err(GmmError::Empty);
        }
        for (what, got, expected) in [
            ("means", means.len(), k * dim),
            (
                "precisions_cholesky",
                precisions_cholesky.len(),
                k * dim * dim,
            ),
        ] {
            if got != expected {
                return Err(GmmError::Shape {
                    what,
                    got,
                    expected,
                });
            }
        }
        for (what, values) in [
            ("weights", &weights),
            ("means", &means),
            ("precisions_cholesky", &precisions_cholesky),
        ] {
            if let Some(index) = values.iter().position(|v| !v.is_finite()) {
                return Err(GmmError::NotFinite { what, index });
            }
        }
        let sum: f64 = weights.iter().sum();
        if weights.iter().any(|&w| w < 0.0) || (sum - 1.0).abs() > 1e-6 {
            return Err(GmmError::Weights { sum });
        }
        for c in 0..k {
            let p = &precisions_cholesky[c * dim * dim..(c + 1) * dim * dim];
            let ok =
                (0..dim).all(|i| p[i * dim + i] > 0.0 && (0..i).all(|j| p[i * dim + j] == 0.0));
            if !ok {
                return Err(GmmError::NotTriangular { component: c });
            }
        }
        Ok(Self {
            dim,
            weights,
            means,
            precisions_cholesky,
        })
    }

    pub fn dim(&self) -> usize {
        self.dim
    }
    pub fn n_components(&self) -> usize {
        self.weights.len()
    }
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
    /// Means, `[k, d]` row-major.
    pub fn means(&self) -> &[f64] {
        &self.means
    }
    /// Upper-triangular precision-Cholesky factors, `[k, d, d]` row-major.
    pub fn precisions_cholesky(&self) -> &[f64] {
        &self.precisions_cholesky
    }
    pub fn mean(&self, c: usize) -> &[f64] {
        &self.means[c * self.dim..(c + 1) * self.dim]
    }
    pub fn precision_cholesky(&self, c: usize) -> &[f64] {
        let dd = self.dim * self.dim;
        &self.precisions_cholesky[c * dd..(c + 1) * dd]
    }

    /// `ln pi_c + ln N(x; mu_c, Sigma_c)` for every component, written into `out` (len k).
    pub fn weighted_log_prob(&self, x: &[f64], out: &mut [f64]) {
        let d = self.dim;
        let norm = -0.5 * d as f64 * (2.0 * PI).ln();
        for (c, o) in out.iter_mut().enumerate() {
            let p = self.precision_cholesky(c);
            let mu = self.mean(c);
            let mut maha = 0.0;
            let mut log_det = 0.0;
            for j in 0..d {
                let mut y = 0.0;
                for i in 0..=j {
                    y += (x[i] - mu[i]) * p[i * d + j];
                }
                maha += y * y;
                log_det += p[j * d + j].ln();
            }
            *o = self.weights[c].ln() + norm - 0.5 * maha + log_det;
        }
    }

    /// The reference log-likelihood `ln p(x)`, in f64, as scikit-learn's `score_samples`.
    /// Plain on purpose: tests hold the fast kernels to it.
    pub fn log_likelihood(&self, x: &[f64]) -> f64 {
        assert_eq!(x.len(), self.dim, "point dimension");
        let mut w = vec![0.0; self.n_components()];
        self.weighted_log_prob(x, &mut w);
        log_sum_exp(&w)
    }

    /// Mean of [`Gmm::log_likelihood`] over row-major points (scikit-learn's `score`).
    pub fn mean_log_likelihood(&self, points: &[f64]) -> f64 {
        let n = points.len() / self.dim;
        points
            .chunks_exact(self.dim)
            .map(|x| self.log_likelihood(x))
            .sum::<f64>()
            / n as f64
    }
}

/// `ln sum exp(v)`, shifted by the maximum so it neither overflows nor underflows.
pub fn log_sum_exp(v: &[f64]) -> f64 {
    let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !m.is_finite() {
        return m;
    }
    m + v.iter().map(|&a| (a - m).exp()).sum::<f64>().ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_dimensional_standard_normal() {
        let g = Gmm::new(1, vec![1.0], vec![0.0], vec![1.0]).unwrap();
        let expect = -0.5 * (2.0 * PI).ln();
        assert!((g.log_likelihood(&[0.0]) - expect).abs() < 1e-15);
        assert!((g.log_likelihood(&[2.0]) - (expect - 2.0)).abs() < 1e-15);
    }

    #[test]
    fn two_components_mix_by_weight() {
        // Equal weights, identical components: the mixture equals one component.
        let g = Gmm::new(1, vec![0.5, 0.5], vec![1.0, 1.0], vec![2.0, 2.0]).unwrap();
        let single = Gmm::new(1, vec![1.0], vec![1.0], vec![2.0]).unwrap();
        assert!((g.log_likelihood(&[0.3]) - single.log_likelihood(&[0.3])).abs() < 1e-14);
    }

    #[test]
    fn rejects_invalid_parameters() {
        assert_eq!(
            Gmm::new(1, vec![0.7], vec![0.0], vec![1.0]),
            Err(GmmError::Weights { sum: 0.7 })
        );
        assert!(matches!(
            Gmm::new(2, vec![1.0], vec![0.0, 0.0], vec![1.0, 0.0, 0.5, 1.0]),
            Err(GmmError::NotTriangular { component: 0 })
        ));
        assert!(matches!(
            Gmm::new(1, vec![1.0], vec![f64::NAN], vec![1.0]),
            Err(GmmError::NotFinite { what: "means", .. })
        ));
        assert!(matches!(
            Gmm::new(2, vec![1.0], vec![0.0], vec![1.0; 4]),
            Err(GmmError::Shape { what: "means", .. })
        ));
    }

    #[test]
    fn log_sum_exp_is_stable() {
        assert!((log_sum_exp(&[-1000.0, -1000.0]) - (-1000.0 + 2f64.ln())).abs() < 1e-12);
        assert_eq!(log_sum_exp(&[f64::NEG_INFINITY]), f64::NEG_INFINITY);
    }
}

//! Batched f64 log-probabilities: one GEMM per component over all points, the way scikit-learn's
//! `_estimate_log_gaussian_prob` does it. EM's E-step and the validation scoring of `fit` use it;
//! [`Gmm::log_likelihood`] stays the plain per-point reference the tests hold everything to.

use std::f64::consts::PI;

use nalgebra::DMatrix;

use super::Gmm;

/// Rows per block of the E-step's product: a block's `y` (rows x k d) stays a few megabytes and
/// in cache while its norms are taken (the whole product of a 20000-point class was 122 MB).
const BLOCK: usize = 512;

/// Matrices of the blocked E-step, kept across EM iterations (their shapes do not change within
/// a run): allocating the product block zeroed every iteration cost page faults and memset
/// (about 7% of a selection sweep). Every use overwrites what it reads.
pub(crate) struct Workspace {
    stacked: DMatrix<f64>,
    xb: DMatrix<f64>,
    yb: DMatrix<f64>,
}

impl Default for Workspace {
    fn default() -> Self {
        let empty = || DMatrix::zeros(0, 0);
        Self {
            stacked: empty(),
            xb: empty(),
            yb: empty(),
        }
    }
}

/// `m`, reallocated only when it is not `r x c` already.
fn sized(m: &mut DMatrix<f64>, r: usize, c: usize) -> &mut DMatrix<f64> {
    if m.shape() != (r, c) {
        *m = DMatrix::zeros(r, c);
    }
    m
}

/// `ln pi_c + ln N(x_i; mu_c, Sigma_c)` for the rows of `x` (n x d): n x k.
/// `means` is k x d; each precision-Cholesky factor d x d, upper triangular.
pub(crate) fn weighted_log_prob(
    x: &DMatrix<f64>,
    weights: &[f64],
    means: &DMatrix<f64>,
    precisions_chol: &[DMatrix<f64>],
) -> DMatrix<f64> {
    weighted_log_prob_in(
        &mut Workspace::default(),
        x,
        weights,
        means,
        precisions_chol,
    )
}

/// [`weighted_log_prob`] with the buffers of `ws`.
pub(crate) fn weighted_log_prob_in(
    ws: &mut Workspace,
    x: &DMatrix<f64>,
    weights: &[f64],
    means: &DMatrix<f64>,
    precisions_chol: &[DMatrix<f64>],
) -> DMatrix<f64> {
    let (n, d) = x.shape();
    let k = weights.len();
    let norm = -0.5 * d as f64 * (2.0 * PI).ln();
    // y = x [P_1 .. P_k] - [mu_1 P_1 .. mu_k P_k], one GEMM per block of rows.
    let Workspace { stacked, xb, yb } = ws;
    let stacked = sized(stacked, d, k * d);
    for (c, pc) in precisions_chol.iter().enumerate() {
        stacked.columns_mut(c * d, d).copy_from(pc);
    }
    let shifts: Vec<Vec<f64>> = precisions_chol
        .iter()
        .enumerate()
        .map(|(c, pc)| (means.row(c) * pc).iter().copied().collect())
        .collect();
    let bases: Vec<f64> = precisions_chol
        .iter()
        .zip(weights)
        .map(|(pc, w)| w.ln() + norm + pc.diagonal().iter().map(|v| v.ln()).sum::<f64>())
        .collect();
    let rows = BLOCK.min(n);
    // Owned, contiguous blocks (a partial last block is zero-padded): nalgebra's small-matrix
    // product mis-indexes strided views.
    let xb = sized(xb, rows, d);
    let yb = sized(yb, rows, k * d);
    let mut out = DMatrix::zeros(n, k);
    let mut maha = vec![0.0; rows];
    for r0 in (0..n).step_by(rows) {
        let b = rows.min(n - r0);
        if b < rows {
            xb.fill(0.0);
        }
        for j in 0..d {
            xb.column_mut(j).as_mut_slice()[..b]
                .copy_from_slice(&x.column(j).as_slice()[r0..r0 + b]);
        }
        xb.mul_to(stacked, yb);
        let ys = yb.as_slice(); // column-major: column c*d + j is `rows` contiguous values
        for c in 0..k {
            maha.fill(0.0);
            for (j, &sj) in shifts[c].iter().enumerate() {
                let col = &ys[(c * d + j) * rows..(c * d + j) * rows + b];
                for (m, &v) in maha.iter_mut().zip(col) {
                    let t = v - sj;
                    *m += t * t;
                }
            }
            for (o, m) in out.column_mut(c).as_mut_slice()[r0..r0 + b]
                .iter_mut()
                .zip(&maha)
            {
                *o = bases[c] - 0.5 * m;
            }
        }
    }
    out
}

/// Each row's `ln sum_c exp(row_c)`, written over nothing: returns the n values.
pub(crate) fn log_sum_exp_rows(w: &DMatrix<f64>) -> Vec<f64> {
    w.row_iter()
        .map(|row| {
            let m = row.max();
            if !m.is_finite() {
                return m;
            }
            m + row.iter().map(|v| (v - m).exp()).sum::<f64>().ln()
        })
        .collect()
}

impl Gmm {
    /// [`Gmm::log_likelihood`] of every row of `x` (n x d), batched; equal to it up to the order
    /// of summation (tested to 1e-12 relative).
    pub fn log_likelihood_rows(&self, x: &DMatrix<f64>) -> Vec<f64> {
        assert_eq!(x.ncols(), self.dim, "point dimension");
        let (k, d) = (self.n_components(), self.dim);
        let means = DMatrix::from_row_slice(k, d, &self.means);
        let prec: Vec<DMatrix<f64>> = (0..k)
            .map(|c| DMatrix::from_row_slice(d, d, self.precision_cholesky(c)))
            .collect();
        log_sum_exp_rows(&weighted_log_prob(x, &self.weights, &means, &prec))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn batched_equals_the_reference() {
        // Whole blocks, a partial last block, and fewer rows than a block.
        let g = crate::synthetic::random_model(5, 4, 7)
            .gmm(0)
            .unwrap()
            .clone();
        let d = g.dim();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for n in [3, BLOCK, 2 * BLOCK + 76] {
            let pts: Vec<f64> = (0..n * d).map(|_| rng.random_range(-6.0..6.0)).collect();
            let got = g.log_likelihood_rows(&DMatrix::from_row_slice(n, d, &pts));
            for (i, x) in pts.chunks(d).enumerate() {
                let want = g.log_likelihood(x);
                assert!(
                    (got[i] - want).abs() <= 1e-12 * want.abs().max(1.0),
                    "n={n} row {i}: {} vs {want}",
                    got[i]
                );
            }
        }
    }
}

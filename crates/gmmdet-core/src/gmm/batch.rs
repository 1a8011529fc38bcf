//! Batched f64 log-probabilities: the products of all points with every component's
//! precision-Cholesky factor as a few GEMMs, the way scikit-learn's `_estimate_log_gaussian_prob`
//! does it, but skipping the factors' zero lower triangles. EM's E-step and the validation scoring
//! of `fit` use it; [`Gmm::log_likelihood`] stays the plain per-point reference the tests hold
//! everything to.

use std::f64::consts::PI;

use nalgebra::DMatrix;

use super::Gmm;

/// Rows per block of the E-step's product: a block's `y` (rows x k d, 8 bytes each) stays in L2
/// while its norms are taken, at COCO-sized k = 15, D = 51 (the whole product of a large class
/// would not). Sets of up to two blocks are one block: there the GEMM calls' fixed cost weighs
/// more (the small sets of the selection sweep).
const BLOCK: usize = 256;

/// Columns per strip of the factors. Column `j` of an upper-triangular factor has nonzeros in
/// rows `0..=j` only, so the strip of columns `s..s + STRIP` needs the first `s + STRIP` point
/// coordinates, so the strips skip most of the zero triangle. Narrower strips skip more zeros but
/// make more, smaller GEMMs; 8 is the measured best of 8, 16 and 24 at COCO size.
const STRIP: usize = 8;

/// Columns `s..e` of the factors, and how many leading coordinates (`e`) they read.
fn strips(d: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..d).step_by(STRIP).map(move |s| (s, (s + STRIP).min(d)))
}

/// Matrices of the blocked E-step, kept across EM iterations and runs (reshaped by [`sized`]
/// when a run's shapes differ), so no iteration pays page faults and memset for a zeroed
/// product block. Every use overwrites what it reads.
#[derive(Default)]
pub(crate) struct Workspace {
    /// Per strip, the factors' columns `s..e` of every component side by side (`e x k (e - s)`).
    stacked: Vec<DMatrix<f64>>,
    xb: DMatrix<f64>,
    /// Per strip, a block of points times that strip (`rows x k (e - s)`).
    yb: Vec<DMatrix<f64>>,
}

/// `m`, reshaped to `r x c` when it is not already, in its own allocation where that is large
/// enough: the values left are stale, but every use overwrites what it reads, and a fresh
/// zeroed matrix for each EM run would cost page faults and memset.
pub(super) fn sized(m: &mut DMatrix<f64>, r: usize, c: usize) -> &mut DMatrix<f64> {
    if m.shape() != (r, c) {
        let mut v: Vec<f64> = std::mem::replace(m, DMatrix::zeros(0, 0)).data.into();
        v.resize(r * c, 0.0);
        *m = DMatrix::from_vec(r, c, v);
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
    let mut out = DMatrix::zeros(0, 0);
    weighted_log_prob_in(
        &mut Workspace::default(),
        x,
        weights,
        means,
        precisions_chol,
        &mut out,
    );
    out
}

/// [`weighted_log_prob`] with the buffers of `ws`, into `out` (made n x k; every value
/// overwritten).
pub(crate) fn weighted_log_prob_in(
    ws: &mut Workspace,
    x: &DMatrix<f64>,
    weights: &[f64],
    means: &DMatrix<f64>,
    precisions_chol: &[DMatrix<f64>],
    out: &mut DMatrix<f64>,
) {
    let (n, d) = x.shape();
    let k = weights.len();
    let norm = -0.5 * d as f64 * (2.0 * PI).ln();
    // y = x [P_1 .. P_k] - [mu_1 P_1 .. mu_k P_k], per block of rows one GEMM per strip.
    let Workspace { stacked, xb, yb } = ws;
    let n_strips = d.div_ceil(STRIP);
    stacked.resize_with(n_strips, || DMatrix::zeros(0, 0));
    yb.resize_with(n_strips, || DMatrix::zeros(0, 0));
    for ((s, e), st) in strips(d).zip(stacked.iter_mut()) {
        let st = sized(st, e, k * (e - s));
        for (c, pc) in precisions_chol.iter().enumerate() {
            st.columns_mut(c * (e - s), e - s)
                .copy_from(&pc.view((0, s), (e, e - s)));
        }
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
    let rows = if n <= 2 * BLOCK { n } else { BLOCK };
    // Owned, contiguous blocks: nalgebra's small-matrix product mis-indexes strided views (a
    // leading-columns view is not strided). A partial last block leaves earlier rows in the
    // block's tail; a product row depends on its own point only, and those rows are not read.
    let xb = sized(xb, rows, d);
    for ((s, e), y) in strips(d).zip(yb.iter_mut()) {
        sized(y, rows, k * (e - s));
    }
    let out = sized(out, n, k);
    let mut maha = vec![0.0; rows];
    for r0 in (0..n).step_by(rows) {
        let b = rows.min(n - r0);
        for j in 0..d {
            xb.column_mut(j).as_mut_slice()[..b]
                .copy_from_slice(&x.column(j).as_slice()[r0..r0 + b]);
        }
        for ((_, e), (st, y)) in strips(d).zip(stacked.iter().zip(yb.iter_mut())) {
            // The first e columns of the column-major block: contiguous, as an owned matrix.
            xb.columns(0, e).mul_to(st, y);
        }
        for c in 0..k {
            maha.fill(0.0);
            for ((s, e), y) in strips(d).zip(yb.iter()) {
                let w = e - s;
                // column-major: column c w + jj of the strip is `rows` contiguous values
                let ys = &y.as_slice()[c * w * rows..(c + 1) * w * rows];
                for (col, &sj) in ys.chunks_exact(rows).zip(&shifts[c][s..e]) {
                    for (m, &v) in maha.iter_mut().zip(&col[..b]) {
                        let t = v - sj;
                        *m += t * t;
                    }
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
        // Whole blocks, a partial last block, and fewer rows than a block; one strip of columns,
        // whole strips, and whole strips with a partial one.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (classes, n) in [(4, 3), (4, BLOCK), (4, 2 * BLOCK + 76), (15, 40), (19, 300)] {
            let g = crate::random_model(classes, 4, 7).gmm(1).unwrap().clone();
            let d = g.dim();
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

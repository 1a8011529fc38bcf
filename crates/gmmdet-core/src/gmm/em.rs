//! Expectation-maximisation for a full-covariance mixture, step for step as scikit-learn's
//! `GaussianMixture`: k-means responsibilities to start, `reg_covar` on every covariance diagonal,
//! stop when the mean log-likelihood (the lower bound) changes by less than `tol`, keep the best of
//! `n_init` starts. All in f64, with Cholesky factors rather than inverses.

use nalgebra::DMatrix;
use rayon::prelude::*;

use super::cholesky::precision_cholesky;
use super::numpy_random::NumpyRandomState;
use super::{batch, kmeans, Gmm};

/// The fit settings of scikit-learn's `GaussianMixture`; defaults are the GMM-Det authors'.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EmSettings {
    pub n_init: usize,
    pub max_iter: usize,
    pub tol: f64,
    pub reg_covar: f64,
    /// numpy `RandomState` seed (scikit-learn's `random_state`).
    pub seed: u32,
}

impl Default for EmSettings {
    fn default() -> Self {
        Self {
            n_init: 2,
            max_iter: 200,
            tol: 1e-3,
            reg_covar: 1e-6,
            seed: 0,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FitError {
    #[error("{n} samples cannot fit {k} components (need at least max(k, 2))")]
    TooFewSamples { n: usize, k: usize },
    #[error("invalid settings: {0}")]
    Settings(&'static str),
    #[error("the covariance of component {component} is not positive definite (ill-conditioned data); increase --reg-covar or lower the number of components")]
    IllConditioned { component: usize },
    #[error("EM produced invalid parameters ({0}); increase --reg-covar")]
    Degenerate(super::GmmError),
}

/// A fitted mixture with how the fit went.
#[derive(Debug, Clone)]
pub struct FitReport {
    pub gmm: Gmm,
    /// Mean log-likelihood of the training points under the parameters before the last M-step
    /// (scikit-learn's `lower_bound_`).
    pub lower_bound: f64,
    pub n_iter: usize,
    pub converged: bool,
}

/// The training points in both layouts: `x` (n x d) for the E-step's GEMM and the M-step's
/// centred columns, `xt` (d x n, one point per column) so the M-step writes its weighted
/// transpose contiguously. Made once per fit.
struct Points {
    x: DMatrix<f64>,
    xt: DMatrix<f64>,
}

impl Points {
    fn new(x: DMatrix<f64>) -> Self {
        let xt = x.transpose();
        Self { x, xt }
    }
}

/// Parameters in the shape EM works on.
struct Params {
    weights: Vec<f64>,
    means: DMatrix<f64>,                // k x d
    precisions_chol: Vec<DMatrix<f64>>, // k of d x d, upper triangular
}

/// Fits `k` components to row-major `points` with `dim` columns.
pub fn fit(points: &[f64], dim: usize, k: usize, s: &EmSettings) -> Result<FitReport, FitError> {
    let n = points.len() / dim.max(1);
    if dim == 0 || k == 0 || s.n_init == 0 || s.max_iter == 0 {
        return Err(FitError::Settings(
            "dim, k, n_init and max_iter must be >= 1",
        ));
    }
    // Written so that NaN fails too.
    if !((0.0..f64::INFINITY).contains(&s.tol) && (0.0..f64::INFINITY).contains(&s.reg_covar)) {
        return Err(FitError::Settings(
            "tol and reg_covar must be finite and >= 0",
        ));
    }
    if n < k.max(2) {
        return Err(FitError::TooFewSamples { n, k });
    }
    let pts = Points::new(DMatrix::from_row_slice(n, dim, points));
    // One generator across all starts, as scikit-learn shares one RandomState: only k-means
    // draws from it, so the starts are drawn in order and their EM runs go in parallel.
    let mut rng = NumpyRandomState::new(s.seed);
    let starts: Vec<Vec<usize>> = (0..s.n_init)
        .map(|_| kmeans::labels(points, dim, k, &mut rng))
        .collect();
    let runs: Vec<Result<Run, FitError>> = starts
        .par_iter()
        .map(|labels| run_em(&pts, labels, k, s))
        .collect();
    let mut best: Option<Run> = None;
    for run in runs {
        let run = run?; // the first start's error first, as in a sequential loop
        if best
            .as_ref()
            .is_none_or(|b| run.lower_bound > b.lower_bound || b.lower_bound == f64::NEG_INFINITY)
        {
            best = Some(run);
        }
    }
    let Run {
        params,
        lower_bound,
        n_iter,
        converged,
    } = best.expect("n_init >= 1");
    Ok(FitReport {
        gmm: to_gmm(&params, dim)?,
        lower_bound,
        n_iter,
        converged,
    })
}

/// One EM run: its parameters and how it went (as in [`FitReport`]).
struct Run {
    params: Params,
    lower_bound: f64,
    n_iter: usize,
    converged: bool,
}

/// EM from one k-means start until the lower bound changes by less than `tol`.
fn run_em(pts: &Points, labels: &[usize], k: usize, s: &EmSettings) -> Result<Run, FitError> {
    let mut resp = DMatrix::<f64>::zeros(pts.x.nrows(), k);
    for (i, &l) in labels.iter().enumerate() {
        resp[(i, l)] = 1.0;
    }
    // No rayon call below: the borrow cannot meet another run on this thread.
    WORKSPACE.with_borrow_mut(|ws| {
        let mut params = m_step_in(ws, pts, &resp, s.reg_covar)?;
        let mut lower_bound = f64::NEG_INFINITY;
        for it in 1..=s.max_iter {
            let prev = lower_bound;
            let log_prob_norm = e_step_in(ws, &pts.x, &params, &mut resp);
            params = m_step_in(ws, pts, &resp, s.reg_covar)?;
            lower_bound = log_prob_norm;
            if (lower_bound - prev).abs() < s.tol {
                return Ok(Run {
                    params,
                    lower_bound,
                    n_iter: it,
                    converged: true,
                });
            }
        }
        Ok(Run {
            params,
            lower_bound,
            n_iter: s.max_iter,
            converged: false,
        })
    })
}

thread_local! {
    /// The EM buffers of this thread, kept from run to run: a selection sweep makes thousands
    /// of short runs, and fresh buffers for each were page faults and memset. Held until the
    /// thread exits: a few times the largest fit set the thread has fitted.
    static WORKSPACE: std::cell::RefCell<Workspace> = std::cell::RefCell::default();
}

/// Buffers of EM runs, reused by every iteration and every run (no per-iteration allocation of
/// the large temporaries).
#[derive(Default)]
struct Workspace {
    e_step: batch::Workspace,
    diff: DMatrix<f64>,
    weighted_t: DMatrix<f64>,
}

/// [`e_step_in`] with buffers of its own.
#[cfg(test)]
fn e_step(x: &DMatrix<f64>, p: &Params) -> (f64, DMatrix<f64>) {
    let mut resp = DMatrix::zeros(0, 0);
    let ll = e_step_in(&mut Workspace::default(), x, p, &mut resp);
    (ll, resp)
}

/// E-step: mean of `ln p(x)` over the points; the responsibilities `p(c | x)` (n x k) into
/// `resp`, whose buffer is reused from iteration to iteration.
fn e_step_in(ws: &mut Workspace, x: &DMatrix<f64>, p: &Params, resp: &mut DMatrix<f64>) -> f64 {
    batch::weighted_log_prob_in(
        &mut ws.e_step,
        x,
        &p.weights,
        &p.means,
        &p.precisions_chol,
        resp,
    );
    // Per point: ln sum_c exp(w_c) shifted by the largest w, then p(c | x) = exp(w_c - m) / sum
    // from the same exponentials (scikit-learn takes exp(w_c - norm) anew: the same values to
    // an ulp, for half the exp calls).
    let mut total = 0.0;
    for mut row in resp.row_iter_mut() {
        let m = row.max();
        row.apply(|v| *v = (*v - m).exp());
        let sum = row.sum();
        total += m + sum.ln();
        row /= sum;
    }
    total / x.nrows() as f64
}

/// Responsibilities at or below this fraction of a component's largest are left out of its
/// covariance.
const NEGLIGIBLE: f64 = 1e-20;

/// Points per block of the M-step's covariances: a block in both layouts (2 x 512 x 51 x 8 B)
/// and fifteen 51 x 51 accumulators stay within L2.
const COV_BLOCK: usize = 512;

/// [`m_step_in`] with buffers of its own.
#[cfg(test)]
fn m_step(pts: &Points, resp: &DMatrix<f64>, reg_covar: f64) -> Result<Params, FitError> {
    m_step_in(&mut Workspace::default(), pts, resp, reg_covar)
}

/// M-step, as scikit-learn's `_m_step`: component sizes, weights, means and regularised full
/// covariances from the responsibilities (`_estimate_gaussian_parameters`), then their
/// precision-Cholesky factors (`_compute_precision_cholesky`).
fn m_step_in(
    ws: &mut Workspace,
    pts: &Points,
    resp: &DMatrix<f64>,
    reg_covar: f64,
) -> Result<Params, FitError> {
    let nk = component_sizes(resp);
    let means_t = means_transposed(pts, resp, &nk);
    let weights = weights(&nk);
    let covs = covariances_full(ws, pts, resp, &nk, &means_t, reg_covar);
    Ok(Params {
        weights,
        means: means_t.transpose(),
        precisions_chol: precisions_cholesky(&covs)?,
    })
}

/// `nk`, k: each component's summed responsibility (`resp`: n x k), plus 10 eps as in
/// scikit-learn, so an empty component divides by something.
fn component_sizes(resp: &DMatrix<f64>) -> Vec<f64> {
    resp.column_iter()
        .map(|c| c.sum() + 10.0 * f64::EPSILON)
        .collect()
}

/// Weights, k: `nk / sum(nk)`.
fn weights(nk: &[f64]) -> Vec<f64> {
    let total: f64 = nk.iter().sum();
    nk.iter().map(|v| v / total).collect()
}

/// The means transposed, d x k: `x^T resp / nk`, from the points stored transposed (`xt`, d x n)
/// so that it is one GEMM (nalgebra's `tr_mul` is dot products; and as `resp^T x`, for k <= 5,
/// nalgebra would multiply column by column in axpys of length k).
fn means_transposed(pts: &Points, resp: &DMatrix<f64>, nk: &[f64]) -> DMatrix<f64> {
    let (d, k) = (pts.x.ncols(), resp.ncols());
    let mut means_t = DMatrix::zeros(d, k);
    pts.xt.mul_to(resp, &mut means_t);
    for (c, mut col) in means_t.column_iter_mut().enumerate() {
        col /= nk[c];
    }
    means_t
}

/// Full covariances, k of d x d: each component's weighted scatter `sum_i r_ic (x_i - mu_c)
/// (x_i - mu_c)^T / nk_c`, plus `reg_covar` on the diagonal (scikit-learn's
/// `_estimate_gaussian_covariances_full`). `means_t`: d x k.
///
/// Accumulated over blocks of [`COV_BLOCK`] points, every component taking its share of a block
/// while it is in cache, rather than component by component over all points (which streams the
/// whole fit set from memory k times per M-step).
fn covariances_full(
    ws: &mut Workspace,
    pts: &Points,
    resp: &DMatrix<f64>,
    nk: &[f64],
    means_t: &DMatrix<f64>,
    reg_covar: f64,
) -> Vec<DMatrix<f64>> {
    let (n, d) = pts.x.shape();
    let k = resp.ncols();
    let cuts = negligible_cuts(resp);
    let mut covs = vec![DMatrix::zeros(d, d); k];
    let mut rows = Vec::with_capacity(COV_BLOCK.min(n));
    for r0 in (0..n).step_by(COV_BLOCK) {
        let block = r0..(r0 + COV_BLOCK).min(n);
        for (c, cov) in covs.iter_mut().enumerate() {
            let r = &resp.as_slice()[c * n..(c + 1) * n];
            rows.clear();
            rows.extend(block.clone().filter(|&i| r[i] > cuts[c]));
            if !rows.is_empty() {
                let mu = &means_t.as_slice()[c * d..(c + 1) * d];
                add_scatter(ws, pts, r, mu, &rows, cov);
            }
        }
    }
    for (cov, &nk_c) in covs.iter_mut().zip(nk) {
        *cov /= nk_c;
        for i in 0..d {
            cov[(i, i)] += reg_covar;
        }
    }
    covs
}

/// Per component, k: the responsibility at or below which a point is left out of its
/// covariance, [`NEGLIGIBLE`] times its largest. Such a point weighs at most that much in the
/// weighted scatter (tested against the dense sum), and with separated components most points
/// are far below it. Relative, so a dying component (all responsibilities tiny) keeps the points
/// that still shape it, as scikit-learn's sum does.
fn negligible_cuts(resp: &DMatrix<f64>) -> Vec<f64> {
    resp.column_iter()
        .map(|r| NEGLIGIBLE * r.iter().copied().fold(0.0, f64::max))
        .collect()
}

/// `cov += sum_{i in rows} r_i (x_i - mu) (x_i - mu)^T` as one GEMM of `weighted_t` (d x m,
/// `r_i (x_i - mu)` a column) by `diff` (m x d, `x_i - mu` a row), m = `rows.len()` > 0.
/// `r`: n responsibilities of the component; `mu`: its d-vector mean.
fn add_scatter(
    ws: &mut Workspace,
    pts: &Points,
    r: &[f64],
    mu: &[f64],
    rows: &[usize],
    cov: &mut DMatrix<f64>,
) {
    let (n, d) = pts.x.shape();
    let m = rows.len();
    // Both written contiguously into reused buffers sized first (pushing element by element
    // through `extend` costs more than the GEMM). Every value is overwritten.
    let diff = batch::sized(&mut ws.diff, m, d);
    for ((dst, xcol), &mu_j) in diff
        .as_mut_slice()
        .chunks_exact_mut(m)
        .zip(pts.x.as_slice().chunks_exact(n))
        .zip(mu)
    {
        for (v, &i) in dst.iter_mut().zip(rows) {
            *v = xcol[i] - mu_j;
        }
    }
    let weighted_t = batch::sized(&mut ws.weighted_t, d, m);
    for (dst, &i) in weighted_t.as_mut_slice().chunks_exact_mut(d).zip(rows) {
        let xi = &pts.xt.as_slice()[i * d..(i + 1) * d];
        for ((v, &xv), &mu_j) in dst.iter_mut().zip(xi).zip(mu) {
            *v = r[i] * (xv - mu_j);
        }
    }
    cov.gemm(1.0, weighted_t, diff, 1.0);
}

/// Precision-Cholesky factors, k of d x d upper triangular (scikit-learn's
/// `_compute_precision_cholesky`); the first component whose covariance is not positive
/// definite is named in the error.
fn precisions_cholesky(covs: &[DMatrix<f64>]) -> Result<Vec<DMatrix<f64>>, FitError> {
    covs.iter()
        .enumerate()
        .map(|(c, cov)| precision_cholesky(cov).ok_or(FitError::IllConditioned { component: c }))
        .collect()
}

fn to_gmm(p: &Params, d: usize) -> Result<Gmm, FitError> {
    let k = p.weights.len();
    let mut means = Vec::with_capacity(k * d);
    let mut prec = Vec::with_capacity(k * d * d);
    for c in 0..k {
        means.extend(p.means.row(c).iter());
        let pc = &p.precisions_chol[c];
        for i in 0..d {
            // Exact zeros below the diagonal: the triangular solve leaves rounding dust nowhere,
            // but the file format promises a triangle, so write one.
            prec.extend((0..d).map(|j| if j < i { 0.0 } else { pc[(i, j)] }));
        }
    }
    // Renormalise in f64 so the stored weights sum to 1 to rounding.
    let sum: f64 = p.weights.iter().sum();
    let weights = p.weights.iter().map(|w| w / sum).collect();
    Gmm::new(d, weights, means, prec).map_err(FitError::Degenerate)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::PI;

    /// Points from two well separated 2-D Gaussians with known parameters.
    fn two_blobs(n: usize) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut gauss = || {
            // Box-Muller
            let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
            (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
        };
        let mut pts = Vec::new();
        for i in 0..n {
            let (cx, cy, s) = if i % 4 == 0 {
                (8.0, 8.0, 0.5)
            } else {
                (0.0, 0.0, 1.0)
            };
            pts.push(cx + s * gauss());
            pts.push(cy + s * gauss());
        }
        pts
    }

    #[test]
    fn recovers_two_components() {
        let pts = two_blobs(4000);
        let r = fit(&pts, 2, 2, &EmSettings::default()).unwrap();
        assert!(r.converged);
        let g = &r.gmm;
        let small = if g.mean(0)[0] > 4.0 { 0 } else { 1 };
        assert!(
            (g.weights()[small] - 0.25).abs() < 0.02,
            "{:?}",
            g.weights()
        );
        assert!((g.mean(small)[0] - 8.0).abs() < 0.1 && (g.mean(1 - small)[1]).abs() < 0.1);
        // Precision-Cholesky diagonal of an isotropic sigma is 1/sigma.
        let p = g.precision_cholesky(small);
        assert!(
            (p[0] - 2.0).abs() < 0.15 && (p[3] - 2.0).abs() < 0.15,
            "{p:?}"
        );
        // The lower bound is the mean log-likelihood before the final M-step: close to the final one.
        assert!((r.lower_bound - g.mean_log_likelihood(&pts)).abs() < 1e-3);
    }

    #[test]
    fn each_em_iteration_does_not_lower_the_likelihood() {
        let pts = two_blobs(500);
        let x = DMatrix::from_row_slice(500, 2, &pts);
        let mut resp = DMatrix::zeros(500, 3);
        for i in 0..500 {
            resp[(i, i % 3)] = 1.0; // a poor start, so EM has work to do
        }
        let pts = Points::new(x.clone());
        let mut p = m_step(&pts, &resp, 1e-6).unwrap();
        let mut prev = f64::NEG_INFINITY;
        for _ in 0..30 {
            let (ll, r) = e_step(&x, &p);
            assert!(ll >= prev - 1e-9, "{ll} < {prev}");
            prev = ll;
            p = m_step(&pts, &r, 1e-6).unwrap();
        }
    }

    #[test]
    fn m_step_matches_weighted_moments() {
        // One component, all responsibilities 1: the sample mean and biased covariance + reg.
        let pts = [0.0, 0.0, 2.0, 0.0, 0.0, 4.0, 2.0, 4.0];
        let x = DMatrix::from_row_slice(4, 2, &pts);
        let p = m_step(&Points::new(x), &DMatrix::from_element(4, 1, 1.0), 0.5).unwrap();
        assert!((p.means[(0, 0)] - 1.0).abs() < 1e-12 && (p.means[(0, 1)] - 2.0).abs() < 1e-12);
        // var x = 1, var y = 4, cov 0 -> Sigma = diag(1.5, 4.5), P = diag(1/sqrt 1.5, 1/sqrt 4.5)
        let pc = &p.precisions_chol[0];
        assert!((pc[(0, 0)] - 1.5f64.sqrt().recip()).abs() < 1e-9);
        assert!((pc[(1, 1)] - 4.5f64.sqrt().recip()).abs() < 1e-9);
        assert!(pc[(0, 1)].abs() < 1e-12 && pc[(1, 0)] == 0.0);
    }

    #[test]
    fn negligible_responsibilities_change_nothing_measurable() {
        // Two blobs, responsibilities exact for one and down to 1e-30 for the other: the M-step
        // that skips the negligible ones against the dense weighted sum written out here; one
        // block of points, and whole blocks with a partial one.
        for n in [400, 2 * COV_BLOCK + 76] {
            check_against_the_dense_sum(n);
        }
    }

    fn check_against_the_dense_sum(n: usize) {
        let pts = two_blobs(n);
        let x = DMatrix::from_row_slice(n, 2, &pts);
        let mut resp = DMatrix::zeros(n, 2);
        for i in 0..n {
            let far = if i % 4 == 0 {
                1e-30
            } else {
                1e-15 * (i % 7) as f64
            };
            let own = usize::from(i % 4 != 0);
            resp[(i, own)] = 1.0 - far;
            resp[(i, 1 - own)] = far;
        }
        // A third, dying component: every responsibility tiny, but their relative sizes shape it.
        let resp = DMatrix::from_fn(n, 3, |i, c| {
            if c < 2 {
                resp[(i, c)]
            } else {
                1e-25 * (1.0 + (i % 5) as f64)
            }
        });
        let p = m_step(&Points::new(x.clone()), &resp, 1e-6).unwrap();
        for c in 0..3 {
            let nk: f64 = resp.column(c).sum() + 10.0 * f64::EPSILON;
            let mu: Vec<f64> = (0..2)
                .map(|j| (0..n).map(|i| resp[(i, c)] * x[(i, j)]).sum::<f64>() / nk)
                .collect();
            let mut cov = DMatrix::from_fn(2, 2, |a, b| {
                (0..n)
                    .map(|i| resp[(i, c)] * (x[(i, a)] - mu[a]) * (x[(i, b)] - mu[b]))
                    .sum::<f64>()
                    / nk
            });
            cov[(0, 0)] += 1e-6;
            cov[(1, 1)] += 1e-6;
            let want = precision_cholesky(&cov).unwrap();
            let err = (&p.precisions_chol[c] - &want).abs().max() / want.abs().max();
            assert!(err < 1e-12, "n = {n}, component {c}: relative error {err}");
        }
    }

    #[test]
    fn deterministic_for_a_seed() {
        let pts = two_blobs(300);
        let s = EmSettings::default();
        let a = fit(&pts, 2, 3, &s).unwrap();
        let b = fit(&pts, 2, 3, &s).unwrap();
        assert_eq!(a.gmm, b.gmm);
    }

    #[test]
    fn reused_buffers_leave_no_trace() {
        // The thread's buffers change shape between fits (other n, k, and a partial row block)
        // and keep stale values: a fit after others equals the same fit first.
        let s = EmSettings::default();
        let a = two_blobs(700);
        let first = fit(&a, 2, 3, &s).unwrap();
        fit(&two_blobs(1200), 2, 5, &s).unwrap();
        fit(&two_blobs(90), 2, 2, &s).unwrap();
        assert_eq!(fit(&a, 2, 3, &s).unwrap().gmm, first.gmm);
    }

    #[test]
    fn degenerate_data_is_an_error_not_nan() {
        // All points on a line in 2-D and no regularisation: singular covariance.
        let pts: Vec<f64> = (0..40).flat_map(|i| [i as f64, 2.0 * i as f64]).collect();
        let s = EmSettings {
            reg_covar: 0.0,
            ..Default::default()
        };
        assert!(matches!(
            fit(&pts, 2, 2, &s),
            Err(FitError::IllConditioned { .. })
        ));
        // The default regularisation makes the same data fittable.
        assert!(fit(&pts, 2, 2, &EmSettings::default()).is_ok());
    }

    #[test]
    fn too_few_samples() {
        assert_eq!(
            fit(&[1.0, 2.0], 1, 3, &EmSettings::default()).unwrap_err(),
            FitError::TooFewSamples { n: 2, k: 3 }
        );
    }

    #[test]
    fn non_finite_or_negative_settings_are_refused() {
        let pts = two_blobs(40);
        for (tol, reg_covar) in [
            (f64::NAN, 1e-6),
            (f64::INFINITY, 1e-6),
            (-1.0, 1e-6),
            (1e-3, f64::NAN),
            (1e-3, f64::INFINITY),
            (1e-3, -1e-6),
        ] {
            let s = EmSettings {
                tol,
                reg_covar,
                ..Default::default()
            };
            assert!(
                matches!(fit(&pts, 2, 2, &s), Err(FitError::Settings(_))),
                "tol {tol}, reg_covar {reg_covar}"
            );
        }
    }
}

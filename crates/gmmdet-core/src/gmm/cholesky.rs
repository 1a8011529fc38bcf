//! The precision-Cholesky factor of a covariance, as scikit-learn's
//! `_compute_precision_cholesky`: `P = (L^-1)^T` for `Sigma = L L^T`, upper triangular with
//! `Sigma^-1 = P P^T`.
//!
//! EM needs one per component per M-step, tens of thousands in a COCO-sized selection sweep,
//! so it is a visible share of fitting. Both the factorisation and the triangular inverse run in
//! panels of four columns (rank-4 updates) over columns padded to whole 4-wide vectors (no
//! scalar tails), compiled for AVX2 + FMA when the CPU has them.

use nalgebra::DMatrix;

/// `P` for a symmetric positive-definite `cov`, `None` when the factorisation breaks down (a
/// pivot not positive, or a non-finite result).
pub(crate) fn precision_cholesky(cov: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA, checked just above.
        return unsafe { precision_cholesky_avx2(cov) };
    }
    precision_cholesky_in::<false>(cov)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn precision_cholesky_avx2(cov: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    precision_cholesky_in::<true>(cov)
}

/// `y += a x` over whole 4-wide chunks. `FUSED` only where FMA is an instruction: elsewhere
/// `mul_add` is a library call.
#[inline(always)]
fn axpy<const FUSED: bool>(y: &mut [f64], a: f64, x: &[f64]) {
    for (y, x) in y.chunks_exact_mut(4).zip(x.chunks_exact(4)) {
        // Fixed-size arrays, so the four lanes become one vector instruction.
        let y: &mut [f64; 4] = y.try_into().expect("chunks of 4");
        let x: &[f64; 4] = x.try_into().expect("chunks of 4");
        *y = std::array::from_fn(|i| madd::<FUSED>(a, x[i], y[i]));
    }
}

/// `y += sum_t a_t x_t` over whole 4-wide chunks: a rank-4 update of one column, so each
/// load and store of `y` carries four products.
#[inline(always)]
fn axpy4<const FUSED: bool>(y: &mut [f64], a: [f64; 4], x: [&[f64]; 4]) {
    let xs = x.map(|x| x.chunks_exact(4));
    let [x0, x1, x2, x3] = xs;
    for ((((y, x0), x1), x2), x3) in y.chunks_exact_mut(4).zip(x0).zip(x1).zip(x2).zip(x3) {
        let y: &mut [f64; 4] = y.try_into().expect("chunks of 4");
        let x: [&[f64; 4]; 4] = [x0, x1, x2, x3].map(|x| x.try_into().expect("chunks of 4"));
        *y = std::array::from_fn(|i| {
            let v = madd::<FUSED>(a[0], x[0][i], y[i]);
            let v = madd::<FUSED>(a[1], x[1][i], v);
            let v = madd::<FUSED>(a[2], x[2][i], v);
            madd::<FUSED>(a[3], x[3][i], v)
        });
    }
}

#[inline(always)]
fn madd<const FUSED: bool>(a: f64, x: f64, y: f64) -> f64 {
    if FUSED {
        a.mul_add(x, y)
    } else {
        y + a * x
    }
}

/// `P = (L^-1)^T` for `cov = L L^T` (d x d), or `None` when `cov` is not positive definite or
/// the result is not finite. Every step is `inline(always)` so that it is compiled with the
/// caller's target features.
#[inline(always)]
fn precision_cholesky_in<const FUSED: bool>(cov: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let d = cov.nrows();
    // Columns (of L) and rows (of L^-1) padded to whole vectors; each update also starts at a
    // multiple of 4, so it may touch up to three entries above the diagonal: those are never
    // read into the triangle kept (L's upper part holds leftovers of `cov`, L^-1's stays zero).
    let dp = d.div_ceil(4) * 4;
    let mut l = vec![0.0; dp * dp];
    for (j, col) in cov.as_slice().chunks_exact(d).enumerate() {
        l[j * dp..j * dp + d].copy_from_slice(col);
    }
    let inv_diag = factor_in_panels::<FUSED>(&mut l, d, dp)?;
    let x = invert_lower::<FUSED>(&l, &inv_diag, d, dp);
    // Checked on the slice: nalgebra's element iterator is far slower.
    let ok = inv_diag.iter().all(|&v| v > 0.0) && x.iter().all(|v| v.is_finite());
    ok.then(|| {
        let mut p = DMatrix::zeros(d, d);
        for (col, row) in p.as_mut_slice().chunks_exact_mut(d).zip(x.chunks_exact(dp)) {
            col.copy_from_slice(&row[..d]);
        }
        p
    })
}

/// Right-looking Cholesky in place on `l` (column-major, columns padded to `dp`), lower, in
/// panels of 4 columns: a panel is factored column by column, then every column to its right
/// takes the panel's rank-4 update in one pass (rather than one short axpy per column pair).
/// Returns `1 / L_jj` per column, or `None` at a pivot that is not positive (or NaN).
#[inline(always)]
fn factor_in_panels<const FUSED: bool>(l: &mut [f64], d: usize, dp: usize) -> Option<Vec<f64>> {
    let mut inv_diag = vec![0.0; d];
    for jb in (0..d).step_by(4) {
        let je = (jb + 4).min(d);
        for j in jb..je {
            let pivot = l[j * dp + j];
            // Not positive, or NaN.
            if pivot.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                return None;
            }
            let s = pivot.sqrt();
            inv_diag[j] = 1.0 / s;
            l[j * dp + j] = s;
            for v in &mut l[j * dp + j + 1..(j + 1) * dp] {
                *v *= inv_diag[j];
            }
            let (done, rest) = l.split_at_mut((j + 1) * dp);
            let lj = &done[j * dp..];
            for (q, col) in (j + 1..je).zip(rest.chunks_exact_mut(dp)) {
                let q0 = q & !3;
                axpy::<FUSED>(&mut col[q0..], -lj[q], &lj[q0..]);
            }
        }
        if je < jb + 4 {
            break; // a partial panel is the last one: nothing lies to its right
        }
        let (done, rest) = l.split_at_mut(je * dp);
        let panel: [&[f64]; 4] = std::array::from_fn(|t| &done[(jb + t) * dp..(jb + t + 1) * dp]);
        for (q, col) in (je..d).zip(rest.chunks_exact_mut(dp)) {
            let q0 = q & !3;
            let a = panel.map(|c| -c[q]);
            axpy4::<FUSED>(&mut col[q0..], a, panel.map(|c| &c[q0..]));
        }
    }
    Some(inv_diag)
}

/// X = L^-1 row by row, row-major (rows padded to `dp`): X_p = (e_p - sum_{t<p} L_pt X_t) /
/// L_pp, right-looking in blocks of 4 rows like the factorisation. Row p of X is column p of
/// P = X^T, so the rows are P's columns in nalgebra's column-major order.
#[inline(always)]
fn invert_lower<const FUSED: bool>(l: &[f64], inv_diag: &[f64], d: usize, dp: usize) -> Vec<f64> {
    let mut x = vec![0.0; d * dp];
    for q in 0..d {
        x[q * dp + q] = 1.0;
    }
    for pb in (0..d).step_by(4) {
        let pe = (pb + 4).min(d);
        for p in pb..pe {
            // Row p is zero beyond column p.
            let end = (p + 1).div_ceil(4) * 4;
            let (done, rest) = x.split_at_mut((p + 1) * dp);
            let xp = &mut done[p * dp..p * dp + end];
            for v in xp.iter_mut() {
                *v *= inv_diag[p];
            }
            for (q, row) in (p + 1..pe).zip(rest.chunks_exact_mut(dp)) {
                axpy::<FUSED>(&mut row[..end], -l[p * dp + q], xp);
            }
        }
        if pe < pb + 4 {
            break;
        }
        let (done, rest) = x.split_at_mut(pe * dp);
        let block: [&[f64]; 4] = std::array::from_fn(|t| &done[(pb + t) * dp..(pb + t) * dp + pe]);
        for (q, row) in (pe..d).zip(rest.chunks_exact_mut(dp)) {
            let a = std::array::from_fn(|t| -l[(pb + t) * dp + q]);
            axpy4::<FUSED>(&mut row[..pe], a, block);
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn inverts_the_covariance_on_both_paths() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        // Dimensions below, at and between whole vectors.
        for d in [1, 2, 3, 4, 5, 7, 8, 16, 51] {
            let a = DMatrix::from_fn(d, d, |_, _| rng.random_range(-1.0..1.0));
            let cov = &a * a.transpose() + DMatrix::identity(d, d) * 0.1;
            let plain = precision_cholesky_in::<false>(&cov).unwrap();
            for p in [precision_cholesky(&cov).unwrap(), plain.clone()] {
                assert!(
                    (0..d).all(|i| (0..i).all(|j| p[(i, j)] == 0.0)),
                    "d={d}: upper triangular"
                );
                let e = (p.transpose() * &cov * &p - DMatrix::identity(d, d))
                    .abs()
                    .max();
                assert!(e < 1e-9, "d={d}: |P^T Sigma P - I| = {e}");
                let gap = (&p - &plain).abs().max() / plain.abs().max();
                assert!(gap < 1e-12, "d={d}: paths differ by {gap}");
            }
        }
    }

    #[test]
    fn not_positive_definite_is_none() {
        let singular = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 4.0]);
        assert!(precision_cholesky(&singular).is_none());
        let nan = DMatrix::from_row_slice(2, 2, &[1.0, f64::NAN, f64::NAN, 1.0]);
        assert!(precision_cholesky(&nan).is_none());
        let inf = DMatrix::from_row_slice(1, 1, &[f64::INFINITY]);
        assert!(precision_cholesky(&inf).is_none());
    }
}

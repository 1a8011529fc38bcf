//! k-means for EM initialisation, as scikit-learn's `KMeans(n_init=1)`: greedy k-means++ seeding
//! (2 + ln k local trials per centre) drawing from numpy's random stream in scikit-learn's order,
//! then Lloyd iterations until the labels stop changing or the squared centre shift falls below
//! `tol * mean(var(X))`.

use nalgebra::DMatrix;

use super::numpy_random::NumpyRandomState;

pub const MAX_ITER: usize = 300;
pub const TOL: f64 = 1e-4;

/// Squared distance in eight independent partial sums: one serial chain would wait on the FMA
/// latency at every element (the compiler may not reorder an f64 sum), and k-means spends its
/// time here.
fn sq_dist(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    for (x, y) in ac.zip(bc) {
        for j in 0..8 {
            let t = x[j] - y[j];
            acc[j] += t * t;
        }
    }
    let pairs = [
        acc[0] + acc[4],
        acc[1] + acc[5],
        acc[2] + acc[6],
        acc[3] + acc[7],
    ];
    (pairs[0] + pairs[2]) + (pairs[1] + pairs[3]) + tail
}

/// k-means++ seeding over row-major `points` (`n` rows of `dim`). Returns `[k, dim]` centres.
pub fn plus_plus(points: &[f64], dim: usize, k: usize, rng: &mut NumpyRandomState) -> Vec<f64> {
    let n = points.len() / dim;
    let row = |i: usize| &points[i * dim..(i + 1) * dim];
    let trials = 2 + (k as f64).ln() as usize;
    let mut centres = Vec::with_capacity(k * dim);
    let first = rng.choice_uniform(n);
    centres.extend_from_slice(row(first));
    let mut closest: Vec<f64> = (0..n).map(|i| sq_dist(row(i), row(first))).collect();
    let mut pot: f64 = closest.iter().sum();
    let mut cumsum = vec![0.0; n];
    let mut candidate_dist = vec![0.0; n];
    for _ in 1..k {
        let mut acc = 0.0;
        for (c, d) in cumsum.iter_mut().zip(&closest) {
            acc += d;
            *c = acc;
        }
        let draws: Vec<f64> = (0..trials).map(|_| rng.random_sample() * pot).collect();
        let mut best: Option<(usize, f64, Vec<f64>)> = None;
        for r in draws {
            // searchsorted(cumsum, r), clipped to the last row.
            let cand = cumsum.partition_point(|&c| c < r).min(n - 1);
            let mut cand_pot = 0.0;
            for (i, cd) in candidate_dist.iter_mut().enumerate() {
                *cd = closest[i].min(sq_dist(row(i), row(cand)));
                cand_pot += *cd;
            }
            if best.as_ref().is_none_or(|b| cand_pot < b.1) {
                best = Some((cand, cand_pot, candidate_dist.clone()));
            }
        }
        let (cand, cand_pot, dist) = best.expect("at least two trials");
        centres.extend_from_slice(row(cand));
        pot = cand_pot;
        closest = dist;
    }
    centres
}

/// Full k-means: seeding, then Lloyd. Returns the label of every row.
pub fn labels(points: &[f64], dim: usize, k: usize, rng: &mut NumpyRandomState) -> Vec<usize> {
    let n = points.len() / dim;
    let row = |i: usize| &points[i * dim..(i + 1) * dim];
    let mut centres = plus_plus(points, dim, k, rng);
    let x = DMatrix::from_row_slice(n, dim, points);
    let tol = TOL * mean_variance(points, dim);
    let mut labels = vec![usize::MAX; n];
    let mut sums = vec![0.0; k * dim];
    let mut counts = vec![0usize; k];
    let mut strict = false;
    let mut bufs = AssignBuffers::new(n, dim, k);
    for _ in 0..MAX_ITER {
        let changed = assign(&x, &centres, &mut labels, &mut bufs);
        sums.iter_mut().for_each(|s| *s = 0.0);
        counts.iter_mut().for_each(|c| *c = 0);
        for (i, &l) in labels.iter().enumerate() {
            counts[l] += 1;
            for (s, x) in sums[l * dim..(l + 1) * dim].iter_mut().zip(row(i)) {
                *s += x;
            }
        }
        relocate_empty(points, dim, &centres, &labels, &mut sums, &mut counts);
        let mut shift = 0.0;
        for c in 0..k {
            let new = &mut sums[c * dim..(c + 1) * dim];
            if counts[c] > 0 {
                new.iter_mut().for_each(|s| *s /= counts[c] as f64);
            } else {
                new.copy_from_slice(&centres[c * dim..(c + 1) * dim]);
            }
            shift += sq_dist(new, &centres[c * dim..(c + 1) * dim]);
        }
        centres.copy_from_slice(&sums);
        if !changed {
            strict = true;
            break;
        }
        if shift <= tol {
            break;
        }
    }
    if !strict {
        assign(&x, &centres, &mut labels, &mut bufs);
    }
    labels
}

/// The centres transposed and the products of [`assign`], reused by every Lloyd iteration.
struct AssignBuffers {
    /// `dim x k`, one centre per column.
    ct: DMatrix<f64>,
    /// `n x k`, column-major.
    g: DMatrix<f64>,
    norms: Vec<f64>,
}

impl AssignBuffers {
    fn new(n: usize, dim: usize, k: usize) -> Self {
        Self {
            ct: DMatrix::zeros(dim, k),
            g: DMatrix::zeros(n, k),
            norms: vec![0.0; k],
        }
    }
}

/// Nearest centre for every row (first on ties); returns whether any label changed. Distances as
/// scikit-learn's Lloyd computes them, `|c|^2 - 2 x.c` (|x|^2 does not change the argmin), the
/// products in one GEMM.
fn assign(x: &DMatrix<f64>, centres: &[f64], labels: &mut [usize], b: &mut AssignBuffers) -> bool {
    let n = x.nrows();
    b.ct.as_mut_slice().copy_from_slice(centres);
    for (norm, c) in b.norms.iter_mut().zip(b.ct.column_iter()) {
        *norm = c.norm_squared();
    }
    x.mul_to(&b.ct, &mut b.g);
    let (gs, norms) = (b.g.as_slice(), &b.norms);
    let mut changed = false;
    for (i, l) in labels.iter_mut().enumerate() {
        let mut best = (0, f64::INFINITY);
        for (j, &cn) in norms.iter().enumerate() {
            let d = cn - 2.0 * gs[j * n + i];
            if d < best.1 {
                best = (j, d);
            }
        }
        changed |= *l != best.0;
        *l = best.0;
    }
    changed
}

/// scikit-learn's rule: an empty cluster takes the row farthest from its own centre.
fn relocate_empty(
    points: &[f64],
    dim: usize,
    centres: &[f64],
    labels: &[usize],
    sums: &mut [f64],
    counts: &mut [usize],
) {
    let empty: Vec<usize> = (0..counts.len()).filter(|&c| counts[c] == 0).collect();
    if empty.is_empty() {
        return;
    }
    let mut far: Vec<(f64, usize)> = points
        .chunks_exact(dim)
        .zip(labels)
        .enumerate()
        .map(|(i, (x, &l))| (sq_dist(x, &centres[l * dim..(l + 1) * dim]), i))
        .collect();
    far.sort_by(|a, b| b.0.total_cmp(&a.0));
    for (&target, &(_, i)) in empty.iter().zip(&far) {
        let x = &points[i * dim..(i + 1) * dim];
        let old = labels[i];
        if counts[old] <= 1 {
            continue; // moving it would empty its own cluster
        }
        for j in 0..dim {
            sums[old * dim + j] -= x[j];
            sums[target * dim + j] = x[j];
        }
        counts[old] -= 1;
        counts[target] = 1;
    }
}

fn mean_variance(points: &[f64], dim: usize) -> f64 {
    let n = (points.len() / dim) as f64;
    (0..dim)
        .map(|j| {
            let m = points.iter().skip(j).step_by(dim).sum::<f64>() / n;
            points
                .iter()
                .skip(j)
                .step_by(dim)
                .map(|x| (x - m) * (x - m))
                .sum::<f64>()
                / n
        })
        .sum::<f64>()
        / dim as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn blobs() -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let centres = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]];
        let mut pts = Vec::new();
        for c in centres {
            for _ in 0..50 {
                pts.push(c[0] + rng.random::<f64>() - 0.5);
                pts.push(c[1] + rng.random::<f64>() - 0.5);
            }
        }
        pts
    }

    #[test]
    fn separates_three_blobs() {
        let pts = blobs();
        let l = labels(&pts, 2, 3, &mut NumpyRandomState::new(0));
        for b in 0..3 {
            let first = l[b * 50];
            assert!(l[b * 50..(b + 1) * 50].iter().all(|&x| x == first));
        }
        assert!(l[0] != l[50] && l[50] != l[100] && l[0] != l[100]);
    }

    #[test]
    fn plus_plus_picks_distinct_rows_and_is_seeded() {
        let pts = blobs();
        let a = plus_plus(&pts, 2, 3, &mut NumpyRandomState::new(7));
        let b = plus_plus(&pts, 2, 3, &mut NumpyRandomState::new(7));
        assert_eq!(a, b);
        // Greedy seeding on well-separated blobs lands one centre in each blob.
        let mut blobs_hit: Vec<usize> = a
            .chunks(2)
            .map(|c| {
                if c[0] > 5.0 {
                    1
                } else if c[1] > 5.0 {
                    2
                } else {
                    0
                }
            })
            .collect();
        blobs_hit.sort();
        assert_eq!(blobs_hit, vec![0, 1, 2]);
    }

    #[test]
    fn no_cluster_stays_empty_with_duplicate_rows() {
        // Four identical rows and one outlier, k = 2: every label is still used by someone.
        let pts = vec![0.0, 0.0, 0.0, 0.0, 5.0];
        let l = labels(&pts, 1, 2, &mut NumpyRandomState::new(0));
        assert!(l.contains(&0) && l.contains(&1));
    }
}

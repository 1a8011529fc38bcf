//! The detection-lane product: detections are the lanes, `L` of them per tile, and every
//! component streams the tiles of a chunk in tile groups while its parameters stay in L1.
//!
//! Per component and tile group: centre (`d_i = x_i - mu_i`, row by row inside the column block
//! that first needs it, so the centring overlaps the FMAs), the upper-triangular product
//! `y = d P` in column blocks of 4 (`P` block-packed and zero-padded, the FMAs only where `P`
//! can be non-zero: none on the diagonal blocks' lower halves or past D, so the work depends
//! only on D, k and the batch size: [`lane_fmas`](super::simd::lane_fmas)), then `|y|^2`. A
//! quad (the partial tile's detections spread four lanes each, `plan::Path::Quad`) may ride
//! with the first group.

use super::pack::{packed_len, ClassParams};
use super::plan::tuning;
use super::simd::{even_groups, Simd, NEG_HALF_LOG2_E};

/// The transposed chunk as this product reads it.
pub(crate) struct Tiles<'a> {
    /// `[tile][dp][L]`.
    pub xt: &'a [f32],
    /// Tiles scored here (the chunk's whole tiles, and its partial one when a tile of its own).
    pub count: usize,
    /// The partial tile as a quad (`[dp][L]`), read only when `with_quad`.
    pub quad: &'a [f32],
    pub with_quad: bool,
}

/// Where one class's component values go.
pub(crate) struct Values<'a> {
    /// Scratch for one tile group's (and its quad's) centred rows, `[dp][tile in group][L]`.
    pub centred: &'a mut [f32],
    /// `[tile][k_max][L]`: component `c` of tile `t` at `(t k_max + c) L`.
    pub comp: &'a mut [f32],
    /// The quad's values, `[k_max][L]` (lane = detection in the partial tile).
    pub quad: &'a mut [f32],
}

/// Every component value (`log2` of the weighted density) of class `cls` for every tile and
/// the quad: component-major, so the component's factor stays in L1 while every group streams.
#[inline(always)]
pub(crate) fn class_values<S: Simd>(
    s: S,
    cls: &ClassParams,
    (dim, dp, k_max): (usize, usize, usize),
    tiles: &Tiles,
    out: &mut Values,
) {
    let l = S::L;
    let span = dp * l;
    let plen = packed_len(dp);
    for c in 0..cls.k {
        let mu = &cls.means[c * dp..(c + 1) * dp];
        let p = &cls.chol[c * plen..(c + 1) * plen];
        let cst = s.splat(cls.consts[c]);
        for (i, (t, g)) in even_groups(tiles.count, tuning(l).tiles_per_group).enumerate() {
            // The partial tile's quad rides with the first group.
            let quad = i == 0 && tiles.with_quad;
            let grp = &mut Group {
                xt: &tiles.xt[t * span..(t + g) * span],
                xq: tiles.quad,
                mu,
                p,
                dbuf: &mut out.centred[..(g + 1) * span],
            };
            let mut qn = s.splat(0.0);
            let norms = group_norms(s, grp, g, quad, dim, &mut qn);
            for (j, n) in norms.iter().take(g).enumerate() {
                s.store(
                    s.fma(*n, s.splat(NEG_HALF_LOG2_E), cst),
                    &mut out.comp[((t + j) * k_max + c) * l..],
                );
            }
            if quad {
                quad_values(s, qn, cls.consts[c], &mut out.quad[c * l..][..l / 4]);
            }
        }
    }
}

/// The one dispatch of the group width `T` (at most six, `Tuning::tiles_per_group`): a
/// constant so that the `T W` accumulators are an array the compiler keeps in registers.
#[inline(always)]
fn group_norms<S: Simd>(
    s: S,
    grp: &mut Group,
    g: usize,
    quad: bool,
    dim: usize,
    qn: &mut S::V,
) -> [S::V; 6] {
    match g {
        6 => with_quad::<S, 6>(s, grp, quad, dim, qn),
        5 => pad(with_quad::<S, 5>(s, grp, quad, dim, qn)),
        4 => pad(with_quad::<S, 4>(s, grp, quad, dim, qn)),
        3 => pad(with_quad::<S, 3>(s, grp, quad, dim, qn)),
        2 => pad(with_quad::<S, 2>(s, grp, quad, dim, qn)),
        _ => pad(with_quad::<S, 1>(s, grp, quad, dim, qn)),
    }
}

/// `T` norms widened to six (the extra ones unused).
fn pad<V: Copy, const T: usize>(v: [V; T]) -> [V; 6] {
    std::array::from_fn(|j| v[j.min(T - 1)])
}

/// The partial tile (`[dp][L]`, lanes past its detections zero) as a quad, laid out as a tile
/// (`[dp][L]`): lane `4a + c` holds detection `a` (for every column `c` of a block). One quad
/// per group: on AVX-512 six tiles' 24 accumulators, the row's four broadcasts and one load
/// leave registers for one quad's accumulator and its row. (A second quad, in the last two
/// registers, measured no faster than a tile of its own: docs/performance.md.)
pub(crate) fn spread_quad(tile: &[f32], l: usize, quad: &mut [f32]) {
    for (i, row) in quad.chunks_exact_mut(l).enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = tile[i * l + j / 4];
        }
    }
}

/// Component values of the quad's detections (into `out`, lane = detection in the partial
/// tile) from its squared norms, whose lane `4a + c` is column `c`'s share.
#[inline(always)]
fn quad_values<S: Simd>(s: S, norm: S::V, cst: f32, out: &mut [f32]) {
    let mut lanes = [0f32; 16];
    s.store(norm, &mut lanes);
    for (o, share) in out.iter_mut().zip(lanes.chunks_exact(4)) {
        *o = (share[0] + share[1] + share[2] + share[3]) * NEG_HALF_LOG2_E + cst;
    }
}

/// What one tile group's product reads and writes for one component: the group's tiles and
/// the partial tile's quad (each `[dp][L]`, transposed; read only where it rides along), the
/// component's mean and block-packed factor, and the buffer its centred rows go to.
struct Group<'a> {
    xt: &'a [f32],
    xq: &'a [f32],
    mu: &'a [f32],
    p: &'a [f32],
    dbuf: &'a mut [f32],
}

/// [`squared_norms`] of `T` tiles and, when `quad`, the group's quad.
#[inline(always)]
fn with_quad<S: Simd, const T: usize>(
    s: S,
    grp: &mut Group,
    quad: bool,
    dim: usize,
    qnorm: &mut S::V,
) -> [S::V; T] {
    if !quad {
        squared_norms::<S, T, 0>(s, grp, dim, &mut [])
    } else {
        squared_norms::<S, T, 1>(s, grp, dim, std::array::from_mut(qnorm))
    }
}

/// `|(x - mu) P|^2` for the T tiles of the group and its Q (0 or 1) quads (a quad's lane
/// `4a + c` is column `c`'s share, into `qnorm`), column block by column block. Each block
/// centres the rows its diagonal block meets first into `dbuf`, interleaved by row
/// (`[row][tile, then quad][lane]`, so one row slice feeds every tile) for the blocks after it:
/// the centring overlaps the FMAs instead of running as a pass of its own.
#[inline(always)]
fn squared_norms<S: Simd, const T: usize, const Q: usize>(
    s: S,
    grp: &mut Group,
    dim: usize,
    qnorm: &mut [S::V; Q],
) -> [S::V; T] {
    let mut norm = [s.splat(0.0); T];
    let mut off = 0;
    for b in 0..dim.div_ceil(4) {
        // Block b's packed rows: 0..4b + 4, four floats each.
        let p = &grp.p[off..off + 16 * (b + 1)];
        let (n, qn) = (&mut norm, &mut *qnorm);
        // The last block's columns past D are padding: its width is what is left of D. The one
        // dispatch of the width W: a constant so that the unrolled rows index without checks.
        match dim - 4 * b {
            1 => column_block::<S, T, Q, 1>(s, grp, p, b, n, qn),
            2 => column_block::<S, T, Q, 2>(s, grp, p, b, n, qn),
            3 => column_block::<S, T, Q, 3>(s, grp, p, b, n, qn),
            _ => column_block::<S, T, Q, 4>(s, grp, p, b, n, qn),
        }
        off += 16 * (b + 1);
    }
    norm
}

/// Columns `4b..4b + W` of `y = d P`, added squared into `norm` (and `qnorm`). Above the
/// diagonal block, per row T vector loads and W broadcasts feed W T independent FMA chains (16
/// with T = W = 4, more than FMA latency x ports needs), and each quad one FMA with the row's
/// four values (a quad's lanes are four detections times four columns); in the diagonal block
/// row 4b + r meets only columns r.. (P is upper-triangular), so no tile FMA multiplies a
/// stored zero (a quad's do: they share a vector with real values), and its rows are centred
/// here, from `xt` and `xq`, and kept in `dbuf` for the blocks to the right.
#[inline(always)]
fn column_block<S: Simd, const T: usize, const Q: usize, const W: usize>(
    s: S,
    grp: &mut Group,
    p: &[f32],
    b: usize,
    norm: &mut [S::V; T],
    qnorm: &mut [S::V; Q],
) {
    let Group {
        xt, xq, mu, dbuf, ..
    } = grp;
    let l = S::L;
    let span = mu.len() * l;
    let stride = (T + Q) * l;
    let mut acc = [[s.splat(0.0); W]; T];
    let mut qacc = [s.splat(0.0); Q];
    let (above, diagonal) = p.split_at(16 * b);
    let (done, rows) = dbuf.split_at_mut(4 * b * stride);
    for (pr, drow) in above.chunks_exact(4).zip(done.chunks_exact(stride)) {
        let q: [S::V; W] = std::array::from_fn(|c| s.splat(pr[c]));
        for (g, a) in acc.iter_mut().enumerate() {
            let v = s.load(&drow[g * l..]);
            for (ac, qc) in a.iter_mut().zip(q) {
                *ac = s.fma(v, qc, *ac);
            }
        }
        if Q > 0 {
            let row = s.splat4(pr);
            for (j, a) in qacc.iter_mut().enumerate() {
                *a = s.fma(s.load(&drow[(T + j) * l..]), row, *a);
            }
        }
    }
    // Sliced to their fixed lengths once, so the unrolled rows below index them unchecked.
    let x: [&[f32]; T] = std::array::from_fn(|g| &xt[g * span + 4 * b * l..][..W * l]);
    let xq: [&[f32]; Q] = std::array::from_fn(|j| &xq[j * span + 4 * b * l..][..W * l]);
    let (u, q, rows) = (
        &mu[4 * b..][..W],
        &diagonal[..4 * W],
        &mut rows[..W * stride],
    );
    let x = (&x, &xq);
    diagonal_row::<S, T, Q, W, 0>(s, x, u, q, rows, (&mut acc, &mut qacc));
    diagonal_row::<S, T, Q, W, 1>(s, x, u, q, rows, (&mut acc, &mut qacc));
    diagonal_row::<S, T, Q, W, 2>(s, x, u, q, rows, (&mut acc, &mut qacc));
    diagonal_row::<S, T, Q, W, 3>(s, x, u, q, rows, (&mut acc, &mut qacc));
    for (n, a) in norm.iter_mut().zip(&acc) {
        for &y in a {
            *n = s.fma(y, y, *n);
        }
    }
    for (n, &y) in qnorm.iter_mut().zip(&qacc) {
        *n = s.fma(y, y, *n);
    }
}

/// Row `4b + R` of the diagonal block (none past the block's width `W`): centred from `x` (and
/// the quad's from `xq`), kept in `rows`, and multiplied into columns `R..W` only (a quad's
/// into all four, the stored zeros among them). `R` is a constant so that every loop here has
/// a constant trip count and unrolls: with runtime rows the compiler left the accumulators of
/// wide groups in memory.
#[inline(always)]
#[allow(clippy::type_complexity)]
fn diagonal_row<S: Simd, const T: usize, const Q: usize, const W: usize, const R: usize>(
    s: S,
    (x, xq): (&[&[f32]; T], &[&[f32]; Q]),
    u: &[f32],
    q: &[f32],
    rows: &mut [f32],
    (acc, qacc): (&mut [[S::V; W]; T], &mut [S::V; Q]),
) {
    if R >= W {
        return;
    }
    let l = S::L;
    let u = s.splat(u[R]);
    // Broadcast once for every tile: left inside the loop, LLVM folded them into the FMAs as
    // memory operands, one load per tile instead of one per row.
    let qb: [S::V; W] = std::array::from_fn(|c| s.splat(q[4 * R + c]));
    for (g, a) in acc.iter_mut().enumerate() {
        let v = s.sub(s.load(&x[g][R * l..]), u);
        s.store(v, &mut rows[(R * (T + Q) + g) * l..]);
        for c in R..W {
            a[c] = s.fma(v, qb[c], a[c]);
        }
    }
    for (j, a) in qacc.iter_mut().enumerate() {
        let v = s.sub(s.load(&xq[j][R * l..]), u);
        s.store(v, &mut rows[(R * (T + Q) + T + j) * l..]);
        *a = s.fma(v, s.splat4(&q[4 * R..]), *a);
    }
}

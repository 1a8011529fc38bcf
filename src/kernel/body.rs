//! The kernel body, generic over the instruction set. Each `Simd` implementation is a zero-sized
//! token; its `#[target_feature]` entry point inlines this body so every primitive compiles to
//! that instruction set. Nothing here branches on logit values.

use super::{leftover, packed_len, Kernel, Partial};

/// The primitives the body needs, on vectors of `L` f32 lanes.
pub(crate) trait Simd: Copy {
    const L: usize;
    type V: Copy;
    fn splat(self, x: f32) -> Self::V;
    /// Loads the first `L` values of `a`.
    fn load(self, a: &[f32]) -> Self::V;
    /// Stores into the first `L` values of `a`.
    fn store(self, v: Self::V, a: &mut [f32]);
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    fn sub(self, a: Self::V, b: Self::V) -> Self::V;
    fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a * b + c`, fused where the hardware fuses.
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    fn max(self, a: Self::V, b: Self::V) -> Self::V;
    /// Lane-wise `if a > b { x } else { y }`.
    fn select_gt(self, a: Self::V, b: Self::V, x: Self::V, y: Self::V) -> Self::V;
    /// Round to the nearest integer (ties to even), as float.
    fn round(self, v: Self::V) -> Self::V;
    /// `2^n` for integer-valued `n` in [-126, 127].
    fn pow2i(self, n: Self::V) -> Self::V;
    /// `y 2^n` for integer-valued `n` in [-126, 127], rounded once (exact unless subnormal).
    #[inline(always)]
    fn scale2(self, y: Self::V, n: Self::V) -> Self::V {
        self.mul(y, self.pow2i(n))
    }
    /// For positive normal `v`: `(e, m)` with `v = m 2^e`, `m` in [1, 2).
    fn frexp(self, v: Self::V) -> (Self::V, Self::V);
    /// Lane `j` is `a[j % (L / 4)]`: one value per component of a group, for each of the
    /// four columns a lane vector of `leftover::Params` holds.
    fn splat_group(self, a: &[f32]) -> Self::V;
    /// Every lane `c (L / 4) + q` is the sum over the four `c` of those lanes: the four column
    /// shares of each component of a `leftover::Params` group.
    fn sum_quarters(self, v: Self::V) -> Self::V;
    /// Lane `j` is `a[j % 4]`: one packed row of a column block (four columns) for every
    /// detection of a quad (see `spread_quad`).
    fn splat4(self, a: &[f32]) -> Self::V;
    /// Lane `j` is `a[j * stride]` for `j < lanes`, 0 past them: one column of `lanes` rows.
    fn gather(self, a: &[f32], stride: usize, lanes: usize) -> Self::V;
}

/// `-log2(e) / 2`: the squared norm's factor in a component value kept in base 2.
pub(crate) const NEG_HALF_LOG2_E: f32 = -0.5 * std::f32::consts::LOG2_E;

/// `2^x` for `x <= 0` (Cephes exp2f: |relative error| < 2e-7; its range reduction `x - n` is
/// exact); clamped below (a NaN becomes -126 too: `max` returns its second operand then), so
/// no denormal and no NaN.
#[inline(always)]
pub(crate) fn exp2_neg<S: Simd>(s: S, x: S::V) -> S::V {
    let x = s.max(x, s.splat(-126.0));
    let n = s.round(x);
    let f = s.sub(x, n);
    let mut p = s.splat(1.535_336_2e-4);
    for c in [
        1.339_887_4e-3,
        9.618_437e-3,
        5.550_332_5e-2,
        2.402_264_8e-1,
        6.931_472e-1,
    ] {
        p = s.fma(p, f, s.splat(c));
    }
    s.scale2(s.fma(p, f, s.splat(1.0)), n)
}

/// `ln x` for positive normal x (Cephes logf, |relative error| < 2e-7).
#[inline(always)]
pub(crate) fn ln<S: Simd>(s: S, x: S::V) -> S::V {
    let (e, m) = s.frexp(x);
    let sqrt2 = s.splat(std::f32::consts::SQRT_2);
    let e = s.select_gt(m, sqrt2, s.add(e, s.splat(1.0)), e);
    let m = s.select_gt(m, sqrt2, s.mul(m, s.splat(0.5)), m);
    let f = s.sub(m, s.splat(1.0));
    let z = s.mul(f, f);
    let mut y = s.splat(7.037_683_6e-2);
    for c in [
        -1.151_461e-1,
        1.167_699_9e-1,
        -1.242_014_1e-1,
        1.424_932_3e-1,
        -1.666_805_8e-1,
        2.000_071_4e-1,
        -2.499_999_4e-1,
        3.333_333e-1,
    ] {
        y = s.fma(y, f, s.splat(c));
    }
    let y = s.mul(s.mul(y, f), z);
    let y = s.fma(e, s.splat(-2.121_944_4e-4), y);
    let y = s.fma(z, s.splat(-0.5), y);
    s.fma(e, s.splat(0.693_359_4), s.add(f, y))
}

/// Scores `m` rows (row-major, `dim` each) into the kernel's scratch.
#[inline(always)]
pub(crate) fn score_chunk<S: Simd>(s: S, k: &mut Kernel, rows: &[f32], m: usize, want_pc: bool) {
    let l = S::L;
    let (dim, dp) = (k.dim, k.dp);
    let tiles = m.div_ceil(l);
    let partial = k.partial(m);
    let lane_tiles = match partial {
        Partial::None | Partial::Tile => tiles,
        Partial::ComponentLanes | Partial::Quad => m / l,
    };
    let Kernel {
        classes,
        leftover: across,
        scratch: sc,
        k_max,
        ..
    } = k;
    let nc = classes.len();

    // Transpose to [tile][dim][lane], one gathered column per dimension; non-finite values
    // become 0 and clear the lane's valid flag (x - x is 0 exactly when x is finite). The lanes
    // past the frame (a count that depends on the frame size only) and the dimensions past D
    // are zero.
    let (zero, one) = (s.splat(0.0), s.splat(1.0));
    for t in 0..tiles {
        let xt = &mut sc.xt[t * dp * l..(t + 1) * dp * l];
        let lanes = l.min(m - t * l);
        let tile_rows = &rows[t * l * dim..(t * l + lanes) * dim];
        let mut ok = one;
        for (i, col) in xt.chunks_exact_mut(l).enumerate() {
            let x = if i < dim {
                let v = s.gather(&tile_rows[i..], dim, lanes);
                let finite = s.sub(v, v);
                ok = s.select_gt(one, finite, ok, zero);
                s.select_gt(one, finite, v, zero)
            } else {
                zero
            };
            s.store(x, col);
        }
        s.store(ok, &mut sc.valid[t * l..]);
        s.store(s.splat(f32::NEG_INFINITY), &mut sc.best[t * l..]);
        s.store(
            s.splat(classes.first().map_or(0, |c| c.class) as f32),
            &mut sc.best_class[t * l..],
        );
    }

    let span = dp * l;
    let tile = &sc.xt[lane_tiles * span..tiles * span];
    match partial {
        Partial::ComponentLanes => {
            leftover::score(s, across, tile, m % l, &mut sc.d, &mut sc.leftover)
        }
        Partial::Quad => spread_quad(tile, l, &mut sc.quad),
        Partial::None | Partial::Tile => {}
    }

    // Groups of up to six tiles where the registers allow it (32 on AVX-512: 24 accumulators,
    // the row's broadcasts and one load), else two: more tiles per group amortise the
    // broadcasts, the column blocks' set-up and the factor's trip through L1 over more FMAs.
    let widest = if S::L == 16 { 6 } else { 2 };
    let plen = packed_len(dp);
    let has_quad = partial == Partial::Quad;
    for (slot, cls) in classes.iter().enumerate() {
        // Component-major: the component's factor stays in L1 while every group streams.
        for c in 0..cls.k {
            let mu = &cls.means[c * dp..(c + 1) * dp];
            let p = &cls.chol[c * plen..(c + 1) * plen];
            let cst = s.splat(cls.consts[c]);
            for (i, (t, g)) in even_groups(lane_tiles, widest).enumerate() {
                // The partial tile's quad rides with the first group.
                let quad = i == 0 && has_quad;
                let grp = &mut Group {
                    xt: &sc.xt[t * span..(t + g) * span],
                    xq: &sc.quad,
                    mu,
                    p,
                    dbuf: &mut sc.d[..(g + 1) * span],
                };
                let mut qn = s.splat(0.0);
                let norms: [S::V; 6] = match g {
                    6 => with_quad::<S, 6>(s, grp, quad, dim, &mut qn),
                    5 => pad(with_quad::<S, 5>(s, grp, quad, dim, &mut qn)),
                    4 => pad(with_quad::<S, 4>(s, grp, quad, dim, &mut qn)),
                    3 => pad(with_quad::<S, 3>(s, grp, quad, dim, &mut qn)),
                    2 => pad(with_quad::<S, 2>(s, grp, quad, dim, &mut qn)),
                    _ => pad(with_quad::<S, 1>(s, grp, quad, dim, &mut qn)),
                };
                for (j, n) in norms.iter().take(g).enumerate() {
                    s.store(
                        s.fma(*n, s.splat(NEG_HALF_LOG2_E), cst),
                        &mut sc.comp[((t + j) * *k_max + c) * l..],
                    );
                }
                if quad {
                    let out = &mut sc.leftover[(slot * *k_max + c) * l..][..l / 4];
                    quad_values(s, qn, cls.consts[c], out);
                }
            }
        }
        // Log-sum-exp over components (in base 2, back to nats at the end), then the running
        // argmax over classes.
        let class_id = s.splat(cls.class as f32);
        for t in 0..tiles {
            let comp = if t < lane_tiles {
                &sc.comp[t * *k_max * l..]
            } else {
                &sc.leftover[slot * *k_max * l..]
            };
            // Sliced once into whole vectors, so the loads below need no bounds checks.
            let comp = comp[..cls.k * l].chunks_exact(l);
            let mx = comp
                .clone()
                .fold(s.splat(f32::NEG_INFINITY), |m, v| s.max(m, s.load(v)));
            let sum = comp.fold(s.splat(0.0), |a, v| {
                s.add(a, exp2_neg(s, s.sub(s.load(v), mx)))
            });
            let ll = s.fma(mx, s.splat(std::f32::consts::LN_2), ln(s, sum));
            if want_pc {
                s.store(ll, &mut sc.class_ll[(t * nc + slot) * l..]);
            }
            let best = s.load(&sc.best[t * l..]);
            let best_class = s.load(&sc.best_class[t * l..]);
            s.store(
                s.select_gt(ll, best, class_id, best_class),
                &mut sc.best_class[t * l..],
            );
            s.store(s.select_gt(ll, best, ll, best), &mut sc.best[t * l..]);
        }
    }
}

/// `(first tile, tiles)` of each group: whole groups of `widest`, then the rest as one.
pub(crate) fn groups(tiles: usize, widest: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..tiles)
        .step_by(widest)
        .map(move |t| (t, widest.min(tiles - t)))
}

/// `(first tile, tiles)` of each group: as few groups of at most `widest` as cover `tiles`, their
/// sizes differing by at most one (7 tiles: 3 + 4, not 6 + 1; a narrow group feeds fewer FMAs
/// per load).
fn even_groups(tiles: usize, widest: usize) -> impl Iterator<Item = (usize, usize)> {
    let n = tiles.div_ceil(widest);
    (0..n).map(move |i| {
        let first = i * tiles / n;
        (first, (i + 1) * tiles / n - first)
    })
}

fn pad<V: Copy, const T: usize>(v: [V; T]) -> [V; 6] {
    std::array::from_fn(|j| v[j.min(T - 1)])
}

/// The partial tile (`[dp][L]`, lanes past its detections zero) as a quad, laid out as a tile
/// (`[dp][L]`): lane `4a + c` holds detection `a` (for every column `c` of a block). One quad
/// per group: on AVX-512 six tiles' 24 accumulators, the row's four broadcasts and one load
/// leave registers for one quad's accumulator and its row. (A second quad, in the last two
/// registers, measured no faster than a tile of its own: COCO-sized k = 15, 104 detections.)
fn spread_quad(tile: &[f32], l: usize, quad: &mut [f32]) {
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
        // The last block's columns past D are padding: its width is what is left of D.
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

/// FMAs of [`squared_norms`] per component and tile: above each diagonal block every row meets
/// the block's columns, inside it only the upper half, past D nothing.
pub(crate) fn lane_fmas(dim: usize) -> usize {
    (0..dim.div_ceil(4))
        .map(|b| {
            let w = 4.min(dim - 4 * b);
            4 * b * w + w * (w + 1) / 2
        })
        .sum()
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
    // memory operands, one load each (60 per block instead of 10; 2-3% of a frame).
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

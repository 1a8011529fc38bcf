//! The SIMD vocabulary and math every path shares (a leaf: it imports nothing from the kernel):
//! the [`Simd`] primitives on vectors of `L` lanes, the base-2 exponential and the natural log
//! built from them, the lane-group iterators, and the detection-lane product's FMA count (what
//! the plan's cost model weighs). Nothing here branches on logit values.

/// The primitives the kernel needs, on vectors of `L` f32 lanes. Each implementation is a
/// zero-sized token (`avx512.rs`, `avx2.rs`, `portable.rs`) whose `#[target_feature]` entry point
/// inlines the generic driver, so every primitive compiles to that instruction set.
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
    /// four columns a lane vector of the component-lane packing holds.
    fn splat_group(self, a: &[f32]) -> Self::V;
    /// Every lane `c (L / 4) + q` is the sum over the four `c` of those lanes: the four column
    /// shares of each component of a component group.
    fn sum_quarters(self, v: Self::V) -> Self::V;
    /// Lane `j` is `a[j % 4]`: one packed row of a column block (four columns) for every
    /// detection of a quad (see `detection_lanes::spread_quad`).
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

/// `(first tile, tiles)` of each group: whole groups of `widest`, then the rest as one.
pub(crate) fn groups(tiles: usize, widest: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..tiles)
        .step_by(widest)
        .map(move |t| (t, widest.min(tiles - t)))
}

/// `(first tile, tiles)` of each group: as few groups of at most `widest` as cover `tiles`, their
/// sizes differing by at most one (7 tiles: 3 + 4, not 6 + 1; a narrow group feeds fewer FMAs
/// per load).
pub(crate) fn even_groups(tiles: usize, widest: usize) -> impl Iterator<Item = (usize, usize)> {
    let n = tiles.div_ceil(widest);
    (0..n).map(move |i| {
        let first = i * tiles / n;
        (first, (i + 1) * tiles / n - first)
    })
}

/// FMAs of the detection-lane product (`detection_lanes::squared_norms`) per component and tile: above each diagonal block every row meets
/// the block's columns, inside it only the upper half, past D nothing.
pub(crate) fn lane_fmas(dim: usize) -> usize {
    (0..dim.div_ceil(4))
        .map(|b| {
            let w = 4.min(dim - 4 * b);
            4 * b * w + w * (w + 1) / 2
        })
        .sum()
}

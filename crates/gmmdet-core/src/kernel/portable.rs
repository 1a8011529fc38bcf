//! Portable kernel: the driver on plain arrays of 8 lanes (the compiler vectorises what it can).
//! The same polynomials as the SIMD paths; multiply and add are not fused here.

use super::driver::{self, Params, Scratch};
use super::simd::Simd;

#[derive(Clone, Copy)]
pub(crate) struct Portable;

type V = [f32; 8];

#[inline(always)]
fn map(a: V, f: impl Fn(f32) -> f32) -> V {
    a.map(f)
}
#[inline(always)]
fn zip(a: V, b: V, f: impl Fn(f32, f32) -> f32) -> V {
    std::array::from_fn(|i| f(a[i], b[i]))
}

impl Simd for Portable {
    const L: usize = 8;
    type V = V;
    #[inline(always)]
    fn splat(self, x: f32) -> V {
        [x; 8]
    }
    #[inline(always)]
    fn load(self, a: &[f32]) -> V {
        a[..8].try_into().expect("8 lanes")
    }
    #[inline(always)]
    fn store(self, v: V, a: &mut [f32]) {
        a[..8].copy_from_slice(&v);
    }
    #[inline(always)]
    fn add(self, a: V, b: V) -> V {
        zip(a, b, |x, y| x + y)
    }
    #[inline(always)]
    fn sub(self, a: V, b: V) -> V {
        zip(a, b, |x, y| x - y)
    }
    #[inline(always)]
    fn mul(self, a: V, b: V) -> V {
        zip(a, b, |x, y| x * y)
    }
    #[inline(always)]
    fn fma(self, a: V, b: V, c: V) -> V {
        std::array::from_fn(|i| a[i] * b[i] + c[i])
    }
    #[inline(always)]
    fn max(self, a: V, b: V) -> V {
        zip(a, b, |x, y| if x > y { x } else { y })
    }
    #[inline(always)]
    fn select_gt(self, a: V, b: V, x: V, y: V) -> V {
        std::array::from_fn(|i| if a[i] > b[i] { x[i] } else { y[i] })
    }
    #[inline(always)]
    fn round(self, v: V) -> V {
        map(v, f32::round_ties_even)
    }
    #[inline(always)]
    fn pow2i(self, n: V) -> V {
        map(n, |n| f32::from_bits(((n as i32 + 127) as u32) << 23))
    }
    #[inline(always)]
    fn frexp(self, v: V) -> (V, V) {
        let e = map(v, |x| ((x.to_bits() >> 23) as i32 - 127) as f32);
        let m = map(v, |x| {
            f32::from_bits((x.to_bits() & 0x007f_ffff) | 0x3f80_0000)
        });
        (e, m)
    }
    #[inline(always)]
    fn splat_group(self, a: &[f32]) -> V {
        std::array::from_fn(|j| a[j % 2])
    }
    #[inline(always)]
    fn splat4(self, a: &[f32]) -> V {
        std::array::from_fn(|j| a[j % 4])
    }
    #[inline(always)]
    fn sum_quarters(self, v: V) -> V {
        // The same pairing as the SIMD paths: quarters [a b c d] + [c d a b], then neighbours.
        let h: V = std::array::from_fn(|i| v[i] + v[(i + 4) % 8]);
        std::array::from_fn(|i| h[i] + h[i ^ 2])
    }
    #[inline(always)]
    fn gather(self, a: &[f32], stride: usize, lanes: usize) -> V {
        std::array::from_fn(|j| if j < lanes { a[j * stride] } else { 0.0 })
    }
}

pub(super) fn score_chunk(p: &Params, sc: &mut Scratch, rows: &[f32], m: usize, want_pc: bool) {
    driver::score_chunk(Portable, p, sc, rows, m, want_pc)
}

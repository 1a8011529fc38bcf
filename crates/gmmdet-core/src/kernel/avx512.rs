//! AVX-512F kernel: 16 lanes.

use std::arch::x86_64::*;

use super::driver::{self, Params, Scratch};
use super::simd::Simd;

/// Exists only where `Isa::Avx512.supported()` (checked in `Kernel::with_isa`).
#[derive(Clone, Copy)]
pub(crate) struct Avx512;

// SAFETY (every block in this impl): an `Avx512` value is only used from `score_chunk`, which runs
// only after `Kernel::with_isa` verified AVX-512F at run time; loads and stores take slices
// of at least 16 floats (`&a[..16]` checks; `splat_group` 4), and `gather` asserts that the
// last lane it reads is inside its slice.
impl Simd for Avx512 {
    const L: usize = 16;
    type V = __m512;
    #[inline(always)]
    fn splat(self, x: f32) -> __m512 {
        unsafe { _mm512_set1_ps(x) }
    }
    #[inline(always)]
    fn load(self, a: &[f32]) -> __m512 {
        let a = &a[..16];
        unsafe { _mm512_loadu_ps(a.as_ptr()) }
    }
    #[inline(always)]
    fn store(self, v: __m512, a: &mut [f32]) {
        let a = &mut a[..16];
        unsafe { _mm512_storeu_ps(a.as_mut_ptr(), v) }
    }
    #[inline(always)]
    fn add(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_mul_ps(a, b) }
    }
    #[inline(always)]
    fn fma(self, a: __m512, b: __m512, c: __m512) -> __m512 {
        unsafe { _mm512_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn max(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_max_ps(a, b) }
    }
    #[inline(always)]
    fn select_gt(self, a: __m512, b: __m512, x: __m512, y: __m512) -> __m512 {
        unsafe { _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(a, b), y, x) }
    }
    #[inline(always)]
    fn round(self, v: __m512) -> __m512 {
        unsafe { _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(v) }
    }
    #[inline(always)]
    fn pow2i(self, n: __m512) -> __m512 {
        unsafe {
            _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(
                _mm512_cvtps_epi32(n),
                _mm512_set1_epi32(127),
            )))
        }
    }
    #[inline(always)]
    fn scale2(self, y: __m512, n: __m512) -> __m512 {
        unsafe { _mm512_scalef_ps(y, n) }
    }
    #[inline(always)]
    fn frexp(self, v: __m512) -> (__m512, __m512) {
        unsafe {
            let bits = _mm512_castps_si512(v);
            let e = _mm512_cvtepi32_ps(_mm512_sub_epi32(
                _mm512_srli_epi32::<23>(bits),
                _mm512_set1_epi32(127),
            ));
            let m = _mm512_or_si512(
                _mm512_and_si512(bits, _mm512_set1_epi32(0x007f_ffff)),
                _mm512_set1_epi32(0x3f80_0000),
            );
            (e, _mm512_castsi512_ps(m))
        }
    }
    #[inline(always)]
    fn splat_group(self, a: &[f32]) -> __m512 {
        let a = &a[..4];
        unsafe { _mm512_broadcast_f32x4(_mm_loadu_ps(a.as_ptr())) }
    }
    #[inline(always)]
    fn splat4(self, a: &[f32]) -> __m512 {
        self.splat_group(a) // four components per group here, so the same broadcast
    }
    #[inline(always)]
    fn sum_quarters(self, v: __m512) -> __m512 {
        unsafe {
            // 128-bit quarters [a b c d] + [c d a b], then + the neighbouring quarter.
            let h = _mm512_add_ps(v, _mm512_shuffle_f32x4::<0b01_00_11_10>(v, v));
            _mm512_add_ps(h, _mm512_shuffle_f32x4::<0b10_11_00_01>(h, h))
        }
    }
    #[inline(always)]
    fn gather(self, a: &[f32], stride: usize, lanes: usize) -> __m512 {
        // The last lane read is in `a`, and its offset fits the 32-bit indices.
        assert!(lanes <= 16 && (lanes == 0 || (lanes - 1) * stride < a.len().min(1 << 30)));
        let mask = ((1u32 << lanes) - 1) as u16;
        unsafe {
            let iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
            let offsets = _mm512_mullo_epi32(iota, _mm512_set1_epi32(stride as i32));
            _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), mask, offsets, a.as_ptr())
        }
    }
}

#[target_feature(enable = "avx512f")]
fn score_chunk_avx512(p: &Params, sc: &mut Scratch, rows: &[f32], m: usize, want_pc: bool) {
    driver::score_chunk(Avx512, p, sc, rows, m, want_pc)
}

pub(super) fn score_chunk(p: &Params, sc: &mut Scratch, rows: &[f32], m: usize, want_pc: bool) {
    // SAFETY: this kernel was built by `Kernel::with_isa(.., Isa::Avx512)`, which checked the CPU.
    unsafe { score_chunk_avx512(p, sc, rows, m, want_pc) }
}

#[target_feature(enable = "avx512f")]
fn keep_warm_avx512() {
    let v = std::hint::black_box(_mm512_set1_ps(1.0));
    std::hint::black_box(_mm512_fmadd_ps(v, v, v));
}

pub(super) fn keep_warm() {
    // SAFETY: called only for a kernel built by `Kernel::with_isa(.., Isa::Avx512)`, which
    // checked the CPU.
    unsafe { keep_warm_avx512() }
}

//! AVX2 + FMA kernel: 8 lanes.

use std::arch::x86_64::*;

use super::driver::{self, Params, Scratch};
use super::simd::Simd;

/// Exists only where `Isa::Avx2.supported()` (checked in `Kernel::with_isa`).
#[derive(Clone, Copy)]
pub(crate) struct Avx2;

// SAFETY (every block in this impl): an `Avx2` value is only used from `score_chunk`, which runs
// only after `Kernel::with_isa` verified AVX2 and FMA at run time; loads and stores take slices
// of at least 8 floats (`&a[..8]` checks; `splat4` 4), and `gather` asserts that the last lane
// it reads is inside its slice.
impl Simd for Avx2 {
    const L: usize = 8;
    type V = __m256;
    #[inline(always)]
    fn splat(self, x: f32) -> __m256 {
        unsafe { _mm256_set1_ps(x) }
    }
    #[inline(always)]
    fn load(self, a: &[f32]) -> __m256 {
        let a = &a[..8];
        unsafe { _mm256_loadu_ps(a.as_ptr()) }
    }
    #[inline(always)]
    fn store(self, v: __m256, a: &mut [f32]) {
        let a = &mut a[..8];
        unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) }
    }
    #[inline(always)]
    fn add(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_mul_ps(a, b) }
    }
    #[inline(always)]
    fn fma(self, a: __m256, b: __m256, c: __m256) -> __m256 {
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn max(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_max_ps(a, b) }
    }
    #[inline(always)]
    fn select_gt(self, a: __m256, b: __m256, x: __m256, y: __m256) -> __m256 {
        unsafe { _mm256_blendv_ps(y, x, _mm256_cmp_ps::<_CMP_GT_OQ>(a, b)) }
    }
    #[inline(always)]
    fn round(self, v: __m256) -> __m256 {
        unsafe { _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(v) }
    }
    #[inline(always)]
    fn pow2i(self, n: __m256) -> __m256 {
        unsafe {
            _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
                _mm256_cvtps_epi32(n),
                _mm256_set1_epi32(127),
            )))
        }
    }
    #[inline(always)]
    fn frexp(self, v: __m256) -> (__m256, __m256) {
        unsafe {
            let bits = _mm256_castps_si256(v);
            let e = _mm256_cvtepi32_ps(_mm256_sub_epi32(
                _mm256_srli_epi32::<23>(bits),
                _mm256_set1_epi32(127),
            ));
            let m = _mm256_or_si256(
                _mm256_and_si256(bits, _mm256_set1_epi32(0x007f_ffff)),
                _mm256_set1_epi32(0x3f80_0000),
            );
            (e, _mm256_castsi256_ps(m))
        }
    }
    #[inline(always)]
    fn splat_group(self, a: &[f32]) -> __m256 {
        // Both floats as one 64-bit pattern, broadcast.
        let pair = u64::from(a[0].to_bits()) | (u64::from(a[1].to_bits()) << 32);
        unsafe { _mm256_castpd_ps(_mm256_set1_pd(f64::from_bits(pair))) }
    }
    #[inline(always)]
    fn splat4(self, a: &[f32]) -> __m256 {
        let a = &a[..4];
        unsafe { _mm256_broadcast_ps(&_mm_loadu_ps(a.as_ptr())) }
    }
    #[inline(always)]
    fn sum_quarters(self, v: __m256) -> __m256 {
        unsafe {
            // 64-bit quarters [a b c d] + [c d a b], then + the neighbouring quarter.
            let h = _mm256_add_ps(v, _mm256_permute2f128_ps::<0x01>(v, v));
            _mm256_add_ps(h, _mm256_permute_ps::<0b01_00_11_10>(h))
        }
    }
    #[inline(always)]
    fn gather(self, a: &[f32], stride: usize, lanes: usize) -> __m256 {
        // The last lane read is in `a`, and its offset fits the 32-bit indices.
        assert!(lanes <= 8 && (lanes == 0 || (lanes - 1) * stride < a.len().min(1 << 30)));
        unsafe {
            let iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            // All bits set in the lanes to load: the gather reads a lane where its sign bit is.
            let mask =
                _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32(lanes as i32), iota));
            let offsets = _mm256_mullo_epi32(iota, _mm256_set1_epi32(stride as i32));
            _mm256_mask_i32gather_ps::<4>(_mm256_setzero_ps(), a.as_ptr(), offsets, mask)
        }
    }
}

#[target_feature(enable = "avx2,fma")]
fn score_chunk_avx2(p: &Params, sc: &mut Scratch, rows: &[f32], m: usize, want_pc: bool) {
    driver::score_chunk(Avx2, p, sc, rows, m, want_pc)
}

pub(super) fn score_chunk(p: &Params, sc: &mut Scratch, rows: &[f32], m: usize, want_pc: bool) {
    // SAFETY: called for a kernel built by `Kernel::with_isa(.., Isa::Avx2)`, which checked the
    // CPU.
    unsafe { score_chunk_avx2(p, sc, rows, m, want_pc) }
}

#[target_feature(enable = "avx2,fma")]
fn keep_warm_avx2() {
    let v = std::hint::black_box(_mm256_set1_ps(1.0));
    std::hint::black_box(_mm256_fmadd_ps(v, v, v));
}

pub(super) fn keep_warm() {
    // SAFETY: called only for a kernel built by `Kernel::with_isa(.., Isa::Avx2)`, which checked
    // the CPU.
    unsafe { keep_warm_avx2() }
}

//! The FMA throughput of one core: independent FMA chains, as many as the instruction set's
//! register file holds beside the probe's two constants, so that no accumulator spills (a
//! spilled chain adds a load and a store to every FMA and the probe reads low), and at least
//! enough to cover FMA latency x ports on the cores we run on (4 cycles x 2 ports).
//!
//! Included by `bench/kernel.rs` and by `tests/offline/bench_peak.rs`, which checks [`fmas`] and
//! [`flops`] against the FMAs the probe body issues, counted by a portable instantiation.

// Each includer uses a different part of this file.
#![allow(dead_code)]

use std::time::Instant;

use gmmdet_core::kernel::Isa;

/// Vector registers of each instruction set (x86-64: 32 ZMM with AVX-512, 16 YMM with AVX2).
pub const fn registers(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => 32,
        Isa::Avx2 => 16,
        Isa::Portable => 0,
    }
}

/// The probe's constants (the multiplier and the addend), held in registers beside the chains.
pub const CONSTANTS: usize = 2;

/// Independent FMA chains of the AVX-512 probe: 24 of 32 ZMM (room for the constants and for
/// the compiler's temporaries).
pub const AVX512_CHAINS: usize = 24;
/// Independent FMA chains of the AVX2 probe: 12 of 16 YMM (as above).
pub const AVX2_CHAINS: usize = 12;

/// FMAs one iteration of the probe loop issues on `isa` (one per chain; 0 without a probe).
pub const fn fmas(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => AVX512_CHAINS,
        Isa::Avx2 => AVX2_CHAINS,
        Isa::Portable => 0,
    }
}

/// FLOPs of `iters` iterations of the probe on `isa`: 2 per lane per FMA.
pub fn flops(isa: Isa, iters: u64) -> f64 {
    iters as f64 * fmas(isa) as f64 * isa.lanes() as f64 * 2.0
}

/// The probe's operations on one vector type.
pub trait Fma: Copy {
    type V: Copy;
    fn splat(self, x: f32) -> Self::V;
    /// `a * b + c`.
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    fn sum(self, v: Self::V) -> f32;
}

/// The probe body: `N` independent chains `x = x a + b`, `iters` times.
#[inline(always)]
pub fn chains<F: Fma, const N: usize>(f: F, iters: u64) -> f32 {
    let mut acc = [f.splat(1.0); N];
    let (a, b) = (f.splat(0.999_999), f.splat(1e-7));
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = f.fma(*x, a, b);
        }
    }
    acc.iter().map(|v| f.sum(*v)).sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::Fma;

    /// Used only inside `avx512` below, which runs only where AVX-512F was detected.
    #[derive(Clone, Copy)]
    pub struct Avx512;

    // SAFETY (every block in this impl): an `Avx512` value is used only from `avx512`, whose
    // caller checked AVX-512F at run time; no memory is touched.
    impl Fma for Avx512 {
        type V = __m512;
        #[inline(always)]
        fn splat(self, x: f32) -> __m512 {
            unsafe { _mm512_set1_ps(x) }
        }
        #[inline(always)]
        fn fma(self, a: __m512, b: __m512, c: __m512) -> __m512 {
            unsafe { _mm512_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        fn sum(self, v: __m512) -> f32 {
            unsafe { _mm512_reduce_add_ps(v) }
        }
    }

    /// Used only inside `avx2` below, which runs only where AVX2 and FMA were detected.
    #[derive(Clone, Copy)]
    pub struct Avx2;

    // SAFETY (every block in this impl): as for `Avx512`, with AVX2 and FMA; `sum` stores into
    // an array of 8 floats.
    impl Fma for Avx2 {
        type V = __m256;
        #[inline(always)]
        fn splat(self, x: f32) -> __m256 {
            unsafe { _mm256_set1_ps(x) }
        }
        #[inline(always)]
        fn fma(self, a: __m256, b: __m256, c: __m256) -> __m256 {
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        fn sum(self, v: __m256) -> f32 {
            let mut out = [0f32; 8];
            unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) };
            out.iter().sum()
        }
    }

    #[target_feature(enable = "avx512f")]
    pub fn avx512(iters: u64) -> f32 {
        super::chains::<Avx512, { super::AVX512_CHAINS }>(Avx512, iters)
    }

    #[target_feature(enable = "avx2,fma")]
    pub fn avx2(iters: u64) -> f32 {
        super::chains::<Avx2, { super::AVX2_CHAINS }>(Avx2, iters)
    }
}

/// One timed run of the probe, GFLOP/s; `None` for an instruction set without one.
fn run(isa: Isa, iters: u64) -> Option<f64> {
    let t = Instant::now();
    let sink = match isa {
        // SAFETY: `gflops` calls this only for instruction sets the CPU supports.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::avx512(iters) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::avx2(iters) },
        _ => return None,
    };
    std::hint::black_box(sink);
    Some(flops(isa, iters) / t.elapsed().as_secs_f64() / 1e9)
}

/// Best of several runs over about `seconds`, GFLOP/s; `None` where the CPU lacks `isa` or it
/// has no probe (portable).
pub fn gflops(isa: Isa, seconds: f64) -> Option<f64> {
    if !isa.supported() || fmas(isa) == 0 {
        return None;
    }
    let reps = ((seconds / 0.02).ceil() as usize).max(3);
    (0..reps)
        .filter_map(|_| run(isa, 2_000_000))
        .reduce(f64::max)
}

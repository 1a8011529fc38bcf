//! The kernel bench's FMA peak probe (bench/peak.rs) counts what its loop issues and fits the
//! register file it runs on.

#[path = "../../bench/peak.rs"]
mod peak;

use std::cell::Cell;

use gmmdet_core::kernel::Isa;
use peak::Fma;

/// A scalar instantiation of the probe body that counts its FMAs.
#[derive(Clone, Copy)]
struct Counting<'a>(&'a Cell<u64>);

impl Fma for Counting<'_> {
    type V = f32;
    fn splat(self, x: f32) -> f32 {
        x
    }
    fn fma(self, a: f32, b: f32, c: f32) -> f32 {
        self.0.set(self.0.get() + 1);
        a * b + c
    }
    fn sum(self, v: f32) -> f32 {
        v
    }
}

/// FMAs the probe body issues with `N` chains over `iters` iterations.
fn issued<const N: usize>(iters: u64) -> u64 {
    let count = Cell::new(0);
    peak::chains::<Counting, N>(Counting(&count), iters);
    count.get()
}

#[test]
fn the_reported_flops_are_the_fmas_the_probe_loop_issues() {
    let iters = 37;
    let counted = [
        (Isa::Avx512, issued::<{ peak::AVX512_CHAINS }>(iters)),
        (Isa::Avx2, issued::<{ peak::AVX2_CHAINS }>(iters)),
    ];
    for (isa, fmas) in counted {
        assert_eq!(fmas, peak::fmas(isa) as u64 * iters, "{isa:?}");
        let flops = fmas as f64 * isa.lanes() as f64 * 2.0;
        assert_eq!(peak::flops(isa, iters), flops, "{isa:?}");
    }
}

#[test]
fn the_probe_chains_fit_the_register_file_and_cover_fma_latency() {
    for isa in [Isa::Avx512, Isa::Avx2] {
        let chains = peak::fmas(isa);
        assert!(
            chains + peak::CONSTANTS < peak::registers(isa),
            "{isa:?}: {chains} chains and {} constants in {} registers",
            peak::CONSTANTS,
            peak::registers(isa)
        );
        // 4-cycle FMA latency x 2 ports: fewer chains could not reach the peak.
        assert!(chains >= 8, "{isa:?}");
    }
    assert_eq!(peak::gflops(Isa::Portable, 0.0), None);
}

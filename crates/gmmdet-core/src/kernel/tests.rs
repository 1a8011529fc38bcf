//! The kernel's paths against the f64 reference (`Gmm::log_likelihood` through
//! `Model::log_likelihoods`), on every instruction set this CPU has, each path forced and
//! asserted taken.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::plan::Path;
use super::{Isa, Kernel};
use crate::model::Model;
use crate::verdict::{Verdict, INVALID_INPUT};

/// The threshold of [`random_model`]'s models.
const THRESHOLD: f32 = -60.0;

/// A random softmax-head model (D = classes + 1) with every third class left without a GMM
/// and a threshold, so the per-class rows have gaps and both sides of the threshold run.
fn random_model(d: usize, k: usize, classes: usize, seed: u64) -> Model {
    assert_eq!(d, classes + 1);
    let base = crate::random_model(classes, k, seed);
    let gmms: Vec<_> = base
        .gmms()
        .iter()
        .enumerate()
        .map(|(c, g)| if c % 3 == 2 { None } else { g.clone() })
        .collect();
    let mut meta = base.meta().clone();
    for (info, g) in meta.classes.iter_mut().zip(&gmms) {
        info.has_gmm = g.is_some();
    }
    meta.threshold = Some(THRESHOLD as f64);
    Model::new(meta, gmms).unwrap()
}

fn isas() -> Vec<Isa> {
    [Isa::Avx512, Isa::Avx2, Isa::Portable]
        .into_iter()
        .filter(|i| i.supported())
        .collect()
}

/// `n` rows of dimension `d` near the class anchors (even rows) and far from them (odd rows,
/// spread 50), seeded.
fn rows(n: usize, d: usize, classes: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n * d)
        .map(|i| {
            let (r, j) = (i / d, i % d);
            let spread = if r % 2 == 0 { 1.0 } else { 50.0 };
            let anchor = if j == r % classes { 5.0 } else { -5.0 };
            (anchor + spread * rng.random_range(-1.0..1.0)) as f32
        })
        .collect()
}

/// Verdicts and per-class rows of `x`.
fn score(kernel: &mut Kernel, x: &[f32]) -> (Vec<Verdict>, Vec<f32>) {
    let n = x.len() / kernel.dim();
    let mut out = vec![Verdict::default(); n];
    let mut pc = vec![0f32; n * kernel.num_classes()];
    kernel.score(x, THRESHOLD, &mut out, Some(&mut pc));
    (out, pc)
}

/// Every row's likelihood, per-class rows and argmax within the documented bound of the f64
/// reference; flags as the threshold says.
fn assert_within_bound(model: &Model, x: &[f32], out: &[Verdict], pc: &[f32], what: &str) {
    let (d, classes) = (model.dim(), model.num_classes());
    let mut refs = vec![0.0; classes];
    for (r, v) in out.iter().enumerate() {
        // The reference on the f32 input: the bound is about the arithmetic.
        let xr: Vec<f64> = x[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
        let (ll, best) = model.max_log_likelihood(&xr);
        let tol = 1e-3 + 1e-5 * ll.abs();
        let got = v.max_log_likelihood as f64;
        assert!((got - ll).abs() <= tol, "{what} row {r}: {got} vs {ll}");
        model.log_likelihoods(&xr, &mut refs);
        for (c, &want) in refs.iter().enumerate() {
            let got = pc[r * classes + c] as f64;
            if want == f64::NEG_INFINITY {
                assert_eq!(got, want, "{what} row {r} class {c}");
            } else {
                let tol = 1e-3 + 1e-5 * want.abs();
                assert!(
                    (got - want).abs() <= tol,
                    "{what} row {r} class {c}: {got} vs {want}"
                );
            }
        }
        // The argmax may differ only where two classes are within the bound.
        if v.best_class as usize != best {
            assert!(
                (refs[v.best_class as usize] - ll).abs() <= tol,
                "{what} row {r}"
            );
        }
        assert!(v.valid(), "{what} row {r}");
        assert_eq!(
            v.accept(),
            v.max_log_likelihood >= THRESHOLD,
            "{what} row {r}"
        );
        assert_eq!(v.predicted_class, u32::MAX);
    }
}

/// One forced path: model shape `(d, k, classes)`, frame size from the lane count, and the L2
/// the plan assumes (`None`: this core's).
struct PathCase {
    shape: (usize, usize, usize),
    frame: fn(usize) -> usize,
    l2: Option<usize>,
    path: Path,
    what: &'static str,
}

/// Every path, both component-lane loop orders, a last column block of 3, several chunks.
const PATHS: [PathCase; 9] = [
    PathCase {
        shape: (16, 5, 15),
        frame: |l| 2 * l,
        l2: None,
        path: Path::WholeTiles,
        what: "whole tiles",
    },
    PathCase {
        shape: (16, 5, 15),
        frame: |_| 2 * super::CHUNK + 1,
        l2: None,
        path: Path::ComponentLanes,
        what: "three chunks, the last of one detection",
    },
    PathCase {
        shape: (16, 5, 15),
        frame: |_| 1,
        l2: None,
        path: Path::ComponentLanes,
        what: "component lanes, held",
    },
    PathCase {
        shape: (51, 5, 50),
        frame: |_| 1,
        l2: None,
        path: Path::ComponentLanes,
        what: "component lanes, streamed",
    },
    PathCase {
        shape: (21, 2, 20),
        frame: |l| l + 1,
        l2: Some(usize::MAX),
        path: Path::ComponentLanes,
        what: "component lanes after whole tiles, streamed",
    },
    PathCase {
        shape: (16, 5, 15),
        frame: |l| 2 * l - 1,
        l2: None,
        path: Path::OwnTile,
        what: "a tile of its own",
    },
    PathCase {
        shape: (51, 5, 50),
        frame: |l| 6 * l + l / 4,
        l2: Some(0),
        path: Path::Quad,
        what: "quad, COCO-sized",
    },
    PathCase {
        shape: (16, 15, 15),
        frame: |l| 2 * l + 1,
        l2: Some(0),
        path: Path::Quad,
        what: "quad, VOC-sized",
    },
    PathCase {
        shape: (7, 3, 6),
        frame: |l| 2 * l + 1,
        l2: Some(0),
        path: Path::Quad,
        what: "quad, last column block of 3",
    },
];

/// The kernel of `case` on `isa`, its path asserted, and its frame.
fn forced(case: &PathCase, isa: Isa) -> (Model, Kernel, Vec<f32>) {
    let (d, k, classes) = case.shape;
    let model = random_model(d, k, classes, d as u64);
    let mut kernel = Kernel::with_isa(&model, isa).unwrap();
    assert_eq!(kernel.isa(), isa);
    if let Some(l2) = case.l2 {
        kernel.params.plan.assume_core_l2(l2);
    }
    let n = (case.frame)(isa.lanes());
    assert_eq!(
        kernel.params.plan.path(n % super::CHUNK),
        case.path,
        "{isa:?} {}",
        case.what
    );
    (model, kernel, rows(n, d, classes, 1))
}

#[test]
fn every_path_on_every_isa_is_within_the_bound_of_the_f64_reference() {
    for isa in isas() {
        for case in &PATHS {
            let (model, mut kernel, x) = forced(case, isa);
            let (out, pc) = score(&mut kernel, &x);
            assert_within_bound(&model, &x, &out, &pc, &format!("{isa:?} {}", case.what));
        }
    }
}

#[test]
fn assorted_shapes_are_within_the_bound_of_the_f64_reference() {
    for isa in isas() {
        for (d, k, classes, n) in [
            (16, 5, 15, 200),
            (16, 5, 15, 96),
            (51, 5, 50, 129),
            (51, 5, 50, 100),
            (4, 1, 3, 17),
            (16, 15, 15, 1),
            (7, 3, 6, 300),
            (21, 2, 20, 9),
            (12, 3, 11, 7),
            (6, 2, 5, 33),
        ] {
            let model = random_model(d, k, classes, d as u64);
            let mut kernel = Kernel::with_isa(&model, isa).unwrap();
            let x = rows(n, d, classes, 1);
            let (out, pc) = score(&mut kernel, &x);
            assert_within_bound(&model, &x, &out, &pc, &format!("{isa:?} d={d} k={k} n={n}"));
        }
    }
}

/// FNV-1a over the verdicts' and per-class rows' bits.
fn digest(out: &[Verdict], pc: &[f32]) -> u64 {
    let words = out
        .iter()
        .flat_map(|v| [v.max_log_likelihood.to_bits(), v.best_class, v.flags])
        .chain(pc.iter().map(|v| v.to_bits()));
    words.fold(0xcbf2_9ce4_8422_2325, |h, w| {
        w.to_le_bytes()
            .iter()
            .fold(h, |h, &b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
    })
}

/// Digests of [`PATHS`]' results, in order, as the kernel computed them when it was re-laid
/// (issue 17; that re-layout was checked bit for bit against the one before by
/// bench/compare_scores.sh): any change of the f32 operations or their order on a path shows
/// here. FMA (AVX2) and unfused (portable) arithmetic round differently; no AVX-512 machine was
/// available to record its digests, so AVX-512 is held to the bound only.
const PINNED: [(Isa, [u64; 9]); 2] = [
    (
        Isa::Avx2,
        [
            0xfddc549c24fd57b8,
            0x164ab5591cd30456,
            0xfdcc8b7c5524f264,
            0xd88b6bb2089ab33d,
            0xce84ae13a9e29b59,
            0x678dd812950b67ec,
            0xa736aa2ee093cb84,
            0xf935df1bacc86ec4,
            0xc8203055429f2b6b,
        ],
    ),
    (
        Isa::Portable,
        [
            0x9664e66a786c4d4b,
            0x98e3644524e9c320,
            0xa12f49c2af00cde6,
            0xb2b7687c2ab65995,
            0x51917ef9587674b0,
            0x992e48af50b0fb4a,
            0x573aa95fd7eff5aa,
            0xf92a4f8e99e0198f,
            0x965a3b4cf2eb12a5,
        ],
    ),
];

#[test]
fn every_path_gives_its_pinned_bits() {
    for (isa, digests) in PINNED.iter().filter(|(i, _)| i.supported()) {
        let got: Vec<u64> = PATHS
            .iter()
            .map(|case| {
                let (_, mut kernel, x) = forced(case, *isa);
                let (out, pc) = score(&mut kernel, &x);
                digest(&out, &pc)
            })
            .collect();
        assert_eq!(got, digests, "{isa:?}: {got:#x?}");
    }
}

#[test]
fn a_partial_tile_after_whole_tiles_takes_the_component_lane_path_only_within_l2() {
    // Both packings together: 2.9 MB for the COCO-sized k = 5 shape (250 components at D =
    // 51), 1.7 MB for 200 components at D = 41; each on cores with L2 just below and just
    // above that (`tests/alloc/no_alloc.rs` scores a larger model as a quad).
    for (classes, below, above) in [(50, 2 << 20, 3 << 20), (40, 1280 << 10, 2 << 20)] {
        let model = crate::random_model(classes, 5, 0);
        for isa in isas() {
            let mut k = Kernel::with_isa(&model, isa).unwrap();
            let l = isa.lanes();
            let plan = &mut k.params.plan;
            assert!(below < plan.footprint() && plan.footprint() <= above);
            // As built: decided on this machine's L2.
            let fits = plan.footprint() <= super::cache::core_l2();
            let built = if fits {
                Path::ComponentLanes
            } else {
                Path::Quad
            };
            assert_eq!(plan.path(6 * l + 1), built, "{isa:?} {classes}");
            plan.assume_core_l2(below);
            assert_eq!(plan.path(6 * l + 1), Path::Quad, "{isa:?} {classes}");
            assert_eq!(plan.path(6 * l + l / 4 + 1), Path::OwnTile, "{isa:?}");
            assert_eq!(plan.path(1), Path::ComponentLanes, "{isa:?}");
            plan.assume_core_l2(above);
            assert_eq!(plan.path(6 * l + 1), Path::ComponentLanes, "{isa:?}");
        }
    }
}

/// Same flags and class row by row, log-likelihoods within 1e-5 relative (both NaN where
/// invalid).
fn assert_same_verdicts(a: &[Verdict], b: &[Verdict], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (r, (a, b)) in a.iter().zip(b).enumerate() {
        assert_eq!(
            (a.flags, a.best_class),
            (b.flags, b.best_class),
            "{what} row {r}"
        );
        let (p, q) = (a.max_log_likelihood, b.max_log_likelihood);
        assert!(
            (p.is_nan() && q.is_nan()) || (p - q).abs() <= 1e-5 * p.abs().max(1.0),
            "{what} row {r}: {p} vs {q}"
        );
    }
}

#[test]
fn partial_tiles_score_as_they_do_inside_whole_ones() {
    // A 128-row frame is whole tiles on every instruction set; its heads (1..40 rows) end in
    // a partial tile, which takes the component-lane path up to the plan's limit, else rides
    // as a quad, else is a tile of its own; then again with the component-lane path kept to
    // frames without a whole tile.
    let model = random_model(16, 5, 15, 4);
    let x = rows(128, 16, 15, 6);
    for isa in isas() {
        let lanes = isa.lanes();
        for quads in [false, true] {
            let mut k = Kernel::with_isa(&model, isa).unwrap();
            if quads {
                k.params.plan.assume_core_l2(0);
            }
            let after_whole = if quads {
                Path::Quad
            } else {
                Path::ComponentLanes
            };
            let plan = &k.params.plan;
            assert_eq!(plan.path(1), Path::ComponentLanes, "{isa:?}");
            assert_eq!(plan.path(2 * lanes), Path::WholeTiles, "{isa:?}");
            assert_eq!(plan.path(2 * lanes - 1), Path::OwnTile, "{isa:?}");
            for m in [lanes + 1, lanes + lanes / 4, 2 * lanes + 1] {
                assert_eq!(plan.path(m), after_whole, "{isa:?} m={m}");
            }
            let (all, _) = score(&mut k, &x);
            for n in 1..=40 {
                let (few, _) = score(&mut k, &x[..n * 16]);
                assert!(few.iter().all(|v| v.valid()));
                assert_same_verdicts(&all[..n], &few, &format!("{isa:?} n={n} {quads}"));
            }
        }
    }
}

#[test]
fn every_instruction_set_gives_the_same_verdicts() {
    let model = random_model(16, 5, 15, 3);
    let n = 250;
    let mut x = rows(n, 16, 15, 5);
    x[16 * 7 + 3] = f32::NAN;
    x[16 * 100] = f32::NEG_INFINITY;
    let runs: Vec<(Isa, Vec<Verdict>)> = isas()
        .into_iter()
        .map(|isa| {
            let mut k = Kernel::with_isa(&model, isa).unwrap();
            k.keep_warm(); // what a polling service runs between frames
            let mut out = vec![Verdict::default(); n];
            k.score(&x, THRESHOLD, &mut out, None);
            (isa, out)
        })
        .collect();
    let (_, first) = &runs[0];
    for (isa, out) in &runs[1..] {
        assert_same_verdicts(first, out, &format!("{isa:?}"));
    }
    assert!(!first[7].valid() && !first[100].valid() && first[8].valid());
}

#[test]
fn extreme_values_are_masked_not_propagated() {
    let model = random_model(5, 3, 4, 11);
    for isa in isas() {
        let mut k = Kernel::with_isa(&model, isa).unwrap();
        let mut out = vec![Verdict::default(); 40];
        let invalid = |out: &[Verdict]| {
            out.iter().all(|v| {
                v.flags == INVALID_INPUT
                    && v.max_log_likelihood.is_nan()
                    && v.best_class == u32::MAX
            })
        };
        k.score(&[f32::NAN; 40 * 5], THRESHOLD, &mut out, None);
        assert!(invalid(&out), "{isa:?}");
        // Finite logits whose likelihood overflows f32: invalid and rejected, as the
        // non-finite ones (never "valid" beside a likelihood that is not a number).
        for absurd in [1e20, 1e30, -3e38] {
            k.score(&[absurd; 40 * 5], THRESHOLD, &mut out, None);
            assert!(invalid(&out), "{isa:?} {absurd}");
        }
        // Far but representable: valid, rejected, a finite likelihood.
        k.score(&[1e4; 40 * 5], THRESHOLD, &mut out, None);
        assert!(
            out.iter()
                .all(|v| v.valid() && !v.accept() && v.max_log_likelihood.is_finite()),
            "{isa:?}"
        );
    }
}

#[test]
fn gmmdet_isa_names_the_instruction_set_or_is_refused() {
    assert_eq!(Isa::from_name("portable"), Some(Isa::Portable));
    assert_eq!(Isa::from_name("avx2"), Some(Isa::Avx2));
    assert_eq!(Isa::from_name("avx512"), Some(Isa::Avx512));
    assert_eq!(Isa::from_name("sse"), None);
}

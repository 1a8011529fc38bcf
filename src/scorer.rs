//! The scoring policy: logits in, verdicts out, into buffers the caller owns. A detection is
//! valid when all its logits are finite; a valid detection is accepted when its max class
//! log-likelihood is at least the model's threshold theta_OSE (every valid one when there is none).

use crate::kernel::{Isa, Kernel, KernelError};
use crate::model::Model;

/// Verdict flag: valid and not below the threshold (every valid detection when the model has none).
pub const ACCEPT: u32 = 1 << 0;
/// Verdict flag: a logit is NaN or infinite, or so large that the likelihood overflows f32; the
/// detection is rejected, its likelihood NaN.
pub const INVALID_INPUT: u32 = 1 << 1;
/// Verdict flag: the batch's logit dimension or head does not match the model; not scored.
pub const DIM_MISMATCH: u32 = 1 << 2;
/// Verdict flag: the class with the highest log-likelihood is not the detector's predicted
/// class (REFERENCE.md: 75-97% of such detections were errors).
pub const CLASS_DISAGREES: u32 = 1 << 3;

/// The verdict on one detection, laid out as it travels (`ipc_schemas/SCHEMA.md`): the scorer
/// writes these straight into shared memory.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Verdict {
    /// `max_i log p(l; G_i)`; NaN when the detection was not scored.
    pub max_log_likelihood: f32,
    /// The known class attaining it.
    pub best_class: u32,
    /// The detector's predicted class, echoed (`u32::MAX` when unknown).
    pub predicted_class: u32,
    /// [`ACCEPT`], [`INVALID_INPUT`], [`DIM_MISMATCH`], [`CLASS_DISAGREES`].
    pub flags: u32,
}

impl Verdict {
    pub fn valid(&self) -> bool {
        self.flags & (INVALID_INPUT | DIM_MISMATCH) == 0
    }
    pub fn accept(&self) -> bool {
        self.flags & ACCEPT != 0
    }
    /// Records the detector's predicted class and flags a disagreement with the best class.
    pub fn set_predicted(&mut self, class: u32) {
        self.predicted_class = class;
        let disagrees = self.valid() & (class != self.best_class);
        self.flags |= CLASS_DISAGREES * disagrees as u32;
    }
    /// The verdict for a detection that could not be scored.
    pub fn invalid() -> Self {
        Self {
            max_log_likelihood: f32::NAN,
            best_class: u32::MAX,
            predicted_class: u32::MAX,
            flags: INVALID_INPUT,
        }
    }
    /// The verdict for a detection of a batch the model cannot score.
    pub fn mismatch(predicted: u32) -> Self {
        Self {
            max_log_likelihood: f32::NAN,
            best_class: u32::MAX,
            predicted_class: predicted,
            flags: DIM_MISMATCH,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ScoreError {
    #[error("{logits} logit values are not {rows} rows of dimension {dim}")]
    Shape {
        logits: usize,
        rows: usize,
        dim: usize,
    },
    #[error(
        "per-class buffer holds {got} values, {rows} rows x {classes} classes need {expected}"
    )]
    PerClass {
        got: usize,
        rows: usize,
        classes: usize,
        expected: usize,
    },
}

/// A model ready to score: kernel parameters, scratch and threshold. Scoring takes `&mut self`
/// (the scratch); give each thread its own clone.
#[derive(Debug, Clone)]
pub struct Scorer {
    kernel: Kernel,
    threshold: f32,
    has_threshold: bool,
    /// The second core's own kernel scratch and the smallest frame it takes part in.
    second_core: Option<(Kernel, usize)>,
}

impl Scorer {
    pub fn new(model: &Model) -> Result<Self, KernelError> {
        Self::with_isa(model, Isa::detect())
    }

    /// A scorer on a chosen instruction set (tests and benchmarks compare them).
    pub fn with_isa(model: &Model, isa: Isa) -> Result<Self, KernelError> {
        Ok(Self {
            kernel: Kernel::with_isa(model, isa)?,
            threshold: model.threshold().map_or(f32::NEG_INFINITY, |t| t as f32),
            has_threshold: model.threshold().is_some(),
            second_core: None,
        })
    }

    /// Frames of at least `min_batch` detections (and at least two kernel chunks) are split in
    /// two at a chunk boundary and the second half is scored on a scoped thread: large frames
    /// take about half the time. The rows' results are bit-identical to one core's. That path
    /// spawns a thread per frame (an allocation and syscalls), so it is off by default and meant
    /// for frames where the kernel's time dwarfs a thread start (tens of microseconds).
    pub fn with_second_core(mut self, min_batch: usize) -> Self {
        self.second_core = Some((self.kernel.clone(), min_batch));
        self
    }

    pub fn dim(&self) -> usize {
        self.kernel.dim()
    }
    pub fn num_classes(&self) -> usize {
        self.kernel.num_classes()
    }
    pub fn has_threshold(&self) -> bool {
        self.has_threshold
    }

    /// See [`Kernel::keep_warm`]: for busy-polling loops between frames.
    pub fn keep_warm(&self) {
        self.kernel.keep_warm();
    }

    pub fn isa(&self) -> Isa {
        self.kernel.isa()
    }
    /// FLOPs per detection as the FMA limit counts them (see [`Kernel::flops_per_detection`]).
    pub fn flops_per_detection(&self) -> f64 {
        self.kernel.flops_per_detection()
    }

    /// Scores `out.len()` detections whose logits are `logits` (row-major, `dim` per row), and
    /// fills `per_class` (`[rows, num_classes]`) when given. Allocates nothing (on one core, the
    /// default; see [`Scorer::with_second_core`]); the work depends only on the batch size and
    /// the model, never on the values.
    pub fn score(
        &mut self,
        logits: &[f32],
        out: &mut [Verdict],
        per_class: Option<&mut [f32]>,
    ) -> Result<(), ScoreError> {
        let (d, c, n) = (self.dim(), self.num_classes(), out.len());
        if logits.len() != n * d {
            return Err(ScoreError::Shape {
                logits: logits.len(),
                rows: n,
                dim: d,
            });
        }
        if let Some(pc) = per_class.as_deref() {
            if pc.len() != n * c {
                return Err(ScoreError::PerClass {
                    got: pc.len(),
                    rows: n,
                    classes: c,
                    expected: n * c,
                });
            }
        }
        let threshold = self.threshold;
        const CHUNK: usize = crate::kernel::CHUNK;
        match self.second_core.as_mut() {
            Some((helper, min)) if n >= (*min).max(2 * CHUNK) => {
                let mid = (n / 2).div_ceil(CHUNK) * CHUNK;
                let (la, lb) = logits.split_at(mid * d);
                let (oa, ob) = out.split_at_mut(mid);
                let (pa, pb) = match per_class {
                    Some(pc) => {
                        let (a, b) = pc.split_at_mut(mid * c);
                        (Some(a), Some(b))
                    }
                    None => (None, None),
                };
                let kernel = &mut self.kernel;
                // The second half waits in a slot: whichever side takes it scores it, so a thread
                // that cannot be started (resource limits) costs time, not verdicts.
                let slot = std::sync::Mutex::new(Some((ob, pb)));
                let take = || slot.lock().map_or(None, |mut s| s.take());
                std::thread::scope(|s| {
                    let second = std::thread::Builder::new()
                        .name("gmmdet-score-2".into())
                        .spawn_scoped(s, || {
                            if let Some((ob, pb)) = take() {
                                score_rows(helper, threshold, lb, ob, pb);
                            }
                        });
                    score_rows(kernel, threshold, la, oa, pa);
                    if let Err(e) = second {
                        tracing::warn!("second scoring core unavailable: {e}");
                        if let Some((ob, pb)) = take() {
                            score_rows(kernel, threshold, lb, ob, pb);
                        }
                    }
                });
            }
            _ => score_rows(&mut self.kernel, threshold, logits, out, per_class),
        }
        Ok(())
    }
}

/// The kernel's (ll, class, valid) triples, written over the verdicts' first fields, then
/// turned into verdicts in place: no second buffer.
fn score_rows(
    kernel: &mut Kernel,
    threshold: f32,
    logits: &[f32],
    out: &mut [Verdict],
    mut per_class: Option<&mut [f32]>,
) {
    let (d, c, n) = (kernel.dim(), kernel.num_classes(), out.len());
    let mut start = 0;
    let mut triples = [(0f32, 0u32, false); crate::kernel::CHUNK];
    while start < n {
        let m = triples.len().min(n - start);
        let pc = per_class
            .as_deref_mut()
            .map(|pc| &mut pc[start * c..(start + m) * c]);
        kernel.score(&logits[start * d..(start + m) * d], &mut triples[..m], pc);
        for ((ll, best, valid), v) in triples[..m].iter().zip(&mut out[start..start + m]) {
            // Finite logits can still overflow the f32 likelihood (|l| near 1e19): invalid too.
            let valid = *valid & ll.is_finite();
            let accept = valid & (*ll >= threshold);
            *v = Verdict {
                max_log_likelihood: if valid { *ll } else { f32::NAN },
                best_class: *best,
                predicted_class: u32::MAX,
                flags: (ACCEPT * accept as u32) | (INVALID_INPUT * !valid as u32),
            };
        }
        start += m;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::Partial;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A random softmax-head model (D = classes + 1) with every third class left without a GMM
    /// and a threshold, so both sides of the policy run.
    fn random_model(d: usize, k: usize, classes: usize, seed: u64) -> Model {
        assert_eq!(d, classes + 1);
        let base = crate::synthetic::random_model(classes, k, seed);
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
        meta.threshold = Some(-60.0);
        Model::new(meta, gmms).unwrap()
    }

    /// `n` rows of D = 16 near the anchors of a 15-class model (row r's class is r % 15).
    fn near_anchors(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
        (0..n * 16)
            .map(|i| if i % 16 == (i / 16) % 15 { 5.0 } else { -5.0 } + rng.random_range(-3.0..3.0))
            .collect()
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

    fn isas() -> Vec<Isa> {
        [Isa::Avx512, Isa::Avx2, Isa::Portable]
            .into_iter()
            .filter(|i| i.supported())
            .collect()
    }

    #[test]
    fn f32_kernel_is_within_the_documented_bound_of_the_f64_reference() {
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
                within_bound(isa, d, k, classes, n, false);
            }
        }
    }

    #[test]
    fn a_partial_tile_after_whole_tiles_takes_the_component_lane_path_only_within_l2() {
        // Both packings together: 2.9 MB for the COCO-sized k = 5 shape (250 components at
        // D = 51), 1.7 MB for 200 components at D = 41; each on cores with L2 just below and
        // just above that (`tests/no_alloc.rs` scores a larger model as a quad).
        for (classes, below, above) in [(50, 2 << 20, 3 << 20), (40, 1280 << 10, 2 << 20)] {
            let model = crate::synthetic::random_model(classes, 5, 0);
            for isa in isas() {
                let mut s = Scorer::with_isa(&model, isa).unwrap();
                let l = isa.lanes();
                // As built: decided on this machine's L2.
                let fits = s.kernel.leftover.footprint() <= crate::kernel::cache::core_l2();
                let built = if fits {
                    Partial::ComponentLanes
                } else {
                    Partial::Quad
                };
                assert_eq!(s.kernel.partial(6 * l + 1), built, "{isa:?} {classes}");
                s.kernel.leftover.assume_core_l2(below);
                assert_eq!(
                    s.kernel.partial(6 * l + 1),
                    Partial::Quad,
                    "{isa:?} {classes}"
                );
                assert_eq!(
                    s.kernel.partial(6 * l + l / 4 + 1),
                    Partial::Tile,
                    "{isa:?} {classes}"
                );
                assert_eq!(s.kernel.partial(1), Partial::ComponentLanes, "{isa:?}");
                s.kernel.leftover.assume_core_l2(above);
                assert_eq!(
                    s.kernel.partial(6 * l + 1),
                    Partial::ComponentLanes,
                    "{isa:?} {classes}"
                );
            }
        }
    }

    #[test]
    fn partial_tiles_as_quads_are_within_the_bound() {
        // With the component-lane path kept to frames without a whole tile, a partial tile of
        // up to a quad's detections rides with the whole tiles (100 and 33 rows on AVX-512, 50
        // and 17 with 8 lanes), a last column block of 3 (D = 7) among them.
        for isa in isas() {
            let l = isa.lanes();
            for (d, k, classes) in [(51, 5, 50), (16, 15, 15), (7, 3, 6)] {
                for n in [6 * l + l / 4, 2 * l + 1] {
                    within_bound(isa, d, k, classes, n, true);
                }
            }
        }
    }

    fn within_bound(isa: Isa, d: usize, k: usize, classes: usize, n: usize, quads: bool) {
        {
            let model = random_model(d, k, classes, d as u64);
            let mut scorer = Scorer::with_isa(&model, isa).unwrap();
            assert_eq!(scorer.isa(), isa);
            if quads {
                scorer.kernel.leftover.assume_core_l2(0);
                assert_eq!(scorer.kernel.partial(n), Partial::Quad, "{isa:?} n={n}");
            }
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            // Near the clusters, and far away (spread 1..50).
            let rows: Vec<f64> = (0..n * d)
                .map(|i| {
                    let (r, j) = (i / d, i % d);
                    let spread = if r % 2 == 0 { 1.0 } else { 50.0 };
                    (if j == r % classes { 5.0 } else { -5.0 })
                        + spread * rng.random_range(-1.0..1.0)
                })
                .collect();
            let x32: Vec<f32> = rows.iter().map(|&v| v as f32).collect();
            let mut out = vec![Verdict::default(); n];
            let mut pc = vec![0f32; n * classes];
            scorer.score(&x32, &mut out, Some(&mut pc)).unwrap();
            let mut refs = vec![0.0; classes];
            for r in 0..n {
                let x = &rows[r * d..(r + 1) * d];
                // The reference on the f32-rounded input: the bound is about the arithmetic.
                let xr: Vec<f64> = x32[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
                let (ll, best) = model.max_log_likelihood(&xr);
                let tol = 1e-3 + 1e-5 * ll.abs();
                assert!(
                    (out[r].max_log_likelihood as f64 - ll).abs() <= tol,
                    "d={d} k={k} row {r}: {} vs {ll}",
                    out[r].max_log_likelihood
                );
                model.log_likelihoods(&xr, &mut refs);
                for c in 0..classes {
                    let (got, want) = (pc[r * classes + c] as f64, refs[c]);
                    if want == f64::NEG_INFINITY {
                        assert_eq!(got, want);
                    } else {
                        assert!(
                            (got - want).abs() <= 1e-3 + 1e-5 * want.abs(),
                            "class {c}: {got} vs {want}"
                        );
                    }
                }
                // The argmax may differ only where two classes are within the bound.
                if out[r].best_class as usize != best {
                    assert!((refs[out[r].best_class as usize] - ll).abs() <= tol);
                }
                assert!(out[r].valid());
                assert_eq!(out[r].accept(), out[r].max_log_likelihood >= -60.0);
                let _ = x;
            }
        }
    }

    #[test]
    fn every_instruction_set_gives_the_same_verdicts() {
        let model = random_model(16, 5, 15, 3);
        let n = 250;
        let mut x = near_anchors(n, &mut ChaCha8Rng::seed_from_u64(5));
        x[16 * 7 + 3] = f32::NAN;
        x[16 * 100] = f32::NEG_INFINITY;
        let runs: Vec<(Isa, Vec<Verdict>)> = isas()
            .into_iter()
            .map(|isa| {
                let mut out = vec![Verdict::default(); n];
                let mut scorer = Scorer::with_isa(&model, isa).unwrap();
                scorer.keep_warm(); // what a polling service runs between frames
                scorer.score(&x, &mut out, None).unwrap();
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
    fn partial_tiles_score_as_they_do_inside_whole_ones() {
        // A 128-row frame is whole tiles on every instruction set; the heads of it (1..40 rows)
        // end in a partial tile, which takes the component-lane path up to the kernel's
        // limits, else rides as quads with the whole tiles, else is a tile of its own (each
        // asserted to be taken here); then again with the component-lane path kept to frames
        // without a whole tile.
        let model = random_model(16, 5, 15, 4);
        let x = near_anchors(128, &mut ChaCha8Rng::seed_from_u64(6));
        for isa in isas() {
            let lanes = isa.lanes();
            for quads in [false, true] {
                let mut s = Scorer::with_isa(&model, isa).unwrap();
                if quads {
                    s.kernel.leftover.assume_core_l2(0);
                }
                let path = |m: usize| s.kernel.partial(m);
                assert_eq!(path(1), Partial::ComponentLanes, "{isa:?}");
                assert_eq!(path(2 * lanes), Partial::None, "{isa:?}");
                assert_eq!(path(2 * lanes - 1), Partial::Tile, "{isa:?}");
                let after_whole = [lanes + 1, lanes + lanes / 4, 2 * lanes + 1];
                for m in after_whole {
                    let want = if quads {
                        Partial::Quad
                    } else {
                        Partial::ComponentLanes
                    };
                    assert_eq!(path(m), want, "{isa:?} m={m}");
                }
                let mut all = vec![Verdict::default(); 128];
                s.score(&x, &mut all, None).unwrap();
                for n in 1..=40 {
                    let mut few = vec![Verdict::default(); n];
                    s.score(&x[..n * 16], &mut few, None).unwrap();
                    assert!(few.iter().all(|v| v.valid()));
                    assert_same_verdicts(&all[..n], &few, &format!("{isa:?} n={n} {quads}"));
                }
            }
        }
    }

    #[test]
    fn the_second_core_gives_the_same_results() {
        let model = random_model(16, 5, 15, 8);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for n in [300, 1000, 1001] {
            let mut x = near_anchors(n, &mut rng);
            x[16 * (n - 1)] = f32::NAN; // in the second half
            let mut one = Scorer::new(&model).unwrap();
            let mut two = Scorer::new(&model).unwrap().with_second_core(256);
            let (mut a, mut b) = (vec![Verdict::default(); n], vec![Verdict::default(); n]);
            let (mut pa, mut pb) = (vec![0f32; n * 15], vec![0f32; n * 15]);
            one.score(&x, &mut a, Some(&mut pa)).unwrap();
            two.score(&x, &mut b, Some(&mut pb)).unwrap();
            let bits = |v: &[Verdict]| -> Vec<(u32, u32, u32)> {
                v.iter()
                    .map(|v| (v.max_log_likelihood.to_bits(), v.best_class, v.flags))
                    .collect()
            };
            assert_eq!(bits(&a), bits(&b), "n={n}");
            assert_eq!(
                pa.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                pb.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
            assert!(!b[n - 1].valid() && b[0].valid());
        }
    }

    #[test]
    fn extreme_values_are_masked_not_propagated() {
        let model = random_model(5, 3, 4, 11);
        for isa in isas() {
            let mut s = Scorer::with_isa(&model, isa).unwrap();
            let mut out = vec![Verdict::default(); 40];
            s.score(&vec![f32::NAN; 40 * 5], &mut out, None).unwrap();
            assert!(
                out.iter()
                    .all(|v| v.flags == INVALID_INPUT && v.max_log_likelihood.is_nan()),
                "{isa:?}"
            );
            // Finite logits whose likelihood overflows f32: invalid and rejected, as the
            // non-finite ones (never "valid" beside a likelihood that is not a number).
            for absurd in [1e20, 1e30, -3e38] {
                s.score(&vec![absurd; 40 * 5], &mut out, None).unwrap();
                assert!(
                    out.iter()
                        .all(|v| v.flags == INVALID_INPUT && v.max_log_likelihood.is_nan()),
                    "{isa:?} {absurd}"
                );
            }
            // Far but representable: valid, rejected, a finite likelihood.
            s.score(&vec![1e4; 40 * 5], &mut out, None).unwrap();
            assert!(
                out.iter()
                    .all(|v| v.valid() && !v.accept() && v.max_log_likelihood.is_finite()),
                "{isa:?}"
            );
        }
    }

    #[test]
    fn non_finite_rows_are_invalid_and_rejected_others_untouched() {
        let model = random_model(4, 2, 3, 9);
        let mut scorer = Scorer::new(&model).unwrap();
        let rows = [
            5.0,
            -5.0,
            -5.0,
            -5.0,
            f32::NAN,
            0.0,
            0.0,
            0.0,
            1.0,
            f32::INFINITY,
            0.0,
            0.0,
            -5.0,
            5.0,
            -5.0,
            -5.0,
        ];
        let mut out = vec![Verdict::default(); 4];
        scorer.score(&rows, &mut out, None).unwrap();
        assert!(out[0].valid() && out[3].valid() && !out[1].valid() && !out[2].valid());
        assert!(!out[1].accept() && !out[2].accept() && out[1].max_log_likelihood.is_nan());
        assert_eq!(out[1].flags, INVALID_INPUT);
        let mut single = vec![Verdict::default(); 1];
        scorer.score(&rows[12..], &mut single, None).unwrap();
        assert_eq!(single[0], out[3]);
    }

    #[test]
    fn predicted_class_disagreement_is_flagged_for_valid_detections_only() {
        let mut v = Verdict {
            max_log_likelihood: -3.0,
            best_class: 2,
            predicted_class: u32::MAX,
            flags: ACCEPT,
        };
        v.set_predicted(2);
        assert_eq!(v.flags, ACCEPT);
        v.set_predicted(1);
        assert_eq!(v.flags, ACCEPT | CLASS_DISAGREES);
        let mut m = Verdict::mismatch(4);
        m.set_predicted(4);
        assert_eq!(m.flags, DIM_MISMATCH);
        assert!(!m.valid() && !m.accept());
    }

    #[test]
    fn buffer_shapes_are_checked() {
        let mut scorer = Scorer::new(&random_model(4, 2, 3, 9)).unwrap();
        let mut out = vec![Verdict::default(); 2];
        assert!(matches!(
            scorer.score(&[0.0; 7], &mut out, None),
            Err(ScoreError::Shape { .. })
        ));
        assert!(matches!(
            scorer.score(&[0.0; 8], &mut out, Some(&mut [0.0; 5])),
            Err(ScoreError::PerClass { .. })
        ));
    }
}

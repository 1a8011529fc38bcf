//! The scoring policy: logits in, verdicts out, into buffers the caller owns. A detection is
//! valid when all its logits are finite; a valid detection is accepted when its max class
//! log-likelihood is at least the model's threshold theta_OSE (every valid one when there is none).

use crate::kernel::{Isa, Kernel, KernelError, CHUNK};
use crate::model::Model;
use crate::verdict::Verdict;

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
    /// A scorer on [`Isa::chosen`]: the best this CPU has, unless `GMMDET_ISA` says otherwise.
    pub fn new(model: &Model) -> Result<Self, KernelError> {
        Self::with_isa(model, Isa::chosen()?)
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
    /// two at a chunk boundary and the second half is scored on a scoped thread, so two cores
    /// share a large frame. The rows' results are bit-identical to one core's. That path spawns
    /// a thread per frame (an allocation and syscalls), so it is off by default and meant for
    /// frames where the kernel's time dwarfs a thread start (docs/performance.md).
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
        self.check_shapes(logits, out.len(), per_class.as_deref())?;
        let n = out.len();
        let threshold = self.threshold;
        match self.second_core.as_mut() {
            Some((helper, min)) if n >= (*min).max(2 * CHUNK) => {
                let halves = Halves::split(logits, out, per_class, self.kernel.dim(), n);
                score_on_two_cores(&mut self.kernel, helper, threshold, halves);
            }
            _ => self.kernel.score(logits, threshold, out, per_class),
        }
        Ok(())
    }

    fn check_shapes(
        &self,
        logits: &[f32],
        n: usize,
        per_class: Option<&[f32]>,
    ) -> Result<(), ScoreError> {
        let (d, c) = (self.dim(), self.num_classes());
        if logits.len() != n * d {
            return Err(ScoreError::Shape {
                logits: logits.len(),
                rows: n,
                dim: d,
            });
        }
        match per_class {
            Some(pc) if pc.len() != n * c => Err(ScoreError::PerClass {
                got: pc.len(),
                rows: n,
                classes: c,
                expected: n * c,
            }),
            _ => Ok(()),
        }
    }
}

/// A frame cut in two at a chunk boundary near its middle: logits, verdicts and per-class rows
/// of each half. Each row's result is bit-identical to one core's (the chunks are the same).
struct Halves<'a> {
    first: Half<'a>,
    second: Half<'a>,
}

type Half<'a> = (&'a [f32], &'a mut [Verdict], Option<&'a mut [f32]>);

impl<'a> Halves<'a> {
    fn split(
        logits: &'a [f32],
        out: &'a mut [Verdict],
        per_class: Option<&'a mut [f32]>,
        d: usize,
        n: usize,
    ) -> Self {
        let mid = (n / 2).div_ceil(CHUNK) * CHUNK;
        let c = per_class.as_deref().map_or(0, |pc| pc.len() / n);
        let (la, lb) = logits.split_at(mid * d);
        let (oa, ob) = out.split_at_mut(mid);
        let (pa, pb) = match per_class {
            Some(pc) => {
                let (a, b) = pc.split_at_mut(mid * c);
                (Some(a), Some(b))
            }
            None => (None, None),
        };
        Self {
            first: (la, oa, pa),
            second: (lb, ob, pb),
        }
    }
}

/// The first half on this thread, the second on a scoped one. The second half waits in a
/// slot: whichever side takes it scores it, so a thread that cannot be started (resource
/// limits) costs time, not verdicts.
fn score_on_two_cores(kernel: &mut Kernel, helper: &mut Kernel, threshold: f32, h: Halves) {
    let (la, oa, pa) = h.first;
    let slot = std::sync::Mutex::new(Some(h.second));
    let take = || slot.lock().map_or(None, |mut s| s.take());
    std::thread::scope(|s| {
        let second = std::thread::Builder::new()
            .name("gmmdet-score-2".into())
            .spawn_scoped(s, || {
                if let Some((lb, ob, pb)) = take() {
                    helper.score(lb, threshold, ob, pb);
                }
            });
        kernel.score(la, threshold, oa, pa);
        if let Err(e) = second {
            tracing::warn!("second scoring core unavailable: {e}");
            if let Some((lb, ob, pb)) = take() {
                kernel.score(lb, threshold, ob, pb);
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::verdict::INVALID_INPUT;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A 3-class softmax-head model (D = 4) with a threshold.
    fn small_model() -> Model {
        let base = crate::random_model(3, 2, 9);
        let mut meta = base.meta().clone();
        meta.threshold = Some(-60.0);
        Model::new(meta, base.gmms().to_vec()).unwrap()
    }

    /// `n` rows of D = 16 near the anchors of a 15-class model (row r's class is r % 15).
    fn near_anchors(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
        (0..n * 16)
            .map(|i| if i % 16 == (i / 16) % 15 { 5.0 } else { -5.0 } + rng.random_range(-3.0..3.0))
            .collect()
    }

    #[test]
    fn the_second_core_gives_the_same_results() {
        let model = crate::random_model(15, 5, 8);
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
    fn non_finite_rows_are_invalid_and_rejected_others_untouched() {
        let model = small_model();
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
    fn buffer_shapes_are_checked() {
        let mut scorer = Scorer::new(&small_model()).unwrap();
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

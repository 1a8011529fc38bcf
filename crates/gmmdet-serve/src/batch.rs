//! One logit batch in, its verdict records out: the scorer service's check-and-score step on
//! plain words, apart from the transport, so it can be tested and fuzzed without shared memory.
//!
//! Invariant: [`BatchScorer::fill`] reads only the first `n x (META_WORDS + D)` payload words,
//! and only when [`BatchScorer::plan`] found that many present; every other batch gets
//! records without a look at its payload (flagged) or none at all (malformed).

use gmmdet_core::kernel::{KernelError, CHUNK};
use gmmdet_core::model::Model;
use gmmdet_core::scorer::Scorer;
use gmmdet_ipc::schema::*;

/// Batch flags under which the detections are not scored.
const UNSCORED: u32 =
    BATCH_DIM_MISMATCH | BATCH_HEAD_MISMATCH | BATCH_MALFORMED | BATCH_VERSION_MISMATCH;
/// Batch flags under which the header cannot be trusted for a detection count: no records.
const NO_RECORDS: u32 = BATCH_MALFORMED | BATCH_VERSION_MISMATCH;

/// What a logit batch's header allows: its flags and the shape of the verdict payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchPlan {
    /// `BATCH_*` flags (without [`BATCH_NO_THRESHOLD`], which is the model's, not the batch's).
    pub flags: u32,
    /// Verdict records: the header's count, or 0 when it cannot be trusted.
    pub detections: usize,
    /// Per-class values per record: the model's classes with `--per-class` on a scored batch.
    pub classes: usize,
}

impl BatchPlan {
    /// Words of the verdict payload.
    pub fn words(&self) -> usize {
        verdict_batch_words(self.detections, self.classes)
    }
    /// Whether the detections are scored (right version, shape, dimension and head).
    pub fn scored(&self) -> bool {
        self.flags & UNSCORED == 0
    }
    /// Whether the batch is unusable as a whole (malformed or of another schema version).
    pub fn malformed(&self) -> bool {
        self.flags & NO_RECORDS != 0
    }
}

/// Accepted and invalid counts of one verdict batch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BatchCounts {
    pub rejected: u32,
    pub invalid: u32,
}

/// A model's scorer with what a batch is checked against.
#[derive(Debug, Clone)]
pub struct BatchScorer {
    scorer: Scorer,
    dim: u32,
    head: u32,
    classes: usize,
    per_class: bool,
    /// A zero frame of up to one kernel chunk and its verdicts, for [`BatchScorer::rehearse`].
    rehearsal: (Vec<f32>, Vec<Verdict>),
    /// Detections of the last scored batch, up to one chunk: the size a rehearsal scores.
    last_scored: usize,
    /// Set only by [`BatchScorer::transport_only`]; absent from builds without `hooks`.
    #[cfg(feature = "hooks")]
    transport_only: bool,
}

impl BatchScorer {
    /// `per_class` appends every class's log-likelihood to scored batches.
    pub fn new(model: &Model, per_class: bool) -> Result<Self, KernelError> {
        Ok(Self {
            scorer: Scorer::new(model)?,
            dim: model.dim() as u32,
            head: head_code(model.meta().head),
            classes: model.num_classes(),
            per_class,
            rehearsal: (
                vec![0.0; CHUNK * model.dim()],
                vec![Verdict::default(); CHUNK],
            ),
            last_scored: 0,
            #[cfg(feature = "hooks")]
            transport_only: false,
        })
    }

    /// Answers every batch with zeroed records, unscored: the transport's own cost, the round-trip
    /// bench's floor. Only with the `hooks` feature.
    #[cfg(feature = "hooks")]
    pub fn transport_only(mut self) -> Self {
        self.transport_only = true;
        self
    }

    /// See [`Scorer::with_second_core`].
    pub fn with_second_core(mut self, min_batch: usize) -> Self {
        self.scorer = self.scorer.with_second_core(min_batch);
        self
    }

    pub fn scorer(&self) -> &Scorer {
        &self.scorer
    }
    pub fn dim(&self) -> u32 {
        self.dim
    }
    pub fn head(&self) -> u32 {
        self.head
    }

    /// Scores a zero frame of the last scored batch's size (one chunk at most) into buffers of
    /// its own: the kernel's code, the packed model it reads on that path and its scratch are
    /// then in this core's caches, and its vector unit awake, for a batch due next. A loop
    /// that slept since the last batch runs it just before the next. Allocates nothing.
    pub fn rehearse(&mut self) {
        let n = self.last_scored;
        let (logits, out) = &mut self.rehearsal;
        if n > 0 {
            // The shapes are the scorer's own, so this cannot fail; a rehearsal has no result.
            let _ = self
                .scorer
                .score(&logits[..n * self.dim as usize], &mut out[..n], None);
        }
    }

    /// Checks the header against the payload's length and the model.
    pub fn plan(&self, h: &LogitBatchHeader, payload_words: usize) -> BatchPlan {
        let flags = if h.schema_version != SCHEMA_VERSION {
            BATCH_VERSION_MISMATCH
        } else {
            let need = logit_batch_words(h.num_detections, h.logit_dim);
            if h.num_detections > MAX_DETECTIONS || need.is_none_or(|need| need > payload_words) {
                BATCH_MALFORMED
            } else {
                (BATCH_DIM_MISMATCH * (h.logit_dim != self.dim) as u32)
                    | (BATCH_HEAD_MISMATCH * (h.head != self.head) as u32)
            }
        };
        let detections = if flags & NO_RECORDS != 0 {
            0
        } else {
            h.num_detections as usize
        };
        let classes = if self.per_class && flags & UNSCORED == 0 {
            self.classes
        } else {
            0
        };
        BatchPlan {
            flags,
            detections,
            classes,
        }
    }

    /// Writes the verdict payload of a batch planned by [`BatchScorer::plan`] into `out`
    /// (`plan.words()` words) and counts its rejected and invalid records.
    pub fn fill(&mut self, plan: &BatchPlan, payload: &[Word], out: &mut [Word]) -> BatchCounts {
        let n = plan.detections;
        let (records, per_class) = out.split_at_mut(n * VERDICT_WORDS);
        let verdicts: &mut [Verdict] = bytemuck::cast_slice_mut(records);
        let metas: &[DetectionMeta] = bytemuck::cast_slice(&payload[..n * META_WORDS]);
        #[cfg(feature = "hooks")]
        if self.transport_only {
            verdicts.fill(Verdict::default());
            return BatchCounts::default();
        }
        if plan.scored() {
            self.last_scored = n.min(CHUNK);
            let d = self.dim as usize;
            let logits: &[f32] =
                bytemuck::cast_slice(&payload[n * META_WORDS..n * (META_WORDS + d)]);
            let pc = (plan.classes > 0).then(|| bytemuck::cast_slice_mut::<Word, f32>(per_class));
            if let Err(e) = self.scorer.score(logits, verdicts, pc) {
                // The plan sized every buffer, so this is a bug; the batch is still answered.
                tracing::error!("scoring a planned batch: {e}");
                verdicts.fill(Verdict::invalid());
            }
            for (v, m) in verdicts.iter_mut().zip(metas) {
                v.set_predicted(m.label);
            }
        } else {
            for (v, m) in verdicts.iter_mut().zip(metas) {
                *v = Verdict::mismatch(m.label);
            }
        }
        count(verdicts)
    }
}

fn count(verdicts: &[Verdict]) -> BatchCounts {
    let mut c = BatchCounts::default();
    for v in verdicts {
        c.rejected += !v.accept() as u32;
        c.invalid += (v.flags & INVALID_INPUT != 0) as u32;
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use gmmdet_core::random_model;

    fn header(n: u32, d: u32) -> LogitBatchHeader {
        LogitBatchHeader {
            schema_version: SCHEMA_VERSION,
            head: HEAD_SOFTMAX,
            num_detections: n,
            logit_dim: d,
            ..Default::default()
        }
    }

    #[test]
    fn plans_name_what_is_wrong() {
        let model = random_model(3, 2, 0); // D = 4
        let b = BatchScorer::new(&model, true).unwrap();
        let ok = b.plan(&header(2, 4), 2 * (META_WORDS + 4));
        assert_eq!((ok.flags, ok.detections, ok.classes), (0, 2, 3));
        let short = b.plan(&header(2, 4), 2 * (META_WORDS + 4) - 1);
        assert_eq!((short.flags, short.words()), (BATCH_MALFORMED, 0));
        let dim = b.plan(&header(2, 5), 2 * (META_WORDS + 5));
        assert_eq!(
            (dim.flags, dim.detections, dim.classes),
            (BATCH_DIM_MISMATCH, 2, 0)
        );
        let mut h = header(1, 4);
        h.head = HEAD_SIGMOID;
        assert_eq!(b.plan(&h, 100).flags, BATCH_HEAD_MISMATCH);
        h.schema_version = SCHEMA_VERSION + 1;
        assert_eq!(b.plan(&h, 100).flags, BATCH_VERSION_MISMATCH);
        let huge = b.plan(&header(u32::MAX, u32::MAX), usize::MAX);
        assert!(huge.malformed() && huge.words() == 0);
    }

    #[test]
    fn fill_scores_flags_and_counts() {
        let model = random_model(3, 2, 0);
        let mut b = BatchScorer::new(&model, false).unwrap();
        let mut payload = vec![Word::default(); 2 * (META_WORDS + 4)];
        payload[5].bits = 1; // label of detection 0
        payload[2 * META_WORDS + 4].bits = f32::NAN.to_bits(); // a logit of detection 1
        let plan = b.plan(&header(2, 4), payload.len());
        let mut out = vec![Word::default(); plan.words()];
        let counts = b.fill(&plan, &payload, &mut out);
        let v: &[Verdict] = bytemuck::cast_slice(&out);
        assert!(v[0].valid() && v[0].predicted_class == 1);
        assert!(v[1].flags & INVALID_INPUT != 0);
        assert_eq!(counts.invalid, 1);
        // A mismatched batch: records flagged, predicted classes echoed, nothing scored.
        let plan = b.plan(&header(1, 5), META_WORDS + 5);
        let mut out = vec![Word::default(); plan.words()];
        payload[5].bits = 2;
        let counts = b.fill(&plan, &payload, &mut out);
        let v: &[Verdict] = bytemuck::cast_slice(&out);
        assert_eq!((v[0].flags, v[0].predicted_class), (DIM_MISMATCH, 2));
        assert_eq!(
            counts,
            BatchCounts {
                rejected: 1,
                invalid: 0
            }
        );
    }
}

//! What a running scorer counts ([`ServeTotals`], the hot loop's own) and what it shares with the
//! threads beside its hot loop, the control service and the metrics server: its counters and
//! latencies ([`LiveStats`]), and the hand-over of a reloaded model ([`swap_channel`]).
//!
//! The hot loop is the one writer of every counter and stores them after each batch with
//! relaxed atomic stores: no lock, no syscall, no allocation. A reader sees each value exactly as
//! it was after some batch; two values read one after the other may straddle a batch.

use gmmdet_ipc::control::ServedModel;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TryRecvError, TrySendError};
use std::sync::Arc;
use std::time::Instant;

use hdrhistogram::Histogram;

use crate::batch::{BatchCounts, BatchPlan, BatchScorer};
use crate::harvest::WriterCounts;
use gmmdet_core::kernel::KernelError;
use gmmdet_core::model::{Head, Model, ModelError};

/// What the scorer did, printed on exit and in the periodic report.
#[derive(Debug, Clone)]
pub struct ServeTotals {
    pub batches: u64,
    pub detections: u64,
    pub rejected: u64,
    pub invalid: u64,
    /// Batches whose dimension or head did not match the model.
    pub mismatched_batches: u64,
    /// Batches with an impossible header or unknown schema version.
    pub malformed_batches: u64,
    /// Logit batches that never arrived: gaps in a detector's frame ids.
    pub input_gaps: u64,
    /// Times a detector's frame ids went backwards or repeated (a restarted detector).
    pub detector_restarts: u64,
    /// Detectors forgotten to make room in the fixed detector table.
    pub detectors_evicted: u64,
    /// Bad-batch warnings not logged (over the per-period budget).
    pub warnings_suppressed: u64,
    /// Verdict batches no subscriber was connected for.
    pub unheard: u64,
    pub transport_errors: u64,
    /// Models switched to since start (`gmmdet reload`, SIGHUP).
    pub reloads: u64,
    /// Detections handed to the harvest writer (`--record`).
    pub recorded: u64,
    /// Detections not recorded because the harvest queue was full.
    pub records_dropped: u64,
    /// Receive-to-publish time of each batch, nanoseconds.
    pub latency_ns: Histogram<u64>,
}

impl ServeTotals {
    pub(crate) fn new() -> Self {
        Self {
            batches: 0,
            detections: 0,
            rejected: 0,
            invalid: 0,
            mismatched_batches: 0,
            malformed_batches: 0,
            input_gaps: 0,
            detector_restarts: 0,
            detectors_evicted: 0,
            warnings_suppressed: 0,
            unheard: 0,
            transport_errors: 0,
            reloads: 0,
            recorded: 0,
            records_dropped: 0,
            latency_ns: Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds"),
        }
    }

    /// Adds one answered batch.
    pub(crate) fn count(&mut self, plan: &BatchPlan, counts: BatchCounts, latency_ns: u64) {
        self.batches += 1;
        self.detections += plan.detections as u64;
        self.rejected += counts.rejected as u64;
        self.invalid += counts.invalid as u64;
        if plan.malformed() {
            self.malformed_batches += 1;
        } else if !plan.scored() {
            self.mismatched_batches += 1;
        }
        self.latency_ns.saturating_record(latency_ns.max(1));
    }

    /// Counters in [`ServeTotals::fields`].
    pub const FIELDS: usize = 15;
    /// The counters' names: the keys of `gmmdet status --json`'s `totals` and, with `gmmdet_`
    /// before and `_total` after, the Prometheus counters.
    pub const FIELD_NAMES: [&'static str; Self::FIELDS] = [
        "batches",
        "detections",
        "rejected",
        "invalid",
        "mismatched_batches",
        "malformed_batches",
        "input_gaps",
        "detector_restarts",
        "detectors_evicted",
        "warnings_suppressed",
        "unheard",
        "transport_errors",
        "reloads",
        "recorded",
        "records_dropped",
    ];

    /// Every counter with its name, in [`ServeTotals::FIELD_NAMES`]'s order.
    pub fn fields(&self) -> [(&'static str, u64); Self::FIELDS] {
        let v = [
            self.batches,
            self.detections,
            self.rejected,
            self.invalid,
            self.mismatched_batches,
            self.malformed_batches,
            self.input_gaps,
            self.detector_restarts,
            self.detectors_evicted,
            self.warnings_suppressed,
            self.unheard,
            self.transport_errors,
            self.reloads,
            self.recorded,
            self.records_dropped,
        ];
        std::array::from_fn(|i| (Self::FIELD_NAMES[i], v[i]))
    }

    /// How [`ServeTotals::summary`] names each counter, in the line's order.
    const SUMMARY_LABELS: [(&'static str, &'static str); Self::FIELDS] = [
        ("batches", "batches"),
        ("detections", "detections"),
        ("rejected", "rejected"),
        ("invalid", "invalid"),
        ("mismatched_batches", "mismatched"),
        ("malformed_batches", "malformed"),
        ("input_gaps", "input gaps"),
        ("detector_restarts", "detector restarts"),
        ("detectors_evicted", "evicted"),
        ("unheard", "unheard"),
        ("transport_errors", "transport errors"),
        ("warnings_suppressed", "warnings suppressed"),
        ("reloads", "reloads"),
        ("recorded", "recorded"),
        ("records_dropped", "records dropped"),
    ];

    /// One line: counts and latency percentiles in microseconds.
    pub fn summary(&self) -> String {
        let fields = self.fields();
        let counts: Vec<String> = Self::SUMMARY_LABELS
            .iter()
            .map(|(name, label)| {
                let value = fields.iter().find(|(n, _)| n == name).map_or(0, |f| f.1);
                format!("{label} {value}")
            })
            .collect();
        let q = |p: f64| self.latency_ns.value_at_quantile(p) as f64 / 1000.0;
        format!(
            "{} | scoring p50 {:.1} us p99 {:.1} us p99.9 {:.1} us max {:.1} us",
            counts.join(" "),
            q(0.5),
            q(0.99),
            q(0.999),
            self.latency_ns.max() as f64 / 1000.0
        )
    }
}

#[cfg(test)]
mod totals_tests {
    use super::ServeTotals;

    #[test]
    fn the_summary_names_every_counter_once() {
        let mut t = ServeTotals::new();
        t.unheard = 7;
        t.records_dropped = 3;
        let line = t.summary();
        assert!(
            line.starts_with("batches 0 detections 0 rejected 0"),
            "{line}"
        );
        assert!(line.contains(" unheard 7 transport errors 0 "), "{line}");
        assert!(line.contains(" records dropped 3 | scoring p50"), "{line}");
        for (name, _) in t.fields() {
            let labelled = ServeTotals::SUMMARY_LABELS
                .iter()
                .filter(|(n, _)| *n == name);
            assert_eq!(labelled.count(), 1, "{name}");
        }
    }
}

/// Upper bounds (ns, inclusive) of the receive-to-publish latency buckets: 1-2-5 steps from
/// 5 us to 100 ms, which spans a VOC-sized frame on an idle core to a large frame on a loaded
/// one; slower batches fall in the last, unbounded bucket.
pub const LATENCY_BOUNDS_NS: [u64; 14] = [
    5_000,
    10_000,
    20_000,
    50_000,
    100_000,
    200_000,
    500_000,
    1_000_000,
    2_000_000,
    5_000_000,
    10_000_000,
    20_000_000,
    50_000_000,
    100_000_000,
];

/// Latency quantiles the hot loop publishes between batches, from its own exact histogram.
pub const QUANTILES: [(&str, f64); 3] = [("p50", 0.5), ("p99", 0.99), ("p999", 0.999)];

/// The counters, latencies and model of a running scorer.
#[derive(Debug)]
pub struct LiveStats {
    started: Instant,
    model_id: AtomicU64,
    totals: [AtomicU64; ServeTotals::FIELDS],
    reloads_refused: AtomicU64,
    /// The harvest writer's counts, when recording.
    harvest: std::sync::OnceLock<Arc<WriterCounts>>,
    /// Batches per latency bucket (not cumulative); the last counts those above every bound.
    buckets: [AtomicU64; LATENCY_BOUNDS_NS.len() + 1],
    latency_sum_ns: AtomicU64,
    /// [`QUANTILES`] then the maximum, ns.
    quantiles_ns: [AtomicU64; QUANTILES.len() + 1],
}

/// One reading of [`LiveStats`].
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    pub uptime_s: f64,
    pub model_id: u64,
    /// [`ServeTotals::fields`]'s names with their values, then `reloads_refused` and the
    /// harvest writer's `records_written`, `records_lost_writing`, `segments_written` and
    /// `segments_rotated_out` (0 when not recording).
    pub totals: Vec<(&'static str, u64)>,
    /// Batches per latency bucket: at most each bound of [`LATENCY_BOUNDS_NS`] and above the
    /// one before, then above the last bound (not cumulative).
    pub bucket_counts: Vec<u64>,
    /// Batches in every bucket.
    pub latency_count: u64,
    pub latency_sum_ns: u64,
    /// [`QUANTILES`] and `max`, microseconds.
    pub latency_us: Vec<(&'static str, f64)>,
}

impl LiveStats {
    pub fn new(model_id: u64) -> Self {
        Self {
            started: Instant::now(),
            model_id: AtomicU64::new(model_id),
            totals: std::array::from_fn(|_| AtomicU64::new(0)),
            reloads_refused: AtomicU64::new(0),
            harvest: std::sync::OnceLock::new(),
            buckets: std::array::from_fn(|_| AtomicU64::new(0)),
            latency_sum_ns: AtomicU64::new(0),
            quantiles_ns: std::array::from_fn(|_| AtomicU64::new(0)),
        }
    }

    /// After each batch (the hot loop): its totals and its latency.
    pub(crate) fn store_batch(&self, totals: &ServeTotals, latency_ns: u64) {
        for (slot, (_, v)) in self.totals.iter().zip(totals.fields()) {
            slot.store(v, Ordering::Relaxed);
        }
        let bucket = LATENCY_BOUNDS_NS
            .iter()
            .position(|&b| latency_ns <= b)
            .unwrap_or(LATENCY_BOUNDS_NS.len());
        self.buckets[bucket].fetch_add(1, Ordering::Relaxed);
        self.latency_sum_ns.fetch_add(latency_ns, Ordering::Relaxed);
    }

    /// Between batches (the hot loop, at most once per report tick): the exact quantiles.
    pub(crate) fn store_quantiles(&self, totals: &ServeTotals) {
        let h = &totals.latency_ns;
        for (slot, (_, q)) in self.quantiles_ns.iter().zip(QUANTILES) {
            slot.store(h.value_at_quantile(q), Ordering::Relaxed);
        }
        self.quantiles_ns[QUANTILES.len()].store(h.max(), Ordering::Relaxed);
    }

    pub(crate) fn store_model(&self, model_id: u64) {
        self.model_id.store(model_id, Ordering::Relaxed);
    }

    /// Reports the harvest writer's counts from now on.
    pub(crate) fn attach_harvest(&self, counts: Arc<WriterCounts>) {
        let _ = self.harvest.set(counts);
    }

    pub(crate) fn count_refused_reload(&self) {
        self.reloads_refused.fetch_add(1, Ordering::Relaxed);
    }

    pub fn snapshot(&self) -> Snapshot {
        let load = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let mut totals: Vec<(&'static str, u64)> = ServeTotals::FIELD_NAMES
            .iter()
            .zip(&self.totals)
            .map(|(&name, v)| (name, load(v)))
            .collect();
        totals.push(("reloads_refused", load(&self.reloads_refused)));
        let h = self.harvest.get();
        let harvest = |f: fn(&WriterCounts) -> &AtomicU64| h.map_or(0, |c| load(f(c)));
        totals.push(("records_written", harvest(|c| &c.written)));
        totals.push(("records_lost_writing", harvest(|c| &c.lost_writing)));
        totals.push(("segments_written", harvest(|c| &c.segments)));
        totals.push(("segments_rotated_out", harvest(|c| &c.rotated_out)));
        let bucket_counts: Vec<u64> = self.buckets.iter().map(load).collect();
        let latency_count = bucket_counts.iter().sum();
        let names = QUANTILES.iter().map(|(n, _)| *n).chain(["max"]);
        let latency_us = names
            .zip(&self.quantiles_ns)
            .map(|(n, v)| (n, load(v) as f64 / 1000.0))
            .collect();
        Snapshot {
            uptime_s: self.started.elapsed().as_secs_f64(),
            model_id: load(&self.model_id),
            totals,
            bucket_counts,
            latency_count,
            latency_sum_ns: load(&self.latency_sum_ns),
            latency_us,
        }
    }
}

/// A model ready to serve: verified, packed, with its id and where it came from.
#[derive(Debug)]
pub struct LoadedModel {
    pub batches: BatchScorer,
    pub model_id: u64,
    pub path: PathBuf,
    /// What status says it serves.
    pub served: ServedModel,
}

/// How the serving model was packed, so that a reloaded one is packed alike and checked
/// against what the detectors send.
#[derive(Debug, Clone)]
pub struct ModelRecipe {
    pub dim: usize,
    pub head: Head,
    pub per_class: bool,
    pub second_core_from: Option<usize>,
    /// The bench's zeroed verdicts (`hooks` builds only; always false otherwise).
    pub transport_only: bool,
}

/// Why a model cannot replace the one serving.
#[derive(Debug, thiserror::Error)]
pub enum ReloadError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("{}: D = {got}, but the model being served has D = {serving}; detectors send D = {serving}", path.display())]
    Dim {
        path: PathBuf,
        got: usize,
        serving: usize,
    },
    #[error("{}: a {got:?} head, but the model being served has a {serving:?} head", path.display())]
    Head {
        path: PathBuf,
        got: Head,
        serving: Head,
    },
    #[error("{}: {source}", path.display())]
    Kernel { path: PathBuf, source: KernelError },
}

impl ModelRecipe {
    /// The recipe of `model` served with these options.
    pub fn of(model: &Model, per_class: bool, second_core_from: Option<usize>) -> Self {
        Self {
            dim: model.dim(),
            head: model.meta().head,
            per_class,
            second_core_from,
            transport_only: false,
        }
    }

    /// Packs `model` (already read from `path`, with its id) for the hot loop.
    pub fn pack(
        &self,
        model: &Model,
        model_id: u64,
        path: &Path,
    ) -> Result<LoadedModel, ReloadError> {
        if model.dim() != self.dim {
            return Err(ReloadError::Dim {
                path: path.into(),
                got: model.dim(),
                serving: self.dim,
            });
        }
        if model.meta().head != self.head {
            return Err(ReloadError::Head {
                path: path.into(),
                got: model.meta().head,
                serving: self.head,
            });
        }
        let kernel = |source| ReloadError::Kernel {
            path: path.into(),
            source,
        };
        let mut batches = BatchScorer::new(model, self.per_class).map_err(kernel)?;
        if let Some(min) = self.second_core_from {
            batches = batches.with_second_core(min);
        }
        #[cfg(feature = "hooks")]
        if self.transport_only {
            batches = batches.transport_only();
        }
        Ok(LoadedModel {
            batches,
            model_id,
            path: path.into(),
            served: ServedModel::of(model),
        })
    }

    /// Reads, verifies and packs the model file at `path`.
    pub fn load(&self, path: &Path) -> Result<LoadedModel, ReloadError> {
        let (model, id) = Model::load_with_id(path)?;
        self.pack(&model, id, path)
    }
}

/// What the hot loop hands back at a switch: the model it retired and the sequence number of
/// the first verdict batch scored by the new one.
#[derive(Debug)]
pub struct Switched {
    pub retired: Box<LoadedModel>,
    pub first_sequence: u64,
}

/// The reloading thread's end of the hand-over.
#[derive(Debug)]
pub struct SwapSender {
    incoming: SyncSender<Box<LoadedModel>>,
    switched: Receiver<Switched>,
}

/// The hot loop's end. Both channels are bounded (one slot), so neither end allocates after
/// creation, neither end ever blocks on the other, and the hot loop only calls `try_recv` and
/// `try_send`: atomics, no lock, no wait, no syscall.
#[derive(Debug)]
pub struct SwapReceiver {
    incoming: Receiver<Box<LoadedModel>>,
    switched: SyncSender<Switched>,
}

pub fn swap_channel() -> (SwapSender, SwapReceiver) {
    let (in_tx, in_rx) = sync_channel(1);
    let (sw_tx, sw_rx) = sync_channel(1);
    (
        SwapSender {
            incoming: in_tx,
            switched: sw_rx,
        },
        SwapReceiver {
            incoming: in_rx,
            switched: sw_tx,
        },
    )
}

/// Why a hand-over did not complete.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SwapError {
    /// The model was not loaded: why (it never reached the hot loop).
    Refused(String),
    /// The hot loop has exited.
    Stopped,
    /// A model offered earlier has not been taken yet.
    Busy,
    /// The hot loop did not take the model within the time given (it takes it later; the
    /// switch is then reported by [`SwapSender::late_switch`]).
    Timeout,
}

/// How often the reloader looks for the switch: it polls rather than blocks, so the hot loop's
/// `try_send` never has a sleeping receiver to wake (a futex call).
const SWITCH_POLL: std::time::Duration = std::time::Duration::from_millis(1);

impl SwapSender {
    /// Offers the model and waits until the hot loop has switched to it.
    pub fn switch(
        &self,
        model: Box<LoadedModel>,
        timeout: std::time::Duration,
    ) -> Result<Switched, SwapError> {
        self.incoming.try_send(model).map_err(|e| match e {
            TrySendError::Full(_) => SwapError::Busy,
            TrySendError::Disconnected(_) => SwapError::Stopped,
        })?;
        let deadline = Instant::now() + timeout;
        loop {
            match self.switched.try_recv() {
                Ok(s) => return Ok(s),
                Err(TryRecvError::Disconnected) => return Err(SwapError::Stopped),
                Err(TryRecvError::Empty) if Instant::now() >= deadline => {
                    return Err(SwapError::Timeout)
                }
                Err(TryRecvError::Empty) => std::thread::sleep(SWITCH_POLL),
            }
        }
    }

    /// A switch that completed after [`SwapSender::switch`] timed out.
    pub fn late_switch(&self) -> Option<Switched> {
        self.switched.try_recv().ok()
    }
}

impl SwapReceiver {
    /// A model offered since the last call, if any.
    pub(crate) fn take(&self) -> Option<Box<LoadedModel>> {
        self.incoming.try_recv().ok()
    }

    /// Hands the retired model back, to be freed off the hot loop. The slot is free unless a
    /// reloader timed out and has not looked since; a reloader that is gone cannot take it.
    /// Either way it is then dropped here.
    pub(crate) fn retire(&self, s: Switched) {
        let _ = self.switched.try_send(s);
    }
}

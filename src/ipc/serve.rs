//! `gmmdet serve`: receive logit batches, score them into loaned verdict samples, publish.

use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::waitset::WaitSetRunResult;

use super::qos::{EventService, LogitService, VerdictService};
use super::schema::*;
use super::{iox, monotonic_ns, IpcError, Qos};
use crate::model::{Head, Model};
use crate::scorer::Scorer;

/// How the scorer waits for logit batches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitMode {
    /// Sleep in a WaitSet on the logit event service (default; no CPU while idle).
    Event,
    /// Busy-poll the subscriber (lowest latency, one core at 100%).
    Spin,
}

#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Base service name; the legs are `NAME/logits` and `NAME/verdicts`.
    pub service: String,
    pub wait: WaitMode,
    /// Append every class's log-likelihood to each verdict batch.
    pub per_class: bool,
    pub qos: Qos,
    /// How often a tracing line reports progress.
    pub report_every: Duration,
    /// Publish empty verdict records without scoring: the transport's own round trip, for
    /// benchmarks (the floor under every scored round trip).
    pub transport_only: bool,
    /// Frames of at least this many detections are scored on two cores
    /// ([`Scorer::with_second_core`]); `None`, the default, keeps to one.
    pub second_core_from: Option<usize>,
}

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
    /// Verdict batches no subscriber was connected for.
    pub unheard: u64,
    pub transport_errors: u64,
    /// Receive-to-publish time of each batch, nanoseconds.
    pub latency_ns: Histogram<u64>,
}

impl ServeTotals {
    fn new() -> Self {
        Self {
            batches: 0,
            detections: 0,
            rejected: 0,
            invalid: 0,
            mismatched_batches: 0,
            malformed_batches: 0,
            input_gaps: 0,
            unheard: 0,
            transport_errors: 0,
            latency_ns: Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds"),
        }
    }

    /// One line: counts and latency percentiles in microseconds.
    pub fn summary(&self) -> String {
        let q = |p: f64| self.latency_ns.value_at_quantile(p) as f64 / 1000.0;
        format!(
            "batches {} detections {} rejected {} invalid {} mismatched {} malformed {} input gaps {} unheard {} | scoring p50 {:.1} us p99 {:.1} us p99.9 {:.1} us max {:.1} us",
            self.batches,
            self.detections,
            self.rejected,
            self.invalid,
            self.mismatched_batches,
            self.malformed_batches,
            self.input_gaps,
            self.unheard,
            q(0.5),
            q(0.99),
            q(0.999),
            self.latency_ns.max() as f64 / 1000.0
        )
    }
}

/// A running scorer: its ports, model and counters.
pub struct Server {
    node: Node<ipc::Service>,
    _services: (LogitService, EventService, VerdictService, EventService),
    subscriber: Subscriber<ipc::Service, [Word], LogitBatchHeader>,
    listener: Option<Listener<ipc::Service>>,
    publisher: Publisher<ipc::Service, [Word], VerdictBatchHeader>,
    notifier: Notifier<ipc::Service>,
    scorer: Scorer,
    dim: u32,
    head: u32,
    classes: usize,
    model_id: u64,
    scorer_id: u64,
    sequence: u64,
    opts: ServeOptions,
    totals: ServeTotals,
    /// Last frame id per detector, for gap counting (room reserved up front).
    last_frame: HashMap<u64, u64>,
    /// (detector, batch flag) pairs already logged, so a bad stream logs once.
    warned: HashSet<(u64, u32)>,
    last_report: Instant,
}

impl Server {
    /// Opens (or creates) both legs; `model_id` names the model in every verdict.
    pub fn new(model: &Model, model_id: u64, opts: ServeOptions) -> Result<Self, IpcError> {
        let node = super::node("gmmdet-serve")?;
        let cleaned = node.try_cleanup_dead_nodes();
        if cleaned.cleanups + cleaned.failed_cleanups > 0 {
            tracing::info!(
                removed = cleaned.cleanups,
                failed = cleaned.failed_cleanups,
                "stale resources of dead nodes"
            );
        }
        // The first wait installs iceoryx2's SIGINT/SIGTERM handler; before it SIGTERM would
        // kill the process without cleanup.
        let _ = node.wait(Duration::ZERO);
        let (logits, logit_events) = opts.qos.logits(&node, &opts.service)?;
        let (verdicts, verdict_events) = opts.qos.verdicts(&node, &opts.service)?;
        let subscriber = logits
            .subscriber_builder()
            .buffer_size(opts.qos.buffer)
            .create()
            .map_err(iox("creating the logit subscriber"))?;
        let listener = match opts.wait {
            WaitMode::Event => Some(
                logit_events
                    .listener_builder()
                    .create()
                    .map_err(iox("creating the logit listener"))?,
            ),
            WaitMode::Spin => None,
        };
        let classes = model.num_classes();
        let per_class = if opts.per_class { classes } else { 0 };
        let publisher = verdicts
            .publisher_builder()
            .initial_max_slice_len(verdict_batch_words(128, per_class))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(iox("creating the verdict publisher"))?;
        let notifier = verdict_events
            .notifier_builder()
            .create()
            .map_err(iox("creating the verdict notifier"))?;
        let mut scorer = Scorer::new(model).map_err(|e| IpcError::Frame(e.to_string()))?;
        if let Some(min) = opts.second_core_from {
            scorer = scorer.with_second_core(min);
        }
        Ok(Self {
            node,
            _services: (logits, logit_events, verdicts, verdict_events),
            subscriber,
            listener,
            publisher,
            notifier,
            scorer,
            dim: model.dim() as u32,
            head: match model.meta().head {
                Head::Softmax => HEAD_SOFTMAX,
                Head::Sigmoid => HEAD_SIGMOID,
            },
            classes,
            model_id,
            scorer_id: monotonic_ns() ^ ((std::process::id() as u64) << 40),
            sequence: 0,
            opts,
            totals: ServeTotals::new(),
            last_frame: HashMap::with_capacity(256),
            warned: HashSet::with_capacity(64),
            last_report: Instant::now(),
        })
    }

    pub fn totals(&self) -> &ServeTotals {
        &self.totals
    }

    /// Serves until SIGINT or SIGTERM; the batch in hand is always finished.
    pub fn run(&mut self) -> Result<&ServeTotals, IpcError> {
        match self.listener.take() {
            Some(listener) => self.run_event(&listener)?,
            None => self.run_spin()?,
        }
        Ok(&self.totals)
    }

    fn run_event(&mut self, listener: &Listener<ipc::Service>) -> Result<(), IpcError> {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(iox("creating the WaitSet"))?;
        let _guard = waitset
            .attach_notification(listener)
            .map_err(iox("attaching the listener"))?;
        loop {
            let r = waitset
                .wait_and_process_once_with_timeout(
                    |_| CallbackProgression::Continue,
                    self.opts.report_every,
                )
                .map_err(iox("waiting"))?;
            // Drain the events before the samples: a notification seen here belongs to a sample
            // that is already queued, so nothing sent before the drain is left behind.
            let _ = listener.try_wait(|_| {});
            self.process_pending();
            self.maybe_report();
            if matches!(
                r,
                WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt
            ) {
                return Ok(());
            }
        }
    }

    fn run_spin(&mut self) -> Result<(), IpcError> {
        let mut idle: u32 = 0;
        loop {
            if self.process_pending() > 0 {
                idle = 0;
                continue;
            }
            idle = idle.wrapping_add(1);
            if idle.is_multiple_of(4096) {
                if self.node.wait(Duration::ZERO).is_err() {
                    return Ok(());
                }
                self.maybe_report();
            }
            self.scorer.keep_warm();
            std::hint::spin_loop();
        }
    }

    /// Scores every queued logit batch; returns how many. The hot path: nothing here allocates
    /// (tests/serve_no_alloc.rs) and no error stops the service.
    pub fn process_pending(&mut self) -> usize {
        let mut n = 0;
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    if let Err(e) = self.handle(sample) {
                        self.totals.transport_errors += 1;
                        tracing::warn!("{e}");
                    }
                    n += 1;
                }
                Ok(None) => return n,
                Err(e) => {
                    self.totals.transport_errors += 1;
                    tracing::warn!("receiving a logit batch: {e:?}");
                    return n;
                }
            }
        }
    }

    fn handle(
        &mut self,
        sample: Sample<ipc::Service, [Word], LogitBatchHeader>,
    ) -> Result<(), IpcError> {
        let receive_ns = monotonic_ns();
        let h = *sample.user_header();
        let words = sample.payload();
        let batch_flags = self.check(&h, words.len());
        let n = if batch_flags & (BATCH_MALFORMED | BATCH_VERSION_MISMATCH) != 0 {
            0
        } else {
            h.num_detections as usize
        };
        let scored = batch_flags
            & (BATCH_DIM_MISMATCH | BATCH_HEAD_MISMATCH | BATCH_MALFORMED | BATCH_VERSION_MISMATCH)
            == 0;
        let c = if self.opts.per_class && scored {
            self.classes
        } else {
            0
        };
        let out = self
            .publisher
            .loan_slice_uninit(verdict_batch_words(n, c))
            .map_err(iox("loaning a verdict sample"))?;
        let mut out = out.write_from_fn(|_| Word::default());
        let (mut rejected, mut invalid) = (0u32, 0u32);
        {
            let (records, per_class) = out.payload_mut().split_at_mut(n * VERDICT_WORDS);
            let verdicts: &mut [Verdict] = bytemuck::cast_slice_mut(records);
            let metas: &[DetectionMeta] = bytemuck::cast_slice(&words[..n * META_WORDS]);
            if self.opts.transport_only {
                // Records stay zeroed: only the transport's work is measured.
            } else if scored {
                let logits: &[f32] = bytemuck::cast_slice(
                    &words[n * META_WORDS..n * (META_WORDS + self.dim as usize)],
                );
                let pc = (c > 0).then(|| bytemuck::cast_slice_mut::<Word, f32>(per_class));
                self.scorer
                    .score(logits, verdicts, pc)
                    .map_err(|e| IpcError::Frame(e.to_string()))?;
                for (v, m) in verdicts.iter_mut().zip(metas) {
                    v.set_predicted(m.label);
                }
            } else {
                for (v, m) in verdicts.iter_mut().zip(metas) {
                    *v = Verdict::mismatch(m.label);
                }
            }
            for v in verdicts.iter() {
                rejected += !v.accept() as u32;
                invalid += (v.flags & INVALID_INPUT != 0) as u32;
            }
        }
        drop(sample); // release the logit batch before publishing
        let no_threshold = if self.scorer.has_threshold() {
            0
        } else {
            BATCH_NO_THRESHOLD
        };
        *out.user_header_mut() = VerdictBatchHeader {
            schema_version: SCHEMA_VERSION,
            batch_flags: batch_flags | no_threshold,
            detector_id: h.detector_id,
            frame_id: h.frame_id,
            model_id: self.model_id,
            scorer_id: self.scorer_id,
            sequence: self.sequence,
            capture_ns: h.capture_ns,
            detector_publish_ns: h.publish_ns,
            receive_ns,
            publish_ns: 0,
            num_detections: n as u32,
            num_rejected: rejected,
            num_invalid: invalid,
            num_classes: c as u32,
        };
        let publish_ns = monotonic_ns();
        out.user_header_mut().publish_ns = publish_ns;
        self.sequence += 1;
        let t = &mut self.totals;
        t.batches += 1;
        t.detections += n as u64;
        t.rejected += rejected as u64;
        t.invalid += invalid as u64;
        t.latency_ns
            .saturating_record(publish_ns.saturating_sub(receive_ns).max(1));
        let heard = out.send().map_err(iox("sending verdicts"))?;
        self.totals.unheard += (heard == 0) as u64;
        self.notifier
            .notify()
            .map_err(iox("notifying verdict subscribers"))?;
        Ok(())
    }

    /// Header checks; returns the batch flags and counts/logs problems once per detector.
    fn check(&mut self, h: &LogitBatchHeader, words: usize) -> u32 {
        let mut flags = 0;
        if h.schema_version != SCHEMA_VERSION {
            flags |= BATCH_VERSION_MISMATCH;
        } else {
            let need = logit_batch_words(h.num_detections, h.logit_dim);
            if h.num_detections > MAX_DETECTIONS || need.is_none_or(|need| need > words) {
                flags |= BATCH_MALFORMED;
            } else {
                flags |= BATCH_DIM_MISMATCH * (h.logit_dim != self.dim) as u32;
                flags |= BATCH_HEAD_MISMATCH * (h.head != self.head) as u32;
            }
        }
        if flags != 0 {
            if flags & (BATCH_MALFORMED | BATCH_VERSION_MISMATCH) != 0 {
                self.totals.malformed_batches += 1;
            } else {
                self.totals.mismatched_batches += 1;
            }
            if self.warned.insert((h.detector_id, flags)) {
                tracing::warn!(
                    detector = h.detector_id,
                    frame = h.frame_id,
                    schema_version = h.schema_version,
                    head = h.head,
                    logit_dim = h.logit_dim,
                    num_detections = h.num_detections,
                    payload_words = words,
                    model_dim = self.dim,
                    model_head = self.head,
                    "unusable logit batch (flags {flags:#x}); its detections are flagged, logged once per detector"
                );
            }
        }
        match self.last_frame.get_mut(&h.detector_id) {
            Some(last) => {
                self.totals.input_gaps += h.frame_id.saturating_sub(*last + 1);
                *last = h.frame_id;
            }
            None => {
                self.last_frame.insert(h.detector_id, h.frame_id);
            }
        }
        flags
    }

    fn maybe_report(&mut self) {
        if self.last_report.elapsed() >= self.opts.report_every {
            self.last_report = Instant::now();
            tracing::info!("{}", self.totals.summary());
        }
    }
}

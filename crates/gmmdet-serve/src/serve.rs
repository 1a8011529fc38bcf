//! `gmmdet serve`: receive logit batches, score them into loaned verdict samples, publish.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::waitset::WaitSetRunResult;

use crate::batch::{BatchCounts, BatchPlan};
use crate::control::{self, ControlContext, ControlThread};
use crate::exclusive::{ScorerLock, Served};
use crate::harvest::{self, HarvestOptions, Recorder, Row, Writer};
use crate::live::{
    swap_channel, LiveStats, LoadedModel, ModelRecipe, ServeTotals, SwapReceiver, Switched,
};
use crate::pacing::{self, Pacing, Wake};
use crate::ServeError;
use gmmdet_core::model::Model;
use gmmdet_core::verdict::Verdict;
use gmmdet_ipc::detectors::DetectorTable;
use gmmdet_ipc::qos::{EventService, LogitService, VerdictService};
use gmmdet_ipc::schema::*;
use gmmdet_ipc::signals::Signals;
use gmmdet_ipc::{iox, monotonic_ns, IpcError, Qos};

/// How the scorer waits for logit batches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitMode {
    /// Sleep in a WaitSet on the logit event service (default; no CPU while idle).
    Event,
    /// Busy-poll the subscriber (lowest latency, one core at 100%).
    Spin,
    /// Sleep in the WaitSet like `Event`, but wake a little before the next batch is due
    /// (predicted from the detector's recent frame period, [`crate::pacing`]), warm the kernel
    /// and spin over its arrival; without a steady period, exactly `Event`.
    Adaptive,
}

impl WaitMode {
    /// The name `serve --wait` takes and status reports.
    pub fn name(self) -> &'static str {
        match self {
            WaitMode::Event => "event",
            WaitMode::Spin => "spin",
            WaitMode::Adaptive => "adaptive",
        }
    }
}

#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Base service name; the legs are `NAME/logits` and `NAME/verdicts`.
    pub service: String,
    /// The model file being served: what status reports and SIGHUP re-reads.
    pub model_path: PathBuf,
    pub wait: WaitMode,
    /// Append every class's log-likelihood to each verdict batch.
    pub per_class: bool,
    pub qos: Qos,
    /// How often a tracing line reports progress.
    pub report_every: Duration,
    /// Frames of at least this many detections are scored on two cores
    /// ([`Scorer::with_second_core`]); `None`, the default, keeps to one.
    pub second_core_from: Option<usize>,
    /// Record rejected (or all) detections to a directory (`--record`).
    pub record: Option<HarvestOptions>,
}

/// A running scorer: its ports, model and counters.
pub struct Server {
    _node: Node<ipc::Service>,
    _services: (LogitService, EventService, VerdictService, EventService),
    subscriber: Subscriber<ipc::Service, [Word], LogitBatchHeader>,
    listener: Option<Listener<ipc::Service>>,
    publisher: Publisher<ipc::Service, [Word], VerdictBatchHeader>,
    notifier: Notifier<ipc::Service>,
    /// The model scoring every batch; replaced only between two batches.
    loaded: Box<LoadedModel>,
    swap: SwapReceiver,
    live: Arc<LiveStats>,
    /// Answers status and reload; stopped when the server drops.
    _control: ControlThread,
    /// Harvesting: the hot loop's end, then the writer (dropped in this order, so the writer
    /// drains what the recorder queued).
    recorder: Option<Recorder>,
    _writer: Option<Writer>,
    signals: &'static Signals,
    scorer_id: u64,
    sequence: u64,
    opts: ServeOptions,
    totals: ServeTotals,
    detectors: DetectorTable,
    /// Warnings about bad batches still allowed in this report period (hostile input must not
    /// flood the log); the rest are counted.
    warnings_left: u32,
    last_report: Instant,
    last_quantiles: Instant,
    /// The detectors' recent arrivals: when `--wait adaptive` expects the next batch.
    pacing: Pacing,
    /// Words of the last verdict batch loaned: the size a rehearsed loan takes.
    last_words: usize,
    /// Last: the service is released only once the control service and the harvest writer
    /// are gone, so a standby taking over never answers beside them. Shared with the control
    /// thread, which keeps the file and records reloads in it.
    _lock: Arc<ScorerLock>,
}

/// A loaned verdict batch.
type VerdictSample = SampleMut<ipc::Service, [Word], VerdictBatchHeader>;

/// Bad-batch warnings logged per report period at most.
const WARNINGS_PER_PERIOD: u32 = 8;
/// Longest sleep between looks at the signal flags (a signal that lands just before the
/// WaitSet sleeps is seen within this).
const SIGNAL_POLL: Duration = Duration::from_millis(100);
/// How often the exact latency quantiles are published for status (they cost a walk of the
/// histogram, so not after every batch).
const QUANTILES_EVERY: Duration = Duration::from_secs(1);

/// Removes what scorers and clients that died left in the domain (logged when there was any).
fn clean_dead_nodes(node: &Node<ipc::Service>) {
    let cleaned = node.try_cleanup_dead_nodes();
    if cleaned.cleanups + cleaned.failed_cleanups > 0 {
        tracing::info!(
            removed = cleaned.cleanups,
            failed = cleaned.failed_cleanups,
            "stale resources of dead nodes"
        );
    }
}

/// The scorer's ports on both legs.
struct Ports {
    services: (LogitService, EventService, VerdictService, EventService),
    subscriber: Subscriber<ipc::Service, [Word], LogitBatchHeader>,
    listener: Option<Listener<ipc::Service>>,
    publisher: Publisher<ipc::Service, [Word], VerdictBatchHeader>,
    notifier: Notifier<ipc::Service>,
}

impl Ports {
    /// Opens (or creates) both legs; verdict batches are sized for `per_class` values per
    /// detection.
    fn open(
        node: &Node<ipc::Service>,
        opts: &ServeOptions,
        per_class: usize,
    ) -> Result<Self, ServeError> {
        let (logits, logit_events) = opts.qos.logits(node, &opts.service)?;
        let (verdicts, verdict_events) = opts.qos.verdicts(node, &opts.service)?;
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
        let listener = match opts.wait {
            WaitMode::Event | WaitMode::Adaptive => Some(
                logit_events
                    .listener_builder()
                    .create()
                    .map_err(iox("creating the logit listener"))?,
            ),
            WaitMode::Spin => None,
        };
        // The logit subscriber comes last, after the verdict publisher, its notifier and the
        // logit listener: a detector that sees a subscriber on NAME/logits
        // (`DetectorPublisher::scorers`, the C ABI's gmmdet_publisher_scorers) may rely on
        // verdicts being published, without delay, for what it sends from then on.
        let subscriber = logits
            .subscriber_builder()
            .buffer_size(opts.qos.buffer)
            .create()
            .map_err(iox("creating the logit subscriber"))?;
        Ok(Self {
            services: (logits, logit_events, verdicts, verdict_events),
            subscriber,
            listener,
            publisher,
            notifier,
        })
    }
}

impl Server {
    /// Opens (or creates) both legs for the scorer holding `lock`; `model_id` names the model
    /// in every verdict.
    pub fn new(
        model: &Model,
        model_id: u64,
        opts: ServeOptions,
        lock: ScorerLock,
    ) -> Result<Self, ServeError> {
        let signals = Signals::install().map_err(IpcError::from)?;
        let node = gmmdet_ipc::node(crate::exclusive::SCORER_NODE)?;
        clean_dead_nodes(&node);
        let per_class = if opts.per_class {
            model.num_classes()
        } else {
            0
        };
        let ports = Ports::open(&node, &opts, per_class)?;
        let recipe = ModelRecipe::of(model, opts.per_class, opts.second_core_from);
        let loaded = recipe.pack(model, model_id, &opts.model_path)?;
        let live = Arc::new(LiveStats::new(model_id));
        let (swap_tx, swap) = swap_channel();
        let lock = Arc::new(lock);
        lock.record(Served {
            model_path: opts.model_path.clone(),
            model_id: gmmdet_ipc::control::model_id_hex(model_id),
        });
        let (recorder, writer) = match &opts.record {
            Some(o) => {
                let (r, w) = harvest::start(o.clone(), model.dim())?;
                live.attach_harvest(w.counts());
                (Some(r), Some(w))
            }
            None => (None, None),
        };
        let control = control::start(ControlContext {
            service: opts.service.clone(),
            qos: opts.qos,
            recipe,
            model_path: opts.model_path.clone(),
            model_id,
            served: loaded.served,
            wait: opts.wait.name(),
            per_class: opts.per_class,
            live: Arc::clone(&live),
            swap: swap_tx,
            signals,
            lock: Arc::clone(&lock),
        })?;
        Ok(Self {
            _node: node,
            _lock: lock,
            _services: ports.services,
            subscriber: ports.subscriber,
            listener: ports.listener,
            publisher: ports.publisher,
            notifier: ports.notifier,
            loaded: Box::new(loaded),
            swap,
            live,
            _control: control,
            recorder,
            _writer: writer,
            signals,
            scorer_id: monotonic_ns() ^ ((std::process::id() as u64) << 40),
            sequence: 0,
            opts,
            totals: ServeTotals::new(),
            detectors: DetectorTable::new(),
            warnings_left: WARNINGS_PER_PERIOD,
            last_report: Instant::now(),
            last_quantiles: Instant::now(),
            pacing: Pacing::new(),
            last_words: 1,
        })
    }

    /// Publishes zeroed verdict records without scoring: the transport's own round trip, the
    /// floor under every scored one (the round-trip bench). Refused without the `hooks` feature.
    pub fn transport_only(self) -> Result<Self, ServeError> {
        #[cfg(feature = "hooks")]
        {
            let mut s = self;
            s.loaded.batches = s.loaded.batches.clone().transport_only();
            Ok(s)
        }
        #[cfg(not(feature = "hooks"))]
        {
            drop(self);
            Err(ServeError::NoHooks("--transport-only"))
        }
    }

    pub fn totals(&self) -> &ServeTotals {
        &self.totals
    }

    /// The harvest writer's counts, when recording (final once the server is dropped).
    pub fn harvest_counts(&self) -> Option<Arc<harvest::WriterCounts>> {
        self._writer.as_ref().map(Writer::counts)
    }

    /// The counters and latencies other threads read (the metrics server).
    pub fn live(&self) -> Arc<LiveStats> {
        Arc::clone(&self.live)
    }

    /// Serves until SIGINT or SIGTERM; the batch in hand is always finished. Any other signal
    /// (job control, SIGUSR1, SIGHUP, ...) wakes the loop and is otherwise ignored.
    pub fn run(&mut self) -> Result<&ServeTotals, ServeError> {
        match (self.listener.take(), self.opts.wait) {
            (Some(listener), WaitMode::Adaptive) => self.run_adaptive(&listener)?,
            (Some(listener), _) => self.run_event(&listener)?,
            (None, _) => self.run_spin()?,
        }
        Ok(&self.totals)
    }

    fn run_event(&mut self, listener: &Listener<ipc::Service>) -> Result<(), ServeError> {
        let sleep = self.opts.report_every.min(SIGNAL_POLL);
        self.run_waitset(listener, |_| sleep)
    }

    /// Event mode that, for a detector at a steady rate, is awake and spinning when its next
    /// batch arrives: sleep, in the WaitSet, until a little before the batch is due; then warm
    /// the kernel and spin until it comes or the grace time passes.
    fn run_adaptive(&mut self, listener: &Listener<ipc::Service>) -> Result<(), ServeError> {
        let longest = self.opts.report_every.min(SIGNAL_POLL);
        self.run_waitset(listener, |s| s.adaptive_sleep(longest))
    }

    /// The WaitSet loop of both sleeping modes: sleep for what `next_sleep` says (at most
    /// until the next logit event), then score what is queued, until a stop.
    fn run_waitset(
        &mut self,
        listener: &Listener<ipc::Service>,
        mut next_sleep: impl FnMut(&mut Self) -> Duration,
    ) -> Result<(), ServeError> {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(iox("creating the WaitSet"))?;
        let _guard = waitset
            .attach_notification(listener)
            .map_err(iox("attaching the listener"))?;
        loop {
            let sleep = next_sleep(self);
            // An Interrupt result is any signal iceoryx2 saw; only our flags say which.
            let r = waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, sleep)
                .map_err(iox("waiting"))?;
            // Drain the events before the samples: a notification seen here belongs to a sample
            // that is already queued, so nothing sent before the drain is left behind.
            let _ = listener.try_wait(|_| {});
            self.process_pending();
            self.between_batches();
            if self.signals.stop_requested() || matches!(r, WaitSetRunResult::TerminationRequest) {
                return Ok(());
            }
        }
    }

    /// How long adaptive mode sleeps next: not at all when a batch is due (after spinning for
    /// it), until a little before it is due, or until the next event when no period is steady.
    fn adaptive_sleep(&mut self, longest: Duration) -> Duration {
        match self.pacing.plan(monotonic_ns(), longest) {
            Wake::SpinUntil(give_up_ns) => {
                self.spin_for_batch(give_up_ns);
                Duration::ZERO // a look at the WaitSet: the batch's event, and signals
            }
            Wake::Sleep(d) => d,
            Wake::OnEvent => longest,
        }
    }

    /// Spins, keeping the vector unit warm, until a batch has been scored, a stop is requested
    /// or `give_up_ns` passes. The kernel and a loan are rehearsed first: a sleeping core's
    /// caches have served other processes since the last batch.
    fn spin_for_batch(&mut self, give_up_ns: u64) {
        self.loaded.batches.rehearse();
        self.rehearse_loan();
        while monotonic_ns() < give_up_ns && !self.signals.stop_requested() {
            if self.process_pending() > 0 {
                return;
            }
            self.loaded.batches.scorer().keep_warm();
            std::hint::spin_loop();
        }
    }

    /// Loans a verdict sample of the last batch's size, zeroes it and returns it unsent: the
    /// transport's loan path, its pool's bookkeeping and the chunk (the pool hands the same one
    /// out next) are then warm for the batch due next. A failed loan is the real batch's to
    /// report.
    fn rehearse_loan(&mut self) {
        if let Ok(out) = self.publisher.loan_slice_uninit(self.last_words) {
            drop(out.write_from_fn(|_| Word::default()));
        }
    }

    fn run_spin(&mut self) -> Result<(), ServeError> {
        let mut idle: u32 = 0;
        loop {
            if self.process_pending() > 0 {
                idle = 0;
                continue;
            }
            if self.signals.stop_requested() {
                return Ok(());
            }
            idle = idle.wrapping_add(1);
            if idle.is_multiple_of(4096) {
                self.between_batches();
            }
            self.loaded.batches.scorer().keep_warm();
            std::hint::spin_loop();
        }
    }

    /// Scores every queued logit batch; returns how many. The hot path: nothing here allocates
    /// (tests/alloc/serve_no_alloc.rs) and no error stops the service.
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

    /// Check, loan, score, count, send: one logit batch answered by one verdict batch.
    fn handle(
        &mut self,
        sample: Sample<ipc::Service, [Word], LogitBatchHeader>,
    ) -> Result<(), ServeError> {
        let receive_ns = monotonic_ns();
        self.maybe_switch();
        let h = *sample.user_header();
        self.pacing
            .arrived(pacing::arrival_ns(h.publish_ns, receive_ns));
        let plan = self.check(&h, sample.payload().len());
        let mut out = self.loan(&plan)?;
        self.last_words = plan.words();
        let counts = self
            .loaded
            .batches
            .fill(&plan, sample.payload(), out.payload_mut());
        if plan.scored() {
            self.record(&h, sample.payload(), out.payload());
        }
        drop(sample); // release the logit batch before publishing
        *out.user_header_mut() = self.verdict_header(&h, &plan, counts, receive_ns);
        let publish_ns = monotonic_ns();
        out.user_header_mut().publish_ns = publish_ns;
        self.sequence += 1;
        let latency_ns = publish_ns.saturating_sub(receive_ns);
        self.totals.count(&plan, counts, latency_ns);
        self.live.store_batch(&self.totals, latency_ns);
        self.send(out)
    }

    /// Queues the batch's rejected (or all) detections for the harvest writer; a full queue
    /// drops them, counted. Only for scored batches, whose payload holds `n x (META + D)` words.
    fn record(&mut self, h: &LogitBatchHeader, payload: &[Word], verdicts: &[Word]) {
        let Some(rec) = self.recorder.as_mut() else {
            return;
        };
        let (n, d) = (h.num_detections as usize, h.logit_dim as usize);
        let metas: &[DetectionMeta] = bytemuck::cast_slice(&payload[..n * META_WORDS]);
        let logits: &[f32] = bytemuck::cast_slice(&payload[n * META_WORDS..n * (META_WORDS + d)]);
        let verdicts: &[Verdict] = bytemuck::cast_slice(&verdicts[..n * VERDICT_WORDS]);
        for ((m, v), x) in metas.iter().zip(verdicts).zip(logits.chunks_exact(d)) {
            if !rec.wants(v.accept()) {
                continue;
            }
            let row = Row {
                detector_id: h.detector_id,
                frame_id: h.frame_id,
                capture_ns: h.capture_ns,
                bbox: [m.x1, m.y1, m.x2, m.y2],
                score: m.score,
                label: m.label,
                verdict: *v,
                model_id: self.loaded.model_id,
                logits: x,
            };
            if rec.record(&row) {
                self.totals.recorded += 1;
            } else {
                self.totals.records_dropped += 1;
            }
        }
    }

    /// Takes a reloaded model if one is offered: between two batches, so each batch is scored
    /// by one model and its verdicts name that model. The retired one goes back to the control
    /// thread to be freed there.
    fn maybe_switch(&mut self) {
        let Some(new) = self.swap.take() else {
            return;
        };
        let retired = std::mem::replace(&mut self.loaded, new);
        self.totals.reloads += 1;
        self.live.store_model(self.loaded.model_id);
        self.swap.retire(Switched {
            retired,
            first_sequence: self.sequence,
        });
    }

    /// Plans the batch against the model and notes its detector's frame ids.
    fn check(&mut self, h: &LogitBatchHeader, payload_words: usize) -> BatchPlan {
        let plan = self.loaded.batches.plan(h, payload_words);
        self.note_detector(h, plan.flags, payload_words);
        plan
    }

    /// A verdict sample of the plan's size, zeroed (every word is then written by `fill`).
    fn loan(&self, plan: &BatchPlan) -> Result<VerdictSample, ServeError> {
        let out = self
            .publisher
            .loan_slice_uninit(plan.words())
            .map_err(iox("loaning a verdict sample"))?;
        Ok(out.write_from_fn(|_| Word::default()))
    }

    /// Publishes and notifies; a batch no subscriber was connected for is counted.
    fn send(&mut self, out: VerdictSample) -> Result<(), ServeError> {
        let heard = out.send().map_err(iox("sending verdicts"))?;
        self.totals.unheard += (heard == 0) as u64;
        self.notifier
            .notify()
            .map_err(iox("notifying verdict subscribers"))?;
        Ok(())
    }

    fn verdict_header(
        &self,
        h: &LogitBatchHeader,
        plan: &BatchPlan,
        counts: BatchCounts,
        receive_ns: u64,
    ) -> VerdictBatchHeader {
        let no_threshold = if self.loaded.batches.scorer().has_threshold() {
            0
        } else {
            BATCH_NO_THRESHOLD
        };
        VerdictBatchHeader {
            schema_version: SCHEMA_VERSION,
            batch_flags: plan.flags | no_threshold,
            detector_id: h.detector_id,
            frame_id: h.frame_id,
            model_id: self.loaded.model_id,
            scorer_id: self.scorer_id,
            sequence: self.sequence,
            capture_ns: h.capture_ns,
            detector_publish_ns: h.publish_ns,
            receive_ns,
            publish_ns: 0,
            num_detections: plan.detections as u32,
            num_rejected: counts.rejected,
            num_invalid: counts.invalid,
            num_classes: plan.classes as u32,
        }
    }

    /// Counts the detector's input gaps and restarts, and logs a bad batch once per detector
    /// and flag (within the period's warning budget).
    fn note_detector(&mut self, h: &LogitBatchHeader, flags: u32, words: usize) {
        let seen = self.detectors.observe(h.detector_id, h.frame_id, flags);
        let t = &mut self.totals;
        t.input_gaps = t.input_gaps.saturating_add(seen.gap); // a detector's ids are its word
        t.detector_restarts += seen.restarted as u64;
        t.detectors_evicted = self.detectors.evicted();
        if !seen.first_warning {
            return;
        }
        if self.warnings_left == 0 {
            t.warnings_suppressed += 1;
            return;
        }
        self.warnings_left -= 1;
        tracing::warn!(
            detector = h.detector_id,
            frame = h.frame_id,
            schema_version = h.schema_version,
            head = h.head,
            logit_dim = h.logit_dim,
            num_detections = h.num_detections,
            payload_words = words,
            model_dim = self.loaded.batches.dim(),
            model_head = self.loaded.batches.head(),
            "unusable logit batch (flags {flags:#x}); its detections are flagged, logged once per detector"
        );
    }

    /// Periodic work outside the hot path: a reloaded model while idle, the quantiles for
    /// status, the report line. (SIGHUP is the control thread's.)
    fn between_batches(&mut self) {
        self.maybe_switch();
        if self.last_quantiles.elapsed() >= QUANTILES_EVERY {
            self.last_quantiles = Instant::now();
            self.live.store_quantiles(&self.totals);
        }
        self.maybe_report();
    }

    fn maybe_report(&mut self) {
        if self.last_report.elapsed() >= self.opts.report_every {
            self.last_report = Instant::now();
            self.warnings_left = WARNINGS_PER_PERIOD;
            tracing::info!("{}", self.totals.summary());
        }
    }
}

//! Library clients for Rust detector stacks: publish frames, receive verdicts.

use std::time::{Duration, Instant};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;

use super::detectors::DetectorTable;
use super::qos::{EventService, LogitService, VerdictService};
use super::schema::*;
use super::{iox, monotonic_ns, IpcError, Qos};
use crate::model::Head;
use crate::signals::Signals;

/// One frame's detections, borrowed from the detector's own buffers.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    pub frame_id: u64,
    /// CLOCK_MONOTONIC ns of capture ([`super::monotonic_ns`]).
    pub capture_ns: u64,
    /// One `[x1, y1, x2, y2]` per detection.
    pub boxes: &'a [[f32; 4]],
    pub scores: &'a [f32],
    pub labels: &'a [u32],
    /// Row-major `[n, logit_dim]`.
    pub logits: &'a [f32],
}

/// The longest single sleep of a wait; a longer timeout sleeps again (iceoryx2 turns the
/// timeout into OS time structures, which must not overflow).
const LONGEST_SLEEP: Duration = Duration::from_secs(3600);

/// The sleep to ask of a listener for `left` (not zero): iceoryx2 0.10 passes it to the socket as
/// SO_RCVTIMEO in whole microseconds, and a timeout that truncates to 0 there means "block
/// forever", so less than a microsecond is rounded up to one.
fn listener_sleep(left: Duration) -> Duration {
    left.clamp(Duration::from_micros(1), LONGEST_SLEEP)
}

/// When a wait of `timeout` from now ends; a timeout past what `Instant` can hold (a C caller's
/// `UINT64_MAX` nanoseconds, say) is capped at a century.
fn deadline(timeout: Duration) -> Instant {
    const CENTURY: Duration = Duration::from_secs(100 * 365 * 24 * 3600);
    let now = Instant::now();
    now.checked_add(timeout.min(CENTURY)).unwrap_or(now)
}

/// Who handles SIGINT and SIGTERM in a process that uses the clients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SignalPolicy {
    /// gmmdet installs its flags ([`Signals::install`], chained in front of iceoryx2's
    /// handler): waits end at once after SIGINT or SIGTERM. A Rust program's default.
    #[default]
    Handle,
    /// No handler is installed and iceoryx2's is disabled on the client's node: the host
    /// (a C++ program with its own SIGINT/SIGTERM handling) keeps every signal. A wait cut short
    /// by any signal returns [`Received::Interrupted`] so the host can look at its own flags.
    LeaveToHost,
}

impl SignalPolicy {
    /// The process's flags under [`SignalPolicy::Handle`]; none otherwise.
    fn install(self) -> Result<Option<&'static Signals>, IpcError> {
        match self {
            SignalPolicy::Handle => Ok(Some(Signals::install()?)),
            SignalPolicy::LeaveToHost => Ok(None),
        }
    }

    fn iceoryx_mode(self) -> SignalHandlingMode {
        match self {
            SignalPolicy::Handle => SignalHandlingMode::HandleTerminationRequests,
            SignalPolicy::LeaveToHost => SignalHandlingMode::Disabled,
        }
    }
}

/// Publishes logit batches for one detector.
pub struct DetectorPublisher {
    _node: Node<ipc::Service>,
    _services: (LogitService, EventService),
    publisher: Publisher<ipc::Service, [Word], LogitBatchHeader>,
    notifier: Notifier<ipc::Service>,
    /// `None` under [`SignalPolicy::LeaveToHost`].
    signals: Option<&'static Signals>,
    detector_id: u64,
    /// The head's wire code ([`head_code`]), written into every header.
    head: u32,
    logit_dim: u32,
}

/// A loaned logit sample of a fixed number of detections, in shared memory: write its metas
/// and logits in place ([`LoanedFrame::parts_mut`]), then [`DetectorPublisher::send`] it.
/// Dropping it unsent gives the sample back.
pub struct LoanedFrame {
    sample: SampleMut<ipc::Service, [Word], LogitBatchHeader>,
    num_detections: u32,
    logit_dim: u32,
}

impl LoanedFrame {
    pub fn num_detections(&self) -> usize {
        self.num_detections as usize
    }
    pub fn logit_dim(&self) -> usize {
        self.logit_dim as usize
    }
    /// The `n` detection records, in shared memory.
    pub fn metas_mut(&mut self) -> &mut [DetectionMeta] {
        self.parts_mut().0
    }
    /// The row-major `[n, logit_dim]` logits, in shared memory.
    pub fn logits_mut(&mut self) -> &mut [f32] {
        self.parts_mut().1
    }
    /// Both views at once (a C caller holds both pointers while it writes).
    pub fn parts_mut(&mut self) -> (&mut [DetectionMeta], &mut [f32]) {
        let n = self.num_detections as usize;
        let (metas, logits) = self.sample.payload_mut().split_at_mut(n * META_WORDS);
        (
            bytemuck::cast_slice_mut(metas),
            bytemuck::cast_slice_mut(logits),
        )
    }
}

impl DetectorPublisher {
    /// A publisher for detector `detector_id`, whose logits come from `head` and have
    /// `logit_dim` values per detection (the scorer flags batches that differ from its model).
    /// Installs gmmdet's signal flags ([`SignalPolicy::Handle`]).
    pub fn new(
        service: &str,
        detector_id: u64,
        head: Head,
        logit_dim: u32,
        qos: Qos,
    ) -> Result<Self, IpcError> {
        Self::open(
            service,
            detector_id,
            head,
            logit_dim,
            qos,
            SignalPolicy::Handle,
        )
    }

    /// [`DetectorPublisher::new`] with the signal handling chosen.
    pub fn open(
        service: &str,
        detector_id: u64,
        head: Head,
        logit_dim: u32,
        qos: Qos,
        policy: SignalPolicy,
    ) -> Result<Self, IpcError> {
        let signals = policy.install()?;
        let node = super::node_with(
            &format!("gmmdet-detector-{detector_id}"),
            policy.iceoryx_mode(),
        )?;
        let (ps, ev) = qos.logits(&node, service)?;
        let publisher = ps
            .publisher_builder()
            .initial_max_slice_len(logit_batch_words(128, logit_dim).unwrap_or(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(iox("creating the logit publisher"))?;
        let notifier = ev
            .notifier_builder()
            .create()
            .map_err(iox("creating the logit notifier"))?;
        Ok(Self {
            _node: node,
            _services: (ps, ev),
            publisher,
            notifier,
            signals,
            detector_id,
            head: head_code(head),
            logit_dim,
        })
    }

    pub fn logit_dim(&self) -> u32 {
        self.logit_dim
    }

    /// Sleeps for `d`; false once SIGINT or SIGTERM arrived (and at once then). Other signals
    /// (job control, SIGUSR1, ...) neither cut the sleep short nor end it. Under
    /// [`SignalPolicy::LeaveToHost`] it sleeps the whole time and returns true.
    pub fn wait(&self, d: Duration) -> bool {
        let end = deadline(d);
        loop {
            // Err is a termination request or any other signal: the flags say which.
            let _ = self._node.wait(
                end.saturating_duration_since(Instant::now())
                    .min(LONGEST_SLEEP),
            );
            if self.signals.is_some_and(Signals::stop_requested) {
                return false;
            }
            if Instant::now() >= end {
                return true;
            }
        }
    }

    /// Scorers currently subscribed (a test or a detector may wait for one before publishing).
    /// A scorer subscribes once its verdict publisher is up, so a count above 0 means frames
    /// sent now get verdicts.
    pub fn scorers(&self) -> usize {
        self._services.0.dynamic_config().number_of_subscribers()
    }

    /// Waits up to `timeout` for a scorer to subscribe, looking every millisecond (no iceoryx2
    /// wait, so no signal handler is installed); true once one has.
    pub fn wait_for_scorer(&self, timeout: Duration) -> bool {
        let end = deadline(timeout);
        loop {
            if self.scorers() > 0 {
                return true;
            }
            let left = end.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            std::thread::sleep(left.min(Duration::from_millis(1)));
        }
    }

    /// Loans a sample for `n` detections (at most [`MAX_DETECTIONS`]). Its words are whatever
    /// the shared memory held (no zeroing: the caller writes every one).
    pub fn loan(&self, n: usize) -> Result<LoanedFrame, IpcError> {
        if n > MAX_DETECTIONS as usize {
            return Err(IpcError::Frame(format!(
                "a frame of {n} detections: at most {MAX_DETECTIONS}"
            )));
        }
        let words = logit_batch_words(n as u32, self.logit_dim)
            .ok_or_else(|| IpcError::Frame(format!("{n} x {} logits overflow", self.logit_dim)))?;
        let sample = self
            .publisher
            .loan_slice_uninit(words)
            .map_err(iox("loaning a logit sample"))?;
        // SAFETY: the payload lies in shared memory that iceoryx2 mapped from the OS (mmap of a
        // shared-memory object): its bytes are initialised as far as this process is concerned,
        // zero when the pages are fresh, else a previous sample's words. Every bit pattern is a
        // valid `Word` (a plain u32, bytemuck::Pod), so treating them as initialised is sound;
        // the caller overwrites them before sending. Zeroing would cost a pass over the sample
        // on the hot path for no safety gain.
        let sample = unsafe { sample.assume_init() };
        Ok(LoanedFrame {
            sample,
            num_detections: n as u32,
            logit_dim: self.logit_dim,
        })
    }

    /// Writes the header (schema version, head, ids, publish time), sends and notifies.
    /// Returns how many subscribers received it.
    pub fn send(
        &self,
        mut frame: LoanedFrame,
        frame_id: u64,
        capture_ns: u64,
    ) -> Result<usize, IpcError> {
        if frame.sample.header().publisher_id() != self.publisher.id() {
            return Err(IpcError::Frame(format!(
                "frame {frame_id}: the loan belongs to another publisher"
            )));
        }
        *frame.sample.user_header_mut() = self.header(frame.num_detections, frame_id, capture_ns);
        let heard = frame.sample.send().map_err(iox("sending logits"))?;
        self.notifier
            .notify()
            .map_err(iox("notifying the scorer"))?;
        Ok(heard)
    }

    /// The header of every batch this publisher sends.
    fn header(&self, num_detections: u32, frame_id: u64, capture_ns: u64) -> LogitBatchHeader {
        LogitBatchHeader {
            schema_version: SCHEMA_VERSION,
            head: self.head,
            detector_id: self.detector_id,
            frame_id,
            capture_ns,
            publish_ns: monotonic_ns(),
            num_detections,
            logit_dim: self.logit_dim,
        }
    }

    /// Copies the frame once, into a loaned sample, then sends and notifies. Returns how many
    /// subscribers received it.
    pub fn publish(&self, f: &Frame) -> Result<usize, IpcError> {
        let (n, d) = (f.boxes.len(), self.logit_dim as usize);
        if f.scores.len() != n || f.labels.len() != n || f.logits.len() != n * d {
            return Err(IpcError::Frame(format!(
                "frame {}: {} boxes, {} scores, {} labels, {} logits (expected {} x {d})",
                f.frame_id,
                n,
                f.scores.len(),
                f.labels.len(),
                f.logits.len(),
                n
            )));
        }
        let mut frame = self.loan(n)?;
        let (metas, logits) = frame.parts_mut();
        for (i, m) in metas.iter_mut().enumerate() {
            let [x1, y1, x2, y2] = f.boxes[i];
            *m = DetectionMeta {
                x1,
                y1,
                x2,
                y2,
                score: f.scores[i],
                label: f.labels[i],
            };
        }
        logits.copy_from_slice(f.logits);
        self.send(frame, f.frame_id, f.capture_ns)
    }

    /// Sends a batch with a header of the caller's choosing over `payload` words: for tests of
    /// how the scorer treats a lying or foreign header. Only with the `hooks` feature.
    #[cfg(feature = "hooks")]
    pub fn publish_raw(
        &self,
        header: LogitBatchHeader,
        payload: &[Word],
    ) -> Result<usize, IpcError> {
        let sample = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(iox("loaning a logit sample"))?;
        let mut sample = sample.write_from_slice(payload);
        *sample.user_header_mut() = header;
        let heard = sample.send().map_err(iox("sending logits"))?;
        self.notifier
            .notify()
            .map_err(iox("notifying the scorer"))?;
        Ok(heard)
    }
}

/// A received verdict batch; holds the shared-memory sample until dropped (drop it promptly:
/// a subscriber may borrow only a few at once).
pub struct VerdictBatch {
    sample: Sample<ipc::Service, [Word], VerdictBatchHeader>,
}

impl VerdictBatch {
    pub fn header(&self) -> &VerdictBatchHeader {
        self.sample.user_header()
    }
    /// One verdict per detection, in the detector's order.
    pub fn verdicts(&self) -> &[Verdict] {
        let n = self.header().num_detections as usize;
        bytemuck::cast_slice(&self.sample.payload()[..n * VERDICT_WORDS])
    }
    /// `[n, num_classes]` log-likelihoods, when the scorer runs with `--per-class`.
    pub fn per_class(&self) -> Option<&[f32]> {
        let h = self.header();
        let (n, c) = (h.num_detections as usize, h.num_classes as usize);
        (c > 0).then(|| {
            bytemuck::cast_slice(&self.sample.payload()[n * VERDICT_WORDS..n * (VERDICT_WORDS + c)])
        })
    }
}

/// Receives verdict batches and counts what it missed, two ways:
///
/// - frames: per detector, the frame ids between two answered frames that got no verdict here,
///   whatever the cause (a full logit queue, no scorer running, a full verdict queue);
/// - batches: per scorer, the sequence numbers it skipped (losses on the verdict leg only).
///
/// A detector whose frame ids go backwards restarted: that is counted, not a gap. Frames a
/// detector published after its last answered frame and before such a restart are seen by no
/// one but the detector; one that continues its ids across restarts closes that hole.
pub struct VerdictSubscriber {
    _node: Node<ipc::Service>,
    _services: (VerdictService, EventService),
    subscriber: Subscriber<ipc::Service, [Word], VerdictBatchHeader>,
    listener: Listener<ipc::Service>,
    /// `None` under [`SignalPolicy::LeaveToHost`].
    signals: Option<&'static Signals>,
    detectors: DetectorTable,
    scorers: ScorerTable,
    lost_frames: u64,
    lost_batches: u64,
    detector_restarts: u64,
    rejected_batches: u64,
}

/// What [`VerdictSubscriber::wait_for`] saw.
pub enum Received {
    Batch(VerdictBatch),
    /// Nothing within the timeout.
    Timeout,
    /// Under [`SignalPolicy::Handle`]: SIGINT or SIGTERM arrived. Under
    /// [`SignalPolicy::LeaveToHost`]: any signal cut the wait short.
    Interrupted,
}

impl VerdictSubscriber {
    /// A subscriber that installs gmmdet's signal flags ([`SignalPolicy::Handle`]).
    pub fn new(service: &str, qos: Qos) -> Result<Self, IpcError> {
        Self::open(service, qos, SignalPolicy::Handle)
    }

    /// [`VerdictSubscriber::new`] with the signal handling chosen.
    pub fn open(service: &str, qos: Qos, policy: SignalPolicy) -> Result<Self, IpcError> {
        let signals = policy.install()?;
        let node = super::node_with("gmmdet-verdicts", policy.iceoryx_mode())?;
        let (ps, ev) = qos.verdicts(&node, service)?;
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(qos.buffer)
            .create()
            .map_err(iox("creating the verdict subscriber"))?;
        let listener = ev
            .listener_builder()
            .create()
            .map_err(iox("creating the verdict listener"))?;
        Ok(Self {
            _node: node,
            _services: (ps, ev),
            subscriber,
            listener,
            signals,
            detectors: DetectorTable::new(),
            scorers: ScorerTable::default(),
            lost_frames: 0,
            lost_batches: 0,
            detector_restarts: 0,
            rejected_batches: 0,
        })
    }

    /// Frames that got no verdict here, counted from gaps in each detector's frame ids.
    pub fn lost(&self) -> u64 {
        self.lost_frames
    }
    /// Verdict batches a scorer published that never reached this subscriber.
    pub fn lost_batches(&self) -> u64 {
        self.lost_batches
    }
    /// Times a new scorer instance appeared after the first one.
    pub fn scorer_restarts(&self) -> u64 {
        self.scorers.restarts
    }
    /// Times a detector's frame ids went backwards (a restarted detector).
    pub fn detector_restarts(&self) -> u64 {
        self.detector_restarts
    }
    /// Batches dropped because their header did not fit their payload or schema.
    pub fn rejected_batches(&self) -> u64 {
        self.rejected_batches
    }

    /// The next queued batch, if any.
    pub fn receive(&mut self) -> Result<Option<VerdictBatch>, IpcError> {
        loop {
            let Some(sample) = self
                .subscriber
                .receive()
                .map_err(iox("receiving verdicts"))?
            else {
                return Ok(None);
            };
            let h = *sample.user_header();
            let need = verdict_batch_words(h.num_detections as usize, h.num_classes as usize);
            if h.schema_version != SCHEMA_VERSION || need > sample.payload().len() {
                self.rejected_batches += 1;
                continue;
            }
            let skipped = self.scorers.skipped(h.scorer_id, h.sequence);
            self.lost_batches = self.lost_batches.saturating_add(skipped);
            let seen = self.detectors.observe(h.detector_id, h.frame_id, 0);
            self.lost_frames = self.lost_frames.saturating_add(seen.gap);
            self.detector_restarts += seen.restarted as u64;
            return Ok(Some(VerdictBatch { sample }));
        }
    }

    /// Waits up to `timeout` for a batch (sleeping on the verdict event service). Returns
    /// `None` once the timeout has passed, or at once after SIGINT or SIGTERM (under
    /// [`SignalPolicy::LeaveToHost`], after any signal: [`VerdictSubscriber::wait_for`] tells
    /// the two apart).
    pub fn wait(&mut self, timeout: Duration) -> Result<Option<VerdictBatch>, IpcError> {
        Ok(match self.wait_for(timeout)? {
            Received::Batch(b) => Some(b),
            Received::Timeout | Received::Interrupted => None,
        })
    }

    /// Waits up to `timeout` for a batch; a zero timeout only looks.
    pub fn wait_for(&mut self, timeout: Duration) -> Result<Received, IpcError> {
        let end = deadline(timeout);
        loop {
            if let Some(b) = self.receive()? {
                return Ok(Received::Batch(b));
            }
            if self.signals.is_some_and(Signals::stop_requested) {
                return Ok(Received::Interrupted);
            }
            let left = end.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(Received::Timeout);
            }
            // A notification without a sample (one already taken by `receive`) ends this sleep
            // early; the loop then sleeps for the rest. So does a signal: under `Handle` the
            // flags say whether it ends the wait, under `LeaveToHost` it always does.
            match self.listener.timed_wait(|_| {}, listener_sleep(left)) {
                Ok(_) => {}
                Err(ListenerWaitError::InterruptSignal) if self.signals.is_some() => {}
                Err(ListenerWaitError::InterruptSignal) => {
                    // A batch that arrived with the signal is still delivered first.
                    return Ok(match self.receive()? {
                        Some(b) => Received::Batch(b),
                        None => Received::Interrupted,
                    });
                }
                Err(e) => return Err(iox("waiting for verdicts")(e)),
            }
        }
    }

    /// Publishers (scorers) connected to the verdict service.
    pub fn scorers(&self) -> usize {
        self._services.0.dynamic_config().number_of_publishers()
    }
}

/// The last sequence number of the few most recent scorers, so that two scorers' batches
/// interleaving (a restart overlapping its predecessor's last batches) are not a restart each.
#[derive(Debug, Default)]
struct ScorerTable {
    /// (scorer id, last sequence, last use); a handful, replaced least recently used first.
    slots: [(u64, u64, u64); 4],
    clock: u64,
    restarts: u64,
}

impl ScorerTable {
    /// Records batch `sequence` of `scorer`; returns how many of its batches were skipped.
    fn skipped(&mut self, scorer: u64, sequence: u64) -> u64 {
        self.clock += 1;
        let clock = self.clock;
        if let Some(s) = self.slots.iter_mut().find(|s| s.2 != 0 && s.0 == scorer) {
            let skipped = sequence.saturating_sub(s.1).saturating_sub(1);
            (s.1, s.2) = (s.1.max(sequence), clock);
            return skipped;
        }
        let first = self.slots.iter().all(|s| s.2 == 0);
        let slot = self
            .slots
            .iter_mut()
            .min_by_key(|s| s.2)
            .expect("four slots");
        *slot = (scorer, sequence, clock);
        if first {
            // Batches before the first one seen were sent before this subscriber existed.
            0
        } else {
            self.restarts += 1;
            sequence // the new scorer's batches before this one
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{listener_sleep, ScorerTable, LONGEST_SLEEP};
    use std::time::Duration;

    #[test]
    fn a_listener_sleep_never_truncates_to_forever() {
        assert_eq!(
            listener_sleep(Duration::from_nanos(1)),
            Duration::from_micros(1)
        );
        assert_eq!(
            listener_sleep(Duration::from_nanos(999)),
            Duration::from_micros(1)
        );
        assert_eq!(
            listener_sleep(Duration::from_millis(20)),
            Duration::from_millis(20)
        );
        assert_eq!(listener_sleep(Duration::MAX), LONGEST_SLEEP);
    }

    #[test]
    fn sequence_gaps_per_scorer() {
        let mut t = ScorerTable::default();
        assert_eq!(t.skipped(1, 40), 0, "joined late: not lost");
        assert_eq!(t.skipped(1, 41), 0);
        assert_eq!(t.skipped(1, 44), 2);
        assert_eq!(t.skipped(2, 3), 3, "a restart: its first batches missed");
        // The old scorer's last batch arriving after the new one's first: no new restart.
        assert_eq!(t.skipped(1, 45), 0);
        assert_eq!(t.skipped(2, 4), 0);
        assert_eq!(t.restarts, 1);
        assert_eq!(t.skipped(1, u64::MAX), u64::MAX - 46);
    }
}

//! The detector side: publish a frame's logits as one batch (copied or written in place) and
//! wake the scorer.

use std::time::{Duration, Instant};

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;

use gmmdet_core::model::Head;
pub use gmmdet_core::Frame;

use crate::qos::{EventService, LogitService};
use crate::schema::*;
use crate::signals::Signals;
use crate::wait::{deadline, SignalPolicy, LONGEST_SLEEP};
use crate::{iox, monotonic_ns, IpcError, Qos};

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

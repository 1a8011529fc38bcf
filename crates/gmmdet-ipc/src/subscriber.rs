//! The consumer side: receive verdict batches from every scorer of a service, with the
//! batches lost on the way counted.

use std::os::fd::{AsFd, BorrowedFd};
use std::time::{Duration, Instant};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2_bb_posix::file_descriptor::FileDescriptorBased;

use crate::detectors::DetectorTable;
use crate::qos::{EventService, VerdictService};
use crate::schema::*;
use crate::signals::Signals;
use crate::wait::{deadline, listener_sleep, SignalPolicy};
use crate::{iox, IpcError, Qos};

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

    /// Takes the pending wake-ups, so [`VerdictSubscriber::as_fd`] is no longer readable until
    /// the next batch; returns how many there were. Call it when the descriptor is readable,
    /// before [`VerdictSubscriber::receive`]-ing until `None`: a batch arriving in between
    /// makes the descriptor readable again, so none is left unseen.
    pub fn clear_wakeups(&self) -> Result<u64, IpcError> {
        self.listener
            .try_wait(|_| {})
            .map_err(iox("taking the verdict wake-ups"))
    }
}

/// For an event loop (epoll, poll, select, a ROS executor, asyncio's `add_reader`): readable
/// while wake-ups are pending ([`VerdictSubscriber::clear_wakeups`] says what to do then).
/// Several subscribers are waited on together by polling their descriptors. The descriptor
/// belongs to the subscriber: do not close it, or use it after the subscriber is dropped.
impl AsFd for VerdictSubscriber {
    fn as_fd(&self) -> BorrowedFd<'_> {
        // SAFETY: the listener owns the descriptor and keeps it open, unchanged, for its life,
        // which is this subscriber's; the borrow cannot outlive `self`.
        unsafe { BorrowedFd::borrow_raw(self.listener.file_descriptor().native_handle()) }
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
    use super::ScorerTable;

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

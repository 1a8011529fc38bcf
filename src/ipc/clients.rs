//! Library clients for Rust detector stacks: publish frames, receive verdicts.

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use super::qos::{EventService, LogitService, VerdictService};
use super::schema::*;
use super::{iox, monotonic_ns, IpcError, Qos};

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

/// Publishes logit batches for one detector.
pub struct DetectorPublisher {
    _node: Node<ipc::Service>,
    _services: (LogitService, EventService),
    publisher: Publisher<ipc::Service, [Word], LogitBatchHeader>,
    notifier: Notifier<ipc::Service>,
    detector_id: u64,
    head: u32,
    logit_dim: u32,
}

impl DetectorPublisher {
    pub fn new(
        service: &str,
        detector_id: u64,
        head: u32,
        logit_dim: u32,
        qos: Qos,
    ) -> Result<Self, IpcError> {
        let node = super::node(&format!("gmmdet-detector-{detector_id}"))?;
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
            detector_id,
            head,
            logit_dim,
        })
    }

    /// Sleeps up to `d`; false once SIGINT or SIGTERM arrived (iceoryx2 catches them).
    pub fn wait(&self, d: Duration) -> bool {
        self._node.wait(d).is_ok()
    }

    /// Scorers currently subscribed (a test or a detector may wait for one before publishing).
    pub fn scorers(&self) -> usize {
        self._services.0.dynamic_config().number_of_subscribers()
    }

    /// Copies the frame once, into shared memory, then sends and notifies. Returns how many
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
        let words = n * (META_WORDS + d);
        let sample = self
            .publisher
            .loan_slice_uninit(words)
            .map_err(iox("loaning a logit sample"))?;
        let mut sample = sample.write_from_fn(|i| {
            if i < n * META_WORDS {
                let (det, field) = (i / META_WORDS, i % META_WORDS);
                Word {
                    bits: match field {
                        0..=3 => f.boxes[det][field].to_bits(),
                        4 => f.scores[det].to_bits(),
                        _ => f.labels[det],
                    },
                }
            } else {
                Word {
                    bits: f.logits[i - n * META_WORDS].to_bits(),
                }
            }
        });
        *sample.user_header_mut() = LogitBatchHeader {
            schema_version: SCHEMA_VERSION,
            head: self.head,
            detector_id: self.detector_id,
            frame_id: f.frame_id,
            capture_ns: f.capture_ns,
            publish_ns: monotonic_ns(),
            num_detections: n as u32,
            logit_dim: self.logit_dim,
        };
        let heard = sample.send().map_err(iox("sending logits"))?;
        self.notifier
            .notify()
            .map_err(iox("notifying the scorer"))?;
        Ok(heard)
    }

    /// Sends a batch with a header of the caller's choosing over `payload` words: for tests of
    /// how the scorer treats a lying or foreign header.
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

/// Receives verdict batches and counts, from the sequence numbers, every batch it missed.
pub struct VerdictSubscriber {
    _node: Node<ipc::Service>,
    _services: (VerdictService, EventService),
    subscriber: Subscriber<ipc::Service, [Word], VerdictBatchHeader>,
    listener: Listener<ipc::Service>,
    last: Option<(u64, u64)>,
    lost: u64,
    scorer_restarts: u64,
    rejected_batches: u64,
}

impl VerdictSubscriber {
    pub fn new(service: &str, qos: Qos) -> Result<Self, IpcError> {
        let node = super::node("gmmdet-verdicts")?;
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
            last: None,
            lost: 0,
            scorer_restarts: 0,
            rejected_batches: 0,
        })
    }

    /// Verdict batches that were published but never reached this subscriber.
    pub fn lost(&self) -> u64 {
        self.lost
    }
    /// Times a new scorer instance appeared (its sequence starts again at 0).
    pub fn scorer_restarts(&self) -> u64 {
        self.scorer_restarts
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
            match self.last {
                Some((scorer, seq)) if scorer == h.scorer_id => {
                    self.lost += h.sequence.saturating_sub(seq + 1)
                }
                Some(_) => {
                    self.scorer_restarts += 1;
                    self.lost += h.sequence; // a new scorer's batches before this one
                }
                None => {}
            }
            self.last = Some((h.scorer_id, h.sequence));
            return Ok(Some(VerdictBatch { sample }));
        }
    }

    /// Waits up to `timeout` for a batch (sleeping on the verdict event service).
    pub fn wait(&mut self, timeout: Duration) -> Result<Option<VerdictBatch>, IpcError> {
        if let Some(b) = self.receive()? {
            return Ok(Some(b));
        }
        self.listener
            .timed_wait(|_| {}, timeout)
            .map_err(iox("waiting for verdicts"))?;
        self.receive()
    }

    /// Publishers (scorers) connected to the verdict service.
    pub fn scorers(&self) -> usize {
        self._services.0.dynamic_config().number_of_publishers()
    }
}

//! What `gmmdet monitor` shows: a verdict stream's rates, latencies and losses per detector, by
//! interval and since start. Pure (no transport, no clock of its own): fed every verdict batch
//! with [`Monitor::observe`], it hands out an [`Interval`] with [`Monitor::report`] and starts
//! the next one.
//!
//! Frames lost are counted per detector the way a [`crate::VerdictSubscriber`] counts them
//! overall: the frame ids missing between two answered frames of a detector; a frame id not above
//! the last one is that detector restarting, counted, not a gap.

use hdrhistogram::Histogram;
use serde::Serialize;

use crate::schema::VerdictBatchHeader;
use gmmdet_core::verdict::{Verdict, CLASS_DISAGREES};

/// Detectors followed one by one, far above the QoS limit on live detectors (detector ids are
/// the detectors' word, so the table must not grow without bound). Batches of further ids are
/// only counted ([`Interval::untracked_batches`]).
pub const MAX_DETECTORS: usize = 256;

/// The longest latency told apart (ns); a longer one counts as this.
const LATENCY_MAX_NS: u64 = 60_000_000_000;
/// Percentiles to 1%: enough for a monitor, and it keeps each histogram a few tens of KiB.
const LATENCY_SIGFIG: u8 = 2;

#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    #[error("creating a latency histogram: {0}")]
    Histogram(#[from] hdrhistogram::CreationError),
}

/// Counters the subscriber keeps across detectors, read at each report (they only grow).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SubscriberCounts {
    /// [`crate::VerdictSubscriber::lost_batches`].
    pub lost_batches: u64,
    /// [`crate::VerdictSubscriber::scorer_restarts`].
    pub scorer_restarts: u64,
}

/// One detector over an interval or since start.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DetectorReport {
    pub detector_id: u64,
    /// Verdict batches received.
    pub frames: u64,
    pub frames_per_s: f64,
    pub detections: u64,
    /// Detections without ACCEPT (the headers' `num_rejected`).
    pub rejected: u64,
    /// `rejected / detections`; `None` (null) without detections.
    pub reject_rate: Option<f64>,
    /// Detections flagged `CLASS_DISAGREES`.
    pub class_disagrees: u64,
    /// `class_disagrees / detections`; `None` (null) without detections.
    pub class_disagrees_fraction: Option<f64>,
    /// Capture to verdict publish (`publish_ns - capture_ns`); `None` (null) without frames
    /// that carry a capture time.
    pub latency_us: Option<Latency>,
    /// Frame ids skipped between answered frames.
    pub lost: u64,
    /// Times the frame ids went backwards (or repeated).
    pub restarts: u64,
    /// Seconds from this detector's last verdict to the report.
    pub idle_s: f64,
}

/// Latency percentiles in microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Latency {
    pub p50: f64,
    pub p99: f64,
}

/// Everything since the monitor started.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Totals {
    /// Detectors by id; `frames_per_s` is over the whole run.
    pub detectors: Vec<DetectorReport>,
    pub scorer_restarts: u64,
    pub lost_batches: u64,
    pub untracked_batches: u64,
}

/// One interval's report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Interval {
    /// Length of this interval, seconds.
    pub interval_s: f64,
    /// Seconds from the monitor's start to the end of this interval.
    pub t: f64,
    /// Every detector seen so far, by id (one silent this interval shows 0 frames).
    pub detectors: Vec<DetectorReport>,
    /// New scorer instances this interval.
    pub scorer_restarts: u64,
    /// Verdict batches lost on the way to this subscriber this interval (sequence gaps).
    pub lost_batches: u64,
    /// Batches of detectors beyond [`MAX_DETECTORS`] this interval.
    pub untracked_batches: u64,
    pub totals: Totals,
}

#[derive(Debug, Clone, Copy, Default)]
struct Counts {
    frames: u64,
    detections: u64,
    rejected: u64,
    disagrees: u64,
    lost: u64,
    restarts: u64,
}

impl Counts {
    fn add(&mut self, o: &Counts) {
        self.frames = self.frames.saturating_add(o.frames);
        self.detections = self.detections.saturating_add(o.detections);
        self.rejected = self.rejected.saturating_add(o.rejected);
        self.disagrees = self.disagrees.saturating_add(o.disagrees);
        self.lost = self.lost.saturating_add(o.lost);
        self.restarts = self.restarts.saturating_add(o.restarts);
    }
}

#[derive(Debug, Clone)]
struct Detector {
    id: u64,
    last_frame: u64,
    last_seen_ns: u64,
    interval: Counts,
    total: Counts,
    interval_latency: Histogram<u64>,
    total_latency: Histogram<u64>,
}

/// The monitor's state: per detector, this interval's counts and the run's.
#[derive(Debug, Clone)]
pub struct Monitor {
    start_ns: u64,
    interval_start_ns: u64,
    /// Sorted by id; an entry is made on a detector's first batch, the only allocation
    /// `observe` does.
    detectors: Vec<Detector>,
    /// An empty histogram with the bounds every detector's are cloned from.
    empty_latency: Histogram<u64>,
    untracked: u64,
    untracked_total: u64,
    /// The subscriber's counters at the last report.
    reported: SubscriberCounts,
}

impl Monitor {
    /// A monitor whose first interval starts at `start_ns` (CLOCK_MONOTONIC,
    /// [`crate::monotonic_ns`]).
    pub fn new(start_ns: u64) -> Result<Self, MonitorError> {
        Ok(Self {
            start_ns,
            interval_start_ns: start_ns,
            detectors: Vec::new(),
            empty_latency: Histogram::new_with_bounds(1, LATENCY_MAX_NS, LATENCY_SIGFIG)?,
            untracked: 0,
            untracked_total: 0,
            reported: SubscriberCounts::default(),
        })
    }

    /// Detectors followed so far.
    pub fn detectors(&self) -> usize {
        self.detectors.len()
    }

    /// Counts one verdict batch, received at `received_ns`.
    pub fn observe(&mut self, h: &VerdictBatchHeader, verdicts: &[Verdict], received_ns: u64) {
        let (i, known) = match self
            .detectors
            .binary_search_by_key(&h.detector_id, |d| d.id)
        {
            Ok(i) => (i, true),
            Err(_) if self.detectors.len() >= MAX_DETECTORS => {
                self.untracked = self.untracked.saturating_add(1);
                self.untracked_total = self.untracked_total.saturating_add(1);
                return;
            }
            Err(i) => {
                self.detectors.insert(
                    i,
                    Detector {
                        id: h.detector_id,
                        last_frame: h.frame_id,
                        last_seen_ns: received_ns,
                        interval: Counts::default(),
                        total: Counts::default(),
                        interval_latency: self.empty_latency.clone(),
                        total_latency: self.empty_latency.clone(),
                    },
                );
                (i, false)
            }
        };
        self.detectors[i].count(h, verdicts, received_ns, known);
    }

    /// The interval ending at `now_ns`, with the subscriber's counters as they are now; starts
    /// the next interval.
    pub fn report(&mut self, now_ns: u64, subscriber: SubscriberCounts) -> Interval {
        let interval_s = seconds(now_ns.saturating_sub(self.interval_start_ns));
        let t = seconds(now_ns.saturating_sub(self.start_ns));
        let mut detectors = Vec::with_capacity(self.detectors.len());
        let mut totals = Vec::with_capacity(self.detectors.len());
        for d in &mut self.detectors {
            let idle_s = seconds(now_ns.saturating_sub(d.last_seen_ns));
            detectors.push(detector_report(
                d.id,
                &d.interval,
                &d.interval_latency,
                interval_s,
                idle_s,
            ));
            totals.push(detector_report(d.id, &d.total, &d.total_latency, t, idle_s));
            d.interval = Counts::default();
            d.interval_latency.reset();
        }
        let r = Interval {
            interval_s,
            t,
            detectors,
            scorer_restarts: subscriber
                .scorer_restarts
                .saturating_sub(self.reported.scorer_restarts),
            lost_batches: subscriber
                .lost_batches
                .saturating_sub(self.reported.lost_batches),
            untracked_batches: self.untracked,
            totals: Totals {
                detectors: totals,
                scorer_restarts: subscriber.scorer_restarts,
                lost_batches: subscriber.lost_batches,
                untracked_batches: self.untracked_total,
            },
        };
        self.reported = subscriber;
        self.untracked = 0;
        self.interval_start_ns = now_ns;
        r
    }
}

impl Detector {
    /// Adds a batch; `known` when an earlier frame of this detector was seen (a first frame is
    /// not measured against anything: frames before it went unseen, not lost here).
    fn count(
        &mut self,
        h: &VerdictBatchHeader,
        verdicts: &[Verdict],
        received_ns: u64,
        known: bool,
    ) {
        let mut c = Counts {
            frames: 1,
            detections: h.num_detections as u64,
            rejected: h.num_rejected as u64,
            disagrees: verdicts
                .iter()
                .filter(|v| v.flags & CLASS_DISAGREES != 0)
                .count() as u64,
            ..Counts::default()
        };
        if known {
            match h.frame_id.checked_sub(self.last_frame) {
                Some(0) | None => c.restarts = 1,
                Some(step) => c.lost = step - 1,
            }
        }
        self.last_frame = h.frame_id;
        self.last_seen_ns = self.last_seen_ns.max(received_ns);
        // A detector that sends no capture time (0), or one from another clock, has no latency.
        if h.capture_ns != 0 && h.capture_ns <= h.publish_ns {
            let ns = h.publish_ns - h.capture_ns;
            self.interval_latency.saturating_record(ns);
            self.total_latency.saturating_record(ns);
        }
        self.interval.add(&c);
        self.total.add(&c);
    }
}

fn seconds(ns: u64) -> f64 {
    ns as f64 / 1e9
}

/// `part / whole`, or `None` when there is no whole.
fn ratio(part: u64, whole: u64) -> Option<f64> {
    (whole > 0).then(|| part as f64 / whole as f64)
}

fn detector_report(
    id: u64,
    c: &Counts,
    latency: &Histogram<u64>,
    over_s: f64,
    idle_s: f64,
) -> DetectorReport {
    DetectorReport {
        detector_id: id,
        frames: c.frames,
        frames_per_s: if over_s > 0.0 {
            c.frames as f64 / over_s
        } else {
            0.0
        },
        detections: c.detections,
        rejected: c.rejected,
        reject_rate: ratio(c.rejected, c.detections),
        class_disagrees: c.disagrees,
        class_disagrees_fraction: ratio(c.disagrees, c.detections),
        latency_us: (!latency.is_empty()).then(|| Latency {
            p50: latency.value_at_quantile(0.5) as f64 / 1e3,
            p99: latency.value_at_quantile(0.99) as f64 / 1e3,
        }),
        lost: c.lost,
        restarts: c.restarts,
        idle_s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gmmdet_core::verdict::ACCEPT;

    const MS: u64 = 1_000_000;

    fn header(
        detector: u64,
        frame: u64,
        n: u32,
        rejected: u32,
        latency_ns: u64,
    ) -> VerdictBatchHeader {
        VerdictBatchHeader {
            detector_id: detector,
            frame_id: frame,
            capture_ns: 1_000 * MS,
            publish_ns: 1_000 * MS + latency_ns,
            num_detections: n,
            num_rejected: rejected,
            ..VerdictBatchHeader::default()
        }
    }

    fn verdicts(n: usize, disagree: usize) -> Vec<Verdict> {
        (0..n)
            .map(|i| Verdict {
                flags: ACCEPT | if i < disagree { CLASS_DISAGREES } else { 0 },
                ..Verdict::default()
            })
            .collect()
    }

    fn det(r: &[DetectorReport], id: u64) -> &DetectorReport {
        r.iter().find(|d| d.detector_id == id).expect("reported")
    }

    #[test]
    fn gaps_and_restarts_per_detector() {
        let mut m = Monitor::new(0).unwrap();
        let v = verdicts(1, 0);
        // Detector 1 joins at frame 10 (nothing before it is lost), then skips 13, 14 and 15.
        for f in [10, 11, 12, 16, 17] {
            m.observe(&header(1, f, 1, 0, MS), &v, 1);
        }
        // Detector 2 restarts twice: backwards, then a repeated id. Neither is a gap.
        for f in [0, 1, 2, 0, 0, 1, 3] {
            m.observe(&header(2, f, 1, 0, MS), &v, 1);
        }
        let r = m.report(1_000 * MS, SubscriberCounts::default());
        assert_eq!(
            r.detectors
                .iter()
                .map(|d| d.detector_id)
                .collect::<Vec<_>>(),
            [1, 2]
        );
        let (a, b) = (det(&r.detectors, 1), det(&r.detectors, 2));
        assert_eq!((a.frames, a.lost, a.restarts), (5, 3, 0));
        assert_eq!((b.frames, b.lost, b.restarts), (7, 1, 2));
        // A gap across a report is counted in the interval it closes.
        m.observe(&header(1, 20, 1, 0, MS), &v, 1);
        let r = m.report(2_000 * MS, SubscriberCounts::default());
        let (a, b) = (det(&r.detectors, 1), det(&r.detectors, 2));
        assert_eq!((a.frames, a.lost), (1, 2));
        assert_eq!(
            (b.frames, b.lost, b.restarts),
            (0, 0, 0),
            "silent, still listed"
        );
        assert_eq!(b.latency_us, None);
        assert_eq!(b.reject_rate, None);
        let (ta, tb) = (det(&r.totals.detectors, 1), det(&r.totals.detectors, 2));
        assert_eq!((ta.frames, ta.lost, ta.restarts), (6, 5, 0));
        assert_eq!((tb.frames, tb.lost, tb.restarts), (7, 1, 2));
    }

    #[test]
    fn the_extremes_of_the_frame_ids_neither_wrap_nor_overflow() {
        let mut m = Monitor::new(0).unwrap();
        let v = verdicts(0, 0);
        m.observe(&header(3, u64::MAX, 0, 0, MS), &v, 0);
        m.observe(&header(3, 0, 0, 0, MS), &v, 0);
        m.observe(&header(3, u64::MAX, 0, 0, MS), &v, 0);
        let r = m.report(MS, SubscriberCounts::default());
        let d = det(&r.detectors, 3);
        assert_eq!((d.lost, d.restarts), (u64::MAX - 1, 1));
    }

    #[test]
    fn rates_fractions_and_latency() {
        let mut m = Monitor::new(500 * MS).unwrap();
        // 4 frames of 5 detections over half a second: 2 of 20 rejected, 5 disagree.
        for (f, rejected, disagree, latency) in [
            (0, 0, 1, 100_000),
            (1, 1, 2, 200_000),
            (2, 1, 0, 300_000),
            (3, 0, 2, 400_000),
        ] {
            m.observe(
                &header(9, f, 5, rejected, latency),
                &verdicts(5, disagree),
                700 * MS,
            );
        }
        let r = m.report(
            1_000 * MS,
            SubscriberCounts {
                lost_batches: 3,
                scorer_restarts: 1,
            },
        );
        assert_eq!((r.interval_s, r.t), (0.5, 0.5));
        let d = det(&r.detectors, 9);
        assert_eq!(
            (d.frames, d.detections, d.rejected, d.class_disagrees),
            (4, 20, 2, 5)
        );
        assert_eq!(d.frames_per_s, 8.0);
        assert_eq!(d.reject_rate, Some(0.1));
        assert_eq!(d.class_disagrees_fraction, Some(0.25));
        assert!((d.idle_s - 0.3).abs() < 1e-9, "{}", d.idle_s);
        let l = d.latency_us.unwrap();
        // Two significant digits: within 1% of the exact percentiles.
        assert!((l.p50 - 200.0).abs() <= 2.0, "{l:?}");
        assert!((l.p99 - 400.0).abs() <= 4.0, "{l:?}");
        assert_eq!((r.lost_batches, r.scorer_restarts), (3, 1));
        // The subscriber's counters are totals: an interval reports what they grew by.
        m.observe(&header(9, 4, 0, 0, 0), &[], 1_200 * MS);
        let r = m.report(
            1_500 * MS,
            SubscriberCounts {
                lost_batches: 5,
                scorer_restarts: 1,
            },
        );
        assert_eq!((r.lost_batches, r.scorer_restarts), (2, 0));
        assert_eq!((r.totals.lost_batches, r.totals.scorer_restarts), (5, 1));
        let d = det(&r.detectors, 9);
        assert_eq!((d.frames, d.detections, d.reject_rate), (1, 0, None));
        assert_eq!(
            d.latency_us.unwrap().p50,
            0.0,
            "a zero latency still counts"
        );
        let t = det(&r.totals.detectors, 9);
        assert_eq!((t.frames, t.detections, t.rejected), (5, 20, 2));
        assert_eq!(t.frames_per_s, 5.0);
        assert_eq!(t.reject_rate, Some(0.1));
    }

    #[test]
    fn frames_without_a_capture_time_count_but_have_no_latency() {
        let mut m = Monitor::new(0).unwrap();
        let mut h = header(1, 0, 1, 1, 0);
        h.capture_ns = 0;
        m.observe(&h, &verdicts(1, 0), 0);
        // A capture time after the verdict: a clock other than CLOCK_MONOTONIC.
        let mut h = header(1, 1, 1, 1, 0);
        h.capture_ns = h.publish_ns + 1;
        m.observe(&h, &verdicts(1, 0), 0);
        let r = m.report(MS, SubscriberCounts::default());
        let d = det(&r.detectors, 1);
        assert_eq!(
            (d.frames, d.reject_rate, d.latency_us),
            (2, Some(1.0), None)
        );
        // A report at the very start of an interval divides by nothing.
        let r = m.report(MS, SubscriberCounts::default());
        assert_eq!(r.interval_s, 0.0);
        assert_eq!(det(&r.detectors, 1).frames_per_s, 0.0);
    }

    #[test]
    fn detectors_beyond_the_table_are_counted_not_followed() {
        let mut m = Monitor::new(0).unwrap();
        for id in 0..MAX_DETECTORS as u64 + 10 {
            m.observe(&header(id, 0, 0, 0, MS), &[], 0);
        }
        m.observe(&header(0, 1, 0, 0, MS), &[], 0);
        assert_eq!(m.detectors(), MAX_DETECTORS);
        let r = m.report(MS, SubscriberCounts::default());
        assert_eq!(r.untracked_batches, 10);
        assert_eq!(r.totals.untracked_batches, 10);
        assert_eq!(det(&r.detectors, 0).frames, 2);
        let r = m.report(2 * MS, SubscriberCounts::default());
        assert_eq!((r.untracked_batches, r.totals.untracked_batches), (0, 10));
    }

    #[test]
    fn the_report_serializes_with_nulls_for_undefined_rates() {
        let mut m = Monitor::new(0).unwrap();
        m.observe(&header(4, 0, 0, 0, MS), &[], 0);
        let json = serde_json::to_value(m.report(MS, SubscriberCounts::default())).unwrap();
        let d = &json["detectors"][0];
        assert_eq!(d["detector_id"], 4);
        assert!(d["reject_rate"].is_null());
        assert_eq!(d["latency_us"]["p50"].as_f64().map(|v| v > 0.0), Some(true));
        assert_eq!(json["totals"]["detectors"][0]["frames"], 1);
    }
}

/// One verdict batch as `gmmdet tail` prints it: the header's fields, when it was received, the
/// subscriber's loss count so far, and every record. A record's `max_log_likelihood` is the f32
/// itself (shortest decimal that reads back to the same f32), `null` when not scored.
#[derive(Debug, Serialize)]
pub struct BatchRecord {
    pub sequence: u64,
    /// 16 lowercase hex digits, as in `gmmdet status`.
    pub scorer_id: String,
    pub model_id: String,
    pub detector_id: u64,
    pub frame_id: u64,
    pub batch_flags: u32,
    pub capture_ns: u64,
    pub publish_ns: u64,
    /// CLOCK_MONOTONIC when this subscriber took the batch.
    pub received_ns: u64,
    pub num_detections: u32,
    pub num_rejected: u32,
    pub num_invalid: u32,
    /// [`crate::VerdictSubscriber::lost_batches`] after this batch.
    pub lost_batches: u64,
    pub verdicts: Vec<RecordJson>,
}

#[derive(Debug, Serialize)]
pub struct RecordJson {
    pub max_log_likelihood: Option<f32>,
    pub best_class: u32,
    pub predicted_class: u32,
    pub flags: u32,
}

impl BatchRecord {
    pub fn new(
        h: &VerdictBatchHeader,
        verdicts: &[Verdict],
        received_ns: u64,
        lost_batches: u64,
    ) -> Self {
        Self {
            sequence: h.sequence,
            scorer_id: format!("{:016x}", h.scorer_id),
            model_id: format!("{:016x}", h.model_id),
            detector_id: h.detector_id,
            frame_id: h.frame_id,
            batch_flags: h.batch_flags,
            capture_ns: h.capture_ns,
            publish_ns: h.publish_ns,
            received_ns,
            num_detections: h.num_detections,
            num_rejected: h.num_rejected,
            num_invalid: h.num_invalid,
            lost_batches,
            verdicts: verdicts
                .iter()
                .map(|v| RecordJson {
                    max_log_likelihood: Some(v.max_log_likelihood).filter(|x| !x.is_nan()),
                    best_class: v.best_class,
                    predicted_class: v.predicted_class,
                    flags: v.flags,
                })
                .collect(),
        }
    }
}

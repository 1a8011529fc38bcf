//! When the next logit batch is due: `serve --wait adaptive` predicts it from the detector's
//! recent frame period, sleeps until a little before it and spins over its arrival.
//!
//! The period is the median of the last [`WINDOW`] inter-arrival times, trusted only when the
//! middle six of them agree (a detector at a steady rate, allowing one late or missed frame
//! either way); bursts, pauses or several detectors out of phase give no period, and the scorer
//! then waits for events as `--wait event` does. The next due time is the median of the last
//! arrivals each carried forward by whole periods, so one late frame (a detector that keeps its
//! own schedule catches up) does not move it.

use std::time::Duration;

/// Inter-arrival times the period is taken from.
const WINDOW: usize = 8;
/// The middle six intervals may spread by this fraction of the median (1/8).
const SPREAD_SHIFT: u32 = 3;
/// Shortest period paced: the WaitSet's timeout counts whole milliseconds (epoll), so a faster
/// detector leaves nothing to sleep through; it gets event mode.
const MIN_PERIOD_NS: u64 = 2_000_000;
/// Longest period paced: a detector slower than this gains nothing worth a prediction.
const MAX_PERIOD_NS: u64 = 1_000_000_000;
/// Awake this long before a batch is due: the WaitSet timeout's slack (the kernel's default
/// timer slack is 50 us), the wake-up itself, and warming the kernel.
const LEAD_NS: u64 = 200_000;
/// Spinning gives up this long after the due time (a frame late or skipped); the scorer then
/// waits for the event.
const GRACE_NS: u64 = 1_000_000;
/// The WaitSet's timeout granularity (epoll_wait takes milliseconds, rounded up).
const TICK_NS: u64 = 1_000_000;
/// A detector's own publish stamp is believed when it is at most this much older than our
/// receive time (same clock, CLOCK_MONOTONIC); otherwise our receive time stands in.
const MAX_TRANSIT_NS: u64 = 2_000_000;

/// What the scorer does until the next batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Wake {
    /// No stable period (or the due batch did not come): wait for the event.
    OnEvent,
    /// Sleep in the WaitSet this long (whole milliseconds), then plan again.
    Sleep(Duration),
    /// The batch is due within a tick: spin until it arrives or this time (ns) passes.
    SpinUntil(u64),
}

/// Arrivals kept: one more than the intervals between them.
const ARRIVALS: usize = WINDOW + 1;

/// The last arrivals of logit batches and the period and due time they show.
#[derive(Debug, Clone)]
pub(crate) struct Pacing {
    /// A ring, never decreasing: the oldest at `next` once full.
    arrivals: [u64; ARRIVALS],
    /// Arrivals recorded so far, up to [`ARRIVALS`].
    filled: usize,
    /// Where the next arrival goes in the ring.
    next: usize,
    /// The period of the last full window, if steady, and the next due time it gives (kept so
    /// planning sorts nothing).
    period: Option<u64>,
    due: Option<u64>,
}

impl Pacing {
    pub(crate) fn new() -> Self {
        Self {
            arrivals: [0; ARRIVALS],
            filled: 0,
            next: 0,
            period: None,
            due: None,
        }
    }

    /// Notes a batch's arrival (ns, CLOCK_MONOTONIC). Arrivals going backwards (a detector's
    /// stamp older than the last) count as a zero interval: not a steady rate.
    pub(crate) fn arrived(&mut self, at_ns: u64) {
        let latest = self.arrivals[(self.next + ARRIVALS - 1) % ARRIVALS]; // 0 while empty
        self.arrivals[self.next] = at_ns.max(latest);
        self.next = (self.next + 1) % ARRIVALS;
        self.filled = (self.filled + 1).min(ARRIVALS);
        self.period = self.stable_period();
        self.due = self.period.map(|p| self.projected_due(p));
    }

    /// The `i`-th arrival, oldest first, once the ring is full.
    fn arrival(&self, i: usize) -> Option<u64> {
        (self.filled == ARRIVALS).then(|| self.arrivals[(self.next + i) % ARRIVALS])
    }

    /// The median interval, when the window is full and steady and the period within range.
    fn stable_period(&self) -> Option<u64> {
        let mut s = [0u64; WINDOW];
        for (i, interval) in s.iter_mut().enumerate() {
            *interval = self.arrival(i + 1)?.saturating_sub(self.arrival(i)?);
        }
        s.sort_unstable(); // eight words on the stack
        let median = s[WINDOW / 2];
        let steady = s[WINDOW - 2] - s[1] <= median >> SPREAD_SHIFT;
        let in_range = (MIN_PERIOD_NS..=MAX_PERIOD_NS).contains(&median);
        (steady && in_range).then_some(median)
    }

    /// The median of the arrivals each carried forward to the next frame by whole periods.
    fn projected_due(&self, period: u64) -> u64 {
        let mut at = [0u64; ARRIVALS];
        for (i, due) in at.iter_mut().enumerate() {
            let carried = (ARRIVALS - i) as u64 * period;
            *due = self.arrival(i).unwrap_or(0).saturating_add(carried);
        }
        at.sort_unstable();
        at[ARRIVALS / 2]
    }

    /// The detector's period, if it keeps a steady one.
    #[cfg(test)]
    fn period(&self) -> Option<u64> {
        self.period
    }

    /// When the next batch is due (ns), if the detector keeps a steady period.
    pub(crate) fn next_due(&self) -> Option<u64> {
        self.due
    }

    /// What to do at `now_ns` until the next batch, sleeping at most `longest`.
    pub(crate) fn plan(&self, now_ns: u64, longest: Duration) -> Wake {
        let Some(due) = self.next_due() else {
            return Wake::OnEvent;
        };
        let give_up = due + GRACE_NS;
        if now_ns >= give_up {
            return Wake::OnEvent;
        }
        let asleep_ns = due.saturating_sub(LEAD_NS).saturating_sub(now_ns);
        if asleep_ns < TICK_NS {
            return Wake::SpinUntil(give_up);
        }
        // Whole ticks, rounded down: the WaitSet rounds up, and waking late is what this avoids.
        let ticks = Duration::from_nanos(asleep_ns / TICK_NS * TICK_NS);
        Wake::Sleep(ticks.min(longest))
    }
}

/// The arrival time of a batch: its detector's publish stamp when plausible (not after our
/// receive time, nor long before it), so the prediction follows the detector's clock however
/// late the scorer woke; otherwise our own receive time.
pub(crate) fn arrival_ns(detector_publish_ns: u64, receive_ns: u64) -> u64 {
    match receive_ns.checked_sub(detector_publish_ns) {
        Some(transit) if transit <= MAX_TRANSIT_NS => detector_publish_ns,
        _ => receive_ns,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const LONGEST: Duration = Duration::from_millis(100);

    fn steady(period: u64, frames: u64) -> Pacing {
        let mut p = Pacing::new();
        for i in 0..frames {
            p.arrived(1_000 * MS + i * period);
        }
        p
    }

    #[test]
    fn a_steady_detector_has_its_period_after_a_full_window() {
        assert_eq!(steady(33 * MS, WINDOW as u64).period(), None);
        let p = steady(33 * MS, WINDOW as u64 + 1);
        assert_eq!(p.period(), Some(33 * MS));
        assert_eq!(p.next_due(), Some(1_000 * MS + 9 * 33 * MS));
    }

    #[test]
    fn jitter_and_one_late_frame_keep_the_period() {
        let mut p = Pacing::new();
        let mut t = 1_000 * MS;
        for i in 0..20u64 {
            // +-60 us of jitter, and frame 15 is 5 ms late (a long then a short interval).
            let jitter = (i * 37 % 120) * 1_000;
            let late = if i == 15 { 5 * MS } else { 0 };
            p.arrived(t + jitter + late);
            t += 10 * MS;
        }
        let period = p.period().expect("steady");
        assert!(period.abs_diff(10 * MS) < 200_000, "{period}");
    }

    #[test]
    fn a_late_frame_does_not_move_the_next_due_time() {
        let mut p = Pacing::new();
        for i in 0..20u64 {
            let late = if i == 19 { 3 * MS } else { 0 };
            p.arrived(1_000 * MS + i * 10 * MS + late);
        }
        assert_eq!(p.period(), Some(10 * MS));
        assert_eq!(p.next_due(), Some(1_000 * MS + 20 * 10 * MS));
    }

    #[test]
    fn bursts_pauses_and_two_detectors_out_of_phase_have_no_period() {
        let mut bursts = Pacing::new();
        for i in 0..40u64 {
            bursts.arrived(1_000 * MS + (i / 5) * 50 * MS + (i % 5) * 20_000);
        }
        assert_eq!(bursts.period(), None);
        let mut two = Pacing::new();
        for i in 0..40u64 {
            two.arrived(1_000 * MS + (i / 2) * 33 * MS + (i % 2) * 10 * MS);
        }
        assert_eq!(two.period(), None);
        let mut halting = Pacing::new();
        let mut t = 1_000 * MS;
        for i in 0..40u64 {
            t += 20 * MS + if i % 3 == 0 { 40 * MS } else { 0 };
            halting.arrived(t);
        }
        assert_eq!(halting.period(), None);
    }

    #[test]
    fn periods_out_of_range_are_not_paced() {
        assert_eq!(steady(MS, 20).period(), None);
        assert_eq!(steady(2 * MAX_PERIOD_NS, 20).period(), None);
        assert_eq!(steady(MIN_PERIOD_NS, 20).period(), Some(MIN_PERIOD_NS));
    }

    #[test]
    fn arrivals_going_backwards_are_not_a_rate() {
        let mut p = steady(33 * MS, 20);
        let last = p.next_due().unwrap() - 33 * MS;
        for i in 0..WINDOW as u64 {
            p.arrived(last - i * MS);
        }
        assert_eq!(p.period(), None);
        assert_eq!(p.plan(last, LONGEST), Wake::OnEvent);
    }

    #[test]
    fn the_plan_sleeps_whole_ticks_then_spins_over_the_due_time() {
        let p = steady(33 * MS, 20);
        let due = p.next_due().unwrap();
        let last = due - 33 * MS;
        // Just after a batch: sleep, in whole milliseconds, never past the lead.
        let Wake::Sleep(d) = p.plan(last + 300_000, LONGEST) else {
            panic!("sleeps")
        };
        assert_eq!(d.as_nanos() as u64 % TICK_NS, 0);
        assert!(last + 300_000 + d.as_nanos() as u64 <= due - LEAD_NS);
        assert!(last + 300_000 + d.as_nanos() as u64 + TICK_NS > due - LEAD_NS);
        // Capped by the longest sleep (the signal poll).
        assert_eq!(
            p.plan(last, Duration::from_millis(10)),
            Wake::Sleep(Duration::from_millis(10))
        );
        // Less than a tick before the lead: spin until the grace after the due time.
        assert_eq!(
            p.plan(due - LEAD_NS - TICK_NS / 2, LONGEST),
            Wake::SpinUntil(due + GRACE_NS)
        );
        assert_eq!(p.plan(due + 10, LONGEST), Wake::SpinUntil(due + GRACE_NS));
        // The batch did not come: back to events.
        assert_eq!(p.plan(due + GRACE_NS, LONGEST), Wake::OnEvent);
        assert_eq!(Pacing::new().plan(due, LONGEST), Wake::OnEvent);
    }

    #[test]
    fn a_detector_stamp_is_believed_only_when_plausible() {
        assert_eq!(arrival_ns(1_000 * MS, 1_000 * MS + 30_000), 1_000 * MS);
        assert_eq!(arrival_ns(1_000 * MS, 1_000 * MS), 1_000 * MS);
        // From the future, from long ago, or zero (a foreign detector): our own receive time.
        assert_eq!(arrival_ns(1_001 * MS, 1_000 * MS), 1_000 * MS);
        assert_eq!(arrival_ns(990 * MS, 1_000 * MS), 1_000 * MS);
        assert_eq!(arrival_ns(0, 1_000 * MS), 1_000 * MS);
    }
}

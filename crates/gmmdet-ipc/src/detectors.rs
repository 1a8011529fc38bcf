//! The scorer's memory of the detectors it hears from, in a table of fixed size: whatever
//! detector ids arrive (they are the detectors' word, not checked), the hot path allocates
//! nothing and the table never grows. A detector pushed out to make room is counted.

/// Slots in the table: a power of two, far above any QoS limit on live detectors.
pub const DETECTOR_SLOTS: usize = 1024;
/// Slots probed for an id before the least recently seen of them is reused.
const PROBE: usize = 8;

#[derive(Debug, Clone, Copy, Default)]
struct Slot {
    id: u64,
    last_frame: u64,
    /// `BATCH_*` flags already logged for this detector.
    warned: u32,
    /// When the slot was last used (the table's own clock); 0 = empty.
    seen: u64,
}

/// What one batch told about its detector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Observation {
    /// Frames between this one and the last one heard from the detector (lost on the way in).
    pub gap: u64,
    /// The frame id did not advance: the detector restarted (or repeats ids). Not a gap.
    pub restarted: bool,
    /// The batch has flags not yet logged for this detector.
    pub first_warning: bool,
}

#[derive(Debug, Clone)]
pub struct DetectorTable {
    slots: Box<[Slot]>,
    clock: u64,
    evicted: u64,
}

impl Default for DetectorTable {
    fn default() -> Self {
        Self::new()
    }
}

impl DetectorTable {
    pub fn new() -> Self {
        Self {
            slots: vec![Slot::default(); DETECTOR_SLOTS].into_boxed_slice(),
            clock: 0,
            evicted: 0,
        }
    }

    /// Detectors forgotten to make room for another: their next frame starts afresh (no gap
    /// counted across it).
    pub fn evicted(&self) -> u64 {
        self.evicted
    }

    /// Records frame `frame` of detector `id`, whose batch had `flags`.
    pub fn observe(&mut self, id: u64, frame: u64, flags: u32) -> Observation {
        self.clock += 1;
        let i = self.slot_for(id);
        let s = &mut self.slots[i];
        let mut o = Observation::default();
        if s.seen != 0 && s.id == id {
            match frame.checked_sub(s.last_frame) {
                Some(0) | None => o.restarted = true,
                Some(step) => o.gap = step - 1,
            }
            o.first_warning = flags & !s.warned != 0;
            s.warned |= flags;
        } else {
            self.evicted += (s.seen != 0) as u64;
            s.id = id;
            s.warned = flags;
            o.first_warning = flags != 0;
        }
        s.last_frame = frame;
        s.seen = self.clock;
        o
    }

    /// The slot holding `id`, else an empty one, else the least recently seen one, among the
    /// `PROBE` slots after the id's hash.
    fn slot_for(&self, id: u64) -> usize {
        // Fibonacci hashing: spreads consecutive ids over the table.
        let home = (id.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 54) as usize;
        let probe = (0..PROBE).map(|k| (home + k) % DETECTOR_SLOTS);
        probe
            .clone()
            .find(|&i| self.slots[i].seen != 0 && self.slots[i].id == id)
            .or_else(|| probe.clone().find(|&i| self.slots[i].seen == 0))
            .unwrap_or_else(|| {
                probe
                    .min_by_key(|&i| self.slots[i].seen)
                    .expect("PROBE > 0")
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_restarts_and_warnings() {
        let mut t = DetectorTable::new();
        assert_eq!(t.observe(7, 10, 0), Observation::default());
        assert_eq!(t.observe(7, 11, 0).gap, 0);
        assert_eq!(t.observe(7, 15, 0).gap, 3);
        // Backwards (a restarted detector) and repeated ids are not gaps.
        assert!(t.observe(7, 0, 0).restarted);
        assert!(t.observe(7, 0, 0).restarted);
        assert_eq!(t.observe(7, 2, 0).gap, 1);
        // The extremes of the id space neither wrap nor overflow.
        assert_eq!(t.observe(8, u64::MAX, 0), Observation::default());
        assert!(t.observe(8, 0, 0).restarted);
        assert_eq!(t.observe(8, u64::MAX, 0).gap, u64::MAX - 1);
        // Each flag warns once per detector.
        assert!(t.observe(9, 0, 1).first_warning);
        assert!(!t.observe(9, 1, 1).first_warning);
        assert!(t.observe(9, 2, 3).first_warning);
        assert_eq!(t.evicted(), 0);
    }

    #[test]
    fn many_ids_evict_the_least_recent_and_count_it() {
        let mut t = DetectorTable::new();
        for id in 0..100_000u64 {
            t.observe(id, 0, 0);
        }
        assert_eq!(t.evicted(), 100_000 - DETECTOR_SLOTS as u64);
        // A busy detector keeps its slot while others churn around it.
        let mut t = DetectorTable::new();
        for (frame, id) in (1_000_000..1_050_000u64).enumerate() {
            t.observe(u64::MAX, frame as u64, 0);
            t.observe(id, 0, 0);
        }
        assert_eq!(t.observe(u64::MAX, 50_000, 0), Observation::default());
    }
}

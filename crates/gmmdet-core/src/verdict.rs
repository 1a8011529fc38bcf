//! The verdict record as it travels (`docs/schema.md`): plain `repr(C)` data with no
//! transport dependency, so the kernel can write it and `ipc::schema` re-export it without the
//! math depending on iceoryx2.

/// Verdict flag: valid and not below the threshold (every valid detection when the model has none).
pub const ACCEPT: u32 = 1 << 0;
/// Verdict flag: a logit is NaN or infinite, or so large that the likelihood overflows f32; the
/// detection is rejected, its likelihood NaN.
pub const INVALID_INPUT: u32 = 1 << 1;
/// Verdict flag: the batch's logit dimension or head does not match the model; not scored.
pub const DIM_MISMATCH: u32 = 1 << 2;
/// Verdict flag: the class with the highest log-likelihood is not the detector's predicted
/// class (docs/method.md, "Scoring": 75-97% of such detections were errors).
pub const CLASS_DISAGREES: u32 = 1 << 3;

/// The verdict on one detection, laid out as it travels (`docs/schema.md`): the scorer
/// writes these straight into shared memory.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Verdict {
    /// `max_i log p(l; G_i)`; NaN when the detection was not scored.
    pub max_log_likelihood: f32,
    /// The known class attaining it.
    pub best_class: u32,
    /// The detector's predicted class, echoed (`u32::MAX` when unknown).
    pub predicted_class: u32,
    /// [`ACCEPT`], [`INVALID_INPUT`], [`DIM_MISMATCH`], [`CLASS_DISAGREES`].
    pub flags: u32,
}

impl Verdict {
    pub fn valid(&self) -> bool {
        self.flags & (INVALID_INPUT | DIM_MISMATCH) == 0
    }
    pub fn accept(&self) -> bool {
        self.flags & ACCEPT != 0
    }
    /// Records the detector's predicted class and flags a disagreement with the best class.
    pub fn set_predicted(&mut self, class: u32) {
        self.predicted_class = class;
        let disagrees = self.valid() & (class != self.best_class);
        self.flags |= CLASS_DISAGREES * disagrees as u32;
    }
    /// The verdict for a detection that could not be scored.
    pub fn invalid() -> Self {
        Self {
            max_log_likelihood: f32::NAN,
            best_class: u32::MAX,
            predicted_class: u32::MAX,
            flags: INVALID_INPUT,
        }
    }
    /// The verdict for a detection of a batch the model cannot score.
    pub fn mismatch(predicted: u32) -> Self {
        Self {
            max_log_likelihood: f32::NAN,
            best_class: u32::MAX,
            predicted_class: predicted,
            flags: DIM_MISMATCH,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn predicted_class_disagreement_is_flagged_for_valid_detections_only() {
        let mut v = Verdict {
            max_log_likelihood: -3.0,
            best_class: 2,
            predicted_class: u32::MAX,
            flags: ACCEPT,
        };
        v.set_predicted(2);
        assert_eq!(v.flags, ACCEPT);
        v.set_predicted(1);
        assert_eq!(v.flags, ACCEPT | CLASS_DISAGREES);
        let mut m = Verdict::mismatch(4);
        m.set_predicted(4);
        assert_eq!(m.flags, DIM_MISMATCH);
        assert!(!m.valid() && !m.accept());
    }
}

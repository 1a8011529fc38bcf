//! One recorded detection as ring words: a fixed header, then its D logits (f32 bits). The hot
//! loop encodes, the writer decodes; both know D.

use gmmdet_core::verdict::Verdict;

/// One detection to record, borrowed from the logit batch and its verdict.
#[derive(Debug, Clone, Copy)]
pub struct Row<'a> {
    pub detector_id: u64,
    pub frame_id: u64,
    pub capture_ns: u64,
    /// x1, y1, x2, y2 as the detector sent them.
    pub bbox: [f32; 4],
    pub score: f32,
    /// The detector's predicted class.
    pub label: u32,
    pub verdict: Verdict,
    /// The model that scored it (FNV-1a of its file).
    pub model_id: u64,
    pub logits: &'a [f32],
}

/// An owned [`Row`], as the writer gets it back.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub detector_id: u64,
    pub frame_id: u64,
    pub capture_ns: u64,
    pub bbox: [f32; 4],
    pub score: f32,
    pub label: u32,
    pub verdict: Verdict,
    pub model_id: u64,
    pub logits: Vec<f32>,
}

/// Header words: three u64 ids and times, the box, score, label, the verdict's four words, the
/// model id.
const HEADER_WORDS: usize = 6 + 4 + 2 + 4 + 2;

pub fn words_per_record(dim: usize) -> usize {
    HEADER_WORDS + dim
}

fn split(v: u64) -> [u32; 2] {
    [v as u32, (v >> 32) as u32]
}

fn join(w: &[u32]) -> u64 {
    w[0] as u64 | (w[1] as u64) << 32
}

/// Writes `row` into `out` (exactly [`words_per_record`] long).
pub fn encode(row: &Row, out: &mut [u32]) {
    let v = row.verdict;
    let head: [u32; HEADER_WORDS] = [
        split(row.detector_id)[0],
        split(row.detector_id)[1],
        split(row.frame_id)[0],
        split(row.frame_id)[1],
        split(row.capture_ns)[0],
        split(row.capture_ns)[1],
        row.bbox[0].to_bits(),
        row.bbox[1].to_bits(),
        row.bbox[2].to_bits(),
        row.bbox[3].to_bits(),
        row.score.to_bits(),
        row.label,
        v.max_log_likelihood.to_bits(),
        v.best_class,
        v.predicted_class,
        v.flags,
        split(row.model_id)[0],
        split(row.model_id)[1],
    ];
    out[..HEADER_WORDS].copy_from_slice(&head);
    for (o, x) in out[HEADER_WORDS..].iter_mut().zip(row.logits) {
        *o = x.to_bits();
    }
}

/// Reads back what [`encode`] wrote.
pub fn decode(w: &[u32], dim: usize) -> Record {
    let f = |i: usize| f32::from_bits(w[i]);
    Record {
        detector_id: join(&w[0..2]),
        frame_id: join(&w[2..4]),
        capture_ns: join(&w[4..6]),
        bbox: [f(6), f(7), f(8), f(9)],
        score: f(10),
        label: w[11],
        verdict: Verdict {
            max_log_likelihood: f(12),
            best_class: w[13],
            predicted_class: w[14],
            flags: w[15],
        },
        model_id: join(&w[16..18]),
        logits: w[HEADER_WORDS..HEADER_WORDS + dim]
            .iter()
            .map(|&b| f32::from_bits(b))
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_comes_back_bit_for_bit() {
        let logits = [1.5f32, f32::NAN, -0.0, f32::INFINITY, 3e-41];
        let row = Row {
            detector_id: u64::MAX - 3,
            frame_id: 1 << 40,
            capture_ns: 123_456_789_012,
            bbox: [1.0, 2.0, 3.5, -4.0],
            score: 0.25,
            label: 7,
            verdict: Verdict {
                max_log_likelihood: -17.5,
                best_class: 2,
                predicted_class: 7,
                flags: 8,
            },
            model_id: 0xdead_beef_0123_4567,
            logits: &logits,
        };
        let mut w = vec![0; words_per_record(5)];
        encode(&row, &mut w);
        let r = decode(&w, 5);
        assert_eq!(
            (r.detector_id, r.frame_id, r.capture_ns, r.model_id),
            (row.detector_id, row.frame_id, row.capture_ns, row.model_id)
        );
        assert_eq!(
            (r.bbox, r.score, r.label, r.verdict),
            (row.bbox, row.score, row.label, row.verdict)
        );
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&r.logits), bits(&logits));
    }
}

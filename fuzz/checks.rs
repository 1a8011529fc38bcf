//! What every fuzz target asserts, shared with `tests/offline/fuzz_regressions.rs` (which includes this
//! file), so a kept crash input is re-checked by the normal `cargo test`.

use std::io::Cursor;
use std::path::Path;

use std::sync::{Mutex, OnceLock};

use gmmdet_core::Model;
use gmmdet_ipc::schema::{
    DetectionMeta, LogitBatchHeader, Verdict, Word, DIM_MISMATCH, HEAD_SOFTMAX, INVALID_INPUT,
    META_WORDS, SCHEMA_VERSION, VERDICT_WORDS,
};
use gmmdet_serve::BatchScorer;
use gmmdet_toolkit::data::{Detections, Limits};

/// Small enough that no input can make a run allocate more than libFuzzer's 2 GB limit.
const LIMITS: Limits = Limits {
    max_bytes: 64 << 20,
};

/// Runs the named target's checks on `data`; true when the input loaded.
pub fn check(target: &str, data: &[u8]) -> bool {
    match target {
        "model_loader" => model_loader(data),
        "json_loader" => json_loader(data),
        "npz_loader" => npz_loader(data),
        "serve_batch" => serve_batch(data),
        _ => panic!("unknown fuzz target {target}"),
    }
}

/// No panic; a model that loads writes out and reads back as the same model.
pub fn model_loader(data: &[u8]) -> bool {
    let Ok(model) = Model::from_bytes(data, Path::new("fuzz.safetensors")) else {
        return false;
    };
    let back = Model::from_bytes(&model.to_bytes(), Path::new("written.safetensors"))
        .expect("a model gmmdet wrote loads");
    assert_eq!(back, model, "the round trip changed the model");
    true
}

pub fn json_loader(data: &[u8]) -> bool {
    match Detections::from_json_reader(data, Path::new("fuzz.json"), &LIMITS) {
        Ok(d) => {
            invariants(&d);
            true
        }
        Err(_) => false,
    }
}

pub fn npz_loader(data: &[u8]) -> bool {
    match Detections::from_npz_reader(Cursor::new(data), Path::new("fuzz.npz"), &LIMITS) {
        Ok(d) => {
            invariants(&d);
            true
        }
        Err(_) => false,
    }
}

/// What every consumer of a loaded set relies on.
fn invariants(d: &Detections) {
    assert!(d.dim > 0 && !d.is_empty(), "a set has rows and columns");
    assert_eq!(d.logits.len(), d.len() * d.dim, "logits are len x dim");
    let n = d.len();
    for (key, len) in [
        ("labels", d.labels.as_ref().map(Vec::len)),
        ("type", d.types.as_ref().map(Vec::len)),
        ("scores", d.scores.as_ref().map(Vec::len)),
        ("ious", d.ious.as_ref().map(Vec::len)),
    ] {
        assert!(len.is_none_or(|l| l == n), "{key}: {len:?} rows for {n}");
    }
}

/// A logit batch as the scorer gets it, from: one byte saying whether the header's version, head
/// and dimension are forced to the model's (even) or taken as given (odd), so that most inputs
/// reach scoring; 48 bytes of header fields (little endian, in order); the payload words.
fn logit_batch(data: &[u8]) -> (LogitBatchHeader, Vec<Word>) {
    let (force, data) = data
        .split_first()
        .map_or((true, data), |(m, d)| (m % 2 == 0, d));
    let mut head = [0u8; 48];
    let n = data.len().min(48);
    head[..n].copy_from_slice(&data[..n]);
    let u32_at = |i: usize| u32::from_le_bytes(head[i..i + 4].try_into().expect("4 bytes"));
    let u64_at = |i: usize| u64::from_le_bytes(head[i..i + 8].try_into().expect("8 bytes"));
    let mut h = LogitBatchHeader {
        schema_version: u32_at(0),
        head: u32_at(4),
        detector_id: u64_at(8),
        frame_id: u64_at(16),
        capture_ns: u64_at(24),
        publish_ns: u64_at(32),
        num_detections: u32_at(40),
        logit_dim: u32_at(44),
    };
    if force {
        h.schema_version = SCHEMA_VERSION;
        h.head = HEAD_SOFTMAX;
        h.logit_dim = SERVE_DIM as u32;
        h.num_detections %= 40;
    }
    let words = data[n..]
        .chunks_exact(4)
        .map(|c| Word {
            bits: u32::from_le_bytes(c.try_into().expect("4 bytes")),
        })
        .collect();
    (h, words)
}

/// The scorers of a small model (D = 4, 3 classes, a threshold), with and without per-class
/// values, made once.
fn serve_scorers() -> &'static Mutex<[BatchScorer; 2]> {
    static S: OnceLock<Mutex<[BatchScorer; 2]>> = OnceLock::new();
    S.get_or_init(|| {
        let base = gmmdet_core::random_model(3, 2, 0);
        let mut meta = base.meta().clone();
        meta.threshold = Some(-20.0);
        let model = Model::new(meta, base.gmms().to_vec()).expect("a valid model");
        let make = |per_class| BatchScorer::new(&model, per_class).expect("D = 4 scores");
        Mutex::new([make(false), make(true)])
    })
}
const SERVE_DIM: usize = 4;

/// Serve's check-and-score on any header and payload: no panic (so nothing is read past the
/// payload: every read is a bounds-checked slice of it), records exactly as many as the plan
/// says, and every record's flags consistent with its likelihood and the counts.
pub fn serve_batch(data: &[u8]) -> bool {
    let (h, payload) = logit_batch(data);
    let mut scorers = serve_scorers().lock().unwrap_or_else(|e| e.into_inner());
    let mut scored = false;
    for b in scorers.iter_mut() {
        let plan = b.plan(&h, payload.len());
        if plan.malformed() {
            assert_eq!(plan.words(), 0, "a malformed batch has no records");
            continue;
        }
        let n = h.num_detections as usize;
        assert_eq!(plan.detections, n);
        assert!(
            n * (META_WORDS + h.logit_dim as usize) <= payload.len(),
            "{plan:?}"
        );
        let mut out = vec![Word::default(); plan.words()];
        let counts = b.fill(&plan, &payload, &mut out);
        let (records, per_class) = out.split_at(n * VERDICT_WORDS);
        let verdicts: &[Verdict] = bytemuck::cast_slice(records);
        let metas: &[DetectionMeta] = bytemuck::cast_slice(&payload[..n * META_WORDS]);
        for (v, m) in verdicts.iter().zip(metas) {
            assert_eq!(v.predicted_class, m.label);
            if !plan.scored() {
                assert_eq!(v.flags, DIM_MISMATCH, "{v:?}");
                continue;
            }
            assert_eq!(v.flags & DIM_MISMATCH, 0, "{v:?}");
            if v.flags & INVALID_INPUT != 0 {
                assert!(v.max_log_likelihood.is_nan() && !v.accept(), "{v:?}");
            } else {
                assert!(
                    v.max_log_likelihood.is_finite() && v.best_class < 3,
                    "{v:?}"
                );
                assert_eq!(v.accept(), v.max_log_likelihood >= -20.0, "{v:?}");
            }
        }
        let rejected = verdicts.iter().filter(|v| !v.accept()).count() as u32;
        let invalid = verdicts
            .iter()
            .filter(|v| v.flags & INVALID_INPUT != 0)
            .count() as u32;
        assert_eq!((counts.rejected, counts.invalid), (rejected, invalid));
        assert_eq!(per_class.len(), n * plan.classes);
        scored |= plan.scored();
    }
    scored
}

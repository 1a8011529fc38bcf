//! What every fuzz target asserts, shared with `tests/fuzz_regressions.rs` (which includes this
//! file), so a kept crash input is re-checked by the normal `cargo test`.

use std::io::Cursor;
use std::path::Path;

use gmmdet::data::{Detections, Limits};
use gmmdet::Model;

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

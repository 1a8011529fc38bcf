//! Helpers of the C ABI tests (tests/c/ and tests/alloc/ include this file with #[path]): status checks
//! with the last error, the fixture model with a threshold, test-set rows, `gmmdet score`.
#![allow(dead_code)]

use std::ffi::CStr;
use std::path::{Path, PathBuf};

use gmmdet_c::*;
use gmmdet_core::Model;
use gmmdet_toolkit::data::Detections;

use crate::common::{gmmdet_ok, sklearn_fixtures};

/// This thread's last error.
pub fn last_error() -> String {
    // SAFETY: never NULL, NUL-terminated, valid until the next call on this thread.
    unsafe { CStr::from_ptr(gmmdet_last_error()) }
        .to_string_lossy()
        .into_owned()
}

/// Asserts GMMDET_OK, with the message otherwise.
#[track_caller]
pub fn ok(status: gmmdet_status) {
    assert_eq!(status, GMMDET_OK, "{}", last_error());
    assert_eq!(last_error(), "", "a success clears the last error");
}

/// The scikit-learn k=5 model (D = 7, softmax, 6 classes) with a threshold, saved in `dir`.
pub fn model_with_threshold(dir: &Path) -> (PathBuf, Model) {
    let mut m = Model::load(&sklearn_fixtures().join("sk_k5.safetensors")).unwrap();
    m.set_threshold(Some(-14.0)).unwrap();
    let p = dir.join("m.safetensors");
    m.save(&p).unwrap();
    (p, m)
}

/// `n` test-set rows (cycling through the set) as f32, with the given rows made NaN or
/// infinite.
pub fn rows(n: usize, start: usize, bad: &[usize]) -> Vec<f32> {
    let t = Detections::load(&sklearn_fixtures().join("test.json")).unwrap();
    let d = t.dim;
    let mut x: Vec<f32> = (0..n * d)
        .map(|i| t.logits[(start * d + i) % t.logits.len()] as f32)
        .collect();
    for (k, &r) in bad.iter().enumerate() {
        x[r * d + k % d] = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][k % 3];
    }
    x
}

/// A detector's predicted class per row: the argmax over the known classes, except every
/// fifth row, which disagrees.
pub fn labels(x: &[f32], d: usize) -> Vec<u32> {
    x.chunks(d)
        .enumerate()
        .map(|(i, row)| {
            let known = &row[..d - 1];
            let am = (0..known.len()).fold(0, |b, j| if known[j] > known[b] { j } else { b });
            if i % 5 == 4 {
                (am as u32 + 1) % (d as u32 - 1)
            } else {
                am as u32
            }
        })
        .collect()
}

/// `gmmdet score --per-class` on `x` (rows of `d`), parsed.
pub fn gmmdet_score(dir: &Path, model: &Path, x: &[f32], d: usize) -> serde_json::Value {
    let input = dir.join("score-in.json");
    let rows: Vec<Vec<f64>> = x
        .chunks(d)
        .map(|r| r.iter().map(|&v| v as f64).collect())
        .collect();
    // serde_json writes a non-finite value as null, which the reader takes as NaN: such a row
    // is invalid either way.
    std::fs::write(&input, serde_json::json!({ "logits": rows }).to_string()).unwrap();
    let out = dir.join("score-out.json");
    gmmdet_ok(&[
        "score",
        "--model",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--per-class",
    ]);
    serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap()
}

/// Asserts that verdict records and per-class values equal `gmmdet score`'s output bit for bit
/// (its f64 numbers are the f32 values widened); `what` names the frame.
pub fn assert_equals_cli(
    cli: &serde_json::Value,
    records: &[gmmdet_core::Verdict],
    per_class: &[f32],
    classes: usize,
    what: &str,
) {
    assert_eq!(
        cli["valid"].as_array().unwrap().len(),
        records.len(),
        "{what}"
    );
    for (i, v) in records.iter().enumerate() {
        let valid = cli["valid"][i].as_bool().unwrap();
        assert_eq!(v.valid(), valid, "{what} row {i}: valid");
        // Without a threshold `gmmdet score` writes no accept list: every valid row is accepted.
        let accept = cli.get("accept").map_or(valid, |a| a[i].as_bool().unwrap());
        assert_eq!(v.accept(), accept, "{what} row {i}: accept");
        if !valid {
            assert!(v.max_log_likelihood.is_nan(), "{what} row {i}");
            continue;
        }
        let ll = cli["max_log_likelihood"][i].as_f64().unwrap() as f32;
        assert_eq!(
            v.max_log_likelihood.to_bits(),
            ll.to_bits(),
            "{what} row {i}: ll"
        );
        assert_eq!(
            v.best_class as u64,
            cli["best_class"][i].as_u64().unwrap(),
            "{what} row {i}: best class"
        );
        for c in 0..classes {
            let want = cli["per_class"][i][c]
                .as_f64()
                .map_or(f32::NEG_INFINITY, |x| x as f32);
            let got = per_class[i * classes + c];
            assert_eq!(got.to_bits(), want.to_bits(), "{what} row {i} class {c}");
        }
    }
}

/// Verdicts as bits (NaN compares equal to itself this way).
pub fn bits(v: &[gmmdet_core::Verdict]) -> Vec<[u32; 4]> {
    v.iter()
        .map(|v| {
            [
                v.max_log_likelihood.to_bits(),
                v.best_class,
                v.predicted_class,
                v.flags,
            ]
        })
        .collect()
}

pub fn f32_bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

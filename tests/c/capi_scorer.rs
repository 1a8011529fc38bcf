//! gmmdet_scorer_score against `gmmdet score` and the Rust scorer, bit for bit: the whole test
//! set in one call and in frames, with and without labels and per-class values, with a
//! threshold and without, NaN and infinite rows included; and the model info it reports.

use crate::capi;
use crate::common;

use std::ffi::CString;
use std::ptr::{null, null_mut};

use capi::*;
use common::sklearn_fixtures;
use gmmdet_c::*;
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_ipc::schema::{fnv1a, CLASS_DISAGREES, HEAD_SOFTMAX};

const D: usize = 7;
const CLASSES: usize = 6;

fn open(path: &std::path::Path) -> *mut gmmdet_scorer {
    let c = CString::new(path.to_str().unwrap()).unwrap();
    let mut s = null_mut();
    // SAFETY: a valid path, a writable out pointer.
    ok(unsafe { gmmdet_scorer_open(c.as_ptr(), &mut s) });
    s
}

/// gmmdet_scorer_score on `x`, with `labels` and per-class values when asked.
fn score(
    s: *mut gmmdet_scorer,
    x: &[f32],
    labels: Option<&[u32]>,
    per_class: bool,
) -> (Vec<Verdict>, Vec<f32>) {
    let n = x.len() / D;
    let mut out = vec![Verdict::default(); n];
    let mut pc = vec![0f32; if per_class { n * CLASSES } else { 0 }];
    let pc_ptr = if per_class {
        pc.as_mut_ptr()
    } else {
        null_mut()
    };
    // SAFETY: buffers of the lengths passed, disjoint.
    ok(unsafe {
        gmmdet_scorer_score(
            s,
            x.as_ptr(),
            n as u32,
            D as u32,
            labels.map_or(null(), |l| l.as_ptr()),
            out.as_mut_ptr(),
            n,
            pc_ptr,
            pc.len(),
        )
    });
    (out, pc)
}

fn check_model(path: &std::path::Path, model: &Model) {
    let dir = tempfile::tempdir().unwrap();
    let s = open(path);
    let mut info = gmmdet_model_info {
        logit_dim: 0,
        head: 9,
        num_classes: 0,
        has_threshold: 9,
        threshold: 0.0,
        reserved: 9,
        model_id: 0,
    };
    // SAFETY: a live scorer, a writable struct.
    ok(unsafe { gmmdet_scorer_info(s, &mut info) });
    assert_eq!(
        (info.logit_dim, info.head, info.num_classes, info.reserved),
        (D as u32, HEAD_SOFTMAX, CLASSES as u32, 0)
    );
    assert_eq!(info.model_id, fnv1a(&std::fs::read(path).unwrap()));
    match model.threshold() {
        Some(t) => assert_eq!((info.has_threshold, info.threshold), (1, t as f32)),
        None => assert_eq!((info.has_threshold, info.threshold), (0, f32::NEG_INFINITY)),
    }
    let x = rows(1300, 0, &[0, 17, 640, 1299]);
    let cli = gmmdet_score(dir.path(), path, &x, D);
    let mut rust = Scorer::new(model).unwrap();
    // The whole set in one call, as `gmmdet score` scores it: bit for bit.
    let (plain, none) = score(s, &x, None, false);
    assert!(none.is_empty());
    let (with_pc, pc) = score(s, &x, None, true);
    assert_eq!(bits(&plain), bits(&with_pc));
    assert_equals_cli(&cli, &plain, &pc, CLASSES, "the test set");
    assert!(plain
        .iter()
        .all(|v| v.predicted_class == u32::MAX && v.flags & CLASS_DISAGREES == 0));
    assert_eq!(plain.iter().filter(|v| !v.valid()).count(), 4);
    // With labels: serve's step (tests/c/capi_serve.rs checks serve itself against it).
    let labels = labels(&x, D);
    let (labelled, pc2) = score(s, &x, Some(&labels), true);
    let mut want = vec![Verdict::default(); labels.len()];
    let mut want_pc = vec![0f32; pc.len()];
    rust.score(&x, &mut want, Some(&mut want_pc)).unwrap();
    assert_eq!(bits(&want), bits(&plain), "the Rust scorer");
    want.iter_mut()
        .zip(&labels)
        .for_each(|(v, &l)| v.set_predicted(l));
    assert_eq!(bits(&labelled), bits(&want));
    assert_eq!(f32_bits(&pc2), f32_bits(&want_pc));
    assert!(labelled.iter().any(|v| v.flags & CLASS_DISAGREES != 0));
    // Frames, each against `gmmdet score` on that frame alone (the kernel's tiles follow the
    // call's rows, so a frame is compared with the same rows scored alone).
    for (start, n) in [(0, 1), (1, 33), (34, 100)] {
        let frame = &x[start * D..(start + n) * D];
        let cli = gmmdet_score(dir.path(), path, frame, D);
        let (got, pc) = score(s, frame, None, true);
        assert_equals_cli(&cli, &got, &pc, CLASSES, &format!("rows {start}.."));
    }
    let mut s = s;
    // SAFETY: the scorer opened above, closed once.
    ok(unsafe { gmmdet_scorer_close(&mut s) });
}

#[test]
fn scorer_equals_gmmdet_score_with_a_threshold() {
    let dir = tempfile::tempdir().unwrap();
    let (path, model) = model_with_threshold(dir.path());
    check_model(&path, &model);
}

#[test]
fn scorer_equals_gmmdet_score_without_a_threshold() {
    let path = sklearn_fixtures().join("sk_k3.safetensors");
    let model = Model::load(&path).unwrap();
    assert!(model.threshold().is_none(), "the fixture has no threshold");
    check_model(&path, &model);
}

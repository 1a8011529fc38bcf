//! The three bindings of the message contract agree: Rust (src/ipc/schema.rs), C
//! (ipc_schemas/c/gmmdet_ipc.h, compiled here with cc) and Python (python/gmmdet/schema.py).
//! Each prints one line per type (name, iceoryx2 type name, size, alignment, field offsets) and
//! one per constant; the lines must be identical.

use std::collections::BTreeSet;
use std::mem::{align_of, offset_of, size_of};
use std::path::PathBuf;
use std::process::Command;

use gmmdet::ipc::schema::*;
use iceoryx2::prelude::ZeroCopySend;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

macro_rules! layout {
    ($t:ty, $name:expr, $tn:expr, [$($f:ident),*]) => {{
        let fields: Vec<String> = vec![$(format!("{}@{}", stringify!($f), offset_of!($t, $f))),*];
        format!("{} {} {} {} {}", $name, $tn, size_of::<$t>(), align_of::<$t>(), fields.join(","))
    }};
}

fn rust_lines() -> BTreeSet<String> {
    // SAFETY: type_name only returns the static string the derive attribute set.
    let tn = |f: unsafe fn() -> &'static str| unsafe { f() };
    let mut l = BTreeSet::from([
        layout!(Word, "Word", tn(<Word as ZeroCopySend>::type_name), [bits]),
        layout!(
            LogitBatchHeader,
            "LogitBatchHeader",
            tn(<LogitBatchHeader as ZeroCopySend>::type_name),
            [
                schema_version,
                head,
                detector_id,
                frame_id,
                capture_ns,
                publish_ns,
                num_detections,
                logit_dim
            ]
        ),
        layout!(
            DetectionMeta,
            "DetectionMeta",
            "-",
            [x1, y1, x2, y2, score, label]
        ),
        layout!(
            Verdict,
            "Verdict",
            "-",
            [max_log_likelihood, best_class, predicted_class, flags]
        ),
        layout!(
            VerdictBatchHeader,
            "VerdictBatchHeader",
            tn(<VerdictBatchHeader as ZeroCopySend>::type_name),
            [
                schema_version,
                batch_flags,
                detector_id,
                frame_id,
                model_id,
                scorer_id,
                sequence,
                capture_ns,
                detector_publish_ns,
                receive_ns,
                publish_ns,
                num_detections,
                num_rejected,
                num_invalid,
                num_classes
            ]
        ),
    ]);
    for (name, v) in [
        ("SCHEMA_VERSION", SCHEMA_VERSION),
        ("HEAD_SOFTMAX", HEAD_SOFTMAX),
        ("HEAD_SIGMOID", HEAD_SIGMOID),
        ("ACCEPT", ACCEPT),
        ("INVALID_INPUT", INVALID_INPUT),
        ("DIM_MISMATCH", DIM_MISMATCH),
        ("CLASS_DISAGREES", CLASS_DISAGREES),
        ("BATCH_DIM_MISMATCH", BATCH_DIM_MISMATCH),
        ("BATCH_HEAD_MISMATCH", BATCH_HEAD_MISMATCH),
        ("BATCH_MALFORMED", BATCH_MALFORMED),
        ("BATCH_VERSION_MISMATCH", BATCH_VERSION_MISMATCH),
        ("BATCH_NO_THRESHOLD", BATCH_NO_THRESHOLD),
        ("MAX_DETECTIONS", MAX_DETECTIONS),
        ("META_WORDS", META_WORDS as u32),
        ("VERDICT_WORDS", VERDICT_WORDS as u32),
    ] {
        l.insert(format!("const {name} {v}"));
    }
    l
}

const C_PROGRAM: &str = r#"
#include <stdio.h>
#include <stdalign.h>
#include "gmmdet_ipc.h"
#define T(t, name, tn) printf("%s %s %zu %zu ", name, tn, sizeof(t), alignof(t))
#define F(t, f, last) printf("%s@%zu%s", #f, offsetof(t, f), last ? "\n" : ",")
#define C(name) printf("const %s %u\n", #name, (unsigned)GMMDET_##name)
int main(void) {
    T(gmmdet_word, "Word", GMMDET_WORD_TYPE_NAME); F(gmmdet_word, bits, 1);
    T(gmmdet_logit_batch_header, "LogitBatchHeader", GMMDET_LOGIT_BATCH_HEADER_TYPE_NAME);
    F(gmmdet_logit_batch_header, schema_version, 0); F(gmmdet_logit_batch_header, head, 0);
    F(gmmdet_logit_batch_header, detector_id, 0); F(gmmdet_logit_batch_header, frame_id, 0);
    F(gmmdet_logit_batch_header, capture_ns, 0); F(gmmdet_logit_batch_header, publish_ns, 0);
    F(gmmdet_logit_batch_header, num_detections, 0); F(gmmdet_logit_batch_header, logit_dim, 1);
    T(gmmdet_detection_meta, "DetectionMeta", "-");
    F(gmmdet_detection_meta, x1, 0); F(gmmdet_detection_meta, y1, 0); F(gmmdet_detection_meta, x2, 0);
    F(gmmdet_detection_meta, y2, 0); F(gmmdet_detection_meta, score, 0); F(gmmdet_detection_meta, label, 1);
    T(gmmdet_verdict, "Verdict", "-");
    F(gmmdet_verdict, max_log_likelihood, 0); F(gmmdet_verdict, best_class, 0);
    F(gmmdet_verdict, predicted_class, 0); F(gmmdet_verdict, flags, 1);
    T(gmmdet_verdict_batch_header, "VerdictBatchHeader", GMMDET_VERDICT_BATCH_HEADER_TYPE_NAME);
    F(gmmdet_verdict_batch_header, schema_version, 0); F(gmmdet_verdict_batch_header, batch_flags, 0);
    F(gmmdet_verdict_batch_header, detector_id, 0); F(gmmdet_verdict_batch_header, frame_id, 0);
    F(gmmdet_verdict_batch_header, model_id, 0); F(gmmdet_verdict_batch_header, scorer_id, 0);
    F(gmmdet_verdict_batch_header, sequence, 0); F(gmmdet_verdict_batch_header, capture_ns, 0);
    F(gmmdet_verdict_batch_header, detector_publish_ns, 0); F(gmmdet_verdict_batch_header, receive_ns, 0);
    F(gmmdet_verdict_batch_header, publish_ns, 0); F(gmmdet_verdict_batch_header, num_detections, 0);
    F(gmmdet_verdict_batch_header, num_rejected, 0); F(gmmdet_verdict_batch_header, num_invalid, 0);
    F(gmmdet_verdict_batch_header, num_classes, 1);
    C(SCHEMA_VERSION); C(HEAD_SOFTMAX); C(HEAD_SIGMOID); C(ACCEPT); C(INVALID_INPUT); C(DIM_MISMATCH);
    C(CLASS_DISAGREES); C(BATCH_DIM_MISMATCH); C(BATCH_HEAD_MISMATCH); C(BATCH_MALFORMED);
    C(BATCH_VERSION_MISMATCH); C(BATCH_NO_THRESHOLD); C(MAX_DETECTIONS); C(META_WORDS); C(VERDICT_WORDS);
    return 0;
}
"#;

const PY_PROGRAM: &str = r#"
import ctypes
from gmmdet import schema as s
for t in s.ALL_TYPES:
    tn = t.type_name() if hasattr(t, "type_name") else "-"
    fields = ",".join(f"{n}@{getattr(t, n).offset}" for n, _ in t._fields_)
    print(t.__name__, tn, ctypes.sizeof(t), ctypes.alignment(t), fields)
for name in ["SCHEMA_VERSION", "HEAD_SOFTMAX", "HEAD_SIGMOID", "ACCEPT", "INVALID_INPUT", "DIM_MISMATCH",
             "CLASS_DISAGREES", "BATCH_DIM_MISMATCH", "BATCH_HEAD_MISMATCH", "BATCH_MALFORMED",
             "BATCH_VERSION_MISMATCH", "BATCH_NO_THRESHOLD", "MAX_DETECTIONS", "META_WORDS", "VERDICT_WORDS"]:
    print("const", name, getattr(s, name))
assert s.VERDICT_DTYPE.itemsize == ctypes.sizeof(s.Verdict)
assert s.DETECTION_META_DTYPE.itemsize == ctypes.sizeof(s.DetectionMeta)
"#;

fn lines(out: std::process::Output, what: &str) -> BTreeSet<String> {
    assert!(
        out.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(str::to_owned)
        .collect()
}

#[test]
fn c_header_matches_rust() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("layout.c");
    std::fs::write(&src, C_PROGRAM).unwrap();
    let exe = dir.path().join("layout");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let st = Command::new(&cc)
        .args(["-std=c11", "-Wall", "-Werror", "-I"])
        .arg(root().join("ipc_schemas/c"))
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .status()
        .unwrap_or_else(|e| panic!("running {cc}: {e}"));
    assert!(st.success(), "the header must compile cleanly");
    assert_eq!(
        lines(Command::new(&exe).output().unwrap(), "the C program"),
        rust_lines()
    );
}

#[test]
fn python_ctypes_match_rust() {
    let python = std::env::var("GMMDET_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|_| root().join(".venv/bin/python"));
    assert!(
        python.exists(),
        "no Python at {} (scripts/setup makes .venv)",
        python.display()
    );
    let out = Command::new(&python)
        .arg("-c")
        .arg(PY_PROGRAM)
        .env("PYTHONPATH", root().join("python"))
        .output()
        .unwrap();
    assert_eq!(lines(out, "the Python program"), rust_lines());
}

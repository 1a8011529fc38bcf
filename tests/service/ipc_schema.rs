//! The three bindings of the message contract agree: Rust (crates/gmmdet-ipc/src/schema.rs), C
//! (bindings/c/include/gmmdet_ipc.h, compiled here with cc) and Python (python/gmmdet/schema.py).
//! Each prints one line per type (name, iceoryx2 type name, size, alignment, field offsets) and
//! one per constant; the lines must be identical. The same is done for the C ABI's header
//! (bindings/c/include/gmmdet.h) against its Rust mirrors in bindings/c/ (crate gmmdet-c), which must
//! also compile as strict C99 and C++17.

use std::collections::BTreeSet;
use std::mem::{align_of, offset_of, size_of};
use std::path::PathBuf;
use std::process::Command;

use gmmdet_ipc::schema::*;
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

/// The C ABI's structs and constants as the Rust mirrors in bindings/c/ have them.
fn abi_rust_lines() -> BTreeSet<String> {
    use gmmdet_c::*;
    let mut l = BTreeSet::from([
        layout!(
            gmmdet_qos,
            "qos",
            "-",
            [max_detectors, max_verdict_subscribers, buffer, max_nodes]
        ),
        layout!(
            gmmdet_loan,
            "loan",
            "-",
            [metas, logits, num_detections, logit_dim, token]
        ),
        layout!(
            gmmdet_verdict_view,
            "verdict_view",
            "-",
            [
                header,
                records,
                per_class,
                num_detections,
                num_classes,
                token
            ]
        ),
        layout!(
            gmmdet_loss_counters,
            "loss_counters",
            "-",
            [
                lost_frames,
                lost_batches,
                scorer_restarts,
                detector_restarts,
                rejected_batches
            ]
        ),
        layout!(
            gmmdet_model_info,
            "model_info",
            "-",
            [
                logit_dim,
                head,
                num_classes,
                has_threshold,
                threshold,
                reserved,
                model_id
            ]
        ),
    ]);
    for (code, name) in STATUSES {
        l.insert(format!("status {} {code}", name.to_str().unwrap()));
    }
    l.insert(format!("status_type {}", size_of::<gmmdet_status>()));
    l.insert(format!(
        "abi {} {} {}",
        ABI_MAJOR,
        ABI_MINOR,
        gmmdet_abi_version()
    ));
    l.insert(format!("max_detections {MAX_DETECTIONS}"));
    l.insert(format!("max_logit_dim {}", gmmdet_c::MAX_LOGIT_DIM));
    l
}

const ABI_C_PROGRAM: &str = r#"
#include <stdio.h>
#include <stdalign.h>
#include "gmmdet.h"
#define T(t, name) printf("%s - %zu %zu ", name, sizeof(t), alignof(t))
#define F(t, f, last) printf("%s@%zu%s", #f, offsetof(t, f), last ? "\n" : ",")
#define S(name) printf("status %s %d\n", #name, (int)name)
int main(void) {
    T(gmmdet_qos, "qos"); F(gmmdet_qos, max_detectors, 0); F(gmmdet_qos, max_verdict_subscribers, 0);
    F(gmmdet_qos, buffer, 0); F(gmmdet_qos, max_nodes, 1);
    T(gmmdet_loan, "loan"); F(gmmdet_loan, metas, 0); F(gmmdet_loan, logits, 0);
    F(gmmdet_loan, num_detections, 0); F(gmmdet_loan, logit_dim, 0); F(gmmdet_loan, token, 1);
    T(gmmdet_verdict_view, "verdict_view"); F(gmmdet_verdict_view, header, 0);
    F(gmmdet_verdict_view, records, 0); F(gmmdet_verdict_view, per_class, 0);
    F(gmmdet_verdict_view, num_detections, 0); F(gmmdet_verdict_view, num_classes, 0);
    F(gmmdet_verdict_view, token, 1);
    T(gmmdet_loss_counters, "loss_counters"); F(gmmdet_loss_counters, lost_frames, 0);
    F(gmmdet_loss_counters, lost_batches, 0); F(gmmdet_loss_counters, scorer_restarts, 0);
    F(gmmdet_loss_counters, detector_restarts, 0); F(gmmdet_loss_counters, rejected_batches, 1);
    T(gmmdet_model_info, "model_info"); F(gmmdet_model_info, logit_dim, 0); F(gmmdet_model_info, head, 0);
    F(gmmdet_model_info, num_classes, 0); F(gmmdet_model_info, has_threshold, 0);
    F(gmmdet_model_info, threshold, 0); F(gmmdet_model_info, reserved, 0); F(gmmdet_model_info, model_id, 1);
    S(GMMDET_OK); S(GMMDET_TIMEOUT); S(GMMDET_INTERRUPTED); S(GMMDET_ERR_NULL); S(GMMDET_ERR_ARGUMENT);
    S(GMMDET_ERR_SIZE); S(GMMDET_ERR_HANDLE); S(GMMDET_ERR_THREAD); S(GMMDET_ERR_LIMIT);
    S(GMMDET_ERR_TRANSPORT); S(GMMDET_ERR_MODEL); S(GMMDET_ERR_PANIC); S(GMMDET_ERR_VERSION);
    printf("status_type %zu\n", sizeof(gmmdet_status));
    printf("abi %u %u %u\n", GMMDET_ABI_VERSION_MAJOR, GMMDET_ABI_VERSION_MINOR, GMMDET_ABI_VERSION);
    printf("max_detections %u\n", GMMDET_MAX_DETECTIONS);
    printf("max_logit_dim %u\n", GMMDET_MAX_LOGIT_DIM);
    return 0;
}
"#;

/// Includes the header and uses its compatibility macro, to be compiled strictly.
const ABI_STRICT_PROGRAM: &str = r#"
#include "gmmdet.h"
int main(void) {
    return GMMDET_ABI_COMPATIBLE(GMMDET_ABI_VERSION) && !GMMDET_ABI_COMPATIBLE(2u << 16) ? 0 : 1;
}
"#;

/// Compiles `program` with `compiler` and `flags` against bindings/c/include; returns the
/// executable.
fn compile(
    dir: &std::path::Path,
    stem: &str,
    program: &str,
    compiler: &str,
    flags: &[&str],
) -> PathBuf {
    let src = dir.join(stem);
    std::fs::write(&src, program).unwrap();
    let exe = dir.join(format!("{stem}.out"));
    let st = Command::new(compiler)
        .args(flags)
        .arg("-I")
        .arg(root().join("bindings/c/include"))
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .status()
        .unwrap_or_else(|e| panic!("running {compiler}: {e}"));
    assert!(
        st.success(),
        "{stem} must compile cleanly with {compiler} {flags:?}"
    );
    exe
}

#[test]
fn c_abi_header_matches_the_rust_mirrors() {
    let dir = tempfile::tempdir().unwrap();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let exe = compile(
        dir.path(),
        "abi.c",
        ABI_C_PROGRAM,
        &cc,
        &["-std=c11", "-Wall", "-Werror"],
    );
    assert_eq!(
        lines(Command::new(&exe).output().unwrap(), "the ABI program"),
        abi_rust_lines()
    );
}

#[test]
fn c_abi_header_compiles_as_strict_c99_and_cpp17() {
    let dir = tempfile::tempdir().unwrap();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "c++".into());
    let strict = ["-Wall", "-Wextra", "-Werror", "-pedantic"];
    for (compiler, std, stem) in [
        (&cc, "-std=c99", "strict.c"),
        (&cxx, "-std=c++17", "strict.cpp"),
    ] {
        let mut flags = vec![std];
        flags.extend(strict);
        let exe = compile(dir.path(), stem, ABI_STRICT_PROGRAM, compiler, &flags);
        assert!(
            Command::new(&exe).status().unwrap().success(),
            "{stem}: GMMDET_ABI_COMPATIBLE"
        );
    }
}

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
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let exe = compile(
        dir.path(),
        "layout.c",
        C_PROGRAM,
        &cc,
        &["-std=c11", "-Wall", "-Werror"],
    );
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

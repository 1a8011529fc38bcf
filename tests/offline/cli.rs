//! The `gmmdet` binary as a user meets it: fit, score, inspect, and every bad-input error.

use crate::common;

use std::path::{Path, PathBuf};

use common::{gmmdet, sklearn_fixtures, Run};
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_toolkit::data::Detections;
use serde_json::Value;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn fixture(name: &str) -> PathBuf {
    sklearn_fixtures().join(name)
}

/// Asserts a failed run whose stderr is exactly one `error:` line containing every `needle`.
fn assert_error(r: &Run, needles: &[&str]) {
    assert_eq!(r.code, 1, "stderr: {}", r.stderr);
    let lines: Vec<&str> = r.stderr.lines().collect();
    assert_eq!(lines.len(), 1, "one line: {:?}", r.stderr);
    assert!(lines[0].starts_with("error: "), "{}", lines[0]);
    for n in needles {
        assert!(lines[0].contains(n), "{:?} not in {}", n, lines[0]);
    }
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn fit_select_score_inspect() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    let r = gmmdet(&[
        "fit",
        "--train",
        s(&fixture("train.json")),
        "--val",
        s(&fixture("val.json")),
        "--out",
        s(&model),
        "--components",
        "3..5",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stdout.contains("val AUROC") && r.stdout.contains("<- chosen"),
        "{}",
        r.stdout
    );
    assert_eq!(
        r.stdout.lines().filter(|l| l.contains("0.")).count(),
        3,
        "one table row per k: {}",
        r.stdout
    );

    let r = gmmdet(&["inspect", s(&model)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    for want in [
        "head       Softmax, logit dimension D = 7, 6 known classes",
        "k = 3",
        "TooFew",
        "AllCorrect",
        "no GMM",
    ] {
        assert!(r.stdout.contains(want), "{want:?} not in\n{}", r.stdout);
    }
    let meta: Value =
        serde_json::from_str(&gmmdet(&["inspect", "--json", s(&model)]).stdout).unwrap();
    assert_eq!(meta["selection"].as_array().unwrap().len(), 3);
    assert_eq!(meta["classes"][5]["has_gmm"], false);

    let out = dir.path().join("scores.json");
    let r = gmmdet(&[
        "score",
        "--model",
        s(&model),
        "--input",
        s(&fixture("test.json")),
        "--out",
        s(&out),
        "--per-class",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert!(got.get("accept").is_none(), "no threshold, no accept key");
    // Equal to the library's Scorer on the same logits.
    let m = Model::load(&model).unwrap();
    let test = Detections::load(&fixture("test.json")).unwrap();
    let x: Vec<f32> = test.logits.iter().map(|&v| v as f32).collect();
    let mut v = vec![Verdict::default(); test.len()];
    Scorer::new(&m).unwrap().score(&x, &mut v, None).unwrap();
    let lls = got["max_log_likelihood"].as_array().unwrap();
    assert_eq!(lls.len(), test.len());
    for (i, want) in v.iter().enumerate() {
        assert_eq!(lls[i].as_f64().unwrap(), want.max_log_likelihood as f64);
        assert_eq!(
            got["best_class"][i].as_u64().unwrap(),
            want.best_class as u64
        );
        assert_eq!(got["per_class"][i].as_array().unwrap().len(), 6);
        assert!(got["per_class"][i][5].is_null(), "class 5 has no GMM");
    }
}

#[test]
fn fitting_is_deterministic_and_seeded() {
    let dir = tempfile::tempdir().unwrap();
    let fit = |name: &str, seed: &str| {
        let p = dir.path().join(name);
        let r = gmmdet(&[
            "fit",
            "--train",
            s(&fixture("train.npz")),
            "--out",
            s(&p),
            "--components",
            "5",
            "--seed",
            seed,
        ]);
        assert_eq!(r.code, 0, "{}", r.stderr);
        std::fs::read(p).unwrap()
    };
    assert_eq!(fit("a", "0"), fit("b", "0"));
    assert_ne!(fit("a", "0"), fit("c", "1"));
}

#[test]
fn nan_rows_are_invalid_and_the_rest_scored() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o.json");
    let r = gmmdet(&[
        "score",
        "--model",
        s(&fixture("sk_k5.safetensors")),
        "--input",
        s(&fixture("score_nan.json")),
        "--out",
        s(&out),
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let valid: Vec<bool> = got["valid"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_bool().unwrap())
        .collect();
    assert_eq!(valid, [true, false, true, true, false, true]);
    assert!(got["max_log_likelihood"][1].is_null() && got["best_class"][4].is_null());
    assert!(got["max_log_likelihood"][0].as_f64().unwrap() < 0.0);
}

#[test]
fn bad_training_inputs_name_file_key_and_row() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = d.join("m");
    let fit = |train: &Path| {
        gmmdet(&[
            "fit",
            "--train",
            s(train),
            "--out",
            s(&out),
            "--components",
            "1",
            "--head",
            "sigmoid",
        ])
    };
    let cases = [
        (
            "ragged.json",
            r#"{"logits": [[1, 2], [1]], "labels": [0, 0], "scores": [1, 1], "ious": [1, 1]}"#,
            vec!["ragged.json", "\"logits\"", "row 1", "ragged"],
        ),
        (
            "empty_row.json",
            r#"{"logits": [[]], "labels": [0], "scores": [1], "ious": [1]}"#,
            vec!["\"logits\"", "row 0", "empty logit row"],
        ),
        (
            "empty.json",
            r#"{"logits": [], "labels": [], "scores": [], "ious": []}"#,
            vec!["empty.json", "no rows"],
        ),
        (
            "len.json",
            r#"{"logits": [[1, 2]], "labels": [0, 1], "scores": [1], "ious": [1]}"#,
            vec!["\"labels\" has 2 rows but \"logits\" has 1"],
        ),
        (
            "nan.json",
            r#"{"logits": [[1, 2], [NaN, 1]], "labels": [0, 0], "scores": [1, 1], "ious": [1, 1]}"#,
            vec!["\"logits\", row 1", "NaN"],
        ),
        (
            "inf_score.json",
            r#"{"logits": [[1, 2]], "labels": [0], "scores": [Infinity], "ious": [1]}"#,
            vec!["\"scores\", row 0"],
        ),
        (
            "label.json",
            r#"{"logits": [[1, 2], [2, 1]], "labels": [0, 2], "scores": [1, 1], "ious": [1, 1]}"#,
            vec!["\"labels\", row 1", "label 2 is out of range for 2"],
        ),
        (
            "frac.json",
            r#"{"logits": [[1, 2]], "labels": [0.5], "scores": [1], "ious": [1]}"#,
            vec!["\"labels\", row 0", "0.5 is not a non-negative integer"],
        ),
        (
            "nolabels.json",
            r#"{"logits": [[1, 2]], "scores": [1], "ious": [1]}"#,
            vec!["missing key \"labels\""],
        ),
        (
            "nologits.json",
            r#"{"labels": [0]}"#,
            vec!["missing key \"logits\""],
        ),
        (
            "notjson.json",
            "{ this is not json",
            vec!["notjson.json", "not an associated-detections JSON object"],
        ),
        ("x.csv", "1,2", vec!["x.csv", "expected .json or .npz"]),
    ];
    for (name, text, needles) in cases {
        let r = fit(&write(d, name, text));
        assert_error(&r, &needles);
    }
    assert_error(
        &fit(&d.join("absent.json")),
        &["absent.json", "No such file"],
    );
    assert_error(&fit(&write(d, "bad.npz", "not a zip")), &["bad.npz"]);
}

#[test]
fn bad_validation_and_settings_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = d.join("m");
    let train = fixture("train.json");
    let r = gmmdet(&[
        "fit",
        "--train",
        s(&train),
        "--out",
        s(&out),
        "--components",
        "3..4",
    ]);
    assert_error(&r, &["needs --val"]);
    let fit_with_val = |val: &std::path::Path| {
        gmmdet(&[
            "fit",
            "--train",
            s(&train),
            "--val",
            s(val),
            "--out",
            s(&out),
            "--components",
            "3..4",
        ])
    };
    let cases = [
        (
            "v.json",
            r#"{"logits": [[1, 2, 3, 4, 5, 6, 7]], "type": [4]}"#,
            vec!["v.json", "\"type\", row 0", "unknown detection type 4"],
        ),
        (
            "v2.json",
            r#"{"logits": [[1, 2, 3]], "type": [0]}"#,
            vec!["v2.json", "logit dimension 3", "has 7"],
        ),
        (
            "v3.json",
            r#"{"logits": [[1, 2, 3, 4, 5, 6, 7]], "type": [0]}"#,
            vec![
                "v3.json",
                "type 0 against type 1",
                "at least one positive and one negative",
            ],
        ),
    ];
    for (name, text, needles) in cases {
        assert_error(&fit_with_val(&write(d, name, text)), &needles);
    }
    let r = gmmdet(&[
        "fit",
        "--train",
        s(&train),
        "--out",
        s(&out),
        "--components",
        "9..3",
    ]);
    assert_eq!(r.code, 2, "clap rejects the flag: {}", r.stderr);
    assert!(r.stderr.contains("empty range"));
}

#[test]
fn ill_conditioned_class_names_class_and_k_and_suggests_reg_covar() {
    let dir = tempfile::tempdir().unwrap();
    // Class 1's detections all lie on a line in 2-D: singular without regularisation.
    let rows: Vec<String> = (0..30)
        .map(|i| {
            if i < 15 {
                format!("[{}, {}]", i % 5, (i * 7) % 3)
            } else {
                format!("[{i}, {}]", 2 * i)
            }
        })
        .collect();
    let labels: Vec<&str> = (0..30).map(|i| if i < 15 { "0" } else { "1" }).collect();
    let text = format!(
        r#"{{"logits": [{}], "labels": [{}], "scores": [{}], "ious": [{}]}}"#,
        rows.join(","),
        labels.join(","),
        vec!["0.9"; 30].join(","),
        vec!["0.9"; 30].join(",")
    );
    let train = write(dir.path(), "t.json", &text);
    let out = dir.path().join("m");
    let r = gmmdet(&[
        "fit",
        "--train",
        s(&train),
        "--out",
        s(&out),
        "--components",
        "2",
        "--head",
        "sigmoid",
        "--reg-covar",
        "0",
    ]);
    assert_error(&r, &["class 1, k = 2", "--reg-covar"]);
    assert_eq!(
        r.stderr.matches("not positive definite").count(),
        1,
        "the cause said once: {}",
        r.stderr
    );
    assert!(!out.exists(), "no model written on failure");
    let r = gmmdet(&[
        "fit",
        "--train",
        s(&train),
        "--out",
        s(&out),
        "--components",
        "2",
        "--head",
        "sigmoid",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
}

#[test]
fn corrupt_models_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let good = std::fs::read(fixture("sk_k5.safetensors")).unwrap();
    let truncated = write(dir.path(), "t.safetensors", "");
    std::fs::write(&truncated, &good[..good.len() / 2]).unwrap();
    let out = dir.path().join("o.json");
    let r = gmmdet(&[
        "score",
        "--model",
        s(&truncated),
        "--input",
        s(&fixture("test.json")),
        "--out",
        s(&out),
    ]);
    assert_error(&r, &["t.safetensors", "truncated or corrupt"]);
    let r = gmmdet(&["inspect", s(&fixture("train.json"))]);
    assert_error(&r, &["train.json", "not a gmmdet model file"]);
    let r = gmmdet(&[
        "score",
        "--model",
        s(&fixture("sk_k5.safetensors")),
        "--input",
        s(&fixture("score_nan.json")),
        "--out",
        "/nonexistent/dir/o.json",
    ]);
    assert_error(
        &r,
        &[
            "--out",
            "/nonexistent/dir/o.json",
            "its directory",
            "No such file",
        ],
    );
}

/// Where member `name`'s bytes start in a zip archive (after its local header).
fn member_data_offset(zip: &[u8], name: &str) -> usize {
    let at = zip
        .windows(name.len())
        .position(|w| w == name.as_bytes())
        .unwrap_or_else(|| panic!("{name} not in the archive"));
    let header = at - 30;
    assert_eq!(
        &zip[header..header + 4],
        b"PK\x03\x04",
        "a local file header"
    );
    let extra = u16::from_le_bytes([zip[header + 28], zip[header + 29]]) as usize;
    at + name.len() + extra
}

#[test]
fn corrupt_npz_members_are_refused_by_crc() {
    let dir = tempfile::tempdir().unwrap();
    // numpy's np.savez (stored, so the zeroed bytes decode as plausible wrong values).
    let mut npz = std::fs::read(fixture("train.npz")).unwrap();
    let start = member_data_offset(&npz, "logits.npy") + 400;
    npz[start..start + 100].fill(0);
    let bad = dir.path().join("zeroed.npz");
    std::fs::write(&bad, &npz).unwrap();
    let r = gmmdet(&[
        "fit",
        "--train",
        s(&bad),
        "--out",
        s(&dir.path().join("m")),
        "--components",
        "1",
    ]);
    assert_error(&r, &["zeroed.npz", "key \"logits\"", "CRC-32 mismatch"]);
}

/// An npz of one member whose npy header text is `header` (padded as numpy pads it), followed
/// by `data`, written with the zip crate.
fn npz_with_header(path: &Path, key: &str, header: &str, data: &[u8]) {
    use std::io::Write;
    let mut text = header.to_string();
    while !(10 + text.len() + 1).is_multiple_of(64) {
        text.push(' ');
    }
    text.push('\n');
    let mut npy = b"\x93NUMPY\x01\x00".to_vec();
    npy.extend_from_slice(&(text.len() as u16).to_le_bytes());
    npy.extend_from_slice(text.as_bytes());
    npy.extend_from_slice(data);
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opts =
        zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file(format!("{key}.npy"), opts).unwrap();
    zip.write_all(&npy).unwrap();
    zip.finish().unwrap();
}

#[test]
fn npz_headers_that_disagree_with_their_data_are_refused_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let max = u64::MAX;
    let cases = [
        (
            "huge.npz",
            format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({max}, {max}), }}"),
            vec!["huge.npz", "key \"logits\"", "overflows 64 bits"],
        ),
        (
            "short.npz",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (1000, 7), }".to_string(),
            vec!["short.npz", "(56000 bytes), but the member holds 56 bytes"],
        ),
        (
            "dtype.npz",
            "{'descr': '<c16', 'fortran_order': False, 'shape': (1, 7), }".to_string(),
            vec!["dtype.npz", "unsupported dtype <c16"],
        ),
        (
            "rank.npz",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (7,), }".to_string(),
            vec!["rank.npz", "expected a 2-D array, got shape [7]"],
        ),
    ];
    for (name, header, needles) in cases {
        let p = dir.path().join(name);
        npz_with_header(&p, "logits", &header, &[0u8; 56]);
        let out = dir.path().join("o.json");
        let r = gmmdet(&[
            "score",
            "--model",
            s(&fixture("sk_k5.safetensors")),
            "--input",
            s(&p),
            "--out",
            s(&out),
        ]);
        assert_error(&r, &needles);
    }
}

/// A 1e39 logit: finite as f64, infinite as the f32 the scorer computes in.
fn with_f32_overflow(dir: &Path, name: &str, from: &str) -> PathBuf {
    let mut v: Value =
        serde_json::from_str(&std::fs::read_to_string(fixture(from)).unwrap()).unwrap();
    v["logits"][3][2] = serde_json::json!(1e39);
    write(dir, name, &v.to_string())
}

#[test]
fn logits_beyond_f32_are_refused_by_fit_and_calibrate_and_invalid_in_score() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let needles = ["\"logits\", row 3", "1e39 is infinite as f32"];
    let train = with_f32_overflow(d, "train.json", "train.json");
    let r = gmmdet(&[
        "fit",
        "--train",
        s(&train),
        "--out",
        s(&d.join("m")),
        "--components",
        "1",
    ]);
    assert_error(&r, &[&["train.json"][..], &needles].concat());
    let val = with_f32_overflow(d, "val.json", "val.json");
    let r = gmmdet(&[
        "calibrate",
        "--model",
        s(&fixture("sk_k5.safetensors")),
        "--val",
        s(&val),
        "--target-osr",
        "0.2",
        "--out",
        s(&d.join("c")),
    ]);
    assert_error(&r, &[&["val.json"][..], &needles].concat());
    let test = with_f32_overflow(d, "test.json", "test.json");
    let out = d.join("o.json");
    let r = gmmdet(&[
        "score",
        "--model",
        s(&fixture("sk_k5.safetensors")),
        "--input",
        s(&test),
        "--out",
        s(&out),
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(got["valid"][3], false, "row 3 has an f32-infinite logit");
    assert_eq!(got["valid"][2], true);
}

/// `bytes` re-serialised without the content hash, as files were written before it existed.
fn strip_hash(bytes: &[u8]) -> Vec<u8> {
    use safetensors::SafeTensors;
    let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
    let mut metadata = header.metadata().clone().unwrap();
    assert!(metadata.remove(gmmdet_core::model::HASH_KEY).is_some());
    safetensors::serialize(
        SafeTensors::deserialize(bytes).unwrap().tensors(),
        Some(metadata),
    )
    .unwrap()
}

#[test]
fn models_without_a_hash_load_with_a_warning_and_rehash_adds_one() {
    let dir = tempfile::tempdir().unwrap();
    let old = dir.path().join("old.safetensors");
    let good = std::fs::read(fixture("sk_k5.safetensors")).unwrap();
    std::fs::write(&old, strip_hash(&good)).unwrap();
    let r = gmmdet(&["inspect", s(&old)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr
            .contains("old.safetensors: model has no content hash")
            && r.stderr.contains("`gmmdet rehash` adds one"),
        "{}",
        r.stderr
    );
    let new = dir.path().join("new.safetensors");
    let r = gmmdet(&["rehash", s(&old), "--out", s(&new)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stdout.contains("content hash sha256") && r.stdout.contains("added"),
        "{}",
        r.stdout
    );
    let r = gmmdet(&["inspect", s(&new)]);
    assert_eq!((r.code, r.stderr.as_str()), (0, ""), "hashed: no warning");
    assert_eq!(
        Model::load(&new).unwrap().gmms(),
        Model::load(&old).unwrap().gmms()
    );
    // The fixture itself was written by Python with a hash that Rust verifies.
    let r = gmmdet(&["inspect", s(&fixture("sk_k5.safetensors"))]);
    assert_eq!((r.code, r.stderr.as_str()), (0, ""));
}

#[test]
fn models_with_a_changed_byte_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let good = std::fs::read(fixture("sk_k5.safetensors")).unwrap();
    let data_start = 8 + u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let bad = dir.path().join("flipped.safetensors");
    // A dense sample of the tensor data (the unit test flips every byte of a small model).
    for i in (data_start..good.len()).step_by((good.len() - data_start) / 40) {
        let mut b = good.clone();
        b[i] ^= 0x10;
        std::fs::write(&bad, &b).unwrap();
        let r = gmmdet(&["inspect", s(&bad)]);
        assert_error(
            &r,
            &[
                "flipped.safetensors",
                "corrupt model",
                "content hashes to sha256",
            ],
        );
    }
}

/// `GMMDET_ISA` names the kernel every scoring command uses; a name it does not know, or an
/// instruction set this CPU lacks, stops the command with that error: `fit` must not quietly
/// select k on the f64 reference instead of the kernel it will deploy.
#[test]
fn a_bad_gmmdet_isa_is_an_error_in_fit_and_score() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    let run = |isa: &str, args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_gmmdet"))
            .env("GMMDET_ISA", isa)
            .args(args)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (train, val) = (fixture("train.json"), fixture("val.json"));
    let fit = [
        "fit",
        "--train",
        s(&train),
        "--val",
        s(&val),
        "--out",
        s(&model),
        "--components",
        "3..4",
    ];
    let (code, stderr) = run("sse9", &fit);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("GMMDET_ISA=\"sse9\""), "{stderr}");
    assert!(!model.exists(), "no model written");

    let (code, stderr) = run("portable", &fit);
    assert_eq!(code, Some(0), "{stderr}");
    let scores = dir.path().join("s.json");
    let score = [
        "score",
        "--model",
        s(&model),
        "--input",
        s(&val),
        "--out",
        s(&scores),
    ];
    let (code, stderr) = run("sse9", &score);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("GMMDET_ISA=\"sse9\""), "{stderr}");
    assert!(!scores.exists(), "no scores written");
    // A kernel this CPU lacks (AVX-512 on an AVX2 machine) is refused by the variable's name.
    use gmmdet_core::kernel::Isa;
    if let Some(isa) = [Isa::Avx512, Isa::Avx2]
        .into_iter()
        .find(|i| !i.supported())
    {
        let (code, stderr) = run(isa.name(), &score);
        assert_eq!(code, Some(1), "{stderr}");
        let named = format!(
            "GMMDET_ISA={} asks for a kernel this CPU does not support",
            isa.name()
        );
        assert!(stderr.contains(&named), "{stderr}");
        assert!(!scores.exists(), "no scores written");
    }
}

/// Logits finite even as f32 but so large (1e30) that the f32 scorer's log-likelihood is not
/// finite: calibrate names the file and the row, as every input error does.
#[test]
fn calibrate_names_the_row_whose_log_likelihood_overflows() {
    let dir = tempfile::tempdir().unwrap();
    let mut v: Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("val.json")).unwrap()).unwrap();
    let row = v["type"]
        .as_array()
        .unwrap()
        .iter()
        .position(|t| t == 0)
        .expect("a correct detection");
    let d = v["logits"][row].as_array().unwrap().len();
    v["logits"][row] = serde_json::json!(vec![1e30; d]);
    let val = write(dir.path(), "val.json", &v.to_string());
    for target in [["--target-tpr", "0.95"], ["--target-osr", "0.2"]] {
        let r = gmmdet(&[
            "calibrate",
            "--model",
            s(&fixture("sk_k5.safetensors")),
            "--val",
            s(&val),
            target[0],
            target[1],
            "--out",
            s(&dir.path().join("c")),
        ]);
        assert_error(
            &r,
            &["val.json", &format!("row {row} (type 0)"), "log-likelihood"],
        );
    }
}

/// An output on a full file system: the error says "No space left on device" once.
#[test]
fn a_full_disk_is_said_once() {
    if !rustix::process::geteuid().is_root() {
        eprintln!("SKIPPED: mounting a tmpfs needs root (CI runs as root)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("full");
    std::fs::create_dir(&mnt).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=16k", "tmpfs"])
        .arg(&mnt)
        .status()
        .unwrap();
    assert!(mounted.success());
    let r = gmmdet(&[
        "score",
        "--model",
        s(&fixture("sk_k5.safetensors")),
        "--input",
        s(&fixture("test.json")),
        "--per-class",
        "--out",
        s(&mnt.join("scores.json")),
    ]);
    let _ = std::process::Command::new("umount").arg(&mnt).status();
    assert_error(&r, &["scores.json", "No space left on device"]);
    assert_eq!(
        r.stderr.matches("No space left on device").count(),
        1,
        "{}",
        r.stderr
    );
}

/// A model path that is not UTF-8 cannot travel in status replies and the lock file (JSON):
/// serve refuses it at start, naming it, instead of every later status failing.
#[test]
fn serve_refuses_a_model_path_that_is_not_utf8() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let odd = dir
        .path()
        .join(std::ffi::OsStr::from_bytes(b"m\xff.safetensors"));
    std::fs::copy(fixture("sk_k5.safetensors"), &odd).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .arg("serve")
        .arg("--model")
        .arg(&odd)
        .args(["--service", &common::unique_service("utf8")])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("not a UTF-8 path"), "{err}");
}

//! The C ABI from a real C program (`bindings/c/tests/contract.c`), built with gcc against
//! the installed package the way a user builds (`pkg-config --cflags --libs gmmdet` from
//! `GMMDET_C_PREFIX`, made by `scripts/install-c --prefix DIR`):
//!
//! - its bad-argument contract against a real `gmmdet serve`, plain and under valgrind memcheck
//!   (no error, no definite or indirect leak);
//! - its in-process scores (`gmmdet_scorer_score`) bit for bit against `gmmdet score` and the
//!   Rust scorer on the same logits, NaN and infinite rows included, for the scikit-learn
//!   fixture model and a sigmoid-head model made from it.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{gmmdet_ok, sklearn_fixtures, unique_service, ServeProcess};
use gmmdet_core::model::{ClassInfo, Head};
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_toolkit::data::Detections;

const ACCEPT: u32 = 1;
const INVALID_INPUT: u32 = 2;
const CLASS_DISAGREES: u32 = 8;

/// The installed C package: `GMMDET_C_PREFIX`, which must be set.
fn prefix() -> PathBuf {
    let Some(p) = std::env::var_os("GMMDET_C_PREFIX") else {
        panic!(
            "GMMDET_C_PREFIX is not set: these tests build C programs against the installed C \
             library. Run `scripts/install-c --prefix DIR` and export GMMDET_C_PREFIX=DIR."
        )
    };
    let p = PathBuf::from(p);
    assert!(
        p.is_dir(),
        "GMMDET_C_PREFIX={} is not a directory: run scripts/install-c --prefix {0}",
        p.display()
    );
    p
}

/// `pkg-config ARGS gmmdet` with the prefix's pkg-config directories first.
fn pkg_config(args: &[&str]) -> String {
    let p = prefix();
    let mut path = vec![
        p.join("lib/pkgconfig"),
        p.join("lib64/pkgconfig"),
        p.join("share/pkgconfig"),
    ];
    if let Some(old) = std::env::var_os("PKG_CONFIG_PATH") {
        path.extend(std::env::split_paths(&old));
    }
    let out = Command::new("pkg-config")
        .args(args)
        .arg("gmmdet")
        .env("PKG_CONFIG_PATH", std::env::join_paths(path).unwrap())
        .output()
        .expect("running pkg-config");
    assert!(
        out.status.success(),
        "pkg-config {args:?} gmmdet under {}: {}",
        p.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap().trim().to_string()
}

/// The library's directory, for the loader (the installed .so, not a build tree's).
fn libdir() -> String {
    pkg_config(&["--variable=libdir"])
}

fn contract_source() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("bindings/c/tests/contract.c")
}

/// Builds contract.c into `dir` with gcc, C99, every warning an error.
fn build_contract(dir: &Path) -> PathBuf {
    let exe = dir.join("contract");
    let flags = pkg_config(&["--cflags", "--libs"]);
    let out = Command::new("gcc")
        .args([
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "-g",
            "-O1",
        ])
        .arg(contract_source())
        .arg("-o")
        .arg(&exe)
        .args(flags.split_whitespace())
        .arg("-pthread")
        .output()
        .expect("running gcc");
    assert!(
        out.status.success(),
        "gcc contract.c {flags}:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    exe
}

/// Runs `exe ARGS`, under `wrapper` if given, with the installed library on the loader's path.
fn run(wrapper: &[&str], exe: &Path, args: &[&str]) -> Output {
    let (cmd, rest) = match wrapper.split_first() {
        Some((w, rest)) => (PathBuf::from(w), rest.iter().map(Into::into).collect()),
        None => (exe.to_path_buf(), Vec::<std::ffi::OsString>::new()),
    };
    let mut c = Command::new(cmd);
    c.args(rest);
    if !wrapper.is_empty() {
        // The wrapper is valgrind, which runs one thread at a time: contract.c then skips only
        // its check that two threads' calls overlapped.
        c.arg(exe).env("CONTRACT_THREADS_SERIALISED", "1");
    }
    c.args(args)
        .env("LD_LIBRARY_PATH", libdir())
        .env("IOX2_LOG_LEVEL", "Error")
        .output()
        .expect("running the C program")
}

fn text(out: &Output) -> String {
    format!(
        "exit {:?}\n--- stdout\n{}\n--- stderr\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// valgrind memcheck: every error and every definite or indirect leak fails (exit 97).
fn memcheck() -> Vec<String> {
    vec![
        "valgrind".to_string(),
        "--quiet".into(),
        "--leak-check=full".into(),
        "--show-leak-kinds=definite,indirect".into(),
        "--errors-for-leak-kinds=definite,indirect".into(),
        "--error-exitcode=97".into(),
        "--track-origins=yes".into(),
    ]
}

/// The scikit-learn k=5 model with a threshold, as tests/service/serve.rs makes it (D = 7, softmax).
fn model_with_threshold(dir: &Path) -> (PathBuf, Model) {
    let mut m = Model::load(&sklearn_fixtures().join("sk_k5.safetensors")).unwrap();
    m.set_threshold(Some(-14.0)).unwrap();
    let p = dir.join("softmax.safetensors");
    m.save(&p).unwrap();
    (p, m)
}

/// The fixture's GMMs behind a sigmoid head: D = 7 logits are 7 classes, the seventh without a
/// GMM (its per-class value is -inf), and no threshold (every valid row accepted).
fn sigmoid_model(dir: &Path) -> (PathBuf, Model) {
    let base = Model::load(&sklearn_fixtures().join("sk_k5.safetensors")).unwrap();
    let mut meta = base.meta().clone();
    meta.head = Head::Sigmoid;
    meta.num_classes += 1;
    meta.threshold = None;
    meta.classes.push(ClassInfo {
        name: None,
        has_gmm: false,
        n_correct: None,
        n_fit: None,
        fit_set: None,
    });
    let mut gmms = base.gmms().to_vec();
    gmms.push(None);
    let m = Model::new(meta, gmms).unwrap();
    let p = dir.join("sigmoid.safetensors");
    m.save(&p).unwrap();
    (p, m)
}

#[test]
fn the_contract_holds_from_c() {
    let dir = tempfile::tempdir().unwrap();
    let exe = build_contract(dir.path());
    let (model, _) = model_with_threshold(dir.path());
    let service = unique_service("c-contract");
    let serve = ServeProcess::start(&model, &service, &[]);
    let out = run(
        &[],
        &exe,
        &[
            "checks",
            model.to_str().unwrap(),
            &service,
            env!("CARGO_PKG_VERSION"),
        ],
    );
    serve.stop();
    assert!(out.status.success(), "contract checks: {}", text(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains(", 0 failed"));
}

#[test]
fn the_contract_holds_under_valgrind_with_no_error_and_no_leak() {
    let dir = tempfile::tempdir().unwrap();
    let exe = build_contract(dir.path());
    let (model, _) = model_with_threshold(dir.path());
    let service = unique_service("c-valgrind");
    let serve = ServeProcess::start(&model, &service, &[]);
    let vg = memcheck();
    let vg: Vec<&str> = vg.iter().map(String::as_str).collect();
    let out = run(
        &vg,
        &exe,
        &[
            "checks",
            model.to_str().unwrap(),
            &service,
            env!("CARGO_PKG_VERSION"),
        ],
    );
    serve.stop();
    assert!(
        out.status.success(),
        "contract under valgrind: {}",
        text(&out)
    );
    // And the score mode, which frees what it allocated and closes its scorer.
    let rows = synthetic_rows(7, 40);
    let logits = dir.path().join("x.f32");
    write_f32s(&logits, &rows.concat());
    let scores = dir.path().join("c.txt");
    let out = run(
        &vg,
        &exe,
        &[
            "score",
            model.to_str().unwrap(),
            logits.to_str().unwrap(),
            "40",
            "--per-class",
            scores.to_str().unwrap(),
        ],
    );
    assert!(
        out.status.success(),
        "contract score under valgrind: {}",
        text(&out)
    );
}

/// A row per detection, `d` logits: `n` rows of a simple pattern (tests that need real data use
/// the fixture's).
fn synthetic_rows(d: usize, n: usize) -> Vec<Vec<f32>> {
    (0..n)
        .map(|i| {
            (0..d)
                .map(|j| {
                    if j == i % d {
                        6.0
                    } else {
                        -4.0 + (i * j % 5) as f32
                    }
                })
                .collect()
        })
        .collect()
}

/// The fixture's test-set logits as f32, then rows no model can score: NaN, +-Inf, and a value
/// so large the likelihood overflows f32.
fn logits_with_bad_rows(d: usize) -> Vec<Vec<f32>> {
    let t = Detections::load(&sklearn_fixtures().join("test.json")).unwrap();
    assert_eq!(t.dim, d);
    let mut rows: Vec<Vec<f32>> = (0..t.len())
        .map(|i| t.row(i).iter().map(|&v| v as f32).collect())
        .collect();
    let good = rows[0].clone();
    for (at, bad) in [
        (0, f32::NAN),
        (d - 1, f32::NAN),
        (2, f32::INFINITY),
        (3, f32::NEG_INFINITY),
        (1, 3.0e38),
        (4, -3.0e38),
    ] {
        let mut r = good.clone();
        r[at] = bad;
        rows.insert(rows.len() / 2, r);
    }
    rows.push(vec![f32::NAN; d]);
    rows
}

fn write_f32s(path: &Path, xs: &[f32]) {
    let bytes: Vec<u8> = xs.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, bytes).unwrap();
}

fn write_u32s(path: &Path, xs: &[u32]) {
    let bytes: Vec<u8> = xs.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, bytes).unwrap();
}

/// An .npz holding `logits` as a little-endian f32 matrix, for `gmmdet score`.
fn write_npz(path: &Path, rows: &[Vec<f32>]) {
    use std::io::Write;
    let (n, d) = (rows.len(), rows[0].len());
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({n}, {d}), }}");
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut npy = b"\x93NUMPY\x01\x00".to_vec();
    npy.extend_from_slice(&(header.len() as u16).to_le_bytes());
    npy.extend_from_slice(header.as_bytes());
    npy.extend(rows.iter().flatten().flat_map(|x| x.to_le_bytes()));
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opts =
        zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file("logits.npy", opts).unwrap();
    zip.write_all(&npy).unwrap();
    zip.finish().unwrap();
}

/// One record as the C program wrote it.
#[derive(Debug, Clone, PartialEq)]
struct CRecord {
    ll: u32,
    best_class: u32,
    predicted_class: u32,
    flags: u32,
    per_class: Vec<u32>,
}

fn parse_records(path: &Path) -> Vec<CRecord> {
    let hex = |s: &str| u32::from_str_radix(s, 16).unwrap();
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|line| {
            let f: Vec<&str> = line.split(' ').collect();
            CRecord {
                ll: hex(f[0]),
                best_class: f[1].parse().unwrap(),
                predicted_class: f[2].parse().unwrap(),
                flags: f[3].parse().unwrap(),
                per_class: f[4..].iter().map(|s| hex(s)).collect(),
            }
        })
        .collect()
}

/// What the detector predicted: the argmax of the known classes' logits, shifted on every
/// fifth row so that CLASS_DISAGREES has rows to set.
fn labels_for(rows: &[Vec<f32>], classes: usize) -> Vec<u32> {
    rows.iter()
        .enumerate()
        .map(|(i, r)| {
            let known = &r[..classes.min(r.len())];
            let am = (0..known.len()).fold(0, |b, j| if known[j] > known[b] { j } else { b });
            (if i % 5 == 0 { am + 1 } else { am } % classes) as u32
        })
        .collect()
}

/// `gmmdet score --per-class` of `npz`, as JSON.
fn gmmdet_score(model: &Path, npz: &Path, out: &Path) -> serde_json::Value {
    gmmdet_ok(&[
        "score",
        "--model",
        model.to_str().unwrap(),
        "--input",
        npz.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--per-class",
    ]);
    serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap()
}

/// The f32 bits of a JSON score (`gmmdet score` writes each f32 widened to f64, exactly); None
/// for null (not finite).
fn json_bits(v: &serde_json::Value) -> Option<u32> {
    v.as_f64().map(|x| (x as f32).to_bits())
}

/// Every C record against `gmmdet score`'s row: the likelihood's bits, the best class, validity,
/// acceptance, the per-class bits, and what the labels (if any) make of predicted_class and
/// CLASS_DISAGREES.
fn check_against_cli(c: &[CRecord], cli: &serde_json::Value, labels: Option<&[u32]>) {
    let col = |k: &str| cli[k].as_array().unwrap().clone();
    let (ll, best, valid) = (col("max_log_likelihood"), col("best_class"), col("valid"));
    let accept = cli.get("accept").map(|a| a.as_array().unwrap().clone());
    let pc = col("per_class");
    assert_eq!(c.len(), ll.len(), "one record per row");
    for (i, r) in c.iter().enumerate() {
        let ok = valid[i].as_bool().unwrap();
        assert_eq!(r.flags & INVALID_INPUT == 0, ok, "row {i}: validity, {r:?}");
        let acc = accept.as_ref().map_or(ok, |a| a[i].as_bool().unwrap());
        assert_eq!(r.flags & ACCEPT != 0, acc, "row {i}: ACCEPT, {r:?}");
        match ok {
            true => {
                assert_eq!(Some(r.ll), json_bits(&ll[i]), "row {i}: likelihood bits");
                assert_eq!(Some(r.best_class as u64), best[i].as_u64(), "row {i}");
                for (j, v) in pc[i].as_array().unwrap().iter().enumerate() {
                    let want = json_bits(v).unwrap_or(f32::NEG_INFINITY.to_bits());
                    assert_eq!(r.per_class.get(j), Some(&want), "row {i} class {j}");
                }
            }
            false => assert!(f32::from_bits(r.ll).is_nan(), "row {i}: {r:?}"),
        }
        let disagrees = labels.is_some_and(|l| ok && l[i] != r.best_class);
        assert_eq!(r.flags & CLASS_DISAGREES != 0, disagrees, "row {i}: {r:?}");
        let predicted = labels.map_or(u32::MAX, |l| l[i]);
        assert_eq!(r.predicted_class, predicted, "row {i}");
    }
}

/// Every bit of every C record, invalid rows included, against the Rust scorer on the same rows.
fn check_against_library(c: &[CRecord], model: &Model, rows: &[Vec<f32>], labels: Option<&[u32]>) {
    let mut scorer = Scorer::new(model).unwrap();
    let classes = model.num_classes();
    let mut want = vec![Verdict::default(); rows.len()];
    let mut pc = vec![0f32; rows.len() * classes];
    scorer
        .score(&rows.concat(), &mut want, Some(&mut pc))
        .unwrap();
    for (i, (r, w)) in c.iter().zip(&mut want).enumerate() {
        match labels {
            Some(l) => w.set_predicted(l[i]),
            None => w.predicted_class = u32::MAX,
        }
        let bits: Vec<u32> = pc[i * classes..(i + 1) * classes]
            .iter()
            .map(|x| x.to_bits())
            .collect();
        let got = (r.ll, r.best_class, r.predicted_class, r.flags);
        let exp = (
            w.max_log_likelihood.to_bits(),
            w.best_class,
            w.predicted_class,
            w.flags,
        );
        assert_eq!(got, exp, "row {i}");
        assert_eq!(r.per_class, bits, "row {i}: per-class bits");
    }
}

/// Scores `rows` with the C program three ways (no labels with per-class, labels with per-class,
/// labels without) and checks each against `gmmdet score` and the library.
fn scores_match(name: &str, model_path: &Path, model: &Model) {
    let dir = tempfile::tempdir().unwrap();
    let exe = build_contract(dir.path());
    let rows = logits_with_bad_rows(model.dim());
    let n = rows.len().to_string();
    let (raw, npz, lab) = (
        dir.path().join("x.f32"),
        dir.path().join("x.npz"),
        dir.path().join("labels.u32"),
    );
    write_f32s(&raw, &rows.concat());
    write_npz(&npz, &rows);
    let labels = labels_for(&rows, model.num_classes());
    write_u32s(&lab, &labels);
    let cli = gmmdet_score(model_path, &npz, &dir.path().join("cli.json"));
    let invalid = cli["valid"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|v| v.as_bool() == Some(false))
        .count();
    assert_eq!(invalid, 7, "{name}: the bad rows are there and invalid");
    let mut with_pc = None;
    for (use_labels, per_class) in [(false, true), (true, true), (true, false)] {
        let out = dir.path().join(format!("c-{use_labels}-{per_class}.txt"));
        let mut args = vec![
            "score",
            model_path.to_str().unwrap(),
            raw.to_str().unwrap(),
            &n,
        ];
        if use_labels {
            args.extend(["--labels", lab.to_str().unwrap()]);
        }
        if per_class {
            args.push("--per-class");
        }
        args.push(out.to_str().unwrap());
        let o = run(&[], &exe, &args);
        assert!(
            o.status.success(),
            "{name}: contract {args:?}: {}",
            text(&o)
        );
        let c = parse_records(&out);
        let l = use_labels.then_some(&labels[..]);
        if per_class {
            check_against_cli(&c, &cli, l);
            check_against_library(&c, model, &rows, l);
            with_pc = Some(c);
        } else {
            // Without the per-class matrix the records are the same.
            let full = with_pc.as_ref().unwrap();
            assert!(c.iter().all(|r| r.per_class.is_empty()));
            for (a, b) in c.iter().zip(full) {
                assert_eq!(
                    (a.ll, a.best_class, a.predicted_class, a.flags),
                    (b.ll, b.best_class, b.predicted_class, b.flags),
                    "{name}"
                );
            }
        }
    }
}

#[test]
fn in_process_scores_equal_gmmdet_score_bit_for_bit_softmax_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let (p, m) = model_with_threshold(dir.path());
    scores_match("softmax fixture", &p, &m);
}

#[test]
fn in_process_scores_equal_gmmdet_score_bit_for_bit_sigmoid_head() {
    let dir = tempfile::tempdir().unwrap();
    let (p, m) = sigmoid_model(dir.path());
    scores_match("sigmoid head", &p, &m);
}

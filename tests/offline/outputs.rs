//! What every writing command does with its outputs, through the real binary: never over an
//! input, atomically (a failed run changes nothing and leaves no temporary file), through
//! symlinks to their targets, never into a device or fifo; and numeric flags out of range are
//! usage errors naming the flag.
//!
//! Never `--out /dev/null` for `fit` or `calibrate` here: a gmmdet that renames over its output
//! would replace the machine's /dev/null. A fifo in a temporary directory tests the same refusal.

use crate::common;

use std::io::Read;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{gmmdet, gmmdet_ok, sklearn_fixtures, Run};
use gmmdet_core::Model;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A copy of a fixture in `dir`, so that a test may see whether it changed.
fn copy(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::copy(sklearn_fixtures().join(name), &p).unwrap();
    p
}

/// The names in `dir`, sorted: a leftover temporary file shows here.
fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn is_link(p: &Path) -> bool {
    p.symlink_metadata().unwrap().file_type().is_symlink()
}

fn mkfifo(p: &Path) {
    let made = std::process::Command::new("mkfifo")
        .arg(p)
        .status()
        .unwrap();
    assert!(made.success(), "mkfifo {}", p.display());
}

/// Runs `gmmdet`, killing it (and failing the test) if it has not exited within `secs`: a run
/// that opens a fifo for writing blocks until a reader comes.
fn gmmdet_within(secs: u64, args: &[&str]) -> Run {
    use std::process::Stdio;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = r.read_to_string(&mut s);
            s
        })
    };
    let out = drain(Box::new(child.stdout.take().unwrap()));
    let err = drain(Box::new(child.stderr.take().unwrap()));
    let end = Instant::now() + Duration::from_secs(secs);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > end {
            child.kill().unwrap();
            child.wait().unwrap();
            panic!("gmmdet {args:?} still running after {secs} s");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    Run {
        code: status.code().unwrap_or(-1),
        stdout: out.join().unwrap(),
        stderr: err.join().unwrap(),
    }
}

/// A refused run: exit 1, one `error:` line holding every needle.
fn assert_refused(r: &Run, needles: &[&str]) {
    assert_eq!(r.code, 1, "stdout: {} stderr: {}", r.stdout, r.stderr);
    let lines: Vec<&str> = r.stderr.lines().collect();
    assert_eq!(lines.len(), 1, "one line: {:?}", r.stderr);
    assert!(lines[0].starts_with("error: "), "{}", lines[0]);
    for n in needles {
        assert!(lines[0].contains(n), "{n:?} not in {}", lines[0]);
    }
}

#[test]
fn score_never_writes_over_its_input_or_model() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let input = copy(d, "test.json");
    let model = copy(d, "sk_k5.safetensors");
    let link = d.join("link.json");
    std::os::unix::fs::symlink("test.json", &link).unwrap();
    let (input_bytes, model_bytes) = (
        std::fs::read(&input).unwrap(),
        std::fs::read(&model).unwrap(),
    );
    for (out, of) in [(&input, &input), (&model, &model), (&link, &input)] {
        let r = gmmdet(&[
            "score",
            "--model",
            s(&model),
            "--input",
            s(&input),
            "--out",
            s(out),
        ]);
        assert_refused(&r, &["--out", s(out), "same file as the input", s(of)]);
    }
    assert_eq!(std::fs::read(&input).unwrap(), input_bytes, "input intact");
    assert_eq!(std::fs::read(&model).unwrap(), model_bytes, "model intact");
    assert!(is_link(&link));
    assert_eq!(entries(d), ["link.json", "sk_k5.safetensors", "test.json"]);
}

#[test]
fn a_failed_run_leaves_no_output_no_temporary_and_an_older_output_intact() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let model = copy(d, "sk_k5.safetensors");
    let bad = d.join("bad.json");
    std::fs::write(&bad, "{ not json").unwrap();
    let score = |out: &Path| {
        gmmdet(&[
            "score",
            "--model",
            s(&model),
            "--input",
            s(&bad),
            "--out",
            s(out),
        ])
    };
    let new = d.join("new.json");
    assert_refused(&score(&new), &["bad.json"]);
    assert!(!new.exists(), "no 0-byte output");
    assert_eq!(entries(d), ["bad.json", "sk_k5.safetensors"]);

    let old = d.join("old.json");
    std::fs::write(&old, "previous scores").unwrap();
    assert_refused(&score(&old), &["bad.json"]);
    assert_eq!(std::fs::read_to_string(&old).unwrap(), "previous scores");
    assert_eq!(entries(d), ["bad.json", "old.json", "sk_k5.safetensors"]);

    // A fit that fails (class 1's detections on a line, no regularisation) keeps the old model.
    let rows: Vec<String> = (0..30)
        .map(|i| match i < 15 {
            true => format!("[{}, {}]", i % 5, (i * 7) % 3),
            false => format!("[{i}, {}]", 2 * i),
        })
        .collect();
    let labels: Vec<&str> = (0..30).map(|i| if i < 15 { "0" } else { "1" }).collect();
    let nines = vec!["0.9"; 30].join(",");
    let train = d.join("t.json");
    std::fs::write(
        &train,
        format!(
            r#"{{"logits": [{}], "labels": [{}], "scores": [{nines}], "ious": [{nines}]}}"#,
            rows.join(","),
            labels.join(",")
        ),
    )
    .unwrap();
    let before = std::fs::read(&model).unwrap();
    let r = gmmdet(&[
        "fit",
        "--train",
        s(&train),
        "--out",
        s(&model),
        "--components",
        "2",
        "--head",
        "sigmoid",
        "--reg-covar",
        "0",
    ]);
    assert_refused(&r, &["class 1, k = 2", "--reg-covar"]);
    assert_eq!(std::fs::read(&model).unwrap(), before);
    assert_eq!(
        entries(d),
        ["bad.json", "old.json", "sk_k5.safetensors", "t.json"]
    );
}

#[test]
fn fit_and_calibrate_replace_a_symlinks_target_and_keep_the_link() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir(d.join("real")).unwrap();
    let real = d.join("real/m.safetensors");
    let link = d.join("m.safetensors");
    // Dangling at first: fit creates the target.
    std::os::unix::fs::symlink("real/m.safetensors", &link).unwrap();
    let train = sklearn_fixtures().join("train.json");
    let fit = |seed: &str| {
        gmmdet_ok(&[
            "fit",
            "--train",
            s(&train),
            "--out",
            s(&link),
            "--components",
            "3",
            "--seed",
            seed,
        ])
    };
    fit("0");
    assert!(is_link(&link), "the link stays a link");
    let first = std::fs::read(&real).unwrap();
    Model::load(&real).unwrap();
    fit("1");
    assert!(is_link(&link));
    assert_ne!(
        std::fs::read(&real).unwrap(),
        first,
        "the target was replaced"
    );

    // In place through the link: the real model gets the threshold.
    let val = sklearn_fixtures().join("val.json");
    gmmdet_ok(&[
        "calibrate",
        "--model",
        s(&link),
        "--val",
        s(&val),
        "--target-osr",
        "0.2",
    ]);
    assert!(is_link(&link));
    assert!(Model::load(&real).unwrap().threshold().is_some());
    // --out through a link as well.
    let cal = d.join("real/cal.safetensors");
    let link2 = d.join("cal.safetensors");
    std::os::unix::fs::symlink(&cal, &link2).unwrap();
    gmmdet_ok(&[
        "calibrate",
        "--model",
        s(&real),
        "--val",
        s(&val),
        "--target-tpr",
        "0.9",
        "--out",
        s(&link2),
    ]);
    assert!(is_link(&link2));
    assert!(Model::load(&cal).unwrap().threshold().is_some());
    assert_eq!(entries(d), ["cal.safetensors", "m.safetensors", "real"]);
    assert_eq!(
        entries(&d.join("real")),
        ["cal.safetensors", "m.safetensors"]
    );
}

#[test]
fn calibrate_in_place_keeps_the_permissions_and_never_writes_over_val() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let model = copy(d, "sk_k5.safetensors");
    let val = copy(d, "val.json");
    // The owner's x bit: a mode no freshly created file gets, whatever the umask.
    std::fs::set_permissions(&model, std::fs::Permissions::from_mode(0o740)).unwrap();
    let out = gmmdet_ok(&[
        "calibrate",
        "--model",
        s(&model),
        "--val",
        s(&val),
        "--target-osr",
        "0.1",
    ]);
    assert!(out.contains(&format!("written to {}", s(&model))), "{out}");
    assert!(Model::load(&model).unwrap().threshold().is_some());
    let mode = std::fs::metadata(&model).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o740, "permission bits kept: {mode:o}");
    assert_eq!(entries(d), ["sk_k5.safetensors", "val.json"]);

    let val_bytes = std::fs::read(&val).unwrap();
    let r = gmmdet(&[
        "calibrate",
        "--model",
        s(&model),
        "--val",
        s(&val),
        "--target-osr",
        "0.1",
        "--out",
        s(&val),
    ]);
    assert_refused(&r, &["--out", "val.json", "same file as the input"]);
    assert_eq!(std::fs::read(&val).unwrap(), val_bytes);
}

#[test]
fn devices_fifos_and_directories_are_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let model = copy(d, "sk_k5.safetensors");
    let test = sklearn_fixtures().join("test.json");
    let fifo = d.join("fifo");
    mkfifo(&fifo);
    let null_link = d.join("null");
    std::os::unix::fs::symlink("/dev/null", &null_link).unwrap();
    let score = |out: &Path| {
        gmmdet_within(
            20,
            &[
                "score",
                "--model",
                s(&model),
                "--input",
                s(&test),
                "--out",
                s(out),
            ],
        )
    };
    for (out, kind) in [
        (Path::new("/dev/null"), "character device"),
        (&null_link, "character device"),
        (&fifo, "fifo"),
        (d, "directory"),
    ] {
        assert_refused(&score(out), &["--out", s(out), kind, "not a regular file"]);
    }
    let r = gmmdet_within(
        20,
        &[
            "eval",
            "--model",
            s(&model),
            "--test",
            s(&test),
            "--json",
            s(&fifo),
        ],
    );
    assert_refused(&r, &["--json", "fifo"]);
    // Before the fit: nothing is fitted (no table, no progress) for an output that cannot be.
    let t0 = Instant::now();
    let r = gmmdet_within(
        20,
        &[
            "fit",
            "--train",
            s(&sklearn_fixtures().join("train.json")),
            "--val",
            s(&sklearn_fixtures().join("val.json")),
            "--out",
            s(&fifo),
        ],
    );
    assert_refused(&r, &["--out", "fifo"]);
    assert!(r.stdout.is_empty(), "{}", r.stdout);
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    let r = gmmdet_within(
        20,
        &[
            "calibrate",
            "--model",
            s(&model),
            "--val",
            s(&sklearn_fixtures().join("val.json")),
            "--target-osr",
            "0.1",
            "--out",
            s(&fifo),
        ],
    );
    assert_refused(&r, &["--out", "fifo"]);
    let still = std::fs::symlink_metadata(&fifo).unwrap().file_type();
    assert!(std::os::unix::fs::FileTypeExt::is_fifo(&still));
    assert!(is_link(&null_link));
}

#[test]
fn eval_associate_and_split_never_write_over_an_input() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let model = copy(d, "sk_k5.safetensors");
    let test = copy(d, "test.json");
    let mut keep: Vec<(PathBuf, Vec<u8>)> = [&model, &test]
        .iter()
        .map(|p| (p.to_path_buf(), std::fs::read(p).unwrap()))
        .collect();
    for out in [&model, &test] {
        let r = gmmdet(&[
            "eval",
            "--model",
            s(&model),
            "--test",
            s(&test),
            "--json",
            s(out),
        ]);
        assert_refused(&r, &["--json", s(out), "same file as the input"]);
    }
    // A figure that is a link to the model.
    let plots = d.join("plots");
    std::fs::create_dir(&plots).unwrap();
    std::os::unix::fs::symlink(&model, plots.join("roc.png")).unwrap();
    let r = gmmdet(&[
        "eval",
        "--model",
        s(&model),
        "--test",
        s(&test),
        "--plots",
        s(&plots),
    ]);
    assert_refused(&r, &["--plots", "roc.png", "same file as the input"]);
    assert_eq!(
        entries(&plots),
        ["roc.png"],
        "accepted.png not written either"
    );

    // associate and split check their outputs before reading anything.
    let gt = d.join("gt.json");
    let dets = d.join("dets.json");
    std::fs::write(&gt, "{}").unwrap();
    std::fs::write(&dets, "[]").unwrap();
    keep.extend([(gt.clone(), b"{}".to_vec()), (dets.clone(), b"[]".to_vec())]);
    for out in [&gt, &dets] {
        let r = gmmdet(&[
            "associate",
            "--gt",
            s(&gt),
            "--detections",
            s(&dets),
            "--known",
            "1",
            "--mode",
            "eval",
            "--out",
            s(out),
        ]);
        assert_refused(&r, &["--out", s(out), "same file as the input"]);
    }
    // A valid split whose train.json is its own input.
    let ann = d.join("train.json");
    let coco = r#"{"images": [{"id": 1, "file_name": "1.jpg"}, {"id": 2, "file_name": "2.jpg"}],
        "annotations": [{"image_id": 2, "category_id": 2, "bbox": [0, 0, 1, 1]}],
        "categories": [{"id": 1, "name": "a"}, {"id": 2, "name": "b"}]}"#;
    std::fs::write(&ann, coco).unwrap();
    keep.push((ann.clone(), coco.as_bytes().to_vec()));
    let r = gmmdet(&[
        "dataset",
        "split",
        "--annotations",
        s(&ann),
        "--known",
        "1",
        "--out",
        s(d),
    ]);
    assert_refused(&r, &["--out", "train.json", "same file as the input"]);
    for (p, bytes) in &keep {
        assert_eq!(&std::fs::read(p).unwrap(), bytes, "{}", p.display());
    }
}

#[test]
fn bad_numeric_flags_are_usage_errors_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let train = sklearn_fixtures().join("train.json");
    let model = copy(d, "sk_k5.safetensors");
    let val = sklearn_fixtures().join("val.json");
    let out = d.join("out");
    let fit = ["fit", "--train", s(&train), "--out", s(&out)];
    let calibrate = ["calibrate", "--model", s(&model), "--val", s(&val)];
    let associate = [
        "associate",
        "--gt",
        s(&train),
        "--detections",
        s(&train),
        "--mode",
        "eval",
        "--out",
        s(&out),
    ];
    let split = [
        "dataset",
        "split",
        "--annotations",
        s(&train),
        "--out",
        s(d),
    ];
    let cases: &[(&[&str], &str, &str)] = &[
        (&fit, "--components", "3..18446744073709551615"),
        (&fit, "--components", "65"),
        (&fit, "--components", "0"),
        (&fit, "--components", "3,99"),
        (&fit, "--iou-thresh", "NaN"),
        (&fit, "--iou-thresh", "1.5"),
        (&fit, "--conf-thresh", "-0.1"),
        (&fit, "--conf-thresh", "inf"),
        (&fit, "--tol", "inf"),
        (&fit, "--tol", "NaN"),
        (&fit, "--tol", "0"),
        (&fit, "--reg-covar", "-1"),
        (&fit, "--reg-covar", "NaN"),
        (&fit, "--n-init", "0"),
        (&fit, "--n-init", "-1"),
        (&fit, "--n-init", "1000000"),
        (&fit, "--max-iter", "0"),
        (&fit, "--max-iter", "18446744073709551615"),
        (&calibrate, "--target-osr", "NaN"),
        (&calibrate, "--target-osr", "1.01"),
        (&calibrate, "--target-tpr", "-0.5"),
        (&calibrate, "--target-tpr", "inf"),
        (&associate, "--known", "0"),
        (&associate, "--known", "-3"),
        (&associate, "--known", "1000000"),
        (&associate, "--score-thresh", "NaN"),
        (&associate, "--iou-thresh", "1.1"),
        (&split, "--known", "0"),
        (&split, "--val-fraction", "1"),
        (&split, "--val-fraction", "NaN"),
    ];
    for &(base, flag, value) in cases {
        let mut args = base.to_vec();
        args.extend([flag, value]);
        // The rest of the command line is valid, so only the flag under test can fail it.
        match base[0] {
            "fit" if flag != "--components" => args.extend(["--components", "1"]),
            "associate" if flag != "--known" => args.extend(["--known", "1"]),
            _ => {}
        }
        let r = gmmdet_within(20, &args);
        assert_eq!(
            r.code, 2,
            "{args:?}: a usage error, got {}: {}",
            r.code, r.stderr
        );
        let first = r.stderr.lines().next().unwrap_or_default();
        assert!(
            first.starts_with("error: invalid value")
                && first.contains(&format!("'{value}'"))
                && first.contains(&format!("'{flag}")),
            "{args:?}: {first}"
        );
    }
    assert!(!out.exists());
}

#[test]
fn fit_refuses_a_dimension_the_scorer_cannot_take_before_fitting() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // One past the scorer's limit; 20 rows of one class, enough for a k = 1 GMM.
    let dim = gmmdet_core::kernel::MAX_DIM + 1;
    let rows: Vec<String> = (0..20)
        .map(|i| {
            let row: Vec<String> = (0..dim).map(|j| ((i * 31 + j) % 17).to_string()).collect();
            format!("[{}]", row.join(","))
        })
        .collect();
    let ones = vec!["1"; 20].join(",");
    let text = format!(
        r#"{{"logits": [{}], "labels": [{}], "scores": [{ones}], "ious": [{ones}]}}"#,
        rows.join(","),
        vec!["0"; 20].join(",")
    );
    let train = d.join("wide.json");
    std::fs::write(&train, text).unwrap();
    let out = d.join("m.safetensors");
    let t0 = Instant::now();
    let r = gmmdet_within(
        60,
        &[
            "fit",
            "--train",
            s(&train),
            "--out",
            s(&out),
            "--components",
            "1",
        ],
    );
    let took = t0.elapsed();
    assert_refused(&r, &["wide.json", "logit dimension 4097", "limit of 4096"]);
    assert!(took < Duration::from_secs(5), "took {took:?}");
    assert!(!out.exists());
}

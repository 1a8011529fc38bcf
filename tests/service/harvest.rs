//! `serve --record` against a real scorer: the rejected (or all) detections land in `.npz`
//! segments that numpy and `gmmdet score` read back equal to the verdicts; SIGTERM leaves no torn
//! file; a small full tmpfs loses no verdict and counts every record it could not keep.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{unique_service, wait_until, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_core::random_model;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_testkit::{Child, Stderr};
use gmmdet_toolkit::synthetic::{FrameArrays, World};
use serde_json::Value;

const D: usize = 7;

fn python() -> PathBuf {
    let p = std::env::var("GMMDET_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    assert!(
        p.exists(),
        "no Python at {} (scripts/setup makes .venv)",
        p.display()
    );
    p
}

/// A D = 7 model whose threshold rejects about half of the synthetic world's detections.
fn model_rejecting_half(dir: &Path) -> PathBuf {
    let mut m = random_model(6, 3, 1);
    let mut world = World::new(6, 9);
    let mut ll: Vec<f64> = world
        .frame(400)
        .iter()
        .map(|d| {
            let x: Vec<f64> = d.logits.iter().map(|&v| v as f64).collect();
            m.max_log_likelihood(&x).0
        })
        .collect();
    ll.sort_by(f64::total_cmp);
    m.set_threshold(Some(ll[ll.len() / 2])).unwrap();
    let p = dir.join("m.safetensors");
    m.save(&p).unwrap();
    p
}

/// What the test's own subscriber saw for one detection.
#[derive(Debug, Clone)]
struct Seen {
    frame_id: u64,
    logits: Vec<f32>,
    max_ll: f32,
    best_class: u32,
    accept: bool,
    label: u32,
    score: f32,
}

/// Publishes `frames` frames of `n` detections, each paced on its verdict; returns every
/// detection as the verdicts gave it.
fn publish_paced(service: &str, frames: u64, n: usize) -> Vec<Seen> {
    let det = DetectorPublisher::new(service, 6, Head::Softmax, D as u32, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(service, Qos::default()).unwrap();
    assert!(det.wait_for_scorer(Duration::from_secs(10)));
    let mut world = World::new(6, 4);
    let mut seen = Vec::new();
    for f in 0..frames {
        let a = FrameArrays::new(&world.frame(n));
        det.publish(&a.frame(f, monotonic_ns())).unwrap();
        let b = loop {
            if let Some(b) = sub.wait(Duration::from_secs(5)).unwrap() {
                break b;
            }
        };
        assert_eq!(b.header().frame_id, f);
        for (i, v) in b.verdicts().iter().enumerate() {
            seen.push(Seen {
                frame_id: f,
                logits: a.logits[i * D..(i + 1) * D].to_vec(),
                max_ll: v.max_log_likelihood,
                best_class: v.best_class,
                accept: v.accept(),
                label: a.labels[i],
                score: a.scores[i],
            });
        }
    }
    assert_eq!(sub.lost(), 0);
    seen
}

/// Every segment in `dir`, concatenated in name order, as numpy reads it.
fn read_segments(dir: &Path) -> Value {
    const PROGRAM: &str = r#"
import json, pathlib, sys
import numpy as np
files = sorted(pathlib.Path(sys.argv[1]).glob("harvest-*.npz"))
keys = ["logits", "labels", "scores", "boxes", "detector_id", "frame_id", "capture_ns",
        "model_id", "max_log_likelihood", "best_class", "flags"]
out = {k: [] for k in keys}
dtypes = {}
for f in files:
    with np.load(f) as z:
        assert sorted(z.files) == sorted(keys), z.files
        for k in keys:
            dtypes[k] = str(z[k].dtype)
            out[k].extend(z[k].tolist())
out["dtypes"] = dtypes
out["files"] = len(files)
print(json.dumps(out))
"#;
    let o = Command::new(python())
        .args(["-c", PROGRAM])
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "numpy: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn status_totals(service: &str) -> Value {
    let o = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args(["status", "--service", service, "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{o:?}");
    serde_json::from_slice::<Value>(&o.stdout).unwrap()["totals"].clone()
}

/// Only finished segments in the directory: no temporary file left behind.
fn assert_only_segments(dir: &Path) {
    for e in std::fs::read_dir(dir).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().to_string();
        assert!(
            name.starts_with("harvest-") && name.ends_with(".npz"),
            "stray file {name}"
        );
    }
}

#[test]
fn rejected_detections_are_recorded_and_read_back_by_the_offline_tools() {
    let dir = tempfile::tempdir().unwrap();
    let model = model_rejecting_half(dir.path());
    let rec = dir.path().join("harvest");
    let service = unique_service("harvest");
    let serve = ServeProcess::start(&model, &service, &["--record", rec.to_str().unwrap()]);
    let seen = publish_paced(&service, 60, 8);
    let rejected: Vec<&Seen> = seen.iter().filter(|s| !s.accept).collect();
    assert!(!rejected.is_empty() && rejected.len() < seen.len());
    let t = status_totals(&service);
    assert_eq!(t["recorded"], rejected.len());
    assert_eq!(t["records_dropped"], 0);
    let totals = serve.stop();
    assert!(
        totals.contains(&format!("recorded {} ", rejected.len())),
        "{totals}"
    );

    assert_only_segments(&rec);
    let got = read_segments(&rec);
    assert_eq!(got["dtypes"]["logits"], "float32");
    assert_eq!(got["dtypes"]["frame_id"], "uint64");
    let n = rejected.len();
    assert_eq!(got["frame_id"].as_array().unwrap().len(), n);
    let model_id = format!(
        "{}",
        gmmdet_ipc::schema::fnv1a(&std::fs::read(&model).unwrap())
    );
    for (i, s) in rejected.iter().enumerate() {
        assert_eq!(got["frame_id"][i], s.frame_id, "row {i}");
        assert_eq!(got["detector_id"][i], 6);
        assert_eq!(got["model_id"][i].to_string(), model_id);
        assert_eq!(got["labels"][i], s.label);
        assert_eq!(got["best_class"][i], s.best_class);
        assert_eq!(
            got["max_log_likelihood"][i].as_f64().unwrap() as f32,
            s.max_ll
        );
        assert_eq!(got["scores"][i].as_f64().unwrap() as f32, s.score);
        let logits: Vec<f32> = got["logits"][i]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(logits, s.logits);
        assert_eq!(got["flags"][i].as_u64().unwrap() & 1, 0, "not accepted");
    }
    // `gmmdet score` reads a segment as it reads any .npz and gives the recorded scores.
    let seg = gmmdet_serve::harvest::segment::segments(&rec)[0].0.clone();
    let out = dir.path().join("scored.json");
    common::gmmdet_ok(&[
        "score",
        "--model",
        model.to_str().unwrap(),
        "--input",
        seg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let offline = common::f64s(&v["max_log_likelihood"]);
    for (i, o) in offline.iter().enumerate() {
        let s = rejected[i].max_ll;
        assert!(
            ((*o as f32) - s).abs() <= 1e-6 * s.abs().max(1.0),
            "row {i}: {o} vs {s}"
        );
    }
}

#[test]
fn record_all_records_every_detection() {
    let dir = tempfile::tempdir().unwrap();
    let model = model_rejecting_half(dir.path());
    let rec = dir.path().join("all");
    let service = unique_service("harvest-all");
    let serve = ServeProcess::start(
        &model,
        &service,
        &["--record", rec.to_str().unwrap(), "--record-all"],
    );
    let seen = publish_paced(&service, 20, 5);
    let out = serve.stop();
    assert!(out.contains("recorded 100 "), "{out}");
    let got = read_segments(&rec);
    let frames: Vec<u64> = got["frame_id"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(frames, seen.iter().map(|s| s.frame_id).collect::<Vec<_>>());
}

/// A tmpfs mounted for the test, unmounted however the test ends.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, size: &str) -> Option<Self> {
        std::fs::create_dir_all(dir).unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Self(dir.to_owned()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_small_tmpfs_loses_no_verdict_and_counts_every_record_it_cannot_keep() {
    let dir = tempfile::tempdir().unwrap();
    let model = model_rejecting_half(dir.path());
    let rec = dir.path().join("small");
    if !rustix::process::geteuid().is_root() {
        eprintln!("SKIPPED: mounting a tmpfs needs root (CI runs as root)");
        return;
    }
    let _fs = Tmpfs::mount(&rec, "1m").expect("mount a tmpfs (root)");
    let service = unique_service("harvest-full");
    let serve = ServeProcess::start(
        &model,
        &service,
        &[
            "--record",
            rec.to_str().unwrap(),
            "--record-all",
            "--record-max-mb",
            "2",
        ],
    );
    // Frames of 40 detections as fast as the scorer answers: about 4 KB of records per frame,
    // 2.4 MB in all, in segments of at most a quarter of the 2 MB cap: the 1 MiB file system
    // fills before the cap is reached, and each new segment takes the oldest one's room.
    let seen = publish_paced(&service, 600, 40);
    assert_eq!(seen.len(), 600 * 40, "every frame got its verdicts");
    let sent = seen.len() as u64;
    let mut t = Value::Null;
    assert!(wait_until(10.0, || {
        t = status_totals(&service);
        let n = |k: &str| t[k].as_u64().unwrap();
        n("records_written") + n("records_lost_writing") == n("recorded")
    }));
    let n = |k: &str| t[k].as_u64().unwrap();
    assert_eq!(n("recorded") + n("records_dropped"), sent, "{t}");
    // The file system filled up: the oldest segments made room for the newest.
    assert!(n("segments_rotated_out") > 0, "{t}");
    assert!(n("records_written") > 0, "{t}");
    let out = serve.stop();
    assert!(out.contains("batches 600 "), "{out}");
    assert_only_segments(&rec);
    read_segments(&rec); // every file there is a whole archive
}

#[test]
fn a_record_directory_removed_while_serving_is_made_again() {
    let dir = tempfile::tempdir().unwrap();
    let model = model_rejecting_half(dir.path());
    let rec = dir.path().join("gone");
    let service = unique_service("harvest-gone");
    let serve = ServeProcess::start(
        &model,
        &service,
        &["--record", rec.to_str().unwrap(), "--record-all"],
    );
    publish_paced(&service, 5, 4);
    assert!(wait_until(10.0, || status_totals(&service)
        ["segments_written"]
        == 1));
    std::fs::remove_dir_all(&rec).unwrap();
    let det = DetectorPublisher::new(&service, 7, Head::Softmax, D as u32, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(det.wait_for_scorer(Duration::from_secs(10)));
    let a = FrameArrays::new(&World::new(6, 1).frame(4));
    det.publish(&a.frame(0, monotonic_ns())).unwrap();
    while sub.wait(Duration::from_secs(5)).unwrap().is_none() {}
    drop((det, sub));
    let out = serve.stop();
    assert!(out.contains("recorded 24 "), "{out}");
    let t = read_segments(&rec);
    assert_eq!(
        t["detector_id"].as_array().unwrap().len(),
        4,
        "the later frame's records"
    );
    assert_only_segments(&rec);
}

#[test]
fn bad_record_flags_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let model = model_rejecting_half(dir.path());
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let m = model.to_str().unwrap();
    let service = unique_service("harvest-flags");
    for (args, code, says) in [
        (vec!["--record-all"], 2, "--record"),
        (
            vec!["--record", "d", "--record-max-mb", "0"],
            2,
            "--record-max-mb",
        ),
        (vec!["--record", file.to_str().unwrap()], 1, "a-file"),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
            .args(["serve", "--model", m, "--service", &service])
            .args(&args)
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(code), "{args:?}: {o:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

/// The segment files in `dir`, by name.
fn segment_names(dir: &Path) -> std::collections::BTreeSet<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| gmmdet_serve::harvest::segment::is_segment_name(n))
        .collect()
}

/// Waits until the writer has dealt with every record handed to it; returns the totals.
fn settled(service: &str) -> Value {
    let mut t = Value::Null;
    assert!(wait_until(20.0, || {
        t = status_totals(service);
        let n = |k: &str| t[k].as_u64().unwrap();
        n("records_written") + n("records_lost_writing") == n("recorded")
    }));
    t
}

/// Another program fills the disk: the harvest deletes an earlier segment only when that
/// makes the room a newer one needs, counts every deletion, and never touches a user's file
/// beside the segments (a relabelled copy, as the relabelling workflow makes).
#[test]
fn a_disk_filled_by_another_program_loses_no_data_for_nothing() {
    if !rustix::process::geteuid().is_root() {
        eprintln!("SKIPPED: mounting a tmpfs needs root (CI runs as root)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let model = model_rejecting_half(dir.path());
    let mnt = dir.path().join("disk");
    let _fs = Tmpfs::mount(&mnt, "2m").expect("mount a tmpfs (root)");
    let rec = mnt.join("rec");
    let service = unique_service("harvest-filled");
    let serve = ServeProcess::start(
        &model,
        &service,
        &["--record", rec.to_str().unwrap(), "--record-all"],
    );
    // A few small segments first (a segment closes 2 s after its first record).
    for _ in 0..3 {
        publish_paced(&service, 10, 20);
        std::thread::sleep(Duration::from_millis(2300));
    }
    let t = settled(&service);
    assert!(t["segments_written"].as_u64().unwrap() >= 3, "{t}");
    let first = segment_names(&rec);
    let labelled = rec.join(
        first
            .iter()
            .next()
            .unwrap()
            .replace(".npz", "-labelled.npz"),
    );
    std::fs::copy(rec.join(first.iter().next().unwrap()), &labelled).unwrap();
    // Another program takes every free byte.
    let filled = Command::new("sh")
        .arg("-c")
        .arg(format!("cat /dev/zero > {}/filler", mnt.display()))
        .status()
        .unwrap();
    assert!(!filled.success(), "the filler ran into a full disk");
    let before = settled(&service);
    let n = |t: &Value, k: &str| t[k].as_u64().unwrap();
    // Far more than the earlier segments: deleting them cannot make room for all of it.
    publish_paced(&service, 200, 40);
    let after = settled(&service);
    let now = segment_names(&rec);
    let made = n(&after, "segments_written") - n(&before, "segments_written");
    let gone = first.len() as u64 + made - now.len() as u64;
    let rotated = n(&after, "segments_rotated_out") - n(&before, "segments_rotated_out");
    assert_eq!(gone, rotated, "every deletion is counted: {after}");
    if rotated > 0 {
        assert!(
            n(&after, "records_written") > n(&before, "records_written"),
            "a segment was deleted and nothing written in its room: {after}"
        );
    }
    assert!(labelled.exists(), "the user's labelled copy is left alone");
    let out = serve.stop();
    assert!(out.contains("batches 230 "), "{out}");
}

/// An empty 1 MiB file system and the default cap: segments shrink to the room there is, so
/// the newest records are kept instead of none.
#[test]
fn segments_fit_a_small_disk() {
    if !rustix::process::geteuid().is_root() {
        eprintln!("SKIPPED: mounting a tmpfs needs root (CI runs as root)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let model = model_rejecting_half(dir.path());
    let rec = dir.path().join("tiny");
    let _fs = Tmpfs::mount(&rec, "1m").expect("mount a tmpfs (root)");
    let service = unique_service("harvest-tiny");
    let serve = ServeProcess::start(
        &model,
        &service,
        &["--record", rec.to_str().unwrap(), "--record-all"],
    );
    let seen = publish_paced(&service, 1500, 100);
    assert_eq!(seen.len(), 150_000);
    let t = settled(&service);
    let n = |k: &str| t[k].as_u64().unwrap();
    assert_eq!(n("recorded") + n("records_dropped"), 150_000, "{t}");
    assert!(n("records_written") >= 20_000, "{t}");
    serve.stop();
    assert_only_segments(&rec);
    let kept = read_segments(&rec);
    let rows = kept["frame_id"].as_array().unwrap();
    assert!(rows.len() >= 2_000, "the disk holds {} records", rows.len());
    // The newest are what is kept.
    let newest = rows.iter().filter_map(Value::as_u64).max().unwrap();
    assert!(newest >= 1400, "the newest kept is frame {newest}");
}

/// Under a file-size limit (RLIMIT_FSIZE, its SIGXFSZ ignored by the scorer) segments are made
/// small enough to be written, instead of every record being lost to EFBIG.
#[test]
fn segments_fit_a_file_size_limit() {
    let dir = tempfile::tempdir().unwrap();
    let model = model_rejecting_half(dir.path());
    let rec = dir.path().join("limited");
    let service = unique_service("harvest-fsize");
    let mut cmd = Command::new("prlimit");
    cmd.args(["--fsize=3000000", "--"])
        .arg(env!("CARGO_BIN_EXE_gmmdet"))
        .args([
            "serve",
            "--model",
            model.to_str().unwrap(),
            "--service",
            &service,
        ])
        .args(["--record", rec.to_str().unwrap(), "--record-all"])
        .stderr(std::process::Stdio::null());
    let mut child =
        Child::spawn(&mut cmd, Stderr::AsSet, "prlimit (util-linux) gmmdet serve").unwrap();
    child.wait_ready(Duration::from_secs(30)).unwrap();
    // About 4 MB of records, more than one file may hold.
    publish_paced(&service, 1000, 40);
    let t = settled(&service);
    let n = |k: &str| t[k].as_u64().unwrap();
    assert_eq!(n("records_lost_writing"), 0, "{t}");
    assert_eq!(n("records_written"), n("recorded"), "{t}");
    let status = child.end(rustix::process::Signal::TERM).unwrap();
    assert!(status.success());
    for (path, len) in gmmdet_serve::harvest::segment::segments(&rec) {
        assert!(len <= 3_000_000, "{} is {len} bytes", path.display());
    }
}

//! `synthetic-detector --progress FILE`: a detector killed with SIGKILL leaves in FILE the last
//! frame id it attempted, and a successor started with `--first-frame` after it continues the
//! ids, so every frame the two published is answered or counted lost.

use crate::common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use common::{gmmdet, sklearn_fixtures, unique_service, ServeProcess};
use gmmdet_ipc::{Qos, VerdictSubscriber};
use gmmdet_testkit::{gmmdet_bin, Child, Stderr};
use rustix::process::{kill_process, Signal};

/// A `synthetic-detector` (D = 7, the fixture model's) writing its progress into `progress`;
/// returns once it printed `ready:`.
fn start_detector(service: &str, first: u64, progress: &Path) -> Child {
    let mut child = Child::spawn(
        Command::new(gmmdet_bin())
            .args(["synthetic-detector", "--service", service, "--classes", "6"])
            .args(["--detections", "4", "--rate", "500"])
            .args(["--first-frame", &first.to_string()])
            .arg("--progress")
            .arg(progress),
        Stderr::AsSet,
        "gmmdet synthetic-detector",
    )
    .unwrap();
    child.wait_ready(Duration::from_secs(20)).unwrap();
    child
}

fn read_progress(path: &Path) -> u64 {
    let text = std::fs::read_to_string(path).unwrap();
    assert_eq!(text.len(), 21, "20 digits and a newline: {text:?}");
    text.trim_end().parse().unwrap()
}

/// Receives, counting into `received`, until a frame id satisfies `until` (at most 20 s).
fn receive_until(sub: &mut VerdictSubscriber, received: &mut u64, until: impl Fn(u64) -> bool) {
    let end = Instant::now() + Duration::from_secs(20);
    while Instant::now() < end {
        if let Some(b) = sub.wait(Duration::from_millis(50)).unwrap() {
            // A frame lost before the first one received is a gap no counter can see.
            assert!(
                *received > 0 || b.header().frame_id == 0,
                "frames before {} lost before any arrived",
                b.header().frame_id
            );
            *received += 1;
            if until(b.header().frame_id) {
                return;
            }
        }
    }
    panic!("no such frame within 20 s ({received} received)");
}

#[test]
fn a_killed_detector_leaves_its_last_id_and_a_successor_continues_from_it() {
    let model = sklearn_fixtures().join("sk_k5.safetensors");
    let service = unique_service("progress");
    let serve = ServeProcess::start(&model, &service, &[]);
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let progress = dir.path().join("progress");
    let mut received = 0;

    let mut first = start_detector(&service, 0, &progress);
    receive_until(&mut sub, &mut received, |f| f >= 100);
    // With the scorer stopped, the detector's last frames queue up and overflow there, so the
    // kill leaves a gap between the two instances' ids that only --first-frame makes visible.
    kill_process(serve.pid(), Signal::STOP).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    first.end(Signal::KILL).unwrap();
    kill_process(serve.pid(), Signal::CONT).unwrap();
    let last = read_progress(&progress);
    assert!(last >= 100, "the last id attempted: {last}");

    let mut second = start_detector(&service, last + 1, &progress);
    receive_until(&mut sub, &mut received, |f| f > last + 50);
    assert!(second.end(Signal::TERM).unwrap().success());
    let line = second.stdout.recv_timeout(Duration::from_secs(5)).unwrap();
    let published: u64 = line
        .strip_prefix("published ")
        .and_then(|s| s.strip_suffix(" frames"))
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    assert_eq!(read_progress(&progress), last + published);

    // The killed instance's count is its id span; the scorer's queue held 16 of its last frames.
    let total = last + 1 + published;
    let end = Instant::now() + Duration::from_secs(20);
    while received + sub.lost() < total && Instant::now() < end {
        if sub.wait(Duration::from_millis(50)).unwrap().is_some() {
            received += 1;
        }
    }
    assert_eq!(received + sub.lost(), total, "{received} received");
    assert!(sub.lost() > 0, "the gap across the kill is counted");
    assert_eq!(sub.detector_restarts(), 0, "ids continued: no restart");
    serve.stop();
}

#[test]
fn an_unwritable_progress_file_is_a_clear_error() {
    let r = gmmdet(&[
        "synthetic-detector",
        "--service",
        &unique_service("progress-bad"),
        "--progress",
        "/nonexistent-dir/progress",
    ]);
    assert_eq!(r.code, 1, "{}", r.stderr);
    assert!(
        r.stderr.contains("--progress") && r.stderr.contains("/nonexistent-dir/progress"),
        "{}",
        r.stderr
    );
    assert!(!r.stderr.contains("internal error"), "{}", r.stderr);
}

//! The Rust examples (`examples/rust/`) against a real `gmmdet serve`: the detector's frames
//! reach the subscriber as verdicts, every detection printed; bad arguments are clear errors.

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

use crate::common;
use common::{sklearn_fixtures, unique_service, ServeProcess};

/// An example binary of this build: `cargo test` builds the examples beside the test binaries
/// (`target/<profile>/examples/`, one level above `deps/`).
fn example(name: &str) -> Command {
    let exe = std::env::current_exe().unwrap();
    let dir: PathBuf = exe.parent().unwrap().parent().unwrap().join("examples");
    let path = dir.join(name);
    assert!(path.exists(), "{} not built", path.display());
    Command::new(path)
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn the_rust_detector_and_subscriber_examples_meet_through_the_scorer() {
    let service = unique_service("examples");
    let _serve = ServeProcess::start(&sklearn_fixtures().join("sk_k5.safetensors"), &service, &[]);
    let subscriber = example("subscriber")
        .args([&service, "20"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The subscriber opens before the first frame; a few frames may still pass it by while it
    // starts, so the detector sends more than the subscriber waits for.
    std::thread::sleep(std::time::Duration::from_millis(300));
    let detector = example("detector")
        .args([&service, "7", "40"])
        .output()
        .unwrap();
    assert!(detector.status.success(), "detector: {}", text(&detector));
    assert!(
        text(&detector).contains("published 40 frames"),
        "{}",
        text(&detector)
    );
    let out = subscriber.wait_with_output().unwrap();
    assert!(out.status.success(), "subscriber: {}", text(&out));
    let printed = String::from_utf8_lossy(&out.stdout);
    let lines = printed
        .lines()
        .filter(|l| l.contains(" detection "))
        .count();
    assert_eq!(lines, 20 * 3, "{printed}");
    assert!(printed.contains("20 verdict batches"), "{printed}");
}

#[test]
fn the_rust_examples_name_a_bad_argument() {
    let cases: [(&str, &[&str], &str); 5] = [
        ("detector", &[], "usage: detector SERVICE DIM FRAMES"),
        ("detector", &["s", "x", "1"], "DIM \"x\""),
        (
            "detector",
            &["s", "1", "1"],
            "DIM 1: a softmax head has 2 to 4096 logits",
        ),
        // Past the scorer's limit (and past u32, which the header holds): refused before any
        // publisher or buffer is made.
        (
            "detector",
            &["s", "8589934592", "1"],
            "DIM 8589934592: a softmax",
        ),
        ("subscriber", &["s", "-1"], "FRAMES \"-1\""),
    ];
    for (name, args, needle) in cases {
        let o = example(name).args(args).output().unwrap();
        assert!(!o.status.success(), "{name} {args:?}: {}", text(&o));
        assert!(text(&o).contains(needle), "{name} {args:?}: {}", text(&o));
    }
    // No scorer: the detector says which service has none, instead of publishing into nothing.
    let service = unique_service("examples-none");
    let o = example("detector")
        .args([&service, "7", "1"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(text(&o).contains("no scorer serves"), "{}", text(&o));
}

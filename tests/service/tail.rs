//! `gmmdet tail` beside a real `gmmdet serve`: one JSON line per verdict batch, equal to what a
//! subscriber of the test's own receives, with its loss count; and its failure paths.

use crate::common;

use std::process::Command;
use std::time::Duration;

use common::{gmmdet, unique_service, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_core::random_model;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_testkit::{gmmdet_bin, Child, Stderr};
use gmmdet_toolkit::synthetic::{FrameArrays, World};

#[test]
fn tail_prints_each_batch_as_a_subscriber_receives_it() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    random_model(6, 3, 5).save(&model).unwrap();
    let service = unique_service("tail");
    let _serve = ServeProcess::start(&model, &service, &[]);
    let mut tail = Child::spawn(
        Command::new(gmmdet_bin()).args(["tail", "--service", &service, "--count", "12"]),
        Stderr::Keep,
        "gmmdet tail",
    )
    .unwrap();
    tail.wait_ready_on_stderr(Duration::from_secs(20)).unwrap();

    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    let det = DetectorPublisher::new(&service, 3, Head::Softmax, 7, Qos::default()).unwrap();
    assert!(det.wait_for_scorer(Duration::from_secs(10)));
    let mut world = World::new(6, 2);
    let mut mine = Vec::new();
    // Frame ids 0..10 then 12, 13: two frames lost, which tail counts as a subscriber does.
    for id in (0..10).chain(12..14) {
        let f = FrameArrays::new(&world.frame(4));
        det.publish(&f.frame(id, monotonic_ns())).unwrap();
        let b = sub
            .wait(Duration::from_secs(10))
            .unwrap()
            .expect("a verdict");
        mine.push((b.header().sequence, b.verdicts().to_vec()));
    }
    let out = tail.lines_until_exit(Duration::from_secs(20)).unwrap();
    let lines: Vec<serde_json::Value> = out
        .iter()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 12);
    for (line, (seq, verdicts)) in lines.iter().zip(&mine) {
        assert_eq!(line["sequence"].as_u64(), Some(*seq));
        assert_eq!(line["detector_id"], 3);
        assert_eq!(line["model_id"].as_str().unwrap().len(), 16);
        let v = line["verdicts"].as_array().unwrap();
        assert_eq!(v.len(), verdicts.len());
        for (j, r) in v.iter().zip(verdicts) {
            let ll = j["max_log_likelihood"].as_f64().map(|x| x as f32);
            assert_eq!(ll.map(f32::to_bits), Some(r.max_log_likelihood.to_bits()));
            assert_eq!(j["flags"].as_u64(), Some(r.flags as u64));
            assert_eq!(j["best_class"].as_u64(), Some(r.best_class as u64));
        }
        assert!(line["received_ns"].as_u64() >= line["publish_ns"].as_u64());
    }
    // Sequence numbers are the scorer's, so skipped frame ids are not lost batches.
    assert_eq!(lines[11]["lost_batches"], 0);
}

#[test]
fn tail_flags_are_checked() {
    for (args, needle) in [
        (vec!["tail", "--count", "0"], "--count"),
        (vec!["tail", "--idle=-1"], "--idle"),
        (vec!["tail", "--idle", "nan"], "--idle"),
    ] {
        let run = gmmdet(&args);
        assert!(!run.ok(), "{args:?}");
        assert!(run.stderr.contains(needle), "{args:?}: {}", run.stderr);
    }
    // With no scorer it waits; --idle ends it with a count of nothing received.
    let run = gmmdet(&[
        "tail",
        "--service",
        &unique_service("idle"),
        "--idle",
        "0.2",
    ]);
    assert!(run.ok(), "{}", run.stderr);
    assert!(run.stdout.is_empty());
    assert!(
        run.stderr.contains("received 0 batches, lost 0"),
        "{}",
        run.stderr
    );
}

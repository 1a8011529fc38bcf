//! Processes dying: a detector SIGKILLed mid-stream, the scorer SIGKILLed and restarted.
//! One test in its own binary, so the node census below sees only its own processes.

use crate::common;

use std::process::{Command, Stdio};
use std::time::Duration;

use common::{sklearn_fixtures, unique_service, wait_until, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_core::Frame;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

/// Dead nodes in the domain left by the processes `pids` (other tests of this binary kill
/// processes of their own in the same domain, so the count is taken over this test's only).
fn dead_nodes_of(pids: &[i32]) -> usize {
    let mut dead = 0;
    Node::<ipc::Service>::list(gmmdet_ipc::Domain::get().unwrap().config(), |s| {
        if let NodeState::Dead(view) = s {
            let pid = view.id().pid::<ipc::Service>().map(|p| p.value());
            dead += pid.is_ok_and(|p| pids.contains(&p)) as usize;
        }
        CallbackProgression::Continue
    })
    .unwrap();
    dead
}

fn kill9(pid: rustix::process::Pid) {
    rustix::process::kill_process(pid, rustix::process::Signal::KILL).unwrap();
}

#[test]
fn dead_detectors_and_a_restarted_scorer_wedge_nothing() {
    let model = sklearn_fixtures().join("sk_k5.safetensors");
    let service = unique_service("crash");
    let serve = ServeProcess::start(&model, &service, &[]);
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();

    // Detector A: a separate process, killed mid-stream.
    let mut a = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args([
            "synthetic-detector",
            "--service",
            &service,
            "--classes",
            "6",
            "--rate",
            "500",
            "--detector-id",
            "1",
        ])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    assert!(
        wait_until(
            10.0,
            || matches!(sub.receive(), Ok(Some(b)) if b.header().detector_id == 1)
        ),
        "detector A's verdicts arrive"
    );
    kill9(rustix::process::Pid::from_child(&a));
    a.wait().unwrap();

    // Detector B carries on; every one of its frames is scored.
    let b = DetectorPublisher::new(&service, 2, Head::Softmax, 7, Qos::default()).unwrap();
    let logits = vec![5.0f32, -5.0, -5.0, -5.0, -5.0, -5.0, -5.0];
    let publish = |frame_id| {
        b.publish(&Frame {
            frame_id,
            capture_ns: monotonic_ns(),
            boxes: &[[0.0, 0.0, 1.0, 1.0]],
            scores: &[0.9],
            labels: &[0],
            logits: &logits,
        })
        .unwrap()
    };
    std::thread::sleep(Duration::from_millis(50));
    while sub.receive().unwrap().is_some() {} // A's last verdicts
    for f in 0..50 {
        publish(f);
        let got = (0..500)
            .find_map(|_| sub.wait(Duration::from_millis(20)).unwrap())
            .expect("verdict after A died");
        assert_eq!((got.header().detector_id, got.header().frame_id), (2, f));
    }

    // The scorer dies without cleanup; B keeps publishing into the void meanwhile.
    let first_scorer = {
        publish(50);
        let v = (0..500)
            .find_map(|_| sub.wait(Duration::from_millis(20)).unwrap())
            .unwrap();
        v.header().scorer_id
    };
    let mut dead = serve;
    let killed = [
        rustix::process::Pid::from_child(&a).as_raw_nonzero().get(),
        dead.pid().as_raw_nonzero().get(),
    ];
    kill9(dead.pid());
    dead.proc.child.wait().unwrap();
    for f in 51..60 {
        publish(f);
    }
    let left = dead_nodes_of(&killed);
    assert!(left >= 1, "the killed scorer left its node behind ({left})");

    // A new scorer cleans up the dead nodes and the stream resumes.
    let serve = ServeProcess::start(&model, &service, &[]);
    assert!(wait_until(10.0, || b.scorers() >= 1));
    assert_eq!(dead_nodes_of(&killed), 0, "no stale resources left");
    let mut resumed = None;
    for f in 60..70 {
        publish(f);
        let v = (0..500)
            .find_map(|_| sub.wait(Duration::from_millis(20)).unwrap())
            .expect("verdicts from the new scorer");
        assert_eq!(v.header().frame_id, f);
        resumed.get_or_insert(v.header().scorer_id);
    }
    assert_ne!(resumed.unwrap(), first_scorer);
    assert_eq!(sub.scorer_restarts(), 1);
    let totals = serve.stop();
    assert!(totals.contains("batches 10 "), "{totals}");
}

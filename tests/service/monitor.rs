//! `gmmdet monitor` as a real process beside a real `gmmdet serve`: its JSON lines add up to what
//! a subscriber of the test's own saw, per detector, with a gap and a restart counted.

use crate::common;

use std::collections::BTreeMap;
use std::io::BufRead;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use common::{gmmdet, unique_service, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_core::random_model;
use gmmdet_ipc::schema::CLASS_DISAGREES;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_toolkit::synthetic::{FrameArrays, World};
use rustix::process::{kill_process, Pid, Signal};
use serde_json::Value;

const DETECTIONS: usize = 5;
const INTERVAL: &str = "0.2";

/// A 6-class model (D = 7) thresholded at the median of synthetic detections' scores, so
/// about half of them are rejected.
fn model(dir: &std::path::Path, world: &mut World) -> std::path::PathBuf {
    let mut m = random_model(6, 3, 5);
    let mut scores: Vec<f64> = (0..40)
        .flat_map(|_| world.frame(DETECTIONS))
        .map(|d| {
            let x: Vec<f64> = d.logits.iter().map(|&v| v as f64).collect();
            m.max_log_likelihood(&x).0
        })
        .collect();
    scores.sort_by(f64::total_cmp);
    m.set_threshold(Some(scores[scores.len() / 2])).unwrap();
    let p = dir.join("m.safetensors");
    m.save(&p).unwrap();
    p
}

/// `gmmdet monitor --json` with its stdout lines arriving on a channel.
fn start_monitor(service: &str, extra: &[&str]) -> (Child, Receiver<String>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args(["monitor", "--service", service, "--json"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let out = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(out).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    (child, rx)
}

/// The child's exit status within `secs`; killed (and the test failed) otherwise.
fn exit_within(child: &mut Child, secs: u64) -> ExitStatus {
    let end = Instant::now() + Duration::from_secs(secs);
    while Instant::now() < end {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
    panic!("monitor still running after {secs} s");
}

/// What the test's own subscriber saw of one detector.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
struct Seen {
    frames: u64,
    detections: u64,
    rejected: u64,
    disagrees: u64,
}

/// Publishes frame `frame_id` and waits for its verdict, counting it into `seen`.
fn round_trip(
    det: &DetectorPublisher,
    sub: &mut VerdictSubscriber,
    frame: &FrameArrays,
    detector_id: u64,
    frame_id: u64,
    seen: &mut Seen,
) {
    assert_eq!(
        det.publish(&frame.frame(frame_id, monotonic_ns())).unwrap(),
        1
    );
    let end = Instant::now() + Duration::from_secs(10);
    while Instant::now() < end {
        let Some(b) = sub.wait(Duration::from_millis(50)).unwrap() else {
            continue;
        };
        let h = b.header();
        assert_eq!(
            (h.detector_id, h.frame_id),
            (detector_id, frame_id),
            "one frame in flight at a time"
        );
        let v = b.verdicts();
        seen.frames += 1;
        seen.detections += v.len() as u64;
        seen.rejected += v.iter().filter(|v| !v.accept()).count() as u64;
        seen.disagrees += v.iter().filter(|v| v.flags & CLASS_DISAGREES != 0).count() as u64;
        return;
    }
    panic!("no verdict for detector {detector_id} frame {frame_id}");
}

/// Detector `id` of a report's (or its totals') `detectors`.
fn detector(report: &Value, id: u64) -> Option<&Value> {
    report["detectors"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["detector_id"] == id)
}

fn sum(lines: &[Value], id: u64, field: &str) -> u64 {
    lines
        .iter()
        .filter_map(|l| detector(l, id))
        .map(|d| d[field].as_u64().unwrap())
        .sum()
}

#[test]
fn monitor_counts_two_detectors_with_a_gap_and_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut world = World::new(6, 3);
    let model_path = model(dir.path(), &mut world);
    let service = unique_service("monitor");
    let serve = ServeProcess::start(&model_path, &service, &[]);
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();

    // Long enough that every frame below is published and answered well before the last
    // interval ends, even on a loaded machine.
    const COUNT: usize = 25;
    let (mut monitor, lines) = start_monitor(
        &service,
        &["--interval", INTERVAL, "--count", &COUNT.to_string()],
    );
    // Its first line proves it subscribed: what is published from now on reaches it.
    let first = lines
        .recv_timeout(Duration::from_secs(30))
        .expect("monitor printed nothing");

    let dets: Vec<DetectorPublisher> = [1, 2]
        .map(|id| DetectorPublisher::new(&service, id, Head::Softmax, 7, Qos::default()).unwrap())
        .into();
    for d in &dets {
        assert!(d.wait_for_scorer(Duration::from_secs(10)));
    }
    // Detector 1 skips frame ids 10..14 (4 lost); detector 2 restarts from 0 after frame 7.
    const SKIPPED: u64 = 4;
    let ids: [Vec<u64>; 2] = [
        (0..10).chain(10 + SKIPPED..20).collect(),
        (0..8).chain(0..6).collect(),
    ];
    let mut seen = [Seen::default(); 2];
    for k in 0..ids[0].len().max(ids[1].len()) {
        for (i, det) in dets.iter().enumerate() {
            if let Some(&frame_id) = ids[i].get(k) {
                let frame = FrameArrays::new(&world.frame(DETECTIONS));
                round_trip(det, &mut sub, &frame, i as u64 + 1, frame_id, &mut seen[i]);
            }
        }
    }
    for s in &seen {
        assert!(s.rejected > 0 && s.rejected < s.detections, "{s:?}");
    }

    let status = exit_within(&mut monitor, 60);
    assert!(status.success(), "monitor exited with {status}");
    // Blocks until the reader thread has passed on every line (it ends at the pipe's EOF).
    let text: Vec<String> = std::iter::once(first).chain(lines.iter()).collect();
    assert_eq!(text.len(), COUNT, "one line per interval: {text:?}");
    let lines: Vec<Value> = text
        .iter()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    let last = lines.last().unwrap();
    assert!(
        detector(last, 1).unwrap()["frames"] == 0 && detector(last, 2).unwrap()["frames"] == 0,
        "publishing ended before the last interval: {last}"
    );
    let mut t = 0.0;
    for l in &lines {
        let (interval_s, now) = (l["interval_s"].as_f64().unwrap(), l["t"].as_f64().unwrap());
        assert!(interval_s > 0.0 && now > t, "{l}");
        t = now;
    }

    for (i, s) in seen.iter().enumerate() {
        let id = i as u64 + 1;
        assert_eq!(sum(&lines, id, "frames"), s.frames, "detector {id}");
        assert_eq!(sum(&lines, id, "detections"), s.detections, "detector {id}");
        assert_eq!(sum(&lines, id, "rejected"), s.rejected, "detector {id}");
        assert_eq!(
            sum(&lines, id, "class_disagrees"),
            s.disagrees,
            "detector {id}"
        );
        let total = detector(&last["totals"], id).unwrap();
        assert_eq!(total["frames"], s.frames);
        let rate = s.rejected as f64 / s.detections as f64;
        assert_eq!(total["reject_rate"].as_f64(), Some(rate), "detector {id}");
        let disagree = s.disagrees as f64 / s.detections as f64;
        assert_eq!(total["class_disagrees_fraction"].as_f64(), Some(disagree));
        // Every interval's rate is its own detections' fraction.
        for l in &lines {
            let d = detector(l, id);
            let Some(d) = d.filter(|d| d["frames"].as_u64() > Some(0)) else {
                continue;
            };
            let (r, n) = (
                d["rejected"].as_u64().unwrap(),
                d["detections"].as_u64().unwrap(),
            );
            assert_eq!(d["reject_rate"].as_f64(), Some(r as f64 / n as f64), "{d}");
            let lat = &d["latency_us"];
            let (p50, p99) = (lat["p50"].as_f64().unwrap(), lat["p99"].as_f64().unwrap());
            assert!(p50 > 0.0 && p50 <= p99, "{d}");
            let fps = d["frames_per_s"].as_f64().unwrap();
            let expect = d["frames"].as_f64().unwrap() / l["interval_s"].as_f64().unwrap();
            assert!((fps - expect).abs() <= 1e-9 * expect, "{d}");
        }
    }
    let lost: BTreeMap<u64, u64> = [1, 2].map(|id| (id, sum(&lines, id, "lost"))).into();
    let restarts: BTreeMap<u64, u64> = [1, 2].map(|id| (id, sum(&lines, id, "restarts"))).into();
    assert_eq!(lost, [(1, SKIPPED), (2, 0)].into());
    assert_eq!(restarts, [(1, 0), (2, 1)].into());
    assert_eq!(detector(&last["totals"], 1).unwrap()["lost"], SKIPPED);
    assert_eq!(detector(&last["totals"], 2).unwrap()["restarts"], 1);
    // One scorer throughout, nothing lost on the verdict leg.
    for l in &lines {
        assert_eq!(l["scorer_restarts"], 0, "{l}");
        assert_eq!(l["lost_batches"], 0, "{l}");
    }
    assert_eq!(last["totals"]["scorer_restarts"], 0);
    assert_eq!(last["totals"]["lost_batches"], 0);
    assert_eq!(sub.lost(), SKIPPED, "the library's subscriber agrees");
    serve.stop();
}

#[test]
fn sigterm_and_sigint_stop_monitor_with_exit_0() {
    for sig in [Signal::TERM, Signal::INT] {
        let service = unique_service("monitor-signal");
        // No scorer needed: the monitor opens the verdict service itself.
        let (mut monitor, lines) = start_monitor(&service, &["--interval", "0.05"]);
        // A line means its handlers are installed (the subscriber installs them first).
        let line = lines
            .recv_timeout(Duration::from_secs(30))
            .expect("monitor printed nothing");
        let v: Value = serde_json::from_str(&line).unwrap();
        assert_eq!(v["detectors"], Value::Array(vec![]), "{line}");
        kill_process(Pid::from_child(&monitor), sig).unwrap();
        let status = exit_within(&mut monitor, 10);
        assert!(status.success(), "{sig:?}: monitor exited with {status}");
    }
}

#[test]
fn bad_flags_are_clear_errors() {
    for (arg, says) in [
        ("--interval=0", "0 is not in [0.01, 86400]"),
        ("--interval=nan", "nan is not a finite number"),
        ("--interval=inf", "inf is not a finite number"),
        ("--interval=-1", "-1 is not in [0.01, 86400]"),
        ("--interval=x", "\"x\" is not a number"),
        ("--count=0", "0 is not in 1..=1000000000"),
        ("--count=-3", "invalid digit"),
        ("--buffer=0", "0 is not in 1..=256"),
    ] {
        let r = gmmdet(&["monitor", "--service", "never-opened", arg]);
        let flag = arg.split('=').next().unwrap();
        assert_eq!(r.code, 2, "monitor {arg}: {}", r.stderr);
        assert!(
            r.stderr.contains(flag) && r.stderr.contains(says),
            "monitor {arg}: {}",
            r.stderr
        );
    }
}

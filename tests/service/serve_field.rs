//! `gmmdet serve` as a sidecar meets it in the field: every signal, a second scorer, a standby
//! taking over, a closed stdout, absurd flags; and the loss count that must balance exactly
//! across scorer and detector restarts.

use crate::common;

use std::io::BufRead;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use common::{gmmdet, round_trip, sklearn_fixtures, unique_service, wait_until, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_ipc::{DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_testkit::{Child as Proc, Ready, Stderr};
use rustix::process::{kill_process, Pid, Signal};

fn model() -> std::path::PathBuf {
    sklearn_fixtures().join("sk_k5.safetensors")
}

fn signal(child: &Child, sig: Signal) {
    kill_process(Pid::from_child(child), sig).unwrap();
}

/// A signal by number (rustix names no real-time signal).
fn raw_signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) with a child's pid and a signal number has no memory effects here.
    let r = unsafe { libc::kill(child.id() as i32, sig) };
    assert_eq!(r, 0, "kill {sig}: {}", std::io::Error::last_os_error());
}

/// A `gmmdet serve` child of `model` whose first line is not necessarily `ready:` (a standby).
fn spawn_serve(model: &std::path::Path, service: &str, extra: &[&str]) -> Proc {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_gmmdet"));
    cmd.arg("serve")
        .arg("--model")
        .arg(model)
        .args(["--service", service])
        .args(extra)
        .stderr(Stdio::null());
    Proc::spawn(
        &mut cmd,
        Stderr::AsSet,
        format!("gmmdet serve {service} {extra:?}"),
    )
    .unwrap()
}

fn next_line(p: &Proc) -> String {
    p.stdout
        .recv_timeout(Duration::from_secs(20))
        .unwrap_or_else(|_| panic!("{}: no line", p.what()))
}

#[test]
fn only_sigint_and_sigterm_stop_the_scorer_in_every_wait_mode() {
    for wait in ["event", "spin", "adaptive"] {
        let service = unique_service(&format!("signals-{wait}"));
        let serve = ServeProcess::start(&model(), &service, &["--wait", wait]);
        let det = DetectorPublisher::new(&service, 1, Head::Softmax, 7, Qos::default()).unwrap();
        let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
        assert!(wait_until(10.0, || det.scorers() > 0));
        let mut frame = 0;
        let others = [
            vec![Signal::USR1],
            vec![Signal::USR2],
            vec![Signal::QUIT],
            vec![Signal::PROF],
            vec![Signal::HUP],
            vec![Signal::WINCH],
            vec![Signal::URG],
            vec![Signal::TSTP, Signal::CONT],
            vec![Signal::STOP, Signal::CONT],
            vec![Signal::TTIN, Signal::TTOU, Signal::CONT],
        ];
        for signals in others {
            for s in &signals {
                signal(&serve.proc.child, *s);
                std::thread::sleep(Duration::from_millis(30));
            }
            assert!(
                round_trip(&det, &mut sub, frame),
                "{wait}: serving after {signals:?}"
            );
            frame += 1;
        }
        // Every other signal whose default action would end it (crates/gmmdet-ipc/src/signals.rs says why each
        // is ignored), the real-time ones too.
        let raw = [
            libc::SIGALRM,
            libc::SIGVTALRM,
            libc::SIGPWR,
            libc::SIGXCPU,
            libc::SIGXFSZ,
            libc::SIGSYS,
            libc::SIGTRAP,
            libc::SIGSTKFLT,
            libc::SIGIO,
            libc::SIGPIPE,
            libc::SIGRTMIN(),
            libc::SIGRTMIN() + 7,
            libc::SIGRTMAX(),
        ];
        for sig in raw {
            raw_signal(&serve.proc.child, sig);
            std::thread::sleep(Duration::from_millis(30));
            assert!(
                round_trip(&det, &mut sub, frame),
                "{wait}: serving after signal {sig}"
            );
            frame += 1;
        }
        let stderr = serve.stderr();
        assert!(
            stderr.contains("SIGHUP"),
            "{wait}: SIGHUP is logged: {stderr}"
        );
        let totals = serve.stop(); // SIGTERM: exit 0 and the totals line
        assert!(totals.contains(&format!("batches {frame} ")), "{totals}");
    }
    // SIGINT stops it too, and SIGTERM right after SIGCONT is not lost.
    for wait in ["event", "adaptive"] {
        for last in [vec![Signal::INT], vec![Signal::TERM, Signal::CONT]] {
            let service = unique_service("signals-int");
            let mut serve = ServeProcess::start(&model(), &service, &["--wait", wait]);
            for s in &last {
                signal(&serve.proc.child, *s);
            }
            let status = serve.proc.child.wait().unwrap();
            assert!(status.success(), "{wait} {last:?}: {status}");
            let line = serve
                .proc
                .stdout
                .recv_timeout(Duration::from_secs(5))
                .unwrap();
            assert!(line.starts_with("stopped:"), "{line}");
        }
    }
}

/// A stop requested while an adaptive scorer spins over a due frame (the detector paced it,
/// then stopped sending) ends it as promptly as a sleeping one.
#[test]
fn an_adaptive_scorer_stops_while_it_expects_a_frame() {
    let service = unique_service("signals-adaptive-due");
    let serve = ServeProcess::start(&model(), &service, &["--wait", "adaptive"]);
    let det = DetectorPublisher::new(&service, 1, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(wait_until(10.0, || det.scorers() > 0));
    let start = std::time::Instant::now();
    for frame in 0..20u64 {
        let due = start + Duration::from_millis(10 * frame);
        std::thread::sleep(due.saturating_duration_since(std::time::Instant::now()));
        assert!(round_trip(&det, &mut sub, frame));
    }
    // The next frame would be due now: the scorer is awake, spinning, when SIGTERM lands.
    std::thread::sleep(
        (start + Duration::from_millis(200) - Duration::from_micros(100))
            .saturating_duration_since(std::time::Instant::now()),
    );
    let t = std::time::Instant::now();
    let totals = serve.stop();
    assert!(totals.contains("batches 20 "), "{totals}");
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
}

/// The verdicts of `frames` (detection counts), published at the offsets given (ms from the
/// start), by a scorer started with `wait`: each frame's records, as bits.
fn verdicts_at_times(wait: &str, frames: &[(u64, usize)]) -> Vec<Vec<[u32; 4]>> {
    let qos = Qos {
        buffer: 64,
        ..Qos::default()
    };
    let service = unique_service(&format!("uneven-{wait}"));
    let serve = ServeProcess::start(&model(), &service, &["--wait", wait, "--buffer", "64"]);
    let det = DetectorPublisher::new(&service, 1, Head::Softmax, 7, qos).unwrap();
    let mut sub = VerdictSubscriber::new(&service, qos).unwrap();
    assert!(wait_until(10.0, || det.scorers() > 0 && sub.scorers() > 0));
    let start = std::time::Instant::now();
    let mut out = Vec::new();
    for (id, &(at_ms, n)) in frames.iter().enumerate() {
        let due = start + Duration::from_millis(at_ms);
        std::thread::sleep(due.saturating_duration_since(std::time::Instant::now()));
        let f = uneven_frame(id as u64, n);
        det.publish(&f.frame(id as u64, gmmdet_ipc::monotonic_ns()))
            .unwrap();
        // Bursts: collect what has come without waiting, the rest at the end.
        while let Some(b) = sub.receive().unwrap() {
            assert_eq!(b.header().frame_id, out.len() as u64, "in order");
            out.push(records(&b));
        }
    }
    while out.len() < frames.len() {
        let b = sub
            .wait(Duration::from_secs(10))
            .unwrap()
            .expect("every frame answered");
        assert_eq!(b.header().frame_id, out.len() as u64, "in order");
        out.push(records(&b));
    }
    assert_eq!(sub.lost(), 0, "{wait}");
    let totals = serve.stop();
    assert!(
        totals.contains(&format!("batches {} ", frames.len())),
        "{totals}"
    );
    out
}

fn records(b: &gmmdet_ipc::VerdictBatch) -> Vec<[u32; 4]> {
    b.verdicts()
        .iter()
        .map(|v| {
            [
                v.max_log_likelihood.to_bits(),
                v.best_class,
                v.predicted_class,
                v.flags,
            ]
        })
        .collect()
}

/// Frame `id` of `n` detections, its logits a function of the id (D = 7).
fn uneven_frame(id: u64, n: usize) -> gmmdet_toolkit::synthetic::FrameArrays {
    gmmdet_toolkit::synthetic::FrameArrays {
        boxes: vec![[0.0, 0.0, 1.0, 1.0]; n],
        scores: vec![0.9; n],
        labels: (0..n as u32).map(|i| i % 6).collect(),
        logits: (0..n * 7)
            .map(|i| {
                let x = (i as u64 * 2654435761 + id * 40503) % 1000;
                x as f32 / 100.0 - 5.0
            })
            .collect(),
    }
}

#[test]
fn adaptive_waiting_answers_an_uneven_detector_exactly_as_event_waiting_does() {
    // Steady at 100 Hz (the scorer paces it), then bursts of five back to back between
    // pauses, a steady 30 Hz, a skipped frame and one late, and a last stretch at 200 Hz; the
    // frames' sizes vary from 1 to 40 detections.
    let mut times = Vec::new();
    let mut t = 0;
    let mut at = |times: &mut Vec<u64>, dt: u64| {
        t += dt;
        times.push(t);
    };
    (0..30).for_each(|_| at(&mut times, 10));
    for pause in [50, 5, 80, 20] {
        at(&mut times, pause);
        (0..4).for_each(|_| at(&mut times, 0));
    }
    (0..15).for_each(|_| at(&mut times, 33));
    at(&mut times, 66);
    at(&mut times, 40);
    (0..5).for_each(|_| at(&mut times, 26));
    (0..30).for_each(|_| at(&mut times, 5));
    let frames: Vec<(u64, usize)> = times
        .iter()
        .enumerate()
        .map(|(i, &t)| (t, 1 + (i * 7) % 40))
        .collect();
    let event = verdicts_at_times("event", &frames);
    let adaptive = verdicts_at_times("adaptive", &frames);
    assert_eq!(event.len(), frames.len());
    for (i, (e, a)) in event.iter().zip(&adaptive).enumerate() {
        assert_eq!(e.len(), frames[i].1, "frame {i}");
        assert_eq!(e, a, "frame {i}: adaptive's verdicts differ from event's");
    }
}

#[test]
fn a_second_scorer_is_refused_naming_the_live_one() {
    let service = unique_service("exclusive");
    let first = ServeProcess::start(&model(), &service, &[]);
    let second = gmmdet(&[
        "serve",
        "--model",
        model().to_str().unwrap(),
        "--service",
        &service,
    ]);
    assert_eq!(second.code, 1, "{}", second.stderr);
    let pid = first.proc.child.id().to_string();
    assert!(
        second.stderr.contains(&service) && second.stderr.contains(&format!("pid {pid}")),
        "{}",
        second.stderr
    );
    // The first goes on serving, alone: one verdict batch per frame.
    let det = DetectorPublisher::new(&service, 1, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    for f in 0..20 {
        assert!(round_trip(&det, &mut sub, f));
    }
    std::thread::sleep(Duration::from_millis(100));
    assert!(sub.receive().unwrap().is_none(), "one answer per frame");
    assert_eq!(sub.scorers(), 1);
    first.stop();
}

#[test]
fn a_standby_takes_over_when_the_live_scorer_is_killed() {
    let service = unique_service("standby");
    let first = ServeProcess::start(&model(), &service, &[]);
    let mut standby = spawn_serve(&model(), &service, &["--standby"]);
    let line = next_line(&standby);
    assert!(
        line.starts_with("standby:") && line.contains(&first.proc.child.id().to_string()),
        "{line}"
    );
    let det = DetectorPublisher::new(&service, 1, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(round_trip(&det, &mut sub, 0));
    assert!(round_trip(&det, &mut sub, 1));
    signal(&first.proc.child, Signal::KILL);
    let line = next_line(&standby);
    assert!(Ready::parse(&line).is_some(), "{line}");
    let mut f = 2;
    assert!(
        (0..50).any(|_| {
            f += 1;
            round_trip(&det, &mut sub, f)
        }),
        "the standby answers"
    );
    assert_eq!(sub.scorer_restarts(), 1);
    assert!(standby.end(Signal::TERM).unwrap().success());
    // And a scorer whose predecessor died starts cleanly without --standby.
    let again = ServeProcess::start(&model(), &service, &[]);
    assert!(round_trip(&det, &mut sub, 1000));
    again.stop();
}

#[test]
fn a_standby_stopped_before_taking_over_exits_cleanly() {
    let service = unique_service("standby-stop");
    let first = ServeProcess::start(&model(), &service, &[]);
    let mut standby = spawn_serve(&model(), &service, &["--standby"]);
    assert!(next_line(&standby).starts_with("standby:"));
    assert!(standby.end(Signal::TERM).unwrap().success());
    first.stop();
}

#[test]
fn a_closed_stdout_does_not_lose_the_totals() {
    let service = unique_service("epipe");
    let mut child = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args([
            "serve",
            "--model",
            model().to_str().unwrap(),
            "--service",
            &service,
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut first = String::new();
    out.read_line(&mut first).unwrap();
    assert!(Ready::parse(&first).is_some(), "{first}");
    // `serve | head -1`. Another test thread forking at this moment holds a copy of the read end
    // until its child execs (pipes are close-on-exec, not close-on-fork), and a write then still
    // succeeds. Such copies last well under a millisecond: after the pause the pipe is closed.
    drop(out);
    std::thread::sleep(Duration::from_millis(300));
    signal(&child, Signal::TERM);
    let done = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "{:?}: {stderr}", done.status);
    assert!(stderr.contains("stopped: batches 0"), "{stderr}");
    assert!(
        !stderr.contains("panic") && !stderr.contains("internal error"),
        "{stderr}"
    );
}

#[test]
fn absurd_flags_are_usage_errors_not_panics() {
    let m = model();
    let m = m.to_str().unwrap();
    let serve = |flag: &str, value: &str| {
        gmmdet(&[
            "serve",
            "--model",
            m,
            "--service",
            "never-opened",
            flag,
            value,
        ])
    };
    for (flag, value) in [
        ("--report-every", "inf"),
        ("--report-every", "NaN"),
        ("--report-every", "0"),
        ("--max-detectors", "0"),
        ("--max-subscribers", "0"),
        ("--max-detectors", "100000"),
        ("--buffer", "100000000"),
        ("--buffer", "0"),
        ("--second-core-from", "0"),
    ] {
        let r = serve(flag, value);
        assert_eq!(r.code, 2, "serve {flag} {value}: {}", r.stderr);
        assert!(
            r.stderr.contains(flag),
            "serve {flag} {value}: {}",
            r.stderr
        );
    }
    for cmd in ["demo", "synthetic-detector"] {
        for (flag, value) in [
            ("--rate", "1e-320"),
            ("--rate", "inf"),
            ("--detections", "0"),
        ] {
            let r = gmmdet(&[cmd, flag, value]);
            assert_eq!(r.code, 2, "{cmd} {flag} {value}: {}", r.stderr);
            assert!(
                r.stderr.contains(flag),
                "{cmd} {flag} {value}: {}",
                r.stderr
            );
        }
    }
}

/// A `gmmdet synthetic-detector` process; its last line says how many it published. 2000
/// frames/s each: the scorer's input queue still overflows while it restarts, but the machine's
/// two cores leave the subscribers time to drain theirs (a starved subscriber drops batches on
/// the verdict leg, and one dropped after a detector's last frame is seen by no frame gap).
struct Detector {
    proc: Proc,
}

impl Detector {
    fn start(service: &str, id: u64) -> Self {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_gmmdet"));
        cmd.args(["synthetic-detector", "--service", service, "--classes", "6"])
            .args(["--detections", "4", "--rate", "2000"])
            .args(["--detector-id", &id.to_string()]);
        let mut proc = Proc::spawn(&mut cmd, Stderr::AsSet, format!("detector {id}")).unwrap();
        proc.wait_ready(Duration::from_secs(20)).unwrap();
        Self { proc }
    }

    /// SIGTERM; returns the frames it published.
    fn stop(mut self) -> u64 {
        assert!(self.proc.end(Signal::TERM).unwrap().success());
        let line = next_line(&self.proc);
        line.strip_prefix("published ")
            .and_then(|s| s.strip_suffix(" frames"))
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("{line}"))
    }
}

#[derive(Default)]
struct Tally {
    received: AtomicU64,
    lost: AtomicU64,
    lost_batches: AtomicU64,
    scorer_restarts: AtomicU64,
    detector_restarts: AtomicU64,
}

#[test]
fn every_published_frame_is_answered_or_counted_lost_across_restarts() {
    let service = unique_service("balance");
    // Deep queues: a batch dropped from a full queue is counted by the next frame of its
    // detector, except the last frames before detector 2's restart (docs/schema.md: a gap just
    // before a restart to a lower id is one no subscriber can count). On a loaded machine a
    // 16-deep queue overflowed at that moment now and then; what this test measures is the
    // scorer's downtime, counted by detector 1's gaps.
    let deep = ["--buffer", "256"];
    let mut serve = ServeProcess::start(&model(), &service, &deep);
    let stop = Arc::new(AtomicBool::new(false));
    let tallies: Vec<Arc<Tally>> = (0..3).map(|_| Arc::default()).collect();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let subscribers: Vec<_> = tallies
        .iter()
        .map(|t| {
            let (t, stop, service, ready) =
                (t.clone(), stop.clone(), service.clone(), ready_tx.clone());
            std::thread::spawn(move || {
                let qos = Qos {
                    buffer: 256,
                    ..Qos::default()
                };
                let mut sub = VerdictSubscriber::new(&service, qos).unwrap();
                ready.send(()).unwrap();
                while !stop.load(Ordering::Relaxed) {
                    if sub.wait(Duration::from_millis(20)).unwrap().is_some() {
                        t.received.fetch_add(1, Ordering::Relaxed);
                    }
                    t.lost.store(sub.lost(), Ordering::Relaxed);
                    t.lost_batches.store(sub.lost_batches(), Ordering::Relaxed);
                    t.scorer_restarts
                        .store(sub.scorer_restarts(), Ordering::Relaxed);
                    t.detector_restarts
                        .store(sub.detector_restarts(), Ordering::Relaxed);
                }
            })
        })
        .collect();
    for _ in 0..3 {
        ready_rx.recv_timeout(Duration::from_secs(10)).unwrap();
    }
    let received = || tallies[0].received.load(Ordering::Relaxed);
    let d1 = Detector::start(&service, 1);
    let mut d2 = Detector::start(&service, 2);
    let mut published = 0;
    for round in 0..2 {
        let before = received();
        assert!(
            wait_until(20.0, || received() > before + 500),
            "round {round} flows"
        );
        signal(&serve.proc.child, Signal::KILL);
        serve.proc.child.wait().unwrap();
        std::thread::sleep(Duration::from_millis(100)); // frames published to no scorer
        serve = ServeProcess::start(&model(), &service, &deep);
        if round == 0 {
            let before = received();
            assert!(wait_until(20.0, || received() > before + 500));
            published += d2.stop(); // its ids start again at 0: a restart, not a gap
            d2 = Detector::start(&service, 2);
        }
    }
    let before = received();
    assert!(wait_until(20.0, || received() > before + 500));
    published += d1.stop() + d2.stop();
    let balanced = |t: &Tally| {
        t.received.load(Ordering::Relaxed) + t.lost.load(Ordering::Relaxed) == published
    };
    wait_until(20.0, || tallies.iter().all(|t| balanced(t)));
    stop.store(true, Ordering::Relaxed);
    for s in subscribers {
        s.join().unwrap();
    }
    serve.stop();
    for (i, t) in tallies.iter().enumerate() {
        let (r, l) = (
            t.received.load(Ordering::Relaxed),
            t.lost.load(Ordering::Relaxed),
        );
        let verdict_leg = t.lost_batches.load(Ordering::Relaxed);
        assert_eq!(
            r + l,
            published,
            "subscriber {i}: {r} received + {l} lost ({verdict_leg} on the verdict leg)"
        );
        assert!(l > 0, "subscriber {i}: the scorer's downtime lost frames");
        assert_eq!(
            t.scorer_restarts.load(Ordering::Relaxed),
            2,
            "subscriber {i}"
        );
        assert_eq!(
            t.detector_restarts.load(Ordering::Relaxed),
            1,
            "subscriber {i}"
        );
    }
}

#[test]
fn frame_ids_at_the_extremes_neither_wrap_nor_stop_the_scorer() {
    let service = unique_service("extremes");
    let serve = ServeProcess::start(&model(), &service, &[]);
    let det = DetectorPublisher::new(&service, 1, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(wait_until(10.0, || det.scorers() > 0));
    for f in [0, u64::MAX, 0, u64::MAX, 5, 4] {
        assert!(round_trip(&det, &mut sub, f), "frame {f}");
    }
    assert_eq!(sub.lost(), u64::MAX, "saturates");
    assert_eq!(sub.detector_restarts(), 3);
    let totals = serve.stop();
    assert!(totals.contains("detector restarts 3"), "{totals}");
    assert!(
        totals.contains(&format!("input gaps {}", u64::MAX)),
        "{totals}"
    );
}

#[test]
fn every_command_survives_a_closed_stdout() {
    let m = model();
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader); // every write to stdout now fails with EPIPE
    let done = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args(["inspect", m.to_str().unwrap()])
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "{:?}: {stderr}", done.status);
    assert!(
        stderr.contains("class"),
        "the report went to stderr: {stderr}"
    );
    assert!(!stderr.contains("internal error"), "{stderr}");
}

/// The scorer lock file of `service` in this process's domain.
fn lock_file(service: &str) -> std::path::PathBuf {
    let domain = gmmdet_ipc::Domain::get().unwrap();
    let readable: String = service
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    let found = std::fs::read_dir(domain.root())
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.contains(&format!("gmmdet_{readable}_")) && n.ends_with(".scorer.lock")
        });
    found.expect("the scorer's lock file")
}

/// Verdict batches received within `quiet` of the last one.
fn drain(sub: &mut VerdictSubscriber, quiet: Duration) -> Vec<u64> {
    let mut frames = vec![];
    while let Some(b) = sub.wait(quiet).unwrap() {
        frames.push(b.header().frame_id);
    }
    frames
}

/// A tmp cleaner (or a logout) removes the live scorer's lock file: neither a waiting standby
/// nor a new scorer goes live beside it (one verdict batch per frame), the live one makes its
/// file again, and the standby still takes over when it dies.
#[test]
fn a_removed_lock_file_never_gives_a_service_two_scorers() {
    let service = unique_service("unlocked");
    let first = ServeProcess::start(&model(), &service, &[]);
    let mut standby = spawn_serve(&model(), &service, &["--standby"]);
    assert!(next_line(&standby).starts_with("standby:"));
    let lock = lock_file(&service);
    std::fs::remove_file(&lock).unwrap();
    std::thread::sleep(Duration::from_millis(1500)); // the standby polls every 50 ms
    let det = DetectorPublisher::new(&service, 1, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    for f in 0..10 {
        assert!(round_trip(&det, &mut sub, f));
    }
    assert!(
        drain(&mut sub, Duration::from_millis(300)).is_empty(),
        "one answer per frame"
    );
    assert_eq!(sub.scorers(), 1);
    assert!(
        standby.stdout.try_recv().is_err(),
        "the standby did not go live beside the scorer"
    );
    // A new scorer without --standby is refused too.
    let third = gmmdet(&[
        "serve",
        "--model",
        model().to_str().unwrap(),
        "--service",
        &service,
    ]);
    assert_eq!(third.code, 1, "{}", third.stderr);
    assert!(
        third.stderr.contains("already has a live scorer"),
        "{}",
        third.stderr
    );
    assert!(lock.exists(), "the lock file is there again");
    // The live one dies: the standby takes over, alone.
    signal(&first.proc.child, Signal::KILL);
    assert!(Ready::parse(&next_line(&standby)).is_some());
    let mut f = 10;
    assert!(
        (0..50).any(|_| {
            f += 1;
            round_trip(&det, &mut sub, f)
        }),
        "the standby answers"
    );
    assert_eq!(sub.scorers(), 1);
    assert!(standby.end(Signal::TERM).unwrap().success());
}

/// After `gmmdet reload --model m2` the primary is killed: the standby, started with m1, takes
/// over serving m2, the model the primary served, and says so.
#[test]
fn a_standby_takes_over_with_the_model_the_primary_served() {
    let dir = tempfile::tempdir().unwrap();
    let m1 = dir.path().join("m1.safetensors");
    let m2 = dir.path().join("m2.safetensors");
    gmmdet_core::random_model(6, 3, 1).save(&m1).unwrap();
    gmmdet_core::random_model(6, 3, 2).save(&m2).unwrap();
    let id = |p: &std::path::Path| gmmdet_ipc::schema::fnv1a(&std::fs::read(p).unwrap());
    let service = unique_service("failover-model");
    let first = ServeProcess::start(&m1, &service, &[]);
    let mut standby = spawn_serve(&m1, &service, &["--standby"]);
    assert!(next_line(&standby).starts_with("standby:"));
    let r = gmmdet(&[
        "reload",
        "--service",
        &service,
        "--model",
        m2.to_str().unwrap(),
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let det = DetectorPublisher::new(&service, 1, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(round_trip(&det, &mut sub, 0));
    signal(&first.proc.child, Signal::KILL);
    let said = next_line(&standby);
    assert!(
        said.starts_with("standby: taking over with") && said.contains("m2.safetensors"),
        "{said}"
    );
    assert!(Ready::parse(&next_line(&standby)).is_some());
    let mut f = 0;
    let model_id = (0..50).find_map(|_| {
        f += 1;
        common::publish_one(&det, f);
        sub.wait(Duration::from_millis(200))
            .unwrap()
            .map(|b| b.header().model_id)
    });
    assert_eq!(model_id, Some(id(&m2)), "m2 serves (m1 is {:x})", id(&m1));
    assert!(standby.end(Signal::TERM).unwrap().success());
}

/// The `ready:` line a supervisor reads says the threshold as a number, or that there is none
/// (not Rust's `Some(..)`).
#[test]
fn the_ready_line_says_the_threshold_plainly() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = gmmdet_core::random_model(6, 3, 5);
    let none = dir.path().join("none.safetensors");
    m.save(&none).unwrap();
    m.set_threshold(Some(-7.25)).unwrap();
    let set = dir.path().join("set.safetensors");
    m.save(&set).unwrap();
    for (path, want) in [(&none, "threshold none"), (&set, "threshold -7.25)")] {
        let serve = ServeProcess::start(path, &unique_service("ready-threshold"), &[]);
        let line = serve.ready.line().to_string();
        assert!(line.contains(want) && !line.contains("Some("), "{line}");
        serve.stop();
    }
}

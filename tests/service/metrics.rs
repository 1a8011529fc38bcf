//! `serve --metrics` against a real scorer, scraped during load and read with a real parser
//! (the Python prometheus_client's text parser): its counters equal the run's, its histogram
//! counts every batch, its info metric names the model, and nothing listens without the flag.

use crate::common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use common::{unique_service, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_core::random_model;
use gmmdet_ipc::schema::fnv1a;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_toolkit::synthetic::{FrameArrays, World};
use serde_json::Value;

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

/// `GET path` over a plain socket: (status code, content type, body).
fn get(addr: &str, path: &str) -> (u16, String, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).unwrap();
    let (head, body) = raw.split_once("\r\n\r\n").unwrap();
    let code = head.split(' ').nth(1).unwrap().parse().unwrap();
    let ctype = head
        .lines()
        .find_map(|l| l.strip_prefix("Content-Type: "))
        .unwrap_or("")
        .to_string();
    (code, ctype, body.to_string())
}

/// The exposition parsed by prometheus_client: {sample name: [(labels, value)]}.
fn parse(text: &str) -> Value {
    const PROGRAM: &str = r#"
import json, sys
from prometheus_client.parser import text_string_to_metric_families
out = {}
for family in text_string_to_metric_families(sys.stdin.read()):
    for s in family.samples:
        out.setdefault(s.name, []).append([s.labels, s.value])
    out.setdefault("__types__", {})[family.name] = family.type
print(json.dumps(out))
"#;
    let mut child = Command::new(python())
        .args(["-c", PROGRAM])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let o = child.wait_with_output().unwrap();
    assert!(
        o.status.success(),
        "the parser refused it: {}\n{text}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn value(m: &Value, name: &str) -> f64 {
    m[name][0][1]
        .as_f64()
        .unwrap_or_else(|| panic!("no {name} in {m}"))
}

/// The address in serve's ready line.
fn metrics_addr(ready: &gmmdet_testkit::Ready) -> String {
    ready
        .metrics_addr()
        .unwrap_or_else(|| panic!("ready line names no metrics address: {}", ready.line()))
        .to_string()
}

#[test]
fn scraped_during_load_the_counters_match_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    random_model(6, 3, 1).save(&model).unwrap();
    let id = format!("{:016x}", fnv1a(&std::fs::read(&model).unwrap()));
    let service = unique_service("metrics");
    let serve = ServeProcess::start(&model, &service, &["--metrics", "127.0.0.1:0"]);
    let addr = metrics_addr(&serve.ready);

    let det = DetectorPublisher::new(&service, 3, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(det.wait_for_scorer(Duration::from_secs(10)));
    let mut world = World::new(6, 5);
    let (frames, per_frame) = (400u64, 5u64);
    let mut last_batches = 0.0;
    let mut rejected = 0u64;
    for f in 0..frames {
        let a = FrameArrays::new(&world.frame(per_frame as usize));
        det.publish(&a.frame(f, monotonic_ns())).unwrap();
        let b = loop {
            if let Some(b) = sub.wait(Duration::from_secs(5)).unwrap() {
                break b;
            }
        };
        rejected += b.header().num_rejected as u64;
        if f % 50 == 0 {
            // Mid-run: a valid exposition whose counters never run ahead of the run.
            let m = parse(&get(&addr, "/metrics").2);
            let batches = value(&m, "gmmdet_batches_total");
            assert!(batches >= last_batches && batches <= (f + 1) as f64);
            last_batches = batches;
        }
    }
    let (code, ctype, body) = get(&addr, "/metrics");
    assert_eq!(code, 200);
    assert!(ctype.starts_with("text/plain; version=0.0.4"), "{ctype}");
    let m = parse(&body);
    assert_eq!(value(&m, "gmmdet_batches_total"), frames as f64);
    assert_eq!(
        value(&m, "gmmdet_detections_total"),
        (frames * per_frame) as f64
    );
    assert_eq!(value(&m, "gmmdet_rejected_total"), rejected as f64);
    for zero in [
        "gmmdet_invalid_total",
        "gmmdet_mismatched_batches_total",
        "gmmdet_input_gaps_total",
        "gmmdet_unheard_total",
        "gmmdet_reloads_total",
    ] {
        assert_eq!(value(&m, zero), 0.0, "{zero}");
    }
    let types = &m["__types__"];
    assert_eq!(types["gmmdet_batches"], "counter");
    assert_eq!(types["gmmdet_scoring_latency_seconds"], "histogram");
    // The histogram counts every batch; its buckets are cumulative up to +Inf.
    assert_eq!(
        value(&m, "gmmdet_scoring_latency_seconds_count"),
        frames as f64
    );
    let buckets = m["gmmdet_scoring_latency_seconds_bucket"]
        .as_array()
        .unwrap();
    let counts: Vec<f64> = buckets.iter().map(|b| b[1].as_f64().unwrap()).collect();
    assert!(counts.windows(2).all(|w| w[0] <= w[1]));
    assert_eq!(buckets.last().unwrap()[0]["le"], "+Inf");
    assert_eq!(*counts.last().unwrap(), frames as f64);
    assert_eq!(counts.len(), 15, "14 bounds and +Inf");
    assert!(value(&m, "gmmdet_scoring_latency_seconds_sum") > 0.0);
    // The info metric names the model served.
    let info = &m["gmmdet_model_info"][0];
    assert_eq!(info[0]["model_id"], id.as_str());
    assert_eq!(info[0]["service"], service.as_str());
    assert_eq!(info[1], 1.0);

    // Other paths and methods are refused, and the scorer goes on.
    assert_eq!(get(&addr, "/").0, 404);
    drop((det, sub));
    let totals = serve.stop();
    assert!(totals.contains(&format!("batches {frames} ")), "{totals}");
    assert!(
        TcpStream::connect(&addr).is_err(),
        "the port is closed when serve stops"
    );
}

#[test]
fn a_port_in_use_is_a_clear_error_before_ready() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    random_model(6, 3, 1).save(&model).unwrap();
    let service = unique_service("metrics-busy");
    for (arg, says) in [(addr.as_str(), "--metrics"), ("nonsense", "nonsense")] {
        let o = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
            .args([
                "serve",
                "--model",
                model.to_str().unwrap(),
                "--service",
                &service,
            ])
            .args(["--metrics", arg])
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(1), "{o:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says) && err.contains(arg), "{err}");
        assert!(!String::from_utf8_lossy(&o.stdout).contains("ready:"));
    }
}

/// Inodes of the TCP sockets listening in this network namespace.
fn listening_inodes() -> Vec<String> {
    ["/proc/net/tcp", "/proc/net/tcp6"]
        .iter()
        .filter_map(|f| std::fs::read_to_string(f).ok())
        .flat_map(|t| {
            t.lines()
                .skip(1)
                .filter_map(|l| {
                    let f: Vec<&str> = l.split_whitespace().collect();
                    (f.get(3) == Some(&"0A")).then(|| f[9].to_string())
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn without_the_flag_nothing_listens() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    random_model(6, 3, 1).save(&model).unwrap();
    let serve = ServeProcess::start(&model, &unique_service("no-metrics"), &[]);
    let listening = listening_inodes();
    let fds = std::fs::read_dir(format!("/proc/{}/fd", serve.proc.child.id())).unwrap();
    for fd in fds.map_while(Result::ok) {
        let target = std::fs::read_link(fd.path()).unwrap_or_default();
        let t = target.to_string_lossy();
        if let Some(inode) = t.strip_prefix("socket:[").and_then(|r| r.strip_suffix(']')) {
            assert!(
                !listening.iter().any(|l| l == inode),
                "serve listens on TCP ({t})"
            );
        }
    }
    assert!(
        serve.ready.metrics_addr().is_none(),
        "{}",
        serve.ready.line()
    );
    serve.stop();
}

#[test]
fn a_client_that_never_reads_stalls_neither_scrapes_nor_exit() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    random_model(6, 3, 1).save(&model).unwrap();
    let serve = ServeProcess::start(
        &model,
        &unique_service("metrics-stall"),
        &["--metrics", "127.0.0.1:0"],
    );
    let addr = metrics_addr(&serve.ready);
    // Thousands of pipelined requests whose answers (about 5 KB each) are never read: far more
    // than the socket buffers hold, so a writer to this client blocks.
    let mut hog = TcpStream::connect(&addr).unwrap();
    let request = format!("GET /metrics HTTP/1.1\r\nHost: {addr}\r\n\r\n");
    hog.set_write_timeout(Some(Duration::from_secs(5))).unwrap();
    for _ in 0..3000 {
        if hog.write_all(request.as_bytes()).is_err() {
            break;
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    let t = std::time::Instant::now();
    let (code, _, body) = get(&addr, "/metrics");
    assert_eq!(code, 200);
    assert!(body.contains("gmmdet_batches_total"));
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "a scrape waited {:?}",
        t.elapsed()
    );
    let t = std::time::Instant::now();
    serve.stop();
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "exit took {:?}",
        t.elapsed()
    );
    drop(hog);
}

/// Slow clients (a byte every 200 ms, for ever: the slowloris attack any local user can make on
/// 127.0.0.1) are each closed at their request's deadline, and every scrape meanwhile is
/// answered at once.
#[test]
fn slow_clients_neither_hold_the_server_nor_delay_a_scrape() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    random_model(6, 3, 1).save(&model).unwrap();
    let serve = ServeProcess::start(
        &model,
        &unique_service("metrics-slowloris"),
        &["--metrics", "127.0.0.1:0"],
    );
    let addr = metrics_addr(&serve.ready);
    let slow: Vec<_> = (0..8)
        .map(|_| {
            let addr = addr.clone();
            std::thread::spawn(move || {
                let mut s = TcpStream::connect(&addr).unwrap();
                let t = std::time::Instant::now();
                for b in b"GET /metrics HTTP/1.1\r\nHost: x\r\nX-Slow: "
                    .iter()
                    .cycle()
                {
                    if s.write_all(&[*b]).is_err() || t.elapsed() > Duration::from_secs(8) {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(200));
                }
                t.elapsed()
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(300));
    for i in 0..23 {
        let t = std::time::Instant::now();
        let (code, _, body) = get(&addr, "/metrics");
        assert_eq!(code, 200, "scrape {i}");
        assert!(body.contains("gmmdet_batches_total"));
        assert!(
            t.elapsed() < Duration::from_secs(1),
            "scrape {i} waited {:?}",
            t.elapsed()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    for s in slow {
        let held = s.join().unwrap();
        assert!(
            held < Duration::from_secs(5),
            "a slow client was held {held:?} (the deadline is 2 s)"
        );
    }
    serve.stop();
}

/// A flood of new connections, each sending one byte and never more (hundreds open at once,
/// the oldest dropped and replaced): every scrape meanwhile is still answered.
#[test]
fn a_connection_flood_does_not_make_a_scrape_fail() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    random_model(6, 3, 1).save(&model).unwrap();
    let serve = ServeProcess::start(
        &model,
        &unique_service("metrics-flood"),
        &["--metrics", "127.0.0.1:0"],
    );
    let addr = metrics_addr(&serve.ready);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flood = {
        let (addr, stop) = (addr.clone(), std::sync::Arc::clone(&stop));
        std::thread::spawn(move || {
            let mut open = std::collections::VecDeque::new();
            let t = std::time::Instant::now();
            let mut made = 0u64;
            while !stop.load(std::sync::atomic::Ordering::Relaxed)
                && t.elapsed() < Duration::from_secs(20)
            {
                if let Ok(mut s) = TcpStream::connect(&addr) {
                    let _ = s.write_all(b"G");
                    open.push_back(s);
                    made += 1;
                }
                if open.len() > 900 {
                    open.drain(..400);
                }
                // About 2000 a second: the 256 the server keeps are replaced every ~0.1 s.
                std::thread::sleep(Duration::from_micros(500));
            }
            made
        })
    };
    std::thread::sleep(Duration::from_millis(500));
    for i in 0..20 {
        let (code, _, body) = get(&addr, "/metrics");
        assert_eq!(code, 200, "scrape {i}");
        assert!(body.contains("gmmdet_batches_total"));
        std::thread::sleep(Duration::from_millis(100));
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let made = flood.join().unwrap();
    assert!(made > 1000, "the flood made {made} connections");
    serve.stop();
}

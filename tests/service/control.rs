//! The control service against a real `gmmdet serve`: `gmmdet status` (its JSON, its exit codes)
//! and `gmmdet reload` (20 switches under a detector at full rate: no batch without a verdict,
//! model_id changing exactly at each switch, every score equal to `gmmdet score` with the model
//! its batch names; refusals that leave the old model serving; SIGHUP).

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::{unique_service, wait_until, ServeProcess};
use gmmdet_core::model::{ClassInfo, Head, ModelMeta};
use gmmdet_core::random_model;
use gmmdet_core::Model;
use gmmdet_ipc::schema::fnv1a;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_toolkit::synthetic::{FrameArrays, World};
use serde_json::Value;

const CLASSES: usize = 6; // D = 7, softmax

fn gmmdet(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args(args)
        .output()
        .expect("running gmmdet")
}

fn json_line(o: &std::process::Output) -> Value {
    let text = String::from_utf8_lossy(&o.stdout);
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{e}: {text:?}"))
}

fn save(model: &Model, dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    model.save(&p).unwrap();
    p
}

fn id_of(path: &Path) -> String {
    format!("{:016x}", fnv1a(&std::fs::read(path).unwrap()))
}

fn status(service: &str, timeout: &str) -> std::process::Output {
    gmmdet(&[
        "status",
        "--service",
        service,
        "--json",
        "--timeout",
        timeout,
    ])
}

fn reload(service: &str, model: Option<&Path>) -> std::process::Output {
    let mut args = vec!["reload", "--service", service, "--json"];
    if let Some(m) = model {
        args.extend(["--model", m.to_str().unwrap()]);
    }
    gmmdet(&args)
}

/// The same GMMs under a sigmoid head of the same D (one class more, without a GMM).
fn sigmoid_twin(m: &Model) -> Model {
    let mut meta: ModelMeta = m.meta().clone();
    meta.head = Head::Sigmoid;
    meta.num_classes = meta.dim;
    let mut gmms = m.gmms().to_vec();
    gmms.push(None);
    meta.classes.push(ClassInfo {
        has_gmm: false,
        ..meta.classes[0].clone()
    });
    Model::new(meta, gmms).unwrap()
}

#[test]
fn status_answers_with_the_scorer_and_exits_3_without_one() {
    let dir = tempfile::tempdir().unwrap();
    let model = save(&random_model(CLASSES, 3, 1), dir.path(), "a.safetensors");
    let service = unique_service("status");

    // Nobody serves it: exit code 3 after the timeout, `up` false.
    let t0 = Instant::now();
    let o = status(&service, "0.3");
    assert_eq!(o.status.code(), Some(3), "{o:?}");
    assert!(t0.elapsed() >= Duration::from_millis(300));
    assert_eq!(json_line(&o)["up"], false);

    let serve = ServeProcess::start(&model, &service, &[]);
    let det = DetectorPublisher::new(&service, 4, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(det.wait_for_scorer(Duration::from_secs(10)));
    let mut world = World::new(CLASSES, 3);
    for f in 0..25u64 {
        let a = FrameArrays::new(&world.frame(4));
        det.publish(&a.frame(f, monotonic_ns())).unwrap();
        while sub.wait(Duration::from_secs(5)).unwrap().is_none() {}
    }
    // The quantiles are published once a second.
    let mut s = Value::Null;
    assert!(wait_until(5.0, || {
        let o = status(&service, "2");
        s = json_line(&o);
        o.status.success() && s["latency_us"]["p50"].as_f64().unwrap_or(0.0) > 0.0
    }));
    assert_eq!(s["up"], true);
    assert_eq!(s["pid"], serve.proc.child.id());
    assert_eq!(s["service"], service.as_str());
    assert_eq!(
        Path::new(s["model_path"].as_str().unwrap()),
        std::path::absolute(&model).unwrap()
    );
    let id = s["model_id"].as_str().unwrap();
    assert_eq!(id, id_of(&model));
    assert!(
        id.len() == 16
            && id
                .chars()
                .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase())
    );
    let totals = &s["totals"];
    assert_eq!(totals["batches"], 25);
    assert_eq!(totals["detections"], 100);
    assert_eq!(totals["reloads"], 0);
    assert_eq!(s["detectors"], 1);
    assert_eq!(s["subscribers"], 1);
    assert!(s["uptime_s"].as_f64().unwrap() > 0.0);
    let lat = &s["latency_us"];
    assert!(
        lat["p50"].as_f64() <= lat["p99"].as_f64() && lat["p99"].as_f64() <= lat["max"].as_f64()
    );

    // The readable form says the same.
    let o = gmmdet(&["status", "--service", &service]);
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains(&format!("pid {}", serve.proc.child.id())) && text.contains(id),
        "{text}"
    );

    drop((det, sub));
    serve.stop();
    let o = status(&service, "0.3");
    assert_eq!(
        o.status.code(),
        Some(3),
        "a stopped scorer does not answer: {o:?}"
    );
}

/// What the detector thread saw: every verdict batch's sequence, model id and scores, and the
/// logits of its frame.
struct Seen {
    sequence: Vec<u64>,
    model_id: Vec<u64>,
    max_ll: Vec<Vec<f32>>,
    logits: Vec<Vec<f32>>,
    frames_sent: u64,
}

/// Publishes frames as fast as the scorer answers them (at most `WINDOW` unanswered) until
/// `stop` is set; each frame's logits are kept, to be scored offline. `latest` is the sequence
/// number of the last verdict batch received.
fn detector_at_full_rate(
    service: String,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    latest: std::sync::Arc<std::sync::atomic::AtomicU64>,
) -> Seen {
    // Below the verdict queue (16 by default), so no verdict is dropped while the detector
    // is ahead.
    const WINDOW: u64 = 8;
    let det = DetectorPublisher::new(&service, 9, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(det.wait_for_scorer(Duration::from_secs(10)));
    let mut world = World::new(CLASSES, 11);
    let mut sent: BTreeMap<u64, Vec<f32>> = BTreeMap::new();
    let mut seen = Seen {
        sequence: vec![],
        model_id: vec![],
        max_ll: vec![],
        logits: vec![],
        frames_sent: 0,
    };
    let mut next = 0u64;
    let mut answered = 0u64;
    loop {
        let stopping = stop.load(std::sync::atomic::Ordering::Relaxed);
        if !stopping && next - answered < WINDOW {
            let a = FrameArrays::new(&world.frame(3));
            det.publish(&a.frame(next, monotonic_ns())).unwrap();
            sent.insert(next, a.logits);
            next += 1;
            continue;
        }
        if stopping && answered == next {
            break;
        }
        let b = sub
            .wait(Duration::from_secs(10))
            .unwrap()
            .expect("a verdict within 10 s");
        let h = *b.header();
        assert_eq!(h.frame_id, answered, "verdicts in frame order");
        seen.sequence.push(h.sequence);
        latest.store(h.sequence, std::sync::atomic::Ordering::Relaxed);
        seen.model_id.push(h.model_id);
        seen.max_ll
            .push(b.verdicts().iter().map(|v| v.max_log_likelihood).collect());
        seen.logits.push(sent.remove(&h.frame_id).unwrap());
        answered += 1;
    }
    assert_eq!(sub.lost(), 0);
    seen.frames_sent = next;
    seen
}

/// `gmmdet score` on `logits` (rows of D = 7) with `model`: max log-likelihood per row.
fn offline_scores(dir: &Path, model: &Path, logits: &[f32], tag: &str) -> Vec<f64> {
    let rows: Vec<Vec<f64>> = logits
        .chunks(7)
        .map(|r| r.iter().map(|&v| v as f64).collect())
        .collect();
    let input = dir.join(format!("{tag}.in.json"));
    std::fs::write(&input, serde_json::json!({ "logits": rows }).to_string()).unwrap();
    let out = dir.join(format!("{tag}.out.json"));
    common::gmmdet_ok(&[
        "score",
        "--model",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    common::f64s(&v["max_log_likelihood"])
}

#[test]
fn twenty_reloads_at_full_rate_lose_no_batch_and_switch_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let a = save(&random_model(CLASSES, 3, 1), dir.path(), "a.safetensors");
    let b = save(&random_model(CLASSES, 3, 2), dir.path(), "b.safetensors");
    let (ida, idb) = (id_of(&a), id_of(&b));
    assert_ne!(ida, idb);
    let service = unique_service("reload");
    let serve = ServeProcess::start(&a, &service, &[]);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let latest = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let detector = {
        let (service, stop, latest) = (service.clone(), stop.clone(), latest.clone());
        std::thread::spawn(move || detector_at_full_rate(service, stop, latest))
    };
    // Reloads while the detector runs: B, A, B, ... each answered with where it switched.
    std::thread::sleep(Duration::from_millis(200));
    let mut switches = Vec::new();
    for i in 0..20 {
        let (path, want) = if i % 2 == 0 { (&b, &idb) } else { (&a, &ida) };
        let o = reload(&service, Some(path));
        assert!(o.status.success(), "{o:?}");
        let r = json_line(&o);
        assert_eq!(r["ok"], true);
        assert_eq!(r["model_id"], want.as_str());
        switches.push((r["first_sequence"].as_u64().unwrap(), want.clone()));
        std::thread::sleep(Duration::from_millis(30));
    }
    // Go on until the detector has a verdict from the last model (a loaded machine may have
    // kept it from sending for a while).
    let last = switches.last().unwrap().0;
    assert!(wait_until(30.0, || latest
        .load(std::sync::atomic::Ordering::Relaxed)
        > last));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let seen = detector.join().unwrap();

    // Every logit batch got its verdict batch, in sequence, none lost.
    assert_eq!(seen.sequence.len() as u64, seen.frames_sent);
    assert!(seen.frames_sent > 200, "only {} frames", seen.frames_sent);
    let s0 = seen.sequence[0];
    for (i, &s) in seen.sequence.iter().enumerate() {
        assert_eq!(s, s0 + i as u64, "consecutive sequence numbers");
    }
    // The model changes exactly at the sequence numbers the reloads reported, to the model
    // each named, and nowhere else.
    let mut expected = ida.clone();
    let mut at = switches.iter().peekable();
    for (&s, &m) in seen.sequence.iter().zip(&seen.model_id) {
        while let Some((first, id)) = at.peek() {
            if *first <= s {
                expected = id.clone();
                at.next();
            } else {
                break;
            }
        }
        assert_eq!(format!("{m:016x}"), expected, "verdict batch {s}");
    }
    assert!(at.next().is_none(), "every switch happened during the run");
    // Each batch's scores equal `gmmdet score` with the model its verdicts name.
    for (path, id) in [(&a, &ida), (&b, &idb)] {
        let picked: Vec<usize> = (0..seen.model_id.len())
            .filter(|&i| format!("{:016x}", seen.model_id[i]) == *id)
            .collect();
        assert!(!picked.is_empty());
        let logits: Vec<f32> = picked
            .iter()
            .flat_map(|&i| seen.logits[i].clone())
            .collect();
        let served: Vec<f32> = picked
            .iter()
            .flat_map(|&i| seen.max_ll[i].clone())
            .collect();
        let offline = offline_scores(dir.path(), path, &logits, id);
        assert_eq!(offline.len(), served.len());
        for (i, (&o, &s)) in offline.iter().zip(&served).enumerate() {
            let o = o as f32;
            assert!(
                (o - s).abs() <= 1e-6 * s.abs().max(1.0),
                "{id} row {i}: {o} vs {s}"
            );
        }
    }
    let o = status(&service, "2");
    assert_eq!(json_line(&o)["totals"]["reloads"], 20);
    let totals = serve.stop();
    assert!(totals.contains("reloads 20 "), "{totals}");
}

#[test]
fn refused_reloads_keep_the_old_model_and_sighup_rereads_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let served = random_model(CLASSES, 3, 1);
    let a = save(&served, dir.path(), "a.safetensors");
    let ida = id_of(&a);
    let wider = save(
        &random_model(CLASSES + 1, 3, 1),
        dir.path(),
        "wider.safetensors",
    );
    let sigmoid = save(&sigmoid_twin(&served), dir.path(), "sigmoid.safetensors");
    let corrupt = dir.path().join("corrupt.safetensors");
    std::fs::write(&corrupt, b"not a model").unwrap();
    let missing = dir.path().join("missing.safetensors");
    let fifo = dir.path().join("fifo.safetensors");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let not_a_model = dir.path().join("zeros.safetensors");
    std::fs::File::create(&not_a_model)
        .unwrap()
        .set_len(1 << 30)
        .unwrap(); // sparse, 1 GiB
    let service = unique_service("refuse");
    let serve = ServeProcess::start(&a, &service, &[]);

    for (path, says) in [
        (&wider, "D = 8"),
        (&sigmoid, "head"),
        (&corrupt, "corrupt"),
        (&missing, "missing"),
        // Read whole, these would never end or exhaust memory.
        (&PathBuf::from("/dev/zero"), "not a regular file"),
        (&dir.path().to_path_buf(), "not a regular file"),
        // Opening a FIFO would wait for a writer for ever.
        (&fifo, "not a regular file"),
        // Refused from its header, without reading the gigabyte.
        (&not_a_model, "header length"),
    ] {
        let o = reload(&service, Some(path));
        assert_eq!(o.status.code(), Some(1), "{path:?}: {o:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("reload refused") && err.contains(says),
            "{err}"
        );
        let r = json_line(&o);
        assert_eq!(r["ok"], false);
        assert_eq!(r["model_id"], ida.as_str(), "the old model serves on");
    }
    let s = json_line(&status(&service, "2"));
    assert_eq!(s["model_id"], ida.as_str());
    assert_eq!(s["totals"]["reloads_refused"], 8);
    assert_eq!(s["totals"]["reloads"], 0);
    assert!(wait_until(5.0, || serve
        .stderr()
        .matches("reload refused")
        .count()
        == 8));

    // The file is replaced on disk; SIGHUP makes the scorer read it again.
    let b = random_model(CLASSES, 3, 2);
    b.save(&a).unwrap();
    let idb = id_of(&a);
    rustix::process::kill_process(serve.pid(), rustix::process::Signal::HUP).unwrap();
    assert!(wait_until(5.0, || json_line(&status(&service, "2"))
        ["model_id"]
        == idb.as_str()));
    let det = DetectorPublisher::new(&service, 2, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(det.wait_for_scorer(Duration::from_secs(10)));
    assert!(common::round_trip(&det, &mut sub, 0));
    drop((det, sub));
    // A reload without --model also re-reads the served file.
    let o = reload(&service, None);
    assert!(o.status.success(), "{o:?}");
    assert_eq!(json_line(&o)["model_id"], idb.as_str());
    let totals = serve.stop();
    assert!(totals.contains("reloads 2 "), "{totals}");
}

#[test]
fn a_garbage_control_request_gets_an_error_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let a = save(&random_model(CLASSES, 3, 1), dir.path(), "a.safetensors");
    let service = unique_service("garbage");
    let serve = ServeProcess::start(&a, &service, &[]);
    for bytes in [
        &b"{\"op\":\"launch\"}"[..],
        b"\xff\xfe not json",
        b"",
        b"{\"op\":\"reload\",\"model\":17}",
    ] {
        let reply =
            gmmdet_ipc::control::ask_raw(&service, &Qos::default(), bytes, Duration::from_secs(5))
                .unwrap()
                .expect("an answer");
        let v: Value = serde_json::from_slice(&reply).unwrap();
        assert_eq!(v["ok"], false, "{v}");
        assert!(
            v["error"]
                .as_str()
                .unwrap()
                .contains("not a control request"),
            "{v}"
        );
    }
    assert_eq!(json_line(&status(&service, "2"))["up"], true);
    serve.stop();
}

/// The scorer's peak resident memory, kB (VmHWM).
fn peak_rss_kb(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

/// A safetensors file of `data_bytes` (sparse) with this header: a header's worth of disk.
fn safetensors_file(path: &Path, header: &Value, data_bytes: u64) {
    use std::io::Write;
    let h = serde_json::to_vec(header).unwrap();
    let mut f = std::fs::File::create(path).unwrap();
    f.write_all(&(h.len() as u64).to_le_bytes()).unwrap();
    f.write_all(&h).unwrap();
    f.set_len(8 + h.len() as u64 + data_bytes).unwrap();
}

/// A detector checkpoint given to reload by mistake is refused after its header alone, in no
/// time and without reading it; a large model-looking file is read on a thread of its own, and
/// status answers meanwhile (a health check must not call a reloading scorer down).
#[test]
fn a_wrong_or_large_reload_never_stops_status() {
    let dir = tempfile::tempdir().unwrap();
    let a = save(&random_model(CLASSES, 3, 1), dir.path(), "a.safetensors");
    let service = unique_service("big-reload");
    let serve = ServeProcess::start(&a, &service, &[]);
    let pid = serve.proc.child.id();
    // 3 GiB of "weights", no gmmdet metadata.
    let checkpoint = dir.path().join("detector.safetensors");
    let n: u64 = 3 << 30;
    safetensors_file(
        &checkpoint,
        &serde_json::json!({"backbone.w": {"dtype": "F32", "shape": [n / 4], "data_offsets": [0, n]}}),
        n,
    );
    let before = peak_rss_kb(pid);
    let t0 = Instant::now();
    let o = reload(&service, Some(&checkpoint));
    let took = t0.elapsed();
    assert_eq!(o.status.code(), Some(1), "{o:?}");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no \"gmmdet\" metadata"), "{err}");
    assert!(took < Duration::from_secs(3), "{took:?}");
    let grew = peak_rss_kb(pid).saturating_sub(before);
    assert!(grew < 64 << 10, "the scorer's peak RSS grew by {grew} kB");
    // gmmdet metadata, and a tensor declared 2 GiB beyond what the metadata's D and the
    // format's k allow: refused after the header too.
    let meta7 = serde_json::to_string(Model::load(&a).unwrap().meta()).unwrap();
    let rows: u64 = (2 << 30) / 56;
    let lying = dir.path().join("lying.safetensors");
    let (w, m, p) = (8 * 5, 8 * 7 * rows, 8 * 5 * 49);
    safetensors_file(
        &lying,
        &serde_json::json!({
            "__metadata__": {"gmmdet": meta7},
            "class_0.weights": {"dtype": "F64", "shape": [5], "data_offsets": [0, w]},
            "class_0.means": {"dtype": "F64", "shape": [rows, 7], "data_offsets": [w, w + m]},
            "class_0.precisions_cholesky": {"dtype": "F64", "shape": [5, 7, 7],
                "data_offsets": [w + m, w + m + p]},
        }),
        w + m + p,
    );
    let t0 = Instant::now();
    let o = reload(&service, Some(&lying));
    assert_eq!(o.status.code(), Some(1), "{o:?}");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("declared shapes"), "{err}");
    assert!(t0.elapsed() < Duration::from_secs(3), "{:?}", t0.elapsed());
    let grew = peak_rss_kb(pid).saturating_sub(before);
    assert!(grew < 64 << 10, "the scorer's peak RSS grew by {grew} kB");
    // A file with a model's header, within the format's limits (one class of k = 64 in
    // D = 1024), and 512 MiB of tensors: read whole (then refused: its hash does not match),
    // while status answers.
    let mut meta = serde_json::to_value(Model::load(&a).unwrap().meta()).unwrap();
    let d: u64 = 1024;
    let mut class = meta["classes"][0].clone();
    class["has_gmm"] = Value::Bool(false);
    let mut classes = vec![class; d as usize - 1];
    classes[0]["has_gmm"] = Value::Bool(true);
    meta["dim"] = d.into();
    meta["num_classes"] = (d - 1).into();
    meta["classes"] = Value::Array(classes);
    let k: u64 = 64;
    let (w, m, p) = (8 * k, 8 * k * d, 8 * k * d * d);
    let big = dir.path().join("big.safetensors");
    safetensors_file(
        &big,
        &serde_json::json!({
            "__metadata__": {"gmmdet": meta.to_string()},
            "class_0.weights": {"dtype": "F64", "shape": [k], "data_offsets": [0, w]},
            "class_0.means": {"dtype": "F64", "shape": [k, d], "data_offsets": [w, w + m]},
            "class_0.precisions_cholesky": {"dtype": "F64", "shape": [k, d, d],
                "data_offsets": [w + m, w + m + p]},
        }),
        w + m + p,
    );
    let (svc, path) = (service.clone(), big.clone());
    let reloading = std::thread::spawn(move || {
        let o = reload(&svc, Some(&path));
        (o, Instant::now())
    });
    std::thread::sleep(Duration::from_millis(150));
    let o = status(&service, "2");
    let answered = Instant::now();
    assert!(o.status.success(), "status during a reload: {o:?}");
    assert_eq!(json_line(&o)["up"], true);
    let (o, reloaded) = reloading.join().unwrap();
    assert_eq!(o.status.code(), Some(1), "{o:?}");
    assert!(
        answered < reloaded,
        "status was answered while the reload was still being read"
    );
    let totals = serve.stop();
    assert!(totals.contains("reloads 0 "), "{totals}");
}

/// A hostile client sends a 128 MiB control request: it gets an error reply, and the scorer's
/// memory does not grow by the request or an echo of it.
#[test]
fn an_oversized_control_request_gets_a_bounded_error() {
    let dir = tempfile::tempdir().unwrap();
    let a = save(&random_model(CLASSES, 3, 1), dir.path(), "a.safetensors");
    let service = unique_service("oversized");
    let serve = ServeProcess::start(&a, &service, &[]);
    let before = peak_rss_kb(serve.proc.child.id());
    let path = "x".repeat(128 << 20);
    let request = format!("{{\"op\":\"reload\",\"model\":\"{path}\"}}");
    let reply = gmmdet_ipc::control::ask_raw(
        &service,
        &Qos::default(),
        request.as_bytes(),
        Duration::from_secs(20),
    )
    .unwrap()
    .expect("an answer");
    assert!(reply.len() < 4096, "a reply of {} bytes", reply.len());
    let v: Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!(v["ok"], false);
    assert!(v["error"].as_str().unwrap().contains("larger than"), "{v}");
    let grew = peak_rss_kb(serve.proc.child.id()).saturating_sub(before);
    assert!(grew < 32 << 10, "the scorer's peak RSS grew by {grew} kB");
    // gmmdet's own client refuses such a request before sending it.
    let e = gmmdet_ipc::control::reload(
        &service,
        &Qos::default(),
        Some(Path::new(&path)),
        Duration::from_secs(5),
    )
    .unwrap_err();
    assert!(e.to_string().contains("larger than"), "{e}");
    assert_eq!(json_line(&status(&service, "2"))["up"], true);
    serve.stop();
}

/// Every client slot of the control service taken (16 held by another process): `status`
/// waits for one until its timeout, then answers; with the slots held throughout it exits 3
/// at the timeout, not 1 at once.
#[test]
fn status_waits_for_a_free_client_slot() {
    use iceoryx2::prelude::*;
    let dir = tempfile::tempdir().unwrap();
    let a = save(&random_model(CLASSES, 3, 1), dir.path(), "a.safetensors");
    let service = unique_service("slots");
    let serve = ServeProcess::start(&a, &service, &[]);
    let config = gmmdet_ipc::Domain::get().unwrap().config().clone();
    let node = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .unwrap();
    let name = ServiceName::new(&format!("{service}/control")).unwrap();
    let control = node
        .service_builder(&name)
        .request_response::<[u8], [u8]>()
        .open()
        .unwrap();
    let mut held = vec![];
    while let Ok(c) = control.client_builder().create() {
        held.push(c);
        assert!(held.len() <= 64, "no client limit");
    }
    assert!(!held.is_empty());
    let t0 = Instant::now();
    let o = status(&service, "1");
    assert_eq!(o.status.code(), Some(3), "{o:?}");
    assert!(
        t0.elapsed() >= Duration::from_millis(900),
        "{:?}",
        t0.elapsed()
    );
    let (svc, t0) = (service.clone(), Instant::now());
    let asking = std::thread::spawn(move || status(&svc, "10"));
    std::thread::sleep(Duration::from_millis(1000));
    drop(held);
    let o = asking.join().unwrap();
    assert!(o.status.success(), "{o:?}");
    assert!(t0.elapsed() >= Duration::from_millis(1000));
    assert_eq!(json_line(&o)["up"], true);
    serve.stop();
}

/// A publisher learns what the scorer serves (D, head, classes, threshold) without the model
/// file, and a reload's new threshold shows at once.
#[test]
fn a_client_asks_what_the_scorer_serves() {
    let dir = tempfile::tempdir().unwrap();
    let a = save(&random_model(CLASSES, 3, 1), dir.path(), "a.safetensors");
    let mut m = random_model(CLASSES, 3, 2);
    m.set_threshold(Some(-5.5)).unwrap();
    let b = save(&m, dir.path(), "b.safetensors");
    let service = unique_service("served-model");
    let serve = ServeProcess::start(&a, &service, &[]);
    let ask = || {
        gmmdet_ipc::control::served_model(&service, &Qos::default(), Duration::from_secs(5))
            .unwrap()
            .expect("an answer")
    };
    let served = ask();
    assert_eq!(
        (
            served.logit_dim,
            served.head,
            served.num_classes,
            served.threshold
        ),
        (7, gmmdet_ipc::schema::HEAD_SOFTMAX, CLASSES as u32, None)
    );
    let r =
        gmmdet_ipc::control::reload(&service, &Qos::default(), Some(&b), Duration::from_secs(10))
            .unwrap()
            .unwrap();
    assert!(r.ok, "{r:?}");
    assert_eq!(ask().threshold, Some(-5.5));
    let o = Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args(["status", "--service", &service])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("D = 7, softmax, 6 classes, threshold -5.5"),
        "{text}"
    );
    serve.stop();
    // No scorer: no answer, after the timeout.
    let none = gmmdet_ipc::control::served_model(
        &unique_service("served-none"),
        &Qos::default(),
        Duration::from_millis(200),
    )
    .unwrap();
    assert_eq!(none, None);
}

//! The operations features under load, in one run against real `gmmdet serve` processes:
//!
//! - reload: a detector at full rate (the next frame as soon as the previous verdict is back)
//!   while 20 reloads alternate between two models; per reload, the time from the request to the
//!   first verdict the detector receives from the new model, and the scorer's own request-to-switch
//!   time; every batch answered (checked);
//! - metrics: the back-to-back round trip (100 detections, VOC-sized) with and without a 10 Hz
//!   `/metrics` scrape, in alternating rounds against one `serve --metrics`, so a round's
//!   difference is paired;
//! - recording: `--record-all` at full rate into a small capped directory (a tmpfs when run as
//!   root): frames answered, records written, dropped and lost, none of which may cost a verdict.
//!
//! `cargo bench --bench ops [-- --smoke] [--rounds R] [--frames N] [--out DIR]` writes ops.json and
//! ops.md to DIR (default bench/results).

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gmmdet_core::model::Head;
use gmmdet_core::random_model;
use gmmdet_ipc::{control, monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_testkit::frames::{hist, us, Frames};
use gmmdet_testkit::machine::Machine;
use gmmdet_testkit::{options, ServeProcess};
use serde_json::json;

const BATCH: usize = 100;
const CLASSES: usize = 15; // VOC-sized: D = 16
const WARMUP: u64 = 200;

struct Options {
    rounds: usize,
    frames: u64,
    reloads: usize,
    out: options::Common,
}

#[derive(Debug, clap::Parser)]
#[command(about = "Status, reload and metrics under load, against a real gmmdet serve")]
struct Args {
    /// Rounds of each measurement [default: 6, 2 with --smoke].
    #[arg(long, value_name = "R", value_parser = clap::value_parser!(u64).range(1..))]
    rounds: Option<u64>,
    /// Frames per round [default: 5000, 300 with --smoke].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    frames: Option<u64>,
    /// A short run whose figures mean nothing (CI).
    #[arg(long)]
    smoke: bool,
    #[command(flatten)]
    common: options::Common,
}

fn options() -> Options {
    let a = <Args as clap::Parser>::parse();
    Options {
        rounds: a.rounds.unwrap_or(if a.smoke { 2 } else { 6 }) as usize,
        frames: a.frames.unwrap_or(if a.smoke { 300 } else { 5000 }),
        reloads: if a.smoke { 4 } else { 20 },
        out: a.common,
    }
}

/// A publisher and a subscriber on `service`, once a scorer serves it.
fn clients(service: &str) -> (DetectorPublisher, VerdictSubscriber) {
    let det = DetectorPublisher::new(
        service,
        1,
        Head::Softmax,
        (CLASSES + 1) as u32,
        Qos::default(),
    )
    .expect("publisher");
    let sub = VerdictSubscriber::new(service, Qos::default()).expect("subscriber");
    assert!(det.wait_for_scorer(Duration::from_secs(10)), "no scorer");
    (det, sub)
}

/// Sends frame `i` and waits for its verdict (event wait); returns the verdict's model id.
fn round_trip(det: &DetectorPublisher, sub: &mut VerdictSubscriber, f: &Frames, i: u64) -> u64 {
    det.publish(&f.frame(i)).expect("publish");
    loop {
        if let Some(b) = sub.wait(Duration::from_secs(5)).expect("receive") {
            assert_eq!(b.header().frame_id, i, "verdicts arrive in order");
            return b.header().model_id;
        }
    }
}

fn service(tag: &str) -> String {
    format!("gmmdet-opsbench-{}-{tag}", std::process::id())
}

/// Reloads under a detector at full rate: request -> first verdict of the new model.
fn reload_under_load(o: &Options, dir: &Path, f: &Frames) -> serde_json::Value {
    let a = dir.join("a.safetensors");
    let b = dir.join("b.safetensors");
    random_model(CLASSES, 5, 1).save(&a).expect("model a");
    random_model(CLASSES, 5, 2).save(&b).expect("model b");
    let svc = service("reload");
    let serve = ServeProcess::start(&a, &svc, &[]);
    let stop_flag = AtomicBool::new(false);
    let (seen, asked) = std::thread::scope(|scope| {
        let detector = scope.spawn(|| {
            let (det, mut sub) = clients(&svc);
            let mut seen: Vec<(u64, u64)> = Vec::new(); // (received ns, model id)
            let mut i = 0;
            while !stop_flag.load(Ordering::Relaxed) {
                let m = round_trip(&det, &mut sub, f, i);
                seen.push((monotonic_ns(), m));
                i += 1;
            }
            assert_eq!(sub.lost(), 0, "a batch without its verdict");
            seen
        });
        std::thread::sleep(Duration::from_millis(300));
        let mut asked = Vec::new();
        for r in 0..o.reloads {
            let path = if r % 2 == 0 { &b } else { &a };
            let t = monotonic_ns();
            let reply = control::reload(&svc, &Qos::default(), Some(path), Duration::from_secs(10))
                .expect("reload")
                .expect("an answer");
            assert!(reply.ok, "{reply:?}");
            let id = u64::from_str_radix(&reply.model_id, 16).expect("hex id");
            asked.push((t, monotonic_ns(), id, reply.took_ms));
            std::thread::sleep(Duration::from_millis(50));
        }
        std::thread::sleep(Duration::from_millis(100));
        stop_flag.store(true, Ordering::Relaxed);
        (detector.join().expect("detector thread"), asked)
    });
    serve.stop();
    let mut to_first = hist();
    let mut to_reply = hist();
    let mut switch_ms = Vec::new();
    for &(t, replied, id, took) in &asked {
        let first = seen
            .iter()
            .find(|&&(at, m)| at >= t && m == id)
            .expect("a verdict from the new model");
        to_first.saturating_record(first.0 - t);
        to_reply.saturating_record(replied - t);
        switch_ms.push(took);
    }
    let frames = seen.len();
    json!({
        "reloads": o.reloads,
        "frames_answered": frames,
        "request_to_first_new_verdict_us": {"p50": us(&to_first, 0.5), "max": to_first.max() as f64 / 1000.0},
        "request_to_reply_us": {"p50": us(&to_reply, 0.5), "max": to_reply.max() as f64 / 1000.0},
        "scorer_request_to_switch_ms": switch_ms,
    })
}

/// One GET of `/metrics` (the scraper's whole work), returning the body's length.
fn scrape(addr: &str) -> usize {
    let Ok(mut s) = TcpStream::connect(addr) else {
        return 0;
    };
    let _ = write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    );
    let mut body = String::new();
    let _ = s.read_to_string(&mut body);
    body.len()
}

/// Back-to-back round trips with and without a 10 Hz scrape, rounds alternating.
fn metrics_scrape(o: &Options, dir: &Path, f: &Frames) -> serde_json::Value {
    let model = dir.join("m.safetensors");
    random_model(CLASSES, 5, 1).save(&model).expect("model");
    let svc = service("metrics");
    let serve = ServeProcess::start(&model, &svc, &["--metrics", "127.0.0.1:0"]);
    let addr = serve
        .ready
        .metrics_addr()
        .expect("serve names its metrics address")
        .to_string();
    let (det, mut sub) = clients(&svc);
    let mut h = [hist(), hist()];
    let mut paired = Vec::new();
    let mut scrapes = 0;
    let mut next_id = 0;
    for round in 0..o.rounds * 2 {
        let scraping = round % 2 == 1;
        let stop_flag = Arc::new(AtomicBool::new(false));
        let scraper = scraping.then(|| {
            let (addr, stop_flag) = (addr.clone(), Arc::clone(&stop_flag));
            std::thread::spawn(move || {
                let mut n = 0;
                while !stop_flag.load(Ordering::Relaxed) {
                    assert!(scrape(&addr) > 0, "an empty scrape");
                    n += 1;
                    std::thread::sleep(Duration::from_millis(100));
                }
                n
            })
        });
        let mut round_h = hist();
        for i in 0..WARMUP + o.frames {
            let t = monotonic_ns();
            round_trip(&det, &mut sub, f, next_id);
            next_id += 1;
            if i >= WARMUP {
                let ns = monotonic_ns() - t;
                round_h.saturating_record(ns);
                h[scraping as usize].saturating_record(ns);
            }
        }
        stop_flag.store(true, Ordering::Relaxed);
        if let Some(s) = scraper {
            scrapes += s.join().expect("scraper");
        }
        paired.push(us(&round_h, 0.5));
    }
    assert_eq!(sub.lost(), 0);
    drop((det, sub));
    serve.stop();
    // Rounds run in pairs (without, with): each pair's difference of p50s.
    let diffs: Vec<f64> = paired.chunks_exact(2).map(|p| p[1] - p[0]).collect();
    json!({
        "frames_per_round": o.frames,
        "round_pairs": o.rounds,
        "scrapes": scrapes,
        "without": {"p50_us": us(&h[0], 0.5), "p99_us": us(&h[0], 0.99)},
        "with_10hz_scrape": {"p50_us": us(&h[1], 0.5), "p99_us": us(&h[1], 0.99)},
        "paired_p50_diff_us": diffs,
    })
}

/// Mounts a tmpfs of `size` on `dir` when root; the guard unmounts it.
struct Tmpfs(Option<PathBuf>);

impl Tmpfs {
    fn try_mount(dir: &Path, size: &str) -> Self {
        std::fs::create_dir_all(dir).expect("record dir");
        let root = rustix::process::geteuid().is_root();
        let ok = root
            && Command::new("mount")
                .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
                .arg(dir)
                .status()
                .is_ok_and(|s| s.success());
        Self(ok.then(|| dir.to_owned()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        if let Some(d) = &self.0 {
            let _ = Command::new("umount").arg(d).status();
        }
    }
}

/// `--record-all` at full rate into a small capped directory.
fn recording(o: &Options, dir: &Path, f: &Frames) -> serde_json::Value {
    let model = dir.join("m.safetensors");
    random_model(CLASSES, 5, 1).save(&model).expect("model");
    let rec = dir.join("record");
    let fs = Tmpfs::try_mount(&rec, "4m");
    let svc = service("record");
    let rec_arg = rec.to_str().expect("utf-8").to_string();
    let serve = ServeProcess::start(
        &model,
        &svc,
        &["--record", &rec_arg, "--record-all", "--record-max-mb", "2"],
    );
    let (det, mut sub) = clients(&svc);
    let mut h = hist();
    let t0 = Instant::now();
    for i in 0..o.frames {
        let t = monotonic_ns();
        round_trip(&det, &mut sub, f, i);
        h.saturating_record(monotonic_ns() - t);
    }
    let wall = t0.elapsed().as_secs_f64();
    let lost = sub.lost();
    // The writer closes a segment within 2 s; then every record is accounted for.
    std::thread::sleep(Duration::from_millis(2500));
    let status = control::status(&svc, &Qos::default(), Duration::from_secs(5))
        .expect("status")
        .expect("an answer");
    drop((det, sub));
    serve.stop();
    let t = |k: &str| status.totals.get(k).copied().unwrap_or(0);
    json!({
        "on_tmpfs": fs.0.is_some(),
        "frames": o.frames,
        "verdicts_lost": lost,
        "frames_per_s": o.frames as f64 / wall,
        "round_trip_p50_us": us(&h, 0.5),
        "round_trip_p99_us": us(&h, 0.99),
        "recorded": t("recorded"),
        "records_dropped": t("records_dropped"),
        "records_written": t("records_written"),
        "records_lost_writing": t("records_lost_writing"),
        "segments_written": t("segments_written"),
        "segments_rotated_out": t("segments_rotated_out"),
    })
}

fn markdown(r: &serde_json::Value, m: &serde_json::Value, c: &serde_json::Value) -> String {
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let diffs: Vec<String> = m["paired_p50_diff_us"]
        .as_array()
        .map(|a| a.iter().map(|d| format!("{:+.1}", f(d))).collect())
        .unwrap_or_default();
    format!(
        "| what | figure |\n|---|---|\n\
         | reloads under a detector at full rate | {} reloads, {} frames, none without its verdict |\n\
         | request -> first verdict of the new model | p50 {:.0} us, max {:.0} us |\n\
         | request -> reply (`gmmdet reload` returns) | p50 {:.0} us, max {:.0} us |\n\
         | round trip p50 / p99, no scrape | {:.1} / {:.1} us |\n\
         | round trip p50 / p99, 10 Hz scrape ({} scrapes) | {:.1} / {:.1} us |\n\
         | paired p50 difference per round (scrape - none) | {} us |\n\
         | `--record-all` at full rate into a {} | {} frames at {:.0} frames/s, {} verdicts lost |\n\
         | records: handed to the writer / dropped (queue) / written / lost writing | {} / {} / {} / {} |\n",
        r["reloads"], r["frames_answered"],
        f(&r["request_to_first_new_verdict_us"]["p50"]), f(&r["request_to_first_new_verdict_us"]["max"]),
        f(&r["request_to_reply_us"]["p50"]), f(&r["request_to_reply_us"]["max"]),
        f(&m["without"]["p50_us"]), f(&m["without"]["p99_us"]),
        m["scrapes"], f(&m["with_10hz_scrape"]["p50_us"]), f(&m["with_10hz_scrape"]["p99_us"]),
        diffs.join(", "),
        if c["on_tmpfs"] == true { "4 MiB tmpfs, 2 MB cap" } else { "directory with a 2 MB cap (not root: no tmpfs)" },
        c["frames"], f(&c["frames_per_s"]), c["verdicts_lost"],
        c["recorded"], c["records_dropped"], c["records_written"], c["records_lost_writing"],
    )
}

fn main() {
    gmmdet_ipc::quiet_iceoryx_logs();
    let o = options();
    let dir = tempfile::tempdir().expect("temp dir");
    let f = Frames::new(CLASSES, BATCH);
    eprintln!("reload under load");
    let r = reload_under_load(&o, dir.path(), &f);
    eprintln!("round trip with and without a metrics scrape");
    let m = metrics_scrape(&o, dir.path(), &f);
    eprintln!("recording at full rate");
    let c = recording(&o, dir.path(), &f);
    let md = markdown(&r, &m, &c);
    let machine = Machine::this();
    let md = format!("{}\n\n{md}", machine.describe());
    let run = o.out.run_dir(&machine);
    let doc = json!({"reload": r, "metrics": m, "recording": c});
    run.write(
        "ops.json",
        serde_json::to_string_pretty(&doc).expect("json"),
    )
    .expect("write ops.json");
    run.write("ops.md", &md).expect("write ops.md");
    print!("{md}");
}

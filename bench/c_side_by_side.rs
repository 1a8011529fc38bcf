//! The C ABI beside the Rust library, in one run (`bench/c_side_by_side.sh` builds the C and
//! C++ programs against the installed package and runs this):
//!
//! - round trip: the Rust client (what `bench/roundtrip.rs` does), the C++ client
//!   (`bench/c/roundtrip.cpp`, gmmdet.hpp) and the Python client (`bench/python_roundtrip.py
//!   --client`) take turns against one `gmmdet serve` per model and wait mode, on the same
//!   frames (the Rust bench's), with the same warm-up; every client's round trips go into the
//!   same histogram type, so the percentiles are computed alike;
//! - kernel: `gmmdet_scorer_score` from C (`bench/c/kernel.c`) against `Scorer::score` in
//!   rounds that alternate between the two, the same frames and model; per-frame medians and
//!   their ratio (the goal: the C scorer within 2% of the kernel).
//!
//! `cargo bench --bench c_side_by_side -- --cpp-client BIN --c-kernel BIN [--python PY]
//! [--frames N] [--rounds R] [--calls C] [--smoke] [--out DIR]` prints the markdown table and
//! writes c_side_by_side.{json,md} to DIR (default bench/results).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use gmmdet_core::model::Head;
use gmmdet_core::random_model;
use gmmdet_core::Frame;
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_testkit::frames::{hist, us, Frames};
use gmmdet_testkit::machine::Machine;
use gmmdet_testkit::{options, ServeProcess};
use hdrhistogram::Histogram;
use serde_json::json;

const BATCH: usize = 100;
/// Frames of each client run that are not recorded, as bench/roundtrip.rs.
const WARMUP: u64 = 200;
/// Kernel calls of each round that are not timed, in both languages.
const KERNEL_WARMUP: usize = 100;
const CLIENTS: [&str; 3] = ["Rust", "C++", "Python"];

struct Options {
    cpp_client: PathBuf,
    c_kernel: PathBuf,
    python: Option<PathBuf>,
    frames: u64,
    rounds: usize,
    calls: usize,
    out: options::Common,
}

#[derive(Debug, clap::Parser)]
#[command(about = "The C ABI beside the Rust library: round trips and the in-process scorer")]
struct Args {
    /// The C++ round-trip client (bench/c_side_by_side.sh builds it).
    #[arg(long, value_name = "BIN")]
    cpp_client: PathBuf,
    /// The C kernel timer (bench/c_side_by_side.sh builds it).
    #[arg(long, value_name = "BIN")]
    c_kernel: PathBuf,
    /// The Python interpreter of the Python client, when it is to run.
    #[arg(long, value_name = "BIN")]
    python: Option<PathBuf>,
    /// Frames per client run [default: 20000, 300 with --smoke].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    frames: Option<u64>,
    /// Rounds [default: 3, 1 with --smoke].
    #[arg(long, value_name = "R", value_parser = clap::value_parser!(u64).range(1..))]
    rounds: Option<u64>,
    /// Kernel calls per round [default: 3000, 200 with --smoke].
    #[arg(long, value_name = "C", value_parser = clap::value_parser!(u64).range(1..))]
    calls: Option<u64>,
    /// A short run whose figures mean nothing (CI).
    #[arg(long)]
    smoke: bool,
    #[command(flatten)]
    common: options::Common,
}

fn options() -> Options {
    let a = <Args as clap::Parser>::parse();
    let pick =
        |v: Option<u64>, full: u64, tiny: u64| v.unwrap_or(if a.smoke { tiny } else { full });
    Options {
        cpp_client: a.cpp_client.clone(),
        c_kernel: a.c_kernel.clone(),
        python: a.python.clone(),
        frames: pick(a.frames, 20_000, 300),
        rounds: pick(a.rounds, 3, 1) as usize,
        calls: pick(a.calls, 3000, 200) as usize,
        out: a.common.clone(),
    }
}

/// The pool as the C, C++ and Python programs read it: little-endian f32, frame after frame.
fn write_pool(path: &Path, f: &Frames) {
    let bytes: Vec<u8> = f
        .pool
        .iter()
        .flatten()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    std::fs::write(path, bytes).expect("writing the frame pool");
}

fn read_ns(path: &Path) -> Vec<u64> {
    let bytes = std::fs::read(path).expect("a client's times");
    bytes
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect()
}

/// bench/roundtrip.rs's client (`over_iceoryx`), against a `serve` already running.
fn rust_client(service: &str, f: &Frames, n: u64, spin: bool) -> Vec<u64> {
    let det = DetectorPublisher::new(service, 1, Head::Softmax, f.d as u32, Qos::default())
        .expect("publisher");
    let mut sub = VerdictSubscriber::new(service, Qos::default()).expect("subscriber");
    let t = Instant::now();
    while (det.scorers() == 0 || sub.scorers() == 0) && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut rtt = Vec::with_capacity(n as usize);
    for i in 0..n + WARMUP {
        let capture = monotonic_ns();
        let frame = Frame {
            frame_id: i,
            capture_ns: capture,
            boxes: &f.boxes,
            scores: &f.scores,
            labels: &f.labels,
            logits: &f.pool[i as usize % f.pool.len()],
        };
        det.publish(&frame).expect("publish");
        loop {
            let got = if spin {
                sub.receive()
            } else {
                sub.wait(Duration::from_secs(1))
            }
            .expect("receive");
            if let Some(b) = got {
                assert_eq!(b.header().frame_id, i, "verdicts arrive in order");
                break;
            }
            std::hint::spin_loop();
        }
        if i >= WARMUP {
            rtt.push(monotonic_ns() - capture);
        }
    }
    assert_eq!(sub.lost(), 0);
    rtt
}

/// Runs a client program that writes its round trips to `out`; panics with its stderr if it
/// fails.
fn run_client(mut cmd: Command, out: &Path) -> Vec<u64> {
    let o = cmd.output().expect("starting a client");
    assert!(
        o.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    read_ns(out)
}

/// One client's round trips; `id` is its detector id (each client its own).
fn client_run(
    o: &Options,
    client: &str,
    service: &str,
    pool: &Path,
    f: &Frames,
    spin: bool,
) -> Option<Vec<u64>> {
    let out = pool.with_extension(format!("{client}.ns"));
    let (n, warm, d) = (o.frames.to_string(), WARMUP.to_string(), f.d.to_string());
    let wait = if spin { "spin" } else { "event" };
    match client {
        "Rust" => Some(rust_client(service, f, o.frames, spin)),
        "C++" => {
            let mut c = Command::new(&o.cpp_client);
            c.args([
                service,
                pool.to_str().expect("utf-8"),
                &d,
                "2",
                &n,
                &warm,
                wait,
            ])
            .arg(&out);
            Some(run_client(c, &out))
        }
        _ => o.python.as_ref().map(|py| {
            let mut c = Command::new(py);
            c.current_dir(env!("CARGO_MANIFEST_DIR"))
                .arg("bench/python_roundtrip.py")
                .args(["--client", service, "--pool", pool.to_str().expect("utf-8")])
                .args([
                    "--dim",
                    &d,
                    "--frames",
                    &n,
                    "--warmup",
                    &warm,
                    "--detector-id",
                    "3",
                ])
                .arg(if spin { "--spin" } else { "--event" })
                .arg("--out-ns")
                .arg(&out);
            run_client(c, &out)
        }),
    }
}

/// Every client's round trips and its p50 per round: `rounds` turns against one `serve` in
/// the given wait mode. Rust and C++ swap places every round, so a drift of the machine within a
/// round does not favour one of them; a round's C++ - Rust p50 is a paired difference.
fn round_trips(
    o: &Options,
    model: &Path,
    pool: &Path,
    f: &Frames,
    spin: bool,
) -> (Vec<Histogram<u64>>, Vec<Vec<f64>>) {
    let service = format!("gmmdet-cbench-{}-{}", std::process::id(), monotonic_ns());
    let extra: &[&str] = if spin { &["--wait", "spin"] } else { &[] };
    let serve = ServeProcess::start(model, &service, extra);
    let mut hs: Vec<Histogram<u64>> = CLIENTS.iter().map(|_| hist()).collect();
    let mut p50s = Vec::with_capacity(o.rounds);
    for round in 0..o.rounds {
        let order: [usize; 3] = if round % 2 == 0 { [0, 1, 2] } else { [1, 0, 2] };
        let mut p50 = vec![f64::NAN; CLIENTS.len()];
        for c in order {
            eprintln!(
                "round trip, {} wait, round {round}: {}",
                if spin { "spin" } else { "event" },
                CLIENTS[c]
            );
            let ns = client_run(o, CLIENTS[c], &service, pool, f, spin).unwrap_or_default();
            if !ns.is_empty() {
                p50[c] = median_us(ns.iter().copied());
            }
            for v in ns {
                hs[c].saturating_record(v);
            }
        }
        p50s.push(p50);
    }
    serve.stop();
    (hs, p50s)
}

fn median_us(ns: impl IntoIterator<Item = u64>) -> f64 {
    let mut h = hist();
    ns.into_iter().for_each(|v| h.saturating_record(v.max(1)));
    us(&h, 0.5)
}

/// The Rust kernel's per-frame times: `calls` after the warm-up, as kernel.c times them.
fn rust_kernel(model: &Model, f: &Frames, calls: usize) -> Vec<u64> {
    let mut scorer = Scorer::new(model).expect("kernel");
    let mut out = vec![Verdict::default(); BATCH];
    let mut ns = Vec::with_capacity(calls);
    for i in 0..KERNEL_WARMUP + calls {
        let x = &f.pool[i % f.pool.len()];
        let t = monotonic_ns();
        scorer.score(x, &mut out, None).expect("shape");
        let dt = monotonic_ns() - t;
        if i >= KERNEL_WARMUP {
            ns.push(dt);
        }
    }
    ns
}

fn c_kernel(o: &Options, model: &Path, pool: &Path) -> Vec<u64> {
    let out = pool.with_extension("kernel.ns");
    let mut c = Command::new(&o.c_kernel);
    c.arg(model).arg(pool).arg(BATCH.to_string());
    c.args([KERNEL_WARMUP.to_string(), o.calls.to_string()])
        .arg(&out);
    run_client(c, &out)
}

/// Per-round medians (us) of the Rust kernel and the C scorer, alternating which goes first.
fn kernels(o: &Options, model: &Model, path: &Path, pool: &Path, f: &Frames) -> Vec<(f64, f64)> {
    (0..o.rounds.max(1) * 2)
        .map(|round| {
            eprintln!("kernel, round {round}");
            if round % 2 == 0 {
                let r = median_us(rust_kernel(model, f, o.calls));
                (r, median_us(c_kernel(o, path, pool)))
            } else {
                let c = median_us(c_kernel(o, path, pool));
                (median_us(rust_kernel(model, f, o.calls)), c)
            }
        })
        .collect()
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    let m = xs.len() / 2;
    if xs.len() % 2 == 1 {
        xs[m]
    } else {
        (xs[m - 1] + xs[m]) / 2.0
    }
}

/// One model's rows: round trips per wait mode and client, then the kernel comparison.
fn measure(
    o: &Options,
    name: &str,
    classes: usize,
    dir: &Path,
    md: &mut String,
) -> serde_json::Value {
    let model = random_model(classes, 5, 1);
    let path = dir.join(format!("{classes}.safetensors"));
    model.save(&path).expect("model");
    let f = Frames::new(classes, BATCH);
    let pool = dir.join(format!("{classes}.pool"));
    write_pool(&pool, &f);
    let mut rows = Vec::new();
    for (wait, spin) in [("spin", true), ("event", false)] {
        let (hs, p50s) = round_trips(o, &path, &pool, &f, spin);
        let rust_p50 = us(&hs[0], 0.5);
        for (c, (client, h)) in CLIENTS.iter().zip(&hs).enumerate() {
            if h.is_empty() {
                continue;
            }
            let (p50, p99, p999, max) = (
                us(h, 0.5),
                us(h, 0.99),
                us(h, 0.999),
                h.max() as f64 / 1000.0,
            );
            let paired: Vec<f64> = p50s.iter().map(|r| r[c] - r[0]).collect();
            let (lo, hi) = paired
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), d| {
                    (lo.min(*d), hi.max(*d))
                });
            let paired_median = median(paired.clone());
            *md += &format!("| {name} | {wait} | {client} | {p50:.1} | {p99:.1} | {p999:.1} | {max:.1} | {:+.1} | {paired_median:+.1} ({lo:+.1} .. {hi:+.1}) |\n", p50 - rust_p50);
            rows.push(json!({"model": name, "wait": wait, "client": client, "p50_us": p50, "p99_us": p99, "p999_us": p999, "max_us": max, "p50_minus_rust_us": p50 - rust_p50, "paired_round_p50_minus_rust_us": paired, "paired_median_us": paired_median, "frames": h.len()}));
        }
    }
    let k = kernels(o, &model, &path, &pool, &f);
    let (rust, c) = (
        median(k.iter().map(|r| r.0).collect()),
        median(k.iter().map(|r| r.1).collect()),
    );
    let ratios: Vec<f64> = k.iter().map(|(r, c)| c / r).collect();
    json!({"model": name, "round_trips": rows, "kernel": {"rust_median_us": rust, "c_median_us": c, "c_over_rust": c / rust, "rounds": k, "round_ratios": ratios}})
}

fn kernel_table(results: &[serde_json::Value]) -> String {
    let mut md = String::from("\n| model | Rust Scorer::score median us | C gmmdet_scorer_score median us | C / Rust | per-round C / Rust |\n|---|---|---|---|---|\n");
    for r in results {
        let k = &r["kernel"];
        let ratios: Vec<String> = k["round_ratios"]
            .as_array()
            .expect("ratios")
            .iter()
            .map(|x| format!("{:.3}", x.as_f64().unwrap_or(f64::NAN)))
            .collect();
        md += &format!(
            "| {} | {:.1} | {:.1} | {:.3} | {} |\n",
            r["model"].as_str().unwrap_or(""),
            k["rust_median_us"].as_f64().unwrap_or(f64::NAN),
            k["c_median_us"].as_f64().unwrap_or(f64::NAN),
            k["c_over_rust"].as_f64().unwrap_or(f64::NAN),
            ratios.join(", ")
        );
    }
    md
}

fn main() {
    let o = options();
    let dir = tempfile::tempdir().expect("temp dir");
    let mut md = format!(
        "{} frames of {BATCH} detections per client and wait mode ({} rounds of {} after {WARMUP} warm-up frames each; clients take turns against one `gmmdet serve`, Rust and C++ swapping places every round); kernel: {} calls per round after {KERNEL_WARMUP}, {} rounds alternating.\n\n| model | wait | client | p50 us | p99 us | p99.9 us | max us | p50 - Rust p50 us | per round: p50 - Rust p50, median (range) us |\n|---|---|---|---|---|---|---|---|---|\n",
        o.frames * o.rounds as u64, o.rounds, o.frames, o.calls, o.rounds.max(1) * 2
    );
    let results: Vec<serde_json::Value> = [("VOC-sized k=5", 15), ("COCO-sized k=5", 50)]
        .iter()
        .map(|(name, classes)| measure(&o, name, *classes, dir.path(), &mut md))
        .collect();
    md += &kernel_table(&results);
    let machine = Machine::this();
    let md = format!("{}\n\n{md}", machine.describe());
    let run = o.out.run_dir(&machine);
    let doc = json!({"frames_per_round": o.frames, "rounds": o.rounds, "kernel_calls": o.calls, "results": results});
    run.write(
        "c_side_by_side.json",
        serde_json::to_string_pretty(&doc).expect("json"),
    )
    .expect("write");
    run.write("c_side_by_side.md", &md).expect("write");
    print!("{md}");
}

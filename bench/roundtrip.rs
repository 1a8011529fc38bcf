//! End-to-end round trip: a detector publishes a 100-detection frame, `gmmdet serve` (a child
//! process) scores it, the detector receives the verdicts. Per model, in one run:
//!
//! - the transport floor: `serve --transport-only` (same payloads, no scoring), spin and event;
//! - the scored round trip, `--wait spin` and `--wait event`;
//! - both event round trips again with client and `serve` on one CPU;
//! - a conventional baseline: the same scorer behind a Unix domain socket, postcard-encoded;
//! - the in-process kernel time of the same frames (the target: spin p50 within floor + kernel + 2 us).
//!
//! `--transport-only` exists only in a build with the `hooks` feature; `cargo bench` builds the
//! binary with it (the crate's dev-dependency on itself turns it on).
//!
//! `cargo bench --bench roundtrip [-- --frames N | --quick] [--out DIR]` writes roundtrip.json,
//! roundtrip.md and roundtrip.png (latency CDFs) to DIR (default bench/results).

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use gmmdet_core::model::Head;
use gmmdet_core::random_model;
use gmmdet_core::Frame;
use gmmdet_core::{Model, Scorer, Verdict};
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_testkit::frames::{hist, us, Frames};
use gmmdet_testkit::machine::Machine;
use gmmdet_testkit::{options, Child, ServeProcess, Stderr};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use serde_json::json;

const BATCH: usize = 100;

#[derive(Serialize, Deserialize)]
struct WireFrame {
    frame_id: u64,
    dim: u32,
    logits: Vec<f32>,
}

#[derive(Serialize, Deserialize)]
struct WireVerdict {
    max_log_likelihood: f32,
    best_class: u32,
    flags: u32,
}

/// Round trips through `gmmdet serve`; the client busy-polls (`spin`) or sleeps on the event.
fn over_iceoryx(
    model: &Path,
    f: &Frames,
    n: u64,
    serve_args: &[&str],
    spin: bool,
) -> Histogram<u64> {
    let service = format!("gmmdet-bench-{}-{}", std::process::id(), monotonic_ns());
    let child = ServeProcess::start(model, &service, serve_args);
    let det = DetectorPublisher::new(&service, 1, Head::Softmax, f.d as u32, Qos::default())
        .expect("publisher");
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).expect("subscriber");
    let t = Instant::now();
    while (det.scorers() == 0 || sub.scorers() == 0) && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut h = hist();
    for i in 0..n + 200 {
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
        if i >= 200 {
            h.saturating_record(monotonic_ns() - capture); // the first 200 warm up
        }
    }
    assert_eq!(sub.lost(), 0);
    child.stop();
    h
}

/// Runs `f` with this thread, and the processes it starts (affinity is inherited), on the first
/// CPU it may use: the event round trip with both sides on one CPU (on a VM, waking a process on
/// another vCPU can cost far more than a context switch on the same one).
fn on_one_cpu<T>(f: impl FnOnce() -> T) -> T {
    use rustix::thread::{sched_getaffinity, sched_setaffinity, CpuSet};
    let all = sched_getaffinity(None).expect("affinity");
    let first = (0..CpuSet::MAX_CPU)
        .find(|&c| all.is_set(c))
        .expect("a CPU");
    let mut one = CpuSet::new();
    one.set(first);
    sched_setaffinity(None, &one).expect("pinning to one CPU");
    let r = f();
    sched_setaffinity(None, &all).expect("restoring the affinity");
    r
}

/// The conventional design: the same scorer behind a Unix domain socket, postcard frames.
fn uds_server(path: &str, model: &str) {
    let model = Model::load(Path::new(model)).expect("model");
    let mut scorer = Scorer::new(&model).expect("kernel");
    let listener = UnixListener::bind(path).expect("bind");
    println!("ready: scoring on {path}");
    std::io::stdout().flush().expect("stdout");
    let (mut s, _) = listener.accept().expect("accept");
    let mut len = [0u8; 4];
    let mut buf = Vec::new();
    let mut verdicts = vec![Verdict::default(); BATCH];
    while s.read_exact(&mut len).is_ok() {
        buf.resize(u32::from_le_bytes(len) as usize, 0);
        s.read_exact(&mut buf).expect("frame");
        let f: WireFrame = postcard::from_bytes(&buf).expect("decode");
        let n = f.logits.len() / f.dim as usize;
        verdicts.resize(n, Verdict::default());
        scorer.score(&f.logits, &mut verdicts, None).expect("shape");
        let out: Vec<WireVerdict> = verdicts
            .iter()
            .map(|v| WireVerdict {
                max_log_likelihood: v.max_log_likelihood,
                best_class: v.best_class,
                flags: v.flags,
            })
            .collect();
        let bytes = postcard::to_allocvec(&out).expect("encode");
        s.write_all(&(bytes.len() as u32).to_le_bytes())
            .and_then(|_| s.write_all(&bytes))
            .expect("reply");
    }
}

fn over_uds(model: &Path, f: &Frames, n: u64) -> Histogram<u64> {
    let path = std::env::temp_dir().join(format!("gmmdet-bench-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let mut child = Child::spawn(
        Command::new(std::env::current_exe().expect("self")).args([
            "--uds-server",
            path.to_str().expect("utf-8"),
            model.to_str().expect("utf-8"),
        ]),
        Stderr::AsSet,
        "the Unix-socket scorer",
    )
    .expect("starting the Unix-socket scorer");
    child
        .wait_ready(Duration::from_secs(30))
        .expect("the Unix-socket scorer ready");
    let mut s = UnixStream::connect(&path).expect("connect");
    let mut h = hist();
    let mut len = [0u8; 4];
    let mut buf = Vec::new();
    for i in 0..n + 200 {
        let capture = monotonic_ns();
        let bytes = postcard::to_allocvec(&WireFrame {
            frame_id: i,
            dim: f.d as u32,
            logits: f.pool[i as usize % f.pool.len()].clone(),
        })
        .expect("encode");
        s.write_all(&(bytes.len() as u32).to_le_bytes())
            .and_then(|_| s.write_all(&bytes))
            .expect("send");
        s.read_exact(&mut len).expect("reply");
        buf.resize(u32::from_le_bytes(len) as usize, 0);
        s.read_exact(&mut buf).expect("reply");
        let v: Vec<WireVerdict> = postcard::from_bytes(&buf).expect("decode");
        assert_eq!(v.len(), BATCH);
        if i >= 200 {
            h.saturating_record(monotonic_ns() - capture);
        }
    }
    drop(s);
    let _ = child.reap();
    let _ = std::fs::remove_file(&path);
    h
}

fn kernel_median_us(model: &Model, f: &Frames) -> f64 {
    let mut scorer = Scorer::new(model).expect("kernel");
    let mut out = vec![Verdict::default(); BATCH];
    let mut h = hist();
    for i in 0..3000 {
        let t = Instant::now();
        scorer
            .score(&f.pool[i % f.pool.len()], &mut out, None)
            .expect("shape");
        h.saturating_record(t.elapsed().as_nanos().max(1) as u64);
    }
    h.value_at_quantile(0.5) as f64 / 1000.0
}

fn plot(path: &str, series: &[(String, Histogram<u64>)]) -> Result<(), Box<dyn std::error::Error>> {
    use plotters::prelude::*;
    let font = [
        "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/truetype/dejavu/DejaVuSansMono.ttf",
    ]
    .iter()
    .find_map(|p| std::fs::read(p).ok())
    .ok_or("no DejaVu font for the plot's text")?;
    plotters::style::register_font(
        "sans-serif",
        FontStyle::Normal,
        Box::leak(font.into_boxed_slice()),
    )
    .map_err(|_| "font")?;
    let xmax = series
        .iter()
        .map(|(_, h)| h.value_at_quantile(0.999) as f64 / 1000.0)
        .fold(1.0, f64::max)
        * 1.5;
    let xmin = series
        .iter()
        .map(|(_, h)| h.min() as f64 / 1000.0)
        .fold(f64::INFINITY, f64::min)
        .max(0.5)
        * 0.8;
    let root = BitMapBackend::new(path, (1100, 650)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "gmmdet round trip, 100-detection frames (CDF up to p99.9)",
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d((xmin..xmax).log_scale(), 0f64..1f64)?;
    chart
        .configure_mesh()
        .x_desc("round trip, microseconds (log scale)")
        .y_desc("fraction of frames")
        .draw()?;
    for (i, (name, h)) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let pts: Vec<(f64, f64)> = (0..=999)
            .map(|q| q as f64 / 1000.0)
            .map(|q| (h.value_at_quantile(q) as f64 / 1000.0, q))
            .collect();
        chart
            .draw_series(LineSeries::new(pts, color.stroke_width(2)))?
            .label(name.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()?;
    root.present()?;
    Ok(())
}

#[derive(Debug, clap::Parser)]
#[command(
    about = "Detector to gmmdet serve to detector over iceoryx2, against the transport floor"
)]
struct Args {
    /// Frames per row [default: 100000, 2000 with --quick].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    frames: Option<u64>,
    /// Fewer frames: a smoke run whose figures mean nothing.
    #[arg(long)]
    quick: bool,
    #[command(flatten)]
    common: options::Common,
}

/// Frames per row and where the results go.
fn frames_and_out() -> (u64, options::Common) {
    let a = <Args as clap::Parser>::parse();
    let n = a.frames.unwrap_or(if a.quick { 2000 } else { 100_000 });
    (n, a.common)
}

/// Every round trip of one model, labelled, and the least of the in-process kernel medians.
fn measure_model(
    path: &Path,
    model: &Model,
    f: &Frames,
    n: u64,
) -> (Vec<(&'static str, Histogram<u64>)>, f64) {
    // The in-process kernel is timed before the runs and just before and after the spin
    // run it is compared with, and the least median kept: on a shared machine one
    // measurement can catch a neighbour.
    let mut kernel = kernel_median_us(model, f);
    let runs = vec![
        (
            "transport floor, spin",
            over_iceoryx(path, f, n, &["--transport-only", "--wait", "spin"], true),
        ),
        (
            "transport floor, event",
            over_iceoryx(path, f, n, &["--transport-only"], false),
        ),
        ("gmmdet serve, spin", {
            kernel = kernel.min(kernel_median_us(model, f));
            let h = over_iceoryx(path, f, n, &["--wait", "spin"], true);
            kernel = kernel.min(kernel_median_us(model, f));
            h
        }),
        ("gmmdet serve, event", over_iceoryx(path, f, n, &[], false)),
        ("Unix socket + postcard", over_uds(path, f, n)),
        (
            "transport floor, event, one CPU",
            on_one_cpu(|| over_iceoryx(path, f, n, &["--transport-only"], false)),
        ),
        (
            "gmmdet serve, event, one CPU",
            on_one_cpu(|| over_iceoryx(path, f, n, &[], false)),
        ),
    ];
    (runs, kernel)
}

/// The model's differences of medians (spin over floor and kernel, event over spin, UDS over
/// spin), as JSON and as the line printed.
fn summarise(
    name: &str,
    runs: &[(&str, Histogram<u64>)],
    kernel: f64,
) -> (serde_json::Value, String) {
    let p50 = |label: &str| {
        let (_, h) = runs
            .iter()
            .find(|r| r.0 == label)
            .expect("a row of this run");
        us(h, 0.5)
    };
    let (floor, spin, event, uds, event_one) = (
        p50("transport floor, spin"),
        p50("gmmdet serve, spin"),
        p50("gmmdet serve, event"),
        p50("Unix socket + postcard"),
        p50("gmmdet serve, event, one CPU"),
    );
    let summary = json!({"model": name, "kernel_median_us": kernel, "spin_p50_minus_floor_minus_kernel_us": spin - floor - kernel,
                        "event_p50_minus_spin_p50_us": event - spin, "event_one_cpu_p50_minus_spin_p50_us": event_one - spin,
                        "uds_over_iceoryx_spin": uds / spin});
    let line = format!("{name}: floor {floor:.1} us, kernel {kernel:.1} us, spin {spin:.1} us (floor + kernel + {:.1}), event {event:.1} us (spin + {:.1}), event on one CPU {event_one:.1} us (spin + {:.1}), UDS {uds:.1} us ({:.2}x spin)",
             spin - floor - kernel, event - spin, event_one - spin, uds / spin);
    (summary, line)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--uds-server") {
        return uds_server(&args[i + 1], &args[i + 2]);
    }
    let (n, out) = frames_and_out();
    let dir = tempfile::tempdir().expect("temp dir");
    let mut rows = Vec::new();
    let mut md = format!("{n} frames per row, 100 detections each.\n\n| model | path | p50 us | p99 us | p99.9 us | max us |\n|---|---|---|---|---|---|\n");
    let mut curves = Vec::new();
    let mut summary = Vec::new();
    for (name, classes) in [("VOC-sized k=5", 15), ("COCO-sized k=5", 50)] {
        let model = random_model(classes, 5, 1);
        let path = dir.path().join(format!("{classes}.safetensors"));
        model.save(&path).expect("model");
        let f = Frames::new(classes, BATCH);
        let (runs, kernel) = measure_model(&path, &model, &f, n);
        for (label, h) in &runs {
            md += &format!(
                "| {name} | {label} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
                us(h, 0.5),
                us(h, 0.99),
                us(h, 0.999),
                h.max() as f64 / 1000.0
            );
            rows.push(json!({"model": name, "path": label, "p50_us": us(h, 0.5), "p99_us": us(h, 0.99), "p999_us": us(h, 0.999), "max_us": h.max() as f64 / 1000.0, "frames": h.len()}));
            curves.push((format!("{name}: {label}"), h.clone()));
        }
        let (s, line) = summarise(name, &runs, kernel);
        summary.push(s);
        md += &format!("| {name} | kernel alone (in process) | {kernel:.1} | | | |\n");
        println!("{line}");
    }
    let machine = Machine::this();
    md = format!("{}\n\n{md}", machine.describe());
    let run = out.run_dir(&machine);
    run.write(
        "roundtrip.json",
        serde_json::to_string_pretty(&json!({"frames": n, "results": rows, "summary": summary}))
            .expect("json"),
    )
    .expect("write");
    run.write("roundtrip.md", &md).expect("write");
    if let Err(e) = plot(&run.path().join("roundtrip.png").to_string_lossy(), &curves) {
        eprintln!("no plot: {e}");
    }
    println!("{md}");
}

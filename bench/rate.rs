//! Latency at the detector's real rate: a detector publishes 20-detection frames (VOC-sized
//! model, D = 16) to `gmmdet serve` (a child process) at 30 Hz, at 100 Hz and back to back
//! (the next frame as soon as the verdicts arrive), for each wait mode of `serve` (event, spin,
//! adaptive), with the two processes where the scheduler puts them and pinned to two different
//! CPUs. Per setting:
//!
//! - the round trip, detector publish -> verdicts received, timed by the client, which
//!   busy-polls for its verdicts in every mode (so the modes differ only in how `serve` waits);
//! - `serve`'s own scoring time, from the verdict header's receive_ns to its publish_ns;
//! - the round trip minus that scoring time, frame by frame: transport and wake-ups;
//! - `serve`'s CPU time per second of wall time over the timed frames (% of one core): its main
//!   thread (the hot loop; schedstat) and its other threads (the process's CPU-time clock,
//!   `clock_getcpuclockid`, minus the main thread). The JSON has the raw counts, with
//!   /proc/PID/stat's utime + stime (getrusage's figure, in ticks) as a cross-check.
//!
//! `cargo bench --bench rate [-- --frames N | --smoke] [--out DIR]` writes rate.json and rate.md
//! to DIR (default bench/results). N frames are timed per setting (default 300, and at least
//! 2 s of them), after warm-up frames at the same rate (the adaptive predictor needs eight
//! periods).

use std::path::Path;
use std::process::Child;
use std::time::{Duration, Instant};

use gmmdet_core::model::Head;
use gmmdet_core::random_model;
use gmmdet_core::Frame;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_testkit::frames::{hist, us, Frames};
use gmmdet_testkit::machine::Machine;
use gmmdet_testkit::{options, ServeProcess};
use hdrhistogram::Histogram;
use serde_json::json;

const DETECTIONS: usize = 20;
const CLASSES: usize = 15;
const MODES: [&str; 3] = ["event", "spin", "adaptive"];

/// The detector's pace: frames per second, or `None` for back to back.
#[derive(Clone, Copy)]
struct Rate(Option<f64>);

impl Rate {
    fn label(self) -> String {
        self.0
            .map_or("back to back".to_string(), |hz| format!("{hz} Hz"))
    }
    /// Untimed frames first: at a rate, enough for the adaptive predictor's window (and a
    /// second of it); back to back, as many as the round-trip bench.
    fn warm_up(self, smoke: bool) -> u64 {
        match (self.0, smoke) {
            (Some(_), true) => 12,
            (Some(hz), false) => (hz as u64).max(20),
            (None, _) => 200,
        }
    }
}

/// A process's CPU time so far: all threads (ns, its CPU-time clock), its main thread, the
/// scorer's hot loop (ns, schedstat: behind by up to one scheduler tick while it runs), and as
/// /proc/PID/stat counts it (utime + stime, clock ticks).
#[derive(Clone, Copy)]
struct CpuTime {
    exact_ns: u64,
    main_ns: u64,
    ticks: u64,
}

fn cpu_time(pid: u32) -> CpuTime {
    let mut clock: libc::clockid_t = 0;
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: both are valid, writable out-parameters; the child is alive (not yet waited for).
    let ok = unsafe {
        libc::clock_getcpuclockid(pid as libc::pid_t, &mut clock) == 0
            && libc::clock_gettime(clock, &mut t) == 0
    };
    assert!(ok, "the child's CPU-time clock");
    let exact_ns = t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64;
    let main_ns = std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/schedstat"))
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .expect("the child's main thread's schedstat");
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("the child's stat");
    // Fields after the command name (which may hold spaces) start at the state, field 3;
    // utime and stime are fields 14 and 15.
    let after_name = &stat[stat.rfind(')').expect("stat has a command name") + 2..];
    let fields: Vec<u64> = after_name
        .split_whitespace()
        .skip(11)
        .take(2)
        .map(|f| f.parse().expect("a tick count"))
        .collect();
    CpuTime {
        exact_ns,
        main_ns,
        ticks: fields.iter().sum(),
    }
}

/// /proc/PID/stat's tick rate.
fn ticks_per_s() -> i64 {
    // SAFETY: sysconf only reads a configuration value.
    unsafe { libc::sysconf(libc::_SC_CLK_TCK) }
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

/// One setting's figures.
struct Run {
    round_trip: Histogram<u64>,
    scoring: Histogram<u64>,
    rest: Histogram<u64>,
    /// % of one core: the hot loop's thread, serve's other threads, all of them (exact).
    cpu_hot: f64,
    cpu_other: f64,
    cpu_share: f64,
    /// The raw counts behind them: serve's CPU time (ns, all threads; ticks of
    /// /proc/PID/stat) over `wall_s`.
    cpu_ns: u64,
    cpu_ticks: u64,
    wall_s: f64,
    load_before: String,
    load_after: String,
}

/// Waits until `due` (a sleep, then a short spin: the sleep's timer slack would otherwise
/// delay every frame by tens of microseconds, not the detector's jitter we want to model).
fn wait_until(due: Instant) {
    let now = Instant::now();
    if due > now + Duration::from_micros(200) {
        std::thread::sleep(due - now - Duration::from_micros(200));
    }
    while Instant::now() < due {
        std::hint::spin_loop();
    }
}

/// Where the two processes run: wherever the scheduler puts them, or apart (the detector on
/// the first CPU it may use, serve on the next), as an operator can pin them.
#[derive(Clone, Copy, PartialEq)]
enum Placement {
    Free,
    Apart,
}

impl Placement {
    fn label(self) -> &'static str {
        match self {
            Placement::Free => "unpinned",
            Placement::Apart => "pinned apart",
        }
    }
}

/// Pins this thread and `child` to two different CPUs; returns this thread's affinity before.
fn pin_apart(child: &Child) -> rustix::thread::CpuSet {
    use rustix::thread::{sched_getaffinity, sched_setaffinity, CpuSet};
    let all = sched_getaffinity(None).expect("affinity");
    let mut cpus = (0..CpuSet::MAX_CPU).filter(|&c| all.is_set(c));
    let (Some(mine), Some(theirs)) = (cpus.next(), cpus.next()) else {
        panic!("pinning apart needs two CPUs");
    };
    let one = |c| {
        let mut s = CpuSet::new();
        s.set(c);
        s
    };
    sched_setaffinity(None, &one(mine)).expect("pinning the detector");
    sched_setaffinity(Some(rustix::process::Pid::from_child(child)), &one(theirs))
        .expect("pinning serve");
    all
}

/// `frames` timed frames (after the warm-up) from a detector at `rate` to a fresh `serve --wait
/// mode`; the client busy-polls for each frame's verdicts.
fn measure(
    model: &Path,
    f: &Frames,
    (placement, mode, rate): (Placement, &str, Rate),
    frames: u64,
    smoke: bool,
) -> Run {
    let service = format!("gmmdet-rate-{}-{}", std::process::id(), monotonic_ns());
    let child = ServeProcess::start(model, &service, &["--wait", mode]);
    let affinity = (placement == Placement::Apart).then(|| pin_apart(&child.proc.child));
    let det = DetectorPublisher::new(
        &service,
        1,
        Head::Softmax,
        CLASSES as u32 + 1,
        Qos::default(),
    )
    .expect("publisher");
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).expect("subscriber");
    let t = Instant::now();
    while (det.scorers() == 0 || sub.scorers() == 0) && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let warm_up = rate.warm_up(smoke);
    let period = rate.0.map(|hz| Duration::from_secs_f64(1.0 / hz));
    let (mut round_trip, mut scoring, mut rest) = (hist(), hist(), hist());
    let load_before = loadavg();
    let start = Instant::now();
    let (mut cpu0, mut wall0) = (cpu_time(child.proc.child.id()), Instant::now());
    // At least `min_wall` of timed frames, so that the CPU counters' granularity (a scheduler
    // tick) is a small part of the time measured.
    let min_wall = Duration::from_secs_f64(if smoke { 0.2 } else { 2.0 });
    let mut i = 0;
    while i < warm_up + frames || wall0.elapsed() < min_wall {
        if let Some(p) = period {
            wait_until(start + p * i as u32);
        }
        if i == warm_up {
            (cpu0, wall0) = (cpu_time(child.proc.child.id()), Instant::now());
        }
        let t0 = monotonic_ns();
        det.publish(&Frame {
            frame_id: i,
            capture_ns: t0,
            boxes: &f.boxes,
            scores: &f.scores,
            labels: &f.labels,
            logits: &f.pool[i as usize % f.pool.len()],
        })
        .expect("publish");
        let b = loop {
            if let Some(b) = sub.receive().expect("receive") {
                break b;
            }
            std::hint::spin_loop();
        };
        let t1 = monotonic_ns();
        let h = b.header();
        assert_eq!(h.frame_id, i, "verdicts arrive in order");
        assert_eq!(b.verdicts().len(), DETECTIONS);
        if i >= warm_up {
            let rt = t1 - t0;
            let own = h.publish_ns.saturating_sub(h.receive_ns);
            round_trip.saturating_record(rt.max(1));
            scoring.saturating_record(own.max(1));
            rest.saturating_record(rt.saturating_sub(own).max(1));
        }
        i += 1;
    }
    let (cpu1, wall) = (cpu_time(child.proc.child.id()), wall0.elapsed());
    let load_after = loadavg();
    assert_eq!(sub.lost(), 0, "no verdict lost");
    child.stop();
    if let Some(all) = affinity {
        rustix::thread::sched_setaffinity(None, &all).expect("restoring the affinity");
    }
    let wall_ns = wall.as_nanos() as f64;
    Run {
        round_trip,
        scoring,
        rest,
        cpu_hot: 100.0 * (cpu1.main_ns - cpu0.main_ns) as f64 / wall_ns,
        cpu_other: 100.0 * (cpu1.exact_ns - cpu0.exact_ns) as f64 / wall_ns
            - 100.0 * (cpu1.main_ns - cpu0.main_ns) as f64 / wall_ns,
        cpu_share: 100.0 * (cpu1.exact_ns - cpu0.exact_ns) as f64 / wall_ns,
        cpu_ns: cpu1.exact_ns - cpu0.exact_ns,
        cpu_ticks: cpu1.ticks - cpu0.ticks,
        wall_s: wall.as_secs_f64(),
        load_before,
        load_after,
    }
}

/// How far behind a running thread's schedstat may be at each read: one scheduler tick (10 ms
/// at the coarsest, HZ = 100).
const TICK_LAG_S: f64 = 0.010;

impl Run {
    /// The hot loop's share as shown: a reading above 100% by no more than the counter's lag
    /// (two reads, each up to a tick behind) is a saturated core, 100%; `None` past that, which
    /// would be a measurement error.
    fn hot_shown(&self) -> Option<f64> {
        let allowance = 100.0 * 2.0 * TICK_LAG_S / self.wall_s;
        (self.cpu_hot <= 100.0 + allowance).then(|| self.cpu_hot.min(100.0))
    }

    /// The other threads' share (the control thread's polls); a reading below zero by the
    /// same lag is zero.
    fn other_shown(&self) -> f64 {
        self.cpu_other.max(0.0)
    }
}

#[derive(Debug, clap::Parser)]
#[command(about = "The scorer's CPU and latency at steady detector rates, per wait mode")]
struct Args {
    /// Frames per row [default: 300, 30 with --smoke].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    frames: Option<u64>,
    /// A short run whose figures mean nothing (CI).
    #[arg(long)]
    smoke: bool,
    #[command(flatten)]
    common: options::Common,
}

/// Frames per row, the results directory, and whether this is a smoke run.
fn args() -> (u64, options::Common, bool) {
    let a = <Args as clap::Parser>::parse();
    let frames = a.frames.unwrap_or(if a.smoke { 30 } else { 300 });
    (frames, a.common, a.smoke)
}

/// One measured setting.
struct Row {
    placement: Placement,
    rate: String,
    mode: &'static str,
    run: Run,
}

/// The goals at 30 Hz for one placement, against the figures: adaptive's scoring p50
/// within 1.2x of the back-to-back one (spin mode's, the warmest), its round trip p50 within
/// 5 us of spin's at 30 Hz, and under 10% of one core.
fn goals(rows: &[Row], placement: Placement) -> (serde_json::Value, String) {
    let find = |rate: &str, mode: &str| {
        rows.iter()
            .find(|r| r.placement == placement && r.rate == rate && r.mode == mode)
            .map(|r| &r.run)
            .expect("every setting ran")
    };
    let (adaptive, spin, b2b) = (
        find("30 Hz", "adaptive"),
        find("30 Hz", "spin"),
        find("back to back", "spin"),
    );
    let scoring_ratio = us(&adaptive.scoring, 0.5) / us(&b2b.scoring, 0.5);
    let rt_over_spin = us(&adaptive.round_trip, 0.5) - us(&spin.round_trip, 0.5);
    let cpu = adaptive.cpu_share;
    let met = |ok: bool| if ok { "met" } else { "not met" };
    let md = format!(
        "Goals at 30 Hz, adaptive, {}:\n\n\
         - serve's scoring p50 {:.1} us = {scoring_ratio:.2}x the back-to-back p50 ({:.1} us, spin): goal 1.2x, {}\n\
         - round trip p50 {:.1} us = spin's at 30 Hz ({:.1} us) {rt_over_spin:+.1} us: goal within 5 us, {}\n\
         - CPU {cpu:.1}% of one core (all of serve's threads): goal under 10%, {}\n",
        placement.label(),
        us(&adaptive.scoring, 0.5),
        us(&b2b.scoring, 0.5),
        met(scoring_ratio <= 1.2),
        us(&adaptive.round_trip, 0.5),
        us(&spin.round_trip, 0.5),
        met(rt_over_spin <= 5.0),
        met(cpu < 10.0),
    );
    let json = json!({
        "placement": placement.label(),
        "scoring_p50_over_back_to_back": scoring_ratio, "scoring_goal_met": scoring_ratio <= 1.2,
        "round_trip_p50_minus_spin_us": rt_over_spin, "round_trip_goal_met": rt_over_spin <= 5.0,
        "cpu_percent_of_one_core": cpu, "cpu_goal_met": cpu < 10.0,
    });
    (json, md)
}

const PLACEMENTS: [Placement; 2] = [Placement::Free, Placement::Apart];

/// Every placement, rate and mode, printed as it goes.
fn measure_all(model_path: &Path, f: &Frames, frames: u64, smoke: bool) -> Vec<Row> {
    let mut rows = Vec::new();
    for placement in PLACEMENTS {
        for rate in [Rate(None), Rate(Some(100.0)), Rate(Some(30.0))] {
            for mode in MODES {
                let run = measure(model_path, f, (placement, mode, rate), frames, smoke);
                println!(
                    "{:>12} {:>12} {mode:>8}: round trip p50 {:.1} us, scoring p50 {:.1} us, CPU {:.1}% + {:.1}%",
                    placement.label(),
                    rate.label(),
                    us(&run.round_trip, 0.5),
                    us(&run.scoring, 0.5),
                    run.cpu_hot,
                    run.cpu_other
                );
                rows.push(Row {
                    placement,
                    rate: rate.label(),
                    mode,
                    run,
                });
            }
        }
    }
    rows
}

fn table(rows: &[Row]) -> (String, Vec<serde_json::Value>) {
    let mut md = String::from(
        "| processes | detector rate | serve --wait | round trip p50 us | p99 us | serve scoring p50 us | p99 us | round trip - scoring p50 us | serve CPU, hot loop, % of one core | other threads, % of one core | loadavg before -> after |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut json_rows = Vec::new();
    for Row {
        placement,
        rate,
        mode,
        run: r,
    } in rows
    {
        md += &format!(
            "| {} | {rate} | {mode} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {} -> {} |\n",
            placement.label(),
            us(&r.round_trip, 0.5),
            us(&r.round_trip, 0.99),
            us(&r.scoring, 0.5),
            us(&r.scoring, 0.99),
            us(&r.rest, 0.5),
            r.hot_shown().unwrap_or(100.0),
            r.other_shown(),
            r.load_before,
            r.load_after
        );
        json_rows.push(json!({
            "processes": placement.label(), "rate": rate, "wait": mode, "frames": r.round_trip.len(), "wall_s": r.wall_s,
            "round_trip_p50_us": us(&r.round_trip, 0.5), "round_trip_p99_us": us(&r.round_trip, 0.99),
            "round_trip_max_us": r.round_trip.max() as f64 / 1000.0,
            "scoring_p50_us": us(&r.scoring, 0.5), "scoring_p99_us": us(&r.scoring, 0.99),
            "rest_p50_us": us(&r.rest, 0.5), "rest_p99_us": us(&r.rest, 0.99),
            "cpu_hot_loop_percent_of_one_core": r.hot_shown(), "cpu_other_threads_percent_of_one_core": r.other_shown(),
            "serve_cpu_ns": r.cpu_ns, "serve_cpu_stat_ticks": r.cpu_ticks, "ticks_per_s": ticks_per_s(),
            "loadavg_before": r.load_before, "loadavg_after": r.load_after,
        }));
    }
    (md, json_rows)
}

fn main() {
    let (frames, out, smoke) = args();
    let dir = tempfile::tempdir().expect("temp dir");
    let model_path = dir.path().join("voc.safetensors");
    random_model(CLASSES, 5, 1)
        .save(&model_path)
        .expect("model");
    let f = Frames::new(CLASSES, DETECTIONS);
    let load_start = loadavg();
    let rows = measure_all(&model_path, &f, frames, smoke);
    let load_end = loadavg();
    // One thread above 100% of one core is a measurement error: write nothing.
    if let Some(r) = rows.iter().find(|r| r.run.hot_shown().is_none()) {
        eprintln!(
            "rate bench: {} {} {}: the hot loop's thread at {:.2}% of one core is impossible; nothing written",
            r.placement.label(),
            r.rate,
            r.mode,
            r.run.cpu_hot
        );
        std::process::exit(1);
    }
    let this = Machine::this();
    let machine = this.describe();
    let (table_md, json_rows) = table(&rows);
    let mut md = format!(
        "{machine}; {frames} timed frames per row (at least 2 s of them), {DETECTIONS} detections \
         each, VOC-sized model (15 classes, k = 5, D = 16). Load average {load_start} at the start, \
         {load_end} at the end.\n\n{table_md}"
    );
    let mut goals_json = Vec::new();
    for placement in PLACEMENTS {
        let (j, g) = goals(&rows, placement);
        md += &format!("\n{g}");
        goals_json.push(j);
    }
    let run = out.run_dir(&this);
    let json = json!({
        "machine": machine, "frames": frames, "detections": DETECTIONS, "classes": CLASSES,
        "components": 5, "dim": CLASSES + 1, "loadavg_start": load_start, "loadavg_end": load_end,
        "smoke": smoke, "results": json_rows, "goals_30hz": goals_json,
    });
    run.write(
        "rate.json",
        serde_json::to_string_pretty(&json).expect("json"),
    )
    .expect("write");
    run.write("rate.md", &md).expect("write");
    println!("{md}");
}

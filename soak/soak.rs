//! The soak: `gmmdet serve` under a steady load of two `gmmdet synthetic-detector` processes and
//! three verdict subscribers (this binary re-executed with `--subscriber`), for a long run with
//! faults on a schedule: the scorer SIGKILLed and restarted three times, the detectors three
//! times between them, one subscriber SIGSTOPped and continued. At the end, for every
//! subscriber, the frames it received plus those it counted lost must equal what the detectors
//! published, exactly, and the scorer's resident memory must not grow over its last,
//! longest-lived instance.
//!
//! `cargo bench --bench soak -- [--frames N] [--rate HZ] [--model PATH] [--out DIR]` writes
//! soak.json and soak.md into the run's dated directory under DIR (default bench/results);
//! exits 1 when a check fails.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use gmmdet_ipc::signals::Signals;
use gmmdet_ipc::{monotonic_ns, Qos, VerdictSubscriber};
use gmmdet_testkit::machine::Machine;
use gmmdet_testkit::options;
use gmmdet_testkit::results::RunDir;
use gmmdet_testkit::Stderr;
use hdrhistogram::Histogram;
use rustix::process::{Pid, Signal};
use serde::{Deserialize, Serialize};
use serde_json::json;

const DETECTORS: usize = 2;
const SUBSCRIBERS: usize = 3;
/// The subscriber that is SIGSTOPped for a while.
const STALLED: usize = 2;
/// The scorer's RSS is first read this long after its `ready:` line (its pages touched by then).
const RSS_SETTLE: Duration = Duration::from_secs(1);
const RSS_GROWTH_LIMIT_BYTES: u64 = 1_000_000;
/// How long every subscriber gets to balance once the detectors stopped.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(30);
const LINE_TIMEOUT: Duration = Duration::from_secs(30);
const PROGRESS_EVERY: Duration = Duration::from_millis(100);
const POLL: Duration = Duration::from_millis(5);
/// A lone frame's detector publishes once and would publish again only after 100 s: it is
/// stopped as soon as every subscriber has its frame.
const LONE_RATE: f64 = 0.01;

/// Faults, each fired once the detectors have published this share of the frames. The last
/// scorer kill comes at 40% so that its successor, which the RSS check watches, lives longest;
/// no two faults overlap (a subscriber stalled across a scorer restart is another test).
const SCHEDULE: &[(f64, Fault)] = &[
    (0.08, Fault::KillServe),
    (0.16, Fault::KillDetector(1)),
    (0.24, Fault::KillServe),
    (0.32, Fault::StopSubscriber),
    (0.36, Fault::ContinueSubscriber),
    (0.40, Fault::KillServe),
    (0.55, Fault::KillDetector(0)),
    (0.70, Fault::KillDetector(1)),
];

#[derive(Debug, Clone, Copy)]
enum Fault {
    KillServe,
    KillDetector(usize),
    StopSubscriber,
    ContinueSubscriber,
}

fn main() -> ExitCode {
    match mode(<Args as clap::Parser>::parse()) {
        Mode::Subscriber(a) => match run_subscriber(&a) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("soak subscriber {}: {e:#}", a.name);
                ExitCode::FAILURE
            }
        },
        Mode::Soak(a) => match run_soak(&a) {
            Ok(true) => ExitCode::SUCCESS,
            Ok(false) => {
                eprintln!("soak: a check failed (see the report above)");
                ExitCode::FAILURE
            }
            Err(e) => {
                eprintln!("soak: {e:#}");
                ExitCode::FAILURE
            }
        },
    }
}

// ---------------------------------------------------------------------------------------------
// Arguments

/// The soak's flags, parsed by clap (a bad one is an error naming it, exit 2). The soak runs
/// its subscribers as this binary again with the hidden `--subscriber` flags.
#[derive(clap::Parser)]
#[command(name = "soak")]
struct Args {
    /// Frames the two detectors publish together.
    #[arg(long, value_name = "N", default_value_t = 1_000_000,
          value_parser = clap::value_parser!(u64).range(1000..=10_000_000_000))]
    frames: u64,
    /// Frames per second of each detector, 1 to 100000.
    #[arg(long, value_name = "HZ", default_value_t = 2000.0, value_parser = rate)]
    rate: f64,
    /// The model served [default: the scikit-learn fixture model, sk_k5].
    #[arg(long, value_name = "PATH")]
    model: Option<PathBuf>,
    #[command(flatten)]
    common: options::Common,
    /// Run as the soak's subscriber of SERVICE (the soak starts these).
    #[arg(long, value_name = "SERVICE", hide = true, requires_all = ["name", "phases"])]
    subscriber: Option<String>,
    #[arg(long, hide = true)]
    name: Option<String>,
    #[arg(long, hide = true)]
    phases: Option<PathBuf>,
    #[arg(long, hide = true, default_value_t = 0)]
    expect: usize,
}

fn rate(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (1.0..=100_000.0).contains(&v) => Ok(v),
        _ => Err("must be a number from 1 to 100000".into()),
    }
}

enum Mode {
    Soak(SoakArgs),
    Subscriber(SubscriberArgs),
}

struct SoakArgs {
    frames: u64,
    rate: f64,
    model: PathBuf,
    out: PathBuf,
}

struct SubscriberArgs {
    service: String,
    name: String,
    phases: PathBuf,
    expect: usize,
}

fn mode(a: Args) -> Mode {
    match (a.subscriber, a.name, a.phases) {
        (Some(service), Some(name), Some(phases)) => Mode::Subscriber(SubscriberArgs {
            service,
            name,
            phases,
            expect: a.expect,
        }),
        _ => Mode::Soak(SoakArgs {
            frames: a.frames,
            rate: a.rate,
            model: a.model.unwrap_or_else(default_model),
            out: a.common.out,
        }),
    }
}

/// The scikit-learn fixture model (D = 7, 6 classes, softmax head), as the tests find it.
fn default_model() -> PathBuf {
    std::env::var_os("GMMDET_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/fixtures/sklearn")
        })
        .join("sk_k5.safetensors")
}

// ---------------------------------------------------------------------------------------------
// The subscriber process

/// A subscriber's counters, as its progress lines and its final line report them.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
struct Counts {
    received: u64,
    lost: u64,
    lost_batches: u64,
    scorer_restarts: u64,
    detector_restarts: u64,
    rejected: u64,
}

/// The first and the last frame id a subscriber received from one detector: its counters see a
/// lost frame only between two received ones.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct Ends {
    detector: u64,
    first: u64,
    last: u64,
}

/// What a subscriber's progress lines report.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Progress {
    #[serde(flatten)]
    counts: Counts,
    ends: Vec<Ends>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Percentiles {
    count: u64,
    p50_us: f64,
    p99_us: f64,
    p999_us: f64,
    max_us: f64,
}

/// One phase as a subscriber saw it.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PhaseStats {
    #[serde(flatten)]
    latency: Percentiles,
    /// Frames and verdict batches counted lost on receiving a frame of this phase.
    lost: u64,
    lost_batches: u64,
}

/// One received batch: what the phase statistics are made of at the end.
#[derive(Debug, Clone, Copy)]
struct Sample {
    /// The detector's publish time, CLOCK_MONOTONIC ns.
    sent_ns: u64,
    latency_ns: u64,
    /// Counted lost on receiving it (the gap it revealed).
    lost: u32,
    lost_batches: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct PhaseMark {
    name: String,
    start_ns: u64,
}

/// The one JSON line a subscriber prints on SIGTERM.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct SubscriberReport {
    name: String,
    #[serde(flatten)]
    progress: Progress,
    /// Detector publish -> receipt here, over the whole run.
    latency: Percentiles,
    /// The same per phase, by the time the detector published the frame.
    phases: Vec<PhaseStats>,
}

fn run_subscriber(a: &SubscriberArgs) -> Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    let signals = Signals::install()?;
    let mut sub = VerdictSubscriber::new(&a.service, Qos::default())?;
    wait_for_scorer(&sub)?;
    say(&format!("ready: subscribed to {}/verdicts", a.service))?;
    // Every batch is kept: the phases are known only at the end.
    let mut samples: Vec<Sample> = Vec::with_capacity(a.expect + a.expect / 8);
    let mut seen = counts(&sub, 0);
    let mut ends: Vec<Ends> = Vec::new();
    let mut next_progress = Instant::now();
    while !signals.stop_requested() {
        if let Some(b) = sub.wait(PROGRESS_EVERY)? {
            let now = monotonic_ns();
            let h = b.header();
            let sent_ns = h.detector_publish_ns;
            note_ends(&mut ends, h.detector_id, h.frame_id);
            let c = counts(&sub, 0);
            samples.push(Sample {
                sent_ns,
                latency_ns: now.saturating_sub(sent_ns),
                lost: (c.lost - seen.lost).min(u32::MAX as u64) as u32,
                lost_batches: (c.lost_batches - seen.lost_batches).min(u32::MAX as u64) as u32,
            });
            seen = c;
        }
        if Instant::now() >= next_progress {
            next_progress = Instant::now() + PROGRESS_EVERY;
            let progress = Progress {
                counts: counts(&sub, samples.len()),
                ends: ends.clone(),
            };
            say(&format!("progress: {}", serde_json::to_string(&progress)?))?;
        }
    }
    let phases: Vec<PhaseMark> = serde_json::from_str(
        &std::fs::read_to_string(&a.phases)
            .with_context(|| format!("reading {}", a.phases.display()))?,
    )
    .with_context(|| format!("parsing {}", a.phases.display()))?;
    let report = SubscriberReport {
        name: a.name.clone(),
        progress: Progress {
            counts: counts(&sub, samples.len()),
            ends,
        },
        latency: percentiles(&latency_histogram(samples.iter().map(|s| s.latency_ns))),
        phases: phase_stats(&samples, &phases),
    };
    say(&serde_json::to_string(&report)?)
}

fn note_ends(ends: &mut Vec<Ends>, detector: u64, frame: u64) {
    match ends.iter_mut().find(|e| e.detector == detector) {
        Some(e) => e.last = e.last.max(frame),
        None => ends.push(Ends {
            detector,
            first: frame,
            last: frame,
        }),
    }
}

fn wait_for_scorer(sub: &VerdictSubscriber) -> Result<()> {
    let end = Instant::now() + LINE_TIMEOUT;
    while sub.scorers() == 0 {
        if Instant::now() > end {
            bail!("no scorer on the verdict service after {LINE_TIMEOUT:?}");
        }
        std::thread::sleep(POLL);
    }
    Ok(())
}

fn counts(sub: &VerdictSubscriber, received: usize) -> Counts {
    Counts {
        received: received as u64,
        lost: sub.lost(),
        lost_batches: sub.lost_batches(),
        scorer_restarts: sub.scorer_restarts(),
        detector_restarts: sub.detector_restarts(),
        rejected: sub.rejected_batches(),
    }
}

fn latency_histogram(latencies: impl Iterator<Item = u64>) -> Histogram<u64> {
    let mut h = Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds");
    for ns in latencies {
        h.saturating_record(ns.max(1));
    }
    h
}

fn percentiles(h: &Histogram<u64>) -> Percentiles {
    let us = |ns: u64| ns as f64 / 1000.0;
    Percentiles {
        count: h.len(),
        p50_us: us(h.value_at_quantile(0.5)),
        p99_us: us(h.value_at_quantile(0.99)),
        p999_us: us(h.value_at_quantile(0.999)),
        max_us: us(h.max()),
    }
}

/// Latency and losses per phase; a frame belongs to the phase its detector published it in.
fn phase_stats(samples: &[Sample], phases: &[PhaseMark]) -> Vec<PhaseStats> {
    let starts: Vec<u64> = phases.iter().map(|p| p.start_ns).collect();
    let mut hists: Vec<Histogram<u64>> = phases
        .iter()
        .map(|_| latency_histogram(std::iter::empty()))
        .collect();
    let mut lost = vec![(0u64, 0u64); phases.len()];
    for s in samples {
        let phase = starts
            .partition_point(|&t| t <= s.sent_ns)
            .saturating_sub(1);
        if let (Some(h), Some(l)) = (hists.get_mut(phase), lost.get_mut(phase)) {
            h.saturating_record(s.latency_ns.max(1));
            l.0 += s.lost as u64;
            l.1 += s.lost_batches as u64;
        }
    }
    hists
        .iter()
        .zip(lost)
        .map(|(h, (lost, lost_batches))| PhaseStats {
            latency: percentiles(h),
            lost,
            lost_batches,
        })
        .collect()
}

/// A line on stdout, flushed: the soak reads it through a pipe, and a subscriber whose soak is
/// gone (the pipe closed) fails here and ends.
fn say(line: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{line}")
        .and_then(|()| out.flush())
        .context("writing to the soak")
}

// ---------------------------------------------------------------------------------------------
// Child processes

/// A child whose stdout lines arrive on a channel: the test kit's.
type Proc = gmmdet_testkit::Child;

/// Starts `cmd`, its stderr as `cmd` set it.
fn spawn(mut cmd: Command, what: String) -> Result<Proc> {
    Ok(Proc::spawn(&mut cmd, Stderr::AsSet, what)?)
}

/// VmRSS and its parts, kB as /proc reports them (KiB).
#[derive(Debug, Clone, Copy, Serialize)]
struct Rss {
    /// Seconds since the instance printed `ready:`.
    age_s: f64,
    vm_rss_kb: u64,
    rss_anon_kb: u64,
    rss_file_kb: u64,
    rss_shmem_kb: u64,
}

fn read_rss(pid: Pid, since: Instant) -> Result<Rss> {
    let path = format!("/proc/{}/status", pid.as_raw_nonzero());
    let status = std::fs::read_to_string(&path).with_context(|| format!("reading {path}"))?;
    let field = |name: &str| -> Result<u64> {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .with_context(|| format!("{path}: no {name}"))
    };
    Ok(Rss {
        age_s: since.elapsed().as_secs_f64(),
        vm_rss_kb: field("VmRSS:")?,
        rss_anon_kb: field("RssAnon:")?,
        rss_file_kb: field("RssFile:")?,
        rss_shmem_kb: field("RssShmem:")?,
    })
}

/// One running `gmmdet serve`.
struct Serve {
    proc: Proc,
    stderr: PathBuf,
    ready: Instant,
    rss_start: Option<Rss>,
}

/// What one `gmmdet serve` instance did.
#[derive(Debug, Clone, Serialize)]
struct ServeRecord {
    instance: usize,
    pid: i32,
    lived_s: f64,
    ended_by: &'static str,
    rss_start: Option<Rss>,
    rss_end: Option<Rss>,
    /// Its `stopped:` line, parsed (none for a SIGKILLed instance).
    totals: Option<BTreeMap<String, f64>>,
    stopped_line: Option<String>,
}

impl Serve {
    fn start(model: &Path, service: &str, stderr: &Path, instance: usize) -> Result<Self> {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_gmmdet"));
        cmd.args(["serve", "--model"])
            .arg(model)
            .args(["--service", service])
            .stderr(std::fs::File::create(stderr).context("serve's stderr file")?);
        let mut proc = spawn(cmd, format!("gmmdet serve #{instance}"))?;
        if let Err(e) = proc.wait_ready(LINE_TIMEOUT) {
            let log = std::fs::read_to_string(stderr).unwrap_or_default();
            bail!("{e:#}: {log}");
        }
        Ok(Self {
            proc,
            stderr: stderr.to_path_buf(),
            ready: Instant::now(),
            rss_start: None,
        })
    }

    /// Reads the first RSS once the instance has settled.
    fn sample_start_rss(&mut self) -> Result<()> {
        if self.rss_start.is_none() && self.ready.elapsed() >= RSS_SETTLE {
            self.rss_start = Some(read_rss(self.proc.pid(), self.ready)?);
        }
        Ok(())
    }

    /// SIGKILL (no totals) or SIGTERM (its `stopped:` line); the last RSS is read just before.
    fn end(mut self, sig: Signal, instance: usize) -> Result<ServeRecord> {
        let rss_end = read_rss(self.proc.pid(), self.ready)?;
        let rss_start = self.rss_start.or(Some(rss_end));
        let pid = self.proc.pid().as_raw_nonzero().get();
        let status = self.proc.end(sig)?;
        let lived_s = self.ready.elapsed().as_secs_f64();
        let stopped_line = if sig == Signal::KILL {
            None
        } else {
            if !status.success() {
                let log = std::fs::read_to_string(&self.stderr).unwrap_or_default();
                bail!("{} exited with {status}: {log}", self.proc.what());
            }
            Some(self.proc.line_starting("stopped:", LINE_TIMEOUT)?)
        };
        Ok(ServeRecord {
            instance,
            pid,
            lived_s,
            ended_by: if sig == Signal::KILL {
                "SIGKILL"
            } else {
                "SIGTERM"
            },
            rss_start,
            rss_end: Some(rss_end),
            totals: stopped_line.as_deref().map(parse_totals),
            stopped_line,
        })
    }
}

/// `stopped: batches 1 input gaps 2 ... | scoring p50 3.0 us ...` -> {"batches": 1, ...}: the
/// words before each number name it.
fn parse_totals(line: &str) -> BTreeMap<String, f64> {
    let mut map = BTreeMap::new();
    let mut words: Vec<&str> = Vec::new();
    for token in line.trim_start_matches("stopped:").split_whitespace() {
        match token.parse::<f64>() {
            Ok(v) => {
                let key: Vec<&str> = words
                    .iter()
                    .copied()
                    .filter(|w| !matches!(*w, "|" | "us"))
                    .collect();
                map.insert(key.join(" "), v);
                words.clear();
            }
            Err(_) => words.push(token),
        }
    }
    map
}

/// One running `gmmdet synthetic-detector`, writing the id it is about to publish into
/// `progress`.
struct Detector {
    proc: Proc,
    id: u64,
    instance: usize,
    first: u64,
    progress: PathBuf,
    /// The last id read from `progress`.
    last: Option<u64>,
}

#[derive(Debug, Clone, Serialize)]
struct DetectorRecord {
    detector: u64,
    instance: usize,
    /// "stream", or a lone "opening frame" / "closing frame".
    role: &'static str,
    first_frame: u64,
    last_frame: Option<u64>,
    published: u64,
    ended_by: &'static str,
    /// For SIGKILL: the id span of the progress file; for SIGTERM: its `published N frames`.
    counted_by: &'static str,
}

impl Detector {
    fn start(
        service: &str,
        id: u64,
        instance: usize,
        first: u64,
        rate: f64,
        dir: &Path,
    ) -> Result<Self> {
        let progress = dir.join(format!("detector-{id}-{instance}.progress"));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_gmmdet"));
        cmd.args(["synthetic-detector", "--service", service])
            .args(["--classes", "6", "--detections", "4"])
            .args(["--rate", &rate.to_string()])
            .args(["--detector-id", &id.to_string()])
            .args(["--first-frame", &first.to_string()])
            .arg("--progress")
            .arg(&progress);
        let mut proc = spawn(cmd, format!("detector {id} #{instance}"))?;
        proc.wait_ready(LINE_TIMEOUT)?;
        Ok(Self {
            proc,
            id,
            instance,
            first,
            progress,
            last: None,
        })
    }

    /// Frames attempted so far, for the schedule: the id span up to the one in the progress
    /// file (a read that races a write and does not parse, or goes backwards, is ignored).
    fn attempted(&mut self) -> u64 {
        if let Ok(Some(id)) = read_progress(&self.progress) {
            if id >= self.last.unwrap_or(self.first) {
                self.last = Some(id);
            }
        }
        self.last
            .map_or(0, |id| (id + 1).saturating_sub(self.first))
    }

    /// SIGKILL: counted by its id span; returns the record and the id its successor starts at.
    fn kill(mut self) -> Result<(DetectorRecord, u64)> {
        self.proc.end(Signal::KILL)?;
        let last = read_progress(&self.progress)?;
        let next = last.map_or(self.first, |id| id + 1);
        Ok((
            DetectorRecord {
                detector: self.id,
                instance: self.instance,
                role: "stream",
                first_frame: self.first,
                last_frame: last,
                published: next - self.first,
                ended_by: "SIGKILL",
                counted_by: "id span in the progress file",
            },
            next,
        ))
    }

    /// After its SIGTERM: counted by its own `published N frames`, checked against the
    /// progress file.
    fn reap_stopped(mut self) -> Result<DetectorRecord> {
        let status = self.proc.reap()?;
        if !status.success() {
            bail!("{} exited with {status}", self.proc.what());
        }
        let line = self.proc.line_starting("published ", LINE_TIMEOUT)?;
        let published: u64 = line
            .strip_prefix("published ")
            .and_then(|s| s.strip_suffix(" frames"))
            .and_then(|s| s.parse().ok())
            .with_context(|| format!("{}: {line:?}", self.proc.what()))?;
        let last = read_progress(&self.progress)?;
        if last.map_or(0, |id| id + 1 - self.first) != published {
            bail!(
                "{}: published {published} frames from id {} but its progress file says {last:?}",
                self.proc.what(),
                self.first
            );
        }
        Ok(DetectorRecord {
            detector: self.id,
            instance: self.instance,
            role: "stream",
            first_frame: self.first,
            last_frame: last,
            published,
            ended_by: "SIGTERM",
            counted_by: "its published line",
        })
    }
}

/// The id in a `--progress` file; `None` while it is empty (killed before its first frame).
fn read_progress(path: &Path) -> Result<Option<u64>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    if text.is_empty() {
        return Ok(None);
    }
    text.trim_end()
        .parse()
        .map(Some)
        .with_context(|| format!("{}: {text:?} is not a frame id", path.display()))
}

/// One subscriber process and its latest progress line.
struct Subscriber {
    proc: Proc,
    name: String,
    progress: Progress,
}

impl Subscriber {
    fn start(service: &str, name: &str, phases: &Path, expect: u64) -> Result<Self> {
        let mut cmd = Command::new(std::env::current_exe().context("the soak's own path")?);
        cmd.args(["--subscriber", service, "--name", name])
            .arg("--phases")
            .arg(phases)
            .args(["--expect", &expect.to_string()]);
        let mut proc = spawn(cmd, format!("subscriber {name}"))?;
        proc.wait_ready(LINE_TIMEOUT)?;
        Ok(Self {
            proc,
            name: name.into(),
            progress: Progress::default(),
        })
    }

    /// Takes the progress lines that arrived; keeps the latest counts.
    fn update(&mut self) {
        while let Ok(line) = self.proc.stdout.try_recv() {
            if let Some(p) = line
                .strip_prefix("progress: ")
                .and_then(|j| serde_json::from_str(j).ok())
            {
                self.progress = p;
            }
        }
    }

    /// SIGTERM; returns its final line.
    fn stop(mut self) -> Result<SubscriberReport> {
        self.proc.signal(Signal::TERM);
        let line = self.proc.line_starting("{", LINE_TIMEOUT)?;
        let status = self.proc.reap()?;
        if !status.success() {
            bail!("subscriber {} exited with {status}", self.name);
        }
        serde_json::from_str(&line).with_context(|| format!("subscriber {}: {line}", self.name))
    }
}

// ---------------------------------------------------------------------------------------------
// The run

#[derive(Debug, Clone, Serialize)]
struct Event {
    t_s: f64,
    frames_published: u64,
    what: String,
}

struct Soak<'a> {
    args: &'a SoakArgs,
    service: String,
    dir: tempfile::TempDir,
    model: PathBuf,
    t0: Instant,
    serve: Option<Serve>,
    serves: Vec<ServeRecord>,
    detectors: Vec<Option<Detector>>,
    ended_detectors: Vec<DetectorRecord>,
    subscribers: Vec<Subscriber>,
    phases: Vec<PhaseMark>,
    events: Vec<Event>,
}

fn run_soak(args: &SoakArgs) -> Result<bool> {
    gmmdet_ipc::quiet_iceoryx_logs();
    if !args.model.exists() {
        bail!(
            "no model at {} (run scripts/test to make the fixtures, set GMMDET_FIXTURES, or pass --model)",
            args.model.display()
        );
    }
    let machine = Machine::this();
    let load_before = load_average();
    println!(
        "soak: {} frames at {} frames/s per detector on {}, load {load_before}",
        args.frames,
        args.rate,
        machine.describe()
    );
    let mut soak = Soak::new(args)?;
    let ended = soak
        .open()
        .and_then(|()| soak.run())
        .and_then(|()| soak.finish());
    // However the run ended, no child is left behind.
    soak.kill_leftovers();
    let (subscribers, published) = ended?;
    let report = Report {
        machine,
        load_before,
        load_after: load_average(),
        args,
        soak: &soak,
        subscribers,
        published,
    };
    report.write(&args.out)?;
    Ok(report.passed())
}

impl<'a> Soak<'a> {
    fn new(args: &'a SoakArgs) -> Result<Self> {
        let dir = tempfile::tempdir().context("a temporary directory")?;
        // Every scorer instance loads this copy: a fixture regenerated meanwhile cannot change it.
        let model = dir.path().join("model.safetensors");
        std::fs::copy(&args.model, &model)
            .with_context(|| format!("copying {}", args.model.display()))?;
        Ok(Soak {
            args,
            service: format!("gmmdet-soak-{}-{}", std::process::id(), monotonic_ns()),
            dir,
            model,
            t0: Instant::now(),
            serve: None,
            serves: Vec::new(),
            detectors: Vec::new(),
            ended_detectors: Vec::new(),
            subscribers: Vec::new(),
            phases: Vec::new(),
            events: Vec::new(),
        })
    }

    /// Scorer, then subscribers, then each detector's opening frame, then the detectors'
    /// streams: no frame is published before all listen.
    fn open(&mut self) -> Result<()> {
        self.serve = Some(self.start_serve()?);
        for i in 0..SUBSCRIBERS {
            let name = (i + 1).to_string();
            let sub =
                Subscriber::start(&self.service, &name, &self.phases_path(), self.args.frames)?;
            self.subscribers.push(sub);
        }
        for id in 1..=DETECTORS as u64 {
            self.publish_lone_frame(id, 1, 0)?;
        }
        for id in 1..=DETECTORS as u64 {
            let d = Detector::start(&self.service, id, 2, 1, self.args.rate, self.dir.path())?;
            self.detectors.push(Some(d));
        }
        self.t0 = Instant::now();
        self.mark("start");
        Ok(())
    }

    /// Frame `frame` of detector `id`, published alone by an instance of its own, which is
    /// stopped once every subscriber has received it. The counters see a lost frame only
    /// between two received ones, so each detector's stream is opened and closed this way:
    /// a frame lost at either end of the stream is then a gap like any other.
    fn publish_lone_frame(&mut self, id: u64, instance: usize, frame: u64) -> Result<()> {
        let d = Detector::start(
            &self.service,
            id,
            instance,
            frame,
            LONE_RATE,
            self.dir.path(),
        )?;
        let end = Instant::now() + LINE_TIMEOUT;
        loop {
            for s in &mut self.subscribers {
                s.update();
            }
            let has_it = |s: &&Subscriber| {
                s.progress
                    .ends
                    .iter()
                    .any(|e| e.detector == id && e.last >= frame)
            };
            let Some(missing) = self.subscribers.iter().find(|s| !has_it(s)) else {
                break;
            };
            if Instant::now() > end {
                let name = missing.name.clone();
                d.proc.signal(Signal::TERM);
                let _ = d.reap_stopped();
                bail!("subscriber {name} did not receive frame {frame} of detector {id}, published alone, within {LINE_TIMEOUT:?}");
            }
            std::thread::sleep(POLL);
        }
        d.proc.signal(Signal::TERM);
        let mut record = d.reap_stopped()?;
        record.role = if frame == 0 {
            "opening frame"
        } else {
            "closing frame"
        };
        if record.published != 1 {
            bail!(
                "detector {id} #{instance}: published {} frames, not one",
                record.published
            );
        }
        self.ended_detectors.push(record);
        Ok(())
    }

    fn phases_path(&self) -> PathBuf {
        self.dir.path().join("phases.json")
    }

    fn start_serve(&self) -> Result<Serve> {
        let instance = self.serves.len() + 1;
        let stderr = self.dir.path().join(format!("serve-{instance}.stderr"));
        Serve::start(&self.model, &self.service, &stderr, instance)
    }

    /// A new phase begins now.
    fn mark(&mut self, what: &str) {
        self.phases.push(PhaseMark {
            name: what.into(),
            start_ns: monotonic_ns(),
        });
        let frames_published = self.published_so_far();
        self.events.push(Event {
            t_s: self.t0.elapsed().as_secs_f64(),
            frames_published,
            what: what.into(),
        });
    }

    fn published_so_far(&mut self) -> u64 {
        let ended: u64 = self.ended_detectors.iter().map(|d| d.published).sum();
        let running: u64 = self
            .detectors
            .iter_mut()
            .flatten()
            .map(Detector::attempted)
            .sum();
        ended + running
    }

    /// Fires each fault at its share of the frames; returns once all frames are published.
    fn run(&mut self) -> Result<()> {
        let mut next = 0;
        loop {
            let done = self.published_so_far();
            if done >= self.args.frames {
                return Ok(());
            }
            if let Some(&(share, fault)) = SCHEDULE.get(next) {
                if done as f64 >= share * self.args.frames as f64 {
                    self.apply(fault)?;
                    next += 1;
                }
            }
            self.check_alive()?;
            if let Some(s) = self.serve.as_mut() {
                s.sample_start_rss()?;
            }
            for s in &mut self.subscribers {
                s.update();
            }
            std::thread::sleep(POLL);
        }
    }

    fn apply(&mut self, fault: Fault) -> Result<()> {
        let label = self.describe(fault);
        self.mark(&label);
        match fault {
            Fault::KillServe => self.restart_serve(),
            Fault::KillDetector(i) => self.restart_detector(i),
            Fault::StopSubscriber => {
                self.subscribers[STALLED].proc.signal(Signal::STOP);
                Ok(())
            }
            Fault::ContinueSubscriber => {
                self.subscribers[STALLED].proc.signal(Signal::CONT);
                Ok(())
            }
        }
    }

    fn describe(&self, fault: Fault) -> String {
        match fault {
            Fault::KillServe => {
                let n = self.serves.len() + 1;
                format!("serve #{n} SIGKILLed, #{} started", n + 1)
            }
            Fault::KillDetector(i) => {
                let n = self.detectors[i].as_ref().map_or(0, |d| d.instance);
                format!("detector {} #{n} SIGKILLed, #{} started", i + 1, n + 1)
            }
            Fault::StopSubscriber => format!("subscriber {} SIGSTOPped", STALLED + 1),
            Fault::ContinueSubscriber => format!("subscriber {} SIGCONTinued", STALLED + 1),
        }
    }

    fn restart_serve(&mut self) -> Result<()> {
        let serve = self.serve.take().context("a running scorer")?;
        let record = serve.end(Signal::KILL, self.serves.len() + 1)?;
        self.serves.push(record);
        self.serve = Some(self.start_serve()?);
        Ok(())
    }

    /// SIGKILL, then a successor continuing the ids after the last one the progress file holds.
    fn restart_detector(&mut self, i: usize) -> Result<()> {
        let d = self.detectors[i].take().context("a running detector")?;
        let (id, instance) = (d.id, d.instance);
        let (record, next) = d.kill()?;
        self.ended_detectors.push(record);
        let d = Detector::start(
            &self.service,
            id,
            instance + 1,
            next,
            self.args.rate,
            self.dir.path(),
        )?;
        self.detectors[i] = Some(d);
        Ok(())
    }

    /// A child that exits on its own is a failure of the run.
    fn check_alive(&mut self) -> Result<()> {
        if let Some(s) = self.serve.as_mut() {
            if let Some(status) = s.proc.exited() {
                let log = std::fs::read_to_string(&s.stderr).unwrap_or_default();
                bail!("{} exited with {status}: {log}", s.proc.what());
            }
        }
        for d in self.detectors.iter_mut().flatten() {
            if let Some(status) = d.proc.exited() {
                bail!("{} exited with {status}", d.proc.what());
            }
        }
        for s in &mut self.subscribers {
            if let Some(status) = s.proc.exited() {
                bail!("{} exited with {status}", s.proc.what());
            }
        }
        Ok(())
    }

    /// Detectors stopped, subscribers drained and stopped, then the scorer: returns the
    /// subscribers' reports and the frames published in all.
    fn finish(&mut self) -> Result<(Vec<SubscriberReport>, u64)> {
        self.mark("detectors stopped, closing frames");
        // Both signals before either wait, so neither detector runs on alone for long.
        for d in self.detectors.iter().flatten() {
            d.proc.signal(Signal::TERM);
        }
        let mut closing = Vec::new();
        for d in std::mem::take(&mut self.detectors).into_iter().flatten() {
            let record = d.reap_stopped()?;
            closing.push((
                record.detector,
                record.instance + 1,
                record.first_frame + record.published,
            ));
            self.ended_detectors.push(record);
        }
        for (id, instance, frame) in closing {
            self.publish_lone_frame(id, instance, frame)?;
        }
        let published: u64 = self.ended_detectors.iter().map(|d| d.published).sum();
        self.wait_for_balance(published);
        std::fs::write(self.phases_path(), serde_json::to_string(&self.phases)?)
            .context("writing the phases file")?;
        let mut reports = Vec::new();
        for s in std::mem::take(&mut self.subscribers) {
            reports.push(s.stop()?);
        }
        let serve = self.serve.take().context("a running scorer")?;
        let record = serve.end(Signal::TERM, self.serves.len() + 1)?;
        self.serves.push(record);
        Ok((reports, published))
    }

    /// Until every subscriber's received + lost reaches `published` (or the timeout).
    fn wait_for_balance(&mut self, published: u64) {
        let end = Instant::now() + DRAIN_TIMEOUT;
        while Instant::now() < end {
            for s in &mut self.subscribers {
                s.update();
            }
            if self
                .subscribers
                .iter()
                .all(|s| s.progress.counts.received + s.progress.counts.lost >= published)
            {
                // One more progress period, so that an overshoot would show too.
                std::thread::sleep(PROGRESS_EVERY * 2);
                return;
            }
            std::thread::sleep(POLL);
        }
    }

    /// After a failure: SIGKILL whatever still runs (SIGCONT first for a stopped subscriber).
    fn kill_leftovers(&mut self) {
        let mut procs: Vec<&mut Proc> = Vec::new();
        procs.extend(self.serve.as_mut().map(|s| &mut s.proc));
        procs.extend(self.detectors.iter_mut().flatten().map(|d| &mut d.proc));
        procs.extend(self.subscribers.iter_mut().map(|s| &mut s.proc));
        for p in procs {
            if p.exited().is_none() {
                p.signal(Signal::CONT);
                let _ = p.end(Signal::KILL);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The report

fn is_stalled(r: &SubscriberReport) -> bool {
    r.name == (STALLED + 1).to_string()
}

/// The three load averages.
fn load_average() -> String {
    gmmdet_testkit::machine::load_average().0
}

struct Report<'a> {
    machine: Machine,
    load_before: String,
    load_after: String,
    args: &'a SoakArgs,
    soak: &'a Soak<'a>,
    subscribers: Vec<SubscriberReport>,
    published: u64,
}

impl Report<'_> {
    fn serve_kills(&self) -> u64 {
        self.soak
            .serves
            .iter()
            .filter(|s| s.ended_by == "SIGKILL")
            .count() as u64
    }

    fn balanced(&self, s: &SubscriberReport) -> bool {
        s.progress.counts.received + s.progress.counts.lost == self.published
    }

    /// Frames no counter of this subscriber can see: those of each detector before the first
    /// and after the last frame it received from it.
    fn unseen(&self, r: &SubscriberReport) -> (u64, u64) {
        let (mut before, mut after) = (0, 0);
        for d in 1..=DETECTORS as u64 {
            let instances = || {
                self.soak
                    .ended_detectors
                    .iter()
                    .filter(move |x| x.detector == d)
            };
            let first = instances().map(|x| x.first_frame).min();
            let last = instances().filter_map(|x| x.last_frame).max();
            let (Some(first), Some(last)) = (first, last) else {
                continue;
            };
            match r.progress.ends.iter().find(|e| e.detector == d) {
                Some(e) => {
                    before += e.first.saturating_sub(first);
                    after += last.saturating_sub(e.last);
                }
                None => before += last + 1 - first,
            }
        }
        (before, after)
    }

    /// Every restart seen as it happened: each scorer kill once, no detector restart (the
    /// detectors' ids continue).
    fn restarts_as_expected(&self, s: &SubscriberReport) -> bool {
        s.progress.counts.scorer_restarts == self.serve_kills()
            && s.progress.counts.detector_restarts == 0
    }

    /// The last instance's growth in bytes, from its settled RSS to its end.
    fn rss_growth_bytes(&self) -> Option<i64> {
        let last = self.soak.serves.last()?;
        let (a, b) = (last.rss_start?, last.rss_end?);
        Some((b.vm_rss_kb as i64 - a.vm_rss_kb as i64) * 1024)
    }

    fn passed(&self) -> bool {
        let subs = self
            .subscribers
            .iter()
            .all(|s| self.balanced(s) && self.restarts_as_expected(s));
        let rss = self
            .rss_growth_bytes()
            .is_some_and(|g| g < RSS_GROWTH_LIMIT_BYTES as i64);
        subs && rss && self.subscribers.len() == SUBSCRIBERS
    }

    fn write(&self, out: &Path) -> Result<()> {
        let run = RunDir::new(out, &self.machine)
            .with_context(|| format!("making a run directory under {}", out.display()))?;
        let md = self.markdown();
        run.write("soak.md", &md).context("writing soak.md")?;
        run.write("soak.json", serde_json::to_string_pretty(&self.json())?)
            .context("writing soak.json")?;
        println!("{md}");
        Ok(())
    }

    fn json(&self) -> serde_json::Value {
        let s = self.soak;
        json!({
            "machine": {"model_name": self.machine.cpu, "l2": self.machine.l2, "isa": self.machine.isa,
                        "load_before": self.load_before, "load_after": self.load_after},
            "frames_requested": self.args.frames,
            "frames_published": self.published,
            "rate_per_detector": self.args.rate,
            "detections_per_frame": 4,
            "model": self.args.model.display().to_string(),
            "duration_s": s.events.last().map_or(0.0, |e| e.t_s),
            "events": s.events,
            "phases": s.phases.iter().map(|p| &p.name).collect::<Vec<_>>(),
            "detectors": s.ended_detectors,
            "serve": s.serves,
            "serve_last_rss_growth_bytes": self.rss_growth_bytes(),
            "rss_growth_limit_bytes": RSS_GROWTH_LIMIT_BYTES,
            "subscribers": self.subscribers.iter().map(|r| json!({
                "report": r,
                "stalled": is_stalled(r),
                "balanced": self.balanced(r),
                "unseen_before_first_and_after_last": self.unseen(r),
                "restarts_as_expected": self.restarts_as_expected(r),
            })).collect::<Vec<_>>(),
            "passed": self.passed(),
        })
    }

    fn markdown(&self) -> String {
        let s = self.soak;
        let mut md = format!(
            "Soak on {}, load average {} before, {} after. {} frames published \
             ({} requested) by {DETECTORS} `synthetic-detector` processes at {} frames/s each, \
             4 detections per frame, scored by `gmmdet serve` with {}; {SUBSCRIBERS} subscriber \
             processes, subscriber {} the stalled one. {:.1} s. Result: **{}**.\n\n",
            self.machine.describe(),
            self.load_before,
            self.load_after,
            self.published,
            self.args.frames,
            self.args.rate,
            self.args
                .model
                .file_name()
                .map_or("?".into(), |f| f.to_string_lossy()),
            STALLED + 1,
            s.events.last().map_or(0.0, |e| e.t_s),
            if self.passed() { "passed" } else { "FAILED" },
        );
        md += &self.balance_table();
        md += &self.serve_table();
        md += &self.latency_table();
        md += &self.loss_table();
        md += &self.events_table();
        md += &self.detector_table();
        md
    }

    fn balance_table(&self) -> String {
        let mut md = String::from(
            "## Balance per subscriber\n\n| subscriber | published | received | counted lost | received + lost | balanced | not seen before the first / after the last frame received | lost batches (verdict leg) | scorer restarts seen (expected) | detector restarts seen (expected) | rejected |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        );
        for r in &self.subscribers {
            let c = r.progress.counts;
            let stalled = if is_stalled(r) { " (stalled)" } else { "" };
            let (before, after) = self.unseen(r);
            md += &format!(
                "| {}{stalled} | {} | {} | {} | {} | {} | {before} / {after} | {} | {} ({}) | {} (0) | {} |\n",
                r.name,
                self.published,
                c.received,
                c.lost,
                c.received + c.lost,
                if self.balanced(r) { "yes" } else { "**no**" },
                c.lost_batches,
                c.scorer_restarts,
                self.serve_kills(),
                c.detector_restarts,
                c.rejected
            );
        }
        md + "\n"
    }

    fn serve_table(&self) -> String {
        let kb = |r: Option<Rss>, f: fn(&Rss) -> u64| r.map_or("-".into(), |r| f(&r).to_string());
        let mut md = format!(
            "## gmmdet serve instances\n\nRSS in kB from /proc/PID/status, first read {:.0} s after `ready:` (or just before a kill that came sooner), last read just before the instance's end. Growth over the last instance: **{}** (limit {RSS_GROWTH_LIMIT_BYTES} bytes).\n\n| instance | pid | lived s | ended by | VmRSS start | VmRSS end | RssAnon start / end | RssShmem start / end | batches | input gaps | detector restarts | unheard | transport errors | scoring p50 / p99.9 / max us |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
            RSS_SETTLE.as_secs_f64(),
            self.rss_growth_bytes()
                .map_or("unknown".into(), |g| format!("{g} bytes")),
        );
        for r in &self.soak.serves {
            let totals = match &r.totals {
                None => "none (SIGKILLed: no `stopped:` line) | | | | | ".to_string(),
                Some(t) => {
                    let v = |k: &str| t.get(k).map_or("?".into(), |v| v.to_string());
                    format!(
                        "{} | {} | {} | {} | {} | {} / {} / {}",
                        v("batches"),
                        v("input gaps"),
                        v("detector restarts"),
                        v("unheard"),
                        v("transport errors"),
                        v("scoring p50"),
                        v("p99.9"),
                        v("max")
                    )
                }
            };
            md += &format!(
                "| {} | {} | {:.1} | {} | {} | {} | {} / {} | {} / {} | {totals} |\n",
                r.instance,
                r.pid,
                r.lived_s,
                r.ended_by,
                kb(r.rss_start, |r| r.vm_rss_kb),
                kb(r.rss_end, |r| r.vm_rss_kb),
                kb(r.rss_start, |r| r.rss_anon_kb),
                kb(r.rss_end, |r| r.rss_anon_kb),
                kb(r.rss_start, |r| r.rss_shmem_kb),
                kb(r.rss_end, |r| r.rss_shmem_kb),
            );
        }
        md + "\n"
    }

    fn latency_table(&self) -> String {
        let mut md = String::from(
            "## Latency per phase (healthy subscribers)\n\nDetector publish -> receipt by the subscriber (CLOCK_MONOTONIC), in us; a frame belongs to the phase in which its detector published it.\n\n| phase | began with | subscriber | frames | p50 | p99 | p99.9 | max |\n|---|---|---|---|---|---|---|---|\n",
        );
        let row = |phase: &str, name: &str, p: &Percentiles| {
            if p.count == 0 {
                return format!("| {phase} | {name} | 0 | - | - | - | - |\n");
            }
            format!(
                "| {phase} | {name} | {} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
                p.count, p.p50_us, p.p99_us, p.p999_us, p.max_us
            )
        };
        let healthy: Vec<&SubscriberReport> =
            self.subscribers.iter().filter(|r| !is_stalled(r)).collect();
        for (i, phase) in self.soak.phases.iter().enumerate() {
            for r in &healthy {
                if let Some(p) = r.phases.get(i) {
                    md += &row(&format!("{i} | {}", phase.name), &r.name, &p.latency);
                }
            }
        }
        for r in &healthy {
            md += &row("all | ", &r.name, &r.latency);
        }
        md + "\n"
    }

    fn loss_table(&self) -> String {
        let mut md = String::from(
            "## Lost per phase\n\nFrames counted lost (verdict batches lost on the verdict leg) by each subscriber, attributed to the phase of the frame whose arrival revealed the gap.\n\n| phase | began with |",
        );
        for r in &self.subscribers {
            let stalled = if is_stalled(r) { " (stalled)" } else { "" };
            md += &format!(" subscriber {}{stalled} |", r.name);
        }
        md += &format!("\n|---|---|{}\n", "---|".repeat(self.subscribers.len()));
        for (i, phase) in self.soak.phases.iter().enumerate() {
            md += &format!("| {i} | {} |", phase.name);
            for r in &self.subscribers {
                match r.phases.get(i) {
                    Some(p) => md += &format!(" {} ({}) |", p.lost, p.lost_batches),
                    None => md += " - |",
                }
            }
            md += "\n";
        }
        md + "\n"
    }

    fn events_table(&self) -> String {
        let mut md =
            String::from("## Schedule\n\n| t s | frames published | event |\n|---|---|---|\n");
        for e in &self.soak.events {
            md += &format!("| {:.2} | {} | {} |\n", e.t_s, e.frames_published, e.what);
        }
        md + "\n"
    }

    fn detector_table(&self) -> String {
        let mut md = String::from(
            "## Detector instances\n\n| detector | instance | role | first id | last id | published | ended by | counted by |\n|---|---|---|---|---|---|---|---|\n",
        );
        let mut ds: Vec<&DetectorRecord> = self.soak.ended_detectors.iter().collect();
        ds.sort_by_key(|d| (d.detector, d.instance));
        for d in ds {
            md += &format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                d.detector,
                d.instance,
                d.role,
                d.first_frame,
                d.last_frame.map_or("-".into(), |v| v.to_string()),
                d.published,
                d.ended_by,
                d.counted_by
            );
        }
        md
    }
}

//! `gmmdet demo`: the whole loop on one machine. A synthetic detector publishes frames of known,
//! misclassified and open-set detections; a `gmmdet serve` child process scores them; two verdict
//! subscribers (a "planner" and a "monitor") consume every verdict.

use std::io::{BufRead, IsTerminal, Write};
use std::os::unix::process::CommandExt;
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use gmmdet_core::model::Head;
use gmmdet_ipc::schema::{Verdict, MAX_DETECTIONS};
use gmmdet_ipc::{monotonic_ns, DetectorPublisher, Qos, VerdictSubscriber};
use gmmdet_toolkit::data::DetectionType;
use gmmdet_toolkit::eval::threshold_for_tpr;
use gmmdet_toolkit::fit::{fit_model, FitSettings};
use gmmdet_toolkit::synthetic::{FrameArrays, World};
use hdrhistogram::Histogram;

use super::serve::WaitArg;
use super::value::{count, finite_in};

#[derive(clap::Args)]
pub struct Args {
    /// Frames to publish before the summary, 1 to 10^9 (Ctrl-C stops earlier).
    #[arg(long, default_value_t = 3000, value_parser = clap::value_parser!(u64).range(1..=1_000_000_000))]
    pub frames: u64,
    /// Frames per second the detector publishes, 0.01 to 1000000.
    #[arg(long, default_value_t = 300.0, value_parser = finite_in(0.01, 1e6))]
    pub rate: f64,
    /// Detections per frame (1 to 65536).
    #[arg(long, default_value_t = 20, value_parser = count(1, MAX_DETECTIONS as u64))]
    pub detections: usize,
    /// Known classes of the synthetic detector (D = classes + 1), 2 to 1000.
    #[arg(long, default_value_t = 15, value_parser = count(2, 1000))]
    pub classes: usize,
    /// Components per class GMM, 1 to 20.
    #[arg(long, default_value_t = 5, value_parser = count(1, 20))]
    pub components: usize,
    /// How the scorer waits.
    #[arg(long, value_enum, default_value_t = WaitArg::Event)]
    pub wait: WaitArg,
    /// Seed of the synthetic world.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
}

/// Frames whose truth is kept (subscribers lag by at most their queue of 16).
const TRUTH_RING: usize = 4096;

/// What a subscriber thread has seen so far.
#[derive(Default)]
struct Seen {
    batches: AtomicU64,
    accepted: AtomicU64,
    rejected: AtomicU64,
    open_set: AtomicU64,
    open_set_caught: AtomicU64,
    correct: AtomicU64,
    correct_rejected: AtomicU64,
    lost: AtomicU64,
}

/// What the detector and the two subscriber threads share.
struct Shared {
    /// What each detection of the last [`TRUTH_RING`] frames really is, by frame id.
    truth: Mutex<Vec<Vec<DetectionType>>>,
    /// Capture-to-verdict time at the first subscriber, nanoseconds.
    rtt: Mutex<Histogram<u64>>,
    /// The "planner" and the "monitor".
    seen: [Seen; 2],
    stop: AtomicBool,
}

/// How the publishing loop ended.
struct Published {
    frames: u64,
    start: Instant,
    interrupted: bool,
}

/// The `gmmdet serve` child and its stdout.
struct ScorerChild {
    child: Child,
    stdout: std::io::BufReader<ChildStdout>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    let dir = tempfile::tempdir().context("creating a temporary directory")?;
    let service = format!("gmmdet-demo-{}", std::process::id());
    let mut world = World::new(a.classes, a.seed);
    // The detector first: its first wait installs iceoryx2's SIGINT handler, so Ctrl-C from here
    // on ends the demo through its summary rather than killing it.
    let det = DetectorPublisher::new(
        &service,
        1,
        Head::Softmax,
        world.dim() as u32,
        Qos::default(),
    )?;
    let _ = det.wait(Duration::ZERO);
    let model_path = fit_demo_model(&mut world, &a, dir.path())?;
    let scorer = ScorerChild::start(&model_path, &service, a.wait)?;
    let shared = Arc::new(Shared {
        truth: Mutex::new(vec![Vec::new(); TRUTH_RING]),
        rtt: Mutex::new(Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds")),
        seen: Default::default(),
        stop: AtomicBool::new(false),
    });
    let subscribers = start_subscribers(&service, &shared)?;
    let published = publish_frames(&det, &mut world, &a, &shared)?;
    drain_and_join(&shared, subscribers, published.frames)?;
    let (scorer_exit, scorer_totals) = scorer.stop()?;
    print_summary(&shared, &published, a.detections, &scorer_totals);
    check_complete(&shared, &published, scorer_exit)
}

/// Fits a model on the synthetic detector's training detections, thresholds it at 95% TPR of
/// correct validation detections and saves it in `dir`; returns its path.
fn fit_demo_model(
    world: &mut World,
    a: &Args,
    dir: &std::path::Path,
) -> anyhow::Result<std::path::PathBuf> {
    let t0 = Instant::now();
    let train = world.training_set(400);
    let mut model = fit_model(&train, a.components, &FitSettings::default(), &|| {})?;
    let val = world.evaluation_set("synthetic-val", [100, 0, 0, 0]);
    let correct: Vec<f64> = (0..val.len())
        .map(|i| model.max_log_likelihood(val.row(i)).0)
        .collect();
    let threshold = threshold_for_tpr(&correct, 0.95).expect("validation scores are finite");
    model
        .set_threshold(Some(threshold))
        .map_err(anyhow::Error::msg)?;
    let model_path = dir.join("demo.safetensors");
    model.save(&model_path)?;
    out!(
        "model: {} classes, D = {}, k = {}, fitted on {} detections in {:.2} s; threshold {threshold:.2} (95% of correct detections accepted)",
        a.classes,
        world.dim(),
        a.components,
        train.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(model_path)
}

impl ScorerChild {
    /// Starts `gmmdet serve` in its own process group (a terminal's Ctrl-C reaches only the
    /// demo, which then stops the scorer after the last verdicts) and waits for its ready line.
    fn start(model_path: &std::path::Path, service: &str, wait: WaitArg) -> anyhow::Result<Self> {
        let wait = match wait {
            WaitArg::Event => "event",
            WaitArg::Spin => "spin",
            WaitArg::Adaptive => "adaptive",
        };
        let exe = std::env::current_exe().context("locating the gmmdet binary")?;
        let mut child = Command::new(exe)
            .args([
                "serve",
                "--model",
                model_path.to_str().expect("utf-8 temp path"),
                "--service",
                service,
                "--wait",
                wait,
            ])
            .stdout(Stdio::piped())
            .process_group(0)
            .spawn()
            .context("starting gmmdet serve")?;
        let mut stdout = std::io::BufReader::new(child.stdout.take().expect("piped"));
        let mut line = String::new();
        stdout.read_line(&mut line)?;
        if !line.starts_with("ready") {
            let _ = child.kill();
            bail!("gmmdet serve did not start: {line}");
        }
        out!(
            "scorer: gmmdet serve --wait {wait} (pid {}) on {service}",
            child.id()
        );
        Ok(Self { child, stdout })
    }

    /// SIGTERM, then waits; returns its exit status and its last line (the totals).
    fn stop(mut self) -> anyhow::Result<(ExitStatus, String)> {
        let _ = rustix::process::kill_process(
            rustix::process::Pid::from_child(&self.child),
            rustix::process::Signal::TERM,
        );
        let status = self.child.wait()?;
        let mut totals = String::new();
        for l in self.stdout.lines().map_while(Result::ok) {
            totals = l;
        }
        Ok((status, totals))
    }
}

/// Two subscribers, each its own iceoryx2 node in its own thread; returns once both are
/// connected.
fn start_subscribers(
    service: &str,
    shared: &Arc<Shared>,
) -> anyhow::Result<Vec<JoinHandle<anyhow::Result<()>>>> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let handles = (0..2)
        .map(|i| {
            let (shared, service, ready) = (shared.clone(), service.to_string(), ready_tx.clone());
            std::thread::spawn(move || subscribe(i, &service, &shared, ready))
        })
        .collect();
    for _ in 0..2 {
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .context("a verdict subscriber did not start")?;
    }
    Ok(handles)
}

/// Subscriber `i`'s thread: tallies every verdict batch against the truth until told to stop;
/// the first subscriber also records the round trip.
fn subscribe(
    i: usize,
    service: &str,
    shared: &Shared,
    ready: std::sync::mpsc::Sender<()>,
) -> anyhow::Result<()> {
    let mut sub = VerdictSubscriber::new(service, Qos::default())?;
    ready.send(()).expect("main thread waits");
    let seen = &shared.seen[i];
    while !shared.stop.load(Relaxed) {
        let Some(batch) = sub.wait(Duration::from_millis(50))? else {
            continue;
        };
        let now = monotonic_ns();
        let h = *batch.header();
        if i == 0 {
            shared
                .rtt
                .lock()
                .expect("no panics hold it")
                .saturating_record(now.saturating_sub(h.capture_ns).max(1));
        }
        let kinds = shared.truth.lock().expect("no panics hold it")
            [h.frame_id as usize % TRUTH_RING]
            .clone();
        tally(seen, batch.verdicts(), &kinds);
        seen.batches.fetch_add(1, Relaxed);
        seen.lost.store(sub.lost(), Relaxed);
    }
    Ok(())
}

/// Counts one batch's accepted and rejected verdicts, and those of open-set and correct
/// detections.
fn tally(seen: &Seen, verdicts: &[Verdict], kinds: &[DetectionType]) {
    for (v, t) in verdicts.iter().zip(kinds) {
        let acc = v.accept();
        (if acc { &seen.accepted } else { &seen.rejected }).fetch_add(1, Relaxed);
        match t {
            DetectionType::OpenSet => {
                seen.open_set.fetch_add(1, Relaxed);
                seen.open_set_caught.fetch_add(!acc as u64, Relaxed);
            }
            DetectionType::Correct => {
                seen.correct.fetch_add(1, Relaxed);
                seen.correct_rejected.fetch_add(!acc as u64, Relaxed);
            }
            _ => {}
        }
    }
}

/// The detector: once the scorer is connected, publishes `a.frames` frames at `a.rate`,
/// recording each frame's truth first, with a status line a second. Ctrl-C ends it early.
fn publish_frames(
    det: &DetectorPublisher,
    world: &mut World,
    a: &Args,
    shared: &Shared,
) -> anyhow::Result<Published> {
    let deadline = Instant::now() + Duration::from_secs(10);
    while det.scorers() == 0 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    let period = Duration::from_secs_f64(1.0 / a.rate);
    let live = std::io::stderr().is_terminal();
    let start = Instant::now();
    let (mut next, mut last_line, mut published) = (start, start, 0u64);
    let mut interrupted = false;
    for id in 0..a.frames {
        let f = world.frame(a.detections);
        shared.truth.lock().expect("no panics hold it")[id as usize % TRUTH_RING] =
            f.iter().map(|d| d.truth).collect();
        det.publish(&FrameArrays::new(&f).frame(id, monotonic_ns()))?;
        published += 1;
        if last_line.elapsed() >= Duration::from_secs(1) {
            last_line = Instant::now();
            let line = status(published, start, shared);
            if live {
                eprint!("\r{line}   ");
            } else {
                eprintln!("{line}");
            }
        }
        next += period;
        if !det.wait(next.saturating_duration_since(Instant::now())) {
            interrupted = true;
            break;
        }
    }
    if live {
        eprintln!();
    }
    Ok(Published {
        frames: published,
        start,
        interrupted,
    })
}

/// Lets the last verdicts arrive (5 s at most), then stops and joins the subscribers.
fn drain_and_join(
    shared: &Shared,
    subscribers: Vec<JoinHandle<anyhow::Result<()>>>,
    published: u64,
) -> anyhow::Result<()> {
    let drained = Instant::now() + Duration::from_secs(5);
    while shared
        .seen
        .iter()
        .any(|s| s.batches.load(Relaxed) < published)
        && Instant::now() < drained
    {
        std::thread::sleep(Duration::from_millis(5));
    }
    shared.stop.store(true, Relaxed);
    for h in subscribers {
        h.join().expect("subscriber thread")?;
    }
    Ok(())
}

/// The final status line, the round trip's percentiles, the monitor's catch rates, each
/// subscriber's counts and the scorer's totals.
fn print_summary(shared: &Shared, p: &Published, detections: usize, scorer_totals: &str) {
    let elapsed = p.start.elapsed().as_secs_f64();
    let published = p.frames;
    let m = &shared.seen[1];
    out!("{}", status(published, p.start, shared));
    let h = shared.rtt.lock().expect("threads joined");
    let q = |p: f64| h.value_at_quantile(p) as f64 / 1000.0;
    out!(
        "summary: {published} frames in {elapsed:.2} s ({:.0} frames/s), {detections} detections each",
        published as f64 / elapsed,
    );
    out!("  round trip detector -> scorer -> subscriber: p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us", q(0.5), q(0.99), q(0.999), h.max() as f64 / 1000.0);
    out!(
        "  open-set errors caught: {} of {} ({:.1}%); correct detections rejected: {} of {} ({:.1}%)",
        m.open_set_caught.load(Relaxed),
        m.open_set.load(Relaxed),
        pct(m.open_set_caught.load(Relaxed), m.open_set.load(Relaxed)),
        m.correct_rejected.load(Relaxed),
        m.correct.load(Relaxed),
        pct(m.correct_rejected.load(Relaxed), m.correct.load(Relaxed))
    );
    for (name, s) in ["planner", "monitor"].iter().zip(&shared.seen) {
        out!(
            "  {name}: {} verdict batches, {} lost",
            s.batches.load(Relaxed),
            s.lost.load(Relaxed)
        );
    }
    out!("  scorer {scorer_totals}");
}

/// Success only when the scorer exited cleanly and both subscribers got every frame's verdicts.
fn check_complete(shared: &Shared, p: &Published, scorer_exit: ExitStatus) -> anyhow::Result<()> {
    if !scorer_exit.success() {
        bail!("gmmdet serve exited with {scorer_exit}");
    }
    let complete = shared
        .seen
        .iter()
        .all(|s| s.batches.load(Relaxed) == p.frames && s.lost.load(Relaxed) == 0);
    if !complete {
        bail!("not every frame got its verdicts at both subscribers");
    }
    if p.interrupted {
        out!(
            "interrupted after {} frames; every published frame got its verdicts",
            p.frames
        );
    }
    std::io::stdout().flush()?;
    Ok(())
}

fn pct(a: u64, b: u64) -> f64 {
    100.0 * a as f64 / b.max(1) as f64
}

/// One line: frames and rate, the round trip, the monitor's verdicts and open-set catches.
fn status(published: u64, start: Instant, shared: &Shared) -> String {
    let h = shared.rtt.lock().expect("no panics hold it");
    let m = &shared.seen[1];
    format!(
        "frames {published} ({:.0}/s) | rtt p50 {:.1} us p99 {:.1} us | accepted {} rejected {} | open-set caught {}/{}",
        published as f64 / start.elapsed().as_secs_f64().max(1e-9),
        h.value_at_quantile(0.5) as f64 / 1000.0,
        h.value_at_quantile(0.99) as f64 / 1000.0,
        m.accepted.load(Relaxed),
        m.rejected.load(Relaxed),
        m.open_set_caught.load(Relaxed),
        m.open_set.load(Relaxed)
    )
}

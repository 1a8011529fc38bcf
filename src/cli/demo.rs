//! `gmmdet demo`: the whole loop on one machine. A synthetic detector publishes frames of known,
//! misclassified and open-set detections; a `gmmdet serve` child process scores them; two verdict
//! subscribers (a "planner" and a "monitor") consume every verdict.

use std::io::{BufRead, IsTerminal, Write};
use std::os::unix::process::CommandExt;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use gmmdet::data::DetectionType;
use gmmdet::eval::threshold_for_tpr;
use gmmdet::fit::{fit_model, FitSettings};
use gmmdet::ipc::schema::{HEAD_SOFTMAX, MAX_DETECTIONS};
use gmmdet::ipc::{monotonic_ns, DetectorPublisher, Frame, Qos, VerdictSubscriber};
use gmmdet::synthetic::{FrameArrays, World};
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

pub fn run(a: Args) -> anyhow::Result<()> {
    gmmdet::ipc::quiet_iceoryx_logs();
    let dir = tempfile::tempdir().context("creating a temporary directory")?;
    let service = format!("gmmdet-demo-{}", std::process::id());
    let mut world = World::new(a.classes, a.seed);
    // The detector first: its first wait installs iceoryx2's SIGINT handler, so Ctrl-C from here
    // on ends the demo through its summary rather than killing it.
    let det = DetectorPublisher::new(
        &service,
        1,
        HEAD_SOFTMAX,
        world.dim() as u32,
        Qos::default(),
    )?;
    let _ = det.wait(Duration::ZERO);

    // 1. Fit a model on the synthetic detector's training detections; threshold at 95% TPR.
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
    let model_path = dir.path().join("demo.safetensors");
    model.save(&model_path)?;
    out!(
        "model: {} classes, D = {}, k = {}, fitted on {} detections in {:.2} s; threshold {threshold:.2} (95% of correct detections accepted)",
        a.classes,
        world.dim(),
        a.components,
        train.len(),
        t0.elapsed().as_secs_f64()
    );

    // 2. The scorer, as its own process, in its own process group: a terminal's Ctrl-C reaches
    // only the demo, which then stops the scorer after the last verdicts.
    let wait = match a.wait {
        WaitArg::Event => "event",
        WaitArg::Spin => "spin",
    };
    let exe = std::env::current_exe().context("locating the gmmdet binary")?;
    let mut serve = Command::new(exe)
        .args([
            "serve",
            "--model",
            model_path.to_str().expect("utf-8 temp path"),
            "--service",
            &service,
            "--wait",
            wait,
        ])
        .stdout(Stdio::piped())
        .process_group(0)
        .spawn()
        .context("starting gmmdet serve")?;
    let mut serve_out = std::io::BufReader::new(serve.stdout.take().expect("piped"));
    let mut line = String::new();
    serve_out.read_line(&mut line)?;
    if !line.starts_with("ready") {
        let _ = serve.kill();
        bail!("gmmdet serve did not start: {line}");
    }
    out!(
        "scorer: gmmdet serve --wait {wait} (pid {}) on {service}",
        serve.id()
    );

    // 3. What each detection really is, kept for the last TRUTH_RING frames (subscribers lag by
    // at most their queue of 16).
    let truth: Arc<Mutex<Vec<Vec<DetectionType>>>> =
        Arc::new(Mutex::new(vec![Vec::new(); TRUTH_RING]));

    // 4. Two subscribers, each its own iceoryx2 node in its own thread.
    let stop = Arc::new(AtomicBool::new(false));
    let rtt = Arc::new(Mutex::new(
        Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds"),
    ));
    let subs: Vec<Arc<Seen>> = (0..2).map(|_| Arc::new(Seen::default())).collect();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let handles: Vec<_> = subs
        .iter()
        .enumerate()
        .map(|(i, seen)| {
            let (seen, stop, truth, rtt, service, ready) = (
                seen.clone(),
                stop.clone(),
                truth.clone(),
                rtt.clone(),
                service.clone(),
                ready_tx.clone(),
            );
            std::thread::spawn(move || -> anyhow::Result<()> {
                let mut sub = VerdictSubscriber::new(&service, Qos::default())?;
                ready.send(()).expect("main thread waits");
                while !stop.load(Relaxed) {
                    let Some(batch) = sub.wait(Duration::from_millis(50))? else {
                        continue;
                    };
                    let now = monotonic_ns();
                    let h = *batch.header();
                    if i == 0 {
                        rtt.lock()
                            .expect("no panics hold it")
                            .saturating_record(now.saturating_sub(h.capture_ns).max(1));
                    }
                    let kinds = truth.lock().expect("no panics hold it")
                        [h.frame_id as usize % TRUTH_RING]
                        .clone();
                    for (v, t) in batch.verdicts().iter().zip(&kinds) {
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
                    seen.batches.fetch_add(1, Relaxed);
                    seen.lost.store(sub.lost(), Relaxed);
                }
                Ok(())
            })
        })
        .collect();
    for _ in 0..2 {
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .context("a verdict subscriber did not start")?;
    }

    // 5. The detector publishes.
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
        truth.lock().expect("no panics hold it")[id as usize % TRUTH_RING] =
            f.iter().map(|d| d.truth).collect();
        let arrays = FrameArrays::new(&f);
        det.publish(&Frame {
            frame_id: id,
            capture_ns: monotonic_ns(),
            boxes: &arrays.boxes,
            scores: &arrays.scores,
            labels: &arrays.labels,
            logits: &arrays.logits,
        })?;
        published += 1;
        if last_line.elapsed() >= Duration::from_secs(1) {
            last_line = Instant::now();
            let line = status(published, start, &rtt, &subs[1]);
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
    // 6. Let the last verdicts arrive, then stop everything and report.
    let drained = Instant::now() + Duration::from_secs(5);
    while subs.iter().any(|s| s.batches.load(Relaxed) < published) && Instant::now() < drained {
        std::thread::sleep(Duration::from_millis(5));
    }
    stop.store(true, Relaxed);
    for h in handles {
        h.join().expect("subscriber thread")?;
    }
    if live {
        eprintln!();
    }
    let _ = rustix::process::kill_process(
        rustix::process::Pid::from_child(&serve),
        rustix::process::Signal::TERM,
    );
    let status_code = serve.wait()?;
    let mut serve_totals = String::new();
    for l in serve_out.lines().map_while(Result::ok) {
        serve_totals = l;
    }
    let elapsed = start.elapsed().as_secs_f64();
    let m = &subs[1];
    out!("{}", status(published, start, &rtt, m));
    let h = rtt.lock().expect("threads joined");
    let q = |p: f64| h.value_at_quantile(p) as f64 / 1000.0;
    out!(
        "summary: {published} frames in {elapsed:.2} s ({:.0} frames/s), {} detections each",
        published as f64 / elapsed,
        a.detections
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
    for (name, s) in ["planner", "monitor"].iter().zip(&subs) {
        out!(
            "  {name}: {} verdict batches, {} lost",
            s.batches.load(Relaxed),
            s.lost.load(Relaxed)
        );
    }
    out!("  scorer {serve_totals}");
    if !status_code.success() {
        bail!("gmmdet serve exited with {status_code}");
    }
    let complete = subs
        .iter()
        .all(|s| s.batches.load(Relaxed) == published && s.lost.load(Relaxed) == 0);
    if !complete {
        bail!("not every frame got its verdicts at both subscribers");
    }
    if interrupted {
        out!("interrupted after {published} frames; every published frame got its verdicts");
    }
    std::io::stdout().flush()?;
    Ok(())
}

fn pct(a: u64, b: u64) -> f64 {
    100.0 * a as f64 / b.max(1) as f64
}

fn status(published: u64, start: Instant, rtt: &Mutex<Histogram<u64>>, m: &Seen) -> String {
    let h = rtt.lock().expect("no panics hold it");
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

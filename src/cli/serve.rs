//! `gmmdet serve`

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use gmmdet_core::Model;
use gmmdet_ipc::schema::MAX_DETECTIONS;
use gmmdet_ipc::signals::Signals;
use gmmdet_ipc::Qos;
use gmmdet_serve::harvest::HarvestOptions;
use gmmdet_serve::metrics::MetricsServer;
use gmmdet_serve::{ScorerLock, ServeOptions, Server, WaitMode};

use super::say;
use super::value::{count, finite_in};

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum WaitArg {
    /// Sleep on the logit event service until a detector notifies (no CPU while idle).
    Event,
    /// Busy-poll for the lowest latency (one core at 100%).
    Spin,
    /// As event, but for a detector at a steady rate wake a little before its next frame is
    /// due, warm the kernel and spin over its arrival (docs/performance.md).
    Adaptive,
}

/// QoS flags shared by every command that opens the services; all processes must agree.
#[derive(clap::Args, Clone)]
pub struct QosArgs {
    /// Detectors that may publish on the service at once (1 to 48).
    #[arg(long, default_value_t = Qos::default().max_detectors,
          value_parser = count(1, Qos::MAX_PORTS as u64))]
    pub max_detectors: usize,
    /// Verdict subscribers that may connect at once (1 to 48).
    #[arg(long, default_value_t = Qos::default().max_verdict_subscribers,
          value_parser = count(1, Qos::MAX_PORTS as u64))]
    pub max_subscribers: usize,
    /// Batches a subscriber queue holds (1 to 256); when full the oldest is dropped (and counted
    /// by sequence number), so a slow reader never blocks the scorer.
    #[arg(long, default_value_t = Qos::default().buffer,
          value_parser = count(1, Qos::MAX_BUFFER as u64))]
    pub buffer: usize,
}

impl QosArgs {
    pub fn qos(&self) -> Qos {
        Qos {
            max_detectors: self.max_detectors,
            max_verdict_subscribers: self.max_subscribers,
            buffer: self.buffer,
            ..Qos::default()
        }
    }
}

#[derive(clap::Args)]
pub struct Args {
    /// Model file to score with.
    #[arg(long)]
    pub model: PathBuf,
    /// Service name: logits arrive on NAME/logits, verdicts leave on NAME/verdicts.
    #[arg(long, default_value = "gmmdet")]
    pub service: String,
    /// How to wait for logit batches.
    #[arg(long, value_enum, default_value_t = WaitArg::Event)]
    pub wait: WaitArg,
    /// Append every class's log-likelihood to each verdict batch.
    #[arg(long)]
    pub per_class: bool,
    /// Seconds between progress lines (tracing, info level), 0.01 to 86400.
    #[arg(long, default_value_t = 5.0, value_parser = finite_in(0.01, 86400.0))]
    pub report_every: f64,
    /// Do not score: answer every batch with zeroed verdict records (measures the transport floor).
    /// A bench hook: refused unless built with the `hooks` feature (as `cargo bench` builds).
    #[arg(long, hide = true)]
    pub transport_only: bool,
    /// Score frames of at least N detections on two cores (a scoped thread per such frame, for
    /// large frames; off by default, one core).
    #[arg(long, value_name = "N", value_parser = count(1, MAX_DETECTIONS as u64))]
    pub second_core_from: Option<usize>,
    /// When the service already has a live scorer, wait and take over when it exits (instead
    /// of refusing to start).
    #[arg(long)]
    pub standby: bool,
    /// Serve Prometheus metrics on http://ADDR:PORT/metrics (off by default; a port of 0 picks
    /// a free one, printed in the ready line). Listen on 127.0.0.1 unless a scraper elsewhere
    /// needs it.
    #[arg(long, value_name = "ADDR:PORT")]
    pub metrics: Option<String>,
    /// Record rejected detections (their logits, box, score, class, verdict, detector, frame,
    /// capture time) into .npz segments in DIR, off the hot path (a full queue drops, counted).
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Most megabytes of segments DIR may hold (1 to 1048576); the oldest are deleted first.
    #[arg(long, value_name = "N", default_value_t = 1024, requires = "record",
          value_parser = count(1, 1 << 20))]
    pub record_max_mb: usize,
    /// Record every detection of scored batches, not only the rejected ones.
    #[arg(long, requires = "record")]
    pub record_all: bool,
    #[command(flatten)]
    pub qos: QosArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    // First: from here on SIGTERM means "finish and report", even while standing by.
    let signals = Signals::install()?;
    signals.catch_hangup()?;
    signals.ignore_the_rest()?;
    // Loaded before standing by, so a bad model fails at once; and again after a wait, so a
    // standby serves the model as it is when it takes over: the one its predecessor served
    // last (after its reloads), else the file as it is then.
    anyhow::ensure!(
        a.model.to_str().is_some(),
        "--model {}: not a UTF-8 path; status replies and the scorer's lock file carry the path \
         as JSON text",
        a.model.display()
    );
    let (mut model, mut model_id) = Model::load_with_id(&a.model)?;
    let mut model_path = std::path::absolute(&a.model).unwrap_or_else(|_| a.model.clone());
    let qos = a.qos.qos();
    let taken = ScorerLock::take(&a.service, &qos, a.standby, signals, |pid| {
        let pid = pid.map_or("unknown".to_string(), |p| p.to_string());
        say(&format!(
            "standby: {} is served by pid {pid}; taking over when it exits",
            a.service
        ))
    })?;
    let Some((lock, waited)) = taken else {
        say("stopped: before taking over the service");
        return Ok(());
    };
    if waited {
        let own = model_path.clone();
        model_path = lock
            .previous()
            .map_or(own.clone(), |p| p.model_path.clone());
        (model, model_id) = Model::load_with_id(&model_path).with_context(|| {
            format!(
                "taking over {}: the model to serve, {}",
                a.service,
                model_path.display()
            )
        })?;
        say_successor_model(&lock, &own, model_id);
    }
    // As given, unless a standby took over with another.
    let shown = if std::path::absolute(&a.model).is_ok_and(|p| p == model_path) {
        a.model.clone()
    } else {
        model_path.clone()
    };
    let opts = ServeOptions {
        service: a.service.clone(),
        model_path: model_path.clone(),
        wait: match a.wait {
            WaitArg::Event => WaitMode::Event,
            WaitArg::Spin => WaitMode::Spin,
            WaitArg::Adaptive => WaitMode::Adaptive,
        },
        per_class: a.per_class,
        qos,
        report_every: Duration::from_secs_f64(a.report_every),
        second_core_from: a.second_core_from,
        record: a.record.as_ref().map(|dir| HarvestOptions {
            dir: dir.clone(),
            all: a.record_all,
            max_bytes: a.record_max_mb as u64 * (1 << 20),
        }),
    };
    let server =
        Server::new(&model, model_id, opts, lock).context("starting the scorer service")?;
    let mut server = if a.transport_only {
        server.transport_only()?
    } else {
        server
    };
    let metrics = a
        .metrics
        .as_deref()
        .map(|addr| MetricsServer::start(addr, server.live(), &a.service))
        .transpose()?;
    let metrics_line = metrics.as_ref().map_or(String::new(), |m| {
        format!(", metrics on http://{}/metrics", m.addr())
    });
    // Tests and scripts wait for this line (docs/service.md gives its form).
    let threshold = model.threshold().map_or_else(
        || "none: every valid detection accepted".into(),
        |t| t.to_string(),
    );
    say(&format!(
        "ready: {s}/logits -> {s}/verdicts, model {} (D = {}, {} classes, threshold {threshold}){metrics_line}",
        shown.display(),
        model.dim(),
        model.num_classes(),
        s = a.service
    ));
    let totals = server.run()?;
    say(&format!("stopped: {}", totals.summary()));
    let harvest = server.harvest_counts();
    drop(metrics);
    drop(server); // the harvest writer drains its queue and closes its last segment
    if let (Some(c), Some(dir)) = (harvest, &a.record) {
        let n = |v: &std::sync::atomic::AtomicU64| v.load(std::sync::atomic::Ordering::Relaxed);
        say(&format!(
            "harvest: {} records in {} segments in {} ({} lost writing, {} segments rotated out)",
            n(&c.written),
            n(&c.segments),
            dir.display(),
            n(&c.lost_writing),
            n(&c.rotated_out)
        ));
    }
    Ok(())
}

/// Says what a standby took over with when it is not its own `--model`: the model its
/// predecessor recorded serving (after a reload), and whether that file changed since.
fn say_successor_model(lock: &ScorerLock, own: &std::path::Path, loaded: u64) {
    let Some(prev) = lock.previous() else {
        return;
    };
    let loaded = gmmdet_ipc::control::model_id_hex(loaded);
    let changed = if prev.model_id == loaded {
        String::new()
    } else {
        format!(
            "; the file changed since it served model {}, so this serves it as it is now",
            prev.model_id
        )
    };
    if prev.model_path != own || !changed.is_empty() {
        say(&format!(
            "standby: taking over with {} (model {loaded}), the model the previous scorer served, \
             not --model {}{changed}",
            prev.model_path.display(),
            own.display()
        ));
    }
}

//! `gmmdet serve`

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use gmmdet::ipc::{schema::fnv1a, Qos, ServeOptions, Server, WaitMode};
use gmmdet::Model;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum WaitArg {
    /// Sleep on the logit event service until a detector notifies (no CPU while idle).
    Event,
    /// Busy-poll for the lowest latency (one core at 100%).
    Spin,
}

/// QoS flags shared by every command that opens the services; all processes must agree.
#[derive(clap::Args, Clone)]
pub struct QosArgs {
    /// Detectors that may publish on the service at once.
    #[arg(long, default_value_t = Qos::default().max_detectors)]
    pub max_detectors: usize,
    /// Verdict subscribers that may connect at once.
    #[arg(long, default_value_t = Qos::default().max_verdict_subscribers)]
    pub max_subscribers: usize,
    /// Batches a subscriber queue holds; when full the oldest is dropped (and counted by
    /// sequence number), so a slow reader never blocks the scorer.
    #[arg(long, default_value_t = Qos::default().buffer)]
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
    /// Seconds between progress lines (tracing, info level).
    #[arg(long, default_value_t = 5.0)]
    pub report_every: f64,
    /// Do not score: answer every batch with zeroed verdict records (measures the transport floor).
    #[arg(long)]
    pub transport_only: bool,
    /// Score frames of at least N detections on two cores (a scoped thread per such frame:
    /// about half the time for large frames; off by default, one core).
    #[arg(long, value_name = "N")]
    pub second_core_from: Option<usize>,
    #[command(flatten)]
    pub qos: QosArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    gmmdet::ipc::quiet_iceoryx_logs();
    let bytes =
        std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let model = Model::from_bytes(&bytes, &a.model)?;
    let opts = ServeOptions {
        service: a.service.clone(),
        wait: match a.wait {
            WaitArg::Event => WaitMode::Event,
            WaitArg::Spin => WaitMode::Spin,
        },
        per_class: a.per_class,
        qos: a.qos.qos(),
        report_every: Duration::from_secs_f64(a.report_every.max(0.01)),
        transport_only: a.transport_only,
        second_core_from: a.second_core_from,
    };
    let mut server =
        Server::new(&model, fnv1a(&bytes), opts).context("starting the scorer service")?;
    // Tests and scripts wait for this line.
    println!(
        "ready: {s}/logits -> {s}/verdicts, model {} (D = {}, {} classes, threshold {:?})",
        a.model.display(),
        model.dim(),
        model.num_classes(),
        model.threshold(),
        s = a.service
    );
    std::io::stdout().flush()?;
    let totals = server.run()?;
    println!("stopped: {}", totals.summary());
    Ok(())
}

//! `gmmdet tail`: a service's verdict batches, one JSON line each, as any subscriber receives
//! them (on another host, through `gmmdet-tunnel`, too).

use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context;
use gmmdet_ipc::monitor::BatchRecord;
use gmmdet_ipc::signals::Signals;
use gmmdet_ipc::{monotonic_ns, Received, VerdictSubscriber};

use super::serve::QosArgs;
use super::value::{count, finite_in};

#[derive(clap::Args)]
pub struct Args {
    /// Service name: verdicts are read from NAME/verdicts.
    #[arg(long, value_name = "NAME", default_value = "gmmdet")]
    pub service: String,
    /// Stop after N batches, 1 to 10^12 (by default run until SIGINT or SIGTERM).
    #[arg(long, value_name = "N", value_parser = count(1, 1_000_000_000_000))]
    pub count: Option<usize>,
    /// Stop when no batch has arrived for SECONDS, 0.01 to 86400.
    #[arg(long, value_name = "SECONDS", value_parser = finite_in(0.01, 86400.0))]
    pub idle: Option<f64>,
    #[command(flatten)]
    pub qos: QosArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    let signals = Signals::install()?;
    let mut sub = VerdictSubscriber::new(&a.service, a.qos.qos())
        .with_context(|| format!("subscribing to {}/verdicts", a.service))?;
    // Status on stderr: stdout carries only the batches.
    eprintln!("ready: subscribed to {}/verdicts", a.service);
    let idle = a.idle.map(Duration::from_secs_f64);
    let mut last = Instant::now();
    let mut received = 0usize;
    let mut out = std::io::stdout().lock();
    while !signals.stop_requested() && a.count.is_none_or(|n| received < n) {
        if idle.is_some_and(|d| last.elapsed() >= d) {
            break;
        }
        match sub.wait_for(Duration::from_millis(100))? {
            Received::Batch(b) => {
                let record =
                    BatchRecord::new(b.header(), b.verdicts(), monotonic_ns(), sub.lost_batches());
                received += 1;
                last = Instant::now();
                let mut line = serde_json::to_string(&record).context("encoding a batch")?;
                line.push('\n');
                match out.write_all(line.as_bytes()).and_then(|()| out.flush()) {
                    Ok(()) => {}
                    // The reader is gone (`gmmdet tail | head`).
                    Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => break,
                    Err(e) => return Err(e).context("writing to stdout"),
                }
            }
            Received::Timeout => {}
            Received::Interrupted => break,
        }
    }
    eprintln!("received {received} batches, lost {}", sub.lost_batches());
    Ok(())
}

//! `gmmdet-tunnel`: one gmmdet service's verdicts (and logits) between hosts, over iceoryx2's
//! Zenoh tunnel. The work is the library's (`gmmdet_tunnel`); this parses flags and logs.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use gmmdet_ipc::relay::Leg;
use gmmdet_ipc::signals::Signals;
use gmmdet_ipc::Qos;
use gmmdet_tunnel::{GmmdetTunnel, Network, TunnelOptions};

/// Carry a gmmdet service's NAME/verdicts (and with --logits NAME/logits) to and from other
/// hosts over Zenoh. Run one on every host that has a process of the service.
#[derive(Parser)]
#[command(name = "gmmdet-tunnel", version)]
struct Args {
    /// Service name, as given to `gmmdet serve --service`.
    #[arg(long, value_name = "NAME", default_value = "gmmdet")]
    service: String,
    /// Carry NAME/logits too (a scorer on another host than its detector).
    #[arg(long)]
    logits: bool,
    /// Listen on a Zenoh endpoint, e.g. tcp/10.0.0.1:7447 or tls/10.0.0.1:7448 (repeatable;
    /// by default nothing listens).
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Connect to a Zenoh endpoint another host's tunnel listens on (repeatable; retried in the
    /// background until it answers).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// A Zenoh JSON5 configuration file (TLS, mTLS, access control); endpoints are not taken
    /// from it but from --listen and --connect.
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    /// Find peers by UDP multicast on the local network (off: robots share networks).
    #[arg(long)]
    multicast_scouting: bool,
    /// Milliseconds between looks for new ports and peers, 10 to 10000.
    #[arg(long, value_name = "MS", default_value_t = 100,
          value_parser = clap::value_parser!(u64).range(10..=10_000))]
    discovery_ms: u64,
    /// As `gmmdet serve --max-detectors`: the same on every process of the service.
    #[arg(long, value_name = "N", default_value_t = Qos::default().max_detectors)]
    max_detectors: usize,
    /// As `gmmdet serve --max-subscribers`.
    #[arg(long, value_name = "N", default_value_t = Qos::default().max_verdict_subscribers)]
    max_subscribers: usize,
    /// As `gmmdet serve --buffer`.
    #[arg(long, value_name = "N", default_value_t = Qos::default().buffer)]
    buffer: usize,
}

impl Args {
    fn options(self) -> anyhow::Result<TunnelOptions> {
        let qos = Qos {
            max_detectors: self.max_detectors,
            max_verdict_subscribers: self.max_subscribers,
            buffer: self.buffer,
            ..Qos::default()
        };
        qos.check()?;
        let mut legs = vec![Leg::Verdicts];
        if self.logits {
            legs.push(Leg::Logits);
        }
        Ok(TunnelOptions {
            service: self.service,
            legs,
            network: Network {
                listen: self.listen,
                connect: self.connect,
                zenoh_config: self.zenoh_config,
                multicast_scouting: self.multicast_scouting,
            },
            qos,
            discovery: Duration::from_millis(self.discovery_ms),
        })
    }
}

fn main() -> ExitCode {
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .init();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("gmmdet-tunnel: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    // First, so SIGINT and SIGTERM end the loop (exit 0) and SIGHUP, a closed terminal, does not.
    let signals = Signals::install()?;
    signals.catch_hangup()?;
    signals.ignore_the_rest()?;
    let options = args.options()?;
    let mut tunnel = GmmdetTunnel::open(&options)
        .with_context(|| format!("starting the tunnel of {}", options.service))?;
    tracing::info!(
        "ready: {} ({:?}), listening on {:?}, connecting to {:?}",
        options.service,
        options.legs,
        options.network.listen,
        options.network.connect
    );
    let totals = tunnel.run(signals)?;
    tracing::info!(
        "stopped: {} propagations, {} discovery failures, {} propagation failures",
        totals.propagations,
        totals.discovery_failures,
        totals.propagation_failures
    );
    Ok(())
}

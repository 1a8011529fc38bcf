//! Subcommands, one file each.

/// `println!` that never panics: [`say`] a formatted line.
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::cli::say(&format!($($arg)*))
    };
}

mod associate;
mod calibrate;
mod control;
mod dataset;
mod demo;
mod detector;
mod domain;
mod eval;
mod fit;
mod inspect;
mod monitor;
mod rehash;
mod score;
mod serve;
mod tail;
mod value;

use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser)]
#[command(
    name = "gmmdet",
    version,
    about = "GMM-Det: catch open-set errors of object detectors from their logits"
)]
pub struct Cli {
    /// More log output (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fit one GMM per known class on associated training detections, choosing k on validation.
    Fit(fit::Args),
    /// Score detections with a model: max log-likelihood, best class, accept/reject.
    Score(score::Args),
    /// Print a readable summary of a model file.
    Inspect(inspect::Args),
    /// Add a content hash to a model file written before gmmdet recorded one.
    Rehash(rehash::Args),
    /// Build open-set datasets.
    #[command(subcommand)]
    Dataset(dataset::Command),
    /// Associate detections (with logits) to ground truth: the authors' training / evaluation files.
    Associate(associate::Args),
    /// Choose the rejection threshold on a validation set and write it into the model.
    Calibrate(calibrate::Args),
    /// Open-set evaluation: GMM-Det against the baseline measures (AUROC, TPR at OSR, MUE).
    Eval(eval::Args),
    /// Score logit batches arriving over iceoryx2 shared memory; publish verdicts.
    Serve(serve::Args),
    /// Where this user's gmmdet processes meet (iceoryx2 root path and prefix); with
    /// --iceoryx2-config, the file a plain iceoryx2 client loads to meet them.
    Domain(domain::Args),
    /// Whether a scorer serves a service: pid, model, uptime, totals, latency (exit 3: none).
    Status(control::StatusArgs),
    /// Switch a running scorer to a new model (or re-read its own) between two batches.
    Reload(control::ReloadArgs),
    /// Watch a service's verdicts live: per detector frames/s, reject rate, class disagreements,
    /// capture-to-verdict latency, lost frames and restarts.
    Monitor(monitor::Args),
    /// Print a service's verdict batches as JSON lines, one per batch, as any subscriber gets them.
    Tail(tail::Args),
    /// The whole loop on this machine: synthetic detector -> gmmdet serve -> two subscribers.
    Demo(demo::Args),
    /// Publish synthetic detector frames (for tests, benchmarks, and trying `serve`).
    SyntheticDetector(detector::Args),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Fit(a) => fit::run(a),
        Command::Score(a) => score::run(a),
        Command::Inspect(a) => inspect::run(a),
        Command::Rehash(a) => rehash::run(a),
        Command::Dataset(c) => dataset::run(c),
        Command::Associate(a) => associate::run(a),
        Command::Calibrate(a) => calibrate::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Domain(a) => domain::run(a),
        Command::Status(a) => control::status(a),
        Command::Reload(a) => control::reload(a),
        Command::Monitor(a) => monitor::run(a),
        Command::Tail(a) => tail::run(a),
        Command::Demo(a) => demo::run(a),
        Command::SyntheticDetector(a) => detector::run(a),
    }
}

/// A command's own exit code, with its message already printed (`status`: 3 when no scorer
/// answers).
#[derive(Debug, thiserror::Error)]
#[error("exit code {0}")]
pub struct ExitWith(pub u8);

pub fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

/// Prints a line on stdout, or on stderr when stdout is gone (a closed pipe: `serve | head -1`),
/// so a report is never lost and never panics.
pub fn say(line: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if writeln!(out, "{line}").and_then(|()| out.flush()).is_err() {
        let _ = writeln!(std::io::stderr(), "{line}");
    }
}

/// A bar on stderr; indicatif draws nothing when stderr is not a terminal.
pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} ({elapsed}, eta {eta})")
            .expect("static template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

//! `gmmdet monitor`: a live view of a service's verdicts per detector (the counting is
//! `gmmdet_ipc::monitor`'s; this subscribes, keeps time and prints).

use std::io::{IsTerminal, Write};
use std::time::Duration;

use anyhow::Context;
use gmmdet_ipc::monitor::{DetectorReport, Interval, Monitor, SubscriberCounts};
use gmmdet_ipc::signals::Signals;
use gmmdet_ipc::{monotonic_ns, Received, VerdictSubscriber};

use super::serve::QosArgs;
use super::value::{count, finite_in};

#[derive(clap::Args)]
pub struct Args {
    /// Service name: verdicts are read from NAME/verdicts, as any subscriber reads them.
    #[arg(long, value_name = "NAME", default_value = "gmmdet")]
    pub service: String,
    /// One JSON object per line per interval instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Seconds per interval, 0.01 to 86400.
    #[arg(long, value_name = "SECONDS", default_value_t = 1.0,
          value_parser = finite_in(0.01, 86400.0))]
    pub interval: f64,
    /// Stop after N intervals, 1 to 10^9 (by default run until SIGINT or SIGTERM).
    #[arg(long, value_name = "N", value_parser = count(1, 1_000_000_000))]
    pub count: Option<usize>,
    #[command(flatten)]
    pub qos: QosArgs,
}

/// How each interval is shown.
#[derive(Clone, Copy)]
enum Show {
    Json,
    /// Clear the terminal and redraw.
    Screen,
    /// One block per interval (a pipe or a file).
    Blocks,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    // First: from here on SIGINT and SIGTERM end the loop below, and the process exits 0.
    let signals = Signals::install()?;
    let mut sub = VerdictSubscriber::new(&a.service, a.qos.qos())
        .with_context(|| format!("subscribing to {}/verdicts", a.service))?;
    let show = match (a.json, std::io::stdout().is_terminal()) {
        (true, _) => Show::Json,
        (false, true) => Show::Screen,
        (false, false) => Show::Blocks,
    };
    // At least 0.01 s (the flag's range), so never 0 ns.
    let step = Duration::from_secs_f64(a.interval).as_nanos() as u64;
    let start = monotonic_ns();
    let mut monitor = Monitor::new(start)?;
    let mut due = start.saturating_add(step);
    let mut shown = 0usize;
    while !signals.stop_requested() {
        let now = monotonic_ns();
        if now >= due {
            let counts = SubscriberCounts {
                lost_batches: sub.lost_batches(),
                scorer_restarts: sub.scorer_restarts(),
            };
            let report = monitor.report(now, counts);
            if !print(&render(show, &a.service, &report)?)? {
                return Ok(()); // the reader is gone (`gmmdet monitor | head`)
            }
            shown += 1;
            if a.count.is_some_and(|n| shown >= n) {
                return Ok(());
            }
            // After a late wake-up (a stopped process) the next interval starts now, rather
            // than a burst of empty ones catching up.
            due = match due.saturating_add(step) {
                next if next > now => next,
                _ => now.saturating_add(step),
            };
            continue;
        }
        // Checked each turn as well as in the wait: under a steady stream the wait always
        // returns a batch and would not look at the signals.
        match sub.wait_for(Duration::from_nanos(due - now))? {
            Received::Batch(b) => monitor.observe(b.header(), b.verdicts(), monotonic_ns()),
            Received::Timeout => {}
            Received::Interrupted => break,
        }
    }
    Ok(())
}

/// Writes `text` to stdout; false when stdout is closed.
fn print(text: &str) -> anyhow::Result<bool> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(false),
        Err(e) => Err(e).context("writing to stdout"),
    }
}

fn render(show: Show, service: &str, r: &Interval) -> anyhow::Result<String> {
    Ok(match show {
        Show::Json => {
            let mut line = serde_json::to_string(r).context("encoding the report")?;
            line.push('\n');
            line
        }
        // Home, clear to the end of the screen, then the table.
        Show::Screen => format!("\x1b[H\x1b[J{}", table(service, r)),
        Show::Blocks => format!("{}\n", table(service, r)),
    })
}

/// The interval and the totals, one row per detector.
fn table(service: &str, r: &Interval) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "gmmdet monitor: {service}/verdicts, t = {:.1} s, interval {:.2} s",
        r.t, r.interval_s
    );
    let _ = writeln!(
        s,
        "scorer restarts {} (total {}), lost verdict batches {} (total {})",
        r.scorer_restarts, r.totals.scorer_restarts, r.lost_batches, r.totals.lost_batches
    );
    if r.totals.untracked_batches > 0 {
        let _ = writeln!(
            s,
            "batches of detectors beyond the first {}: {} (total {})",
            gmmdet_ipc::monitor::MAX_DETECTORS,
            r.untracked_batches,
            r.totals.untracked_batches
        );
    }
    if r.detectors.is_empty() {
        let _ = writeln!(s, "no verdicts yet");
        return s;
    }
    let header = format!(
        "{:>10} {:>9} {:>10} {:>8} {:>9} {:>9} {:>9} {:>8} {:>8}",
        "detector",
        "frames",
        "frames/s",
        "reject",
        "disagree",
        "p50 us",
        "p99 us",
        "lost",
        "restarts"
    );
    for (title, rows) in [
        ("this interval", &r.detectors),
        ("since start", &r.totals.detectors),
    ] {
        let _ = writeln!(s, "\n{title}\n{header}");
        for d in rows {
            let _ = writeln!(s, "{}", row(d));
        }
    }
    s
}

fn row(d: &DetectorReport) -> String {
    let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.1}%", 100.0 * v));
    let (p50, p99) = d
        .latency_us
        .map_or(("-".to_string(), "-".to_string()), |l| {
            (format!("{:.1}", l.p50), format!("{:.1}", l.p99))
        });
    format!(
        "{:>10} {:>9} {:>10.1} {:>8} {:>9} {:>9} {:>9} {:>8} {:>8}",
        d.detector_id,
        d.frames,
        d.frames_per_s,
        pct(d.reject_rate),
        pct(d.class_disagrees_fraction),
        p50,
        p99,
        d.lost,
        d.restarts
    )
}

//! `gmmdet`: the command line. Parsing and reporting live here; the work is in the library.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    report_panics_as_internal_errors();
    let args = <cli::Cli as clap::Parser>::parse();
    cli::init_logging(args.verbose);
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<cli::ExitWith>().is_some() => {
            ExitCode::from(e.downcast_ref::<cli::ExitWith>().map_or(1, |x| x.0))
        }
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}

/// The cause chain joined by ": " on one line, each cause said once: many errors already
/// carry their cause's text in their own message (an I/O error under its path), and the
/// chain would repeat it.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain().map(|c| c.to_string()) {
        if line.contains(&cause) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&cause);
    }
    line
}

/// A panic is a bug: say so in one line with where it happened, instead of Rust's default
/// message, and exit non-zero (101, from the unwinding main thread).
fn report_panics_as_internal_errors() {
    std::panic::set_hook(Box::new(|info| {
        use std::io::Write;
        let what = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
        let place = info
            .location()
            .map_or(String::new(), |l| format!(" at {}:{}", l.file(), l.line()));
        let thread = std::thread::current();
        let _ = writeln!(
            std::io::stderr(),
            "error: internal error in gmmdet {} (thread {}{place}): {what}; this is a bug, please report it with the command line",
            env!("CARGO_PKG_VERSION"),
            thread.name().unwrap_or("unnamed"),
        );
    }));
}

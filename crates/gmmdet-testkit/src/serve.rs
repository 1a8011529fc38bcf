//! A `gmmdet serve` child as the tests start it: stderr in a file beside the temporary files
//! (kept after the test for a post-mortem), ready when its `ready:` line is printed, and stopped
//! the way a supervisor stops it.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use rustix::process::Signal;

use crate::{gmmdet_bin, Child, Ready, Stderr};

/// How long a scorer may take to print `ready:` (a loaded CI machine, a cold page cache).
const READY_TIMEOUT: Duration = Duration::from_secs(30);

/// A running `gmmdet serve`.
pub struct ServeProcess {
    pub proc: Child,
    pub ready: Ready,
    pub stderr_path: PathBuf,
}

impl ServeProcess {
    /// `gmmdet serve --model MODEL --service SERVICE EXTRA...`, once ready.
    pub fn start(model: &Path, service: &str, extra: &[&str]) -> Self {
        Self::start_with_env(model, service, extra, &[])
    }

    /// [`ServeProcess::start`] with more environment variables.
    pub fn start_with_env(
        model: &Path,
        service: &str,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> Self {
        let stderr_path = std::env::temp_dir().join(format!("{service}.stderr"));
        let stderr = std::fs::File::create(&stderr_path).expect("creating serve's stderr file");
        let mut cmd = Command::new(gmmdet_bin());
        cmd.arg("serve")
            .arg("--model")
            .arg(model)
            .args(["--service", service])
            .args(extra)
            .env("RUST_LOG", "gmmdet=info")
            .envs(env.iter().copied())
            .stderr(stderr);
        let mut proc = Child::spawn(&mut cmd, Stderr::AsSet, format!("gmmdet serve {service}"))
            .expect("starting gmmdet serve");
        let ready = proc.wait_ready(READY_TIMEOUT).unwrap_or_else(|e| {
            let log = std::fs::read_to_string(&stderr_path).unwrap_or_default();
            panic!("{e}; stderr:\n{log}")
        });
        Self {
            proc,
            ready,
            stderr_path,
        }
    }

    pub fn pid(&self) -> rustix::process::Pid {
        self.proc.pid()
    }

    /// SIGTERM; the exit status must be 0 and the totals line printed; returns that line.
    pub fn stop(mut self) -> String {
        let status = self.proc.end(Signal::TERM).expect("reaping gmmdet serve");
        assert!(
            status.success(),
            "serve exited with {status}: {}",
            self.stderr()
        );
        self.proc
            .line_starting("stopped:", Duration::from_secs(5))
            .expect("the totals line")
    }

    /// Its stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }
}

//! A child process as the tests and benches drive it: its stdout lines on a channel, its stderr
//! kept when asked, waits with deadlines that name the process, and a kill when it is dropped so
//! a failing test leaves nothing running.

use std::fmt;
use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Command, ExitStatus, Stdio};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rustix::process::{kill_process, Pid, Signal};

use crate::Ready;

/// What went wrong with a child; its `Debug` is its message, so `unwrap` reads well in a test.
#[derive(thiserror::Error)]
pub enum ChildError {
    #[error("starting {what}: {source}")]
    Spawn {
        what: String,
        source: std::io::Error,
    },
    #[error("{what}: no {expected} within {timeout:?}{stderr}")]
    Timeout {
        what: String,
        expected: String,
        timeout: Duration,
        stderr: String,
    },
    #[error("{what}: exited before printing {expected}{stderr}")]
    Exited {
        what: String,
        expected: String,
        stderr: String,
    },
    #[error("{what}: exited with {status}{stderr}")]
    Failed {
        what: String,
        status: ExitStatus,
        stderr: String,
    },
    #[error("{what}: {action}: {source}")]
    Io {
        what: String,
        action: &'static str,
        source: std::io::Error,
    },
}

impl fmt::Debug for ChildError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

/// What becomes of a child's stderr.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stderr {
    /// As the command set it (a file, null, or inherited).
    AsSet,
    /// Kept in memory: [`Child::stderr`], [`Child::wait_stderr`].
    Keep,
}

/// A running child.
pub struct Child {
    pub child: std::process::Child,
    /// Its stdout, a line at a time; disconnected after its last line.
    pub stdout: Receiver<String>,
    stderr: Option<Arc<Mutex<String>>>,
    /// The thread keeping stderr, joined once the child exited so nothing it wrote is missed.
    stderr_reader: Option<std::thread::JoinHandle<()>>,
    what: String,
}

/// The `gmmdet` binary of this build: beside the test or bench executable's `deps/` directory,
/// where cargo puts a package's binaries (`GMMDET_BIN` overrides).
pub fn gmmdet_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("GMMDET_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("the running executable's path");
    let dir = exe.parent().expect("an executable has a directory");
    let dir = if dir.ends_with("deps") {
        dir.parent().unwrap_or(dir)
    } else {
        dir
    };
    let bin = dir.join("gmmdet");
    assert!(
        bin.is_file(),
        "{} is missing: build the workspace's binary (`cargo test --workspace` and `cargo bench` do)",
        bin.display()
    );
    bin
}

/// Lines read from `r` by a thread, sent until the receiver is gone.
pub fn lines_of(r: impl Read + Send + 'static) -> Receiver<String> {
    let (tx, rx) = channel();
    std::thread::spawn(move || {
        for line in BufReader::new(r).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

/// The next line of `lines` starting with `prefix` within `timeout`, others skipped.
pub fn line_starting(
    lines: &Receiver<String>,
    prefix: &str,
    timeout: Duration,
    what: &str,
) -> Result<String, ChildError> {
    let end = Instant::now() + timeout;
    loop {
        match lines.recv_timeout(end.saturating_duration_since(Instant::now())) {
            Ok(line) if line.starts_with(prefix) => return Ok(line),
            Ok(_) => {}
            Err(RecvTimeoutError::Timeout) => {
                return Err(ChildError::Timeout {
                    what: what.into(),
                    expected: format!("{prefix:?} line"),
                    timeout,
                    stderr: String::new(),
                })
            }
            Err(RecvTimeoutError::Disconnected) => {
                return Err(ChildError::Exited {
                    what: what.into(),
                    expected: format!("{prefix:?}"),
                    stderr: String::new(),
                })
            }
        }
    }
}

impl Child {
    /// Starts `cmd` with its stdout piped (and its stderr kept if `stderr` says so); `what`
    /// names it in every error.
    pub fn spawn(
        cmd: &mut Command,
        stderr: Stderr,
        what: impl Into<String>,
    ) -> Result<Child, ChildError> {
        let what = what.into();
        cmd.stdout(Stdio::piped());
        if stderr == Stderr::Keep {
            cmd.stderr(Stdio::piped());
        }
        let mut child = cmd.spawn().map_err(|source| ChildError::Spawn {
            what: what.clone(),
            source,
        })?;
        let stdout = lines_of(child.stdout.take().expect("stdout is piped"));
        let (kept, stderr_reader) = match child.stderr.take() {
            Some(err) => {
                let text = Arc::new(Mutex::new(String::new()));
                let sink = Arc::clone(&text);
                let reader = std::thread::spawn(move || {
                    for line in BufReader::new(err).lines().map_while(Result::ok) {
                        let mut s = sink.lock().unwrap_or_else(|e| e.into_inner());
                        s.push_str(&line);
                        s.push('\n');
                    }
                });
                (Some(text), Some(reader))
            }
            None => (None, None),
        };
        Ok(Child {
            child,
            stdout,
            stderr: kept,
            stderr_reader,
            what,
        })
    }

    pub fn pid(&self) -> Pid {
        Pid::from_child(&self.child)
    }

    pub fn what(&self) -> &str {
        &self.what
    }

    /// The stderr kept so far ("" unless spawned with [`Stderr::Keep`]).
    pub fn stderr(&self) -> String {
        self.stderr.as_ref().map_or_else(String::new, |s| {
            s.lock().unwrap_or_else(|e| e.into_inner()).clone()
        })
    }

    /// The kept stderr as an error's tail.
    fn stderr_tail(&self) -> String {
        let s = self.stderr();
        if s.is_empty() {
            s
        } else {
            format!("; stderr:\n{s}")
        }
    }

    /// The next stdout line starting with `prefix` within `timeout`, others skipped.
    pub fn line_starting(&self, prefix: &str, timeout: Duration) -> Result<String, ChildError> {
        line_starting(&self.stdout, prefix, timeout, &self.what).map_err(|e| self.with_stderr(e))
    }

    fn with_stderr(&self, e: ChildError) -> ChildError {
        match e {
            ChildError::Timeout {
                what,
                expected,
                timeout,
                ..
            } => ChildError::Timeout {
                what,
                expected,
                timeout,
                stderr: self.stderr_tail(),
            },
            ChildError::Exited { what, expected, .. } => ChildError::Exited {
                what,
                expected,
                stderr: self.stderr_tail(),
            },
            other => other,
        }
    }

    /// Its `ready:` line on stdout within `timeout`; a child that prints none is killed.
    pub fn wait_ready(&mut self, timeout: Duration) -> Result<Ready, ChildError> {
        let r = self.line_starting(Ready::PREFIX, timeout);
        if r.is_err() {
            let _ = self.end(Signal::KILL);
        }
        r.map(|line| Ready::parse(&line).expect("a line with the prefix parses"))
    }

    /// Its `ready:` message on the kept stderr within `timeout` (`tail` prints it there,
    /// keeping stdout for data; the tunnel logs it); a child that prints none is killed.
    pub fn wait_ready_on_stderr(&mut self, timeout: Duration) -> Result<Ready, ChildError> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(ready) = self.stderr().lines().find_map(Ready::find) {
                return Ok(ready);
            }
            if self.exited().is_some() {
                // Everything it wrote is read once its stderr reader ends.
                if let Some(reader) = self.stderr_reader.take() {
                    let _ = reader.join();
                }
                if let Some(ready) = self.stderr().lines().find_map(Ready::find) {
                    return Ok(ready);
                }
                return Err(ChildError::Exited {
                    what: self.what.clone(),
                    expected: format!("{:?}", Ready::PREFIX),
                    stderr: self.stderr_tail(),
                });
            }
            if Instant::now() >= end {
                let e = ChildError::Timeout {
                    what: self.what.clone(),
                    expected: format!("{:?} on stderr", Ready::PREFIX),
                    timeout,
                    stderr: self.stderr_tail(),
                };
                let _ = self.end(Signal::KILL);
                return Err(e);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits until the kept stderr holds `needle`.
    pub fn wait_stderr(&self, needle: &str, timeout: Duration) -> Result<(), ChildError> {
        let end = Instant::now() + timeout;
        loop {
            if self.stderr().contains(needle) {
                return Ok(());
            }
            if Instant::now() >= end {
                return Err(ChildError::Timeout {
                    what: self.what.clone(),
                    expected: format!("{needle:?} on stderr"),
                    timeout,
                    stderr: self.stderr_tail(),
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Sends `signal` (a child already gone is not an error: it may have just exited).
    pub fn signal(&self, signal: Signal) {
        let _ = kill_process(self.pid(), signal);
    }

    /// Sends `signal` and reaps the child.
    pub fn end(&mut self, signal: Signal) -> Result<ExitStatus, ChildError> {
        self.signal(signal);
        self.reap()
    }

    /// Waits for the child to exit.
    pub fn reap(&mut self) -> Result<ExitStatus, ChildError> {
        self.child.wait().map_err(|source| ChildError::Io {
            what: self.what.clone(),
            action: "waiting for it",
            source,
        })
    }

    /// Waits for it to exit within `timeout`, which must be a success; its whole kept stderr
    /// (read to its end).
    pub fn finish(&mut self, timeout: Duration) -> Result<String, ChildError> {
        let status = self.wait_exit(timeout)?;
        if let Some(reader) = self.stderr_reader.take() {
            let _ = reader.join();
        }
        self.succeeded(status)?;
        Ok(self.stderr())
    }

    /// SIGTERM, as a supervisor stops it, then [`Child::finish`].
    pub fn stop(&mut self, timeout: Duration) -> Result<String, ChildError> {
        self.signal(Signal::TERM);
        self.finish(timeout)
    }

    /// Every stdout line it printed, once it has exited within `timeout` with success.
    pub fn lines_until_exit(&mut self, timeout: Duration) -> Result<Vec<String>, ChildError> {
        let status = self.wait_exit(timeout)?;
        self.succeeded(status)?;
        // The reader thread ends at end of file, after the last line.
        Ok(self.stdout.iter().collect())
    }

    fn succeeded(&self, status: ExitStatus) -> Result<(), ChildError> {
        if status.success() {
            Ok(())
        } else {
            Err(ChildError::Failed {
                what: self.what.clone(),
                status,
                stderr: self.stderr_tail(),
            })
        }
    }

    /// Its exit status within `timeout`.
    pub fn wait_exit(&mut self, timeout: Duration) -> Result<ExitStatus, ChildError> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.exited() {
                return Ok(s);
            }
            if Instant::now() >= end {
                return Err(ChildError::Timeout {
                    what: self.what.clone(),
                    expected: "exit".into(),
                    timeout,
                    stderr: self.stderr_tail(),
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Its exit status if it has exited.
    pub fn exited(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }
}

/// A test that fails must not leave its children running.
impl Drop for Child {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

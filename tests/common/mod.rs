//! Shared by the integration tests: where the generated fixtures are.
#![allow(dead_code)] // each test crate uses a part

use std::path::PathBuf;

/// The scikit-learn fixtures made by `tests/fixtures/gen_sklearn.py` (scripts/test runs it).
/// Missing fixtures fail the test: a parity test that cannot find its peer must not pass.
pub fn sklearn_fixtures() -> PathBuf {
    let dir = std::env::var_os("GMMDET_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/fixtures/sklearn")
        });
    assert!(
        dir.join("expected.json").exists(),
        "no fixtures in {}: run scripts/test, or .venv/bin/python tests/fixtures/gen_sklearn.py {}",
        dir.display(),
        dir.display()
    );
    dir
}

pub fn expected() -> serde_json::Value {
    let text = std::fs::read_to_string(sklearn_fixtures().join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

pub fn f64s(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap_or(f64::NEG_INFINITY))
        .collect()
}

/// A `gmmdet serve` child process.
pub struct ServeProcess {
    pub child: std::process::Child,
    pub stdout: std::sync::mpsc::Receiver<String>,
    pub stderr_path: PathBuf,
}

/// A service name no other test (or test run) uses.
pub fn unique_service(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "gmmdet-test-{}-{}-{tag}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    )
}

impl ServeProcess {
    /// Starts `gmmdet serve` and waits for its `ready` line.
    pub fn start(model: &std::path::Path, service: &str, extra: &[&str]) -> Self {
        use std::io::BufRead;
        let stderr_path = std::env::temp_dir().join(format!("{service}.stderr"));
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_gmmdet"))
            .args([
                "serve",
                "--model",
                model.to_str().unwrap(),
                "--service",
                service,
            ])
            .args(extra)
            .env("RUST_LOG", "gmmdet=info")
            .stdout(std::process::Stdio::piped())
            .stderr(std::fs::File::create(&stderr_path).unwrap())
            .spawn()
            .unwrap();
        let out = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let first = rx
            .recv_timeout(std::time::Duration::from_secs(30))
            .expect("serve printed nothing");
        assert!(first.starts_with("ready:"), "{first}");
        Self {
            child,
            stdout: rx,
            stderr_path,
        }
    }

    pub fn pid(&self) -> rustix::process::Pid {
        rustix::process::Pid::from_child(&self.child)
    }

    /// SIGTERM, then the exit status must be 0 and the totals line printed; returns it.
    pub fn stop(mut self) -> String {
        rustix::process::kill_process(self.pid(), rustix::process::Signal::TERM).unwrap();
        let status = self.child.wait().unwrap();
        let stderr = std::fs::read_to_string(&self.stderr_path).unwrap_or_default();
        assert!(status.success(), "serve exited with {status}: {stderr}");
        let last = self
            .stdout
            .recv_timeout(std::time::Duration::from_secs(5))
            .expect("no totals line");
        assert!(last.starts_with("stopped:"), "{last}");
        last
    }

    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }
}

/// Polls `f` until it is true or `secs` pass.
pub fn wait_until(secs: f64, mut f: impl FnMut() -> bool) -> bool {
    let end = std::time::Instant::now() + std::time::Duration::from_secs_f64(secs);
    while std::time::Instant::now() < end {
        if f() {
            return true;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    f()
}

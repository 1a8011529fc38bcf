//! Shared by the integration tests: where the generated fixtures are.
#![allow(dead_code)] // each test crate uses a part

pub mod alloc;

use std::path::PathBuf;

/// A generated fixture directory: `$env`, else `target/fixtures/<sub>`. Missing fixtures fail
/// the test: a parity test that cannot find its peer must not pass.
fn fixtures(env: &str, sub: &str, marker: &str, script: &str) -> PathBuf {
    let dir = std::env::var_os(env).map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("target/fixtures")
            .join(sub)
    });
    assert!(
        dir.join(marker).exists(),
        "no fixtures in {}: run scripts/test, or .venv/bin/python tests/fixtures/{script} {}",
        dir.display(),
        dir.display()
    );
    dir
}

/// The scikit-learn fixtures made by `tests/fixtures/gen_sklearn.py` (scripts/test runs it).
pub fn sklearn_fixtures() -> PathBuf {
    fixtures(
        "GMMDET_FIXTURES",
        "sklearn",
        "expected.json",
        "gen_sklearn.py",
    )
}

/// The pycocotools fixtures made by `tests/fixtures/gen_coco_ap.py`.
pub fn coco_ap_fixtures() -> PathBuf {
    fixtures(
        "GMMDET_COCO_AP_FIXTURES",
        "coco_ap",
        "expected_ap.json",
        "gen_coco_ap.py",
    )
}

/// One run of the `gmmdet` binary.
pub struct Run {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

impl Run {
    pub fn ok(&self) -> bool {
        self.code == 0
    }
}

pub fn gmmdet(args: &[&str]) -> Run {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args(args)
        .output()
        .unwrap();
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// Runs `gmmdet`, asserts success, returns its stdout.
pub fn gmmdet_ok(args: &[&str]) -> String {
    let r = gmmdet(args);
    assert!(r.ok(), "gmmdet {args:?}: {}", r.stderr);
    r.stdout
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
    /// The `ready:` line.
    pub ready: String,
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
        Self::start_with_env(model, service, extra, &[])
    }

    /// [`ServeProcess::start`] with more environment variables.
    pub fn start_with_env(
        model: &std::path::Path,
        service: &str,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> Self {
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
            .envs(env.iter().copied())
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
            ready: first,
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

/// A test that fails before `stop` must not leave its scorer running.
impl Drop for ServeProcess {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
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

/// Publishes one frame of a single detection (D = 7, the fixture model's), a confident class 0.
pub fn publish_one(det: &gmmdet_ipc::DetectorPublisher, frame_id: u64) {
    let logits = [5.0f32, -5.0, -5.0, -5.0, -5.0, -5.0, -5.0];
    det.publish(&gmmdet_core::Frame {
        frame_id,
        capture_ns: gmmdet_ipc::monotonic_ns(),
        boxes: &[[0.0, 0.0, 1.0, 1.0]],
        scores: &[0.9],
        labels: &[0],
        logits: &logits,
    })
    .unwrap();
}

/// Publishes one single-detection frame and waits for its verdict (D = 7, the fixture model's).
pub fn round_trip(
    det: &gmmdet_ipc::DetectorPublisher,
    sub: &mut gmmdet_ipc::VerdictSubscriber,
    frame_id: u64,
) -> bool {
    use std::time::{Duration, Instant};
    publish_one(det, frame_id);
    let end = Instant::now() + Duration::from_secs(10);
    while Instant::now() < end {
        if let Some(b) = sub.wait(Duration::from_millis(50)).unwrap() {
            if b.header().frame_id == frame_id {
                return true;
            }
        }
    }
    false
}

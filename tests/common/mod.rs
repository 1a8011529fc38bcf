//! Shared by the integration tests: where the generated fixtures are, and one-shot runs of the
//! binary; the processes they drive come from the test kit (crates/gmmdet-testkit).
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

// The processes and waits the tests share, from the test kit; each test binary uses a part.
#[allow(unused_imports)]
pub use gmmdet_testkit::{publish_one, round_trip, unique_service, wait_until, ServeProcess};

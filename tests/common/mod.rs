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

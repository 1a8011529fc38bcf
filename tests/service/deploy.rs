//! contrib/systemd: the units pass `systemd-analyze verify` with gmmdet's path filled in, and the
//! health check they run (`gmmdet status`) is the one `tests/service/control.rs` tests.

use std::path::Path;
use std::process::Command;

const UNITS: [&str; 3] = [
    "gmmdet-serve.service",
    "gmmdet-serve-health.service",
    "gmmdet-serve-health.timer",
];

#[test]
fn systemd_units_verify() {
    let analyze = Path::new("/usr/bin/systemd-analyze");
    assert!(
        analyze.exists(),
        "systemd-analyze is missing (Debian package systemd; .ci/run installs it)"
    );
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("contrib/systemd");
    let dir = tempfile::tempdir().unwrap();
    for unit in UNITS {
        let text = std::fs::read_to_string(src.join(unit)).unwrap();
        let text = text.replace("/usr/local/bin/gmmdet", env!("CARGO_BIN_EXE_gmmdet"));
        assert!(text.contains(env!("CARGO_BIN_EXE_gmmdet")) || unit.ends_with(".timer"));
        std::fs::write(dir.path().join(unit), text).unwrap();
    }
    let o = Command::new(analyze)
        .arg("verify")
        .args(UNITS.iter().map(|u| dir.path().join(u)))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    // The only complaint allowed: the example user does not exist on this machine.
    let complaints: Vec<&str> = err
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.contains("robot"))
        .collect();
    assert!(o.status.success() && complaints.is_empty(), "{err}");
}

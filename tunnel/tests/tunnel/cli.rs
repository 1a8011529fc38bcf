//! `gmmdet-tunnel`'s flags and signals, as a process on this machine with nothing to reach
//! (no --listen, no --connect: nothing is exposed).

use crate::common;

use std::process::{Command, Output};
use std::time::Duration;

use rustix::process::Signal;

/// Runs the tunnel with `args` in a runtime directory of its own; it must exit by itself
/// within 30 s.
fn run(args: &[&str]) -> Output {
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(common::tunnel_bin())
        .args(args)
        .env("XDG_RUNTIME_DIR", dir.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let end = std::time::Instant::now() + Duration::from_secs(30);
    while child.try_wait().unwrap().is_none() {
        if std::time::Instant::now() > end {
            let _ = child.kill();
            panic!("{args:?}: still running after 30 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn fails_with(args: &[&str], code: i32, needle: &str) {
    let out = run(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{args:?}: {err}");
    assert!(err.contains(needle), "{args:?}: {needle:?} not in {err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn bad_flags_are_named() {
    fails_with(
        &["--connect", "10.0.0.1:7447"],
        1,
        "--connect \"10.0.0.1:7447\"",
    );
    fails_with(&["--listen", "tcp/"], 1, "--listen \"tcp/\"");
    fails_with(&["--discovery-ms", "0"], 2, "--discovery-ms");
    fails_with(&["--buffer", "0"], 1, "buffer must be in 1..=256");
    fails_with(
        &["--zenoh-config", "/nonexistent/z.json5"],
        1,
        "--zenoh-config /nonexistent/z.json5",
    );
}

#[test]
fn a_zenoh_file_may_not_name_endpoints_and_a_broken_one_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let with_endpoints = dir.path().join("listen.json5");
    std::fs::write(
        &with_endpoints,
        r#"{ connect: { endpoints: ["tcp/10.0.0.1:7447"] } }"#,
    )
    .unwrap();
    let f = with_endpoints.to_str().unwrap();
    fails_with(
        &["--zenoh-config", f],
        1,
        "connect endpoints are set with --listen and --connect",
    );
    let broken = dir.path().join("broken.json5");
    std::fs::write(&broken, "{ transport: { link: ").unwrap();
    fails_with(
        &["--zenoh-config", broken.to_str().unwrap()],
        1,
        "--zenoh-config",
    );
}

#[test]
fn listening_on_an_address_this_host_does_not_have_is_a_clear_error() {
    // 192.0.2.0/24 is TEST-NET-1: never an address of this machine.
    fails_with(
        &["--listen", "tcp/192.0.2.1:7447"],
        1,
        "opening the zenoh session",
    );
}

#[test]
fn sigterm_and_sigint_stop_it_cleanly_and_sighup_does_not() {
    for stop in [Signal::TERM, Signal::INT] {
        let dir = tempfile::tempdir().unwrap();
        let mut child = Command::new(common::tunnel_bin())
            .args(["--service", "signals"])
            .env("XDG_RUNTIME_DIR", dir.path())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let pid = rustix::process::Pid::from_child(&child);
        std::thread::sleep(Duration::from_millis(1500));
        rustix::process::kill_process(pid, Signal::HUP).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        assert!(
            child.try_wait().unwrap().is_none(),
            "SIGHUP ended the tunnel"
        );
        rustix::process::kill_process(pid, stop).unwrap();
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{stop:?}: {err}");
        assert!(err.contains("ready:") && err.contains("stopped:"), "{err}");
    }
}

#[test]
fn a_second_tunnel_of_a_service_on_one_host_is_refused_naming_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let start = || {
        Command::new(common::tunnel_bin())
            .args(["--service", "twice"])
            .env("XDG_RUNTIME_DIR", dir.path())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let first = start();
    let pid = first.id();
    std::thread::sleep(Duration::from_millis(1500));
    let second = start().wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("already has a tunnel on this host (pid {pid})")),
        "{err}"
    );
    // Another service on the same host is not refused, and once the first stops its lock is free.
    let other = Command::new(common::tunnel_bin())
        .args(["--service", "other"])
        .env("XDG_RUNTIME_DIR", dir.path())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    for c in [first, other] {
        let p = rustix::process::Pid::from_child(&c);
        std::thread::sleep(Duration::from_millis(500));
        rustix::process::kill_process(p, Signal::TERM).unwrap();
        let out = c.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let mut again = start();
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        again.try_wait().unwrap().is_none(),
        "refused after the first stopped"
    );
    let p = rustix::process::Pid::from_child(&again);
    rustix::process::kill_process(p, Signal::TERM).unwrap();
    assert!(again.wait().unwrap().success());
}

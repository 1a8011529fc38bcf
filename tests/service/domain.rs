//! `gmmdet domain`: what it prints is where the user's scorer is, and its iceoryx2
//! configuration file is written whole, private, and never over what it must not replace.
//! (A plain iceoryx2 client joining with that file: python/tests/test_stranger_client.py.)

use crate::common;

use std::os::unix::fs::PermissionsExt;

use common::{gmmdet, unique_service, ServeProcess};
use gmmdet_core::random_model;

#[test]
fn the_domain_printed_is_where_the_scorer_is() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    random_model(6, 3, 5).save(&model).unwrap();
    let service = unique_service("domain");
    let serve = ServeProcess::start(&model, &service, &[]);
    let config = dir.path().join("iox2.toml");
    let r = gmmdet(&[
        "domain",
        "--json",
        "--iceoryx2-config",
        config.to_str().unwrap(),
    ]);
    assert!(r.ok(), "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["private"], true);
    let root = v["root_path"].as_str().unwrap();
    let prefix = v["prefix"].as_str().unwrap();
    assert!(
        prefix.starts_with("iox2_") && prefix.len() == "iox2_".len() + 17,
        "{prefix}"
    );
    // This process finds the same domain, and the scorer's lock is in its root under its
    // prefix: the domain printed is the scorer's.
    gmmdet_ipc::quiet_iceoryx_logs();
    let mine = gmmdet_ipc::domain::Domain::get().unwrap();
    assert_eq!(mine.root().to_str().unwrap(), root);
    assert_eq!(mine.prefix(), prefix);
    let readable = service.replace('-', "_");
    let held = std::fs::read_dir(root)
        .unwrap()
        .filter_map(Result::ok)
        .any(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with(prefix) && name.contains(&readable) && name.ends_with(".scorer.lock")
        });
    assert!(
        held,
        "no scorer lock of {service} under {root} with {prefix}"
    );
    let token = std::fs::read_to_string(v["token_file"].as_str().unwrap()).unwrap();
    assert_eq!(format!("iox2_{}_", token.trim()), prefix);
    let counter = std::path::Path::new(v["node_counter"].as_str().unwrap());
    assert_eq!(
        counter.metadata().unwrap().permissions().mode() & 0o777,
        0o600
    );
    let text = std::fs::read_to_string(&config).unwrap();
    assert!(text.contains(&format!("root-path = \"{root}\"")), "{text}");
    assert!(text.contains(&format!("prefix = \"{prefix}\"")), "{text}");
    assert_eq!(
        config.metadata().unwrap().permissions().mode() & 0o777,
        0o600
    );
    serve.stop();
}

#[test]
fn a_config_file_that_cannot_be_written_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no/such/dir/iox2.toml");
    let r = gmmdet(&["domain", "--iceoryx2-config", missing.to_str().unwrap()]);
    assert_eq!(r.code, 1, "{}", r.stderr);
    assert!(
        r.stderr.contains("--iceoryx2-config") && r.stderr.contains("no/such/dir"),
        "{}",
        r.stderr
    );
    // A directory, a FIFO: refused, left as they are.
    let r = gmmdet(&["domain", "--iceoryx2-config", dir.path().to_str().unwrap()]);
    assert_eq!(r.code, 1, "{}", r.stderr);
    assert!(dir.path().is_dir());
    let fifo = dir.path().join("fifo");
    rustix::fs::mknodat(
        rustix::fs::CWD,
        &fifo,
        rustix::fs::FileType::Fifo,
        rustix::fs::Mode::from_raw_mode(0o600),
        0,
    )
    .unwrap();
    let r = gmmdet(&["domain", "--iceoryx2-config", fifo.to_str().unwrap()]);
    assert_eq!(r.code, 1, "{}", r.stderr);
    assert!(r.stderr.contains("--iceoryx2-config"), "{}", r.stderr);
    assert!(
        !r.stderr.contains("panicked") && !r.stderr.contains("internal error"),
        "{}",
        r.stderr
    );
}

#[test]
fn iceoryx2s_own_domain_is_said_and_a_bad_choice_named() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .args(["domain", "--json"])
        .env("GMMDET_IPC_DOMAIN", "iceoryx2")
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["private"], false);
    assert!(
        v["token_file"].is_null() && v["node_counter"].is_null(),
        "{v}"
    );
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gmmdet"))
        .arg("domain")
        .env("GMMDET_IPC_DOMAIN", "shared")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("GMMDET_IPC_DOMAIN=\"shared\""), "{err}");
}

/// The configuration file is never written over the domain's own files (its token, its node
/// counter) nor into its iceoryx2 root: either would cut every process of the user off.
#[test]
fn the_config_file_never_replaces_the_domains_own_files() {
    let run = tempfile::tempdir().unwrap();
    std::fs::set_permissions(run.path(), std::fs::Permissions::from_mode(0o700)).unwrap();
    let domain = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_gmmdet"))
            .arg("domain")
            .args(args)
            .env("XDG_RUNTIME_DIR", run.path())
            .env_remove("GMMDET_IPC_DOMAIN")
            .output()
            .unwrap()
    };
    let out = domain(&["--json"]);
    assert!(out.status.success(), "{out:?}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let token_file = v["token_file"].as_str().unwrap().to_string();
    let token = std::fs::read(&token_file).unwrap();
    let counter = v["node_counter"].as_str().unwrap().to_string();
    let counter_bytes = std::fs::read(&counter).unwrap();
    let inside = format!("{}iox2.toml", v["root_path"].as_str().unwrap());
    for target in [&token_file, &counter, &inside] {
        let out = domain(&["--iceoryx2-config", target]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{target}: {err}");
        assert!(
            err.contains("--iceoryx2-config") && err.contains(target.as_str()),
            "{err}"
        );
    }
    assert_eq!(
        std::fs::read(&token_file).unwrap(),
        token,
        "the token is intact"
    );
    assert_eq!(
        std::fs::read(&counter).unwrap(),
        counter_bytes,
        "the counter is intact"
    );
    assert!(!std::path::Path::new(&inside).exists());
    let again = domain(&["--json"]);
    assert_eq!(again.stdout, out.stdout, "the same domain afterwards");
    let _ = std::fs::remove_file(&counter);
}

//! Another local user against a running scorer: it can neither read the service, nor write to
//! it, nor deny it to its owner. Runs as root (to create that user with useradd and act as it
//! with runuser); elsewhere it says why it did nothing.

mod common;

use std::os::unix::fs::MetadataExt;
use std::process::{Command, Output};

use common::{round_trip, sklearn_fixtures, unique_service, wait_until, ServeProcess};
use gmmdet::ipc::{DetectorPublisher, Domain, Qos, VerdictSubscriber};
use gmmdet::model::Head;

/// A user made for this test and removed (with what it left behind) afterwards.
struct OtherUser {
    name: String,
    uid: u32,
}

impl OtherUser {
    fn create() -> Self {
        let name = format!("gmmdet-t{}", std::process::id());
        let ok = Command::new("useradd")
            .args(["-M", "-N", "-s", "/bin/sh", &name])
            .status()
            .unwrap()
            .success();
        assert!(ok, "useradd {name}");
        let out = Command::new("id").args(["-u", &name]).output().unwrap();
        let uid = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
        Self { name, uid }
    }

    /// `sh -c script` as this user, with a clean environment.
    fn sh(&self, script: &str) -> Output {
        Command::new("runuser")
            .args(["-u", &self.name, "--", "env", "-i", "PATH=/usr/bin:/bin"])
            .args(["sh", "-c", script])
            .output()
            .unwrap()
    }
}

impl Drop for OtherUser {
    fn drop(&mut self) {
        let _ = Command::new("userdel").arg(&self.name).status();
        let _ = std::fs::remove_dir_all(format!("/tmp/gmmdet-{}", self.uid));
        for e in std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
        {
            if e.metadata().is_ok_and(|m| m.uid() == self.uid) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn another_user_can_neither_read_nor_write_nor_deny_the_service() {
    if !rustix::process::geteuid().is_root() {
        eprintln!("skipped: needs root to create a second user (useradd) and act as it");
        return;
    }
    let service = unique_service("security");
    let serve = ServeProcess::start(&sklearn_fixtures().join("sk_k5.safetensors"), &service, &[]);
    let domain = Domain::get().unwrap();
    let other = OtherUser::create();
    let bin = env!("CARGO_BIN_EXE_gmmdet");

    // Nothing of the domain is open to others: its directory, and every file of its prefix in
    // /dev/shm (iceoryx2 makes one of them 0666; the domain closes it).
    let shm: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(domain.prefix()))
        .collect();
    assert!(!shm.is_empty());
    for e in &shm {
        let mode = e.metadata().unwrap().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{:?} is {mode:o}", e.path());
    }
    let root = domain.root();
    let r = other.sh(&format!("ls {}", root.display()));
    assert!(
        !r.status.success(),
        "the other user lists the domain: {}",
        text(&r)
    );

    // It cannot read or write any of the service's shared memory, though it sees the names.
    let r = other.sh(&format!(
        "for f in /dev/shm/{p}*; do cat \"$f\" >/dev/null 2>&1 && echo read \"$f\"; \
         (echo x >> \"$f\") 2>/dev/null && echo wrote \"$f\"; done; true",
        p = domain.prefix()
    ));
    assert!(
        !text(&r).contains("read ") && !text(&r).contains("wrote "),
        "{}",
        text(&r)
    );

    // Its own gmmdet processes land in its own domain: nothing it publishes reaches ours, by
    // default or with iceoryx2's shared defaults (where, if root made /tmp/iceoryx2 first, it
    // cannot even start a node).
    let publish = |env: &str| {
        other.sh(&format!(
            "{env} {bin} synthetic-detector --service {service} --classes 6 --frames 30 --rate 1000"
        ))
    };
    let r = publish("");
    assert!(r.status.success(), "its own private domain: {}", text(&r));
    publish("GMMDET_IPC_DOMAIN=iceoryx2");

    // It tries to deny the service: squats iceoryx2's default root, and overwrites every file
    // of the domain's prefix it can write (only ours: other programs' files on this machine are
    // not this test's to break; iceoryx2's own 0666 global_mgmt would be one of them).
    let r = other.sh(&format!(
        "mkdir -p /tmp/iceoryx2 2>/dev/null; for f in /dev/shm/{p}*; do \
         [ -w \"$f\" ] && head -c 64 /dev/urandom > \"$f\" && echo overwrote \"$f\"; done; true",
        p = domain.prefix()
    ));
    assert!(!text(&r).contains("overwrote"), "{}", text(&r));

    // Our side still works: a new detector node starts, and only its frames were scored.
    let det = DetectorPublisher::new(&service, 1, Head::Softmax, 7, Qos::default()).unwrap();
    let mut sub = VerdictSubscriber::new(&service, Qos::default()).unwrap();
    assert!(wait_until(10.0, || det.scorers() > 0));
    for frame_id in 0..10 {
        assert!(round_trip(&det, &mut sub, frame_id), "frame {frame_id}");
    }
    let totals = serve.stop();
    assert!(totals.contains("batches 10 "), "{totals}");
}

//! Another local user against a running scorer: it can neither read the service, nor write to
//! it, nor deny it to its owner. Runs as root (to create that user with useradd and act as it
//! with runuser); elsewhere it says why it did nothing.

use crate::common;

use std::os::unix::fs::MetadataExt;
use std::process::{Command, Output};

use common::{round_trip, sklearn_fixtures, unique_service, wait_until, ServeProcess};
use gmmdet_core::model::Head;
use gmmdet_ipc::{DetectorPublisher, Domain, Qos, VerdictSubscriber};

/// A user made for this test and removed (with what it left behind) afterwards.
struct OtherUser {
    name: String,
    uid: u32,
}

impl OtherUser {
    fn create() -> Self {
        Self::add("", &["-M"])
    }

    /// With a home directory (`/home/NAME`, removed with the user).
    fn create_with_home(tag: &str) -> Self {
        Self::add(tag, &["-m"])
    }

    fn add(tag: &str, home: &[&str]) -> Self {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let n = N.fetch_add(1, Ordering::SeqCst);
        let name = format!("gmmdet-t{}{tag}{n}", std::process::id());
        let ok = Command::new("useradd")
            .args(home)
            .args(["-N", "-s", "/bin/sh", &name])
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
        // Whatever it still runs (a test that failed midway), or userdel would refuse.
        let _ = Command::new("pkill")
            .args(["-KILL", "-u", &self.name])
            .status();
        let _ = Command::new("userdel").args(["-r", &self.name]).output();
        let _ = std::fs::remove_dir_all(format!("/tmp/gmmdet-{}", self.uid));
        let fallback = format!("gmmdet-{}-", self.uid);
        for e in std::fs::read_dir("/tmp").into_iter().flatten().flatten() {
            if e.file_name().to_string_lossy().starts_with(&fallback) {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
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
    // The write opens without O_CREAT (dd's nocreat): a file that other tests' processes remove
    // meanwhile would otherwise be created anew, as the other user's, and "written".
    let r = other.sh(&format!(
        "for f in /dev/shm/{p}*; do cat \"$f\" >/dev/null 2>&1 && echo read \"$f\"; \
         printf x | dd of=\"$f\" conv=notrunc,nocreat oflag=append status=none 2>/dev/null \
         && echo wrote \"$f\"; done; true",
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

/// A private `XDG_RUNTIME_DIR` for one gmmdet process: a fresh domain, removed with its shared
/// memory afterwards.
struct FreshDomain {
    dir: tempfile::TempDir,
}

impl FreshDomain {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        std::fs::set_permissions(
            dir.path(),
            std::os::unix::fs::PermissionsExt::from_mode(0o700),
        )
        .unwrap();
        Self { dir }
    }

    /// `gmmdet ARGS` in this domain.
    fn gmmdet(&self, args: &[&str]) -> Output {
        Command::new(env!("CARGO_BIN_EXE_gmmdet"))
            .args(args)
            .env("XDG_RUNTIME_DIR", self.dir.path())
            .env_remove("GMMDET_IPC_DOMAIN")
            .output()
            .unwrap()
    }

    /// The node counter iceoryx2 made, once a process has made the domain: the one
    /// `*.global_mgmt` file of its prefix in /dev/shm, which must be the one gmmdet names.
    fn node_counter(&self) -> std::path::PathBuf {
        let token = std::fs::read_to_string(self.dir.path().join("gmmdet/domain")).unwrap();
        let prefix = format!("iox2_{}_", token.trim());
        let found: Vec<_> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                let n = p.file_name().unwrap().to_string_lossy();
                n.starts_with(&prefix) && n.ends_with(".global_mgmt")
            })
            .collect();
        assert_eq!(found.len(), 1, "one node counter: {found:?}");
        let named = gmmdet_ipc::domain::node_counter_path(&prefix);
        assert_eq!(found[0], named, "gmmdet names the file iceoryx2 uses");
        named
    }
}

impl Drop for FreshDomain {
    fn drop(&mut self) {
        let Ok(token) = std::fs::read_to_string(self.dir.path().join("gmmdet/domain")) else {
            return;
        };
        let prefix = format!("iox2_{}_", token.trim());
        for e in std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
        {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Another user watches /dev/shm with inotify and opens every node counter for writing the
/// moment it appears or changes mode: it never gets one of a gmmdet domain, which creates the
/// counter 0600 from birth (iceoryx2 alone makes it 0666 first; a chmod after that is a race).
#[test]
fn another_user_watching_dev_shm_never_opens_a_node_counter() {
    if !rustix::process::geteuid().is_root() {
        eprintln!("skipped: needs root to create a second user (useradd) and act as it");
        return;
    }
    const WATCHER: &str = r#"
#include <fcntl.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/inotify.h>
#include <time.h>
#include <unistd.h>
int main(int argc, char **argv) {
  int in = inotify_init1(0);
  if (in < 0 || inotify_add_watch(in, "/dev/shm", IN_CREATE | IN_ATTRIB | IN_MOVED_TO) < 0) {
    perror("inotify");
    return 2;
  }
  time_t end = time(0) + atoi(argv[1]);
  char buf[1 << 16];
  int opened = 0, seen = 0;
  printf("watching\n");
  fflush(stdout);
  while (time(0) < end) {
    struct pollfd p = {in, POLLIN, 0};
    if (poll(&p, 1, 100) <= 0) continue;
    ssize_t n = read(in, buf, sizeof buf);
    for (char *q = buf; n > 0 && q < buf + n;) {
      struct inotify_event *e = (struct inotify_event *)q;
      if (e->len && strstr(e->name, "global_mgmt")) {
        char path[600];
        snprintf(path, sizeof path, "/dev/shm/%s", e->name);
        seen++;
        if (open(path, O_RDWR) >= 0) { /* kept open, as an attacker would */
          printf("opened %s\n", path);
          opened++;
        }
      }
      q += sizeof *e + e->len;
    }
  }
  printf("seen %d opened %d\n", seen, opened);
  return 0;
}
"#;
    let work = tempfile::tempdir().unwrap();
    std::fs::set_permissions(
        work.path(),
        std::os::unix::fs::PermissionsExt::from_mode(0o755),
    )
    .unwrap();
    let src = work.path().join("watch.c");
    std::fs::write(&src, WATCHER).unwrap();
    let exe = work.path().join("watch");
    let cc = Command::new("cc")
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap();
    assert!(cc.status.success(), "cc: {}", text(&cc));
    let other = OtherUser::create();
    let mut watcher = Command::new("runuser")
        .args(["-u", &other.name, "--"])
        .arg(&exe)
        .arg("8")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(watcher.stdout.take().unwrap());
    let mut first = String::new();
    std::io::BufRead::read_line(&mut out, &mut first).unwrap();
    assert_eq!(first.trim(), "watching");
    // Twenty brand-new domains (each a new token, so a new counter file), each made by a
    // gmmdet process whose first node creates the counter.
    let domains: Vec<FreshDomain> = (0..20).map(|_| FreshDomain::new()).collect();
    for d in &domains {
        let o = d.gmmdet(&["status", "--service", "watched", "--timeout", "0.01"]);
        assert_eq!(o.status.code(), Some(3), "{}", text(&o));
        let mode = std::fs::metadata(d.node_counter()).unwrap().mode() & 0o777;
        assert_eq!(mode, 0o600, "{}", d.node_counter().display());
    }
    let status = watcher.wait().unwrap();
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut out, &mut rest).unwrap();
    assert!(status.success(), "{rest}");
    assert!(rest.contains(" opened 0\n"), "{rest}");
    // It did see them come: the watch was real.
    let seen: usize = rest
        .split_whitespace()
        .skip_while(|w| *w != "seen")
        .nth(1)
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(seen >= 20, "{rest}");
}

/// A node counter overwritten with garbage makes every new node of the domain fail: gmmdet says
/// which file, and what to do, instead of iceoryx2's `UnableToGenerateUniqueNodeId`.
#[test]
fn a_damaged_node_counter_is_an_error_naming_it() {
    let d = FreshDomain::new();
    let o = d.gmmdet(&["status", "--service", "damaged", "--timeout", "0.01"]);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    let counter = d.node_counter();
    let mut garbage = [0u8; 16];
    garbage
        .iter_mut()
        .enumerate()
        .for_each(|(i, b)| *b = 0xa5 ^ i as u8);
    std::fs::write(&counter, garbage).unwrap();
    let o = d.gmmdet(&["status", "--service", "damaged", "--timeout", "0.01"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = text(&o);
    assert!(
        err.contains(&counter.display().to_string()) && err.contains("damaged"),
        "{err}"
    );
    assert!(err.contains("remove the file"), "says what to do: {err}");
    assert_eq!(
        err.matches("iceoryx2 domain:").count(),
        1,
        "said once: {err}"
    );
}

/// Another user's `mkdir -m 777 /tmp/gmmdet-<uid>` (which its victim cannot remove from the
/// sticky /tmp) does not stop the victim: without XDG_RUNTIME_DIR its gmmdet processes move to a
/// fallback no one could have guessed, all of them the same one, and say so.
#[test]
fn a_squatted_tmp_directory_gets_its_owner_a_working_fallback() {
    if !rustix::process::geteuid().is_root() {
        eprintln!("skipped: needs root to create two users (useradd) and act as them");
        return;
    }
    let victim = OtherUser::create_with_home("v");
    let attacker = OtherUser::create_with_home("a");
    let squatted = format!("/tmp/gmmdet-{}", victim.uid);
    let r = attacker.sh(&format!("mkdir -m 777 {squatted}"));
    assert!(r.status.success(), "{}", text(&r));
    // A copy the victim may read (the fixture is its maker's alone).
    let shared = tempfile::tempdir().unwrap();
    std::fs::set_permissions(
        shared.path(),
        std::os::unix::fs::PermissionsExt::from_mode(0o755),
    )
    .unwrap();
    let model = shared.path().join("m.safetensors");
    std::fs::copy(sklearn_fixtures().join("sk_k5.safetensors"), &model).unwrap();
    std::fs::set_permissions(&model, std::os::unix::fs::PermissionsExt::from_mode(0o644)).unwrap();
    let bin = env!("CARGO_BIN_EXE_gmmdet");
    let service = unique_service("squatted");
    let home = format!("/home/{}", victim.name);
    let as_victim = |args: &str| {
        let mut c = Command::new("runuser");
        c.args(["-u", &victim.name, "--", "env", "-i", "PATH=/usr/bin:/bin"])
            .arg(format!("HOME={home}"))
            .args(["sh", "-c", &format!("{bin} {args}")])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped());
        c
    };
    let mut serve = gmmdet_testkit::Child::spawn(
        &mut as_victim(&format!(
            "serve --model {} --service {service}",
            model.display()
        )),
        gmmdet_testkit::Stderr::Keep,
        "the victim's gmmdet serve",
    )
    .unwrap();
    serve
        .wait_ready(std::time::Duration::from_secs(30))
        .unwrap();
    let det = as_victim(&format!(
        "synthetic-detector --service {service} --classes 6 --frames 30 --rate 1000"
    ))
    .output()
    .unwrap();
    assert!(det.status.success(), "{}", text(&det));
    let said = text(&det);
    assert!(
        said.contains(&format!("gmmdet domain is {squatted}-"))
            && said.contains(".cache/gmmdet/tmp-domain"),
        "the detector is told: {said}"
    );
    let mut status = String::new();
    assert!(wait_until(10.0, || {
        let o = as_victim(&format!("status --service {service} --json"))
            .output()
            .unwrap();
        status = String::from_utf8_lossy(&o.stdout).into_owned();
        status.contains("\"batches\":30")
    }));
    // The squatter gives its directory up: the victim's later processes still find the
    // scorer, in the recorded fallback (a fresh /tmp/gmmdet-<uid> would split the domain).
    let r = attacker.sh(&format!("rmdir {squatted}"));
    assert!(r.status.success(), "{}", text(&r));
    let o = as_victim(&format!("status --service {service} --json"))
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "the scorer is still found: {}",
        text(&o)
    );
    assert!(!std::path::Path::new(&squatted).exists());
    let pid: serde_json::Value = serde_json::from_str(&status).unwrap();
    let pid = pid["pid"].as_i64().unwrap() as i32;
    rustix::process::kill_process(
        rustix::process::Pid::from_raw(pid).unwrap(),
        rustix::process::Signal::TERM,
    )
    .unwrap();
    let said = serve.finish(std::time::Duration::from_secs(10)).unwrap();
    assert!(
        said.contains(&format!(
            "{squatted}: not usable: owned by uid {}",
            attacker.uid
        )),
        "the scorer, first, is told why: {said}"
    );
    // The fallback: the name in the victim's pointer file, a private directory of the victim's.
    let pointer = std::fs::read_to_string(format!("{home}/.cache/gmmdet/tmp-domain")).unwrap();
    let fallback = std::path::Path::new(pointer.trim());
    assert!(
        fallback
            .to_string_lossy()
            .starts_with(&format!("{squatted}-")),
        "{pointer}"
    );
    let meta = std::fs::metadata(fallback).unwrap();
    assert_eq!((meta.uid(), meta.mode() & 0o777), (victim.uid, 0o700));
    // The fallback itself goes (a tmp cleaner) and the squatter takes its name, which anyone
    // can read in /tmp, and /tmp/gmmdet-<uid> again: ten processes starting at once agree on
    // one new fallback.
    std::fs::remove_dir_all(fallback).unwrap();
    let r = attacker.sh(&format!("mkdir -m 777 {} {squatted}", fallback.display()));
    assert!(r.status.success(), "{}", text(&r));
    let racing: Vec<_> = (0..10)
        .map(|_| {
            as_victim(&format!("status --service {service} --timeout 0.2"))
                .spawn()
                .unwrap()
        })
        .collect();
    let mut domains = std::collections::BTreeSet::new();
    for c in racing {
        let o = c.wait_with_output().unwrap();
        let said = text(&o);
        let at = said.find("gmmdet domain is ").expect(&said) + "gmmdet domain is ".len();
        domains.insert(said[at..].split_whitespace().next().unwrap().to_string());
    }
    assert_eq!(domains.len(), 1, "{domains:?}");
    let pointer = std::fs::read_to_string(format!("{home}/.cache/gmmdet/tmp-domain")).unwrap();
    assert_eq!(domains.first().map(String::as_str), Some(pointer.trim()));
    let fallbacks = std::fs::read_dir("/tmp")
        .unwrap()
        .flatten()
        .filter(|e| {
            let n = e.file_name().to_string_lossy().to_string();
            n.starts_with(&format!("gmmdet-{}-", victim.uid))
                && e.metadata().is_ok_and(|m| m.uid() == victim.uid)
        })
        .count();
    assert_eq!(fallbacks, 1, "no fallback left over");
    let _ = std::fs::remove_dir_all(pointer.trim());
    let _ = std::fs::remove_dir(fallback);
}

/// The node counter vanished (a logout's RemoveIPC) while the token file lived on, and another
/// user made one of that name (the prefix is public in /dev/shm): the user's processes move to a
/// new token instead of being denied.
#[test]
fn a_node_counter_another_user_made_moves_the_domain_to_a_new_token() {
    if !rustix::process::geteuid().is_root() {
        eprintln!("skipped: needs root to give a file to another uid");
        return;
    }
    let d = FreshDomain::new();
    let o = d.gmmdet(&["status", "--service", "taken", "--timeout", "0.01"]);
    assert_eq!(o.status.code(), Some(3), "{}", text(&o));
    let token_file = d.dir.path().join("gmmdet/domain");
    let old = std::fs::read_to_string(&token_file).unwrap();
    let counter = d.node_counter();
    std::fs::remove_file(&counter).unwrap();
    std::fs::write(&counter, [0x5au8; 16]).unwrap();
    rustix::fs::chown(&counter, Some(rustix::process::Uid::from_raw(54321)), None).unwrap();
    let o = d.gmmdet(&["status", "--service", "taken", "--timeout", "0.01"]);
    assert_eq!(o.status.code(), Some(3), "it works on: {}", text(&o));
    assert!(
        text(&o).contains("owned by uid 54321") && text(&o).contains("new token"),
        "{}",
        text(&o)
    );
    let new = std::fs::read_to_string(&token_file).unwrap();
    assert_ne!(old.trim(), new.trim());
    let _ = std::fs::remove_file(&counter);
}

//! Hosts made of network namespaces on this machine, each with its own iceoryx2 domain, and the
//! gmmdet processes the tests and the bench run on them.
//!
//! One namespace is the switch (a Linux bridge); each host is a namespace with `eth0`, a veth
//! whose other end is on the bridge, at 10.77.0.(i+1)/24. Each host's processes get their own
//! `XDG_RUNTIME_DIR`, so gmmdet gives each host its own iceoryx2 root and shared-memory prefix,
//! as separate machines have. Namespaces are named `gmt-<pid>-<n>-...`: dropped with their
//! [`Net`], and those of a test process that died without dropping them are removed by the next
//! [`Net::new`].

#![allow(dead_code)] // each test binary uses part of it

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use gmmdet_testkit::Stderr;

const PREFIX: &str = "gmt-";

/// The `gmmdet-tunnel` binary under test.
pub fn tunnel_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_gmmdet-tunnel"))
}

/// The `gmmdet` binary of the same build (`cargo test --workspace` builds it beside ours).
pub fn gmmdet_bin() -> PathBuf {
    let p = tunnel_bin().with_file_name("gmmdet");
    assert!(
        p.is_file(),
        "{} is missing: build the workspace (`cargo test --workspace` does)",
        p.display()
    );
    p
}

/// A switch and hosts on it.
pub struct Net {
    pub hosts: Vec<Host>,
    switch: String,
    /// One set of hosts at a time per test process: each runs half a dozen processes, and on
    /// two cores several sets at once would measure the machine's contention, not the tunnel.
    _turn: std::sync::MutexGuard<'static, ()>,
}

static TURN: Mutex<()> = Mutex::new(());

/// One host: a network namespace and a runtime directory.
pub struct Host {
    pub ns: String,
    pub ip: String,
    run_dir: tempfile::TempDir,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("running ip {args:?}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl Net {
    /// `n` hosts on one switch, or why namespaces cannot be made here. With
    /// `GMMDET_NETNS=require` (scripts/test sets it when running as root) that is a failure.
    pub fn new(n: usize) -> Option<Net> {
        sweep_dead();
        match Self::build(n) {
            Ok(net) => Some(net),
            Err(e) if std::env::var("GMMDET_NETNS").as_deref() != Ok("require") => {
                eprintln!("SKIPPED: cannot create network namespaces here: {e}");
                None
            }
            Err(e) => panic!("cannot create network namespaces (GMMDET_NETNS=require): {e}"),
        }
    }

    fn build(n: usize) -> Result<Net, String> {
        static NEXT: AtomicU32 = AtomicU32::new(0);
        let tag = format!(
            "{PREFIX}{}-{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::SeqCst)
        );
        // A test that failed holding the turn poisons it; the next one may still go.
        let turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
        let switch = format!("{tag}-sw");
        ip(&["netns", "add", &switch])?;
        let mut net = Net {
            hosts: Vec::new(),
            switch,
            _turn: turn,
        };
        ip(&["-n", &net.switch, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &net.switch, "link", "set", "br0", "up"])?;
        for i in 0..n {
            let ns = format!("{tag}-{}", (b'a' + i as u8) as char);
            ip(&["netns", "add", &ns])?;
            let host = Host {
                ip: format!("10.77.0.{}", i + 1),
                ns,
                run_dir: tempfile::tempdir().map_err(|e| e.to_string())?,
            };
            let port = format!("p{i}");
            #[rustfmt::skip]
            ip(&["link", "add", "eth0", "netns", &host.ns, "type", "veth",
                 "peer", "name", &port, "netns", &net.switch])?;
            ip(&[
                "-n",
                &net.switch,
                "link",
                "set",
                &port,
                "master",
                "br0",
                "up",
            ])?;
            let addr = format!("{}/24", host.ip);
            ip(&["-n", &host.ns, "addr", "add", &addr, "dev", "eth0"])?;
            ip(&["-n", &host.ns, "link", "set", "eth0", "up"])?;
            ip(&["-n", &host.ns, "link", "set", "lo", "up"])?;
            net.hosts.push(host);
        }
        Ok(net)
    }

    pub fn host(&self, i: usize) -> &Host {
        &self.hosts[i]
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for h in &self.hosts {
            let _ = ip(&["netns", "del", &h.ns]);
        }
        let _ = ip(&["netns", "del", &self.switch]);
    }
}

/// The namespaces of this harness whose test process is gone.
fn sweep_dead() {
    let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else {
        return;
    };
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let Some(pid) = name
            .strip_prefix(PREFIX)
            .and_then(|rest| rest.split('-').next())
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = ip(&["netns", "del", name]);
        }
    }
}

/// Whether a namespace of this name exists.
pub fn netns_exists(name: &str) -> bool {
    Path::new("/run/netns").join(name).exists()
}

impl Host {
    /// Starts `program args` in this host's namespace and domain, its stderr kept.
    pub fn spawn(&self, program: &Path, args: &[&str]) -> Proc {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &self.ns])
            .arg(program)
            .args(args)
            .env("XDG_RUNTIME_DIR", self.run_dir.path())
            .env_remove("GMMDET_IPC_DOMAIN")
            .env("RUST_LOG", "info")
            .stdin(Stdio::null());
        let what = format!("{} {} on {}", program.display(), args.join(" "), self.ns);
        Proc::spawn(&mut cmd, Stderr::Keep, what).unwrap()
    }

    /// `gmmdet args` on this host.
    pub fn gmmdet(&self, args: &[&str]) -> Proc {
        self.spawn(&gmmdet_bin(), args)
    }

    /// `gmmdet-tunnel args` on this host, once it is ready.
    pub fn tunnel(&self, args: &[&str]) -> Proc {
        let mut p = self.spawn(&tunnel_bin(), args);
        p.wait_ready_on_stderr(READY).unwrap();
        p
    }

    /// `gmmdet serve` of `model` as `service` on this host, once it is ready.
    pub fn serve(&self, model: &Path, service: &str, extra: &[&str]) -> Proc {
        let mut args = vec![
            "serve",
            "--model",
            model.to_str().unwrap(),
            "--service",
            service,
        ];
        args.extend_from_slice(extra);
        let mut p = self.gmmdet(&args);
        p.wait_ready(READY).unwrap();
        p
    }

    /// `gmmdet tail` of `service` on this host, once subscribed.
    pub fn tail(&self, service: &str, extra: &[&str]) -> Proc {
        let mut args = vec!["tail", "--service", service];
        args.extend_from_slice(extra);
        let mut p = self.gmmdet(&args);
        p.wait_ready_on_stderr(READY).unwrap();
        p
    }

    /// The shared-memory prefix of this host's gmmdet domain (`iox2_<token>_`).
    pub fn shm_prefix(&self) -> String {
        let token = std::fs::read_to_string(self.run_dir.path().join("gmmdet/domain"))
            .expect("the host's domain token (a gmmdet process has run here)");
        format!("iox2_{}_", token.trim())
    }

    /// Runs `cmd` in this host's namespace and returns its stdout.
    pub fn run(&self, cmd: &[&str]) -> String {
        let out = Command::new("ip")
            .args(["netns", "exec", &self.ns])
            .args(cmd)
            .output()
            .unwrap();
        assert!(out.status.success(), "{cmd:?}: {out:?}");
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// Takes `eth0` down (the cable pulled) or up.
    pub fn link(&self, up: bool) {
        ip(&[
            "-n",
            &self.ns,
            "link",
            "set",
            "eth0",
            if up { "up" } else { "down" },
        ])
        .unwrap();
    }
}

/// A process on a host: the test kit's child (killed when dropped).
pub type Proc = gmmdet_testkit::Child;

/// How long a process may take to print `ready:` (half a dozen processes on two cores).
const READY: Duration = Duration::from_secs(30);

/// The shared-memory files `p` has mapped (`/dev/shm/...` in its maps).
pub fn shm_mapped(p: &Proc) -> Vec<String> {
    let maps = std::fs::read_to_string(format!("/proc/{}/maps", p.child.id())).unwrap();
    let mut files: Vec<String> = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .filter(|p| p.starts_with("/dev/shm/"))
        .map(str::to_string)
        .collect();
    files.sort();
    files.dedup();
    files
}

/// Known classes of the tests' synthetic detector (`gmmdet synthetic-detector --classes`).
pub const CLASSES: usize = 6;

/// A model of [`CLASSES`] classes (D = 7) thresholded at the median score of the detector's
/// detections, so about half are rejected.
pub fn model(dir: &Path) -> PathBuf {
    use gmmdet_core::random_model;
    use gmmdet_toolkit::synthetic::World;
    let mut world = World::new(CLASSES, 1000);
    let mut m = random_model(CLASSES, 3, 5);
    let mut scores: Vec<f64> = (0..40)
        .flat_map(|_| world.frame(10))
        .map(|d| {
            let x: Vec<f64> = d.logits.iter().map(|&v| v as f64).collect();
            m.max_log_likelihood(&x).0
        })
        .collect();
    scores.sort_by(f64::total_cmp);
    m.set_threshold(Some(scores[scores.len() / 2])).unwrap();
    let p = dir.join("m.safetensors");
    m.save(&p).unwrap();
    p
}

/// `gmmdet synthetic-detector` on `host`: `frames` frames of `detections` at `rate` Hz.
pub fn detector(host: &Host, service: &str, frames: u64, detections: usize, rate: f64) -> Proc {
    host.gmmdet(&[
        "synthetic-detector",
        "--service",
        service,
        "--classes",
        &CLASSES.to_string(),
        "--detections",
        &detections.to_string(),
        "--frames",
        &frames.to_string(),
        "--rate",
        &rate.to_string(),
        "--seed",
        &SEED.to_string(),
    ])
}

/// The synthetic detector's seed: [`expected`] regenerates its frames.
pub const SEED: u64 = 5;

/// `gmmdet score`'s output for each of the detector's first `frames` frames: per frame the
/// JSON arrays `valid`, `accept`, `max_log_likelihood`, `best_class` of its rows.
pub fn expected(dir: &Path, model: &Path, frames: u64, detections: usize) -> Vec<Expected> {
    use gmmdet_toolkit::synthetic::{FrameArrays, World};
    let mut world = World::new(CLASSES, SEED);
    let d = world.dim();
    let rows: Vec<Vec<f64>> = (0..frames)
        .flat_map(|_| {
            let f = FrameArrays::new(&world.frame(detections));
            f.logits
                .chunks(d)
                .map(|r| r.iter().map(|&v| v as f64).collect::<Vec<f64>>())
                .collect::<Vec<_>>()
        })
        .collect();
    let input = dir.join("score-in.json");
    let out = dir.join("score-out.json");
    std::fs::write(&input, serde_json::json!({ "logits": rows }).to_string()).unwrap();
    let run = Command::new(gmmdet_bin())
        .args(["score", "--model", model.to_str().unwrap()])
        .args([
            "--input",
            input.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(run.status.success(), "gmmdet score: {run:?}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let column = |k: &str| v[k].as_array().unwrap().clone();
    let (valid, accept, ll, best) = (
        column("valid"),
        column("accept"),
        column("max_log_likelihood"),
        column("best_class"),
    );
    (0..frames as usize)
        .map(|f| {
            let r = f * detections..(f + 1) * detections;
            Expected {
                accept: accept[r.clone()]
                    .iter()
                    .map(|a| a.as_bool().unwrap())
                    .collect(),
                valid: valid[r.clone()]
                    .iter()
                    .map(|a| a.as_bool().unwrap())
                    .collect(),
                ll: ll[r.clone()]
                    .iter()
                    .map(|x| x.as_f64().map(|x| x as f32))
                    .collect(),
                best_class: best[r].iter().map(|x| x.as_u64().unwrap() as u32).collect(),
            }
        })
        .collect()
}

/// One frame's rows as `gmmdet score` gives them.
#[derive(Debug)]
pub struct Expected {
    pub valid: Vec<bool>,
    pub accept: Vec<bool>,
    pub ll: Vec<Option<f32>>,
    pub best_class: Vec<u32>,
}

/// One line of `gmmdet tail`.
pub fn batch(line: &str) -> serde_json::Value {
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"))
}

/// Asserts that a `gmmdet tail` batch holds `gmmdet score`'s values for its frame: the same
/// accept, validity and best class, and the log-likelihood to 1e-6 relative (`gmmdet score`
/// scores all frames as one batch, whose kernel path may round the last bit otherwise than the
/// scorer's per-frame batches; tests/service/control.rs compares the same way). Bit equality is checked
/// against a local subscriber where the test has one.
pub fn assert_scored(b: &serde_json::Value, want: &Expected) {
    let frame = b["frame_id"].as_u64().unwrap();
    let v = b["verdicts"].as_array().unwrap();
    assert_eq!(v.len(), want.valid.len(), "frame {frame}");
    for (i, r) in v.iter().enumerate() {
        const ACCEPT: u64 = gmmdet_core::verdict::ACCEPT as u64;
        let flags = r["flags"].as_u64().unwrap();
        assert_eq!(
            flags & ACCEPT != 0,
            want.accept[i],
            "frame {frame} row {i}: accept"
        );
        let ll = r["max_log_likelihood"].as_f64().map(|x| x as f32);
        assert_eq!(ll.is_some(), want.valid[i], "frame {frame} row {i}: valid");
        if let (Some(got), Some(want_ll)) = (ll, want.ll[i]) {
            assert!(
                (got - want_ll).abs() <= 1e-6 * want_ll.abs().max(1.0),
                "frame {frame} row {i}: {got} against {want_ll}"
            );
            assert_eq!(r["best_class"].as_u64().unwrap() as u32, want.best_class[i]);
        }
    }
}

/// Checks the sequence numbers of `gmmdet tail` batches: increasing, and the subscriber's own
/// loss count (its last line's) equal to the gaps between them. Returns that count.
pub fn counted_losses(batches: &[serde_json::Value]) -> u64 {
    let seq: Vec<u64> = batches
        .iter()
        .map(|b| b["sequence"].as_u64().unwrap())
        .collect();
    assert!(
        seq.windows(2).all(|w| w[0] < w[1]),
        "out of order or repeated: {seq:?}"
    );
    let gaps: u64 = seq.windows(2).map(|w| w[1] - w[0] - 1).sum();
    let lost = batches
        .last()
        .map_or(0, |b| b["lost_batches"].as_u64().unwrap());
    assert_eq!(
        lost, gaps,
        "the subscriber's count against the gaps in {seq:?}"
    );
    lost
}

/// Detector id of the probe that shows the path open end to end ([`through`]).
pub const PROBE: u64 = 99;

/// Publishes probe frames on `host` until every tail has received one: from then on the path
/// from the scorer to each tail is open (Zenoh learns of a remote subscriber a little after it
/// is declared, and a batch sent before that reaches no one, as one sent before a local
/// subscriber exists does).
pub fn through(host: &Host, service: &str, tails: &mut [&mut Proc]) {
    let mut probe = host.gmmdet(&[
        "synthetic-detector",
        "--service",
        service,
        "--classes",
        "6",
        "--detections",
        "1",
        "--rate",
        "20",
        "--detector-id",
        &PROBE.to_string(),
    ]);
    for t in tails.iter_mut() {
        t.stdout
            .recv_timeout(std::time::Duration::from_secs(30))
            .unwrap_or_else(|_| panic!("no probe batch came through; {}", t.stderr()));
    }
    probe.stop(Duration::from_secs(10)).unwrap();
    // The probe's last batches are on their way; they are told apart by detector id.
    std::thread::sleep(std::time::Duration::from_millis(300));
}

/// Every batch of detector 1 a `gmmdet tail` printed until it stopped on its own, as JSON.
pub fn batches(tail: &mut Proc, secs: f64) -> Vec<serde_json::Value> {
    tail.lines_until_exit(Duration::from_secs_f64(secs))
        .unwrap()
        .iter()
        .map(|l| batch(l))
        .filter(|b| b["detector_id"] != PROBE)
        .collect()
}

/// Frame ids of detector 1 below `frames` that no batch holds.
pub fn missing(batches: &[serde_json::Value], frames: u64) -> Vec<u64> {
    let got: std::collections::BTreeSet<u64> = batches
        .iter()
        .map(|b| b["frame_id"].as_u64().unwrap())
        .collect();
    (0..frames).filter(|f| !got.contains(f)).collect()
}

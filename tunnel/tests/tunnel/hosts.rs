//! `gmmdet-tunnel` between hosts made of network namespaces: a real `gmmdet serve`, detectors
//! and `gmmdet tail` subscribers on separate hosts, each host with its own iceoryx2 domain.

use crate::common;
use std::time::Duration;

use common::{
    assert_scored, batch, batches, counted_losses, detector, expected, missing, model, shm_mapped,
    through, Net, Proc, PROBE,
};
use rustix::process::Signal;

/// A service name unique to the test (each host has its own domain, so this only helps logs).
fn service(tag: &str) -> String {
    format!("tun-{}-{tag}", std::process::id())
}

fn listen_on(ip: &str) -> String {
    format!("tcp/{ip}:7447")
}

/// `n` hosts, a model in a directory of the test's, and the service's name.
struct Scene {
    net: Net,
    dir: tempfile::TempDir,
    model: std::path::PathBuf,
    s: String,
}

fn scene(n: usize, tag: &str) -> Option<Scene> {
    let net = Net::new(n)?;
    let dir = tempfile::tempdir().unwrap();
    let model = model(dir.path());
    Some(Scene {
        net,
        dir,
        model,
        s: service(tag),
    })
}

/// Every frame of `want` in `got`, in order, none lost, each with `gmmdet score`'s values.
fn every_frame_in_order(got: &[serde_json::Value], want: &[common::Expected]) {
    let frames = want.len() as u64;
    assert_eq!(
        got.len() as u64,
        frames,
        "missing {:?}",
        missing(got, frames)
    );
    assert_eq!(counted_losses(got), 0);
    for (i, bt) in got.iter().enumerate() {
        assert_eq!(bt["frame_id"].as_u64(), Some(i as u64));
        assert_scored(bt, &want[i]);
    }
}

#[test]
fn a_subscriber_on_another_host_gets_every_verdict_in_order_equal_to_gmmdet_score() {
    let Some(Scene { net, dir, model, s }) = scene(2, "one") else {
        return;
    };
    let (a, b) = (net.host(0), net.host(1));
    const FRAMES: u64 = 200;
    const DETECTIONS: usize = 20;

    let _serve = a.serve(&model, &s, &[]);
    let _ta = a.tunnel(&["--service", &s, "--listen", &common_listen(a)]);
    let tb = b.tunnel(&["--service", &s, "--connect", &common_listen(a)]);
    tb.wait_stderr("peer connected", Duration::from_secs(30))
        .unwrap();
    let mut remote = b.tail(&s, &["--idle", "3"]);
    let mut local = a.tail(&s, &["--idle", "3"]);
    through(a, &s, &mut [&mut remote, &mut local]);
    separate_shared_memory(&net, &[&tb, &remote]);
    nothing_listens(b);
    // A listens where --listen says, on that one address.
    let listening = a.run(&["ss", "-H", "-l", "-t", "-u", "-n"]);
    let sockets: Vec<&str> = listening
        .lines()
        .map(|l| l.split_whitespace().nth(4).unwrap())
        .collect();
    assert_eq!(sockets, [format!("{}:7447", a.ip)], "{listening}");
    let mut det = detector(a, &s, FRAMES, DETECTIONS, 100.0);

    let remote_batches = batches(&mut remote, 60.0);
    let local_batches = batches(&mut local, 60.0);
    assert!(det.wait_exit(Duration::from_secs(30)).unwrap().success());
    assert_eq!(
        remote_batches.len() as u64,
        FRAMES,
        "missing frames {:?}; {}",
        missing(&remote_batches, FRAMES),
        remote.stderr()
    );
    assert_eq!(counted_losses(&remote_batches), 0);
    let want = expected(dir.path(), &model, FRAMES, DETECTIONS);
    assert_eq!(local_batches.len() as u64, FRAMES);
    let first = remote_batches[0]["sequence"].as_u64().unwrap();
    for (i, (r, l)) in remote_batches.iter().zip(&local_batches).enumerate() {
        assert_eq!(r["frame_id"].as_u64(), Some(i as u64));
        assert_eq!(r["sequence"].as_u64(), Some(first + i as u64));
        assert_scored(r, &want[i]);
        // The same batch the local subscriber got, to the header: only when it arrived differs.
        for key in [
            "sequence",
            "scorer_id",
            "model_id",
            "capture_ns",
            "publish_ns",
            "verdicts",
        ] {
            assert_eq!(r[key], l[key], "frame {i}: {key}");
        }
        assert!(r["received_ns"].as_u64() >= r["publish_ns"].as_u64());
    }
}

fn common_listen(h: &common::Host) -> String {
    listen_on(&h.ip)
}

/// Host B's processes map shared memory of B's domain only, and the two domains' files differ.
fn separate_shared_memory(net: &Net, on_b: &[&Proc]) {
    let (pa, pb) = (net.host(0).shm_prefix(), net.host(1).shm_prefix());
    assert_ne!(pa, pb);
    for p in on_b {
        let mapped = shm_mapped(p);
        assert!(
            !mapped.is_empty(),
            "B's process maps no shared memory at all"
        );
        for f in &mapped {
            assert!(
                f.starts_with(&format!("/dev/shm/{pb}")),
                "{f}: not of B's domain ({pb})"
            );
        }
    }
}

/// No socket listens in the host's namespace (its tunnel only connects).
fn nothing_listens(h: &common::Host) {
    let listening = h.run(&["ss", "-H", "-l", "-t", "-u", "-n"]);
    assert!(
        listening.trim().is_empty(),
        "listening on {}: {listening}",
        h.ns
    );
}

#[test]
fn two_subscribers_on_two_other_hosts_each_get_every_verdict() {
    let Some(Scene { net, dir, model, s }) = scene(3, "two") else {
        return;
    };
    let (a, b, c) = (net.host(0), net.host(1), net.host(2));
    const FRAMES: u64 = 150;
    const DETECTIONS: usize = 10;

    let _serve = a.serve(&model, &s, &[]);
    let _ta = a.tunnel(&["--service", &s, "--listen", &common_listen(a)]);
    let tb = b.tunnel(&["--service", &s, "--connect", &common_listen(a)]);
    let tc = c.tunnel(&["--service", &s, "--connect", &common_listen(a)]);
    for t in [&tb, &tc] {
        t.wait_stderr("peer connected", Duration::from_secs(30))
            .unwrap();
    }
    let mut on_b = b.tail(&s, &["--idle", "3"]);
    let mut on_c = c.tail(&s, &["--idle", "3"]);
    through(a, &s, &mut [&mut on_b, &mut on_c]);
    let mut det = detector(a, &s, FRAMES, DETECTIONS, 100.0);
    let want = expected(dir.path(), &model, FRAMES, DETECTIONS);
    for tail in [&mut on_b, &mut on_c] {
        every_frame_in_order(&batches(tail, 60.0), &want);
    }
    assert!(det.wait_exit(Duration::from_secs(30)).unwrap().success());
}

/// Runs a detector at 100 Hz on `a` while `during` acts (after 0.8 s), until 50 batches
/// captured after `during` returned have reached `tail`, then stops it. Every frame it published
/// must be either received, in order with `gmmdet score`'s values, or counted lost; the last one
/// must arrive, so that no loss is past the subscriber's counting. Returns (received, lost).
fn stream_with(
    a: &common::Host,
    s: &str,
    dir: &std::path::Path,
    model: &std::path::Path,
    tail: &mut Proc,
    during: impl FnOnce(),
) -> (u64, u64) {
    const DETECTIONS: usize = 10;
    let mut det = detector(a, s, 0, DETECTIONS, 100.0);
    std::thread::sleep(std::time::Duration::from_millis(800));
    during();
    let back = gmmdet_ipc::monotonic_ns();
    let mut got = Vec::new();
    let mut after = 0;
    let end = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while after < 50 {
        let left = end.saturating_duration_since(std::time::Instant::now());
        let line = tail.stdout.recv_timeout(left).unwrap_or_else(|_| {
            panic!("the path did not come back within 60 s; {}", tail.stderr())
        });
        let b = batch(&line);
        if b["detector_id"] == PROBE {
            continue;
        }
        after += (b["capture_ns"].as_u64().unwrap() > back) as usize;
        got.push(b);
    }
    det.signal(Signal::TERM);
    let out = det.lines_until_exit(Duration::from_secs(10)).unwrap();
    let published: u64 = out
        .iter()
        .find_map(|l| {
            l.strip_prefix("published ")?
                .strip_suffix(" frames")?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("the detector's count: {out:?}"));
    got.extend(batches(tail, 30.0));
    let lost = counted_losses(&got);
    let want = expected(dir, model, published, DETECTIONS);
    for bt in &got {
        assert_scored(bt, &want[bt["frame_id"].as_u64().unwrap() as usize]);
    }
    assert_eq!(got[0]["frame_id"].as_u64(), Some(0));
    assert_eq!(
        got.last().unwrap()["frame_id"].as_u64(),
        Some(published - 1),
        "{}",
        tail.stderr()
    );
    assert_eq!(
        got.len() as u64 + lost,
        published,
        "received + counted lost"
    );
    (got.len() as u64, lost)
}

#[test]
fn a_link_cut_for_two_seconds_loses_only_counted_batches_then_goes_on() {
    let Some(Scene { net, dir, model, s }) = scene(2, "cut") else {
        return;
    };
    let (a, b) = (net.host(0), net.host(1));
    let _serve = a.serve(&model, &s, &[]);
    let _ta = a.tunnel(&["--service", &s, "--listen", &common_listen(a)]);
    let tb = b.tunnel(&["--service", &s, "--connect", &common_listen(a)]);
    tb.wait_stderr("peer connected", Duration::from_secs(30))
        .unwrap();
    let mut tail = b.tail(&s, &["--idle", "10"]);
    through(a, &s, &mut [&mut tail]);
    let (received, lost) = stream_with(a, &s, dir.path(), &model, &mut tail, || {
        b.link(false);
        std::thread::sleep(std::time::Duration::from_secs(2));
        b.link(true);
    });
    eprintln!("link cut 2 s at 100 Hz: received {received}, lost {lost}");
    eprintln!("B's tunnel: {}", tb.stderr());
}

#[test]
fn tunnels_killed_and_restarted_lose_only_counted_batches() {
    let Some(Scene { net, dir, model, s }) = scene(2, "kill") else {
        return;
    };
    let (a, b) = (net.host(0), net.host(1));
    let listen = common_listen(a);
    let _serve = a.serve(&model, &s, &[]);
    let ta = a.tunnel(&["--service", &s, "--listen", &listen]);
    let tb = b.tunnel(&["--service", &s, "--connect", &listen]);
    tb.wait_stderr("peer connected", Duration::from_secs(30))
        .unwrap();
    let mut tail = b.tail(&s, &["--idle", "10"]);
    through(a, &s, &mut [&mut tail]);
    let mut restarted = Vec::new();
    let (received, lost) = stream_with(a, &s, dir.path(), &model, &mut tail, || {
        // The sending side, then the receiving side, each SIGKILLed and started again.
        ta.signal(Signal::KILL);
        std::thread::sleep(std::time::Duration::from_millis(500));
        restarted.push(a.tunnel(&["--service", &s, "--listen", &listen]));
        std::thread::sleep(std::time::Duration::from_millis(1000));
        tb.signal(Signal::KILL);
        std::thread::sleep(std::time::Duration::from_millis(500));
        let again = b.tunnel(&["--service", &s, "--connect", &listen]);
        again
            .wait_stderr("peer connected", Duration::from_secs(30))
            .unwrap();
        restarted.push(again);
    });
    assert!(
        lost > 0,
        "two tunnels down for 0.5 s each at 100 Hz lost nothing?"
    );
    eprintln!("tunnels killed: received {received}, lost {lost}");
}

#[test]
fn a_scorer_on_another_host_than_its_detector() {
    let Some(Scene { net, dir, model, s }) = scene(2, "logits") else {
        return;
    };
    let (a, b) = (net.host(0), net.host(1));
    const FRAMES: u64 = 150;
    const DETECTIONS: usize = 20;
    // Detector and subscriber on A; the scorer on B.
    let ta = a.tunnel(&["--service", &s, "--logits", "--listen", &common_listen(a)]);
    let tb = b.tunnel(&["--service", &s, "--logits", "--connect", &common_listen(a)]);
    let mut serve = b.serve(&model, &s, &[]);
    ta.wait_stderr("peer connected", Duration::from_secs(30))
        .unwrap();
    tb.wait_stderr("peer connected", Duration::from_secs(30))
        .unwrap();
    let mut tail = a.tail(&s, &["--idle", "3"]);
    through(a, &s, &mut [&mut tail]);
    let mut det = detector(a, &s, FRAMES, DETECTIONS, 100.0);
    let got = batches(&mut tail, 60.0);
    assert!(det.wait_exit(Duration::from_secs(30)).unwrap().success());
    every_frame_in_order(&got, &expected(dir.path(), &model, FRAMES, DETECTIONS));
    // The scorer on B saw every logit batch: no gap in any detector's frame ids.
    serve.signal(Signal::TERM);
    let out = serve.lines_until_exit(Duration::from_secs(10)).unwrap();
    let totals = out
        .iter()
        .find(|l| l.starts_with("stopped:"))
        .expect("serve's totals");
    assert!(totals.contains(" input gaps 0 "), "{totals}");
}

#[test]
fn namespaces_are_removed_when_dropped_and_after_a_dead_test_process() {
    let Some(net) = Net::new(1) else { return };
    let names: Vec<String> = net.hosts.iter().map(|h| h.ns.clone()).collect();
    drop(net);
    assert!(
        names.iter().all(|n| !common::netns_exists(n)),
        "{names:?} left behind"
    );
    // A namespace of this harness named for a process that is gone (a test killed with
    // SIGKILL cannot drop its own) is swept by the next Net.
    let mut gone = std::process::Command::new("true").spawn().unwrap();
    let pid = gone.id();
    gone.wait().unwrap();
    let stale = format!("gmt-{pid}-0-a");
    std::process::Command::new("ip")
        .args(["netns", "add", &stale])
        .status()
        .unwrap();
    assert!(common::netns_exists(&stale));
    let _net = Net::new(1).unwrap();
    assert!(!common::netns_exists(&stale), "{stale} not swept");
}

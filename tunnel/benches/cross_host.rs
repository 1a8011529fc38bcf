//! The cost of carrying verdicts to another host through `gmmdet-tunnel`, over a veth link
//! between two network namespaces of this machine:
//!
//! - latency: a detector at 100 Hz on host A, `gmmdet serve` and a `gmmdet tail` there, the
//!   tunnels, and a `gmmdet tail` on host B; per batch, publish -> received on A and on B, and
//!   B's minus A's (the tunnel's added latency), p50 and p99, for frames of 100 and 1000
//!   detections;
//! - drops: the detector at rising rates with `gmmdet monitor` on both hosts; the batches lost on
//!   each (counted by sequence numbers), so the rate at which the tunnel starts to drop is the
//!   first at which B loses what A does not.
//!
//! Everything shares this machine's cores (two on the CI machines): detector, scorer, both
//! tunnels and both subscribers compete, so the figures are this machine's, with its load.
//!
//! `cargo bench -p gmmdet-tunnel --bench cross_host [-- --smoke] [--out DIR]` writes
//! tunnel.json and tunnel.md into the run's dated directory under DIR (default bench/results).
//! Needs root (ip netns).

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::Path;
use std::time::Duration;

use common::{batch, detector, model, through, Net, Proc, PROBE};
use gmmdet_testkit::machine::Machine;
use serde_json::{json, Value};

/// The bench's flags, parsed by clap (a bad one is an error naming it, exit 2).
#[derive(clap::Parser)]
struct Options {
    /// A short run whose figures mean nothing (CI).
    #[arg(long)]
    smoke: bool,
    /// Only the latency part.
    #[arg(long)]
    latency_only: bool,
    /// A Zenoh file both tunnels are given (to compare Zenoh settings).
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<String>,
    #[command(flatten)]
    common: gmmdet_testkit::options::Common,
}

fn options() -> Options {
    let mut o = <Options as clap::Parser>::parse();
    // Relative to the workspace root, where the other benches write (cargo runs this one in
    // tunnel/).
    if o.common.out.is_relative() {
        o.common.out = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(&o.common.out);
    }
    o
}

/// Two hosts with a scorer and a tunnel each way set up; `tails` says what subscribes.
struct Setup {
    net: Net,
    _serve: Proc,
    _tunnels: [Proc; 2],
    service: String,
    dir: tempfile::TempDir,
}

fn setup(tag: &str, zenoh_config: Option<&str>) -> Setup {
    let net = Net::new(2).expect("network namespaces (run as root)");
    let dir = tempfile::tempdir().unwrap();
    let model = model(dir.path());
    let service = format!("bench-{tag}");
    let (a, b) = (net.host(0), net.host(1));
    let listen = format!("tcp/{}:7447", a.ip);
    let serve = a.serve(&model, &service, &[]);
    let mut extra = Vec::new();
    if let Some(f) = zenoh_config {
        extra = vec!["--zenoh-config", f];
    }
    let ta = a.tunnel(&[&["--service", &service, "--listen", &listen][..], &extra].concat());
    let tb = b.tunnel(&[&["--service", &service, "--connect", &listen][..], &extra].concat());
    tb.wait_stderr("peer connected", Duration::from_secs(30))
        .unwrap();
    Setup {
        net,
        _serve: serve,
        _tunnels: [ta, tb],
        service,
        dir,
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn summary(mut v: Vec<f64>) -> Value {
    v.sort_by(f64::total_cmp);
    json!({ "p50_us": percentile(&v, 0.5), "p99_us": percentile(&v, 0.99), "n": v.len() })
}

/// Publish -> received on A and on B, per batch of detector 1, joined by sequence number.
fn latency(detections: usize, frames: u64, zenoh_config: Option<&str>) -> Value {
    let s = setup(&format!("lat{detections}"), zenoh_config);
    let (a, b) = (s.net.host(0), s.net.host(1));
    let mut local = a.tail(&s.service, &["--idle", "3"]);
    let mut remote = b.tail(&s.service, &["--idle", "3"]);
    through(a, &s.service, &mut [&mut local, &mut remote]);
    let mut det = detector(a, &s.service, frames, detections, 100.0);
    assert!(det
        .wait_exit(Duration::from_secs_f64(frames as f64 / 100.0 + 60.0))
        .unwrap()
        .success());
    let since_publish = |p: &mut Proc| -> std::collections::BTreeMap<u64, f64> {
        p.lines_until_exit(Duration::from_secs(60))
            .unwrap()
            .iter()
            .map(|l| batch(l))
            .filter(|b| b["detector_id"] != PROBE)
            .map(|b| {
                let at = |k: &str| b[k].as_u64().unwrap() as f64;
                (
                    b["sequence"].as_u64().unwrap(),
                    (at("received_ns") - at("publish_ns")) / 1e3,
                )
            })
            .collect()
    };
    let (on_a, on_b) = (since_publish(&mut local), since_publish(&mut remote));
    let added: Vec<f64> = on_b
        .iter()
        .filter_map(|(seq, rb)| on_a.get(seq).map(|ra| rb - ra))
        .collect();
    drop(s.dir);
    json!({
        "detections": detections,
        "frames": frames,
        "received_local": on_a.len(),
        "received_remote": on_b.len(),
        "local": summary(on_a.values().copied().collect()),
        "remote": summary(on_b.values().copied().collect()),
        "added": summary(added),
    })
}

/// Frames `gmmdet monitor --json` counted for detector 1, and the batches it counted lost.
fn monitor_counts(p: &mut Proc) -> (u64, u64) {
    let lines = p.lines_until_exit(Duration::from_secs(30)).unwrap();
    let last: Value = serde_json::from_str(lines.last().expect("a monitor line")).unwrap();
    let t = &last["totals"];
    let frames = t["detectors"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["detector_id"] == 1)
        .map_or(0, |d| d["frames"].as_u64().unwrap());
    (frames, t["lost_batches"].as_u64().unwrap())
}

/// Losses on A and on B with the detector at `rate` for `secs`.
fn drops(detections: usize, rate: f64, secs: f64, zenoh_config: Option<&str>) -> Value {
    let s = setup(&format!("drop{detections}-{rate}"), zenoh_config);
    let (a, b) = (s.net.host(0), s.net.host(1));
    let count = ((secs + 4.0) / 0.5).ceil().to_string();
    let mon = |h: &common::Host| {
        h.gmmdet(&[
            "monitor",
            "--service",
            &s.service,
            "--json",
            "--interval",
            "0.5",
            "--count",
            &count,
        ])
    };
    let (mut ma, mut mb) = (mon(a), mon(b));
    // The monitors subscribe as they start; a probe shows the path open to both.
    let mut ta = a.tail(&s.service, &["--count", "1"]);
    let mut tb = b.tail(&s.service, &["--count", "1"]);
    through(a, &s.service, &mut [&mut ta, &mut tb]);
    let frames = (rate * secs).round() as u64;
    let mut det = detector(a, &s.service, frames, detections, rate);
    assert!(det
        .wait_exit(Duration::from_secs_f64(secs + 60.0))
        .unwrap()
        .success());
    let (got_a, lost_a) = monitor_counts(&mut ma);
    let (got_b, lost_b) = monitor_counts(&mut mb);
    json!({
        "detections": detections, "rate_hz": rate, "frames": frames,
        "received_local": got_a, "lost_local": frames - got_a.min(frames), "counted_lost_local": lost_a,
        "received_remote": got_b, "lost_remote": frames - got_b.min(frames), "counted_lost_remote": lost_b,
    })
}

fn main() {
    let o = options();
    let (frames, rates, secs): (u64, &[f64], f64) = if o.smoke {
        (100, &[200.0, 1000.0], 0.5)
    } else {
        (2000, &[100.0, 300.0, 1000.0, 2000.0, 5000.0, 10000.0], 3.0)
    };
    let mut lat = Vec::new();
    for n in [100, 1000] {
        let r = latency(n, frames, o.zenoh_config.as_deref());
        eprintln!("latency {n}: {r}");
        lat.push(r);
    }
    let mut drop_rows = Vec::new();
    for n in [100, 1000].into_iter().filter(|_| !o.latency_only) {
        for &rate in rates {
            let r = drops(n, rate, secs, o.zenoh_config.as_deref());
            eprintln!("drops {n} @ {rate}: {r}");
            drop_rows.push(r);
        }
    }
    let this = Machine::this();
    let machine = format!(
        "{}, loadavg at start {}",
        this.describe(),
        gmmdet_testkit::machine::load_average().0
    );
    let report =
        json!({ "machine": machine, "smoke": o.smoke, "latency": lat, "drops": drop_rows });
    let run = o.common.run_dir(&this);
    run.write(
        "tunnel.json",
        serde_json::to_string_pretty(&report).unwrap(),
    )
    .unwrap();
    let md = run.write("tunnel.md", markdown(&report)).unwrap();
    eprintln!("wrote {}", md.display());
}

fn markdown(r: &Value) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Verdicts across hosts: gmmdet-tunnel over a veth link\n"
    );
    let _ = writeln!(
        s,
        "Machine: {}.{}\n",
        r["machine"].as_str().unwrap(),
        if r["smoke"].as_bool().unwrap() {
            " **Smoke run: the figures mean nothing.**"
        } else {
            ""
        }
    );
    let _ = writeln!(s, "Detector at 100 Hz on host A; publish -> `gmmdet tail` on A (local) and on B (through the two tunnels), in us.\n");
    let _ = writeln!(s, "| detections | frames | local p50 | local p99 | remote p50 | remote p99 | added p50 | added p99 | received A / B |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for l in r["latency"].as_array().unwrap() {
        let f = |k: &str, q: &str| format!("{:.0}", l[k][q].as_f64().unwrap_or(f64::NAN));
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} / {} |",
            l["detections"],
            l["frames"],
            f("local", "p50_us"),
            f("local", "p99_us"),
            f("remote", "p50_us"),
            f("remote", "p99_us"),
            f("added", "p50_us"),
            f("added", "p99_us"),
            l["received_local"],
            l["received_remote"]
        );
    }
    let _ = writeln!(
        s,
        "\nDetector at rising rates for 3 s each. Lost = frames of the detector that `gmmdet monitor` \
         did not receive on A (local) and on B (through the tunnel); that includes frames the \
         scorer itself dropped at its input (its `input_gaps`) and what a monitor's own queue \
         overflowed. Counted lost = verdict batches missing from the scorer's sequence numbers \
         at that monitor: what the way from the scorer to it lost.\n"
    );
    let _ = writeln!(
        s,
        "| detections | rate (Hz) | frames | lost on A | lost on B | counted lost A / B |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for d in r["drops"].as_array().unwrap() {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} / {} |",
            d["detections"],
            d["rate_hz"],
            d["frames"],
            d["lost_local"],
            d["lost_remote"],
            d["counted_lost_local"],
            d["counted_lost_remote"]
        );
    }
    s
}

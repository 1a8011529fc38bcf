"""Round trip from the Python client: numpy frame -> iceoryx2 -> `gmmdet serve` -> verdicts back.

    .venv/bin/python bench/python_roundtrip.py [--frames N | --quick] [--out DIR]

Per model (VOC-sized and COCO-sized, k=5) and wait mode (spin, event): p50 / p99 / p99.9 / max of
the time from just before `DetectorPublisher.publish` to the verdict batch in hand. Writes
DIR/python_roundtrip.{json,md}. The serve binary is target/release/gmmdet (built if missing).

    .venv/bin/python bench/python_roundtrip.py --client SERVICE --pool FILE --dim D --frames N
        --warmup W --detector-id K (--spin | --event) --out-ns FILE

is the Python client of bench/c_side_by_side.rs: against a `gmmdet serve` already running on
SERVICE, the frames of FILE (little-endian f32, 100 x D per frame), the N round trips after W
written to --out-ns as little-endian u64 nanoseconds.
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "python"))
sys.path.insert(0, os.path.join(ROOT, "bench"))
import run_dir  # noqa: E402
from python_side_by_side import fit_models, logits_for  # noqa: E402

from gmmdet import Head, model_file  # noqa: E402
from gmmdet.ipc import DetectorPublisher, VerdictSubscriber, configure_logging  # noqa: E402

BATCH = 100


def client(service, dim, pool, frames, warmup, spin_client, detector_id=1, boxes=None):
    """Round trips of `frames` frames after `warmup` against the scorer on `service`, in ns."""
    det = DetectorPublisher(service, detector_id=detector_id, logit_dim=dim)
    sub = VerdictSubscriber(service)
    end = time.monotonic() + 10
    while (det.scorers() == 0 or sub.scorers() == 0) and time.monotonic() < end:
        time.sleep(0.001)
    boxes, scores, labels = (
        np.zeros((BATCH, 4), np.float32) if boxes is None else boxes,
        np.full(BATCH, 0.9, np.float32),
        np.zeros(BATCH, np.uint32),
    )
    rtt = []
    for i in range(frames + warmup):
        t = time.monotonic_ns()
        det.publish(i, boxes, scores, labels, pool[i % len(pool)], capture_ns=t)
        while True:
            b = sub.receive() if spin_client else sub.wait(1.0)
            if b is not None:
                break
        with b:
            assert b.header.frame_id == i
        if i >= warmup:
            rtt.append(time.monotonic_ns() - t)
    assert sub.lost == 0
    return rtt


def run(binary, model, classes, frames, wait, spin_client):
    service = f"gmmdet-pyrt-{os.getpid()}-{time.monotonic_ns()}"
    p = subprocess.Popen(
        [binary, "serve", "--model", model, "--service", service, "--wait", wait], stdout=subprocess.PIPE, text=True
    )
    assert p.stdout.readline().startswith("ready")
    rng = np.random.default_rng(0)
    pool = [logits_for(classes, BATCH, rng, spread=2.0)[0].astype(np.float32) for _ in range(16)]
    rtt = client(service, classes + 1, pool, frames, 100, spin_client)
    p.send_signal(signal.SIGTERM)
    p.wait(10)
    us = np.array(rtt) / 1000.0
    return {
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "p999_us": float(np.percentile(us, 99.9)),
        "max_us": float(us.max()),
        "frames": len(us),
    }


def client_main(a):
    """--client: one client run for bench/c_side_by_side.rs, the same frames and boxes as its
    Rust and C++ clients."""
    pool = np.fromfile(a.pool, dtype="<f4").reshape(-1, BATCH, a.dim)
    boxes = np.tile(np.array([0.0, 0.0, 10.0, 10.0], np.float32), (BATCH, 1))
    rtt = client(a.client, a.dim, list(pool), a.frames, a.warmup, a.spin, a.detector_id, boxes)
    np.array(rtt, dtype="<u8").tofile(a.out_ns)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--out", default=os.path.join(ROOT, "bench", "results"), help="results root (a dated run dir is made in it)"
    )
    ap.add_argument("--client", metavar="SERVICE", help="one client run against a running serve")
    ap.add_argument("--pool")
    ap.add_argument("--dim", type=int)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--detector-id", type=int, default=1)
    ap.add_argument("--spin", action="store_true")
    ap.add_argument("--event", dest="spin", action="store_false")
    ap.add_argument("--out-ns")
    a = ap.parse_args()
    configure_logging()  # iceoryx2: errors only (or IOX2_LOG_LEVEL)
    if a.client:
        return client_main(a)
    frames = 300 if a.quick else a.frames
    binary = os.path.join(ROOT, "target", "release", "gmmdet")
    subprocess.run(["cargo", "build", "--release", "-q"], cwd=ROOT, check=True)
    tmp = tempfile.mkdtemp()
    rows = []
    rng = np.random.default_rng(1)
    for name, classes in [("VOC-sized k=5", 15), ("COCO-sized k=5", 50)]:
        path = os.path.join(tmp, f"{classes}.safetensors")
        model_file.save_sklearn(path, fit_models(classes, 5, rng), head=Head.SOFTMAX)
        for wait, spin in [("spin", True), ("event", False)]:
            r = run(binary, path, classes, frames, wait, spin)
            r.update({"model": name, "wait": wait})
            rows.append(r)
            print(
                f"{name}, --wait {wait}: p50 {r['p50_us']:.1f} us, p99 {r['p99_us']:.1f} us, "
                f"p99.9 {r['p999_us']:.1f} us",
                flush=True,
            )
    out = run_dir.run_dir(a.out)
    doc = {"frames": frames, "batch": BATCH, "results": rows}
    run_dir.write(out, "python_roundtrip.json", json.dumps(doc, indent=2))
    md = [
        f"{frames} frames of {BATCH} detections from the Python client.",
        "",
        "| model | wait | p50 us | p99 us | p99.9 us | max us |",
        "|---|---|---|---|---|---|",
    ]
    md += [
        f"| {r['model']} | {r['wait']} | {r['p50_us']:.1f} | {r['p99_us']:.1f} | {r['p999_us']:.1f} "
        f"| {r['max_us']:.1f} |"
        for r in rows
    ]
    run_dir.write(out, "python_roundtrip.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()

"""A stranger's client: the official iceoryx2 package alone (no gmmdet import), written from
docs/schema.md, joins gmmdet's private domain by loading the file `gmmdet domain
--iceoryx2-config` writes, and round-trips frames through a real `gmmdet serve`; its verdicts
are bit-identical to those gmmdet's own Python client gets for the same frames. Without the
file it finds no scorer: the file is what joins."""

import json
import os
import stat
import subprocess
import sys

import numpy as np

from gmmdet.ipc import DetectorPublisher, VerdictSubscriber

from support import connected, next_batch

# Run in a fresh interpreter: nothing of gmmdet is imported there.
STRANGER = r"""
import ctypes, json, sys, time
import iceoryx2 as iox2

service, config, frames_path = sys.argv[1], sys.argv[2], sys.argv[3]
iox2.set_log_level(iox2.LogLevel.Error)


class Word(ctypes.Structure):
    _fields_ = [("bits", ctypes.c_uint32)]

    @staticmethod
    def type_name():
        return "gmmdet::Word"


class LogitBatchHeader(ctypes.Structure):
    _fields_ = [(n, ctypes.c_uint32) for n in ("schema_version", "head")] + [
        (n, ctypes.c_uint64) for n in ("detector_id", "frame_id", "capture_ns", "publish_ns")
    ] + [(n, ctypes.c_uint32) for n in ("num_detections", "logit_dim")]

    @staticmethod
    def type_name():
        return "gmmdet::LogitBatchHeader"


class VerdictBatchHeader(ctypes.Structure):
    _fields_ = [(n, ctypes.c_uint32) for n in ("schema_version", "batch_flags")] + [
        (n, ctypes.c_uint64)
        for n in ("detector_id", "frame_id", "model_id", "scorer_id", "sequence", "capture_ns",
                  "detector_publish_ns", "receive_ns", "publish_ns")
    ] + [(n, ctypes.c_uint32) for n in ("num_detections", "num_rejected", "num_invalid", "num_classes")]

    @staticmethod
    def type_name():
        return "gmmdet::VerdictBatchHeader"


cfg = iox2.config.from_file(iox2.FilePath.new(config)) if config != "-" else iox2.config.default()
node = iox2.NodeBuilder.new().config(cfg).create(iox2.ServiceType.Ipc)


def leg(name, header, pubs, subs):
    sname = iox2.ServiceName.new(f"{service}/{name}")
    ps = (node.service_builder(sname).publish_subscribe(iox2.Slice[Word]).user_header(header)
          .max_publishers(pubs).max_subscribers(subs).subscriber_max_buffer_size(16).history_size(0)
          .enable_safe_overflow(True).max_nodes(64).open_or_create())
    ev = (node.service_builder(sname).event().max_notifiers(pubs).max_listeners(subs).max_nodes(64)
          .open_or_create())
    return ps, ev


logits_ps, logits_ev = leg("logits", LogitBatchHeader, 8, 6)
verdicts_ps, _ = leg("verdicts", VerdictBatchHeader, 4, 16)
publisher = logits_ps.publisher_builder().initial_max_slice_len(4096).create()
notifier = logits_ev.notifier_builder().create()
subscriber = verdicts_ps.subscriber_builder().create()
end = time.monotonic() + 3
while logits_ps.dynamic_config.number_of_subscribers < 1 and time.monotonic() < end:
    time.sleep(0.01)
if logits_ps.dynamic_config.number_of_subscribers < 1:
    print(json.dumps({"scorer": False}))
    sys.exit(0)

frames = json.load(open(frames_path))
out = []
for f in frames:
    logits = f["logits"]
    n, d = len(logits), len(logits[0])
    words = n * (6 + d)
    sample = publisher.loan_slice_uninit(words)
    buf = (ctypes.c_uint32 * words).from_address(sample.payload_ptr)
    floats = (ctypes.c_float * words).from_address(sample.payload_ptr)
    for i in range(n):
        floats[6 * i: 6 * i + 5] = [0.0, 0.0, 10.0, 10.0, 0.9]
        buf[6 * i + 5] = 0
        floats[6 * n + i * d: 6 * n + (i + 1) * d] = logits[i]
    h = sample.user_header().contents
    h.schema_version, h.head, h.detector_id, h.frame_id = 1, 0, 7, f["frame_id"]
    h.capture_ns = h.publish_ns = time.monotonic_ns()
    h.num_detections, h.logit_dim = n, d
    del h, buf, floats
    sample.assume_init().send()
    notifier.notify()
    end = time.monotonic() + 10
    while time.monotonic() < end:
        got = subscriber.receive()
        if got is None:
            time.sleep(0.001)
            continue
        v = got.user_header().contents
        k = v.num_detections
        raw = bytes((ctypes.c_char * (16 * k)).from_address(got.payload_ptr))
        out.append({"frame_id": v.frame_id, "batch_flags": v.batch_flags, "records": raw.hex()})
        del v
        got.delete()
        break
print(json.dumps({"scorer": True, "batches": out}))
"""


def stranger(service, config, frames_path):
    p = subprocess.run(
        [sys.executable, "-c", STRANGER, service, str(config), str(frames_path)],
        capture_output=True,
        text=True,
        timeout=60,
        env={k: v for k, v in os.environ.items() if k != "GMMDET_IPC_DOMAIN"},
    )
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_a_plain_iceoryx2_client_joins_with_the_domain_file(served, gmmdet_bin_path, tmp_path):
    config = tmp_path / "iceoryx2.toml"
    done = subprocess.run([gmmdet_bin_path, "domain", "--iceoryx2-config", str(config)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert stat.S_IMODE(config.stat().st_mode) == 0o600, "the file names the prefix: the user's own"
    assert "prefix: iox2_" in done.stdout and str(config) in done.stdout

    rng = np.random.default_rng(3)
    frames = [
        {"frame_id": i, "logits": rng.normal(0, 3, (n, 7)).astype(np.float32).tolist()} for i, n in enumerate([1, 4, 9])
    ]
    frames_path = tmp_path / "frames.json"
    frames_path.write_text(json.dumps(frames))
    theirs = stranger(served.service, config, frames_path)
    assert theirs["scorer"], "the stranger found the scorer through the file"
    assert [b["frame_id"] for b in theirs["batches"]] == [0, 1, 2]
    assert all(b["batch_flags"] & ~16 == 0 for b in theirs["batches"]), theirs

    # The same frames from gmmdet's own client get the same verdict records, bit for bit.
    det = DetectorPublisher(served.service, detector_id=8, logit_dim=7)
    sub = VerdictSubscriber(served.service)
    assert connected(det, sub)
    assert len(theirs["batches"]) == len(frames)
    for f, mine in zip(frames, theirs["batches"], strict=True):
        n = len(f["logits"])
        det.publish(f["frame_id"], np.tile([0.0, 0.0, 10.0, 10.0], (n, 1)), [0.9] * n, [0] * n, f["logits"])
        b = next_batch(sub)
        assert b.verdicts.tobytes().hex() == mine["records"]
        b.release()


def test_without_the_file_a_plain_client_finds_no_scorer(served, tmp_path):
    frames_path = tmp_path / "frames.json"
    frames_path.write_text(json.dumps([]))
    assert stranger(served.service, "-", frames_path) == {"scorer": False}

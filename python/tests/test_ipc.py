"""The Python clients against a running `gmmdet serve` (started here, as the Rust tests do), and
the module's documented usage."""

import json
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import gmmdet.ipc
from gmmdet import model_file, schema
from gmmdet.frame import Frame
from gmmdet.ipc import DetectorPublisher, Head, VerdictSubscriber

from support import connected, next_batch, unique_service, wait_for


def documented_example() -> str:
    """The indented code block of gmmdet.ipc's docstring."""
    lines = gmmdet.ipc.__doc__.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("    "))
    block = []
    for line in lines[first:]:
        if not line.startswith("    "):
            break
        block.append(line)
    return textwrap.dedent("\n".join(block))


def run_documented_example(service: str, frame_id: int) -> dict:
    """Runs the example on `service` with a frame of 3 detections of D = 16; its names."""
    code = documented_example()
    assert code.count('"gmmdet"') == 2  # the service, which this test replaces by its own
    rng = np.random.default_rng(1)
    frame = Frame(rng.uniform(0, 50, (3, 4)), [0.9, 0.8, 0.7], [0, 1, 2], rng.normal(0, 1, (3, 16)))
    ns = {**vars(gmmdet.ipc), "frame_id": frame_id, "frame": frame}
    ns.update(boxes=frame.boxes, scores=frame.scores, labels=frame.labels, logits=frame.logits)
    exec(code.replace('"gmmdet"', repr(service)), ns)
    return ns


def test_documented_example_with_a_scorer(served):
    ns = run_documented_example(served.service, frame_id=40)
    batch = ns["batch"]
    assert batch is not None, "a scorer is running: the wait must end with its verdicts"
    mll, frame_id = ns["first"]
    assert frame_id == 40 and mll.shape == (3,)  # D = 16 is not the model's: flagged, but answered
    assert batch.verdicts is None  # released by the with block
    assert ns["det"].head is Head.SOFTMAX


def test_documented_example_on_a_timeout():
    # No scorer on this service: wait returns None after its timeout, and the example must
    # handle that (a `with sub.wait(...) as batch:` would raise on None).
    ns = run_documented_example(unique_service("no-scorer"), frame_id=0)
    assert ns["batch"] is None and "first" not in ns


def test_importing_leaves_the_iceoryx2_log_level_alone():
    # iceoryx2 0.10 has no getter: its level shows in what it logs. At Info, a node made without
    # a config says that it uses the defaults; at Error it says nothing.
    program = textwrap.dedent(
        """
        import iceoryx2 as iox2
        iox2.set_log_level(iox2.LogLevel.Info)
        import gmmdet.ipc
        iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
        gmmdet.ipc.configure_logging()
        iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "IOX2_LOG_LEVEL"}
    out = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    said = out.stdout + out.stderr
    assert said.count("No config file was loaded") == 1, said


def test_head_takes_the_old_spellings_and_travels_on_the_wire(served):
    assert Head.parse("Sigmoid") is Head.SIGMOID and Head.parse(0) is Head.SOFTMAX
    assert Head.parse(Head.SIGMOID) is Head.SIGMOID and schema.HEAD_SIGMOID is Head.SIGMOID
    assert f"{Head.SIGMOID}" == str(Head.SIGMOID) == "1" and Head.SOFTMAX.label == "softmax"
    assert (Head.SOFTMAX.known_classes(7), Head.SIGMOID.known_classes(7)) == (6, 7)
    assert (Head.SOFTMAX.logit_dim(6), Head.SIGMOID.logit_dim(6)) == (7, 6)
    for bad, err in [("tanh", ValueError), (2, ValueError), (True, TypeError), (None, TypeError)]:
        with pytest.raises(err):
            Head.parse(bad)
    assert Frame(np.zeros((0, 4)), [], [], np.zeros((0, 7)), head=1).head is Head.SIGMOID
    sub = VerdictSubscriber(served.service)
    softmax = DetectorPublisher(served.service, detector_id=3, logit_dim=7, head=0)
    sigmoid = DetectorPublisher(served.service, detector_id=4, logit_dim=7, head="sigmoid")
    assert softmax.head is Head.SOFTMAX and sigmoid.head is Head.SIGMOID
    assert connected(sigmoid, sub)
    one = (np.zeros((1, 4)), [0.9], [0], np.zeros((1, 7), np.float32))
    no_threshold = schema.BATCH_NO_THRESHOLD  # this model has none
    for det, flags in [(sigmoid, schema.BATCH_HEAD_MISMATCH | no_threshold), (softmax, no_threshold)]:
        det.publish(0, *one)
        with next_batch(sub) as b:
            assert (b.header.detector_id, b.header.batch_flags) == (det.detector_id, flags)
    frame = Frame(*one, head=Head.SIGMOID)
    with pytest.raises(ValueError, match=r"frame head 1 \(sigmoid\) but the publisher was made for head 0"):
        softmax.publish_frame(1, frame)


def test_python_detector_gets_scikit_learn_equal_verdicts(served, gmmdet_bin_path, tmp_path):
    service, model = served.service, served.model
    sent, received = [], []
    sub = VerdictSubscriber(service)
    det = DetectorPublisher(service, detector_id=77, logit_dim=7)
    assert connected(det, sub)
    rng = np.random.default_rng(0)
    for frame in range(30):
        n = 1 + frame % 9
        logits = np.full((n, 7), -5.0) + rng.normal(0, 1.0, (n, 7))
        logits[np.arange(n), rng.integers(0, 6, n)] += 10
        labels = logits[:, :6].argmax(axis=1).astype(np.uint32)
        labels[0] = (labels[0] + 1) % 6  # one disagreement per frame
        boxes = rng.uniform(0, 100, (n, 4))
        scores = rng.uniform(0.2, 1.0, n)
        if frame == 5:
            logits[1, 3] = np.nan
        assert det.publish(frame, boxes, scores, labels, logits.astype(np.float32)) == 1
        with next_batch(sub) as b:
            h = b.header
            assert (h.detector_id, h.frame_id, h.num_detections, h.num_classes) == (77, frame, n, 6)
            v = b.verdicts
            want = model_file.score_samples(model, logits.astype(np.float32).astype(np.float64))
            ok = np.isfinite(logits).all(axis=1)
            np.testing.assert_allclose(v["max_log_likelihood"][ok], want.max(axis=1)[ok], rtol=1e-5, atol=1e-3)
            np.testing.assert_array_equal(v["best_class"][ok], want.argmax(axis=1)[ok])
            np.testing.assert_allclose(b.per_class[ok], want[ok], rtol=1e-5, atol=1e-3)
            np.testing.assert_array_equal(v["predicted_class"], labels)
            assert ((v["flags"] & schema.INVALID_INPUT) != 0).tolist() == (~ok).tolist()
            assert np.isnan(v["max_log_likelihood"][~ok]).all()
            disagree = ok & (want.argmax(axis=1) != labels)
            assert (((v["flags"] & schema.CLASS_DISAGREES) != 0) == disagree).all()
            assert h.batch_flags == schema.BATCH_NO_THRESHOLD  # this model has no threshold
            assert b.accept[ok].all() and not b.accept[~ok].any()
            sent.append(logits.astype(np.float32))
            received.append(v["max_log_likelihood"].copy())
    assert sub.lost == 0
    # What `gmmdet score` says for the same logits, up to f32 rounding: its one batch puts in
    # whole tiles rows that the small frames leave in a partial tile, which the kernel scores with
    # components as lanes (another summation order).
    rows = np.concatenate(sent).astype(np.float64)
    inp, out = tmp_path / "in.json", tmp_path / "out.json"
    inp.write_text(json.dumps({"logits": rows.tolist()}))
    subprocess.run(
        [gmmdet_bin_path, "score", "--model", str(served.model_path), "--input", str(inp), "--out", str(out)],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    cli = json.loads(out.read_text())["max_log_likelihood"]
    got = np.concatenate(received)
    for g, c in zip(got, cli, strict=True):
        assert (c is None and np.isnan(g)) or abs(float(g) - c) <= 1e-6 * max(abs(c), 1.0)


def test_python_wrong_dimension_is_flagged(served):
    service = served.service
    sub = VerdictSubscriber(service)
    det = DetectorPublisher(service, detector_id=5, logit_dim=4)
    assert connected(det, sub)
    det.publish(0, np.zeros((2, 4)), [0.5, 0.5], [0, 1], np.zeros((2, 4), np.float32))
    with next_batch(sub) as b:
        assert b.header.batch_flags & schema.BATCH_DIM_MISMATCH
        assert (b.verdicts["flags"] == schema.DIM_MISMATCH).all()
        assert b.verdicts["predicted_class"].tolist() == [0, 1]


def test_python_lost_frames_from_frame_id_gaps_and_restarts_are_not_gaps(served):
    service = served.service
    sub = VerdictSubscriber(service)
    det = DetectorPublisher(service, detector_id=9, logit_dim=7)
    assert connected(det, sub)
    one = (np.zeros((1, 4)), [0.9], [0], np.zeros((1, 7), np.float32))
    for frame in [0, 1, 5, 6, 0, 1, 2**64 - 1, 3]:  # 3 missing, a restart, a jump, a restart
        det.publish(frame, *one)
        next_batch(sub).release()
    assert (sub.lost, sub.detector_restarts, sub.lost_batches) == (3 + 2**64 - 3, 2, 0)


def test_python_wait_returns_empty_only_after_its_timeout(served):
    service = served.service
    sub = VerdictSubscriber(service)
    det = DetectorPublisher(service, detector_id=10, logit_dim=7)
    assert connected(det, sub)
    det.publish(0, np.zeros((1, 4)), [0.9], [0], np.zeros((1, 7), np.float32))
    assert wait_for(lambda: (b := sub.receive()) is not None and (b.release() or True))
    # The batch is taken but its notification is still pending: the wait must not end on it.
    t0 = time.monotonic()
    assert sub.wait(0.3) is None
    assert time.monotonic() - t0 >= 0.3


def test_slice_len_counts_bytes_on_loaned_and_received_slices():
    """iceoryx2 0.10's Python `Slice.len()` returns bytes, not words (its issue #1533), on a loan
    as on a received sample: docs/schema.md warns clients, and gmmdet.ipc sizes everything from its
    headers. When iceoryx2 fixes it, this fails: update docs/schema.md and the docstrings then."""
    node = gmmdet.ipc._node()
    ps, _ = gmmdet.ipc._services(node, unique_service("slice-len"), "logits", gmmdet.ipc.Qos())
    publisher = ps.publisher_builder().initial_max_slice_len(64).create()
    subscriber = ps.subscriber_builder().create()
    for words in (1, 10, 64):
        sample = publisher.loan_slice_uninit(words)
        assert sample.payload().len() == 4 * words
        sample.assume_init().send()
        received = subscriber.receive()
        assert received is not None
        assert received.payload().len() == 4 * words
        del received


def fnv1a64(data: bytes) -> int:
    """docs/schema.md's model id: FNV-1a 64 of the model file's bytes."""
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def test_a_publisher_learns_what_the_scorer_serves_without_the_model_file(served):
    m = gmmdet.ipc.served_model(served.service, timeout=10)
    meta = served.model["meta"]
    assert (m.logit_dim, m.head, m.num_classes, m.threshold) == (
        meta["dim"],
        meta["head"],
        meta["num_classes"],
        meta["threshold"],
    )
    assert m.model_id == fnv1a64(served.model_path.read_bytes())
    s = gmmdet.ipc.status(served.service, timeout=10)
    assert s["up"] and s["model_id"] == f"{m.model_id:016x}" and s["model"]["logit_dim"] == m.logit_dim
    # A publisher made from the answer alone gets verdicts.
    det = DetectorPublisher(served.service, detector_id=3, logit_dim=m.logit_dim, head=m.head)
    sub = VerdictSubscriber(served.service)
    assert connected(det, sub)
    det.publish(0, [[0, 0, 1, 1]], [0.9], [0], np.zeros((1, m.logit_dim)))
    b = next_batch(sub)
    assert b.header.frame_id == 0 and b.header.batch_flags & ~schema.BATCH_NO_THRESHOLD == 0
    b.release()


def test_asking_with_no_scorer_is_none_after_the_timeout():
    t0 = time.monotonic()
    assert gmmdet.ipc.served_model(unique_service("nobody"), timeout=0.3) is None
    assert 0.3 <= time.monotonic() - t0 < 5
    assert gmmdet.ipc.status(unique_service("nobody"), timeout=0) is None
    with pytest.raises(ValueError, match="timeout"):
        gmmdet.ipc.status("x", timeout=-1)
    with pytest.raises(ValueError, match="timeout"):
        gmmdet.ipc.status("x", timeout=float("nan"))

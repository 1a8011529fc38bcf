"""The Python clients against a running `gmmdet serve` (started here, as the Rust tests do)."""

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from gmmdet import model_file, schema
from gmmdet.ipc import DetectorPublisher, VerdictSubscriber

BIN = os.environ.get("GMMDET_BIN")
FIXTURES = os.environ.get("GMMDET_FIXTURES")
pytestmark = pytest.mark.skipif(BIN is None or FIXTURES is None, reason="needs GMMDET_BIN and GMMDET_FIXTURES (scripts/test sets them)")


@pytest.fixture
def served(tmp_path):
    model = os.path.join(FIXTURES, "sk_k5.safetensors")
    service = f"gmmdet-pytest-{os.getpid()}-{time.monotonic_ns()}"
    p = subprocess.Popen([BIN, "serve", "--model", model, "--service", service, "--per-class"],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().startswith("ready")
    yield service, model_file.load(model)
    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0
    assert p.stdout.readline().startswith("stopped:")


def next_batch(sub, secs=10.0):
    end = time.monotonic() + secs
    while time.monotonic() < end:
        b = sub.wait(0.01)
        if b is not None:
            return b
    raise AssertionError("no verdict batch")


def wait_for(pred, secs=10.0):
    end = time.monotonic() + secs
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


def test_python_detector_gets_scikit_learn_equal_verdicts(served, tmp_path):
    service, model = served
    sent, received = [], []
    sub = VerdictSubscriber(service)
    det = DetectorPublisher(service, detector_id=77, logit_dim=7)
    assert wait_for(lambda: det.scorers() >= 1 and sub.scorers() >= 1)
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
    subprocess.run([BIN, "score", "--model", os.path.join(FIXTURES, "sk_k5.safetensors"), "--input", str(inp),
                    "--out", str(out)], check=True, stdout=subprocess.DEVNULL)
    cli = json.loads(out.read_text())["max_log_likelihood"]
    got = np.concatenate(received)
    for g, c in zip(got, cli):
        assert (c is None and np.isnan(g)) or abs(float(g) - c) <= 1e-6 * max(abs(c), 1.0)


def test_python_wrong_dimension_is_flagged(served):
    service, _ = served
    sub = VerdictSubscriber(service)
    det = DetectorPublisher(service, detector_id=5, logit_dim=4)
    assert wait_for(lambda: det.scorers() >= 1 and sub.scorers() >= 1)
    det.publish(0, np.zeros((2, 4)), [0.5, 0.5], [0, 1], np.zeros((2, 4), np.float32))
    with next_batch(sub) as b:
        assert b.header.batch_flags & schema.BATCH_DIM_MISMATCH
        assert (b.verdicts["flags"] == schema.DIM_MISMATCH).all()
        assert b.verdicts["predicted_class"].tolist() == [0, 1]


def test_python_lost_frames_from_frame_id_gaps_and_restarts_are_not_gaps(served):
    service, _ = served
    sub = VerdictSubscriber(service)
    det = DetectorPublisher(service, detector_id=9, logit_dim=7)
    assert wait_for(lambda: det.scorers() >= 1 and sub.scorers() >= 1)
    one = (np.zeros((1, 4)), [0.9], [0], np.zeros((1, 7), np.float32))
    for frame in [0, 1, 5, 6, 0, 1, 2**64 - 1, 3]:  # 3 missing, a restart, a jump, a restart
        det.publish(frame, *one)
        next_batch(sub).release()
    assert (sub.lost, sub.detector_restarts, sub.lost_batches) == (3 + 2**64 - 3, 2, 0)


def test_python_wait_returns_empty_only_after_its_timeout(served):
    service, _ = served
    sub = VerdictSubscriber(service)
    det = DetectorPublisher(service, detector_id=10, logit_dim=7)
    assert wait_for(lambda: det.scorers() >= 1 and sub.scorers() >= 1)
    det.publish(0, np.zeros((1, 4)), [0.9], [0], np.zeros((1, 7), np.float32))
    assert wait_for(lambda: (b := sub.receive()) is not None and (b.release() or True))
    # The batch is taken but its notification is still pending: the wait must not end on it.
    t0 = time.monotonic()
    assert sub.wait(0.3) is None
    assert time.monotonic() - t0 >= 0.3

"""`DetectorPublisher` refuses what the wire cannot carry as given, before anything is loaned:
ids and times outside u64, labels outside u32 (or not integers), boxes, scores and logits of
another shape, more detections than the schema allows. Each was sent before, wrapped or
reshaped: frame -1 arrived as 2**64 - 1, label 2**40 as class 0, (2, 6) boxes as (3, 4), 70,000
detections as an empty malformed verdict. Against a running `gmmdet serve`: after every refusal
the next frame the scorer answers is the good one sent after it, so the refused one never left."""

import json
import math
import re
import subprocess

import numpy as np
import pytest

from gmmdet import schema
from gmmdet.ipc import DetectorPublisher, VerdictSubscriber

from support import connected, next_batch

D = 7


def good(n: int = 3) -> dict:
    rng = np.random.default_rng(n)
    return {
        "boxes": rng.uniform(0, 50, (n, 4)),
        "scores": rng.uniform(0.2, 1.0, n),
        "labels": np.arange(n) % 6,
        "logits": rng.normal(0, 1, (n, D)).astype(np.float32),
    }


BAD = [
    # (what is wrong, publish's arguments besides frame_id, the message)
    ("frame_id -1", {"frame_id": -1}, r"frame_id must be in \[0, 2\*\*64 - 1\], got -1$"),
    ("frame_id 2**64", {"frame_id": 2**64}, rf"frame_id .* got {2**64}$"),
    ("capture_ns -1", {"capture_ns": -1}, r"capture_ns .* got -1$"),
    ("capture_ns 2**64", {"capture_ns": 2**64}, rf"capture_ns .* got {2**64}$"),
    ("label 2**40", {"labels": [0, 2**40, 1]}, r"labels\[1\] = 1099511627776: .*\[0, 2\*\*32 - 1\]"),
    ("label 2**32", {"labels": np.array([2**32, 0, 1], np.uint64)}, r"labels\[0\] = 4294967296"),
    ("label -1", {"labels": [0, 1, -1]}, r"labels\[2\] = -1:"),
    ("label 2**70", {"labels": [0, 1, 2**70]}, rf"labels\[2\] = {2**70}:"),
    ("label 1.5", {"labels": [0, 1.5, 2]}, r"labels\[1\] = 1\.5:"),
    ("label NaN", {"labels": [0, 1, math.nan]}, r"labels\[2\] = nan:"),
    ("label inf", {"labels": [math.inf, 1, 2]}, r"labels\[0\] = inf:"),
    ("labels [3, 1]", {"labels": np.zeros((3, 1), int)}, r"labels must be \[n\] with n = 3, got shape \(3, 1\)"),
    ("labels text", {"labels": ["a", "b", "c"]}, r"labels must be integers .* got an array of <U1"),
    ("boxes (2, 6)", {"boxes": np.zeros((2, 6))}, r"boxes must be \[n, 4\] with n = 3, got shape \(2, 6\)"),
    ("boxes (12,)", {"boxes": np.zeros(12)}, r"boxes must be \[n, 4\] .* got shape \(12,\)"),
    ("boxes (3, 5)", {"boxes": np.zeros((3, 5))}, r"boxes .* got shape \(3, 5\)"),
    ("scores (3, 1)", {"scores": np.zeros((3, 1))}, r"scores must be \[n\] with n = 3, got shape \(3, 1\)"),
    ("scores (4,)", {"scores": np.zeros(4)}, r"scores .* got shape \(4,\)"),
    ("logits (3, 8)", {"logits": np.zeros((3, 8))}, r"logits must be \[n, 7\], got \(3, 8\)"),
    ("logits (21,)", {"logits": np.zeros(21)}, r"logits must be \[n, 7\], got \(21,\)"),
]


@pytest.fixture
def publisher(served):
    sub = VerdictSubscriber(served.service)
    det = DetectorPublisher(served.service, detector_id=41, logit_dim=D)
    assert connected(det, sub)
    return det, sub


def answered(sub: VerdictSubscriber, frame_id: int, n: int, secs: float = 10.0) -> np.ndarray:
    """The next verdict batch must be `frame_id`'s, well formed, with n verdicts; its flags."""
    with next_batch(sub, secs) as b:
        h = b.header
        assert (h.detector_id, h.frame_id, h.num_detections) == (41, frame_id, n), "a refused frame was sent"
        assert not h.batch_flags & schema.BATCH_MALFORMED
        return b.verdicts["flags"].copy()


def scorer_totals(gmmdet_bin: str, service: str) -> dict:
    out = subprocess.run(
        [gmmdet_bin, "status", "--service", service, "--json"], capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)["totals"]


def test_each_bad_frame_is_refused_naming_it_and_nothing_is_sent(publisher, served, gmmdet_bin_path):
    det, sub = publisher
    for frame_id, (what, changes, message) in enumerate(BAD):
        with pytest.raises(ValueError, match=message):
            det.publish(**{"frame_id": frame_id, **good(), **changes})
        # The good frame sent next is the next one answered: the refused one never left.
        assert det.publish(frame_id, **good()) == 1, what
        answered(sub, frame_id, 3)
    assert sub.wait(0.3) is None  # and nothing else came
    assert (sub.lost, sub.rejected_batches, sub.detector_restarts) == (0, 0, 0)
    # The scorer's own count: the good frames only, none malformed.
    totals = scorer_totals(gmmdet_bin_path, served.service)
    assert (totals["batches"], totals["detections"], totals["malformed_batches"]) == (len(BAD), 3 * len(BAD), 0)


def test_more_detections_than_the_schema_allows_are_refused(publisher):
    det, sub = publisher
    top = schema.MAX_DETECTIONS
    for n in (top + 1, 70_000):
        with pytest.raises(ValueError, match=rf"logits has {n} rows: a frame carries at most {top} detections"):
            det.publish(0, **good(n))
    # Exactly the limit is a frame like any other, scored in full.
    det.publish(0, **good(top))
    answered(sub, 0, top, secs=120)
    assert sub.wait(0.3) is None


def test_a_detector_id_outside_u64_is_refused_by_the_constructor(served):
    for bad in (-1, 2**64):
        with pytest.raises(ValueError, match=rf"detector_id must be in \[0, 2\*\*64 - 1\], got {bad}$"):
            DetectorPublisher(served.service, detector_id=bad, logit_dim=D)
    with pytest.raises(TypeError, match="detector_id must be an integer, got 1.0"):
        DetectorPublisher(served.service, detector_id=1.0, logit_dim=D)
    assert DetectorPublisher(served.service, detector_id=2**64 - 1, logit_dim=D).detector_id == 2**64 - 1


def test_what_the_wire_carries_as_given_is_still_sent(publisher):
    det, sub = publisher
    # Integer-valued float labels, uint64 labels in range, the top ids and times, non-finite
    # logits (the scorer flags those detections), an empty frame given as empty lists.
    logits = good()["logits"]
    logits[1, 2] = np.inf
    det.publish(0, **{**good(), "labels": [0.0, 1.0, 2.0], "logits": logits})
    assert (answered(sub, 0, 3) & schema.INVALID_INPUT != 0).tolist() == [False, True, False]
    det.publish(1, **{**good(), "labels": np.array([0, 1, 2**32 - 1], np.uint64)}, capture_ns=2**64 - 1)
    with next_batch(sub) as b:
        assert b.verdicts["predicted_class"].tolist() == [0, 1, 2**32 - 1]
        assert b.header.capture_ns == 2**64 - 1
    det.publish(2, [], [], [], np.zeros((0, D), np.float32))
    answered(sub, 2, 0)
    det.publish(2**64 - 1, **good())
    answered(sub, 2**64 - 1, 3)
    assert sub.rejected_batches == 0


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"boxes": np.zeros((2, 6))}, "boxes"),
        ({"scores": np.zeros(3)}, "scores"),
        ({"labels": [0, 2**40]}, "labels[1]"),
        ({"labels": [-1, 0]}, "labels[0]"),
        ({"labels": [0.5, 1]}, "labels[0]"),
        ({"logits": np.zeros(7)}, "logits"),
    ],
)
def test_a_frame_refuses_what_a_reshape_or_cast_would_change(kwargs, named):
    from gmmdet.frame import Frame

    good = {"boxes": np.zeros((2, 4)), "scores": np.zeros(2), "labels": [0, 1], "logits": np.zeros((2, 7))}
    Frame(**good)  # the good one is taken
    with pytest.raises(ValueError, match=re.escape(named)):
        Frame(**{**good, **kwargs})

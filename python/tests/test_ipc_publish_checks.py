"""`DetectorPublisher` refuses what the wire cannot carry as given, before anything is loaned:
ids and times outside u64, labels outside u32 (or not integers), boxes, scores and logits of
another shape, more detections than the schema allows. Each was sent before, wrapped or
reshaped: frame -1 arrived as 2**64 - 1, label 2**40 as class 0, (2, 6) boxes as (3, 4), 70,000
detections as an empty malformed verdict. So were bools for ids and times (an int to Python),
complex or text arrays (the imaginary part dropped, the text parsed) and finite boxes or scores
beyond float32's range (sent as infinities). Against a running `gmmdet serve`: after every
refusal the next frame the scorer answers is the good one sent after it, so the refused one never
left."""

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
    ("boxes complex", {"boxes": np.ones((3, 4), complex)}, r"boxes must be real numbers, got an array of complex128$"),
    ("scores text", {"scores": ["0.5", "0.6", "0.7"]}, r"scores must be real numbers, got an array of <U3$"),
    ("scores None", {"scores": [0.5, None, 0.7]}, r"scores\[1\] = None: not a real number$"),
    ("logits complex", {"logits": np.ones((3, D), np.complex64)}, r"logits must be real .* of complex64$"),
    ("logits text", {"logits": np.full((3, D), "1.0")}, r"logits must be real numbers, got an array of <U3$"),
    (
        "box 1e39",
        {"boxes": [[0, 0, 9, 9], [0, 0, 1e39, 9], [0, 0, 1, 1]]},
        r"boxes\[1, 2\] = 1e\+39: beyond float32's range \(at most 3\.4028235e\+38 in magnitude\)$",
    ),
    ("score -1e39", {"scores": [0.5, 0.5, -1e39]}, r"scores\[2\] = -1e\+39: beyond float32's range"),
]

# The same, refused with a TypeError: a bool is an int to Python, but no id nor time.
BAD_TYPES = [
    ("frame_id True", {"frame_id": True}, r"frame_id must be an integer, not a bool: got True$"),
    ("frame_id numpy True", {"frame_id": np.True_}, r"frame_id must be an integer, not a bool"),
    ("capture_ns True", {"capture_ns": True}, r"capture_ns must be an integer, not a bool: got True$"),
    ("capture_ns False", {"capture_ns": False}, r"capture_ns must be an integer, not a bool: got False$"),
]

REFUSED = [(ValueError, *row) for row in BAD] + [(TypeError, *row) for row in BAD_TYPES]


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
    for frame_id, (error, what, changes, message) in enumerate(REFUSED):
        with pytest.raises(error, match=message):
            det.publish(**{"frame_id": frame_id, **good(), **changes})
        # The good frame sent next is the next one answered: the refused one never left.
        assert det.publish(frame_id, **good()) == 1, what
        answered(sub, frame_id, 3)
    assert sub.wait(0.3) is None  # and nothing else came
    assert (sub.lost, sub.rejected_batches, sub.detector_restarts) == (0, 0, 0)
    # The scorer's own count: the good frames only, none malformed.
    totals = scorer_totals(gmmdet_bin_path, served.service)
    assert (totals["batches"], totals["detections"], totals["malformed_batches"]) == (len(REFUSED), 3 * len(REFUSED), 0)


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
    with pytest.raises(TypeError, match="detector_id must be an integer, not a bool: got True$"):
        DetectorPublisher(served.service, detector_id=True, logit_dim=D)
    assert DetectorPublisher(served.service, detector_id=2**64 - 1, logit_dim=D).detector_id == 2**64 - 1


def test_a_logit_dim_the_scorer_cannot_take_is_refused_by_the_constructor(served):
    # Not a positive int up to the scorer's largest D: refused before iceoryx2 is asked for a
    # publisher (True was a publisher of D = 1; 2**40 failed deep in iceoryx2).
    top = schema.MAX_DIM
    assert top == 4096  # crates/gmmdet-core/src/kernel/mod.rs's MAX_DIM
    for bad in (0, -1, top + 1, 2**40):
        with pytest.raises(ValueError, match=rf"logit_dim must be in \[1, {top}\] \(the scorer's largest\), got {bad}"):
            DetectorPublisher(served.service, logit_dim=bad)
    for bad, shown in ((True, "not a bool: got True"), (np.True_, "not a bool"), (7.0, "got 7.0"), ("7", "got '7'")):
        with pytest.raises(TypeError, match=rf"logit_dim must be an integer, {shown}"):
            DetectorPublisher(served.service, logit_dim=bad)
    assert DetectorPublisher(served.service, logit_dim=top).logit_dim == top
    assert DetectorPublisher(served.service, logit_dim=np.int64(D)).logit_dim == D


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
    # Logits beyond float32's range become infinite, and are flagged; boxes and scores at its
    # edge, bool scores, and an object array of real numbers are taken.
    logits = good()["logits"].astype(np.float64)
    logits[2, 0] = -1e39
    edge = [[0, 0, 3.4028235e38, 9], [0, 0, 9, 9], [0, 0, 1, 1]]
    det.publish(3, **{**good(), "boxes": edge, "scores": np.array([True, False, True]), "logits": logits})
    assert (answered(sub, 3, 3) & schema.INVALID_INPUT != 0).tolist() == [False, False, True]
    det.publish(4, **{**good(), "scores": np.array([0.5, 1, 2**70], dtype=object)})
    answered(sub, 4, 3)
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
        ({"boxes": np.ones((2, 4), complex)}, "boxes must be real numbers"),
        ({"scores": ["1", "0"]}, "scores must be real numbers"),
        ({"scores": [1e39, 0]}, "scores[0] = 1e+39: beyond float32's range"),
        ({"boxes": [[0, 0, 1, 1], [0, 0, 1, -1e39]]}, "boxes[1, 3] = -1e+39: beyond float32's range"),
        ({"logits": np.ones((2, 7), complex)}, "logits must be real numbers"),
        ({"logits": np.full((2, 7), "0")}, "logits must be real numbers"),
    ],
)
def test_a_frame_refuses_what_a_reshape_or_cast_would_change(kwargs, named):
    from gmmdet.frame import Frame

    good = {"boxes": np.zeros((2, 4)), "scores": np.zeros(2), "labels": [0, 1], "logits": np.zeros((2, 7))}
    Frame(**good)  # the good one is taken
    with pytest.raises(ValueError, match=re.escape(named)):
        Frame(**{**good, **kwargs})


def test_a_frame_takes_logits_beyond_float32_as_infinities():
    # The scorer flags those detections INVALID_INPUT (documented): they are not refused.
    from gmmdet.frame import Frame

    f = Frame(np.zeros((2, 4)), [0.5, 0.5], [0, 1], [[1e39, 0], [0, -1e39]])
    assert f.logits.dtype == np.float32 and f.logits.tolist() == [[np.inf, 0], [0, -np.inf]]

"""A wrapped torchvision detector end to end: its logits streamed to a running `gmmdet serve`,
and its detections exported, associated and fitted with the gmmdet command (docs/pytorch.md's
"Fitting a model from your own detector" sequence)."""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from sklearn.mixture import GaussianMixture

from gmmdet import model_file
from gmmdet.frame import Frame
from gmmdet.ipc import VerdictSubscriber
from gmmdet.schema import Head

from support import connected

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "python"
sys.path.insert(0, str(EXAMPLES))
from _common import build_detector, image_files, read_image  # noqa: E402

ARGS = [
    "--arch",
    "fasterrcnn_resnet50_fpn_v2",
    "--num-classes",
    "4",
    "--score-thresh",
    "0.0",
    "--min-size",
    "224",
    "--max-size",
    "224",
]


def scene(rng, h, w):
    """Coloured rectangles on a plain background: regions a detector's features tell apart."""
    img = np.zeros((h, w, 3)) + rng.uniform(0, 1, 3)
    for _ in range(12):
        x, y = rng.integers(0, w - 20), rng.integers(0, h - 20)
        img[y : y + rng.integers(10, 80), x : x + rng.integers(10, 80)] = rng.uniform(0, 1, 3)
    return (np.clip(img + rng.normal(0, 0.05, img.shape), 0, 1) * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Three PNG images on disk, a checkpoint, and the wrapped detector's frames on them."""
    d = tmp_path_factory.mktemp("images")
    rng = np.random.default_rng(5)
    for i in range(3):
        Image.fromarray(scene(rng, 160 + 20 * i, 200)).save(d / f"im{i}.png")
    # A random head's logits barely differ between proposals; a wider one spreads them, as a
    # trained head's do (the checkpoint path of the scripts is tested on the way).
    a = argparse.Namespace(
        arch="fasterrcnn_resnet50_fpn_v2",
        num_classes=4,
        checkpoint=None,
        score_thresh=0.0,
        min_size=224,
        max_size=224,
        seed=3,
    )
    model = build_detector(a).model
    torch.nn.init.normal_(model.roi_heads.box_predictor.cls_score.weight, std=0.03)
    ckpt = d.parent / "detector.pt"
    torch.save(model.state_dict(), ckpt)
    det = build_detector(argparse.Namespace(**{**vars(a), "checkpoint": str(ckpt), "seed": 99}))
    with torch.no_grad():
        frames = [det.frame(det([read_image(p)])[0]) for p in image_files(str(d))]
    return d, det, frames, ["--checkpoint", str(ckpt), *ARGS]


@pytest.fixture(scope="module")
def model(run, tmp_path_factory):
    """A model of the detector's logit dimension (any GMMs do to check verdicts), its threshold
    at the median so that both verdicts occur."""
    _, det, frames, _ = run
    x = np.concatenate([f.logits for f in frames]).astype(np.float64)
    gmms = [GaussianMixture(2, covariance_type="full", random_state=i).fit(x[i::3]) for i in range(det.known_classes)]
    path = str(tmp_path_factory.mktemp("model") / "tv.safetensors")
    model_file.save_sklearn(path, gmms, head=Head.SOFTMAX)
    best = model_file.score_samples(model_file.load(path), x).max(1)
    thr = float(np.median(best))
    model_file.save_sklearn(path, gmms, head=Head.SOFTMAX, threshold=thr)
    return path, model_file.load(path), thr


@pytest.fixture
def served(serve, model):
    """`gmmdet serve` on this module's model (in place of conftest's on the scikit-learn one)."""
    return serve(model[0])


def test_wrapped_detector_streams_to_serve(run, model, served):
    _, det, frames, _ = run
    _, m, thr = model
    sub = VerdictSubscriber(served.service)
    pub = det.publisher(served.service, detector_id=9)
    assert pub.head is Head.SOFTMAX
    assert connected(pub, sub)
    end = time.monotonic() + 10
    accepted = 0
    for frame_id, f in enumerate(frames):
        assert pub.publish_frame(frame_id, f) == 1
        b = None
        while b is None and time.monotonic() < end + 10:
            b = sub.wait(0.05)
        assert b is not None, "no verdict"
        with b:
            h, v = b.header, b.verdicts
            assert (h.detector_id, h.frame_id, h.num_detections, h.num_classes, h.batch_flags) == (
                9,
                frame_id,
                len(f),
                3,
                0,
            )
            want = model_file.score_samples(m, f.logits.astype(np.float64))
            np.testing.assert_allclose(v["max_log_likelihood"], want.max(1), rtol=1e-5, atol=1e-3)
            np.testing.assert_allclose(b.per_class, want, rtol=1e-5, atol=1e-3)
            np.testing.assert_array_equal(v["predicted_class"], f.labels)
            clear = np.abs(want.max(1) - thr) > 1e-2
            np.testing.assert_array_equal(b.accept[clear], (want.max(1) >= thr)[clear])
            accepted += int(b.accept.sum())
    assert 0 < accepted < sum(map(len, frames))
    assert sub.lost == 0
    sigmoid = Frame(frames[0].boxes, frames[0].scores, frames[0].labels, frames[0].logits, head=Head.SIGMOID)
    with pytest.raises(ValueError, match="frame head 1"):
        pub.publish_frame(99, sigmoid)


def test_stream_example_script(run, model, served):
    d, det, frames, args = run
    _, m, thr = model
    out = subprocess.run(
        [
            sys.executable,
            str(EXAMPLES / "torchvision_stream.py"),
            "--images",
            str(d),
            "--service",
            served.service,
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert lines[0].startswith("fasterrcnn_resnet50_fpn_v2: head softmax, logit_dim 4, 3 known classes")
    summary = json.loads(lines[-1])
    best = [model_file.score_samples(m, f.logits.astype(np.float64)).max(1) for f in frames]
    assert summary["frames"] == 3 and summary["lost"] == 0 and summary["invalid"] == 0
    assert summary["detections"] == sum(map(len, frames))
    want_acc = sum(int((b >= thr).sum()) for b in best)
    assert abs(summary["accepted"] - want_acc) <= sum(int((np.abs(b - thr) <= 1e-2).sum()) for b in best)
    assert len(lines) == 1 + 3 + 1


def test_stream_example_without_a_scorer_says_so(run):
    d, _, _, args = run
    out = subprocess.run(
        [
            sys.executable,
            str(EXAMPLES / "torchvision_stream.py"),
            "--images",
            str(d),
            "--service",
            f"gmmdet-none-{os.getpid()}",
            "--timeout",
            "0.5",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "no gmmdet serve" in out.stderr


def test_export_associate_fit(run, tmp_path, gmmdet_bin_path):
    d, det, frames, args = run
    # Ground truth from the detector's own boxes, so that the association's answer is known: per
    # image, its 12 top-scoring detections as known objects (their labels), and one more box as an
    # object of the unknown fourth category.
    cats = [{"id": 11, "name": "a"}, {"id": 12, "name": "b"}, {"id": 13, "name": "c"}, {"id": 20, "name": "unknown"}]
    images, anns = [], []
    files = image_files(str(d))
    for i, (p, f) in enumerate(zip(files, frames, strict=True)):
        images.append({"id": 100 + i, "file_name": p.name, "width": 200, "height": 160 + 20 * i})
        order = np.argsort(-f.scores, kind="stable")
        for j, r in enumerate(order[:13]):
            x1, y1, x2, y2 = f.boxes[r].tolist()
            cat = 20 if j == 12 else cats[int(f.labels[r])]["id"]
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": 100 + i,
                    "category_id": cat,
                    "bbox": [x1, y1, x2 - x1, y2 - y1],
                    "area": (x2 - x1) * (y2 - y1),
                    "iscrowd": 0,
                }
            )
    gt = tmp_path / "gt.json"
    gt.write_text(json.dumps({"images": images, "annotations": anns, "categories": cats}))

    dets = tmp_path / "dets.json"
    out = subprocess.run(
        [
            sys.executable,
            str(EXAMPLES / "torchvision_export.py"),
            "--gt",
            str(gt),
            "--image-dir",
            str(d),
            "--known",
            "3",
            "--out",
            str(dets),
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["detections"] == sum(map(len, frames))
    exported = json.loads(dets.read_text())
    assert {e["category_id"] for e in exported} <= {11, 12, 13}
    np.testing.assert_array_equal(
        np.array([e["logits"] for e in exported], dtype=np.float32), np.concatenate([f.logits for f in frames])
    )
    assert not (tmp_path / "dets.json.partial").exists()

    ev = tmp_path / "eval.json"
    subprocess.run(
        [
            gmmdet_bin_path,
            "associate",
            "--gt",
            str(gt),
            "--detections",
            str(dets),
            "--known",
            "3",
            "--mode",
            "eval",
            "--score-thresh",
            "0",
            "--out",
            str(ev),
        ],
        check=True,
        capture_output=True,
    )
    types = np.array(json.loads(ev.read_text())["type"])
    assert int(((types == 0) | (types == 1)).sum()) == 3 * 12  # every known object matched once
    assert int((types == 2).sum()) >= 3  # at least the unknown objects' own detections

    tr, model = tmp_path / "train.json", tmp_path / "own.safetensors"
    subprocess.run(
        [
            gmmdet_bin_path,
            "associate",
            "--gt",
            str(gt),
            "--detections",
            str(dets),
            "--known",
            "3",
            "--mode",
            "train",
            "--score-thresh",
            "0",
            "--out",
            str(tr),
        ],
        check=True,
        capture_output=True,
    )
    train = json.loads(tr.read_text())
    assert len(train["labels"]) == int((types == 0).sum())
    fit = subprocess.run(
        [gmmdet_bin_path, "fit", "--train", str(tr), "--components", "1", "--conf-thresh", "0", "--out", str(model)],
        capture_output=True,
        text=True,
    )
    assert fit.returncode == 0, fit.stderr
    m = model_file.load(str(model))
    assert (m["meta"]["dim"], m["meta"]["head"], m["meta"]["components"]) == (det.logit_dim, Head.SOFTMAX, 1)
    fitted = [i for i, g in enumerate(m["gmms"]) if g is not None]
    assert fitted and set(fitted) <= set(np.array(train["labels"]).tolist())
    assert np.isfinite(model_file.score_samples(m, frames[0].logits)[:, fitted]).all()

"""LogitDetector on randomly initialised torchvision models (no weights download): the same
detections as the plain model, logits of the documented shape that give back the scores."""

import copy

import numpy as np
import pytest
import torch
from torchvision.models import detection as tvd

from gmmdet.schema import Head
from gmmdet.torchvision_logits import LogitDetector

SMALL = dict(weights=None, weights_backbone=None, min_size=224, max_size=224)
# Random heads score low: thresholds at 0 so every head yields a full set of detections.
MODELS = {
    "fasterrcnn_mobilenet_v3_large_fpn": lambda c: tvd.fasterrcnn_mobilenet_v3_large_fpn(
        num_classes=c, box_score_thresh=0.0, **SMALL
    ),
    "maskrcnn_resnet50_fpn": lambda c: tvd.maskrcnn_resnet50_fpn(num_classes=c, box_score_thresh=0.0, **SMALL),
    "retinanet_resnet50_fpn": lambda c: tvd.retinanet_resnet50_fpn(num_classes=c, score_thresh=0.0, **SMALL),
    "fcos_resnet50_fpn": lambda c: tvd.fcos_resnet50_fpn(num_classes=c, score_thresh=0.0, **SMALL),
}


def images(seed):
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(3, 200, 260, generator=g), torch.rand(3, 180, 150, generator=g)]


@pytest.mark.parametrize("name", MODELS)
def test_same_detections_with_logits_that_give_the_scores(name):
    torch.manual_seed(0)
    c = 6
    model = MODELS[name](c).eval()
    plain = copy.deepcopy(model)
    det = LogitDetector(model)
    imgs = images(1)
    with torch.no_grad():
        want = plain(imgs)
        got = det(imgs)
    softmax = name.startswith(("faster", "mask"))
    for w, g in zip(want, got, strict=True):
        assert len(w["boxes"]) > 10
        for key in w:
            assert torch.equal(w[key], g[key]), key
        n = len(g["boxes"])
        assert g["logits"].shape == (n, c)
        np.testing.assert_allclose(det.expected_scores(g).numpy(), g["scores"].numpy(), rtol=1e-5, atol=1e-7)
        if name.startswith("fcos"):
            assert g["centerness"].shape == (n,)
        # Each logit row is one the head really produced: recompute the score a second way.
        if softmax:
            assert torch.allclose(torch.softmax(g["logits"], 1)[torch.arange(n), g["labels"]], g["scores"], atol=1e-6)
    # the model is left as it was
    assert "postprocess_detections" not in vars(model) and "postprocess_detections" not in vars(
        model.roi_heads if softmax else model
    )
    with torch.no_grad():
        again = model(imgs)
    assert all(torch.equal(a["boxes"], w["boxes"]) and "logits" not in a for a, w in zip(again, want, strict=True))

    # gmmdet's layout
    f = det.frame(got[0])
    assert f.head is det.head is (Head.SOFTMAX if softmax else Head.SIGMOID)
    assert det.logit_dim == (c if softmax else c - 1) == f.logits.shape[1]
    assert det.known_classes == c - 1
    lg, lab = got[0]["logits"].numpy(), got[0]["labels"].numpy()
    kept = lab != 0
    np.testing.assert_array_equal(f.labels, lab[kept] - 1)
    np.testing.assert_array_equal(f.logits[:, : c - 1], lg[kept, 1:])
    if softmax:
        np.testing.assert_array_equal(f.logits[:, c - 1], lg[kept, 0])  # background last
        assert kept.all()
    np.testing.assert_array_equal(f.boxes, got[0]["boxes"].numpy()[kept])
    np.testing.assert_array_equal(f.scores, got[0]["scores"].numpy()[kept])


def test_detector_without_background_column():
    torch.manual_seed(0)
    model = tvd.retinanet_resnet50_fpn(num_classes=4, score_thresh=0.0, **SMALL).eval()
    det = LogitDetector(model, background_index=None)
    with torch.no_grad():
        out = det(images(2))
    f = det.frame(out[0])
    assert det.logit_dim == 4 == det.known_classes
    np.testing.assert_array_equal(f.logits, out[0]["logits"].numpy())
    np.testing.assert_array_equal(f.labels, out[0]["labels"].numpy())


def test_refusals():
    with pytest.raises(TypeError, match="not a torchvision"):
        LogitDetector(torch.nn.Linear(2, 2))
    model = MODELS["fasterrcnn_mobilenet_v3_large_fpn"](3)
    with pytest.raises(ValueError, match="background_index cannot be None"):
        LogitDetector(model, background_index=None)
    with pytest.raises(ValueError, match="outside"):
        LogitDetector(model, background_index=3)
    det = LogitDetector(model.train())
    with pytest.raises(RuntimeError, match="call .eval"):
        det(images(3))

"""Anchor losses against an independent numpy implementation, gradcheck, and the two stacks'
hooks (torchvision's Faster R-CNN loss, mmdetection's registry)."""

import sys
import types

import numpy as np
import pytest
import torch

from gmmdet import anchor_loss as al

A, LAM = 5.0, 0.1


# ---- numpy reference: written from docs/method.md and torchvision's focal-loss formula ----


def np_anchor_dist(x, y, a=A):
    c = np.full_like(x, -a)
    c[np.arange(len(y)), y] = a
    diff = x - c
    return np.sqrt((diff**2).sum(1)), diff


def np_softmax_anchor(x, y, w, fg, lam=LAM, a=A):
    """Loss and analytic gradient of sum(w ce)/sum(w) + lam sum_fg(w d)/sum_fg(w)."""
    m = x.max(1, keepdims=True)
    lse = (m + np.log(np.exp(x - m).sum(1, keepdims=True)))[:, 0]
    ce = lse - x[np.arange(len(y)), y]
    d, diff = np_anchor_dist(x, y, a)
    wf = w * fg
    nf = wf.sum()
    loss = (w * ce).sum() / w.sum() + (lam * (wf * d).sum() / nf if nf > 0 else 0.0)
    p = np.exp(x - lse[:, None])
    onehot = np.eye(x.shape[1])[y]
    grad = (w / w.sum())[:, None] * (p - onehot)
    if nf > 0:
        grad += lam * (wf / nf)[:, None] * diff / d[:, None]
    return loss, grad, ce, d


def np_focal(x, t, alpha=0.25, gamma=2.0):
    p = 1 / (1 + np.exp(-x))
    ce = np.maximum(x, 0) - x * t + np.log1p(np.exp(-np.abs(x)))
    p_t = p * t + (1 - p) * (1 - t)
    return (alpha * t + (1 - alpha) * (1 - t)) * ce * (1 - p_t) ** gamma


def np_focal_anchor(x, y, w, lam=LAM, a=A):
    n, c = x.shape
    fg = y < c
    t = np.zeros_like(x)
    t[np.arange(n)[fg], y[fg]] = 1
    focal = np_focal(x, t).sum(1)
    d, _ = np_anchor_dist(x, np.where(fg, y, 0), a)
    wf = w * fg
    nf = wf.sum()
    return (w * focal).sum() / max(nf, 1.0) + (lam * (wf * d).sum() / nf if nf > 0 else 0.0)


def numeric_grad(f, x, h=1e-6):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        g[idx] = (f(xp) - f(xm)) / (2 * h)
    return g


def batch(seed, n=40, c=6, bg=True):
    rng = np.random.default_rng(seed)
    y = rng.integers(0, c, n)
    x = rng.normal(0, 3, (n, c))
    x[np.arange(n), y] += 4
    w = rng.uniform(0.2, 2.0, n)
    return x, y, w


# ---- softmax heads ----


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_softmax_value_and_gradient_match_numpy(seed):
    x, y, w = batch(seed)
    c = x.shape[1]
    fg = (y != c - 1).astype(float)  # background last
    want, want_grad, ce, d = np_softmax_anchor(x, y, w, fg)
    xt = torch.tensor(x, requires_grad=True)
    got = al.softmax_anchor_loss(xt, torch.tensor(y), weight=torch.tensor(w))
    got.backward()
    assert got.item() == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(xt.grad.numpy(), want_grad, rtol=1e-9, atol=1e-12)
    # 'sum' and 'none' with the same pieces
    s = al.softmax_anchor_loss(torch.tensor(x), torch.tensor(y), weight=torch.tensor(w), reduction="sum")
    assert s.item() == pytest.approx((w * ce).sum() + LAM * (w * fg * d).sum(), rel=1e-12)
    per = al.softmax_anchor_loss(torch.tensor(x), torch.tensor(y), weight=torch.tensor(w), reduction="none")
    np.testing.assert_allclose(per.numpy(), w * (ce + LAM * fg * d), rtol=1e-12)


def test_softmax_unweighted_mean_is_torch_cross_entropy_plus_anchor_mean():
    x, y, _ = batch(3)
    xt, yt = torch.tensor(x), torch.tensor(y)
    fg = y != x.shape[1] - 1
    d, _ = np_anchor_dist(x, y)
    want = torch.nn.functional.cross_entropy(xt, yt).item() + LAM * d[fg].mean()
    assert al.softmax_anchor_loss(xt, yt).item() == pytest.approx(want, rel=1e-12)


def test_background_first_is_background_last_with_columns_moved():
    x, y, w = batch(4)
    c = x.shape[1]
    last = al.softmax_anchor_loss(torch.tensor(x), torch.tensor(y), weight=torch.tensor(w))
    # torchvision's layout: background at column 0, classes shifted up by one
    x0 = np.concatenate([x[:, -1:], x[:, :-1]], axis=1)
    y0 = np.where(y == c - 1, 0, y + 1)
    first = al.softmax_anchor_loss(torch.tensor(x0), torch.tensor(y0), weight=torch.tensor(w), background_index=0)
    assert first.item() == pytest.approx(last.item(), rel=1e-12)


def test_plain_classifier_has_every_sample_foreground():
    x, y, w = batch(5)
    want, want_grad, _, _ = np_softmax_anchor(x, y, w, np.ones(len(y)))
    xt = torch.tensor(x, requires_grad=True)
    got = al.softmax_anchor_loss(xt, torch.tensor(y), weight=torch.tensor(w), background_index=None)
    got.backward()
    assert got.item() == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(xt.grad.numpy(), want_grad, rtol=1e-9, atol=1e-12)


def test_only_background_gives_plain_cross_entropy_and_finite_gradients():
    x, _, _ = batch(6)
    y = np.full(len(x), x.shape[1] - 1)
    xt = torch.tensor(x, requires_grad=True)
    got = al.softmax_anchor_loss(xt, torch.tensor(y))
    got.backward()
    assert got.item() == pytest.approx(torch.nn.functional.cross_entropy(torch.tensor(x), torch.tensor(y)).item())
    assert torch.isfinite(xt.grad).all()


def test_mmdet_avg_factor_divides_the_classification_part_only():
    x, y, w = batch(7)
    fg = (y != x.shape[1] - 1).astype(float)
    _, _, ce, d = np_softmax_anchor(x, y, w, fg)
    got = al.softmax_anchor_loss(torch.tensor(x), torch.tensor(y), weight=torch.tensor(w), avg_factor=13.0)
    want = (w * ce).sum() / 13.0 + LAM * (w * fg * d).sum() / (w * fg).sum()
    assert got.item() == pytest.approx(want, rel=1e-12)


# ---- sigmoid heads ----


@pytest.mark.parametrize("seed", [0, 1])
def test_focal_value_and_gradient_match_numpy(seed):
    rng = np.random.default_rng(seed)
    n, c = 30, 5
    x = rng.normal(-2, 2.5, (n, c))
    y = rng.integers(0, c + 1, n)  # c = background
    y[:3] = c
    w = rng.uniform(0.2, 2.0, n)
    xt = torch.tensor(x, requires_grad=True)
    got = al.sigmoid_focal_anchor_loss(xt, torch.tensor(y), weight=torch.tensor(w))
    got.backward()
    assert got.item() == pytest.approx(np_focal_anchor(x, y, w), rel=1e-12)
    want_grad = numeric_grad(lambda v: np_focal_anchor(v, y, w), x)
    np.testing.assert_allclose(xt.grad.numpy(), want_grad, rtol=1e-6, atol=1e-8)


def test_focal_part_is_torchvisions_sigmoid_focal_loss():
    from torchvision.ops import sigmoid_focal_loss

    x, _, _ = batch(8, c=5)
    y = np.random.default_rng(8).integers(0, 6, len(x))
    t = torch.nn.functional.one_hot(torch.tensor(y), 6)[:, :5].double()
    n_fg = int((y < 5).sum())
    want = sigmoid_focal_loss(torch.tensor(x), t, reduction="sum").item() / n_fg
    got = al.sigmoid_focal_anchor_loss(torch.tensor(x), torch.tensor(y), lam=0.0)
    assert got.item() == pytest.approx(want, rel=1e-12)


def test_focal_refuses_labels_out_of_range():
    with pytest.raises(ValueError, match="labels must be in 0..4"):
        al.sigmoid_focal_anchor_loss(torch.zeros(2, 4), torch.tensor([0, 5]))


# ---- both ----


def test_gradcheck():
    x, y, w = batch(9, n=8, c=4)
    xt = torch.tensor(x, requires_grad=True)
    wt = torch.tensor(w)
    assert torch.autograd.gradcheck(lambda v: al.softmax_anchor_loss(v, torch.tensor(y), weight=wt), (xt,))
    yf = torch.tensor(np.where(y == 3, 4, y))  # sigmoid: 4 logits, 4 = background
    assert torch.autograd.gradcheck(lambda v: al.sigmoid_focal_anchor_loss(v, yf, weight=wt), (xt,))
    assert torch.autograd.gradcheck(lambda v: al.anchor_loss(v, torch.tensor(y), weight=wt), (xt,))


def test_modules_equal_functional_forms():
    x, y, w = batch(10)
    xt, yt, wt = torch.tensor(x), torch.tensor(y), torch.tensor(w)
    for red in ("mean", "sum", "none"):
        assert torch.equal(
            al.SoftmaxAnchorLoss(lam=0.05, reduction=red)(xt, yt, wt),
            al.softmax_anchor_loss(xt, yt, lam=0.05, weight=wt, reduction=red),
        )
        yf = torch.where(yt == 5, 6, yt)
        assert torch.equal(
            al.FocalAnchorLoss(magnitude=3.0, reduction=red)(xt, yf, wt),
            al.sigmoid_focal_anchor_loss(xt, yf, magnitude=3.0, weight=wt, reduction=red),
        )
        assert torch.equal(
            al.AnchorLoss(reduction=red)(xt, yt, None, wt), al.anchor_loss(xt, yt, weight=wt, reduction=red)
        )


def test_anchor_points_and_distances():
    c = al.anchor_points(3, 2.0)
    assert c.tolist() == [[2, -2, -2], [-2, 2, -2], [-2, -2, 2]]
    d = al.anchor_distances(torch.tensor([[2.0, -2, -2], [0.0, 0, 0]]), torch.tensor([0, 2]), 2.0)
    assert d.tolist() == pytest.approx([0.0, np.sqrt(12.0)])


def test_no_device_is_assumed():
    # The meta device has no memory: any tensor made on a fixed device inside would fail to mix.
    x = torch.empty(5, 4, device="meta")
    y = torch.zeros(5, dtype=torch.long, device="meta")
    w = torch.empty(5, device="meta")
    assert al.softmax_anchor_loss(x, y, weight=w).device.type == "meta"
    assert al.anchor_loss(x, y, weight=w).device.type == "meta"
    # ... and the dtype is the logits' own
    assert (
        al.softmax_anchor_loss(torch.zeros(3, 4, dtype=torch.float16).float(), torch.tensor([0, 1, 3])).dtype
        == torch.float32
    )
    assert (
        al.sigmoid_focal_anchor_loss(torch.zeros(3, 4, dtype=torch.float64), torch.tensor([0, 4, 3])).dtype
        == torch.float64
    )


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="reduction"):
        al.softmax_anchor_loss(torch.zeros(2, 3), torch.tensor([0, 1]), reduction="avg")
    with pytest.raises(ValueError, match="labels"):
        al.softmax_anchor_loss(torch.zeros(2, 3), torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="weight"):
        al.softmax_anchor_loss(torch.zeros(2, 3), torch.tensor([0, 1]), weight=torch.ones(3))


# ---- torchvision's Faster R-CNN ----


def test_torchvision_fastrcnn_drop_in():
    from torchvision.models.detection import fasterrcnn_mobilenet_v3_large_fpn, roi_heads

    from gmmdet.torchvision_loss import fastrcnn_anchor_loss

    torch.manual_seed(0)
    model = fasterrcnn_mobilenet_v3_large_fpn(
        weights=None, weights_backbone=None, num_classes=4, min_size=160, max_size=160
    ).train()
    images = [torch.rand(3, 160, 160), torch.rand(3, 120, 160)]
    targets = [
        {"boxes": torch.tensor([[10.0, 10, 80, 90], [50, 40, 150, 150]]), "labels": torch.tensor([1, 3])},
        {"boxes": torch.tensor([[20.0, 30, 100, 110]]), "labels": torch.tensor([2])},
    ]
    seen = {}
    original = roi_heads.fastrcnn_loss

    def spy(class_logits, box_regression, labels, regression_targets):
        seen["logits"], seen["labels"] = class_logits.detach().double(), torch.cat(labels)
        return original(class_logits, box_regression, labels, regression_targets)

    torch.manual_seed(1)
    plain = model(images, targets)
    with fastrcnn_anchor_loss(lam=0.1):
        patched = roi_heads.fastrcnn_loss
        roi_heads.fastrcnn_loss = lambda *a: (spy(*a), patched(*a))[1]
        torch.manual_seed(1)
        anchored = model(images, targets)
        roi_heads.fastrcnn_loss = patched
    assert roi_heads.fastrcnn_loss is original  # restored
    x, y = seen["logits"].numpy(), seen["labels"].numpy()
    assert (y == 0).any() and (y > 0).any()  # proposals of both kinds were sampled
    d, _ = np_anchor_dist(x, y)
    want = plain["loss_classifier"].item() + 0.1 * d[y != 0].mean()
    assert anchored["loss_classifier"].item() == pytest.approx(want, rel=1e-5)
    assert anchored["loss_box_reg"].item() == pytest.approx(plain["loss_box_reg"].item(), rel=1e-6)
    anchored["loss_classifier"].backward()  # trains


@pytest.mark.parametrize("drop_in", ["fastrcnn", "fcos"])
def test_torchvision_drop_in_restores_on_error(drop_in):
    from torchvision.models.detection import roi_heads
    from torchvision.models.detection.fcos import FCOSHead

    from gmmdet.torchvision_loss import fastrcnn_anchor_loss, fcos_anchor_loss

    owner, name, swap = {
        "fastrcnn": (roi_heads, "fastrcnn_loss", fastrcnn_anchor_loss),
        "fcos": (FCOSHead, "compute_loss", fcos_anchor_loss),
    }[drop_in]
    original = getattr(owner, name)
    with pytest.raises(RuntimeError):
        with swap():
            assert getattr(owner, name) is not original
            raise RuntimeError("boom")
    assert getattr(owner, name) is original


def _small_fcos(num_classes):
    from torch import nn
    from torchvision.models.detection import FCOS
    from torchvision.models.detection.anchor_utils import AnchorGenerator

    backbone = nn.Sequential(nn.Conv2d(3, 32, 3, 4, 1), nn.ReLU(), nn.Conv2d(32, 32, 3, 2, 1))
    backbone.out_channels = 32
    return FCOS(
        backbone, num_classes, min_size=96, max_size=96, anchor_generator=AnchorGenerator(((8,),), ((1.0,),))
    ).train()


FCOS_TARGETS = [
    {"boxes": torch.tensor([[10.0, 10, 50, 60], [40, 30, 90, 90]]), "labels": torch.tensor([1, 3])},
    {"boxes": torch.tensor([[20.0, 20, 70, 80]]), "labels": torch.tensor([2])},
]


@pytest.mark.parametrize("background_index", [0, None])
def test_torchvision_fcos_drop_in(background_index):
    from torchvision.models.detection.fcos import FCOSHead

    from gmmdet.torchvision_loss import fcos_anchor_loss

    torch.manual_seed(0)
    num_classes = 4
    model = _small_fcos(num_classes)
    images = [torch.rand(3, 96, 96), torch.rand(3, 96, 96)]
    targets = FCOS_TARGETS if background_index == 0 else [{**t, "labels": t["labels"] - 1} for t in FCOS_TARGETS]
    seen = {}
    original = FCOSHead.compute_loss

    def spy(head, targets, head_outputs, anchors, matched_idxs):
        seen["logits"] = head_outputs["cls_logits"].detach().double()
        seen["matched"] = [m.clone() for m in matched_idxs]
        return original(head, targets, head_outputs, anchors, matched_idxs)

    FCOSHead.compute_loss = spy
    try:
        plain = model(images, targets)
        with fcos_anchor_loss(lam=0.1, background_index=background_index):
            assert FCOSHead.compute_loss is not spy
            anchored = model(images, targets)
    finally:
        FCOSHead.compute_loss = original
    # Independently: the foreground locations' rows, the background column left out.
    rows, labels = [], []
    for logits, t, m in zip(seen["logits"].numpy(), targets, seen["matched"], strict=True):
        fg = (m >= 0).numpy()
        rows.append(logits[fg])
        labels.append(t["labels"].numpy()[m.numpy()[fg]])
    x, y = np.concatenate(rows), np.concatenate(labels)
    assert len(y) > 0
    if background_index == 0:
        x, y = x[:, 1:], y - 1
    d, _ = np_anchor_dist(x, y)
    want = plain["classification"].item() + 0.1 * d.mean()
    assert anchored["classification"].item() == pytest.approx(want, rel=1e-5)
    for k in ("bbox_regression", "bbox_ctrness"):
        assert anchored[k].item() == pytest.approx(plain[k].item(), rel=1e-6)
    anchored["classification"].backward()  # trains


def test_torchvision_fcos_drop_in_needs_no_foreground():
    from gmmdet.torchvision_loss import fcos_anchor_loss

    # Images without objects: no foreground location, the anchor term is 0, the loss finite.
    torch.manual_seed(0)
    model = _small_fcos(4)
    image = [torch.rand(3, 96, 96)]
    empty = [{"boxes": torch.zeros((0, 4)), "labels": torch.zeros((0,), dtype=torch.int64)}]
    plain = model(image, empty)
    with fcos_anchor_loss():
        losses = model(image, empty)
    assert torch.isfinite(losses["classification"])
    assert losses["classification"].item() == plain["classification"].item()
    losses["classification"].backward()


# ---- mmdetection's registry ----


class StandInRegistry:
    """The part of mmengine's / mmcv's Registry that registration uses."""

    def __init__(self):
        self.modules = {}

    def register_module(self, name=None, force=False, module=None):
        key = name or module.__name__
        if key in self.modules and not force:
            raise KeyError(f"{key} is already registered")
        self.modules[key] = module
        return module

    def build(self, cfg):
        cfg = dict(cfg)
        return self.modules[cfg.pop("type")](**cfg)


def test_mmdet_registration_and_loss_call(monkeypatch):
    import importlib

    registry = StandInRegistry()
    mmdet = types.ModuleType("mmdet")
    mmdet_registry = types.ModuleType("mmdet.registry")
    mmdet_registry.MODELS = registry
    monkeypatch.setitem(sys.modules, "mmdet", mmdet)
    monkeypatch.setitem(sys.modules, "mmdet.registry", mmdet_registry)
    import gmmdet.mmdet_loss as ml

    ml = importlib.reload(ml)  # the import-time registration, as custom_imports does it
    assert ml.REGISTERED and set(registry.modules) == {"CrossEntropyAnchorLoss", "FocalAnchorLoss"}
    assert ml.register()  # twice is fine

    x, y, w = batch(11)
    xt, yt, wt = torch.tensor(x), torch.tensor(y), torch.tensor(w)
    ce = registry.build(dict(type="CrossEntropyAnchorLoss", lam=0.1, loss_weight=2.0, use_sigmoid=False))
    got = ce(xt, yt, wt, avg_factor=17.0)
    assert got.item() == pytest.approx(2.0 * al.softmax_anchor_loss(xt, yt, weight=wt, avg_factor=17.0).item())
    assert ce(xt, yt, wt, reduction_override="none").shape == (len(x),)
    focal = registry.build(dict(type="FocalAnchorLoss", lam=0.05, gamma=2.0, alpha=0.25))
    yf = torch.where(yt == 5, 6, yt)
    assert focal(xt, yf, wt, avg_factor=9.0).item() == pytest.approx(
        al.sigmoid_focal_anchor_loss(xt, yf, lam=0.05, weight=wt, avg_factor=9.0).item()
    )
    with pytest.raises(ValueError, match="class_weight"):
        registry.build(dict(type="CrossEntropyAnchorLoss", class_weight=[1.0, 2.0]))


def test_mmdet_absent_registers_nothing():
    import gmmdet.mmdet_loss as ml

    if ml.mmdet_registry() is None:
        assert ml.register() is False
    assert ml.register(StandInRegistry()) is True

"""Anchor loss (GMM-Det, after Miller et al.'s Class Anchor Clustering) for PyTorch detectors.

A detection of known class y is pulled towards the fixed anchor point c_y: +magnitude in
dimension y, -magnitude in every other dimension (the background dimension included, for
softmax heads). The term is the Euclidean distance ||l - c_y||_2 (not squared), averaged over
foreground samples only, and added with weight `lam` to the head's usual classification loss:

    softmax heads (Faster R-CNN):    cross-entropy over N + 1 logits + lam * anchor term
    sigmoid heads (RetinaNet, FCOS): focal loss over N logits      + lam * anchor term

Defaults are the paper's: magnitude 5, lam 0.1 (0.05 worked better on COCO). Nothing here picks
a device: every tensor is made where the logits live.

Reductions, with optional per-sample weights w (None = all ones):
- 'mean': softmax: sum(w * ce) / sum(w) + lam * sum_fg(w * d) / sum_fg(w); sigmoid: the focal
  sum is divided by sum_fg(w), RetinaNet's "number of foreground anchors" normaliser, and the
  anchor term is the same foreground mean. With no foreground sample the anchor term is 0 (and
  the focal normaliser 1).
- 'sum': sum(w * cls) + lam * sum_fg(w * d).
- 'none': per sample, w * (cls + lam * d * is_foreground).
`avg_factor` (mmdetection's) replaces the classification part's 'mean' denominator; the anchor
term stays the foreground mean.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

MAGNITUDE = 5.0
LAMBDA = 0.1
_REDUCTIONS = ("mean", "sum", "none")


def anchor_points(
    num_logits: int,
    magnitude: float = MAGNITUDE,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Row y is c_y: +magnitude at y, -magnitude elsewhere; shape [num_logits, num_logits]."""
    eye = torch.eye(num_logits, device=device, dtype=dtype)
    return magnitude * (2.0 * eye - 1.0)


def anchor_distances(logits: Tensor, labels: Tensor, magnitude: float = MAGNITUDE) -> Tensor:
    """||l_i - c_{y_i}||_2 for every row; `labels` must index columns of `logits`."""
    _check_rows(logits, labels)
    target = torch.full_like(logits, -magnitude)
    target.scatter_(1, labels.long().unsqueeze(1), magnitude)
    return torch.linalg.vector_norm(logits - target, dim=1)


def anchor_loss(
    logits: Tensor,
    labels: Tensor,
    *,
    magnitude: float = MAGNITUDE,
    foreground: Tensor | None = None,
    weight: Tensor | None = None,
    reduction: str = "mean",
) -> Tensor:
    """The Anchor term alone. `foreground` (bool, per row) selects the samples that get one;
    the others' labels are never read."""
    _check_reduction(reduction)
    fg = _ones_mask(logits) if foreground is None else foreground.bool()
    safe = torch.where(fg, labels.long(), torch.zeros_like(labels, dtype=torch.long))
    d = anchor_distances(logits, safe, magnitude)
    w = _weights(logits, weight) * fg.to(logits.dtype)
    return _reduce(w * d, w.sum(), reduction)


def softmax_anchor_loss(
    logits: Tensor,
    labels: Tensor,
    *,
    lam: float = LAMBDA,
    magnitude: float = MAGNITUDE,
    background_index: int | None = -1,
    weight: Tensor | None = None,
    reduction: str = "mean",
    avg_factor: float | None = None,
) -> Tensor:
    """Cross-entropy + lam x Anchor loss for a softmax head.

    logits: [n, C]; labels: [n] class indices. background_index: the background column (-1 = last,
    the authors' and mmdetection's layout; 0 = torchvision's); samples labelled with it get no
    anchor term. None: a plain classifier, every sample is foreground. Anchors span all C logits.
    """
    _check_reduction(reduction)
    _check_rows(logits, labels)
    labels = labels.long()
    ce = F.cross_entropy(logits, labels, reduction="none")
    if background_index is None:
        fg = _ones_mask(logits)
    else:
        fg = labels != (background_index % logits.shape[1])
    w = _weights(logits, weight)
    wf = w * fg.to(logits.dtype)
    d = anchor_distances(logits, labels, magnitude)
    if reduction == "none":
        return w * ce + lam * wf * d
    if reduction == "sum":
        return (w * ce).sum() + lam * (wf * d).sum()
    cls_norm = w.sum() if avg_factor is None else avg_factor
    return (w * ce).sum() / cls_norm + lam * _reduce(wf * d, wf.sum(), "mean")


def sigmoid_focal_anchor_loss(
    logits: Tensor,
    labels: Tensor,
    *,
    lam: float = LAMBDA,
    magnitude: float = MAGNITUDE,
    alpha: float = 0.25,
    gamma: float = 2.0,
    weight: Tensor | None = None,
    reduction: str = "mean",
    avg_factor: float | None = None,
) -> Tensor:
    """Focal loss + lam x Anchor loss for a sigmoid head (RetinaNet / FCOS).

    logits: [n, N]; labels: [n], a class in 0..N-1 for foreground samples and N for background
    (mmdetection's convention; all-zero targets). Anchors span the N logits, foreground only.
    The focal part is torchvision's `sigmoid_focal_loss` summed over classes (alpha < 0: no alpha
    weighting).
    """
    _check_reduction(reduction)
    _check_rows(logits, labels)
    n_cls = logits.shape[1]
    labels = labels.long()
    if bool(((labels < 0) | (labels > n_cls)).any()):
        raise ValueError(f"labels must be in 0..{n_cls} ({n_cls} = background)")
    fg = labels < n_cls
    targets = F.one_hot(labels, n_cls + 1)[:, :n_cls].to(logits.dtype)
    focal = _focal(logits, targets, alpha, gamma).sum(dim=1)
    w = _weights(logits, weight)
    wf = w * fg.to(logits.dtype)
    d = anchor_distances(logits, torch.where(fg, labels, torch.zeros_like(labels)), magnitude)
    if reduction == "none":
        return w * focal + lam * wf * d
    if reduction == "sum":
        return (w * focal).sum() + lam * (wf * d).sum()
    norm = wf.sum()
    cls_norm = torch.clamp(norm, min=1.0) if avg_factor is None else avg_factor
    return (w * focal).sum() / cls_norm + lam * _reduce(wf * d, norm, "mean")


class AnchorLoss(nn.Module):
    """The Anchor term alone, as a module (see `anchor_loss`)."""

    def __init__(self, magnitude: float = MAGNITUDE, reduction: str = "mean") -> None:
        super().__init__()
        _check_reduction(reduction)
        self.magnitude, self.reduction = magnitude, reduction

    def forward(
        self, logits: Tensor, labels: Tensor, foreground: Tensor | None = None, weight: Tensor | None = None
    ) -> Tensor:
        return anchor_loss(
            logits, labels, magnitude=self.magnitude, foreground=foreground, weight=weight, reduction=self.reduction
        )


class SoftmaxAnchorLoss(nn.Module):
    """Cross-entropy + lam x Anchor loss (see `softmax_anchor_loss`)."""

    def __init__(
        self,
        lam: float = LAMBDA,
        magnitude: float = MAGNITUDE,
        background_index: int | None = -1,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        _check_reduction(reduction)
        self.lam, self.magnitude, self.background_index, self.reduction = lam, magnitude, background_index, reduction

    def forward(self, logits: Tensor, labels: Tensor, weight: Tensor | None = None) -> Tensor:
        return softmax_anchor_loss(
            logits,
            labels,
            lam=self.lam,
            magnitude=self.magnitude,
            background_index=self.background_index,
            weight=weight,
            reduction=self.reduction,
        )


class FocalAnchorLoss(nn.Module):
    """Focal loss + lam x Anchor loss (see `sigmoid_focal_anchor_loss`)."""

    def __init__(
        self,
        lam: float = LAMBDA,
        magnitude: float = MAGNITUDE,
        alpha: float = 0.25,
        gamma: float = 2.0,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        _check_reduction(reduction)
        self.lam, self.magnitude, self.alpha, self.gamma, self.reduction = lam, magnitude, alpha, gamma, reduction

    def forward(self, logits: Tensor, labels: Tensor, weight: Tensor | None = None) -> Tensor:
        return sigmoid_focal_anchor_loss(
            logits,
            labels,
            lam=self.lam,
            magnitude=self.magnitude,
            alpha=self.alpha,
            gamma=self.gamma,
            weight=weight,
            reduction=self.reduction,
        )


def _focal(x: Tensor, t: Tensor, alpha: float, gamma: float) -> Tensor:
    p = torch.sigmoid(x)
    ce = F.binary_cross_entropy_with_logits(x, t, reduction="none")
    p_t = p * t + (1 - p) * (1 - t)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * t + (1 - alpha) * (1 - t)) * loss
    return loss


def _reduce(values: Tensor, norm: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return values
    total = values.sum()
    if reduction == "sum":
        return total
    # An empty foreground gives 0, not 0/0: the where keeps NaN out of the gradient too.
    return torch.where(norm > 0, total / torch.where(norm > 0, norm, torch.ones_like(norm)), total * 0)


def _weights(logits: Tensor, weight: Tensor | None) -> Tensor:
    if weight is None:
        return torch.ones(logits.shape[0], device=logits.device, dtype=logits.dtype)
    if weight.shape != (logits.shape[0],):
        raise ValueError(f"weight must be [{logits.shape[0]}], got {tuple(weight.shape)}")
    return weight.to(logits.dtype)


def _ones_mask(logits: Tensor) -> Tensor:
    return torch.ones(logits.shape[0], device=logits.device, dtype=torch.bool)


def _check_rows(logits: Tensor, labels: Tensor) -> None:
    if logits.dim() != 2 or labels.shape != (logits.shape[0],):
        raise ValueError(f"logits must be [n, C] and labels [n]; got {tuple(logits.shape)} and {tuple(labels.shape)}")


def _check_reduction(reduction: str) -> None:
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")

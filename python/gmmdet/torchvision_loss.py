"""Anchor loss as a drop-in for torchvision's Faster R-CNN and FCOS classification losses.

torchvision's `RoIHeads.forward` calls the module-level `roi_heads.fastrcnn_loss` (cross-entropy
over N + 1 logits, background at index 0, plus smooth-L1 box loss). Inside

    with fastrcnn_anchor_loss(lam=0.1):
        losses = model(images, targets)

`losses["loss_classifier"]` is cross-entropy + lam x Anchor loss (anchors over all N + 1 logits,
background-labelled proposals get no anchor term); `loss_box_reg` is torchvision's own. The swap
is of a module global, so it holds for every torchvision two-stage model in the process while the
block runs, and is undone when it ends (also on an exception).

    with fcos_anchor_loss(lam=0.1):
        losses = model(images, targets)

does the same for torchvision's FCOS (a sigmoid head): `losses["classification"]` is the focal
loss (torchvision's, normalised by the number of foreground locations) + lam x Anchor loss over
the foreground locations' logits with the background column left out (anchors over the N known
logits, as `LogitDetector.frame` gives them; `background_index=None` for a head of N columns).
The swap is of `FCOSHead.compute_loss`, so it holds for every FCOS model while the block runs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from torch import Tensor
from torchvision.models.detection import roi_heads
from torchvision.models.detection.fcos import FCOSHead

from .anchor_loss import LAMBDA, MAGNITUDE, anchor_distances, softmax_anchor_loss

FastRcnnLoss = Callable[[Tensor, Tensor, list[Tensor], list[Tensor]], tuple[Tensor, Tensor]]


def make_fastrcnn_loss(
    lam: float = LAMBDA, magnitude: float = MAGNITUDE, original: FastRcnnLoss | None = None
) -> FastRcnnLoss:
    """A function with `fastrcnn_loss`'s signature and return value, Anchor term added."""
    original = original or roi_heads.fastrcnn_loss

    def fastrcnn_loss(
        class_logits: Tensor, box_regression: Tensor, labels: list[Tensor], regression_targets: list[Tensor]
    ) -> tuple[Tensor, Tensor]:
        _, box_loss = original(class_logits, box_regression, labels, regression_targets)
        cls = softmax_anchor_loss(
            class_logits, torch.cat(labels, dim=0), lam=lam, magnitude=magnitude, background_index=0
        )
        return cls, box_loss

    fastrcnn_loss.original = original  # type: ignore[attr-defined]
    return fastrcnn_loss


@contextmanager
def fastrcnn_anchor_loss(lam: float = LAMBDA, magnitude: float = MAGNITUDE) -> Iterator[None]:
    """Within the block, torchvision's Faster R-CNN family trains with CE + lam x Anchor loss."""
    original = roi_heads.fastrcnn_loss
    roi_heads.fastrcnn_loss = make_fastrcnn_loss(lam, magnitude, original)
    try:
        yield
    finally:
        roi_heads.fastrcnn_loss = original


Targets = list[dict[str, Tensor]]
FcosLoss = Callable[[FCOSHead, Targets, dict[str, Tensor], list[Tensor], list[Tensor]], dict[str, Tensor]]


def make_fcos_loss(
    lam: float = LAMBDA,
    magnitude: float = MAGNITUDE,
    background_index: int | None = 0,
    original: FcosLoss | None = None,
) -> FcosLoss:
    """A function with `FCOSHead.compute_loss`'s signature and return value, Anchor term added to
    "classification"."""
    original = original or FCOSHead.compute_loss

    def compute_loss(
        head: FCOSHead,
        targets: list[dict[str, Tensor]],
        head_outputs: dict[str, Tensor],
        anchors: list[Tensor],
        matched_idxs: list[Tensor],
    ) -> dict[str, Tensor]:
        losses = original(head, targets, head_outputs, anchors, matched_idxs)
        logits, labels = fcos_foreground(head_outputs["cls_logits"], targets, matched_idxs)
        if background_index is not None:
            keep = [c for c in range(logits.shape[1]) if c != background_index]
            logits, labels = logits[:, keep], labels - (labels > background_index).long()
        # No foreground location: no anchor term, and a zero that keeps the graph.
        term = anchor_distances(logits, labels, magnitude).mean() if len(labels) else logits.sum() * 0.0
        losses["classification"] = losses["classification"] + lam * term
        return losses

    compute_loss.original = original  # type: ignore[attr-defined]
    return compute_loss


def fcos_foreground(
    cls_logits: Tensor, targets: list[dict[str, Tensor]], matched_idxs: list[Tensor]
) -> tuple[Tensor, Tensor]:
    """The logits [F, C] of the locations matched to an object, and those objects' labels [F]
    (torchvision's: the class column), in image then location order. `cls_logits` is [N, HWA, C]."""
    rows, labels = [], []
    for logits, target, matched in zip(cls_logits, targets, matched_idxs, strict=True):
        fg = matched >= 0
        rows.append(logits[fg])
        labels.append(target["labels"][matched[fg]])
    return torch.cat(rows), torch.cat(labels)


@contextmanager
def fcos_anchor_loss(
    lam: float = LAMBDA, magnitude: float = MAGNITUDE, background_index: int | None = 0
) -> Iterator[None]:
    """Within the block, torchvision's FCOS trains with focal + lam x Anchor loss."""
    original = FCOSHead.compute_loss
    FCOSHead.compute_loss = make_fcos_loss(lam, magnitude, background_index, original)  # type: ignore[method-assign]
    try:
        yield
    finally:
        FCOSHead.compute_loss = original  # type: ignore[method-assign]

"""Anchor loss as a drop-in for torchvision's Faster R-CNN classification loss.

torchvision's `RoIHeads.forward` calls the module-level `roi_heads.fastrcnn_loss` (cross-entropy
over N + 1 logits, background at index 0, plus smooth-L1 box loss). Inside

    with fastrcnn_anchor_loss(lam=0.1):
        losses = model(images, targets)

`losses["loss_classifier"]` is cross-entropy + lam x Anchor loss (anchors over all N + 1 logits,
background-labelled proposals get no anchor term); `loss_box_reg` is torchvision's own. The swap
is of a module global, so it holds for every torchvision two-stage model in the process while the
block runs, and is undone when it ends (also on an exception).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from torch import Tensor
from torchvision.models.detection import roi_heads

from .anchor_loss import LAMBDA, MAGNITUDE, softmax_anchor_loss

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

"""Anchor loss classes for mmdetection's registry (mmdetection is not a dependency of gmmdet).

Importing this module registers `CrossEntropyAnchorLoss` (softmax heads: Faster R-CNN's bbox
head, N + 1 logits with background last, mmdetection's layout) and `FocalAnchorLoss` (sigmoid
heads: RetinaNet, FCOS; background label N) with mmdetection's model registry when mmdetection
is importable (3.x `mmdet.registry.MODELS`, 2.x `mmdet.models.builder.LOSSES`). In a config:

    custom_imports = dict(imports=["gmmdet.mmdet_loss"], allow_failed_imports=False)
    model = dict(roi_head=dict(bbox_head=dict(
        loss_cls=dict(type="CrossEntropyAnchorLoss", lam=0.1, magnitude=5.0, loss_weight=1.0))))

Both take mmdetection's loss call, `(cls_score, label, weight=None, avg_factor=None,
reduction_override=None)`; `avg_factor` divides the classification part, the Anchor term is always
the mean over foreground samples, as the authors' mmdetection patch does.
"""

from __future__ import annotations

from typing import Any

from torch import Tensor, nn

from .anchor_loss import LAMBDA, MAGNITUDE, sigmoid_focal_anchor_loss, softmax_anchor_loss


class CrossEntropyAnchorLoss(nn.Module):
    """Cross-entropy + lam x Anchor loss for a softmax bbox head (background last)."""

    def __init__(
        self,
        lam: float = LAMBDA,
        magnitude: float = MAGNITUDE,
        reduction: str = "mean",
        loss_weight: float = 1.0,
        **unused: Any,
    ) -> None:
        super().__init__()
        _refuse_unsupported(unused, "use_sigmoid", "use_mask", "class_weight", "ignore_index")
        self.lam, self.magnitude, self.reduction, self.loss_weight = lam, magnitude, reduction, loss_weight

    def forward(
        self,
        cls_score: Tensor,
        label: Tensor,
        weight: Tensor | None = None,
        avg_factor: float | None = None,
        reduction_override: str | None = None,
        **kwargs: Any,
    ) -> Tensor:
        return self.loss_weight * softmax_anchor_loss(
            cls_score,
            label,
            lam=self.lam,
            magnitude=self.magnitude,
            background_index=-1,
            weight=weight,
            reduction=reduction_override or self.reduction,
            avg_factor=avg_factor,
        )


class FocalAnchorLoss(nn.Module):
    """Focal loss + lam x Anchor loss for a sigmoid head (background label N)."""

    def __init__(
        self,
        lam: float = LAMBDA,
        magnitude: float = MAGNITUDE,
        gamma: float = 2.0,
        alpha: float = 0.25,
        reduction: str = "mean",
        loss_weight: float = 1.0,
        use_sigmoid: bool = True,
        **unused: Any,
    ) -> None:
        super().__init__()
        if not use_sigmoid:
            raise ValueError("FocalAnchorLoss is for sigmoid heads (use_sigmoid=True)")
        _refuse_unsupported(unused, "activated")
        self.lam, self.magnitude, self.gamma, self.alpha = lam, magnitude, gamma, alpha
        self.reduction, self.loss_weight = reduction, loss_weight

    def forward(
        self,
        pred: Tensor,
        target: Tensor,
        weight: Tensor | None = None,
        avg_factor: float | None = None,
        reduction_override: str | None = None,
        **kwargs: Any,
    ) -> Tensor:
        return self.loss_weight * sigmoid_focal_anchor_loss(
            pred,
            target,
            lam=self.lam,
            magnitude=self.magnitude,
            alpha=self.alpha,
            gamma=self.gamma,
            weight=weight,
            reduction=reduction_override or self.reduction,
            avg_factor=avg_factor,
        )


LOSSES = (CrossEntropyAnchorLoss, FocalAnchorLoss)


def mmdet_registry() -> Any:
    """mmdetection's loss registry, or None when mmdetection is not importable."""
    try:
        from mmdet.registry import MODELS  # mmdetection 3.x

        return MODELS
    except ImportError:
        pass
    try:
        from mmdet.models.builder import LOSSES as registry  # mmdetection 2.x

        return registry
    except ImportError:
        return None


def register(registry: Any = None) -> bool:
    """Registers both losses (again is harmless); False when there is no registry to use."""
    registry = registry if registry is not None else mmdet_registry()
    if registry is None:
        return False
    for cls in LOSSES:
        registry.register_module(module=cls, force=True)
    return True


def _refuse_unsupported(unused: dict[str, Any], *known_names: str) -> None:
    # mmdetection configs copied from CrossEntropyLoss / FocalLoss may carry these; refuse the ones
    # that would change the loss rather than silently ignore them.
    for name, value in unused.items():
        if name not in known_names:
            raise TypeError(f"unexpected argument {name!r}")
        if value not in (None, False):
            raise ValueError(f"{name}={value!r} is not supported by the Anchor losses")


REGISTERED = register()

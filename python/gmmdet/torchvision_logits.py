"""Per-detection class logits out of torchvision detection models.

    det = LogitDetector(model.eval())
    out = det(images)              # the model's own output, with out[i]["logits"] added
    frame = det.frame(out[0])      # gmmdet's layout (gmmdet.frame), ready to publish or export

The detections are the model's own: the wrapper runs the model unchanged and, for the length of
the call only, swaps in a copy of torchvision's post-processing that also carries, through the
score threshold, top-k, NMS and the per-image cap, the row each kept detection came from
(tests/test_torchvision_logits.py checks identical boxes, scores and labels on all three heads).

What the logit vector is, per head (C = the model's `num_classes`, torchvision's index 0 is
background):
- Faster R-CNN family (Faster, Mask, Keypoint R-CNN): the box predictor's `cls_score` row of the
  proposal the detection was decoded from, [C]; score == softmax(logits)[label].
- RetinaNet: the classification head's output at the detection's anchor, [C] sigmoid logits;
  score == sigmoid(logits[label]).
- FCOS: the same at the detection's location, [C], plus "centerness" (the centre-ness logit);
  score == sqrt(sigmoid(logits[label]) * sigmoid(centerness)).

`frame()` moves to gmmdet's layout: softmax logits become [known..., background] (D = C), sigmoid
logits drop the background column (D = C - 1), labels become 0..N-1, and a detection labelled
with the background index (a sigmoid head can emit one at a low threshold) is left out.
`background_index=None` says the model has no background class (a sigmoid head trained with
num_classes = N).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models.detection import FCOS, RetinaNet
from torchvision.models.detection.generalized_rcnn import GeneralizedRCNN
from torchvision.ops import boxes as box_ops

from .frame import Frame
from .schema import Head

if TYPE_CHECKING:
    from .ipc import DetectorPublisher

RCNN, RETINANET, FCOS_KIND = "rcnn", "retinanet", "fcos"


class LogitDetector(nn.Module):
    """A torchvision detection model whose outputs carry each detection's logits (see above)."""

    def __init__(self, model: nn.Module, background_index: int | None = 0) -> None:
        super().__init__()
        if isinstance(model, GeneralizedRCNN):
            self.kind, self.num_logits = RCNN, model.roi_heads.box_predictor.cls_score.out_features
        elif isinstance(model, RetinaNet):
            self.kind, self.num_logits = RETINANET, model.head.classification_head.num_classes
        elif isinstance(model, FCOS):
            self.kind, self.num_logits = FCOS_KIND, model.head.classification_head.num_classes
        else:
            raise TypeError(f"not a torchvision Faster R-CNN family, RetinaNet or FCOS model: {type(model).__name__}")
        if background_index is not None and not 0 <= background_index < self.num_logits:
            raise ValueError(f"background_index {background_index} outside 0..{self.num_logits - 1}")
        if self.kind == RCNN and background_index is None:
            raise ValueError("a softmax head has a background column; background_index cannot be None")
        self.model, self.background_index = model, background_index

    @property
    def head(self) -> Head:
        """Softmax for the Faster R-CNN family, sigmoid for RetinaNet and FCOS."""
        return Head.SOFTMAX if self.kind == RCNN else Head.SIGMOID

    @property
    def logit_dim(self) -> int:
        """D of the frames `frame()` makes: what the gmmdet model must be fitted on."""
        drop = self.head is Head.SIGMOID and self.background_index is not None
        return self.num_logits - (1 if drop else 0)

    @property
    def known_classes(self) -> int:
        """N: the model's classes less its background column, when it has one."""
        return self.num_logits - (0 if self.background_index is None else 1)

    def forward(self, images: list[Tensor], targets: object = None) -> list[dict[str, Tensor]]:
        """The model's own output on `images`, with "logits" (and FCOS's "centerness") added."""
        if self.model.training:
            raise RuntimeError("LogitDetector is for inference: call .eval() (train the plain model)")
        if targets is not None:
            raise ValueError("LogitDetector takes no targets")
        if self.kind == RCNN:
            stash: list[Tensor] = []
            heads = self.model.roi_heads
            with _instance_override(heads, "postprocess_detections", _rcnn_postprocess(heads, stash)):
                out = self.model(images)
            for o, logits in zip(out, stash, strict=True):
                o["logits"] = logits
            return out
        with _instance_override(self.model, "postprocess_detections", _dense_postprocess(self.model, self.kind)):
            return self.model(images)

    def expected_scores(self, output: dict[str, Tensor]) -> Tensor:
        """The scores the head computes from the returned logits (equal to output["scores"])."""
        logits, labels = output["logits"], output["labels"]
        if self.kind == RCNN:
            return F.softmax(logits, -1).gather(1, labels[:, None]).squeeze(1)
        p = torch.sigmoid(logits.gather(1, labels[:, None]).squeeze(1))
        if self.kind == FCOS_KIND:
            p = torch.sqrt(p * torch.sigmoid(output["centerness"]))
        return p

    def frame(self, output: dict[str, Tensor]) -> Frame:
        """One image's output in gmmdet's layout (numpy, float32)."""
        logits = output["logits"].detach().float().cpu()
        labels = output["labels"].detach().cpu()
        boxes = output["boxes"].detach().float().cpu()
        scores = output["scores"].detach().float().cpu()
        bg = self.background_index
        if bg is not None:
            # A sigmoid head's background column is never trained positive, but a low score
            # threshold can still let it through: such a detection is no known-class detection.
            known_rows = labels != bg
            boxes, scores, labels, logits = (
                boxes[known_rows],
                scores[known_rows],
                labels[known_rows],
                logits[known_rows],
            )
            known = [i for i in range(self.num_logits) if i != bg]
            cols = [*known, bg] if self.head is Head.SOFTMAX else known
            logits = logits[:, cols]
            labels = labels - (labels > bg).long()
        return Frame(
            boxes=boxes.numpy(), scores=scores.numpy(), labels=labels.numpy(), logits=logits.numpy(), head=self.head
        )

    def publisher(self, service: str = "gmmdet", detector_id: int = 1, **kwargs: Any) -> DetectorPublisher:
        """A `gmmdet.ipc.DetectorPublisher` with this detector's logit_dim and head."""
        from .ipc import DetectorPublisher

        return DetectorPublisher(service, detector_id=detector_id, logit_dim=self.logit_dim, head=self.head, **kwargs)


class _instance_override:
    """Sets obj.name for a `with` block, restoring what was there (usually the class's method)."""

    def __init__(self, obj: object, name: str, value: object) -> None:
        self.obj, self.name, self.value = obj, name, value

    def __enter__(self) -> None:
        self.had = self.name in vars(self.obj)
        self.old = vars(self.obj).get(self.name)
        setattr(self.obj, self.name, self.value)

    def __exit__(self, *exc: object) -> None:
        if self.had:
            setattr(self.obj, self.name, self.old)
        else:
            delattr(self.obj, self.name)


_RcnnPostprocess = Callable[
    [Tensor, Tensor, list[Tensor], list[tuple[int, int]]], tuple[list[Tensor], list[Tensor], list[Tensor]]
]
_DensePostprocess = Callable[
    [dict[str, list[Tensor]], list[list[Tensor]], list[tuple[int, int]]], list[dict[str, Tensor]]
]


def _rcnn_postprocess(heads: Any, stash: list[Tensor]) -> _RcnnPostprocess:
    """torchvision's RoIHeads.postprocess_detections, step for step, carrying each candidate's
    proposal row so the kept detections' logits can be picked out."""

    def postprocess(
        class_logits: Tensor, box_regression: Tensor, proposals: list[Tensor], image_shapes: list[tuple[int, int]]
    ) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
        device = class_logits.device
        num_classes = class_logits.shape[-1]
        boxes_per_image = [p.shape[0] for p in proposals]
        pred_boxes = heads.box_coder.decode(box_regression, proposals)
        pred_scores = F.softmax(class_logits, -1)
        all_boxes, all_scores, all_labels = [], [], []
        for boxes, scores, logits, image_shape in zip(
            pred_boxes.split(boxes_per_image, 0),
            pred_scores.split(boxes_per_image, 0),
            class_logits.split(boxes_per_image, 0),
            image_shapes,
            strict=True,
        ):
            boxes = box_ops.clip_boxes_to_image(boxes, image_shape)
            labels = torch.arange(num_classes, device=device).view(1, -1).expand_as(scores)
            rows = torch.arange(scores.shape[0], device=device).view(-1, 1).expand_as(scores)
            boxes, scores, labels, rows = boxes[:, 1:], scores[:, 1:], labels[:, 1:], rows[:, 1:]
            boxes, scores = boxes.reshape(-1, 4), scores.reshape(-1)
            labels, rows = labels.reshape(-1), rows.reshape(-1)
            inds = torch.where(scores > heads.score_thresh)[0]
            boxes, scores, labels, rows = boxes[inds], scores[inds], labels[inds], rows[inds]
            keep = box_ops.remove_small_boxes(boxes, min_size=1e-2)
            boxes, scores, labels, rows = boxes[keep], scores[keep], labels[keep], rows[keep]
            keep = box_ops.batched_nms(boxes, scores, labels, heads.nms_thresh)[: heads.detections_per_img]
            all_boxes.append(boxes[keep])
            all_scores.append(scores[keep])
            all_labels.append(labels[keep])
            stash.append(logits[rows[keep]])
        return all_boxes, all_scores, all_labels

    return postprocess


def _dense_postprocess(model: Any, kind: str) -> _DensePostprocess:
    """RetinaNet's / FCOS's postprocess_detections, step for step, carrying each candidate's
    anchor so the kept detections' logits (and FCOS's centre-ness) can be picked out."""

    def postprocess(
        head_outputs: dict[str, list[Tensor]], anchors: list[list[Tensor]], image_shapes: list[tuple[int, int]]
    ) -> list[dict[str, Tensor]]:
        detections = []
        for index in range(len(image_shapes)):
            per_level = zip(
                [br[index] for br in head_outputs["bbox_regression"]],
                [cl[index] for cl in head_outputs["cls_logits"]],
                [bc[index] for bc in head_outputs["bbox_ctrness"]]
                if kind == FCOS_KIND
                else [None] * len(anchors[index]),
                anchors[index],
                strict=True,
            )
            image_boxes, image_scores, image_labels, image_logits, image_ctr = [], [], [], [], []
            for box_regression, logits, ctrness, level_anchors in per_level:
                num_classes = logits.shape[-1]
                if kind == FCOS_KIND:
                    scores = torch.sqrt(torch.sigmoid(logits) * torch.sigmoid(ctrness)).flatten()
                else:
                    scores = torch.sigmoid(logits).flatten()
                keep_idxs = scores > model.score_thresh
                scores = scores[keep_idxs]
                topk_idxs = torch.where(keep_idxs)[0]
                num_topk = min(topk_idxs.size(0), model.topk_candidates)
                scores, idxs = scores.topk(num_topk)
                topk_idxs = topk_idxs[idxs]
                anchor_idxs = torch.div(topk_idxs, num_classes, rounding_mode="floor")
                labels = topk_idxs % num_classes
                if kind == FCOS_KIND:
                    boxes = model.box_coder.decode(box_regression[anchor_idxs], level_anchors[anchor_idxs])
                    image_ctr.append(ctrness[anchor_idxs].reshape(-1))
                else:
                    boxes = model.box_coder.decode_single(box_regression[anchor_idxs], level_anchors[anchor_idxs])
                image_boxes.append(box_ops.clip_boxes_to_image(boxes, image_shapes[index]))
                image_scores.append(scores)
                image_labels.append(labels)
                image_logits.append(logits[anchor_idxs])
            boxes, scores = torch.cat(image_boxes), torch.cat(image_scores)
            labels, logits = torch.cat(image_labels), torch.cat(image_logits)
            keep = box_ops.batched_nms(boxes, scores, labels, model.nms_thresh)[: model.detections_per_img]
            det = {"boxes": boxes[keep], "scores": scores[keep], "labels": labels[keep], "logits": logits[keep]}
            if kind == FCOS_KIND:
                det["centerness"] = torch.cat(image_ctr)[keep]
            detections.append(det)
        return detections

    return postprocess

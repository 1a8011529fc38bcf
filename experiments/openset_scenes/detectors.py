"""Small torchvision detectors for the open-set scenes, trained on the CPU.

Both take a backbone of five 3x3 convolutions (stride 8, 64 channels, batch norm): torchvision's
detector classes accept any module with an `out_channels`, and one feature map suits digits of
20-44 pixels in 128-pixel scenes. Labels follow torchvision's convention: 0 is background, digit
d is d + 1, so both heads have num_classes = known + 1 and `LogitDetector(model)` (background
index 0) gives D = known + 1 (softmax) and D = known (sigmoid: the background column, which no
target ever sets, is dropped).

    model = faster_rcnn(known=6, size=128)
    train("faster_rcnn", model, to_tensor(images), targets_of(gt, ids), Schedule(300), anchor=True, seed=0)
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torchvision.models.detection import FCOS, FasterRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.fcos import FCOSHead
from torchvision.ops import MultiScaleRoIAlign

from gmmdet.torchvision_loss import fastrcnn_anchor_loss, fcos_anchor_loss

CHANNELS = 64
STRIDE = 8
MEAN, STD = [0.5, 0.5, 0.5], [0.25, 0.25, 0.25]


def backbone() -> nn.Module:
    def block(cin: int, cout: int, stride: int) -> list[nn.Module]:
        return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]

    net = nn.Sequential(
        *block(3, 32, 2), *block(32, 48, 2), *block(48, 64, 1), *block(64, CHANNELS, 2), *block(CHANNELS, CHANNELS, 1)
    )
    net.out_channels = CHANNELS
    return net


def faster_rcnn(known: int, size: int) -> FasterRCNN:
    """Softmax head: an RPN over 12 anchors per location, RoIAlign 7x7, a 256-wide box head."""
    return FasterRCNN(
        backbone(),
        num_classes=None,  # given by the box predictor
        min_size=size,
        max_size=size,
        image_mean=MEAN,
        image_std=STD,
        rpn_anchor_generator=AnchorGenerator(((16, 24, 32, 48),), ((0.5, 1.0, 2.0),)),
        rpn_pre_nms_top_n_train=600,
        rpn_post_nms_top_n_train=300,
        rpn_pre_nms_top_n_test=300,
        rpn_post_nms_top_n_test=100,
        box_roi_pool=MultiScaleRoIAlign(["0"], 7, 1),  # one sample per bin: its CPU backward dominated
        box_head=TwoMLPHead(CHANNELS * 7 * 7, 256),
        box_predictor=FastRCNNPredictor(256, known + 1),
        box_batch_size_per_image=64,
        box_score_thresh=0.05,
        box_detections_per_img=50,
    )


def fcos(known: int, size: int) -> FCOS:
    """Sigmoid head: one location per feature cell, every box size on the one level, and towers
    of two convolutions (torchvision's four take about twice the training time on these CPUs)."""
    model = FCOS(
        backbone(),
        num_classes=known + 1,
        min_size=size,
        max_size=size,
        image_mean=MEAN,
        image_std=STD,
        anchor_generator=AnchorGenerator(((STRIDE,),), ((1.0,),)),
        score_thresh=0.05,
        detections_per_img=50,
        topk_candidates=300,
    )
    model.head = FCOSHead(CHANNELS, 1, known + 1, num_convs=2)
    return model


BUILDERS = {"faster_rcnn": faster_rcnn, "fcos": fcos}
ANCHOR_LOSSES = {"faster_rcnn": fastrcnn_anchor_loss, "fcos": fcos_anchor_loss}


@dataclass(frozen=True)
class Schedule:
    iterations: int
    batch: int = 8
    lr: float = 1e-3  # AdamW's
    warmup: int = 100


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 [n, h, w, 3] -> float [n, 3, h, w] in [0, 1]."""
    return torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)


def targets_of(gt: dict, image_ids: list[int]) -> list[dict[str, torch.Tensor]]:
    """torchvision targets (boxes x1y1x2y2, labels 1..N) per image id, from COCO instances."""
    by_image: dict[int, list] = {i: [] for i in image_ids}
    order = {c["id"]: k for k, c in enumerate(gt["categories"])}
    for a in gt["annotations"]:
        if a["image_id"] in by_image:
            by_image[a["image_id"]].append(a)
    out = []
    for i in image_ids:
        anns = by_image[i]
        boxes = [[a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]] for a in anns]
        out.append(
            {
                "boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4),
                "labels": torch.tensor([order[a["category_id"]] + 1 for a in anns], dtype=torch.int64),
            }
        )
    return out


def train(
    kind: str, model: nn.Module, images: torch.Tensor, targets: list[dict], schedule: Schedule, anchor: bool, seed: int
) -> list[float]:
    """AdamW, linear warm-up then cosine decay; the mean loss per 50 iterations."""
    gen = torch.Generator().manual_seed(seed)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=schedule.lr, weight_decay=1e-4)
    total = schedule.iterations

    def lr_at(it: int) -> float:
        if it < schedule.warmup:
            return (it + 1) / schedule.warmup
        return 0.5 * (1 + np.cos(np.pi * (it - schedule.warmup) / max(1, total - schedule.warmup)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    model.train()
    losses, window = [], []
    loss_ctx = ANCHOR_LOSSES[kind] if anchor else contextlib.nullcontext
    order = torch.randperm(len(images), generator=gen)
    pos = 0
    with loss_ctx():
        for _ in range(total):
            if pos + schedule.batch > len(order):
                order, pos = torch.randperm(len(images), generator=gen), 0
            idx = order[pos : pos + schedule.batch].tolist()
            pos += schedule.batch
            parts = model(list(images[idx]), [targets[i] for i in idx])
            loss = sum(parts.values())
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            opt.step()
            sched.step()
            window.append(float(loss.detach()))
            if len(window) == 50:
                losses.append(float(np.mean(window)))
                window = []
    if window:
        losses.append(float(np.mean(window)))
    return losses

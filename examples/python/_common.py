"""What both torchvision examples share: building the wrapped detector and reading images."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torchvision
from PIL import Image

from gmmdet.torchvision_logits import LogitDetector

ARCHS = (
    "fasterrcnn_resnet50_fpn",
    "fasterrcnn_resnet50_fpn_v2",
    "fasterrcnn_mobilenet_v3_large_fpn",
    "maskrcnn_resnet50_fpn",
    "retinanet_resnet50_fpn",
    "retinanet_resnet50_fpn_v2",
    "fcos_resnet50_fpn",
)
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}


def add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--arch", choices=ARCHS, default="fasterrcnn_resnet50_fpn")
    p.add_argument(
        "--num-classes",
        type=int,
        required=True,
        help="the model's num_classes (torchvision counts background: known classes + 1)",
    )
    p.add_argument(
        "--checkpoint", help="a state_dict saved with torch.save (default: random weights, for trying the plumbing)"
    )
    p.add_argument("--score-thresh", type=float, default=0.05)
    p.add_argument("--min-size", type=int, default=800)
    p.add_argument("--max-size", type=int, default=1333)
    p.add_argument("--seed", type=int, default=0, help="for random weights")


def build_detector(a: argparse.Namespace) -> LogitDetector:
    torch.manual_seed(a.seed)
    builder = getattr(torchvision.models.detection, a.arch)
    thresh = {"box_score_thresh" if a.arch.startswith(("faster", "mask")) else "score_thresh": a.score_thresh}
    model = builder(
        weights=None,
        weights_backbone=None,
        num_classes=a.num_classes,
        min_size=a.min_size,
        max_size=a.max_size,
        **thresh,
    )
    if a.checkpoint:
        model.load_state_dict(torch.load(a.checkpoint, map_location="cpu", weights_only=True))
    return LogitDetector(model.eval())


def image_files(folder: str) -> list[Path]:
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise SystemExit(f"no .jpg/.png images in {folder}")
    return files


def read_image(path: Path) -> torch.Tensor:
    """[3, H, W] float in 0..1, as torchvision's detectors take it."""
    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB"))
    return torch.from_numpy(rgb.copy()).permute(2, 0, 1).float() / 255.0

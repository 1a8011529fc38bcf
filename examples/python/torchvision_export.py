"""Run a torchvision detector over a COCO-style dataset and write COCO results JSON with logits,
the input of `gmmdet associate` (README: "Fitting a model from your own detector").

    python torchvision_export.py --gt instances_train.json --image-dir train2017/ --known 50 \
        --arch fasterrcnn_resnet50_fpn --num-classes 51 --checkpoint my_detector.pt --out train_dets.json

The detector's known classes are the first --known categories of the ground truth, in its
`categories` order (the order `gmmdet dataset split` and `associate` use).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from gmmdet.export import CocoResultsWriter, coco_category_ids

from _common import add_model_args, build_detector, read_image


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gt", required=True, help="COCO instances JSON: which images, and the category ids")
    p.add_argument("--image-dir", required=True, help="where the images' file_name are")
    p.add_argument("--known", type=int, required=True, help="known classes: the first N categories")
    p.add_argument("--out", required=True)
    add_model_args(p)
    a = p.parse_args()

    det = build_detector(a)
    if det.known_classes != a.known:
        print(
            f"--known {a.known} but {a.arch} with --num-classes {a.num_classes} has {det.known_classes} known classes",
            file=sys.stderr,
        )
        return 2
    cats = coco_category_ids(a.gt, a.known)
    with open(a.gt) as f:
        images = json.load(f)["images"]
    with CocoResultsWriter(a.out, cats) as out:
        for im in images:
            path = Path(a.image_dir) / im["file_name"]
            with torch.no_grad():
                out.add(im["id"], det.frame(det([read_image(path)])[0]))
    print(json.dumps({"images": len(images), "detections": out.count, "out": a.out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

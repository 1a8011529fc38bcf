"""Run a torchvision detector on a folder of images and stream its logits to `gmmdet serve`.

    gmmdet serve --model model.safetensors --service gmmdet &
    python torchvision_stream.py --images frames/ --arch fasterrcnn_resnet50_fpn --num-classes 16 \
        --checkpoint my_detector.pt

One line per frame (detections, accepted, class disagreements), then a JSON summary. The model's
logit dimension must be the detector's (`LogitDetector.logit_dim`, printed at start).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

from gmmdet import schema
from gmmdet.ipc import VerdictBatch, VerdictSubscriber, configure_logging

from _common import add_model_args, build_detector, image_files, read_image

REFUSED = (
    schema.BATCH_DIM_MISMATCH | schema.BATCH_HEAD_MISMATCH | schema.BATCH_MALFORMED | schema.BATCH_VERSION_MISMATCH
)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--images", required=True, help="a folder of .jpg/.png images, streamed in name order")
    p.add_argument("--service", default="gmmdet")
    p.add_argument("--detector-id", type=int, default=1)
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the scorer, and per verdict")
    add_model_args(p)
    a = p.parse_args()

    configure_logging()  # iceoryx2: errors only (or IOX2_LOG_LEVEL)
    det = build_detector(a)
    print(
        f"{a.arch}: head {det.head.label}, logit_dim {det.logit_dim}, {det.known_classes} known classes",
        flush=True,
    )
    pub = det.publisher(a.service, detector_id=a.detector_id)
    sub = VerdictSubscriber(a.service)
    end = time.monotonic() + a.timeout
    while (pub.scorers() < 1 or sub.scorers() < 1) and time.monotonic() < end:
        time.sleep(0.01)
    if pub.scorers() < 1:
        print(f"no gmmdet serve on service {a.service!r} after {a.timeout} s", file=sys.stderr)
        return 2

    totals = dict(frames=0, detections=0, accepted=0, disagreements=0, invalid=0)
    for frame_id, path in enumerate(image_files(a.images)):
        with torch.no_grad():
            frame = det.frame(det([read_image(path)])[0])
        pub.publish_frame(frame_id, frame)
        batch = _verdicts_for(sub, a.detector_id, frame_id, a.timeout)
        if batch is None:
            print(f"no verdict for frame {frame_id} within {a.timeout} s", file=sys.stderr)
            return 1
        with batch:
            flags = batch.verdicts["flags"]
            if batch.header.batch_flags & REFUSED:
                print(
                    f"frame {frame_id}: the scorer refused the batch (batch_flags {batch.header.batch_flags}): "
                    f"is the model fitted on this detector's {det.logit_dim} logits?",
                    file=sys.stderr,
                )
                return 1
            acc = int(np.count_nonzero(flags & schema.ACCEPT))
            dis = int(np.count_nonzero(flags & schema.CLASS_DISAGREES))
            inv = int(np.count_nonzero(flags & schema.INVALID_INPUT))
        print(
            f"frame {frame_id} {path.name}: {len(frame)} detections, {acc} accepted, {dis} class disagreements",
            flush=True,
        )
        for k, v in zip(totals, (1, len(frame), acc, dis, inv), strict=True):
            totals[k] += v
    totals["lost"] = sub.lost
    print(json.dumps(totals))
    return 0


def _verdicts_for(sub: VerdictSubscriber, detector_id: int, frame_id: int, timeout: float) -> VerdictBatch | None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        b = sub.wait(0.05)
        if b is None:
            continue
        if (b.header.detector_id, b.header.frame_id) == (detector_id, frame_id):
            return b
        b.release()  # another detector's frame on the same service
    return None


if __name__ == "__main__":
    sys.exit(main())

"""One frame of detections in gmmdet's layout, the unit the scorer service and the offline
toolkit take (numpy only).

gmmdet's layout is the authors': labels 0..N-1 are the known classes; a softmax head's logit
vector is the N known-class logits then the background logit (D = N + 1, background last), a
sigmoid head's is the N known-class logits (D = N).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .schema import Head, HeadLike


@dataclass(init=False)
class Frame:
    """One frame's detections. Any array-likes are taken and stored as contiguous numpy arrays
    of the types below; `head` takes a `Head` or its older spellings (0/1, "softmax"/"sigmoid")
    and is stored as a `Head`."""

    boxes: np.ndarray  # [n, 4] float32, x1 y1 x2 y2 in image pixels
    scores: np.ndarray  # [n] float32, the detector's confidence for `labels`
    labels: np.ndarray  # [n] uint32, known class 0..N-1
    logits: np.ndarray  # [n, D] float32
    head: Head = Head.SOFTMAX

    def __init__(
        self,
        boxes: ArrayLike,
        scores: ArrayLike,
        labels: ArrayLike,
        logits: ArrayLike,
        head: HeadLike = Head.SOFTMAX,
    ) -> None:
        self.logits = np.ascontiguousarray(logits, dtype=np.float32)
        n = self.logits.shape[0]
        self.boxes = np.ascontiguousarray(boxes, dtype=np.float32).reshape(n, 4)
        self.scores = np.ascontiguousarray(scores, dtype=np.float32).reshape(n)
        self.labels = np.ascontiguousarray(labels, dtype=np.uint32).reshape(n)
        self.head = Head.parse(head)

    def __len__(self) -> int:
        return self.logits.shape[0]

    def to_coco_results(self, image_id: int, category_ids: Sequence[int]) -> list[dict[str, Any]]:
        """COCO results entries with logits, as `gmmdet associate` reads them: bbox [x, y, w, h],
        category_id = category_ids[label] (the known categories in the ground truth's order)."""
        cats = list(category_ids)
        if len(self) and int(self.labels.max()) >= len(cats):
            raise ValueError(f"label {int(self.labels.max())} but only {len(cats)} category ids")
        out = []
        for b, s, lab, lg in zip(
            self.boxes.tolist(), self.scores.tolist(), self.labels.tolist(), self.logits.tolist(), strict=True
        ):
            out.append(
                {
                    "image_id": int(image_id),
                    "category_id": int(cats[lab]),
                    "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]],
                    "score": s,
                    "logits": lg,
                }
            )
        return out

"""Detections on a dataset to the file the offline toolkit reads: COCO results JSON with logits.

    cats = coco_category_ids("instances_train.json", known=50)
    with CocoResultsWriter("train_dets.json", cats) as out:
        for image_id, image in dataset:
            out.add(image_id, det.frame(det([image])[0]))

then `gmmdet associate --gt instances_train.json --detections train_dets.json --known 50
--mode train ...` (docs/pytorch.md, "Fitting a model from your own detector"). Entries are written as they
come, so a whole dataset never sits in memory.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from types import TracebackType

from .frame import Frame


def coco_category_ids(gt_json: str | os.PathLike[str], known: int | None = None) -> list[int]:
    """Category ids in the ground truth's `categories` order (gmmdet's class order), the first
    `known` of them when given."""
    with open(gt_json) as f:
        cats = [int(c["id"]) for c in json.load(f)["categories"]]
    if known is not None:
        if not 1 <= known <= len(cats):
            raise ValueError(f"known={known} but {gt_json} has {len(cats)} categories")
        cats = cats[:known]
    return cats


class CocoResultsWriter:
    """Writes to PATH.partial and renames it to PATH on `close()`; leaving a `with` block by an
    exception removes the partial file, so PATH is only ever a complete results file."""

    def __init__(self, path: str | os.PathLike[str], category_ids: Sequence[int]) -> None:
        self.path, self.category_ids = str(path), list(category_ids)
        self.count = 0
        self._partial = self.path + ".partial"
        self._f = open(self._partial, "w")
        self._f.write("[")

    def add(self, image_id: int, frame: Frame) -> None:
        for entry in frame.to_coco_results(image_id, self.category_ids):
            self._f.write(",\n" if self.count else "\n")
            json.dump(entry, self._f, allow_nan=False)
            self.count += 1

    def close(self) -> None:
        """Completes the file and renames it into place (again is harmless)."""
        if not self._f.closed:
            self._f.write("\n]\n")
            self._f.close()
            os.replace(self._partial, self.path)

    def abandon(self) -> None:
        """Removes the partial file; PATH is left as it was."""
        if not self._f.closed:
            self._f.close()
            os.remove(self._partial)

    def __enter__(self) -> CocoResultsWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abandon()

"""Frames to COCO results JSON with logits (numpy only)."""

import json

import numpy as np
import pytest

from gmmdet.export import CocoResultsWriter, coco_category_ids
from gmmdet.frame import Frame


def frame():
    return Frame(
        boxes=[[10, 20, 40, 80], [0, 0, 5, 5]],
        scores=[0.9, 0.4],
        labels=[2, 0],
        logits=[[1.5, -2.0, 3.25, 0.0], [4.0, 0.5, -1.0, 2.0]],
    )


def test_frame_to_coco_results():
    out = frame().to_coco_results(7, [3, 5, 9])
    assert out == [
        {
            "image_id": 7,
            "category_id": 9,
            "bbox": [10.0, 20.0, 30.0, 60.0],
            "score": pytest.approx(0.9),
            "logits": [1.5, -2.0, 3.25, 0.0],
        },
        {
            "image_id": 7,
            "category_id": 3,
            "bbox": [0.0, 0.0, 5.0, 5.0],
            "score": pytest.approx(0.4),
            "logits": [4.0, 0.5, -1.0, 2.0],
        },
    ]
    with pytest.raises(ValueError, match="label 2 but only 2 category ids"):
        frame().to_coco_results(7, [3, 5])


def test_frame_checks_shapes():
    with pytest.raises(ValueError):
        Frame(boxes=np.zeros((3, 4)), scores=np.zeros(2), labels=np.zeros(2), logits=np.zeros((2, 4)))
    empty = Frame(boxes=np.zeros((0, 4)), scores=[], labels=[], logits=np.zeros((0, 4)))
    assert len(empty) == 0 and empty.to_coco_results(1, [1]) == []


def test_writer_streams_a_valid_file(tmp_path):
    path = tmp_path / "dets.json"
    with CocoResultsWriter(path, [3, 5, 9]) as w:
        w.add(1, frame())
        w.add(2, Frame(boxes=np.zeros((0, 4)), scores=[], labels=[], logits=np.zeros((0, 4))))
        w.add(3, frame())
        assert not path.exists()  # complete files only
    got = json.loads(path.read_text())
    assert [d["image_id"] for d in got] == [1, 1, 3, 3] and w.count == 4
    assert got[2] == frame().to_coco_results(3, [3, 5, 9])[0]


def test_writer_leaves_nothing_behind_on_error(tmp_path):
    path = tmp_path / "dets.json"
    bad = frame()
    bad.logits[0, 1] = np.nan
    with pytest.raises(ValueError):
        with CocoResultsWriter(path, [3, 5, 9]) as w:
            w.add(1, frame())
            w.add(2, bad)  # JSON has no NaN: refused, not written as a bare token
    assert list(tmp_path.iterdir()) == []


def test_category_ids_in_file_order(tmp_path):
    gt = tmp_path / "gt.json"
    gt.write_text(json.dumps({"categories": [{"id": 40}, {"id": 2}, {"id": 17}], "images": [], "annotations": []}))
    assert coco_category_ids(gt) == [40, 2, 17]
    assert coco_category_ids(gt, known=2) == [40, 2]
    with pytest.raises(ValueError, match="known=4"):
        coco_category_ids(gt, known=4)

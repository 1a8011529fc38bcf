"""One frame of detections in gmmdet's layout, the unit the scorer service and the offline
toolkit take (numpy only).

gmmdet's layout is the authors': labels 0..N-1 are the known classes; a softmax head's logit
vector is the N known-class logits then the background logit (D = N + 1, background last), a
sigmoid head's is the N known-class logits (D = N).
"""

from __future__ import annotations

import math
import numbers
import reprlib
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
    and is stored as a `Head`. A shape that is not exactly the one below, a label that is not
    an integer in [0, 2**32 - 1], numbers that are not real (complex, text), or a finite box or
    score beyond float32's range is a ValueError naming it (a reshape or a cast would pair one
    detection's numbers with another's, make a label another class, drop an imaginary part,
    parse text or make a number infinite). Logits beyond float32's range become infinite: the
    scorer flags those detections INVALID_INPUT."""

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
        logits = checked_reals("logits", logits, overflow_ok=True)
        if logits.ndim != 2:
            raise ValueError(f"logits must be [n, D], got shape {logits.shape}")
        n = logits.shape[0]
        self.logits = np.ascontiguousarray(logits)
        self.boxes = np.ascontiguousarray(checked_rows("boxes", boxes, (n, 4)))
        self.scores = np.ascontiguousarray(checked_rows("scores", scores, (n,)))
        self.labels = np.ascontiguousarray(checked_labels(labels, n))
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


_U32_MAX = 2**32 - 1
_F32_MAX = float(np.finfo(np.float32).max)  # 3.4028235e38


def checked_reals(name: str, value: ArrayLike, overflow_ok: bool = False) -> np.ndarray:
    """`value` as float32, any shape; else a ValueError naming it: only real numbers (bool,
    integer or floating arrays, or object arrays of real numbers) are taken, never complex ones
    (a cast drops the imaginary part) nor text (a cast parses it). A finite number beyond
    float32's range (a cast makes it infinite) is refused naming its place, unless
    `overflow_ok`."""
    a = np.asarray(value)
    kind = a.dtype.kind
    if kind == "O":
        flat = a.ravel()
        for i, x in enumerate(flat):
            if not isinstance(x, numbers.Real):
                raise ValueError(f"{_place(name, a.shape, i)} = {reprlib.repr(x)}: not a real number")
        pairs = [_as_float(x) for x in flat]
        f = np.array([v for v, _ in pairs], dtype=np.float64).reshape(a.shape)
        finite = np.array([ok for _, ok in pairs], dtype=bool).reshape(a.shape)
    elif kind in "biu" or (kind == "f" and a.dtype.itemsize <= 4):
        return a.astype(np.float32, copy=False)  # every value fits
    elif kind == "f":
        f, finite = a, np.isfinite(a)
    else:
        raise ValueError(f"{name} must be real numbers, got an array of {a.dtype}")
    with np.errstate(over="ignore"):
        out = f.astype(np.float32)
    if not overflow_ok:
        over = finite & np.isinf(out)
        if over.any():
            i = int(np.argmax(over.ravel()))
            x = a.ravel()[i]
            shown = str(x) if isinstance(x, np.generic) else reprlib.repr(x)
            raise ValueError(
                f"{_place(name, a.shape, i)} = {shown}: beyond float32's range (at most {_F32_MAX:.8g} in magnitude)"
            )
    return out


def _as_float(x: numbers.Real) -> tuple[float, bool]:
    """A real number as a float (infinite when it is too large for one) and whether it was
    finite as given."""
    try:
        f = float(x)
    except OverflowError:  # an int or a fraction beyond float64
        return (math.inf if x > 0 else -math.inf), True
    return f, math.isfinite(f)


def _place(name: str, shape: tuple[int, ...], i: int) -> str:
    """`name[j, k]`: where the i-th element of an array of `shape` is."""
    if not shape:
        return name
    return f"{name}[{', '.join(str(int(j)) for j in np.unravel_index(i, shape))}]"


def checked_rows(name: str, value: ArrayLike, shape: tuple[int, ...]) -> np.ndarray:
    """`value` as float32 of exactly `shape` (an empty array too when it has no rows); a
    reshape would silently pair one detection's numbers with another's. Only real numbers
    within float32's range (`checked_reals`)."""
    a = checked_reals(name, value)
    if a.shape != shape and not (shape[0] == 0 and a.size == 0):
        want = ", ".join(["n" if i == 0 else str(d) for i, d in enumerate(shape)])
        raise ValueError(f"{name} must be [{want}] with n = {shape[0]}, got shape {a.shape}")
    return a.reshape(shape)


def checked_labels(value: ArrayLike, n: int) -> np.ndarray:
    """`value` as [n] uint32; else a ValueError naming the first label that is not an integer
    in [0, 2**32 - 1] (a cast would wrap it into another class: 2**40 into class 0)."""
    a = np.asarray(value)
    if a.shape != (n,) and not (n == 0 and a.size == 0):
        raise ValueError(f"labels must be [n] with n = {n}, got shape {a.shape}")
    a = a.reshape(n)
    kind = a.dtype.kind
    if kind in "bu" and a.dtype.itemsize <= 4:
        return a.astype(np.uint32, copy=False)  # every value is one (a Frame's labels, uint32)
    if kind in "iu":
        if not n or (a.min() >= 0 and a.max() <= _U32_MAX):
            return a.astype(np.uint32, copy=False)
        ok = (a >= 0) & (a <= _U32_MAX)
    elif kind == "f":
        f = a.astype(np.float64)  # exact for every float32 (2**32 - 1 is not one)
        ok = (f >= 0) & (f <= _U32_MAX) & (f == np.floor(f))  # NaN fails every comparison
    elif kind == "O":
        ok = np.fromiter((_is_label(x) for x in a), dtype=bool, count=n)
    else:
        raise ValueError(f"labels must be integers in [0, 2**32 - 1], got an array of {a.dtype}")
    if not ok.all():
        i = int(np.argmin(ok))
        x = a[i].item() if isinstance(a[i], np.generic) else a[i]
        raise ValueError(f"labels[{i}] = {x!r}: a label must be an integer in [0, 2**32 - 1]")
    return a.astype(np.uint32)


def _is_label(x: object) -> bool:
    """One label of an object array (Python ints beyond int64, mixed types)."""
    if isinstance(x, (int, np.integer)):
        return 0 <= int(x) <= _U32_MAX
    if isinstance(x, (float, np.floating)):
        return math.isfinite(x) and x == math.floor(x) and 0 <= x <= _U32_MAX
    return False

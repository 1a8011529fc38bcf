"""Open-set scenes of real handwriting: scikit-learn's bundled digits over cluttered backgrounds.

    scenes = make_scenes(Spec(images=..., size=128), digits=pool, seed=0)
    write_set(scenes, "DIR/trainval", categories())

A scene is an RGB image (uint8, [size, size, 3]) with 1 to `max_digits` upscaled digit scans
placed at random positions and scales, over a textured background with unannotated clutter:
strokes, bars that occlude digits, and "near-misses" (fragments of digits, half a scan, which
a detector should not call a digit). Later digits may overlap and hide part of earlier ones.
Ground truth is COCO instances JSON: categories "0".."9" in that order (ids 1..10), so `--known 6`
makes digits 0-5 the known classes and 6-9 the unknown ones. Boxes are the extent of a digit's
ink as placed, occluded or not.

The 1797 scans are divided once into disjoint pools (`digit_pools`): the trainval scenes and the
test scenes never share a scan, so the test measures unseen handwriting. Everything is a function
of its seed (numpy's PCG64), byte for byte.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from sklearn.datasets import load_digits

CLASSES = [str(d) for d in range(10)]


@dataclass(frozen=True)
class Spec:
    """What a set of scenes looks like."""

    images: int
    size: int = 128
    max_digits: int = 4
    min_side: int = 20  # a digit's side in pixels, before aspect jitter
    max_side: int = 44
    near_misses: int = 2  # at most, per scene
    # Near-misses are halves of the scans of digits below this: the known digits' in trainval
    # scenes, so that no part of an unknown digit is seen in training (the paper's protocol).
    fragment_digits: int = 10
    occluders: int = 2  # at most, per scene


@dataclass(frozen=True)
class Pool:
    """Digit scans in [0, 1], shape [n, 8, 8], with their labels [n]."""

    scans: np.ndarray
    labels: np.ndarray


def categories() -> list[dict]:
    return [{"id": i + 1, "name": name, "supercategory": "digit"} for i, name in enumerate(CLASSES)]


def digit_pools(test_fraction: float = 0.3, seed: int = 0) -> tuple[Pool, Pool]:
    """The trainval and the test pool: disjoint, stratified by digit, from one seeded shuffle."""
    digits = load_digits()
    scans, labels = digits.images.astype(np.float32) / 16.0, digits.target.astype(np.int64)
    rng = np.random.default_rng(seed)
    test = np.zeros(len(labels), dtype=bool)
    for d in range(10):
        idx = rng.permutation(np.flatnonzero(labels == d))
        test[idx[: round(test_fraction * len(idx))]] = True
    return Pool(scans[~test], labels[~test]), Pool(scans[test], labels[test])


def make_scenes(spec: Spec, pool: Pool, seed: int) -> tuple[np.ndarray, list[list[dict]]]:
    """`spec.images` scenes [n, size, size, 3] and, per scene, its objects (bbox xywh, digit)."""
    rng = np.random.default_rng(seed)
    images = np.empty((spec.images, spec.size, spec.size, 3), dtype=np.uint8)
    objects = []
    for i in range(spec.images):
        images[i], objs = _scene(spec, pool, rng)
        objects.append(objs)
    return images, objects


def write_set(images: np.ndarray, objects: list[list[dict]], out_dir: str, name: str) -> str:
    """OUT/NAME.json (COCO instances) and OUT/NAME.npy (the images, in image-id order); returns
    the JSON's path. Both written to a temporary name and renamed."""
    os.makedirs(out_dir, exist_ok=True)
    n, h, w, _ = images.shape
    anns, imgs = [], []
    for i, objs in enumerate(objects):
        imgs.append({"id": i + 1, "file_name": f"{name}_{i + 1:06d}.png", "width": w, "height": h})
        for o in objs:
            x, y, bw, bh = o["bbox"]
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": i + 1,
                    "category_id": o["digit"] + 1,
                    "bbox": [x, y, bw, bh],
                    "area": bw * bh,
                    "iscrowd": 0,
                }
            )
    gt = {"images": imgs, "annotations": anns, "categories": categories()}
    json_path, npy_path = os.path.join(out_dir, f"{name}.json"), os.path.join(out_dir, f"{name}.npy")
    with open(json_path + ".partial", "w") as f:
        json.dump(gt, f)
    with open(npy_path + ".partial", "wb") as f:
        np.save(f, images)
    os.replace(npy_path + ".partial", npy_path)
    os.replace(json_path + ".partial", json_path)
    return json_path


def _scene(spec: Spec, pool: Pool, rng: np.random.Generator) -> tuple[np.ndarray, list[dict]]:
    s = spec.size
    img = _background(s, rng)
    fragment_scans = pool.scans[pool.labels < spec.fragment_digits]
    for _ in range(rng.integers(0, spec.near_misses + 1)):
        fragment = _fragment(fragment_scans[rng.integers(len(fragment_scans))], rng)
        _paint(img, fragment, _ink(rng), _place(fragment.shape, [], rng, s))
    objs = []
    for _ in range(rng.integers(1, spec.max_digits + 1)):
        k = rng.integers(len(pool.labels))
        side = rng.integers(spec.min_side, spec.max_side + 1)
        aspect = rng.uniform(0.75, 1.25)
        glyph = _upscale(pool.scans[k], max(8, round(side * aspect)), side)
        at = _place(glyph.shape, [o["bbox"] for o in objs], rng, s)
        box = None if at is None else _paint(img, glyph, _ink(rng), at)
        if box is not None:
            objs.append({"bbox": box, "digit": int(pool.labels[k])})
    for _ in range(rng.integers(0, spec.occluders + 1)):
        _occlude(img, rng, s)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8), objs


def _background(s: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth noise and a few gratings, tinted: texture at several scales, and some strokes."""
    base = rng.uniform(0.1, 0.6, size=3)
    noise = ndimage.gaussian_filter(rng.normal(size=(s, s)), sigma=rng.uniform(1.0, 6.0))
    noise /= np.abs(noise).max() + 1e-6
    yy, xx = np.mgrid[0:s, 0:s] / s
    grating = np.zeros((s, s))
    for _ in range(rng.integers(0, 3)):
        f, th, ph = rng.uniform(2, 12), rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
        grating += np.sin(2 * np.pi * f * (xx * np.cos(th) + yy * np.sin(th)) + ph)
    tex = 0.15 * noise + 0.05 * grating
    img = np.clip(base[None, None, :] + tex[..., None] * rng.uniform(0.5, 1.5, size=3), 0, 1)
    for _ in range(rng.integers(0, 6)):
        _stroke(img, rng, s)
    return img


def _stroke(img: np.ndarray, rng: np.random.Generator, s: int) -> None:
    """An anti-aliased line segment, drawn within its own bounding box."""
    (x0, y0), (x1, y1) = rng.uniform(0, s, size=(2, 2))
    width = rng.uniform(0.8, 2.5)
    colour = rng.uniform(0, 1, size=3)
    top, left = int(max(0, min(y0, y1) - 3)), int(max(0, min(x0, x1) - 3))
    bottom, right = int(min(s, max(y0, y1) + 4)), int(min(s, max(x0, x1) + 4))
    yy, xx = np.mgrid[top:bottom, left:right]
    dx, dy = x1 - x0, y1 - y0
    t = np.clip(((xx - x0) * dx + (yy - y0) * dy) / (dx * dx + dy * dy + 1e-6), 0, 1)
    dist = np.hypot(xx - (x0 + t * dx), yy - (y0 + t * dy))
    alpha = np.clip(width - dist, 0, 1)[..., None]
    region = img[top:bottom, left:right]
    region[:] = region * (1 - alpha) + alpha * colour


def _upscale(scan: np.ndarray, w: int, h: int) -> np.ndarray:
    """Bilinear to [h, w], in [0, 1]."""
    return np.clip(ndimage.zoom(scan, (h / 8.0, w / 8.0), order=1, mode="nearest"), 0, 1)


def _fragment(scan: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Half a scan (top, bottom, left or right), upscaled: looks like ink, is no digit."""
    half = [scan[:4], scan[4:], scan[:, :4], scan[:, 4:]][rng.integers(4)]
    side = rng.integers(14, 34)
    zh, zw = side / 8.0, side / 8.0
    return np.clip(ndimage.zoom(half, (zh, zw), order=1, mode="nearest"), 0, 1)


def _ink(rng: np.random.Generator) -> np.ndarray:
    """An ink colour far from mid-grey, light or dark."""
    return rng.uniform(0.75, 1.0, size=3) if rng.random() < 0.5 else rng.uniform(0.0, 0.2, size=3)


def _place(shape: tuple[int, int], boxes: list[list[float]], rng: np.random.Generator, s: int) -> tuple | None:
    """A top-left corner for a glyph of `shape` whose box overlaps none of `boxes` by more than
    IoU 0.3 (partial occlusion, never a digit hidden whole); None after 20 tries."""
    h, w = shape
    for _ in range(20):
        y, x = int(rng.integers(0, s - h + 1)), int(rng.integers(0, s - w + 1))
        if all(_iou((x, y, w, h), b) <= 0.3 for b in boxes):
            return y, x
    return None


def _iou(a: tuple | list, b: tuple | list) -> float:
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def _paint(img: np.ndarray, glyph: np.ndarray, ink: np.ndarray, at: tuple | None) -> list | None:
    """Blends the glyph in with its top-left corner at `at`; the ink's box as COCO xywh (None if
    it has none, or `at` is None)."""
    if at is None:
        return None
    (y, x), (h, w) = at, glyph.shape
    alpha = glyph[..., None]
    region = img[y : y + h, x : x + w]
    region[:] = region * (1 - alpha) + alpha * ink
    rows, cols = np.flatnonzero(glyph.max(1) > 0.25), np.flatnonzero(glyph.max(0) > 0.25)
    if len(rows) == 0:
        return None
    x0, y0 = x + cols[0], y + rows[0]
    return [float(x0), float(y0), float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)]


def _occlude(img: np.ndarray, rng: np.random.Generator, s: int) -> None:
    """A flat bar across part of the image: hides whatever is below."""
    h, w = (rng.integers(3, 10), rng.integers(10, s // 2))
    if rng.random() < 0.5:
        h, w = w, h
    y, x = rng.integers(0, s - h + 1), rng.integers(0, s - w + 1)
    img[y : y + h, x : x + w] = rng.uniform(0, 1, size=3)

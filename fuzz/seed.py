"""Writes the fuzz seed corpus: fuzz/corpus/<target>/ (small valid and near-valid inputs).

    .venv/bin/python fuzz/seed.py         # numpy, scikit-learn, safetensors

npz files by numpy (np.savez, np.savez_compressed, Fortran order, every dtype gmmdet reads),
JSON as the authors' code writes it (bare NaN / Infinity), and model files by
gmmdet.model_file.save_sklearn, with and without a content hash (a mutated hashed model fails at
the hash; the unhashed copies let the fuzzer reach the validation behind it).
"""

from __future__ import annotations

import io
import os
import shutil
import struct
import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file
from sklearn.mixture import GaussianMixture

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "python"))
from gmmdet import model_file  # noqa: E402

CORPUS = os.path.join(HERE, "corpus")


def out(target: str, name: str, data: bytes) -> None:
    with open(os.path.join(CORPUS, target, name), "wb") as f:
        f.write(data)


def npz(compressed: bool = False, **arrays) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def npz_seeds(r: np.random.Generator) -> None:
    n, d = 6, 4
    logits = r.normal(0, 3, (n, d))
    out(
        "npz_loader",
        "train.npz",
        npz(logits=logits, labels=np.arange(n) % 3, scores=r.uniform(size=n), ious=r.uniform(size=n)),
    )
    out(
        "npz_loader",
        "val_compressed.npz",
        npz(True, logits=logits.astype(np.float32), type=(np.arange(n) % 4).astype(np.uint8)),
    )
    out("npz_loader", "fortran.npz", npz(logits=np.asfortranarray(logits), type=np.arange(n) % 4))
    out("npz_loader", "big_endian.npz", npz(logits=logits.astype(">f8"), labels=(np.arange(n) % 2).astype(">i4")))
    out(
        "npz_loader",
        "narrow_ints.npz",
        npz(
            logits=logits.astype(np.float32),
            labels=(np.arange(n) % 3).astype(np.int8),
            type=(np.arange(n) % 4).astype(np.uint16),
            scores=np.ones(n, dtype=bool),
        ),
    )
    out("npz_loader", "nan.npz", npz(logits=np.where(np.eye(n, d) > 0, np.nan, logits)))
    out("npz_loader", "one_row.npz", npz(logits=np.zeros((1, 1)), type=np.zeros(1, dtype=np.int64)))
    out("npz_loader", "bad_shape.npz", npz(logits=np.zeros(3)))
    out("npz_loader", "ragged_len.npz", npz(logits=logits, labels=np.zeros(n + 1, dtype=np.int64)))


def json_seeds() -> None:
    seeds = {
        "train.json": '{"logits": [[1.5, -2, 3e2], [NaN, Infinity, -Infinity]], "labels": [0, 1],'
        ' "scores": [0.9, 0.8], "ious": [0.7, null]}',
        "val.json": '{"type": [0, 3], "logits": [[1, 2], [3, 4]], "extra": {"a": ["NaN", [1]]}}',
        "ragged.json": '{"logits": [[1, 2], [1], []], "labels": [0, 0, 0]}',
        "empty.json": '{"logits": []}',
        "null.json": '{"logits": null, "labels": [1.5, -1, 1e300]}',
        "dup.json": '{"logits": [[1]], "logits": [[2]]}',
        "array.json": "[[[1, 2]], [0], [1], [0.5], [0.5]]",
        "strings.json": '{"logits": [[1]], "type": ["0"], "s": "\\"NaN\\\\"}',
    }
    for name, text in seeds.items():
        out("json_loader", name, text.encode())


def model_seeds(r: np.random.Generator) -> None:
    tmp = os.path.join(CORPUS, "model_loader", "tmp.safetensors")

    def x(centre):
        return r.normal(centre, 1, (40, 3))

    variants = {
        "softmax_k2.safetensors": ([GaussianMixture(2, random_state=0).fit(x(0)), None], "softmax", None),
        "sigmoid_k1.safetensors": ([GaussianMixture(1, random_state=0).fit(x(i)) for i in range(3)], "sigmoid", -7.5),
    }
    for name, (gmms, head, thr) in variants.items():
        model_file.save_sklearn(tmp, gmms, head=head, threshold=thr, class_names=[f"c{i}" for i in range(len(gmms))])
        with open(tmp, "rb") as f:
            out("model_loader", name, f.read())
        # The same file as written before content hashes existed.
        with safe_open(tmp, framework="numpy") as f:
            meta = dict(f.metadata())
        del meta[model_file.HASH_KEY]
        save_file(load_file(tmp), tmp, metadata=meta)
        with open(tmp, "rb") as f:
            out("model_loader", "unhashed_" + name, f.read())
    os.remove(tmp)


def serve_batch_seeds(r: np.random.Generator) -> None:
    """Logit batches as `checks.rs`'s serve_batch decodes them: a mode byte (odd: the header as
    given), the 48-byte header (little endian), then the payload words."""

    def batch(n: int, d: int, logits: np.ndarray, version: int = 1, head: int = 0) -> bytes:
        header = b"\x01" + struct.pack("<IIQQQQII", version, head, 7, 1, 0, 0, n, d)
        meta = np.zeros((n, 6), "<u4")
        meta[:, 5] = np.arange(n) % 3  # labels
        return header + meta.tobytes() + logits.astype("<f4").tobytes()

    near = np.full((5, 4), -5.0) + r.normal(0, 0.5, (5, 4))
    near[np.arange(5), np.arange(5) % 3] += 10
    out("serve_batch", "ok_five.bin", batch(5, 4, near))
    with_nan = near.copy()
    with_nan[1, 2] = np.nan
    with_nan[3, 0] = 1e20  # finite, but its likelihood overflows f32
    out("serve_batch", "ok_invalid_rows.bin", batch(5, 4, with_nan))
    out("serve_batch", "ok_empty.bin", batch(0, 4, np.zeros((0, 4))))
    out("serve_batch", "mismatch.bin", batch(2, 5, np.zeros((2, 5))))
    out("serve_batch", "malformed.bin", batch(9, 4, np.zeros((2, 4))))
    out("serve_batch", "version.bin", batch(1, 4, np.zeros((1, 4)), version=2))


def main() -> None:
    for t in ["model_loader", "json_loader", "npz_loader", "serve_batch"]:
        shutil.rmtree(os.path.join(CORPUS, t), ignore_errors=True)
        os.makedirs(os.path.join(CORPUS, t))
    r = np.random.default_rng(0)
    npz_seeds(r)
    json_seeds()
    model_seeds(r)
    serve_batch_seeds(r)


if __name__ == "__main__":
    main()

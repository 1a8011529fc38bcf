"""gmmdet model files from numpy: safetensors tensors plus JSON metadata under key "gmmdet".

Tensors, per known class ``i`` that has a GMM (all float64):
  class_{i}.weights             [k]
  class_{i}.means               [k, D]
  class_{i}.precisions_cholesky [k, D, D], upper triangular (scikit-learn's precisions_cholesky_)
The metadata schema is ModelMeta in crates/gmmdet-core/src/model.rs; FORMAT_VERSION must match. Under the key
"gmmdet.sha256", the content hash (``content_hash``; docs/model-file.md), written by
``save_sklearn`` and verified by ``load``.

The metadata's ``"head"`` is "softmax" or "sigmoid" in the file; ``load`` returns it as a
`gmmdet.schema.Head`, and ``save_sklearn`` takes a `Head` or either name.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, TypedDict

import numpy as np
from numpy.typing import ArrayLike
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from .schema import Head, HeadLike

FORMAT_VERSION = 1
META_KEY = "gmmdet"
HASH_KEY = "gmmdet.sha256"
# numpy dtype -> safetensors dtype name, as the hash spells it.
_DTYPE_NAMES = {
    np.dtype(np.float64): "F64",
    np.dtype(np.float32): "F32",
    np.dtype(np.int64): "I64",
    np.dtype(np.int32): "I32",
    np.dtype(np.uint8): "U8",
    np.dtype(np.bool_): "BOOL",
}


def content_hash(meta_json: str, tensors: Mapping[str, np.ndarray]) -> str:
    """SHA-256 (lowercase hex) over, each item preceded by its length in bytes as a little-endian
    u64: the metadata string (UTF-8), then for every tensor in ascending byte order of name: its
    name, its safetensors dtype name, its shape (each dimension a little-endian u64) and its data
    (little-endian, C order). The same definition as ``content_hash`` in crates/gmmdet-core/src/model.rs."""
    h = hashlib.sha256()

    def item(b: bytes) -> None:
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)

    item(meta_json.encode("utf-8"))
    for name in sorted(tensors, key=lambda n: n.encode("utf-8")):
        a = np.asarray(tensors[name])
        item(name.encode("utf-8"))
        item(_DTYPE_NAMES[a.dtype].encode("ascii"))
        item(b"".join(int(d).to_bytes(8, "little") for d in a.shape))
        item(np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes())
    return h.hexdigest()


class FittedGaussianMixture(Protocol):
    """What ``save_sklearn`` reads of a fitted scikit-learn ``GaussianMixture``."""

    weights_: np.ndarray
    means_: np.ndarray
    precisions_cholesky_: np.ndarray
    covariance_type: str


class Gmm(TypedDict):
    """One class's mixture as ``load`` returns it (float64 arrays, shapes as above)."""

    weights: np.ndarray
    means: np.ndarray
    precisions_cholesky: np.ndarray


class Model(TypedDict):
    """What ``load`` returns: the metadata (ModelMeta, ``"head"`` as a `Head`) and one entry
    per known class, None for a class without a GMM."""

    meta: dict[str, Any]
    gmms: list[Gmm | None]


def save_sklearn(
    path: str,
    gmms: Sequence[FittedGaussianMixture | None],
    head: HeadLike = Head.SOFTMAX,
    class_names: Sequence[str] | None = None,
    threshold: float | None = None,
) -> None:
    """Write one fitted ``GaussianMixture(covariance_type='full')`` per known class (None for a
    class without a GMM, as the authors' code leaves them) to a gmmdet model file. `head` is a
    `Head`, or its name "softmax" / "sigmoid" (the older spelling, still taken)."""
    head = Head.parse(head)
    fitted = [g for g in gmms if g is not None]
    if not fitted:
        raise ValueError("no class has a GMM")
    dim = int(fitted[0].means_.shape[1])
    n = head.known_classes(dim)
    if len(gmms) != n:
        raise ValueError(f"a {head.label} head with logit dimension {dim} has {n} known classes, got {len(gmms)} GMMs")
    if class_names is not None and len(class_names) != n:
        raise ValueError(f"{len(class_names)} class names for {n} classes")
    tensors: dict[str, np.ndarray] = {}
    classes: list[dict[str, Any]] = []
    ks: set[int] = set()
    for i, g in enumerate(gmms):
        info: dict[str, Any] = {"has_gmm": g is not None}
        if class_names is not None:
            info["name"] = str(class_names[i])
        classes.append(info)
        if g is None:
            continue
        if getattr(g, "covariance_type", None) != "full":
            raise ValueError(f"class {i}: only covariance_type='full' is supported")
        p = np.asarray(g.precisions_cholesky_, dtype=np.float64)
        if p.shape[1:] != (dim, dim):
            raise ValueError(f"class {i}: logit dimension {p.shape[1]} != {dim}")
        below = np.abs(np.tril(p, -1)).max(initial=0.0)
        if below > 1e-12 * np.abs(p).max():
            raise ValueError(f"class {i}: precisions_cholesky_ is not upper triangular")
        k = p.shape[0]
        ks.add(k)
        tensors[f"class_{i}.weights"] = np.ascontiguousarray(g.weights_, dtype=np.float64)
        tensors[f"class_{i}.means"] = np.ascontiguousarray(g.means_, dtype=np.float64)
        tensors[f"class_{i}.precisions_cholesky"] = np.ascontiguousarray(np.triu(p))
    import sklearn

    meta = {
        "format_version": FORMAT_VERSION,
        "head": head.label,
        "dim": dim,
        "num_classes": n,
        "classes": classes,
        "components": ks.pop() if len(ks) == 1 else None,
        "threshold": None if threshold is None else float(threshold),
        "producer": f"scikit-learn {sklearn.__version__}",
    }
    meta_json = json.dumps(meta)
    save_file(tensors, path, metadata={META_KEY: meta_json, HASH_KEY: content_hash(meta_json, tensors)})


def load(path: str) -> Model:
    """Read a model file: ``{"meta": dict, "gmms": [None | {"weights", "means", "precisions_cholesky"}]}``,
    with ``meta["head"]`` a `Head`."""
    with safe_open(path, framework="numpy") as f:
        metadata = f.metadata() or {}
    raw = metadata.get(META_KEY)
    if raw is None:
        raise ValueError(f"{path}: not a gmmdet model file")
    extra = sorted(set(metadata) - {META_KEY, HASH_KEY})
    if extra:
        # A changed byte in the hash's key must not pass for a file without one.
        raise ValueError(f"{path}: invalid model: unexpected metadata key {extra[0]!r}")
    t = load_file(path)
    stored = metadata.get(HASH_KEY)
    if stored is None:
        # Files written before the hash existed; `gmmdet rehash` adds one.
        warnings.warn(
            f"{path}: model has no content hash, so corruption cannot be detected; `gmmdet rehash` adds one",
            stacklevel=2,
        )
    elif stored != (computed := content_hash(raw, t)):
        raise ValueError(
            f"{path}: corrupt model: its content hashes to sha256 {computed}, but the file records {stored!r}"
        )
    meta = json.loads(raw)
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {meta.get('format_version')} != {FORMAT_VERSION}")
    try:
        meta["head"] = Head.parse(meta.get("head"))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: invalid model: {e}") from None
    gmms: list[Gmm | None] = []
    for i, c in enumerate(meta["classes"]):
        if not c["has_gmm"]:
            gmms.append(None)
            continue
        gmms.append(
            Gmm(
                weights=t[f"class_{i}.weights"],
                means=t[f"class_{i}.means"],
                precisions_cholesky=t[f"class_{i}.precisions_cholesky"],
            )
        )
    return {"meta": meta, "gmms": gmms}


def score_samples(model: Model, x: ArrayLike) -> np.ndarray:
    """Per-class log-likelihoods ``[n, num_classes]`` in float64 (-inf where a class has no GMM),
    computed like scikit-learn's ``score_samples``."""
    x = np.asarray(x, dtype=np.float64)
    out = np.full((x.shape[0], len(model["gmms"])), -np.inf)
    d = x.shape[1]
    for i, g in enumerate(model["gmms"]):
        if g is None:
            continue
        p = g["precisions_cholesky"]
        y = np.einsum("nd,kde->nke", x, p) - np.einsum("kd,kde->ke", g["means"], p)[None]
        log_det = np.log(np.diagonal(p, axis1=1, axis2=2)).sum(axis=1)
        comp = -0.5 * (d * np.log(2 * np.pi) + (y**2).sum(axis=2)) + log_det + np.log(g["weights"])
        m = comp.max(axis=1, keepdims=True)
        out[:, i] = (m + np.log(np.exp(comp - m).sum(axis=1, keepdims=True)))[:, 0]
    return out

"""gmmdet.model_file against scikit-learn, and numpy reading models that the Rust side fitted."""

import hashlib
import json
import os
import struct
import subprocess
import warnings

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file, save_file
from sklearn.mixture import GaussianMixture

from gmmdet import model_file
from gmmdet.schema import Head


def blobs(seed, n=300, d=4):
    r = np.random.default_rng(seed)
    return np.concatenate([r.normal(0, 1, (n, d)), r.normal(4, 0.5, (n // 2, d))])


def test_export_round_trip_scores_like_sklearn(tmp_path):
    gmms = [GaussianMixture(3, random_state=0).fit(blobs(i)) for i in range(3)] + [None]
    path = str(tmp_path / "m.safetensors")
    model_file.save_sklearn(path, gmms, head="sigmoid", class_names=list("abcd"), threshold=-9.5)
    m = model_file.load(path)
    assert m["meta"]["num_classes"] == 4 and m["meta"]["components"] == 3
    assert m["meta"]["threshold"] == -9.5 and m["gmms"][3] is None
    x = np.concatenate([blobs(7)[:50], 30 * blobs(8)[:50]])
    per = model_file.score_samples(m, x)
    for i in range(3):
        np.testing.assert_allclose(per[:, i], gmms[i].score_samples(x), rtol=1e-10)
    assert np.all(np.isneginf(per[:, 3]))


def test_export_refuses_what_gmmdet_cannot_serve(tmp_path):
    path = str(tmp_path / "m.safetensors")
    diag = GaussianMixture(2, covariance_type="diag", random_state=0).fit(blobs(0))
    with pytest.raises(ValueError, match="full"):
        model_file.save_sklearn(path, [diag, None, None], head="softmax")
    full = GaussianMixture(2, random_state=0).fit(blobs(0))
    with pytest.raises(ValueError, match="known classes"):
        model_file.save_sklearn(path, [full], head="softmax")
    with pytest.raises(ValueError, match="no class"):
        model_file.save_sklearn(path, [None, None, None], head="softmax")


def test_head_is_a_head_and_takes_its_names(tmp_path):
    gmms = [GaussianMixture(2, random_state=0).fit(blobs(i, n=40, d=3)) for i in range(2)]
    by_name, by_head = tmp_path / "name.safetensors", tmp_path / "head.safetensors"
    model_file.save_sklearn(str(by_name), [*gmms, None], head="sigmoid")
    model_file.save_sklearn(str(by_head), [*gmms, None], head=Head.SIGMOID)
    metadata = []
    for path in (by_name, by_head):
        with safe_open(str(path), framework="numpy") as f:
            metadata.append(f.metadata())
    assert metadata[0] == metadata[1]  # the same model, the same hash
    assert json.loads(metadata[1]["gmmdet"])["head"] == "sigmoid"  # the file keeps the name
    assert model_file.load(str(by_head))["meta"]["head"] is Head.SIGMOID
    softmax = str(tmp_path / "softmax.safetensors")
    model_file.save_sklearn(softmax, gmms, head=Head.SOFTMAX)  # D = 3: two known classes
    assert model_file.load(softmax)["meta"]["head"] is Head.SOFTMAX
    with pytest.raises(ValueError, match="'softmax' or 'sigmoid'"):
        model_file.save_sklearn(softmax, gmms, head="tanh")


def test_numpy_reads_a_gmmdet_fitted_model_identical_to_sklearn(tmp_path, gmmdet_bin_path):
    # gmmdet fits the authors' way; the same fit in scikit-learn gives the same mixture.
    r = np.random.default_rng(3)
    x0, x1 = blobs(1, d=3), blobs(2, d=3) + 10
    logits = np.concatenate([x0, x1])
    labels = [0] * len(x0) + [1] * len(x1)
    train = tmp_path / "train.json"
    train.write_text(
        json.dumps(
            {
                "logits": logits.tolist(),
                "labels": labels,
                "scores": [0.9] * len(labels),
                "ious": r.uniform(0.7, 1, len(labels)).tolist(),
            }
        )
    )
    out = tmp_path / "m.safetensors"
    subprocess.run(
        [gmmdet_bin_path, "fit", "--train", str(train), "--out", str(out), "--components", "4", "--head", "sigmoid"],
        check=True,
    )
    m = model_file.load(str(out))
    assert m["meta"]["producer"].startswith("gmmdet")
    for i, x in enumerate([x0, x1]):
        sk = GaussianMixture(4, covariance_type="full", max_iter=200, n_init=2, random_state=0).fit(x)
        np.testing.assert_allclose(model_file.score_samples(m, x)[:, i], sk.score_samples(x), rtol=1e-6)


def readme_hash(path):
    """(stored, recomputed) content hash, read from the raw bytes by docs/model-file.md's definition alone."""
    with open(path, "rb") as f:
        raw = f.read()
    n = int.from_bytes(raw[:8], "little")
    header, data = json.loads(raw[8 : 8 + n]), raw[8 + n :]
    meta = header.pop("__metadata__")
    h = hashlib.sha256()

    def item(b):
        h.update(struct.pack("<Q", len(b)))
        h.update(b)

    item(meta["gmmdet"].encode())
    for name in sorted(header, key=str.encode):
        t = header[name]
        item(name.encode())
        item(t["dtype"].encode())
        item(struct.pack(f"<{len(t['shape'])}Q", *t["shape"]))
        item(data[t["data_offsets"][0] : t["data_offsets"][1]])
    return meta.get("gmmdet.sha256"), h.hexdigest()


def strip_hash(src, dst):
    with safe_open(src, framework="numpy") as f:
        meta = dict(f.metadata())
    del meta[model_file.HASH_KEY]
    save_file(load_file(src), dst, metadata=meta)


def flipped(src, dst, i):
    with open(src, "rb") as f:
        b = bytearray(f.read())
    b[i] ^= 0x04
    with open(dst, "wb") as f:
        f.write(bytes(b))


def data_start(path):
    with open(path, "rb") as f:
        return 8 + int.from_bytes(f.read(8), "little")


def exported(tmp_path):
    path = str(tmp_path / "m.safetensors")
    gmms = [GaussianMixture(2, random_state=0).fit(blobs(i, n=40, d=3)) for i in range(2)] + [None]
    model_file.save_sklearn(path, gmms, head="sigmoid", threshold=-3.0)
    return path


def test_export_writes_the_content_hash_and_load_verifies_it(tmp_path):
    path = exported(tmp_path)
    stored, recomputed = readme_hash(path)
    assert stored == recomputed and len(stored) == 64
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model_file.load(path)
    bad = str(tmp_path / "bad.safetensors")
    size = os.path.getsize(path)
    for i in range(data_start(path), size, 7):
        flipped(path, bad, i)
        with pytest.raises(ValueError, match="bad.safetensors: corrupt model"):
            model_file.load(bad)
    old = str(tmp_path / "old.safetensors")
    strip_hash(path, old)
    with pytest.warns(UserWarning, match="old.safetensors: model has no content hash"):
        m = model_file.load(old)
    assert m["meta"]["threshold"] == -3.0


def test_rust_and_python_agree_on_the_content_hash(tmp_path, gmmdet_bin_path):
    def inspect(path):
        return subprocess.run([gmmdet_bin_path, "inspect", path], capture_output=True, text=True, check=False)

    # Python writes, Rust verifies; a changed byte is refused by both.
    py = exported(tmp_path)
    r = inspect(py)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    bad = str(tmp_path / "bad.safetensors")
    flipped(py, bad, data_start(py) + 5)
    r = inspect(bad)
    assert r.returncode == 1 and "bad.safetensors: corrupt model" in r.stderr, r.stderr
    # Rust writes (fit, and rehash of a file without a hash), Python and hashlib verify.
    train = tmp_path / "train.json"
    x = np.concatenate([blobs(1, n=60, d=3), blobs(2, n=60, d=3) + 10])
    train.write_text(
        json.dumps({"logits": x.tolist(), "labels": [0] * 90 + [1] * 90, "scores": [0.9] * 180, "ious": [0.9] * 180})
    )
    rs = str(tmp_path / "rs.safetensors")
    subprocess.run(
        [gmmdet_bin_path, "fit", "--train", str(train), "--out", rs, "--components", "2", "--head", "sigmoid"],
        check=True,
        capture_output=True,
    )
    old = str(tmp_path / "old.safetensors")
    strip_hash(py, old)
    rehashed = str(tmp_path / "rehashed.safetensors")
    subprocess.run([gmmdet_bin_path, "rehash", old, "--out", rehashed], check=True, capture_output=True)
    for path in [rs, rehashed]:
        stored, recomputed = readme_hash(path)
        assert stored == recomputed
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            model_file.load(path)
        flipped(path, bad, os.path.getsize(path) - 3)
        with pytest.raises(ValueError, match="corrupt model"):
            model_file.load(bad)

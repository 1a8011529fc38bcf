"""gmmdet.model_file against scikit-learn, and numpy reading models that the Rust side fitted."""

import json
import os
import subprocess

import numpy as np
import pytest
from sklearn.mixture import GaussianMixture

from gmmdet import model_file

BIN = os.environ.get("GMMDET_BIN")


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


@pytest.mark.skipif(BIN is None, reason="needs GMMDET_BIN (scripts/test sets it)")
def test_numpy_reads_a_gmmdet_fitted_model_identical_to_sklearn(tmp_path):
    # gmmdet fits the authors' way; the same fit in scikit-learn gives the same mixture.
    r = np.random.default_rng(3)
    x0, x1 = blobs(1, d=3), blobs(2, d=3) + 10
    logits = np.concatenate([x0, x1])
    labels = [0] * len(x0) + [1] * len(x1)
    train = tmp_path / "train.json"
    train.write_text(json.dumps({"logits": logits.tolist(), "labels": labels,
                                 "scores": [0.9] * len(labels), "ious": r.uniform(0.7, 1, len(labels)).tolist()}))
    out = tmp_path / "m.safetensors"
    subprocess.run([BIN, "fit", "--train", str(train), "--out", str(out), "--components", "4", "--head", "sigmoid"], check=True)
    m = model_file.load(str(out))
    assert m["meta"]["producer"].startswith("gmmdet")
    for i, x in enumerate([x0, x1]):
        sk = GaussianMixture(4, covariance_type="full", max_iter=200, n_init=2, random_state=0).fit(x)
        np.testing.assert_allclose(model_file.score_samples(m, x)[:, i], sk.score_samples(x), rtol=1e-6)

"""A short real training run: the Anchor loss pulls known-class logits onto their anchors.

scikit-learn's bundled digits (1797 real 8x8 scans, 10 classes); a small MLP trained twice from
the same initialisation and batches, once with cross-entropy alone and once with cross-entropy +
0.1 x Anchor loss (magnitude 5, anchors over the 10 logits: a plain classifier has no background).
"""

import numpy as np
import torch
from sklearn.datasets import load_digits
from sklearn.model_selection import train_test_split

from gmmdet.anchor_loss import anchor_distances, softmax_anchor_loss


def train(x, y, lam, epochs=60, seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(64, 64), torch.nn.ReLU(), torch.nn.Linear(64, 10))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        for idx in torch.randperm(len(x), generator=gen).split(64):
            opt.zero_grad()
            loss = softmax_anchor_loss(net(x[idx]), y[idx], lam=lam, background_index=None)
            loss.backward()
            opt.step()
    return net


def test_anchor_loss_clusters_known_logits_at_comparable_accuracy():
    torch.use_deterministic_algorithms(True)
    digits = load_digits()
    x_tr, x_te, y_tr, y_te = train_test_split(
        digits.data / 16.0, digits.target, test_size=0.3, random_state=0, stratify=digits.target
    )
    x_tr, x_te = torch.tensor(x_tr, dtype=torch.float32), torch.tensor(x_te, dtype=torch.float32)
    y_tr, y_te = torch.tensor(y_tr), torch.tensor(y_te)
    results = {}
    for name, lam in (("cross-entropy", 0.0), ("cross-entropy + 0.1 anchor", 0.1)):
        net = train(x_tr, y_tr, lam)
        with torch.no_grad():
            logits = net(x_te)
        correct = logits.argmax(1) == y_te
        dist = anchor_distances(logits[correct], y_te[correct]).numpy()
        results[name] = (correct.float().mean().item(), float(np.median(dist)), float(dist.mean()))
        print(
            f"{name:28s} test accuracy {results[name][0]:.4f}  distance to anchor: "
            f"median {results[name][1]:.2f}, mean {results[name][2]:.2f}"
        )
    (acc_ce, med_ce, mean_ce), (acc_a, med_a, mean_a) = results.values()
    assert acc_a >= acc_ce - 0.02, "the Anchor term must not cost accuracy"
    assert acc_a > 0.9
    assert med_a < 0.5 * med_ce and mean_a < 0.5 * mean_ce, "known-class logits must sit near their anchors"

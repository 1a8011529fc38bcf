"""gmmdet against scikit-learn (the authors' way) and a batched numpy scorer, on the same models
and data, one thread each; then fitting against scikit-learn.

    bench/python_side_by_side.sh [--quick] [--fit] [--fit-coco]

makes .venv if needed and runs this. Writes bench/results/python_side_by_side.{json,md} and prints
the ratios (how many times faster gmmdet is). Models are scikit-learn GaussianMixture fits on
synthetic anchor-clustered logits, exported with gmmdet.model_file, so all three score the same
mixtures.
"""

import os

# One thread for numpy / scikit-learn, as the figures in the issue are measured.
for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from sklearn.mixture import GaussianMixture  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "python"))
import run_dir  # noqa: E402  (bench/, this file's directory)

from gmmdet import Head, model_file  # noqa: E402

MODELS = [("VOC-sized k=5", 15, 5), ("VOC-sized k=15", 15, 15), ("COCO-sized k=5", 50, 5), ("COCO-sized k=15", 50, 15)]
BATCH = 100


def logits_for(classes, n, rng, spread=1.0):
    d = classes + 1
    c = rng.integers(0, classes, n)
    x = np.full((n, d), -5.0) + spread * rng.normal(0, 1.0, (n, d))
    x[np.arange(n), c] += 10.0
    return x, c


def fit_models(classes, k, rng, per_class=60, max_iter=10):
    """Real scikit-learn fits with the given shape (short EM: only the shape matters here)."""
    gmms = []
    for i in range(classes):
        x, _ = logits_for(classes, per_class, rng)
        x[:, :] = np.full(classes + 1, -5.0) + rng.normal(0, 1.0, x.shape)
        x[:, i] += 10
        gmms.append(GaussianMixture(k, covariance_type="full", max_iter=max_iter, random_state=0).fit(x))
    return gmms


def timeit(f, seconds):
    f()
    times = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(times) < 5:
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return 1e6 * float(np.median(times))


class NumpyScorer:
    """Every component at once, in float32: the fastest plain-numpy formulation we know."""

    def __init__(self, gmms):
        self.p = np.concatenate([g.precisions_cholesky_ for g in gmms]).astype(np.float32)
        self.mu = np.concatenate([g.means_ for g in gmms]).astype(np.float32)
        d = self.mu.shape[1]
        logdet = np.log(np.diagonal(self.p, axis1=1, axis2=2)).sum(axis=1)
        w = np.concatenate([np.log(g.weights_) for g in gmms])
        self.c = (w + logdet - 0.5 * d * np.log(2 * np.pi)).astype(np.float32)
        self.shape = (len(gmms), gmms[0].n_components)

    def __call__(self, x):
        y = np.matmul(x[None, :, :] - self.mu[:, None, :], self.p)  # (K, n, D)
        comp = self.c[:, None] - 0.5 * np.einsum("knd,knd->kn", y, y)  # (K, n)
        comp = comp.reshape(self.shape[0], self.shape[1], -1)  # (classes, k, n)
        m = comp.max(axis=1)
        ll = m + np.log(np.exp(comp - m[:, None, :]).sum(axis=1))
        return ll.max(axis=0)


def gmmdet_time(model_path, logits_path, seconds):
    out = subprocess.run(
        ["cargo", "bench", "-q", "--bench", "score_file", "--", model_path, logits_path, str(BATCH), str(seconds)],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def scoring(quick):
    rng = np.random.default_rng(0)
    secs = 0.2 if quick else 2.0
    rows, tmp = [], tempfile.mkdtemp()
    for name, classes, k in MODELS:
        gmms = fit_models(classes, k, rng)
        path = os.path.join(tmp, f"{classes}_{k}.safetensors")
        model_file.save_sklearn(path, gmms, head=Head.SOFTMAX)
        frames = [logits_for(classes, BATCH, rng, spread=2.0)[0] for _ in range(10)]
        data = os.path.join(tmp, f"{classes}_{k}.npz")
        np.savez(data, logits=np.concatenate(frames).astype(np.float32))
        x32 = [f.astype(np.float32) for f in frames]
        it = iter(range(10**9))

        def sk():
            x = frames[next(it) % 10]
            np.max([g.score_samples(x) for g in gmms], axis=0)

        ns = NumpyScorer(gmms)

        def npy():
            ns(x32[next(it) % 10])

        # The three agree (gmmdet within its documented f32 bound is tested elsewhere).
        np.testing.assert_allclose(
            ns(x32[0]), np.max([g.score_samples(frames[0]) for g in gmms], axis=0), rtol=1e-3, atol=1e-2
        )
        t_sk, t_np = timeit(sk, secs), timeit(npy, secs)
        g = gmmdet_time(path, data, secs)
        rows.append(
            {
                "model": name,
                "batch": BATCH,
                "sklearn_us": t_sk,
                "numpy_us": t_np,
                "gmmdet_us": g["median_us"],
                "gmmdet_p999_us": g["p999_us"],
                "gmmdet_kernel": g["kernel"],
                "speedup_vs_sklearn": t_sk / g["median_us"],
                "speedup_vs_numpy": t_np / g["median_us"],
            }
        )
        print(
            f"{name}: sklearn {t_sk:.0f} us, numpy {t_np:.0f} us, gmmdet {g['median_us']:.1f} us "
            f"-> {t_sk / g['median_us']:.0f}x vs sklearn, {t_np / g['median_us']:.1f}x vs numpy",
            flush=True,
        )
    return rows


def fitting(coco, quick):
    """Wall time of fitting: scikit-learn (authors' settings, 1 thread) vs `gmmdet fit`."""
    rows = []
    binary = os.path.join(ROOT, "target", "release", "gmmdet")
    subprocess.run(["cargo", "build", "--release", "-q"], cwd=ROOT, check=True)
    sizes = [("VOC-sized", 15, 400)] + ([("COCO-sized", 50, 400)] if coco else [])
    for name, classes, per_class in sizes:
        rng = np.random.default_rng(1)
        d = classes + 1
        xs = []
        for i in range(classes):
            x = np.full((per_class, d), -5.0) + rng.normal(0, 1.0, (per_class, d)) @ (
                np.eye(d) + 0.3 * rng.normal(0, 1, (d, d))
            )
            x[:, i] += 10 + rng.normal(0, 1, per_class)
            xs.append(x)
        tmp = tempfile.mkdtemp()
        train = os.path.join(tmp, "train.npz")
        np.savez(
            train,
            logits=np.concatenate(xs),
            labels=np.repeat(np.arange(classes), per_class),
            scores=np.full(classes * per_class, 0.9),
            ious=np.full(classes * per_class, 0.9),
        )
        val_x = np.concatenate([xs[i][:40] for i in range(classes)] + [rng.normal(0, 3, (40 * classes, d))])
        val = os.path.join(tmp, "val.npz")
        np.savez(val, logits=val_x, type=np.array([0] * (40 * classes) + [1] * (40 * classes)))
        sweep = range(3, 16) if not quick else range(3, 5)

        sk_ll = {}  # (k, class) -> scikit-learn's mean training log-likelihood

        def sk_fit(ks, cls):
            for k in ks:
                for i in cls:
                    g = GaussianMixture(k, covariance_type="full", max_iter=200, n_init=2, random_state=0).fit(xs[i])
                    sk_ll[(k, i)] = g.score(xs[i])

        def quality(classes):
            """Worst class's gmmdet - scikit-learn mean training log-likelihood, at gmmdet's k."""
            m = model_file.load(os.path.join(tmp, "m.safetensors"))
            k = m["meta"]["components"]
            return k, min(float(model_file.score_samples(m, xs[i])[:, i].mean()) - sk_ll[(k, i)] for i in classes)

        def gm_fit(comp, threads):
            env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
            args = [binary, "fit", "--train", train, "--out", os.path.join(tmp, "m.safetensors"), "--components", comp]
            if ".." in comp:
                args += ["--val", val]
            t = time.perf_counter()
            subprocess.run(args, check=True, env=env, capture_output=True)
            return time.perf_counter() - t

        for label, ks, cls, comp in [
            ("one class, k=5", [5], [0], None),
            ("all classes, k=5", [5], range(classes), "5"),
            (f"sweep k={sweep.start}..{sweep.stop - 1}", sweep, range(classes), f"{sweep.start}..{sweep.stop - 1}"),
        ]:
            t = time.perf_counter()
            sk_fit(ks, cls)
            t_sk = time.perf_counter() - t
            if comp is None:
                continue  # one class alone is not a CLI run; reported through "all classes"
            t1, t2 = gm_fit(comp, 1), gm_fit(comp, 2)
            k, dll = quality(cls)
            rows.append(
                {
                    "data": name,
                    "fit": label,
                    "sklearn_s": t_sk,
                    "gmmdet_1_thread_s": t1,
                    "gmmdet_2_threads_s": t2,
                    "speedup_1_thread": t_sk / t1,
                    "speedup_2_threads": t_sk / t2,
                    "chosen_k": k,
                    "worst_class_ll_minus_sklearn": dll,
                }
            )
            print(
                f"{name} {label}: sklearn {t_sk:.2f} s, gmmdet {t1:.2f} s (1 thread) / {t2:.2f} s (2) "
                f"-> {t_sk / t1:.1f}x / {t_sk / t2:.1f}x; k = {k}, worst class mean log-likelihood "
                f"gmmdet - sklearn = {dll:+.2e}",
                flush=True,
            )
    return rows


def large_class(quick):
    """One class with many points (D = 51, COCO-sized head), where EM's iterations, not its
    initialisation, take the time: scikit-learn vs `gmmdet fit` at k = 5 and 15."""
    binary = os.path.join(ROOT, "target", "release", "gmmdet")
    n, d = (2000 if quick else 20000), 51
    rng = np.random.default_rng(2)
    centres = rng.normal(0, 3, (6, d))
    x = centres[rng.integers(0, 6, n)] + rng.normal(0, 1.0, (n, d)) @ (np.eye(d) + 0.2 * rng.normal(0, 1, (d, d)))
    tmp = tempfile.mkdtemp()
    train = os.path.join(tmp, "train.npz")
    np.savez(train, logits=x, labels=np.zeros(n, dtype=np.int64), scores=np.full(n, 0.9), ious=np.full(n, 0.9))
    rows = []
    for k in (5, 15):
        t = time.perf_counter()
        g = GaussianMixture(k, covariance_type="full", max_iter=200, n_init=2, random_state=0).fit(x)
        t_sk = time.perf_counter() - t
        times = []
        for threads in (1, 2):
            env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
            out = os.path.join(tmp, "m.safetensors")
            t = time.perf_counter()
            subprocess.run(
                [binary, "fit", "--train", train, "--out", out, "--components", str(k)],
                check=True,
                env=env,
                capture_output=True,
            )
            times.append(time.perf_counter() - t)
        m = model_file.load(out)
        dll = float(model_file.score_samples(m, x)[:, 0].mean()) - g.score(x)
        rows.append(
            {
                "data": f"one class, {n} points",
                "fit": f"k={k}",
                "sklearn_s": t_sk,
                "sklearn_n_iter": int(g.n_iter_),
                "gmmdet_1_thread_s": times[0],
                "gmmdet_2_threads_s": times[1],
                "speedup_1_thread": t_sk / times[0],
                "speedup_2_threads": t_sk / times[1],
                "chosen_k": k,
                "worst_class_ll_minus_sklearn": dll,
            }
        )
        print(
            f"one class of {n} points, k={k}: sklearn {t_sk:.2f} s ({g.n_iter_} iterations), gmmdet {times[0]:.2f} s / "
            f"{times[1]:.2f} s -> {t_sk / times[0]:.1f}x / {t_sk / times[1]:.1f}x; ll gmmdet - sklearn = {dll:+.2e}",
            flush=True,
        )
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="short timings (CI smoke)")
    ap.add_argument("--fit", action="store_true", help="also compare fitting (VOC-sized)")
    ap.add_argument("--fit-coco", action="store_true", help="also the COCO-sized fits (minutes in scikit-learn)")
    ap.add_argument(
        "--out", default=os.path.join(ROOT, "bench", "results"), help="results root (a dated run dir is made in it)"
    )
    a = ap.parse_args()
    result = {"scoring": scoring(a.quick)}
    if a.fit or a.fit_coco:
        result["fitting"] = fitting(a.fit_coco, a.quick) + large_class(a.quick)
    out = run_dir.run_dir(a.out)
    run_dir.write(out, "python_side_by_side.json", json.dumps(result, indent=2))
    md = [
        "| model (batch 100) | scikit-learn us | numpy f32 us | gmmdet us | x vs scikit-learn | x vs numpy |",
        "|---|---|---|---|---|---|",
    ]
    md += [
        f"| {r['model']} | {r['sklearn_us']:.0f} | {r['numpy_us']:.0f} | {r['gmmdet_us']:.1f} "
        f"| {r['speedup_vs_sklearn']:.0f} | {r['speedup_vs_numpy']:.1f} |"
        for r in result["scoring"]
    ]
    if "fitting" in result:
        md += [
            "",
            "| data | fit | scikit-learn s | gmmdet s (1 thread) | gmmdet s (2) | x (1 thread) | x (2) | k "
            "| worst class ll, gmmdet - sklearn |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        md += [
            f"| {r['data']} | {r['fit']} | {r['sklearn_s']:.2f} | {r['gmmdet_1_thread_s']:.2f} "
            f"| {r['gmmdet_2_threads_s']:.2f} | {r['speedup_1_thread']:.1f} | {r['speedup_2_threads']:.1f} "
            f"| {r['chosen_k']} | {r['worst_class_ll_minus_sklearn']:+.1e} |"
            for r in result["fitting"]
        ]
    run_dir.write(out, "python_side_by_side.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()

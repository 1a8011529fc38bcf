"""GMM-Det on detectors trained here: the paper's Tables I and III on open-set digit scenes.

    .venv/bin/python experiments/openset_scenes/openset_scenes.py         # the full experiment
    .venv/bin/python experiments/openset_scenes/openset_scenes.py --mini  # the CI version, minutes

Per seed: scenes of real handwriting (scenes.py beside this file; digits 0-5 known, 6-9 unknown),
the paper's split with `gmmdet dataset split`, then for Faster R-CNN (softmax) and FCOS (sigmoid),
each trained with its plain loss and with the Anchor loss (detectors.py): export
with `LogitDetector`, `gmmdet associate`, `fit`, `calibrate`, `eval` (Table I's measures, Table
III's mAPs, Figures 3 and 4); the test scenes streamed through a real `gmmdet serve`, whose
verdicts must equal `gmmdet score` on the same logits; and a fused score (a logistic regression on
the GMM's max log-likelihood and the detector's score, fitted on validation) against both parts.
Results: OUT/openset_scenes.{md,json} and OUT/openset_scenes/ (the figures of the first seed).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score

sys.path.insert(0, str(Path(__file__).resolve().parent))
import detectors  # noqa: E402
import scenes  # noqa: E402

from gmmdet.export import CocoResultsWriter, coco_category_ids  # noqa: E402
from gmmdet.ipc import VerdictSubscriber, configure_logging  # noqa: E402
from gmmdet.torchvision_logits import LogitDetector  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
KNOWN = 6
KINDS = ("faster_rcnn", "fcos")
HEADS = {"faster_rcnn": "softmax", "fcos": "sigmoid"}


@dataclass(frozen=True)
class Config:
    size: int
    trainval: int  # scenes before the split keeps those without unknown digits
    test: int
    iterations: int
    batch: int
    components: str  # gmmdet fit --components
    min_side: int
    max_side: int
    lr: float = 2e-3
    conf_thresh: float = 0.7  # gmmdet fit --conf-thresh (the paper's theta_conf)
    score_thresh: float = 0.2  # gmmdet associate --score-thresh: a valid detection's least score


CONFIGS = {
    "full": Config(
        size=128, trainval=6000, test=500, iterations=300, batch=16, components="1..10", min_side=20, max_side=44
    ),
    # Loose on purpose: a detector this short-trained scores low, so the thresholds are lower.
    "mini": Config(
        size=64,
        trainval=300,
        test=40,
        iterations=80,
        batch=8,
        components="2,3",
        min_side=12,
        max_side=24,
        lr=4e-3,
        conf_thresh=0.3,
        score_thresh=0.1,
    ),
}


def main() -> int:
    a = parse_args()
    if a.render:
        return render_only(Path(a.render))
    configure_logging()
    torch.set_num_threads(a.threads)
    torch.use_deterministic_algorithms(True)
    cfg = CONFIGS["mini" if a.mini else "full"]
    work = Path(a.work)
    runs = []
    started = time.perf_counter()
    try:
        for seed in a.seeds:
            runs.append(run_seed(cfg, seed, work / f"seed{seed}", a.gmmdet))
        summary = summarise(cfg, a, runs, time.perf_counter() - started)
        write_results(summary, Path(a.out), work / f"seed{a.seeds[0]}")
    except (RuntimeError, OSError) as e:  # a gmmdet command failed (its command line and stderr), or a file
        print(f"openset_scenes.py: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # Ctrl-C: any serve child has been stopped on the way out
        print("openset_scenes.py: interrupted; no results written", file=sys.stderr)
        return 130
    print(render_markdown(summary))
    return 0


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mini", action="store_true", help="tiny scenes and a few iterations: the CI version")
    p.add_argument("--seeds", type=seed_list, default=None, help="comma-separated, e.g. 0,1,2")
    p.add_argument(
        "--out", default=None, help="results directory (default: results/ beside this file; mini: target/openset-mini)"
    )
    p.add_argument("--work", default=None, help="scratch directory (default target/openset[-mini])")
    p.add_argument("--gmmdet", default=str(ROOT / "target/release/gmmdet"), help="the gmmdet binary")
    p.add_argument("--threads", type=positive_int, default=2, help="torch CPU threads")
    p.add_argument("--render", metavar="JSON", help="only rewrite the markdown beside a results JSON from it")
    a = p.parse_args()
    suffix = "-mini" if a.mini else ""
    a.seeds = a.seeds or ([0] if a.mini else [0, 1, 2])
    a.out = a.out or str(ROOT / ("target/openset-mini" if a.mini else "experiments/openset_scenes/results"))
    a.work = a.work or str(ROOT / f"target/openset{suffix}")
    if not a.render and not os.access(a.gmmdet, os.X_OK):
        p.error(f"--gmmdet {a.gmmdet}: not an executable (cargo build --release)")
    return a


def render_only(path: Path) -> int:
    """Rewrites the markdown beside a results JSON (PATH.md for PATH.json) from it."""
    if path.suffix != ".json":
        print(f"openset_scenes.py: --render {path}: not a .json (the markdown is written beside it)", file=sys.stderr)
        return 2
    try:
        text = render_markdown(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError) as e:
        print(f"openset_scenes.py: --render {path}: not a results JSON of this benchmark ({e!r})", file=sys.stderr)
        return 2
    atomic_write(path.with_suffix(".md"), text)
    return 0


def seed_list(text: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not a comma-separated list of integers") from None
    if any(x < 0 for x in seeds) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{text!r}: seeds must be distinct and at least 0")
    return seeds


def positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not an integer") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be at least 1")
    return n


# ---- one seed ----


def run_seed(cfg: Config, seed: int, work: Path, gmmdet: str) -> dict:
    """The data of one seed, and every detector trained and evaluated on it."""
    data = make_data(cfg, seed, work / "data", gmmdet)
    out = {"seed": seed, "split": data["split"], "detectors": {}}
    for kind in KINDS:
        for anchor in (False, True):
            name = kind + ("+anchor" if anchor else "")
            print(f"seed {seed}: {name}", file=sys.stderr)
            out["detectors"][name] = run_detector(cfg, data, kind, anchor, seed, work / name, gmmdet)
    return out


def make_data(cfg: Config, seed: int, d: Path, gmmdet: str) -> dict:
    """Trainval and test scenes from disjoint handwriting, and the paper's split of trainval into
    train and val (images with an unknown digit dropped) by `gmmdet dataset split`."""
    pool_tv, pool_test = scenes.digit_pools(seed=seed)
    spec = scenes.Spec(
        images=cfg.trainval, size=cfg.size, min_side=cfg.min_side, max_side=cfg.max_side, fragment_digits=KNOWN
    )
    tv_images, tv_objects = scenes.make_scenes(spec, pool_tv, seed=1000 + seed)
    test_spec = scenes.Spec(**{**asdict(spec), "images": cfg.test, "fragment_digits": 10})
    test_images, test_objects = scenes.make_scenes(test_spec, pool_test, seed=2000 + seed)
    tv_json = scenes.write_set(tv_images, tv_objects, str(d), "trainval")
    test_json = scenes.write_set(test_images, test_objects, str(d), "test")
    split = run(
        gmmdet, "dataset", "split", "--annotations", tv_json, "--known", str(KNOWN),
        "--val-fraction", "0.2", "--seed", str(seed), "--out", str(d / "split"), "--json",
    )  # fmt: skip
    return {
        "trainval_images": tv_images,
        "test_images": test_images,
        "train": str(d / "split" / "train.json"),
        "val": str(d / "split" / "val.json"),
        "test": test_json,
        "split": json.loads(split),
    }


def run_detector(cfg: Config, data: dict, kind: str, anchor: bool, seed: int, d: Path, gmmdet: str) -> dict:
    d.mkdir(parents=True, exist_ok=True)
    model, losses, train_s = train_detector(cfg, data, kind, anchor, seed)
    det = LogitDetector(model.eval())
    sets = {}
    for name in ("train", "val", "test"):
        images = data["test_images"] if name == "test" else data["trainval_images"]
        sets[name] = export_detections(det, data[name], images, d / f"{name}_dets.json")
    assoc = associate(gmmdet, cfg, data, d)
    gmm = d / "model.safetensors"
    run(
        gmmdet, "fit", "--train", assoc["train"], "--val", assoc["val"], "--head", HEADS[kind],
        "--components", cfg.components, "--conf-thresh", str(cfg.conf_thresh), "--seed", str(seed),
        "--out", str(gmm),
    )  # fmt: skip
    fitted = fit_summary(json.loads(run(gmmdet, "inspect", "--json", str(gmm))))
    calibration = run(gmmdet, "calibrate", "--model", str(gmm), "--val", assoc["val"], "--target-osr", "0.2")
    report = d / "eval.json"
    run(
        gmmdet, "eval", "--model", str(gmm), "--test", assoc["test"], "--train", assoc["train"],
        "--gt", data["test"], "--detections", sets["test"]["path"], "--json", str(report), "--plots", str(d / "plots"),
    )  # fmt: skip
    return {
        "train_seconds": train_s,
        "loss_curve": losses,
        "detections": {k: v["count"] for k, v in sets.items()},
        "fit": fitted,
        "calibration": calibration.strip().splitlines()[-1],
        "eval": json.loads(report.read_text()),
        "fused": fused_score(gmmdet, gmm, assoc, d),
        "serve": stream_through_serve(gmmdet, gmm, det, data["test_images"], d),
    }


def fit_summary(meta: dict) -> dict:
    """What `fit` chose and fitted on, from the model's metadata: k, and per class the correct
    training detections and those the GMM was fitted on (theta_iou and theta_conf passed)."""
    classes = meta["classes"]
    return {
        "k": meta.get("components"),
        "n_correct": [c.get("n_correct") for c in classes],
        "n_fit": [c.get("n_fit") for c in classes],
    }


def train_detector(cfg: Config, data: dict, kind: str, anchor: bool, seed: int) -> tuple:
    """The detector trained on the split's train images; the same initialisation and batches with
    and without the Anchor loss."""
    gt = json.loads(Path(data["train"]).read_text())
    ids = [im["id"] for im in gt["images"]]
    images = detectors.to_tensor(data["trainval_images"][[i - 1 for i in ids]])
    targets = detectors.targets_of(gt, ids)
    torch.manual_seed(seed)
    model = detectors.BUILDERS[kind](KNOWN, cfg.size)
    schedule = detectors.Schedule(
        iterations=cfg.iterations, batch=cfg.batch, lr=cfg.lr, warmup=min(100, cfg.iterations // 5)
    )
    t = time.perf_counter()
    losses = detectors.train(kind, model, images, targets, schedule, anchor, seed)
    return model, losses, time.perf_counter() - t


def export_detections(det: LogitDetector, gt_path: str, images: np.ndarray, out: Path) -> dict:
    """The detector on every image of `gt_path` (ids index `images` from 1), as COCO results JSON
    with logits."""
    gt = json.loads(Path(gt_path).read_text())
    cats = coco_category_ids(gt_path, known=KNOWN)
    with torch.no_grad(), CocoResultsWriter(out, cats) as w:
        for im in gt["images"]:
            x = detectors.to_tensor(images[im["id"] - 1 : im["id"]])[0]
            w.add(im["id"], det.frame(det([x])[0]))
    return {"path": str(out), "count": w.count}


def associate(gmmdet: str, cfg: Config, data: dict, d: Path) -> dict:
    out = {}
    for name, mode in (("train", "train"), ("val", "eval"), ("test", "eval")):
        out[name] = str(d / f"{name}_assoc.json")
        run(
            gmmdet, "associate", "--gt", data[name], "--detections", str(d / f"{name}_dets.json"),
            "--known", str(KNOWN), "--mode", mode, "--score-thresh", str(cfg.score_thresh), "--out", out[name],
        )  # fmt: skip
    return out


# ---- beyond the paper: one fused score ----


def fused_score(gmmdet: str, gmm: Path, assoc: dict, d: Path) -> dict:
    """A logistic regression on (GMM max log-likelihood, detector score), fitted on validation:
    correct detections (type 0) against every error there (types 1 and 3; validation has no
    open-set error by construction). On test: AUROC of type 0 against open-set errors (type 2)
    for the fused score and for each part alone."""
    feats = {}
    for name in ("val", "test"):
        a = json.loads(Path(assoc[name]).read_text())
        scored = d / f"{name}_scores.json"
        run(gmmdet, "score", "--model", str(gmm), "--input", assoc[name], "--out", str(scored))
        ll = np.array(json.loads(scored.read_text())["max_log_likelihood"], dtype=np.float64)
        feats[name] = (np.stack([np.maximum(ll, -1e4), np.array(a["scores"])], axis=1), np.array(a["type"]))
    (xv, tv), (xt, tt) = feats["val"], feats["test"]
    keep_v, keep_t = np.isin(tv, (0, 1, 3)), np.isin(tt, (0, 2))
    if len(set(tv[keep_v] == 0)) < 2 or len(set(tt[keep_t] == 0)) < 2:
        return {"fitted": False, "why": "validation or test lacks one of the two kinds"}
    mu, sd = xv.mean(0), xv.std(0) + 1e-9
    lr = LogisticRegression().fit((xv[keep_v] - mu) / sd, tv[keep_v] == 0)
    pos = tt[keep_t] == 0
    fused = lr.decision_function((xt[keep_t] - mu) / sd)
    return {
        "fitted": True,
        "auroc": {
            "fused": float(roc_auc_score(pos, fused)),
            "gmm": float(roc_auc_score(pos, xt[keep_t, 0])),
            "score": float(roc_auc_score(pos, xt[keep_t, 1])),
        },
        "coef": lr.coef_[0].tolist(),
        "intercept": float(lr.intercept_[0]),
    }


# ---- the service ----


def stream_through_serve(gmmdet: str, gmm: Path, det: LogitDetector, images: np.ndarray, d: Path) -> dict:
    """Every test scene's frame through a real `gmmdet serve`; each verdict batch against
    `gmmdet score` on the same logits (max log-likelihood, to 1e-5 relative, and the verdict)."""
    service = f"gmmdet-openset-{os.getpid()}-{d.name.replace('+', '-')}"
    log = d / "serve.log"
    serve = start_serve(gmmdet, gmm, service, log)
    try:
        result = compare_verdicts(gmmdet, gmm, det, images, service, d)
    finally:
        code = stop(serve)
    if code != 0:
        raise RuntimeError(f"gmmdet serve exited {code} after the stream; its log ({log}):\n{tail(log)}")
    return result


def start_serve(gmmdet: str, gmm: Path, service: str, log: Path) -> subprocess.Popen:
    """A `gmmdet serve` child once it has printed its "ready:" line, its log in `log` (a file,
    so that a chatty scorer never blocks on a full pipe); an error quoting the log if it does
    not get there within a minute."""
    with open(log, "w") as err:
        serve = subprocess.Popen(
            [gmmdet, "serve", "--model", str(gmm), "--service", service],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        )
    readable, _, _ = select.select([serve.stdout], [], [], 60)
    ready = serve.stdout.readline() if readable else ""
    if not ready.startswith("ready:"):
        code = stop(serve)
        raise RuntimeError(f"gmmdet serve did not start (exit {code}, stdout {ready!r}); its log:\n{tail(log)}")
    return serve


def tail(log: Path, lines: int = 20) -> str:
    return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])


def stop(serve: subprocess.Popen) -> int:
    """SIGTERM, as a supervisor stops it; SIGKILL if it has not exited 30 s later. Its exit code."""
    if serve.poll() is None:
        serve.send_signal(signal.SIGTERM)
    try:
        return serve.wait(timeout=30)
    except subprocess.TimeoutExpired:
        serve.kill()
        serve.wait()
        return -signal.SIGKILL


def compare_verdicts(gmmdet: str, gmm: Path, det: LogitDetector, images: np.ndarray, service: str, d: Path) -> dict:
    with torch.no_grad():
        frames = [det.frame(det([x])[0]) for x in detectors.to_tensor(images)]
    logits = np.concatenate([f.logits for f in frames]).astype(np.float32)
    np.savez(d / "stream_logits.npz", logits=logits)
    run(gmmdet, "score", "--model", str(gmm), "--input", str(d / "stream_logits.npz"), "--out", str(d / "stream.json"))
    offline = json.loads((d / "stream.json").read_text())
    want_ll, want_accept = np.array(offline["max_log_likelihood"]), np.array(offline["accept"])
    pub, sub = det.publisher(service, detector_id=1), VerdictSubscriber(service)
    deadline = time.monotonic() + 10
    while not (pub.scorers() >= 1 and sub.scorers() >= 1) and time.monotonic() < deadline:
        time.sleep(0.01)
    got_ll, got_accept, batches = [], [], 0
    for frame_id, f in enumerate(frames):
        pub.publish_frame(frame_id, f)
        batch, deadline = None, time.monotonic() + 30
        while batch is None and time.monotonic() < deadline:
            batch = sub.wait(0.1)
        if batch is None:
            raise RuntimeError(f"no verdict for frame {frame_id}")
        with batch:
            if batch.header.frame_id != frame_id:
                raise RuntimeError(f"verdict for frame {batch.header.frame_id}, expected {frame_id}")
            got_ll.append(np.array(batch.verdicts["max_log_likelihood"], dtype=np.float64))
            got_accept.append(np.array(batch.accept))
            batches += 1
    got_ll, got_accept = np.concatenate(got_ll), np.concatenate(got_accept)
    rel = np.abs(got_ll - want_ll) / np.maximum(1.0, np.abs(want_ll))
    return {
        "frames": len(frames),
        "verdict_batches": batches,
        "detections": int(len(got_ll)),
        "lost": int(sub.lost),
        "max_rel_diff": float(rel.max()) if len(rel) else 0.0,
        "verdicts_differ": int((got_accept != want_accept).sum()),
    }


# ---- results ----


def summarise(cfg: Config, a: argparse.Namespace, runs: list[dict], seconds: float) -> dict:
    """Per detector, over the seeds: Table I (each measure's AUROC and TPR at 5/10/20% OSR),
    Table III (mAP@0.5), the fused score's AUROCs, and the serve check."""
    out = {"table1": {}, "table3": {}, "fused": {}, "serve": {}}
    for name in runs[0]["detectors"]:
        per_seed = [r["detectors"][name] for r in runs]
        out["table1"][name] = {m: table1_row([d["eval"][m] for d in per_seed]) for m in MEASURES}
        out["table3"][name] = {k: spread([d["eval"]["map50"][k] for d in per_seed]) for k in MAPS}
        fits = [d["fused"]["auroc"] for d in per_seed if d["fused"]["fitted"]]
        out["fused"][name] = {k: spread([f[k] for f in fits]) for k in ("fused", "gmm", "score")} if fits else {}
        out["serve"][name] = {
            "frames": sum(d["serve"]["frames"] for d in per_seed),
            "lost": sum(d["serve"]["lost"] for d in per_seed),
            "verdicts_differ": sum(d["serve"]["verdicts_differ"] for d in per_seed),
            "max_rel_diff": max(d["serve"]["max_rel_diff"] for d in per_seed),
        }
    return {
        "config": asdict(cfg) | {"mini": a.mini, "seeds": a.seeds, "known": KNOWN},
        "machine": machine(),
        "seconds": seconds,
        **out,
        "runs": runs,
    }


MEASURES = ("gmm", "score", "entropy", "simple", "energy", "max-logit")
MAPS = ("closed_set", "open_set", "open_set_after_rejection")
OSRS = ("0.05", "0.1", "0.2")


def table1_row(reports: list[dict]) -> dict:
    """One measure of `gmmdet eval --json`, over the seeds."""
    row = {"auroc": spread([r["auroc"] for r in reports])}
    for osr in OSRS:
        row[f"tpr_at_{osr}"] = spread([r["tpr_at_osr"][osr] for r in reports])
    row["positives"] = spread([r["positives"] for r in reports])
    row["negatives"] = spread([r["negatives"] for r in reports])
    return row


def spread(values: list[float]) -> dict:
    """Mean, sample standard deviation, and the values themselves."""
    v = np.array(values, dtype=np.float64)
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "values": v.tolist()}


def machine() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()}, {os.cpu_count()} CPUs"
    except OSError:
        pass
    return f"unknown CPU, {os.cpu_count()} CPUs"


def fit_lines(s: dict) -> list[str]:
    """Per detector and seed: the k `fit` chose, the detections each class GMM was fitted on
    (fewest..most over the classes), and the detections exported per test scene."""
    lines = [
        "",
        "## What the GMMs were fitted on",
        "",
        "| detector | seed | k | fitted per class (fewest..most) | correct per class (fewest..most) | "
        "test detections per scene |",
        "|---|---|---|---|---|---|",
    ]
    per_scene = s["config"]["test"]
    for det in s["table1"]:
        for run in s["runs"]:
            d = run["detectors"][det]
            f = d["fit"]
            fitted, correct = [n or 0 for n in f["n_fit"]], [n or 0 for n in f["n_correct"]]
            lines.append(
                f"| {det} | {run['seed']} | {f['k']} | {min(fitted)}..{max(fitted)} | {min(correct)}..{max(correct)} "
                f"| {d['detections']['test'] / per_scene:.1f} |"
            )
    return lines


def render_markdown(s: dict) -> str:
    c = s["config"]
    pm = (
        (lambda x: f"{100 * x['mean']:.1f} ± {100 * x['std']:.1f}")
        if len(c["seeds"]) > 1
        else (lambda x: f"{100 * x['mean']:.1f}")
    )
    lines = [
        "# GMM-Det on detectors trained here: open-set digit scenes",
        "",
        f"Generated by `experiments/openset_scenes/openset_scenes.py`{' --mini' if c['mini'] else ''} "
        f"on {s['machine']}, "
        f"{s['seconds'] / 60:.1f} min; seeds {', '.join(map(str, c['seeds']))} (mean ± sample std, in %).",
        f"Scenes {c['size']}x{c['size']} px; {c['trainval']} trainval scenes before the split, "
        f"{c['test']} test scenes;",
        f"digits 0-{c['known'] - 1} known, {c['known']}-9 unknown; {c['iterations']} iterations of batch {c['batch']}.",
        "",
        "## Table I: open-set errors against correct detections (test scenes)",
        "",
        "| detector | measure | AUROC | TPR at 5% OSR | TPR at 10% OSR | TPR at 20% OSR | correct | open-set errors |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for det, rows in s["table1"].items():
        for m, r in rows.items():
            lines.append(
                f"| {det} | {m} | {pm(r['auroc'])} | {pm(r['tpr_at_0.05'])} | {pm(r['tpr_at_0.1'])} | "
                f"{pm(r['tpr_at_0.2'])} | {r['positives']['mean']:.0f} | {r['negatives']['mean']:.0f} |"
            )
    lines += [
        "",
        "## Table III: mAP@0.5 over the known classes (COCO's AP)",
        "",
        "Closed set: the test scenes without an unknown digit. Open set: every test scene, with every",
        "detection, and after rejecting below the threshold `gmmdet calibrate --target-osr 0.2` chose on",
        "validation (misclassified known digits as the proxy: validation holds no unknown digit).",
        "",
        "| detector | closed set | open set | open set after rejection | training (s, mean) |",
        "|---|---|---|---|---|",
    ]
    for det, r in s["table3"].items():
        secs = np.mean([run["detectors"][det]["train_seconds"] for run in s["runs"]])
        lines.append(
            f"| {det} | {pm(r['closed_set'])} | {pm(r['open_set'])} | {pm(r['open_set_after_rejection'])} "
            f"| {secs:.0f} |"
        )
    lines += fit_lines(s)
    lines += [
        "",
        "## Beyond the paper: a fused score (AUROC, test scenes)",
        "",
        "A logistic regression on (GMM max log-likelihood, detector score), fitted on validation",
        "(correct detections against misclassified and background ones).",
        "",
        "| detector | fused | GMM alone | score alone | fused minus score, per seed |",
        "|---|---|---|---|---|",
    ]
    for det, r in s["fused"].items():
        if r:
            paired = [run["detectors"][det]["fused"] for run in s["runs"]]
            gains = [f["auroc"]["fused"] - f["auroc"]["score"] for f in paired if f["fitted"]]
            diffs = ", ".join(f"{100 * g:+.1f}" for g in gains)
            lines.append(f"| {det} | {pm(r['fused'])} | {pm(r['gmm'])} | {pm(r['score'])} | {diffs} |")
    lines += [
        "",
        "## Through the service",
        "",
        "Every test scene's frame published to a real `gmmdet serve`; each verdict against `gmmdet score`",
        "on the same logits.",
        "",
        "| detector | frames | lost | verdicts differing | max relative difference of max log-likelihood |",
        "|---|---|---|---|---|",
    ]
    for det, r in s["serve"].items():
        lines.append(f"| {det} | {r['frames']} | {r['lost']} | {r['verdicts_differ']} | {r['max_rel_diff']:.1e} |")
    lines += [
        "",
        f"## Figures 3 and 4 (seed {c['seeds'][0]})",
        "",
        "ROC curves of every measure (the paper's Figure 3), and accepted correct detections against",
        "accepted open-set errors as the threshold varies (Figure 4), from `gmmdet eval --plots`.",
        "",
    ]
    for det in s["table1"]:
        f = det.replace("+", "_")
        lines.append(f"{det}: ![ROC](openset_scenes/{f}_roc.png) ![accepted](openset_scenes/{f}_accepted.png)")
        lines.append("")
    return "\n".join(lines) + "\n"


def write_results(summary: dict, out: Path, first_seed: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    figures = out / "openset_scenes"
    figures.mkdir(exist_ok=True)
    for name in summary["table1"]:
        for png in ("roc.png", "accepted.png"):
            src = first_seed / name / "plots" / png
            if not src.is_file():
                raise RuntimeError(f"{src}: gmmdet eval --plots wrote no such figure")
            dst = figures / f"{name.replace('+', '_')}_{png}"
            tmp = dst.with_name(f"{dst.name}.{os.getpid()}.partial")
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
    atomic_write(out / "openset_scenes.json", json.dumps(without_curves(summary), indent=1))
    atomic_write(out / "openset_scenes.md", render_markdown(summary))


def without_curves(summary: dict) -> dict:
    """The summary with each run's ROC curves left out (the figures show them)."""
    runs = []
    for r in summary["runs"]:
        dets = {}
        for name, d in r["detectors"].items():
            ev = {m: {k: v for k, v in rep.items() if k != "roc"} for m, rep in d["eval"].items()}
            dets[name] = {**d, "eval": ev}
        runs.append({**r, "detectors": dets})
    return {**summary, "runs": runs}


def atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f"{path.name}.{os.getpid()}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


def run(*cmd: str) -> str:
    """A gmmdet command; its stdout, or an error with its stderr."""
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {p.returncode}\n{p.stderr}")
    return p.stdout


if __name__ == "__main__":
    sys.exit(main())

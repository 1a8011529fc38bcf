"""The open-set scene experiment's mini version, end to end (experiments/openset_scenes/ --mini).

Tiny scenes and a short training: the figures mean little, so the bounds are loose; what is
checked is that the whole chain runs (scenes, `gmmdet dataset split`, two detectors trained with
and without the Anchor loss, export, `associate`, `fit`, `calibrate`, `eval`, a real `gmmdet
serve`) and that its results are complete and sane, with the served verdicts equal to `gmmdet
score`'s.
"""

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DETECTORS = ("faster_rcnn", "faster_rcnn+anchor", "fcos", "fcos+anchor")
SCRIPT = ROOT / "experiments/openset_scenes/openset_scenes.py"
sys.path.insert(0, str(SCRIPT.parent))
import openset_scenes  # noqa: E402
import scenes  # noqa: E402


def test_scenes_are_a_function_of_their_seed_and_pools_never_share_a_scan():
    train_pool, test_pool = scenes.digit_pools(seed=3)
    assert len(train_pool.labels) + len(test_pool.labels) == 1797
    # No scan of one pool in the other (scans are 8x8 in 17 grey levels: compared whole).
    assert not {s.tobytes() for s in train_pool.scans} & {s.tobytes() for s in test_pool.scans}
    assert set(test_pool.labels) == set(range(10))
    spec = scenes.Spec(images=6, size=64, min_side=12, max_side=24)
    a, objs_a = scenes.make_scenes(spec, train_pool, seed=7)
    b, objs_b = scenes.make_scenes(spec, train_pool, seed=7)
    c, _ = scenes.make_scenes(spec, train_pool, seed=8)
    assert a.tobytes() == b.tobytes() and objs_a == objs_b
    assert a.tobytes() != c.tobytes()
    for objs in objs_a:
        assert 1 <= len(objs) <= spec.max_digits
        for o in objs:
            x, y, w, h = o["bbox"]
            assert 0 <= x and 0 <= y and x + w <= 64 and y + h <= 64 and w > 0 and h > 0


def test_no_part_of_an_unknown_digit_is_drawn_in_a_trainval_scene(monkeypatch):
    train_pool, _ = scenes.digit_pools(seed=0)
    label_of = {s.tobytes(): int(y) for s, y in zip(train_pool.scans, train_pool.labels, strict=True)}
    drawn = []
    fragment = scenes._fragment
    monkeypatch.setattr(scenes, "_fragment", lambda scan, rng: (drawn.append(scan), fragment(scan, rng))[1])
    spec = scenes.Spec(images=40, size=64, min_side=12, max_side=24, fragment_digits=6)
    _, objects = scenes.make_scenes(spec, train_pool, seed=1)
    assert drawn and {label_of[x.tobytes()] for x in drawn} <= set(range(6))
    # The whole digits are of every class: the split, not the generator, keeps unknowns out.
    assert {o["digit"] for objs in objects for o in objs} - set(range(6))
    drawn.clear()
    scenes.make_scenes(scenes.Spec(images=40, size=64, min_side=12, max_side=24), train_pool, seed=1)
    assert {label_of[x.tobytes()] for x in drawn} - set(range(6))  # without the bound, any digit's


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--seeds", "1,1"], "seeds must be distinct"),
        (["--seeds", "a"], "not a comma-separated list of integers"),
        (["--threads", "0"], "must be at least 1"),
        (["--gmmdet", "/nonexistent/gmmdet"], "not an executable"),
    ],
)
def test_a_bad_flag_is_named_and_nothing_runs(flags, message, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["openset_scenes.py", "--mini", "--out", str(tmp_path), *flags])
    with pytest.raises(SystemExit) as raised:
        openset_scenes.main()
    assert raised.value.code == 2 and message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_a_failing_gmmdet_command_is_reported_and_no_results_are_written(tmp_path, monkeypatch, capsys):
    out, work = tmp_path / "out", tmp_path / "work"
    argv = ["openset_scenes.py", "--mini", "--out", str(out), "--work", str(work), "--gmmdet", "/bin/false"]
    monkeypatch.setattr(sys, "argv", argv)
    assert openset_scenes.main() == 1
    err = capsys.readouterr().err
    assert "/bin/false dataset split" in err and "exit 1" in err, err
    assert not out.exists()


def test_a_scorer_that_does_not_start_is_reported_with_its_log(tmp_path, gmmdet_bin_path):
    log = tmp_path / "serve.log"
    with pytest.raises(RuntimeError) as raised:
        openset_scenes.start_serve(gmmdet_bin_path, tmp_path / "missing.safetensors", "openset-no-model", log)
    message = str(raised.value)
    assert "did not start (exit 1" in message and "missing.safetensors" in message, message


def test_ctrl_c_stops_the_benchmark_cleanly(tmp_path, gmmdet_bin_path):
    out = tmp_path / "out"
    p = subprocess.Popen(
        [sys.executable, str(SCRIPT), "--mini", "--out", str(out),
         "--work", str(tmp_path / "work"), "--gmmdet", gmmdet_bin_path],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    first = p.stderr.readline()  # "seed 0: faster_rcnn": the scenes are made, training starts
    assert first.startswith("seed 0:"), first
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and "interrupted; no results written" in err and "Traceback" not in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("results.md", "# mine", "not a .json"),
        ("results.json", "{not json", "not a results JSON"),
        ("results.json", '{"config": {}}', "not a results JSON"),
        ("missing.json", None, "not a results JSON"),
    ],
)
def test_render_refuses_what_is_not_its_json_and_never_writes_over_an_input(
    name, text, message, tmp_path, monkeypatch, capsys
):
    f = tmp_path / name
    if text is not None:
        f.write_text(text)
    monkeypatch.setattr(sys, "argv", ["openset_scenes.py", "--render", str(f)])
    assert openset_scenes.main() == 2 and message in capsys.readouterr().err
    assert (f.read_text() if text is not None else None) == text
    assert sorted(x.name for x in tmp_path.iterdir()) == ([name] if text is not None else [])


@pytest.fixture(scope="module")
def mini(tmp_path_factory, gmmdet_bin_path):
    out, work = tmp_path_factory.mktemp("results"), tmp_path_factory.mktemp("work")
    p = subprocess.run(
        [sys.executable, str(SCRIPT), "--mini", "--out", str(out), "--work", str(work),
         "--gmmdet", gmmdet_bin_path],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-4000:]
    print(p.stdout)
    summary = json.loads((out / "openset_scenes.json").read_text())
    assert summary["seconds"] < 180, "the CI version must take at most 3 minutes"
    return out, summary


def test_every_detector_goes_through_the_whole_chain(mini):
    _, s = mini
    assert list(s["table1"]) == list(DETECTORS)
    run = s["runs"][0]
    assert run["split"]["kept_images"] < run["split"]["images"]  # scenes with unknown digits dropped
    for name in DETECTORS:
        d = run["detectors"][name]
        assert d["detections"]["train"] > 0 and d["detections"]["test"] > 0
        assert d["loss_curve"][-1] < d["loss_curve"][0], f"{name} did not learn: {d['loss_curve']}"


def test_table_one_and_three_are_complete_and_within_bounds(mini):
    _, s = mini
    for name in DETECTORS:
        rows = s["table1"][name]
        assert set(rows) == {"gmm", "score", "entropy", "simple", "energy", "max-logit"}
        for m, r in rows.items():
            assert 0.0 <= r["auroc"]["mean"] <= 1.0, (name, m)
            for osr in ("0.05", "0.1", "0.2"):
                assert 0.0 <= r[f"tpr_at_{osr}"]["mean"] <= 1.0, (name, m, osr)
            assert r["positives"]["mean"] > 0 and r["negatives"]["mean"] > 0, (name, m)
        for k, v in s["table3"][name].items():
            assert 0.0 <= v["mean"] <= 1.0, (name, k)
        # Loose sanity bounds for a detector trained 80 iterations: it finds some known digits
        # (a wrong label or category mapping gives an mAP near 0), and some measure separates
        # its correct detections from its open-set errors better than chance.
        assert s["table3"][name]["closed_set"]["mean"] > 0.02, f"{name} detects almost nothing"
        assert max(r["auroc"]["mean"] for r in rows.values()) > 0.6, f"{name}: no measure beats chance"


def test_served_verdicts_equal_the_offline_scores(mini):
    _, s = mini
    for name in DETECTORS:
        r = s["serve"][name]
        assert r["frames"] == s["config"]["test"]
        assert r["lost"] == 0 and r["verdicts_differ"] == 0
        assert r["max_rel_diff"] < 1e-5


def test_results_and_figures_are_written(mini):
    out, _ = mini
    md = (out / "openset_scenes.md").read_text()
    assert "Table I" in md and "Table III" in md and "fused" in md
    for name in DETECTORS:
        for png in ("roc.png", "accepted.png"):
            f = out / "openset_scenes" / f"{name.replace('+', '_')}_{png}"
            assert f.stat().st_size > 1000 and f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

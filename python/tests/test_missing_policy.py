"""The suite's one policy on what it needs but cannot make (support.py): a missing binary or
fixture fails the test with a message that names it and how to make it; only
GMMDET_SKIP_MISSING=1 turns that into a skip. A missing package fails at collection, opt-out or
not. Checked on small suites run with this conftest."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

NEEDS_BIN = "def test_runs_gmmdet(gmmdet_bin_path):\n    pass\n"
NEEDS_FIXTURES = "def test_reads_the_model(sklearn_model):\n    pass\n"
NEEDS_TORCH = 'raise ModuleNotFoundError("No module named \'torch\'", name="torch")  # as `import torch` would\n'


def run_suite(tmp_path: Path, test: str, **env: str) -> subprocess.CompletedProcess:
    for name in ("conftest.py", "support.py"):
        shutil.copy(HERE / name, tmp_path / name)
    (tmp_path / "test_case.py").write_text(test)
    clean = {k: v for k, v in os.environ.items() if k not in ("GMMDET_BIN", "GMMDET_FIXTURES", "GMMDET_SKIP_MISSING")}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(tmp_path)],
        capture_output=True,
        text=True,
        env={**clean, **env},
        cwd=tmp_path,
        timeout=120,
    )


@pytest.mark.parametrize(
    ("test", "env", "says"),
    [
        (NEEDS_BIN, {}, "missing the gmmdet binary (GMMDET_BIN is not set): `cargo build --locked`"),
        (NEEDS_BIN, {"GMMDET_BIN": "/nonexistent/gmmdet"}, "GMMDET_BIN=/nonexistent/gmmdet is not an executable"),
        (NEEDS_FIXTURES, {"GMMDET_FIXTURES": "/nonexistent"}, "tests/fixtures/gen_sklearn.py /nonexistent"),
    ],
    ids=["no-bin", "bad-bin", "no-fixtures"],
)
def test_missing_fails_naming_it_and_the_opt_out_skips(tmp_path, test, env, says):
    failed = run_suite(tmp_path, test, **env)
    assert failed.returncode in (1, 2) and says in failed.stdout, failed.stdout  # 2: at collection
    assert "Traceback" not in failed.stdout
    assert "or set GMMDET_SKIP_MISSING=1" in failed.stdout
    skipped = run_suite(tmp_path, test, **env, GMMDET_SKIP_MISSING="1")
    assert skipped.returncode in (0, 5) and says in skipped.stdout, skipped.stdout  # 5: a skipped module
    assert "skipped" in skipped.stdout and "failed" not in skipped.stdout and "error" not in skipped.stdout


def test_a_missing_package_fails_even_with_the_opt_out(tmp_path):
    out = run_suite(tmp_path, NEEDS_TORCH, GMMDET_SKIP_MISSING="1")
    assert out.returncode == 2 and "No module named 'torch'" in out.stdout, out.stdout

"""Fixtures shared by the test modules. What they cannot make themselves follows support.py's
policy; a missing Python package is pytest's own collection error (it fails the run: scripts/setup
installs every package the suite imports, so there is nothing to skip)."""

from __future__ import annotations

import signal
import subprocess
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from gmmdet import model_file

from support import gmmdet_bin, sklearn_fixtures, unique_service


@pytest.fixture(scope="session")
def gmmdet_bin_path() -> str:
    """The gmmdet binary ($GMMDET_BIN); missing, the test fails (support.py's policy)."""
    return gmmdet_bin()


@pytest.fixture(scope="session")
def sklearn_model() -> Path:
    """tests/fixtures/gen_sklearn.py's k=5 softmax model (6 known classes, D = 7)."""
    return sklearn_fixtures() / "sk_k5.safetensors"


@dataclass
class Served:
    service: str
    model_path: Path
    model: model_file.Model


@pytest.fixture
def serve(gmmdet_bin_path: str) -> Iterator[Callable[[Path | str], Served]]:
    """Starts `gmmdet serve --per-class` on a model, on a service of its own; each one is
    stopped with SIGTERM at the test's end and must exit 0 with its totals."""
    running: list[subprocess.Popen[str]] = []

    def start(model: Path | str) -> Served:
        service = unique_service("pytest")
        p = subprocess.Popen(
            [gmmdet_bin_path, "serve", "--model", str(model), "--service", service, "--per-class"],
            stdout=subprocess.PIPE,
            text=True,
        )
        running.append(p)
        assert p.stdout is not None
        assert p.stdout.readline().startswith("ready")
        return Served(service, Path(model), model_file.load(str(model)))

    yield start
    for p in running:
        p.send_signal(signal.SIGTERM)
    codes = [p.wait(10) for p in running]
    assert codes == [0] * len(running)
    for p in running:
        assert p.stdout is not None and p.stdout.readline().startswith("stopped:")


@pytest.fixture
def served(serve: Callable[[Path | str], Served], sklearn_model: Path) -> Served:
    """`gmmdet serve` on the scikit-learn fixture model."""
    return serve(sklearn_model)

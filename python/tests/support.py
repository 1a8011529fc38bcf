"""Helpers the test modules share (conftest.py holds the fixtures), and the one policy on what
the suite needs but cannot make itself.

A missing gmmdet binary or generated fixture FAILS the test that needs it, with
a message naming what is missing and how to make it, as the Rust tests fail on missing fixtures.
Only an explicit opt-out, GMMDET_SKIP_MISSING=1, skips instead (scripts/test unsets it). A
missing Python package is an import error at collection, which fails the run whatever the opt-out.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import pytest

from gmmdet.ipc import DetectorPublisher, VerdictBatch, VerdictSubscriber

REPO = Path(__file__).resolve().parents[2]
SKIP_VAR = "GMMDET_SKIP_MISSING"


def missing(what: str, how: str) -> NoReturn:
    """Fails (or, with GMMDET_SKIP_MISSING=1, skips) the current test or module."""
    msg = f"missing {what}: {how}"
    if os.environ.get(SKIP_VAR) == "1":
        pytest.skip(f"{msg} ({SKIP_VAR}=1)", allow_module_level=True)
    pytest.fail(f"{msg} (or set {SKIP_VAR}=1 to skip what needs it)", pytrace=False)


def gmmdet_bin() -> str:
    """The gmmdet binary under test: $GMMDET_BIN."""
    how = "`cargo build --locked`, then GMMDET_BIN=$PWD/target/debug/gmmdet (scripts/test does both)"
    path = os.environ.get("GMMDET_BIN")
    if not path:
        missing("the gmmdet binary (GMMDET_BIN is not set)", how)
    if not os.access(path, os.X_OK):
        missing(f"the gmmdet binary (GMMDET_BIN={path} is not an executable file)", how)
    return path


def sklearn_fixtures() -> Path:
    """tests/fixtures/gen_sklearn.py's output: $GMMDET_FIXTURES, else target/fixtures/sklearn
    (where scripts/test writes it; the same rule as tests/common/mod.rs)."""
    env = os.environ.get("GMMDET_FIXTURES")
    d = Path(env) if env else REPO / "target" / "fixtures" / "sklearn"
    if not (d / "expected.json").exists():
        missing(
            f"the scikit-learn fixtures in {d}",
            f"run scripts/test, or .venv/bin/python tests/fixtures/gen_sklearn.py {d}",
        )
    return d


def unique_service(tag: str) -> str:
    """A service name no other test (or concurrent run) uses."""
    return f"gmmdet-{tag}-{os.getpid()}-{time.monotonic_ns()}"


def wait_for(pred: Callable[[], bool], secs: float = 10.0) -> bool:
    end = time.monotonic() + secs
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


def connected(det: DetectorPublisher, sub: VerdictSubscriber) -> bool:
    """Waits until the scorer listens to `det` and publishes to `sub`."""
    return wait_for(lambda: det.scorers() >= 1 and sub.scorers() >= 1)


def next_batch(sub: VerdictSubscriber, secs: float = 10.0) -> VerdictBatch:
    end = time.monotonic() + secs
    while time.monotonic() < end:
        b = sub.wait(0.01)
        if b is not None:
            return b
    raise AssertionError("no verdict batch")

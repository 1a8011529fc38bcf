"""`VerdictSubscriber.wait` against real signals and long timeouts: iceoryx2's sleep ends with
`ListenerWaitError: InterruptSignal` whenever a signal with a Python handler arrives; `wait`
must run the handler outside any except clause and go on sleeping until its timeout."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from gmmdet.ipc import DetectorPublisher, VerdictSubscriber

from support import connected, unique_service


class Handled:
    """A Python handler for `signum` while the block runs: when it ran, and whether Python was
    handling an exception then (a handler run inside an except clause sees that exception)."""

    def __init__(self, signum: int) -> None:
        self.signum, self.calls = signum, []

    def __enter__(self):
        self.old = signal.signal(self.signum, lambda *_: self.calls.append((time.monotonic(), sys.exc_info()[1])))
        return self

    def __exit__(self, *exc):
        signal.signal(self.signum, self.old)


def timed_wait(sub: VerdictSubscriber, timeout_s: float):
    t0 = time.monotonic()
    got = sub.wait(timeout_s)
    return got, t0, time.monotonic()


def test_sigusr1_from_another_process_runs_its_handler_and_the_wait_goes_on():
    sub = VerdictSubscriber(unique_service("wait-usr1"))  # no scorer: nothing will come
    with Handled(signal.SIGUSR1) as usr1:
        script = f"for i in 1 2 3; do sleep 0.1; kill -USR1 {os.getpid()}; done"
        sender = subprocess.Popen(["sh", "-c", script])
        try:
            got, t0, t1 = timed_wait(sub, 1.5)
        finally:
            sender.wait(10)  # its every signal sent while the handler is there (SIGUSR1 kills)
    assert sender.returncode == 0
    assert got is None
    assert t1 - t0 >= 1.5, f"returned after {t1 - t0:.3f} s, before its timeout"
    assert len(usr1.calls) == 3, usr1.calls
    for when, handling in usr1.calls:
        assert t0 < when < t1, "the handler ran after the wait, not during it"
        assert handling is None, f"the handler ran while {handling!r} was being handled"


def test_sigchld_of_a_finished_subprocess_does_not_end_the_wait():
    # A SIGCHLD handler (asyncio's child watchers install one) and a child that exits mid-wait.
    sub = VerdictSubscriber(unique_service("wait-chld"))
    with Handled(signal.SIGCHLD) as chld:
        child = subprocess.Popen(["sleep", "0.2"])
        try:
            got, t0, t1 = timed_wait(sub, 1.0)
        finally:
            child.wait(10)
    assert child.returncode == 0
    assert got is None and t1 - t0 >= 1.0
    assert any(t0 < when < t1 for when, _ in chld.calls), chld.calls
    assert all(handling is None for _, handling in chld.calls)


SIGINT_DURING_WAIT = textwrap.dedent(
    """
    import json, signal, sys, threading, time
    from gmmdet.ipc import VerdictSubscriber

    sub = VerdictSubscriber(sys.argv[1])
    main = threading.main_thread().ident
    threading.Timer(0.3, signal.pthread_kill, (main, signal.SIGINT)).start()
    t0 = time.monotonic()
    try:
        sub.wait(20.0)
        out = {"caught": False}
    except KeyboardInterrupt as e:
        out = {"caught": True, "context": repr(e.__context__), "cause": repr(e.__cause__)}
    out["elapsed"] = time.monotonic() - t0
    print(json.dumps(out))
    """
)


def test_sigint_during_a_wait_is_a_plain_keyboard_interrupt():
    # In a process of its own: a KeyboardInterrupt that escapes would end pytest's session.
    service = unique_service("wait-int")
    out = subprocess.run(
        [sys.executable, "-c", SIGINT_DURING_WAIT, service], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stderr == "", out.stderr  # no traceback, no "During handling of the above exception"
    said = json.loads(out.stdout)
    assert said["caught"] and said["context"] == "None" and said["cause"] == "None", said
    assert 0.3 <= said["elapsed"] < 10, said  # the interrupt ended the wait, and promptly


@pytest.mark.parametrize("forever", [math.inf, float("inf"), 1e300], ids=["math.inf", "float-inf", "1e300"])
def test_an_unbounded_wait_returns_the_batch_that_comes(served, forever):
    sub = VerdictSubscriber(served.service)
    det = DetectorPublisher(served.service, detector_id=31, logit_dim=7)
    assert connected(det, sub)
    got = {}

    def wait() -> None:
        try:
            got["batch"] = sub.wait(forever)
        except BaseException as e:  # reported below, not lost in the thread
            got["error"] = e
        got["at"] = time.monotonic()

    waiter = threading.Thread(target=wait, daemon=True)  # daemon: a wait that never ends fails below
    waiter.start()
    time.sleep(0.3)
    assert waiter.is_alive(), got
    sent = time.monotonic()
    det.publish(5, np.zeros((1, 4)), [0.9], [0], np.zeros((1, 7), np.float32))
    waiter.join(20)
    assert not waiter.is_alive(), "wait(inf) did not return the batch published 0.3 s after it began"
    assert "error" not in got, got
    with got["batch"] as b:
        assert (b.header.detector_id, b.header.frame_id) == (31, 5)
    assert got["at"] >= sent


@pytest.mark.parametrize("bad", [-1, -0.001, -math.inf, math.nan])
def test_a_negative_or_nan_timeout_is_refused_naming_it(bad):
    sub = VerdictSubscriber(unique_service("wait-bad"))
    with pytest.raises(ValueError, match=rf"timeout_s .*got {bad!r}"):
        sub.wait(bad)
    with pytest.raises(TypeError, match="timeout_s"):
        sub.wait("1")
    t0 = time.monotonic()
    assert sub.wait(0) is None and time.monotonic() - t0 < 1.0

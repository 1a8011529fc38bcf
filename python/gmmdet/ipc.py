"""Python clients of `gmmdet serve`, on the official iceoryx2 package and numpy.

    configure_logging()                                   # optional: iceoryx2 logs errors only
    sub = VerdictSubscriber("gmmdet")                     # before publishing: no history is kept
    det = DetectorPublisher("gmmdet", detector_id=1, logit_dim=16, head=Head.SOFTMAX)
    det.publish(frame_id, boxes, scores, labels, logits)  # written straight into shared memory
    det.publish_frame(frame_id + 1, frame)                # or a gmmdet.frame.Frame
    batch = sub.wait(1.0)                                 # None once the timeout passed
    if batch is not None:
        with batch:                                       # releases the sample on exit
            first = batch.verdicts["max_log_likelihood"].copy(), batch.header.frame_id

(tests/test_ipc.py runs this example, with and without a scorer.) A received batch views shared
memory: use it inside the `with` block (or call `release()`), and never touch its arrays
afterwards; copy what must outlive it. Element counts come from the gmmdet headers, never from
`Slice.len()` (it returns bytes in iceoryx2 0.10, issue #1533).

Importing this module changes nothing in the process: iceoryx2's log level is the caller's to
set, with `configure_logging()` or iceoryx2's own functions.
"""

from __future__ import annotations

import ctypes
import os
import secrets
import stat
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import iceoryx2 as iox2
import numpy as np
from numpy.typing import ArrayLike

from . import schema as s
from .frame import Frame
from .schema import Head, HeadLike

__all__ = ["DetectorPublisher", "Head", "Qos", "VerdictBatch", "VerdictSubscriber", "configure_logging"]


def configure_logging(level: iox2.LogLevel = iox2.LogLevel.Error) -> None:
    """Sets iceoryx2's process-wide log level: from the environment variable IOX2_LOG_LEVEL when
    it is set, else `level` (by default errors only, what gmmdet's own commands use). Nothing in
    gmmdet calls this for you."""
    iox2.set_log_level_from_env_or(level)


@dataclass(frozen=True)
class Qos:
    """The same defaults as the Rust side (src/ipc/qos.rs); every process must state the same."""

    max_detectors: int = 8
    max_verdict_subscribers: int = 16
    buffer: int = 16
    max_nodes: int = 64


LOGIT_SUBSCRIBERS = 6
VERDICT_PUBLISHERS = 4

DOMAIN_VAR = "GMMDET_IPC_DOMAIN"
_domain: tuple[Any, str | None] | None = None


def _private_dir(path: str) -> None:
    """Creates `path` 0700, or checks that the one there is a directory of ours no one else can
    enter (src/ipc/domain.rs, the same rules)."""
    try:
        os.mkdir(path, 0o700)
        return
    except FileExistsError:
        pass
    st = os.lstat(path)
    why = None
    if not stat.S_ISDIR(st.st_mode):
        why = "not a directory"
    elif st.st_uid != os.geteuid():
        why = f"owned by uid {st.st_uid}, not {os.geteuid()}"
    elif st.st_mode & 0o077:
        why = f"mode {st.st_mode & 0o777:o} lets other users in"
    if why:
        raise PermissionError(f"{path}: {why}; remove it, or set {DOMAIN_VAR}=iceoryx2")


def _domain_token(path: str) -> str:
    """The token in `path`, or a new one linked there whole by whichever process comes first."""

    def read() -> str | None:
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
        except FileNotFoundError:
            return None
        with os.fdopen(fd) as f:
            token = f.read().strip()
        if len(token) != 16 or any(c not in "0123456789abcdefABCDEF" for c in token):
            raise ValueError(f"{path}: not a domain token: {token!r}")
        return token

    token = read()
    if token is not None:
        return token
    tmp = f"{path}.{os.getpid()}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(8))
    try:
        os.link(tmp, path)
    except FileExistsError:
        pass
    finally:
        os.unlink(tmp)
    token = read()
    if token is None:  # linked above, by us or by whichever process came first
        raise FileNotFoundError(f"{path}: the domain token vanished as it was made")
    return token


def _config() -> tuple[Any, str | None]:
    """The iceoryx2 configuration of gmmdet's domain: a private one per user unless
    GMMDET_IPC_DOMAIN=iceoryx2 (src/ipc/domain.rs says why and where)."""
    global _domain
    if _domain is not None:
        return _domain
    mode = os.environ.get(DOMAIN_VAR, "")
    cfg = iox2.config.default()
    if mode == "iceoryx2":
        _domain = (cfg, None)
        return _domain
    if mode:
        raise ValueError(f'{DOMAIN_VAR}={mode!r}: expected unset (a private domain per user) or "iceoryx2"')
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = os.path.join(runtime, "gmmdet") if runtime else f"/tmp/gmmdet-{os.geteuid()}"
    _private_dir(base)
    root = os.path.join(base, "iceoryx2")
    _private_dir(root)
    prefix = f"iox2_{_domain_token(os.path.join(base, 'domain'))}_"
    cfg.global_cfg.root_path = iox2.Path.new(root + "/")
    cfg.global_cfg.prefix = iox2.FileName.new(prefix)
    _domain = (cfg, prefix)
    return _domain


def _node() -> Any:
    """A node in gmmdet's domain; then the domain's global_mgmt files are made 0600 (iceoryx2
    creates them writable by every user)."""
    cfg, prefix = _config()
    node = iox2.NodeBuilder.new().config(cfg).create(iox2.ServiceType.Ipc)
    if prefix is not None:
        for name in os.listdir("/dev/shm"):
            if name.startswith(prefix) and name.endswith(".global_mgmt"):
                path = os.path.join("/dev/shm", name)
                try:
                    st = os.stat(path)
                    if st.st_uid == os.geteuid() and st.st_mode & 0o077:
                        os.chmod(path, 0o600)
                except OSError:
                    pass
    return node


def _services(node: Any, base: str, leg: str, qos: Qos) -> tuple[Any, Any]:
    name = iox2.ServiceName.new(f"{base}/{leg}")
    if leg == "logits":
        header, pubs, subs = s.LogitBatchHeader, qos.max_detectors, LOGIT_SUBSCRIBERS
    else:
        header, pubs, subs = s.VerdictBatchHeader, VERDICT_PUBLISHERS, qos.max_verdict_subscribers
    ps = (
        node.service_builder(name)
        .publish_subscribe(iox2.Slice[s.Word])
        .user_header(header)
        .max_publishers(pubs)
        .max_subscribers(subs)
        .subscriber_max_buffer_size(qos.buffer)
        .history_size(0)
        .enable_safe_overflow(True)
        .max_nodes(qos.max_nodes)
        .open_or_create()
    )
    ev = (
        node.service_builder(name)
        .event()
        .max_notifiers(pubs)
        .max_listeners(subs)
        .max_nodes(qos.max_nodes)
        .open_or_create()
    )
    return ps, ev


def _bytes_at(address: int, nbytes: int) -> ctypes.Array[ctypes.c_char]:
    return (ctypes.c_char * nbytes).from_address(address)


class DetectorPublisher:
    """Publishes one detector's frames to NAME/logits. `head` takes a `Head` or its older
    spellings (the wire value 0/1, "softmax"/"sigmoid"); the attribute `head` is a `Head`."""

    def __init__(
        self,
        service: str = "gmmdet",
        detector_id: int = 1,
        logit_dim: int = 0,
        head: HeadLike = Head.SOFTMAX,
        qos: Qos | None = None,
    ) -> None:
        if logit_dim <= 0:
            raise ValueError("logit_dim must be positive")
        qos = Qos() if qos is None else qos
        self.detector_id, self.logit_dim = detector_id, logit_dim
        self.head: Head = Head.parse(head)
        self._node = _node()
        self._ps, self._ev = _services(self._node, service, "logits", qos)
        self._publisher = (
            self._ps.publisher_builder()
            .initial_max_slice_len(128 * (s.META_WORDS + logit_dim))
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .create()
        )
        self._notifier = self._ev.notifier_builder().create()

    def scorers(self) -> int:
        """Scorers subscribed to the logits."""
        return self._ps.dynamic_config.number_of_subscribers

    def publish(
        self,
        frame_id: int,
        boxes: ArrayLike,
        scores: ArrayLike,
        labels: ArrayLike,
        logits: ArrayLike,
        capture_ns: int | None = None,
    ) -> int:
        """One frame: boxes [n, 4], scores [n], labels [n], logits [n, D]. Returns how many
        subscribers received it."""
        logits = np.asarray(logits)
        n = len(logits)
        if logits.shape != (n, self.logit_dim) and not (n == 0 and logits.size == 0):
            raise ValueError(f"logits must be [n, {self.logit_dim}], got {logits.shape}")
        boxes = np.asarray(boxes, dtype=np.float32).reshape(n, 4)
        scores, labels = np.asarray(scores), np.asarray(labels)
        if len(scores) != n or len(labels) != n:
            raise ValueError(f"{n} logit rows but {len(scores)} scores and {len(labels)} labels")
        sample = self._publisher.loan_slice_uninit(n * (s.META_WORDS + self.logit_dim))
        if n:
            mem = _bytes_at(sample.payload_ptr, 4 * n * (s.META_WORDS + self.logit_dim))
            meta = np.frombuffer(mem, dtype=s.DETECTION_META_DTYPE, count=n)
            meta["x1"], meta["y1"], meta["x2"], meta["y2"] = boxes.T
            meta["score"] = scores
            meta["label"] = labels
            np.frombuffer(mem, dtype="<f4", count=n * self.logit_dim, offset=4 * s.META_WORDS * n).reshape(
                n, self.logit_dim
            )[:] = logits
            del meta, mem  # no view may outlive the loan
        h = sample.user_header().contents
        h.schema_version = s.SCHEMA_VERSION
        h.head = self.head
        h.detector_id = self.detector_id
        h.frame_id = frame_id
        h.capture_ns = time.monotonic_ns() if capture_ns is None else capture_ns
        h.publish_ns = time.monotonic_ns()
        h.num_detections = n
        h.logit_dim = self.logit_dim
        del h
        heard = sample.assume_init().send()
        self._notifier.notify()
        return heard

    def publish_frame(self, frame_id: int, frame: Frame, capture_ns: int | None = None) -> int:
        """A `gmmdet.frame.Frame` (e.g. from `LogitDetector.frame`); its head must be this
        publisher's."""
        if frame.head != self.head:
            raise ValueError(
                f"frame head {frame.head} ({frame.head.label}) but the publisher was made for head "
                f"{self.head} ({self.head.label})"
            )
        return self.publish(frame_id, frame.boxes, frame.scores, frame.labels, frame.logits, capture_ns)


class VerdictBatch:
    """A received verdict batch: numpy views of the shared memory, valid until `release()`."""

    verdicts: np.ndarray  # [n] of VERDICT_DTYPE; None once released
    per_class: np.ndarray | None  # [n, num_classes] float32 when the scorer sends them

    def __init__(self, sample: Any, header: s.VerdictBatchHeader) -> None:
        self._sample = sample
        self.header = header  # a copy, safe after release
        n, c = header.num_detections, header.num_classes
        mem = _bytes_at(sample.payload_ptr, 4 * n * (s.VERDICT_WORDS + c)) if n else b""
        self.verdicts = np.frombuffer(mem, dtype=s.VERDICT_DTYPE, count=n)
        self.per_class = (
            np.frombuffer(mem, dtype="<f4", count=n * c, offset=4 * s.VERDICT_WORDS * n).reshape(n, c) if c else None
        )

    @property
    def accept(self) -> np.ndarray:
        """[n] bool: the ACCEPT flag of each verdict."""
        return (self.verdicts["flags"] & s.ACCEPT) != 0

    def release(self) -> None:
        """Returns the sample to iceoryx2; the arrays must not be used afterwards."""
        if self._sample is not None:
            self.verdicts = self.per_class = None  # type: ignore[assignment]
            self._sample.delete()
            self._sample = None

    def __enter__(self) -> VerdictBatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class _Lru(OrderedDict[int, int]):
    """A dict of at most `size` entries that forgets the least recently used one."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = size

    def touch(self, key: int, value: int) -> None:
        self[key] = value
        self.move_to_end(key)
        if len(self) > self.size:
            self.popitem(last=False)


class VerdictSubscriber:
    """Receives verdict batches from NAME/verdicts and counts what it missed, as the Rust client
    does: `lost` frames from gaps in each detector's frame ids (whatever the cause),
    `lost_batches` from gaps in each scorer's sequence numbers (the verdict leg only). Frame ids
    going backwards are a detector restart (`detector_restarts`), not a gap."""

    DETECTORS = 1024
    SCORERS = 4

    def __init__(self, service: str = "gmmdet", qos: Qos | None = None) -> None:
        qos = Qos() if qos is None else qos
        self._node = _node()
        self._ps, self._ev = _services(self._node, service, "verdicts", qos)
        self._subscriber = self._ps.subscriber_builder().buffer_size(qos.buffer).create()
        self._listener = self._ev.listener_builder().create()
        self._frames = _Lru(self.DETECTORS)  # detector id -> last frame id
        self._sequences = _Lru(self.SCORERS)  # scorer id -> last sequence
        self.lost = 0
        self.lost_batches = 0
        self.scorer_restarts = 0
        self.detector_restarts = 0
        self.rejected_batches = 0

    def scorers(self) -> int:
        """Scorers publishing verdicts on this service."""
        return self._ps.dynamic_config.number_of_publishers

    def receive(self) -> VerdictBatch | None:
        """The next batch if one is waiting, else None (never blocks); malformed batches are
        dropped and counted in `rejected_batches`."""
        while True:
            sample = self._subscriber.receive()
            if sample is None:
                return None
            h = s.VerdictBatchHeader.from_buffer_copy(sample.user_header().contents)
            words = sample.header.number_of_elements
            if h.schema_version != s.SCHEMA_VERSION or h.num_detections * (s.VERDICT_WORDS + h.num_classes) > words:
                self.rejected_batches += 1
                sample.delete()
                continue
            self._count_sequence(h.scorer_id, h.sequence)
            self._count_frame(h.detector_id, h.frame_id)
            return VerdictBatch(sample, h)

    def _count_sequence(self, scorer: int, sequence: int) -> None:
        last = self._sequences.get(scorer)
        if last is not None:
            self.lost_batches += max(0, sequence - last - 1)
            sequence = max(sequence, last)
        elif self._sequences:
            self.scorer_restarts += 1
            self.lost_batches += sequence  # the new scorer's batches before this one
        self._sequences.touch(scorer, sequence)

    def _count_frame(self, detector: int, frame: int) -> None:
        last = self._frames.get(detector)
        if last is not None:
            if frame <= last:
                self.detector_restarts += 1
            else:
                self.lost += frame - last - 1
        self._frames.touch(detector, frame)

    def wait(self, timeout_s: float) -> VerdictBatch | None:
        """The next batch, sleeping on the verdict event service; None only once `timeout_s`
        has passed (a notification whose sample was already taken does not end the wait)."""
        end = time.monotonic() + timeout_s
        while True:
            b = self.receive()
            if b is not None:
                return b
            left = end - time.monotonic()
            if left <= 0:
                return None
            self._listener.timed_wait(iox2.Duration.from_micros(max(1, int(left * 1e6))))

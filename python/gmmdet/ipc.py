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

Every gmmdet process of a user, Rust or Python, meets in that user's private iceoryx2 domain
(crates/gmmdet-ipc/src/domain.rs, the same rules on both sides; `GMMDET_IPC_DOMAIN=iceoryx2` leaves it). What
keeps a process out of it is a `DomainError` (or, for a directory someone else could enter, a
PermissionError) naming the file, what is wrong with it and what to do.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import hashlib
import importlib.metadata
import json
import math
import numbers
import operator
import os
import re
import secrets
import stat
import struct
import time
import warnings
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import iceoryx2 as iox2
import numpy as np
from numpy.typing import ArrayLike

from . import schema as s
from .frame import Frame, checked_labels, checked_reals, checked_rows
from .schema import Head, HeadLike

__all__ = [
    "DetectorPublisher",
    "DomainError",
    "Head",
    "Qos",
    "ServedModel",
    "VerdictBatch",
    "VerdictSubscriber",
    "configure_logging",
    "served_model",
    "status",
]


def configure_logging(level: iox2.LogLevel = iox2.LogLevel.Error) -> None:
    """Sets iceoryx2's process-wide log level: from the environment variable IOX2_LOG_LEVEL when
    it is set, else `level` (by default errors only, what gmmdet's own commands use). Nothing in
    gmmdet calls this for you."""
    iox2.set_log_level_from_env_or(level)


@dataclass(frozen=True)
class Qos:
    """The same defaults as the Rust side (crates/gmmdet-ipc/src/qos.rs); every process must state the same."""

    max_detectors: int = 8
    max_verdict_subscribers: int = 16
    buffer: int = 16
    max_nodes: int = 64


LOGIT_SUBSCRIBERS = 6
VERDICT_PUBLISHERS = 4

DOMAIN_VAR = "GMMDET_IPC_DOMAIN"
FALLBACK_POINTER = ".cache/gmmdet/tmp-domain"  # below $HOME: the name of a fallback base in /tmp
_domain: tuple[Any, str | None] | None = None
_token_file = "<base>/domain"  # the private domain's token file, once resolved
_told: set[str] = set()  # the warnings of the domain given so far: each once per process


class DomainError(RuntimeError):
    """gmmdet's private iceoryx2 domain cannot be used as it is: its message names the file or
    directory, what is wrong with it and what to do (crates/gmmdet-ipc/src/domain.rs, the same rules)."""


def _dir_problem(path: str) -> str | None:
    """Creates `path` 0700, or says why the one there is not a directory of ours no one else
    can enter (None when it is one)."""
    try:
        os.mkdir(path, 0o700)
        return None
    except FileExistsError:
        pass
    st = os.lstat(path)
    if not stat.S_ISDIR(st.st_mode):
        return "not a directory"
    if st.st_uid != os.geteuid():
        return f"owned by uid {st.st_uid}, not {os.geteuid()}"
    if st.st_mode & 0o077:
        return f"mode {st.st_mode & 0o777:o} lets other users in"
    return None


def _private_dir(path: str) -> None:
    """Creates `path` 0700, or checks that the one there is a directory of ours no one else can
    enter: a directory another user made first would let them in."""
    why = _dir_problem(path)
    if why:
        raise PermissionError(f"{path}: {why}; remove it, or set {DOMAIN_VAR}=iceoryx2")


def _read_small(path: str, absent: tuple[type[OSError], ...] = (FileNotFoundError, NotADirectoryError)) -> str | None:
    """A small regular file's text (at most 4096 bytes), never through a symlink nor waiting on
    a FIFO; None when it does not exist (an error of `absent` opening it). Anything else there
    is a DomainError naming it."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK)
    except absent:
        return None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise DomainError(f"{path}: a symbolic link, not a regular file; remove it") from None
        raise DomainError(f"{path}: {e.strerror}") from e
    with os.fdopen(fd, "rb") as f:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise DomainError(f"{path}: {_file_kind(mode)}, not a regular file; remove it")
        return f.read(4096).decode(errors="replace")


def _file_kind(mode: int) -> str:
    for test, kind in [
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ]:
        if test(mode):
            return kind
    return f"a file of type {stat.S_IFMT(mode):o}"


def _domain_token(path: str) -> str:
    """The token in `path`, or a new one linked there whole by whichever process comes first."""

    def read() -> str | None:
        text = _read_small(path)
        if text is None:
            return None
        token = text.strip()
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


def _base() -> str:
    """The base directory of this user's private domain: `$XDG_RUNTIME_DIR/gmmdet`; else the
    fallback recorded in `$HOME/.cache/gmmdet/tmp-domain` once the user's processes moved there
    (even when `/tmp/gmmdet-<uid>` is free again: a fresh one would split the user's processes
    across two domains); else `/tmp/gmmdet-<uid>`; else (another user holds that name: /tmp is
    sticky, so its owner cannot even remove it) a new fallback recorded there. The user is told
    of a fallback."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        base = os.path.join(runtime, "gmmdet")
        _private_dir(base)
        return base
    tmp = f"/tmp/gmmdet-{os.geteuid()}"
    home = os.environ.get("HOME")
    pointer = os.path.join(home, FALLBACK_POINTER) if home else None
    if pointer is not None:
        base = _read_pointer(pointer, tmp)
        if base is not None and _usable(base):
            _warn_fallback(tmp, "a fallback recorded earlier", base, pointer)
            return base
    why = _dir_problem(tmp)
    if why is None:
        return tmp
    try:
        if pointer is None:
            raise FileNotFoundError("HOME is not set")
        base = _fallback_base(tmp, pointer)
    except OSError as e:
        raise DomainError(
            f"{tmp}: {why}, and no fallback: {e}; set XDG_RUNTIME_DIR to a private directory of this user's"
        ) from e
    _warn_fallback(tmp, f"not usable: {why}", base, pointer)
    return base


def _warn_fallback(tmp: str, why: str, base: str, pointer: str) -> None:
    message = (
        f"{tmp}: {why}: this user's gmmdet domain is {base} instead (recorded in {pointer}); "
        "set XDG_RUNTIME_DIR to a private directory to avoid /tmp"
    )
    if message not in _told:
        _told.add(message)
        # _warn_fallback, _base, _config, _node, the client's constructor, its caller
        warnings.warn(message, RuntimeWarning, stacklevel=6)


def _usable(base: str) -> bool:
    """Whether `base` is a private directory of ours (made 0700 when it is gone)."""
    try:
        return _dir_problem(base) is None
    except OSError:
        return False


@contextlib.contextmanager
def _locked(path: str) -> Iterator[None]:
    """An exclusive flock on `path` (created 0600, never through a symlink) while in the block:
    the user's processes, Rust or Python, take turns."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _fallback_base(tmp: str, pointer: str) -> str:
    """When `tmp` is not usable and the pointer names no usable fallback: under an exclusive
    lock beside the pointer (processes starting together agree on one), the fallback recorded
    meanwhile, or a new `<tmp>-<16 random hex>` (a name no one can know before it exists)
    recorded in the pointer."""
    cache = os.path.dirname(pointer)
    os.makedirs(cache, 0o700, exist_ok=True)
    _private_dir(cache)
    with _locked(f"{pointer}.lock"):
        base = _read_pointer(pointer, tmp)
        if base is not None and _usable(base):
            return base
        made = _new_fallback_dir(tmp)
        try:
            _replace_whole(pointer, made + "\n")
        except BaseException:
            with contextlib.suppress(OSError):
                os.rmdir(made)
            raise
        return made


def _read_pointer(pointer: str, tmp: str) -> str | None:
    """The fallback a pointer file names: None when there is none (a HOME this user cannot
    reach, as HOME=/dev/null or another user's kept by su, has none), or it names anything but
    `<tmp>-<16 lowercase hex>`."""
    text = _read_small(pointer, absent=(FileNotFoundError, NotADirectoryError, PermissionError))
    if text is None:
        return None
    base = text.strip()
    return base if re.fullmatch(re.escape(tmp) + "-[0-9a-f]{16}", base) else None


def _new_fallback_dir(tmp: str) -> str:
    """A new private `<tmp>-<16 hex>`, under a name no one could have guessed."""
    for _ in range(16):
        path = f"{tmp}-{secrets.token_hex(8)}"
        try:
            os.mkdir(path, 0o700)
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"no free name {tmp}-<hex> for a fallback directory after 16 tries")


def _replace_whole(path: str, text: str) -> None:
    """Replaces `path` whole with `text`: a temporary beside it (0600), synced, renamed over it.
    Called under the lock that guards `path`."""
    tmp = f"{path}.{os.getpid()}.tmp"
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)  # left by a process of the same pid: the directory is ours alone
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _foreign_counter(token: str) -> tuple[str, int] | None:
    """The node counter of `token`'s domain and its owner, when another user owns it."""
    path = _node_counter_path(f"iox2_{token}_")
    try:
        uid = os.lstat(path).st_uid
    except FileNotFoundError:
        return None
    return None if uid == os.geteuid() else (path, uid)


def _token_not_taken(base: str, token_file: str, token: str) -> str:
    """The domain's token, unless another user owns its node counter: they made it after ours
    vanished (a logout's RemoveIPC, a cleared /dev/shm) while the token file lived on, and the
    user cannot remove it from the sticky /dev/shm. The token is then given up for a new one,
    under a lock so that the user's processes agree, with a warning."""
    if _foreign_counter(token) is None:
        return token
    with _locked(os.path.join(base, "domain.lock")):
        for _ in range(3):
            token = _domain_token(token_file)
            taken = _foreign_counter(token)
            if taken is None:
                return token
            counter, uid = taken
            warnings.warn(
                f"{counter}: owned by uid {uid}, another user, who made it after this user's was removed; "
                "this user's gmmdet domain moves to a new token",
                RuntimeWarning,
                stacklevel=5,  # _token_not_taken, _config, _node, the client's constructor, its caller
            )
            _replace_whole(token_file, secrets.token_hex(8))
        token = _domain_token(token_file)
    if _foreign_counter(token) is not None:
        raise DomainError(f"{token_file}: every new token's node counter is another user's")
    return token


def _config() -> tuple[Any, str | None]:
    """The iceoryx2 configuration of gmmdet's domain and its prefix: a private one per user
    unless GMMDET_IPC_DOMAIN=iceoryx2 (crates/gmmdet-ipc/src/domain.rs says why and where)."""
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
    base = _base()
    root = os.path.join(base, "iceoryx2")
    _private_dir(root)
    global _token_file
    _token_file = os.path.join(base, "domain")
    prefix = f"iox2_{_token_not_taken(base, _token_file, _domain_token(_token_file))}_"
    cfg.global_cfg.root_path = iox2.Path.new(root + "/")
    cfg.global_cfg.prefix = iox2.FileName.new(prefix)
    _domain = (cfg, prefix)
    return _domain


def _iceoryx2_version() -> tuple[int, int, int]:
    """The iceoryx2 package's major, minor, patch: the version iceoryx2 marks its shared
    memory with, and puts in the node counter's name."""
    text = importlib.metadata.version("iceoryx2")
    m = re.match(r"(\d+)\.(\d+)\.(\d+)", text)
    if m is None:
        raise DomainError(f"iceoryx2 version {text!r}: expected major.minor.patch")
    return int(m[1]), int(m[2]), int(m[3])


# The Rust type iceoryx2 0.10 keeps the node counter in: its shared memory's name carries the
# SHA-1 of the type's name (iceoryx2-cal's dynamic_storage_configuration.rs, path_for_with_type).
_NODE_COUNTER_TYPE = b"iceoryx2::node::global_management_segment::State"


def _node_counter_path(prefix: str) -> str:
    """`/dev/shm/<prefix><SHA-1 of the counter's type>_node.<major_minor_patch>.global_mgmt`:
    where iceoryx2 keeps the domain's node counter (its GlobalManagementSegment)."""
    major, minor, patch = _iceoryx2_version()
    type_hash = hashlib.sha1(_NODE_COUNTER_TYPE).hexdigest()
    return f"/dev/shm/{prefix}{type_hash}_node.{major}_{minor}_{patch}.global_mgmt"


def _node_counter_mark() -> int:
    """The u64 iceoryx2 writes first in its shared memory once it is initialised."""
    major, minor, patch = _iceoryx2_version()
    return (major << 32) | (minor << 16) | patch


def _create_node_counter(path: str) -> None:
    """Creates the node counter as iceoryx2 would, but never open to others (iceoryx2 makes it
    0666, and a chmod after the fact leaves a window in which another user opens it and keeps the
    descriptor): write-only while it is filled in (iceoryx2's openers wait for the read bit),
    then 0600. There already: nothing."""
    data = struct.pack("<QI4x", _node_counter_mark(), 0)  # version, node counter, padding
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o200)
    except FileExistsError:
        return
    except OSError as e:
        raise DomainError(f"{path}: creating iceoryx2's node counter: {e}") from e
    try:
        os.ftruncate(fd, len(data))
        if os.pwrite(fd, data, 0) != len(data):
            raise OSError("short write")
        os.fchmod(fd, 0o600)
    except OSError as e:
        with contextlib.suppress(OSError):
            os.unlink(path)  # half made, it would keep every opener waiting for its read bit
        raise DomainError(f"{path}: creating iceoryx2's node counter: {e}") from e
    finally:
        os.close(fd)


def _check_node_counter(path: str) -> None:
    """Refuses a node counter another user owns, or whose version mark is not iceoryx2's:
    every new node of the domain would fail, with an error that does not say why."""

    def damaged(what: str) -> DomainError:
        return DomainError(
            f"{path}: iceoryx2's node counter is damaged ({what}); stop every gmmdet process of this "
            "user, remove the file, and start again"
        )

    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISREG(st.st_mode):
        raise damaged("not a regular file")
    if st.st_uid != os.geteuid():
        raise DomainError(
            f"{path}: iceoryx2's node counter is owned by uid {st.st_uid}, not {os.geteuid()}; remove "
            f"{_token_file} to start a new domain (a new token, so new names)"
        )
    if not st.st_mode & 0o400:
        return  # being filled in by another process: iceoryx2 waits for it
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        try:
            head = os.pread(fd, 8, 0)
        finally:
            os.close(fd)
    except OSError as e:
        raise damaged(f"unreadable: {e}") from e
    expected = _node_counter_mark()
    if len(head) < 8:
        raise damaged(f"{len(head)} bytes, expected a version mark of 8 ({expected:#x})")
    found = struct.unpack("<Q", head)[0]
    if found != expected:
        raise damaged(f"version mark {found:#x}, expected {expected:#x}")


def _close_node_counters(prefix: str) -> None:
    """After a node starts: every node counter of the domain that is ours yet open to others
    (made by a program other than gmmdet: iceoryx2 itself makes it 0666) is made 0600, with a
    warning, since it was open until now."""
    for name in os.listdir("/dev/shm"):
        if not (name.startswith(prefix) and name.endswith(".global_mgmt")):
            continue
        path = os.path.join("/dev/shm", name)
        try:
            st = os.lstat(path)
            if not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid() or not st.st_mode & 0o077:
                continue
            os.chmod(path, 0o600)
        except OSError:
            continue
        warnings.warn(
            f"{path}: was mode {st.st_mode & 0o777:o}, open to other users (made by a program other than "
            "gmmdet); now 0600",
            RuntimeWarning,
            stacklevel=4,  # _close_node_counters, _node, the client's constructor, its caller
        )


def _node() -> Any:
    """A node in gmmdet's domain. In a private one the node counter is created 0600 first, and
    one found damaged or not ours is refused (`DomainError`) before iceoryx2 trips over it."""
    cfg, prefix = _config()
    if prefix is not None:
        counter = _node_counter_path(prefix)
        _create_node_counter(counter)
        _check_node_counter(counter)
    node = iox2.NodeBuilder.new().config(cfg).create(iox2.ServiceType.Ipc)
    if prefix is not None:
        _close_node_counters(prefix)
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


_U64_MAX = 2**64 - 1


def _u64(name: str, value: int) -> int:
    """`value` as an int in [0, 2**64 - 1]; else an error naming it (the header's ctypes fields
    would wrap it silently: frame -1 would arrive as 2**64 - 1). A bool is refused: an int to
    Python, but no id nor time."""
    _not_bool(name, value)
    try:
        v = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an integer, got {value!r}") from None
    if not 0 <= v <= _U64_MAX:
        raise ValueError(f"{name} must be in [0, 2**64 - 1], got {v}")
    return v


def _not_bool(name: str, value: object) -> None:
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be an integer, not a bool: got {value!r}")


def _logit_dim(value: int) -> int:
    """`value` as an int in [1, MAX_DIM], the scorer's largest logit dimension; else an error
    naming it (iceoryx2 would fail deep in the publisher's making, or the scorer refuse every
    batch)."""
    _not_bool("logit_dim", value)
    try:
        d = operator.index(value)
    except TypeError:
        raise TypeError(f"logit_dim must be an integer, got {value!r}") from None
    if not 1 <= d <= s.MAX_DIM:
        raise ValueError(f"logit_dim must be in [1, {s.MAX_DIM}] (the scorer's largest), got {d}")
    return d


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
        logit_dim = _logit_dim(logit_dim)
        qos = Qos() if qos is None else qos
        self.detector_id, self.logit_dim = _u64("detector_id", detector_id), logit_dim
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
        """One frame: boxes [n, 4], scores [n], labels [n], logits [n, D], n at most
        `gmmdet.schema.MAX_DETECTIONS`. Returns how many subscribers received it. Anything the
        wire cannot carry as given (a shape, an id or a label out of its type's range, numbers
        that are not real, a finite box or score beyond float32's range) is a ValueError naming
        it (a bool for an id or a time: a TypeError), and nothing is sent; non-finite logits,
        and logits beyond float32's range, are sent (the scorer flags those detections
        INVALID_INPUT)."""
        frame_id = _u64("frame_id", frame_id)
        capture_ns = time.monotonic_ns() if capture_ns is None else _u64("capture_ns", capture_ns)
        logits = checked_reals("logits", logits, overflow_ok=True)
        n = len(logits) if logits.ndim else 0
        if logits.shape != (n, self.logit_dim) and not (n == 0 and logits.size == 0):
            raise ValueError(f"logits must be [n, {self.logit_dim}], got {logits.shape}")
        if n > s.MAX_DETECTIONS:
            raise ValueError(f"logits has {n} rows: a frame carries at most {s.MAX_DETECTIONS} detections")
        logits = logits.reshape(n, self.logit_dim)
        boxes, scores = checked_rows("boxes", boxes, (n, 4)), checked_rows("scores", scores, (n,))
        labels = checked_labels(labels, n)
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
        h.capture_ns = capture_ns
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
        has passed (a notification whose sample was already taken does not end the wait).
        `math.inf` waits until a batch comes. A signal that interrupts the sleep runs its Python
        handler and the wait goes on, so a SIGINT is a plain KeyboardInterrupt out of `wait`."""
        end = time.monotonic() + _timeout(timeout_s)
        while True:
            b = self.receive()
            if b is not None:
                return b
            left = end - time.monotonic()
            if left <= 0:
                return None
            if not self._sleep(min(left, _WAIT_SLICE_S)):
                _run_signal_handlers()

    def _sleep(self, secs: float) -> bool:
        """Sleeps on the event service for at most `secs`; False when a signal interrupted it.
        The except clause calls nothing: Python runs pending signal handlers at its next call,
        and that must come after the clause, or a handler's exception (KeyboardInterrupt) would
        be raised while iceoryx2's error is being handled, chained to it."""
        duration = iox2.Duration.from_micros(max(1, int(secs * 1e6)))
        try:
            self._listener.timed_wait(duration)
        except iox2.ListenerWaitError as e:
            if e.args != _INTERRUPTED:
                raise
            return False
        return True


_WAIT_SLICE_S = 3600.0  # the longest single sleep: iceoryx2's Duration cannot hold math.inf
_INTERRUPTED = ("InterruptSignal",)  # ListenerWaitError's args when a signal ended the sleep


def _timeout(timeout_s: float) -> float:
    """`timeout_s` checked: a number of seconds >= 0, or math.inf for none."""
    if not isinstance(timeout_s, numbers.Real):
        raise TypeError(f"timeout_s must be a number of seconds, got {timeout_s!r}")
    t = float(timeout_s)
    if math.isnan(t) or t < 0:
        raise ValueError(f"timeout_s must be >= 0 seconds (math.inf: no timeout), got {timeout_s!r}")
    return t


def _run_signal_handlers() -> None:
    """Runs the Python handlers of the signals that arrived (in the main thread; elsewhere
    nothing): their exceptions, KeyboardInterrupt among them, come out of here."""
    ctypes.pythonapi.PyErr_CheckSignals()


# ---- The control service: asking the scorer ------------------------------------------------

# The control service's QoS (crates/gmmdet-ipc/src/qos.rs): clients and servers at once, and the
# requests and responses each client may have in flight.
CONTROL_CLIENTS, CONTROL_SERVERS, CONTROL_IN_FLIGHT = 16, 2, 2
MAX_CONTROL_REQUEST = 64 << 10


@dataclass(frozen=True)
class ServedModel:
    """What a scorer serves: what a publisher's frames must match, without the model file."""

    logit_dim: int
    head: Head
    num_classes: int
    threshold: float | None  # theta_OSE, None when the model carries none
    model_id: int  # FNV-1a 64 of the model file, as in verdict headers


def _control_client(service: str, qos: Qos, deadline: float) -> Any | None:
    """A client of NAME/control once a scorer has made it and a client slot is free; None if not
    before `deadline` (time.monotonic())."""
    node = _node()
    name = iox2.ServiceName.new(f"{service}/control")
    while True:
        try:
            rr = (
                node.service_builder(name)
                .request_response(iox2.Slice[ctypes.c_uint8], iox2.Slice[ctypes.c_uint8])
                .max_clients(CONTROL_CLIENTS)
                .max_servers(CONTROL_SERVERS)
                .max_active_requests_per_client(CONTROL_IN_FLIGHT)
                .max_response_buffer_size(CONTROL_IN_FLIGHT)
                .max_nodes(qos.max_nodes)
                .open()
            )
            return rr.client_builder().initial_max_slice_len(4096).create()
        except (iox2.RequestResponseOpenError, iox2.ClientCreateError) as e:
            # No scorer has made the service yet, or every client slot is taken: wait for one.
            if time.monotonic() >= deadline:
                if isinstance(e, iox2.RequestResponseOpenError) and e.args != ("DoesNotExist",):
                    raise
                return None
            time.sleep(0.02)


def _ask(service: str, request: bytes, timeout: float, qos: Qos | None) -> bytes | None:
    """The scorer's reply to `request`, or None when none answered within `timeout` seconds. A
    request that reached no scorer is sent again; one that reached a scorer is not (as the Rust
    client: a reload happens once)."""
    if len(request) > MAX_CONTROL_REQUEST:
        raise ValueError(f"a control request of {len(request)} bytes: a scorer answers at most {MAX_CONTROL_REQUEST}")
    if not timeout >= 0:
        raise ValueError(f"timeout must be a number of seconds >= 0, got {timeout!r}")
    deadline = time.monotonic() + timeout
    client = _control_client(service, Qos() if qos is None else qos, deadline)
    if client is None:
        return None
    while time.monotonic() < deadline:
        loan = client.loan_slice_uninit(len(request))
        ctypes.memmove(loan.payload_ptr, request, len(request))
        pending = loan.assume_init().send()
        heard = pending.number_of_server_connections > 0
        try:
            while time.monotonic() < deadline:
                reply = pending.receive()
                if reply is not None:
                    # A slice of u8: its len() (bytes, iceoryx2 issue #1533) is its length.
                    data = ctypes.string_at(reply.payload_ptr, reply.payload().len())
                    reply.delete()
                    return data
                if not heard or not pending.is_connected:
                    break  # no scorer got it, or it went away: send again, to whichever comes
                time.sleep(0.001)
        finally:
            pending.delete()
        time.sleep(0.02)
    return None


def status(service: str = "gmmdet", timeout: float = 1.0, qos: Qos | None = None) -> dict[str, Any] | None:
    """The scorer's status reply (docs/schema.md, "The control service"), as `gmmdet status
    --json` prints it; None when no scorer answered within `timeout` seconds. It makes an
    iceoryx2 client for the question (milliseconds): not for every frame."""
    reply = _ask(service, b'{"op":"status"}', timeout, qos)
    if reply is None:
        return None
    try:
        answer = json.loads(reply)
    except ValueError as e:
        raise RuntimeError(f"the scorer of {service} replied with something not JSON ({e}): {reply[:200]!r}") from None
    if not isinstance(answer, dict):
        raise RuntimeError(f"the scorer of {service} replied with {answer!r}, not a status")
    return answer


def served_model(service: str = "gmmdet", timeout: float = 1.0, qos: Qos | None = None) -> ServedModel | None:
    """What the scorer of `service` serves (D, head, classes, threshold, model id), so a
    publisher learns its `logit_dim` and `head` without the model file; None when no scorer
    answered within `timeout` seconds. A scorer too old to say raises RuntimeError."""
    s = status(service, timeout, qos)
    if s is None:
        return None
    m = s.get("model")
    if not isinstance(m, dict):
        raise RuntimeError(f"the scorer of {service} (version {s.get('version')}) does not say what it serves")
    return ServedModel(
        logit_dim=int(m["logit_dim"]),
        head=Head.parse(int(m["head"])),
        num_classes=int(m["num_classes"]),
        threshold=None if m["threshold"] is None else float(m["threshold"]),
        model_id=int(s["model_id"], 16),
    )

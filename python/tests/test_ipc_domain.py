"""gmmdet's private iceoryx2 domain (crates/gmmdet-ipc/src/domain.rs; gmmdet.ipc follows the same rules):

- its node counter (`...global_mgmt` in /dev/shm) is made by gmmdet, 0600 from birth: iceoryx2
  makes it 0666 and a chmod afterwards leaves a window in which another user opens it writable;
  one found damaged is refused, naming it;
- when another user holds `/tmp/gmmdet-<uid>` (/tmp is sticky: its victim cannot remove it), the
  user's processes meet in a fallback named in `$HOME/.cache/gmmdet/tmp-domain`, chosen under a
  lock, and stay there once it is recorded (even when the squatter leaves);
- when another user made the node counter after ours vanished (RemoveIPC, a cleared /dev/shm),
  the user's domain moves to a new token, with a warning;
- the pointer and the token file are read only when they are regular files (a FIFO there hung
  every process).

The tests with a second user run as root (useradd, runuser) and skip elsewhere, as
tests/service/ipc_security.rs does; each domain is made in a process of its own (a domain is resolved
once per process), with its own XDG_RUNTIME_DIR when it need not be /tmp's.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib.metadata
import json
import os
import pwd
import re
import shutil
import stat
import struct
import subprocess
import sys
import sysconfig
import tempfile
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

import gmmdet.ipc as ipc

from support import REPO, unique_service

ROOT = os.geteuid() == 0
needs_root = pytest.mark.skipif(not ROOT, reason="needs root: creates users with useradd and acts as them with runuser")


def node_counter_mark() -> int:
    """The u64 iceoryx2 marks an initialised shared memory with: its package version."""
    major, minor, patch = (int(p) for p in importlib.metadata.version("iceoryx2").split(".")[:3])
    return (major << 32) | (minor << 16) | patch


class User:
    """A user made for a test, removed with what it left in /tmp and /dev/shm (`remove`)."""

    def __init__(self, tag: str, home: bool = False) -> None:
        self.name = f"gmmdet-py{os.getpid()}{tag}"
        subprocess.run(["useradd", "-m" if home else "-M", "-N", "-s", "/bin/sh", self.name], check=True)
        entry = pwd.getpwnam(self.name)
        self.uid, self.home = entry.pw_uid, entry.pw_dir if home else None

    def env(self, **extra: str) -> list[str]:
        base = {"PATH": "/usr/bin:/bin"} | ({"HOME": self.home} if self.home else {})
        return ["env", "-i", *(f"{k}={v}" for k, v in (base | extra).items())]

    def argv(self, argv: list[str], **env: str) -> list[str]:
        """`argv` as this user, in a clean environment (PATH, HOME if it has one, and `env`)."""
        return ["runuser", "-u", self.name, "--", *self.env(**env), *argv]

    def run(self, argv: list[str], **env: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(self.argv(argv, **env), capture_output=True, text=True, timeout=120)

    def remove(self) -> None:
        # Whatever it still runs (a test that failed midway), or userdel would refuse.
        subprocess.run(["pkill", "-KILL", "-u", self.name], capture_output=True)
        subprocess.run(["userdel", *(["-r"] if self.home else []), self.name], capture_output=True)
        for path in [f"/tmp/gmmdet-{self.uid}", *Path("/tmp").glob(f"gmmdet-{self.uid}-*")]:
            remove_tree(str(path))
        remove_shm(lambda name, st: st.st_uid == self.uid)


def stop(p: subprocess.Popen) -> None:
    """Ends `p` and what it started (runuser's child), by pid, if the test left them running."""
    if p.poll() is not None:
        return
    with contextlib.suppress(OSError):
        children = Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split()
        for pid in children:
            os.kill(int(pid), 9)
    p.kill()
    p.wait()


def remove_tree(path: str) -> None:
    """`path` gone, whatever it is (a symlink itself, not what it points at)."""
    with contextlib.suppress(FileNotFoundError):
        if os.path.islink(path) or not os.path.isdir(path):
            os.unlink(path)
        else:
            shutil.rmtree(path)


def remove_shm(which) -> None:
    for name in os.listdir("/dev/shm"):
        path = os.path.join("/dev/shm", name)
        with contextlib.suppress(FileNotFoundError):
            if which(name, os.lstat(path)):
                os.unlink(path)


@contextlib.contextmanager
def domains_removed() -> Iterator[list[str]]:
    """Collects prefixes; at the end, their files in /dev/shm are removed."""
    prefixes: list[str] = []
    try:
        yield prefixes
    finally:
        remove_shm(lambda name, st: any(name.startswith(p) for p in prefixes))


def python_as(user: User) -> tuple[list[str], dict[str, str]]:
    """A Python with gmmdet that `user` can run, and its environment: this interpreter, or else
    (a venv whose interpreter lies under /root, which other users cannot enter) the system's of
    the same version with this venv's packages and the repository's gmmdet on PYTHONPATH."""
    v = sys.version_info
    path = f"{REPO / 'python'}:{sysconfig.get_paths()['purelib']}"
    for argv, env in [([sys.executable], {}), ([f"/usr/bin/python{v.major}.{v.minor}"], {"PYTHONPATH": path})]:
        if user.run([*argv, "-c", "import gmmdet.ipc"], **env).returncode == 0:
            return argv, env
    pytest.fail(
        f"no Python with gmmdet that {user.name} can run: {sys.executable} nor /usr/bin/python{v.major}.{v.minor}"
    )


# --- the node counter ----------------------------------------------------------------------

MAKE_DOMAIN = textwrap.dedent(
    """
    import json, os, sys, warnings
    import gmmdet.ipc as ipc

    out = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            sub = ipc.VerdictSubscriber(sys.argv[1])
        except Exception as e:
            out["error"] = [type(e).__name__, str(e)]
    cfg, prefix = ipc._config()
    counter = ipc._node_counter_path(prefix)
    out.update(prefix=prefix, counter=counter, warnings=[str(w.message) for w in caught])
    out["counters"] = sorted(n for n in os.listdir("/dev/shm") if n.startswith(prefix) and n.endswith(".global_mgmt"))
    if os.path.exists(counter):
        out["mode"] = os.stat(counter).st_mode & 0o777
    print(json.dumps(out))
    """
)


@pytest.fixture
def runtime_dir() -> Iterator[Callable[[], Path]]:
    """Makes new private directories for XDG_RUNTIME_DIR, removed at the end. Short paths
    under /tmp: iceoryx2's event sockets live below, and a socket's path is at most 108 bytes
    (pytest's tmp_path is too long for them)."""
    made: list[str] = []

    def new() -> Path:
        made.append(tempfile.mkdtemp(prefix="gx-", dir="/tmp"))
        return Path(made[-1])

    yield new
    for d in made:
        shutil.rmtree(d, ignore_errors=True)


def make_domain(runtime_dir: Path, prefixes: list[str]) -> dict:
    """A VerdictSubscriber made in a process of its own with XDG_RUNTIME_DIR=`runtime_dir`
    (a new domain when that directory is new): what it says of its domain."""
    env = {k: v for k, v in os.environ.items() if k != "GMMDET_IPC_DOMAIN"} | {"XDG_RUNTIME_DIR": str(runtime_dir)}
    argv = [sys.executable, "-c", MAKE_DOMAIN, unique_service("domain")]
    out = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    said = json.loads(out.stdout)
    prefixes.append(said["prefix"])
    return said


# Another user's best try at the race: at every change in /dev/shm (a file made, its mode
# changed, one moved in) it opens every node counter there for writing, the one named first.
WATCHER = r"""
#include <dirent.h>
#include <fcntl.h>
#include <poll.h>
#include <stdio.h>
#include <string.h>
#include <sys/inotify.h>
#include <unistd.h>

static int is_counter(const char *name) {
    size_t n = strlen(name), s = strlen(".global_mgmt");
    return n > s && strcmp(name + n - s, ".global_mgmt") == 0;
}

static void try_open(const char *name) {
    char path[512];
    snprintf(path, sizeof path, "/dev/shm/%s", name);
    int fd = open(path, O_RDWR | O_NOFOLLOW | O_CLOEXEC);
    if (fd >= 0) {
        printf("OPENED %s\n", name);
        close(fd);
    }
}

int main(void) {
    int in = inotify_init1(IN_CLOEXEC);
    if (in < 0 || inotify_add_watch(in, "/dev/shm", IN_CREATE | IN_ATTRIB | IN_MOVED_TO) < 0) {
        perror("inotify");
        return 1;
    }
    printf("ready\n");
    fflush(stdout);
    static char buf[1 << 16] __attribute__((aligned(8)));
    struct pollfd fds[2] = {{.fd = in, .events = POLLIN}, {.fd = 0, .events = POLLIN}};
    for (;;) {
        if (poll(fds, 2, -1) < 0) continue;
        if (fds[0].revents & POLLIN) {
            ssize_t n = read(in, buf, sizeof buf);
            for (char *at = buf; n > 0 && at < buf + n;) {
                struct inotify_event *ev = (struct inotify_event *)at;
                if (ev->len && is_counter(ev->name)) {
                    try_open(ev->name);
                    printf("SAW %s\n", ev->name);
                }
                at += sizeof *ev + ev->len;
            }
            DIR *d = opendir("/dev/shm");
            for (struct dirent *e; d && (e = readdir(d));)
                if (is_counter(e->d_name)) try_open(e->d_name);
            if (d) closedir(d);
            fflush(stdout);
        }
        if (fds[1].revents) break; /* stdin closed: the test is done */
    }
    return 0;
}
"""


def watch_new_domains(
    tmp_path: Path, runtime_dir: Callable[[], Path], count: int
) -> tuple[list[dict], set[str], set[str]]:
    """`count` new domains made while another user runs WATCHER: what each process said of its
    domain, and the node counters the watcher saw change and those it opened for writing."""
    other = User("w")
    bindir = tempfile.mkdtemp(prefix="gmmdet-watch-")  # /tmp: a place the other user can reach
    watcher = None
    with domains_removed() as prefixes:
        try:
            os.chmod(bindir, 0o755)
            (tmp_path / "watcher.c").write_text(WATCHER)
            exe = os.path.join(bindir, "watcher")
            subprocess.run(["gcc", "-O2", "-o", exe, str(tmp_path / "watcher.c")], check=True)
            os.chmod(exe, 0o755)
            watcher = subprocess.Popen(other.argv([exe]), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert watcher.stdout.readline() == "ready\n"
            made = [make_domain(runtime_dir(), prefixes) for _ in range(count)]
            said, _ = watcher.communicate(timeout=60)  # closes its stdin: it stops
            assert watcher.returncode == 0, said
        finally:
            if watcher is not None:
                stop(watcher)
            other.remove()
            shutil.rmtree(bindir, ignore_errors=True)
    seen = {line.split(" ", 1)[1] for line in said.splitlines() if line.startswith("SAW ")}
    opened = {line.split(" ", 1)[1] for line in said.splitlines() if line.startswith("OPENED ")}
    return made, seen, opened


def of(domain: dict, names: set[str]) -> set[str]:
    return {n for n in names if n.startswith(domain["prefix"])}


@needs_root
def test_another_user_never_opens_a_new_domains_node_counter_for_writing(tmp_path, runtime_dir):
    made, seen, opened = watch_new_domains(tmp_path, runtime_dir, 20)
    for domain in made:
        name = os.path.basename(domain["counter"])
        assert "error" not in domain, domain
        # iceoryx2 uses the counter gmmdet made (no other), 0600, and nothing had to be repaired.
        assert domain["counters"] == [name] and domain["mode"] == 0o600 and domain["warnings"] == [], domain
        assert of(domain, seen) == {name}, f"the watcher did not see {name} made: {sorted(seen)}"
        assert of(domain, opened) == set(), f"another user opened {name} for writing"


@needs_root
def test_a_damaged_node_counter_is_refused_naming_it_and_its_remedy_works(runtime_dir):
    mark = node_counter_mark()
    run = runtime_dir()
    with domains_removed() as prefixes:
        first = make_domain(run, prefixes)
        counter = first["counter"]
        assert "error" not in first, first
        assert first["counters"] == [os.path.basename(counter)] and first["mode"] == 0o600, first
        data = Path(counter).read_bytes()
        assert len(data) == 16 and struct.unpack("<QI", data[:12]) == (mark, 1)  # one node so far
        junk = os.urandom(16)
        while struct.unpack("<Q", junk[:8])[0] == mark:
            junk = os.urandom(16)
        with open(counter, "r+b") as f:
            f.write(junk)
        second = make_domain(run, prefixes)
        kind, message = second["error"]
        assert kind == "DomainError", second
        found = struct.unpack("<Q", junk[:8])[0]
        assert message == (
            f"{counter}: iceoryx2's node counter is damaged (version mark {found:#x}, expected {mark:#x}); "
            "stop every gmmdet process of this user, remove the file, and start again"
        )
        os.unlink(counter)  # the remedy the message gives
        third = make_domain(run, prefixes)
        assert "error" not in third and third["prefix"] == first["prefix"], third


def taken(counter: str, uid: int) -> str:
    """The warning of a process whose domain moves to a new token: `counter` is `uid`'s."""
    return (
        f"{counter}: owned by uid {uid}, another user, who made it after this user's was removed; this user's "
        "gmmdet domain moves to a new token"
    )


@needs_root
def test_a_node_counter_another_user_owns_gives_way_to_a_new_token(runtime_dir):
    run = runtime_dir()
    token_file = run / "gmmdet" / "domain"
    with domains_removed() as prefixes:
        first = make_domain(run, prefixes)
        assert "error" not in first, first
        old = token_file.read_text()
        os.chown(first["counter"], 54321, -1)
        second = make_domain(run, prefixes)
        assert "error" not in second, second
        new = token_file.read_text()
        assert new != old and second["prefix"] == f"iox2_{new}_" != first["prefix"]
        assert second["warnings"] == [taken(first["counter"], 54321)]
        assert second["counters"] == [os.path.basename(second["counter"])] and second["mode"] == 0o600
        third = make_domain(run, prefixes)  # the new token stays, and nothing more is said
        assert third["prefix"] == second["prefix"] and third["warnings"] == [], third


@needs_root
def test_a_node_counter_another_user_made_after_ours_vanished_moves_the_domain(runtime_dir):
    # Ours is removed (logind's RemoveIPC at logout, a cleared /dev/shm) while the token file
    # lives on; another user, who saw its name in /dev/shm, makes a file of that name. The user
    # cannot remove it (/dev/shm is sticky): new processes move to a new token, and meet there.
    run = runtime_dir()
    token_file = run / "gmmdet" / "domain"
    attacker = User("t")
    with domains_removed() as prefixes:
        try:
            first = make_domain(run, prefixes)
            assert "error" not in first, first
            counter, old = first["counter"], token_file.read_text()
            os.unlink(counter)
            made = attacker.run(["sh", "-c", 'head -c 16 /dev/urandom > "$0"', counter])
            assert made.returncode == 0, made.stderr
            assert (os.lstat(counter).st_uid, os.lstat(counter).st_size) == (attacker.uid, 16)
            service = unique_service("rotate")
            env = {k: v for k, v in os.environ.items() if k != "GMMDET_IPC_DOMAIN"} | {"XDG_RUNTIME_DIR": str(run)}
            procs = [
                subprocess.Popen(
                    [sys.executable, "-c", program, service], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE
                )
                for program in (SUBSCRIBE, PUBLISH)
            ]
            try:
                (sub_out, sub_err), (pub_out, pub_err) = (p.communicate(timeout=90) for p in procs)
            finally:
                for p in procs:
                    stop(p)
            assert procs[0].returncode == 0, sub_err.decode()
            assert procs[1].returncode == 0, pub_err.decode()
            got, sent = json.loads(sub_out), json.loads(pub_out)
            prefixes.append(got["prefix"])
            new = token_file.read_text()
            assert new != old and got["prefix"] == sent["prefix"] == f"iox2_{new}_", (got, sent, new)
            assert got["root"] == sent["root"] == f"{run}/gmmdet/iceoryx2/"  # the same base, a new token
            assert got["received"][0] == 7 and 0 <= got["received"][1] < 5, got  # a frame went across
            # Told once, by whichever of the two gave the token up (the other found the new one).
            told = taken(counter, attacker.uid)
            assert got["warnings"].count(told) + pub_err.decode().count(f"RuntimeWarning: {told}") == 1, (
                got["warnings"],
                pub_err.decode(),
            )
            assert os.lstat(counter).st_uid == attacker.uid  # theirs, left as it was
        finally:
            attacker.remove()


def test_token_rotation_gives_up_after_three_tries(tmp_path, monkeypatch):
    # Were every new token's counter another user's too, the loop ends, naming the token file.
    token_file = str(tmp_path / "domain")
    token = ipc._domain_token(token_file)
    monkeypatch.setattr(ipc, "_foreign_counter", lambda t: (f"/dev/shm/iox2_{t}_x", 54321))
    with pytest.warns(RuntimeWarning) as caught, pytest.raises(ipc.DomainError) as e:
        ipc._token_not_taken(str(tmp_path), token_file, token)
    assert str(e.value) == f"{token_file}: every new token's node counter is another user's"
    assert len(caught) == 3 and Path(token_file).read_text() != token
    assert sorted(os.listdir(tmp_path)) == ["domain", "domain.lock"]  # no temporary left behind


def test_a_fifo_for_a_token_file_is_refused_at_once(runtime_dir):
    # It hung every process of the user (an open for reading waits for a writer).
    run = runtime_dir()
    base = run / "gmmdet"
    base.mkdir(mode=0o700)
    os.mkfifo(base / "domain", 0o600)
    env = {k: v for k, v in os.environ.items() if k != "GMMDET_IPC_DOMAIN"} | {"XDG_RUNTIME_DIR": str(run)}
    out = subprocess.run([sys.executable, "-c", RESOLVE], env=env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    said = json.loads(out.stdout)
    assert said["error"] == ["DomainError", f"{base}/domain: a FIFO, not a regular file; remove it"], said
    assert said["secs"] < 5, said


def test_an_open_node_counter_of_ours_is_closed_with_a_warning(runtime_dir):
    # Made by a program other than gmmdet (iceoryx2's own, 0666): gmmdet closes it and says so.
    run = runtime_dir()
    with domains_removed() as prefixes:
        first = make_domain(run, prefixes)
        assert "error" not in first, first
        os.chmod(first["counter"], 0o666)
        second = make_domain(run, prefixes)
        assert "error" not in second and second["mode"] == 0o600
        assert second["warnings"] == [
            f"{first['counter']}: was mode 666, open to other users (made by a program other than gmmdet); now 0600"
        ]


# --- /tmp/gmmdet-<uid> taken by another user ---------------------------------------------


@dataclass
class Squat:
    victim: User
    attacker: User
    python: tuple[list[str], dict[str, str]]

    @property
    def tmp(self) -> str:
        return f"/tmp/gmmdet-{self.victim.uid}"

    @property
    def pointer(self) -> str:
        return f"{self.victim.home}/.cache/gmmdet/tmp-domain"

    def why(self) -> str:
        return f"owned by uid {self.attacker.uid}, not {self.victim.uid}"

    def told(self, base: str) -> list[str]:
        """What a victim process may be told of `base`: the fallback it made (or found made, under
        the lock), or the one recorded earlier."""
        return [
            f"{self.tmp}: {why}: this user's gmmdet domain is {base} instead (recorded in {self.pointer}); set "
            "XDG_RUNTIME_DIR to a private directory to avoid /tmp"
            for why in (f"not usable: {self.why()}", "a fallback recorded earlier")
        ]

    def resolve_together(self, n: int, how: str = "together") -> list[dict]:
        """What `n` new victim processes, started at once, resolve their domain to (`how`:
        "jitter" delays each one's file replacements a little, at random)."""
        procs = [
            subprocess.Popen(self.python_argv(RESOLVE, how), stdin=subprocess.PIPE, stdout=subprocess.PIPE)
            for _ in range(n)
        ]
        try:
            for p in procs:  # each waits, imported, for its go
                p.stdin.write(b"go\n")
            for p in procs:
                p.stdin.flush()
            return [json.loads(p.communicate(timeout=60)[0]) for p in procs]
        finally:
            for p in procs:
                stop(p)

    def python_argv(self, program: str, *args: str, **env: str) -> list[str]:
        argv, penv = self.python
        return self.victim.argv([*argv, "-c", program, *args], **(penv | env))

    def resolve(self, **env: str) -> dict:
        """What a new victim process resolves its domain to (RESOLVE's report)."""
        out = subprocess.run(self.python_argv(RESOLVE, **env), capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    def fallbacks(self) -> set[str]:
        return {str(p) for p in Path("/tmp").glob(f"gmmdet-{self.victim.uid}-*")}


RESOLVE = textwrap.dedent(
    """
    import json, sys, time, warnings
    import gmmdet.ipc as ipc

    if len(sys.argv) > 1:  # started with others: resolve when the test says go
        sys.stdin.readline()
    if sys.argv[1:] == ["jitter"]:  # a busy machine: a file replaced late, and read back later still
        import os, random, time

        def replace(src, dst, replace=os.replace):
            time.sleep(random.uniform(0, 0.05))
            replace(src, dst)
            time.sleep(0.01)

        os.replace = replace
    out = {}
    start = time.monotonic()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            cfg, prefix = ipc._config()
            out.update(root=cfg.global_cfg.root_path.to_string(), prefix=prefix)
        except Exception as e:
            out["error"] = [type(e).__name__, str(e)]
    out["secs"] = time.monotonic() - start
    out["warnings"] = [f"{w.category.__name__}: {w.message}" for w in caught]
    print(json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def squat() -> Iterator[Squat]:
    """A victim (with a home) whose /tmp/gmmdet-<uid> an attacker made first, mode 777."""
    if not ROOT:
        pytest.skip("needs root: creates users with useradd and acts as them with runuser")
    with contextlib.ExitStack() as stack:
        victim = User("v", home=True)
        stack.callback(victim.remove)
        attacker = User("a")
        stack.callback(attacker.remove)
        made = attacker.run(["mkdir", "-m", "777", f"/tmp/gmmdet-{victim.uid}"])
        assert made.returncode == 0, made.stderr
        yield Squat(victim, attacker, python_as(victim))


def base_of(domain: dict) -> str:
    assert domain["root"].endswith("/iceoryx2/"), domain
    return domain["root"][: -len("/iceoryx2/")]


def assert_private(path: str, uid: int, mode: int = 0o700) -> None:
    st = os.lstat(path)
    assert (st.st_uid, stat.S_IMODE(st.st_mode)) == (uid, mode), f"{path}: uid {st.st_uid}, mode {st.st_mode:o}"


PUBLISH = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np
    import gmmdet.ipc as ipc

    det = ipc.DetectorPublisher(sys.argv[1], detector_id=7, logit_dim=4)  # its warning: on stderr
    cfg, prefix = ipc._config()
    end = time.monotonic() + 30
    while det.scorers() == 0 and time.monotonic() < end:  # the other process's subscriber
        time.sleep(0.01)
    for frame in range(5):
        det.publish(frame, np.zeros((1, 4)), [0.5], [0], np.zeros((1, 4), np.float32))
        time.sleep(0.05)
    print(json.dumps({"root": cfg.global_cfg.root_path.to_string(), "prefix": prefix}))
    """
)

SUBSCRIBE = textwrap.dedent(
    """
    import json, sys, time, warnings
    import gmmdet.ipc as ipc
    from gmmdet import schema

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        node = ipc._node()
    ps, _ = ipc._services(node, sys.argv[1], "logits", ipc.Qos())
    sub = ps.subscriber_builder().create()
    cfg, prefix = ipc._config()
    out = {"root": cfg.global_cfg.root_path.to_string(), "prefix": prefix, "warnings": [str(w.message) for w in caught]}
    end = time.monotonic() + 30
    while time.monotonic() < end:
        sample = sub.receive()
        if sample is not None:
            h = schema.LogitBatchHeader.from_buffer_copy(sample.user_header().contents)
            out["received"] = [h.detector_id, h.frame_id]
            break
        time.sleep(0.005)
    print(json.dumps(out))
    """
)


def test_a_squatted_tmp_base_falls_back_to_one_domain_both_processes_share(squat):
    service = unique_service("squat")
    sub = subprocess.Popen(squat.python_argv(SUBSCRIBE, service), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    pub = subprocess.Popen(squat.python_argv(PUBLISH, service), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        (sub_out, sub_err), (pub_out, pub_err) = sub.communicate(timeout=90), pub.communicate(timeout=90)
    finally:
        stop(sub)
        stop(pub)
    assert sub.returncode == 0, sub_err.decode()
    assert pub.returncode == 0, pub_err.decode()
    got, sent = json.loads(sub_out), json.loads(pub_out)
    # One domain for both, in a fallback of the victim's with a name no one could know before.
    assert (got["root"], got["prefix"]) == (sent["root"], sent["prefix"])
    base = base_of(got)
    assert re.fullmatch(rf"/tmp/gmmdet-{squat.victim.uid}-[0-9a-f]{{16}}", base), base
    assert_private(base, squat.victim.uid)
    assert got["received"][0] == 7 and 0 <= got["received"][1] < 5, got  # a frame went across
    # The user is told, by each process (the publisher's warning as Python prints it).
    assert len(got["warnings"]) == 1 and got["warnings"][0] in squat.told(base), got["warnings"]
    assert any(f"RuntimeWarning: {told}" in pub_err.decode() for told in squat.told(base)), pub_err.decode()
    # The pointer is the victim's alone, the squatted directory as the attacker left it.
    assert Path(squat.pointer).read_text() == base + "\n"
    assert_private(squat.pointer, squat.victim.uid, 0o600)
    assert_private(os.path.dirname(squat.pointer), squat.victim.uid)
    assert_private(squat.tmp, squat.attacker.uid, 0o777)
    assert os.listdir(squat.tmp) == []


def test_the_fallback_is_kept_remade_or_replaced(squat):
    first = squat.resolve()
    base = base_of(first)
    assert squat.resolve()["root"] == first["root"]  # the pointer is followed
    shutil.rmtree(base)  # a /tmp cleaner took it: made again, under the same name
    again = squat.resolve()
    assert again["root"] == first["root"] and again["prefix"] != first["prefix"]  # the old token went too
    assert_private(base, squat.victim.uid)
    # The attacker takes that name meanwhile: a new one, and the pointer follows it.
    shutil.rmtree(base)
    assert squat.attacker.run(["mkdir", "-m", "777", base]).returncode == 0
    moved = base_of(squat.resolve())
    assert moved != base and Path(squat.pointer).read_text() == moved + "\n"
    assert_private(moved, squat.victim.uid)
    assert_private(base, squat.attacker.uid, 0o777)
    # A pointer that names anything but a fallback of this user's is replaced.
    for bad in ["/etc\n", f"/tmp/gmmdet-{squat.attacker.uid}-0123456789abcdef\n", "junk"]:
        Path(squat.pointer).write_text(bad)
        replaced = base_of(squat.resolve())
        assert replaced not in (moved, bad.strip()) and Path(squat.pointer).read_text() == replaced + "\n"
        assert_private(replaced, squat.victim.uid)
        moved = replaced


def test_processes_starting_together_meet_in_one_fallback(squat):
    with contextlib.suppress(FileNotFoundError):
        os.unlink(squat.pointer)
    before = squat.fallbacks()
    said = squat.resolve_together(6)
    roots = {d.get("root") for d in said}
    assert len(roots) == 1 and None not in roots, said
    base = base_of(said[0])
    assert Path(squat.pointer).read_text() == base + "\n"
    assert squat.fallbacks() - before == {base}, "the processes that lost the race left their fallbacks"


def test_a_recorded_fallback_is_kept_when_the_squatter_leaves(squat):
    # Once the user's processes moved to the fallback, every new one follows, even when
    # /tmp/gmmdet-<uid> is free again: one made there would split the user's processes across two
    # domains (two scorers could both go live).
    first = squat.resolve()
    assert "error" not in first, first
    assert squat.attacker.run(["rmdir", squat.tmp]).returncode == 0
    try:
        later = squat.resolve()
        assert (later["root"], later["prefix"]) == (first["root"], first["prefix"]), (first, later)
        assert later["warnings"] == [f"RuntimeWarning: {squat.told(base_of(later))[1]}"], later
        assert not os.path.lexists(squat.tmp), "a victim process made /tmp/gmmdet-<uid> again"
    finally:
        remove_tree(squat.tmp)
        assert squat.attacker.run(["mkdir", "-m", "777", squat.tmp]).returncode == 0


def test_processes_replacing_a_squatted_fallback_together_meet_in_one_new_one(squat):
    # The recorded fallback was removed (a /tmp cleaner) and the attacker took its name: ten
    # processes find it unusable at once; the lock beside the pointer makes them agree. On an
    # idle machine the race is a few microseconds wide: each process replaces the pointer a
    # little late, at random, as on a busy one (without the lock, they split into several).
    old = base_of(squat.resolve())
    shutil.rmtree(old)
    assert squat.attacker.run(["mkdir", "-m", "777", old]).returncode == 0
    before = squat.fallbacks()
    said = squat.resolve_together(10, "jitter")
    roots = {d.get("root") for d in said}
    assert len(roots) == 1 and None not in roots, said
    base = base_of(said[0])
    assert base != old and Path(squat.pointer).read_text() == base + "\n"
    assert squat.fallbacks() - before == {base}, "processes left fallbacks of their own"
    assert_private(base, squat.victim.uid)
    assert_private(old, squat.attacker.uid, 0o777)
    assert all(len(d["warnings"]) == 1 for d in said), said


def test_a_fifo_for_a_pointer_fails_fast_naming_it(squat):
    # An open for reading waits for a writer: it hung every process of the user for ever.
    with contextlib.suppress(FileNotFoundError):
        os.unlink(squat.pointer)
    os.mkfifo(squat.pointer, 0o600)
    os.chown(squat.pointer, squat.victim.uid, -1)
    p = subprocess.Popen(squat.python_argv(RESOLVE), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        out, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"a victim process hung on the FIFO at {squat.pointer}")
    finally:
        stop(p)
        os.unlink(squat.pointer)
    assert p.returncode == 0, err.decode()
    said = json.loads(out)
    assert said["error"] == ["DomainError", f"{squat.pointer}: a FIFO, not a regular file; remove it"], said
    assert said["secs"] < 5, said


def test_the_fallback_is_chosen_under_a_lock_and_written_whole(tmp_path):
    # The fallback's steps on real files, in one process and without users: a directory of the
    # test's stands in for /tmp.
    tmp = str(tmp_path / "gmmdet-1000")
    pointer = str(tmp_path / "home" / ipc.FALLBACK_POINTER)
    cache = os.path.dirname(pointer)
    first = ipc._fallback_base(tmp, pointer)
    assert Path(pointer).read_text() == first + "\n" and re.fullmatch(re.escape(tmp) + "-[0-9a-f]{16}", first)
    assert stat.S_IMODE(os.stat(pointer).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(pointer + ".lock").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(cache).st_mode) == 0o700
    assert stat.S_IMODE(os.stat(first).st_mode) == 0o700
    assert ipc._fallback_base(tmp, pointer) == first  # one recorded (and usable) is kept
    assert sorted(os.listdir(cache)) == ["tmp-domain", "tmp-domain.lock"]  # no temporary left behind
    # A bad pointer is replaced, as is one naming a directory others could enter.
    Path(pointer).write_text("junk")
    second = ipc._fallback_base(tmp, pointer)
    assert second != first and Path(pointer).read_text() == second + "\n"
    os.chmod(second, 0o755)
    third = ipc._fallback_base(tmp, pointer)
    assert third not in (first, second) and Path(pointer).read_text() == third + "\n"
    # While another process holds the lock, a process waits, then takes what that one recorded.
    Path(pointer).write_text("junk")
    fd = os.open(pointer + ".lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        got: list[str] = []
        waiter = threading.Thread(target=lambda: got.append(ipc._fallback_base(tmp, pointer)))
        waiter.start()
        time.sleep(0.3)
        assert waiter.is_alive() and not got, "the pointer was chosen without the lock"
        Path(pointer).write_text(first + "\n")  # what the lock holder recorded
    finally:
        os.close(fd)
    waiter.join(10)
    assert got == [first]
    assert {str(p) for p in tmp_path.glob("gmmdet-1000-*")} == {first, second, third}


def test_without_home_the_error_names_the_squatted_directory_and_the_way_out(squat):
    argv, penv = squat.python
    unset = [f"{k}={v}" for k, v in ({"PATH": "/usr/bin:/bin"} | penv).items()]
    program = [*argv, "-c", RESOLVE]
    for how in (
        ["runuser", "-u", squat.victim.name, "--", "env", "-i", *unset, *program],
        squat.python_argv(RESOLVE, HOME=""),
    ):
        out = subprocess.run(how, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        kind, message = json.loads(out.stdout)["error"]
        assert kind == "DomainError"
        assert message == (
            f"{squat.tmp}: {squat.why()}, and no fallback: HOME is not set; set XDG_RUNTIME_DIR to a private "
            "directory of this user's"
        )


def test_xdg_runtime_dir_comes_first_and_is_not_told(squat):
    run = f"{squat.victim.home}/run"
    assert squat.victim.run(["mkdir", "-m", "700", "-p", run]).returncode == 0
    said = squat.resolve(XDG_RUNTIME_DIR=run)
    assert said["root"] == f"{run}/gmmdet/iceoryx2/" and said["warnings"] == [], said


@needs_root
def test_a_home_the_user_cannot_reach_has_no_pointer():
    # The pointer is read first, but a HOME with none to read (HOME=/dev/null, as services have;
    # root's, kept by su) is no error: /tmp/gmmdet-<uid> as before, nothing told.
    user = User("n")
    try:
        argv, penv = python_as(user)
        for home in ("/dev/null", "/root"):
            out = user.run([*argv, "-c", RESOLVE], **penv, HOME=home)
            assert out.returncode == 0, out.stderr
            said = json.loads(out.stdout)
            assert said.get("root") == f"/tmp/gmmdet-{user.uid}/iceoryx2/" and said["warnings"] == [], (home, said)
    finally:
        user.remove()


WAIT_FOR_SCORER = textwrap.dedent(
    """
    import json, sys, time, warnings
    import gmmdet.ipc as ipc

    warnings.simplefilter("ignore")
    det = ipc.DetectorPublisher(sys.argv[1], detector_id=1, logit_dim=7)
    end = time.monotonic() + 20
    while det.scorers() == 0 and time.monotonic() < end:
        time.sleep(0.02)
    cfg, prefix = ipc._config()
    print(json.dumps({"scorers": det.scorers(), "prefix": prefix}))
    """
)


def test_a_rust_scorer_and_a_python_detector_meet_in_the_same_fallback(squat, gmmdet_bin_path, sklearn_model):
    # The Rust scorer makes the fallback (its rules, crates/gmmdet-ipc/src/domain.rs); the Python detector of
    # the same user finds it, and the scorer subscribed there.
    shared = Path(tempfile.mkdtemp(prefix="gx-model-"))  # the victim may read it
    os.chmod(shared, 0o755)
    model = shared / "m.safetensors"
    model.write_bytes(sklearn_model.read_bytes())
    os.chmod(model, 0o644)
    service = unique_service("squat-rust")
    serve = subprocess.Popen(
        squat.victim.argv([gmmdet_bin_path, "serve", "--model", str(model), "--service", service]),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ready = serve.stdout.readline()
        assert ready.startswith("ready:"), serve.stderr.read()
        out = subprocess.run(squat.python_argv(WAIT_FOR_SCORER, service), capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        found = json.loads(out.stdout)
        assert found["scorers"] == 1, found
        base = Path(squat.pointer).read_text().strip()
        assert re.fullmatch(rf"/tmp/gmmdet-{squat.victim.uid}-[0-9a-f]{{16}}", base), base
        token = Path(base, "domain").read_text().strip()
        assert found["prefix"] == f"iox2_{token}_", (found, token)
    finally:
        stop(serve)
        remove_tree(str(shared))

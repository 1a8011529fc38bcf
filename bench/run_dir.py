"""Where the Python benches write: the same dated run directory per machine as the Rust benches
(crates/gmmdet-testkit's `run-dir`, so the rule lives in one place), each file written whole."""

import os
import subprocess
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_dir(root):
    """This machine's dated run directory under `root` (made), as the Rust benches name it: by
    the kit's `run-dir` binary that `cargo build --workspace` made, else built now."""
    built = [os.path.join(ROOT, "target", p, "run-dir") for p in ("debug", "release")]
    found = [b for b in built if os.access(b, os.X_OK)]
    cmd = found[:1] or ["cargo", "run", "-q", "--locked", "-p", "gmmdet-testkit", "--bin", "run-dir", "--"]
    out = subprocess.run([*cmd, os.path.abspath(root)], cwd=ROOT, check=True, capture_output=True, text=True)
    return out.stdout.strip()


def write(directory, name, text):
    """Writes `name` in `directory` through a temporary file renamed over it."""
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{name}.")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, os.path.join(directory, name))
    return os.path.join(directory, name)

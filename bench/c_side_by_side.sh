#!/usr/bin/env bash
# The C ABI beside the Rust library, in one run (bench/c_side_by_side.rs): the C++ client's round
# trip beside the Rust and Python clients against one `gmmdet serve`, and the in-process C scorer
# against the Rust kernel. Installs the C library from this tree into target/c-bench/prefix
# (scripts/install-c), builds bench/c/*.c* through pkg-config from there as a user would, then
# runs the bench; the markdown table goes to stdout, everything else to stderr.
#
#   bench/c_side_by_side.sh [--smoke] [--frames N] [--rounds R] [--calls C] [--out DIR]
#
# --smoke: a few hundred frames, one round (CI; its figures mean nothing).
set -euo pipefail
cd "$(dirname "$0")/.."
build=target/c-bench
prefix="$PWD/$build/prefix"
scripts/install-c --prefix "$prefix" >&2
export PKG_CONFIG_PATH="$prefix/lib/pkgconfig${PKG_CONFIG_PATH:+:$PKG_CONFIG_PATH}"
flags=$(pkg-config --cflags --libs gmmdet)
# Optimised as a detector's own build would be; every warning an error, as for the examples.
g++ -std=c++17 -O2 -Wall -Wextra -Werror -pedantic bench/c/roundtrip.cpp -o "$build/roundtrip" $flags
gcc -std=c99 -O2 -Wall -Wextra -Werror -pedantic bench/c/kernel.c -o "$build/kernel" $flags
export LD_LIBRARY_PATH="$(pkg-config --variable=libdir gmmdet)${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# The Python client needs the venv's numpy and iceoryx2 (scripts/setup --venv-only makes it).
[ -x .venv/bin/python ] || { echo "c_side_by_side: no .venv; run scripts/setup --venv-only first" >&2; exit 1; }
export IOX2_LOG_LEVEL="${IOX2_LOG_LEVEL:-Error}"
cargo bench --locked --bench c_side_by_side -- \
  --cpp-client "$build/roundtrip" --c-kernel "$build/kernel" --python .venv/bin/python "$@"

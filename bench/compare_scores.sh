#!/usr/bin/env bash
# Bit identity of `gmmdet score` between a base commit's build and this tree's, on every ISA this
# CPU has (bench/compare_scores.rs). OLD_BIN: the base build (default: /work/wt-fuzz's release
# binary); OLD_ISAS: the ISAs it can be forced to (a base build that does not read GMMDET_ISA
# runs only the best one: pass OLD_ISAS=avx2 on an AVX2 machine, avx512 on an AVX-512 one).
# Writes bench/results/compare_scores.md; exits 1 on any difference.
set -euo pipefail
cd "$(dirname "$0")/.."
old="${OLD_BIN:-/work/wt-fuzz/target/release/gmmdet}"
cargo build --locked --release --bin gmmdet
new="$PWD/target/release/gmmdet"
isas=()
[ -n "${OLD_ISAS:-}" ] && isas=(--isas "$OLD_ISAS")
cargo bench --locked --bench compare_scores -- --old "$old" --new "$new" "${isas[@]}" --out "${OUT:-bench/results}"

#!/usr/bin/env bash
# Bit identity of `gmmdet score` between a base build and this tree's, on every ISA this CPU has
# (bench/compare_scores.rs). Usage: bench/compare_scores.sh BASE_COMMIT, which builds BASE_COMMIT
# in a temporary worktree (a cold release build), or OLD_BIN=PATH bench/compare_scores.sh.
# OLD_ISAS: the ISAs the base can be forced to (a base older than GMMDET_ISA runs only the best
# one: pass OLD_ISAS=avx2 on an AVX2 machine, avx512 on an AVX-512 one).
# Writes compare_scores.md into its dated run directory under ${OUT:-bench/results}; exits 1 on
# any difference.
set -euo pipefail
cd "$(dirname "$0")/.."
old="${OLD_BIN:-}"
if [ -z "$old" ]; then
  base="${1:?usage: bench/compare_scores.sh BASE_COMMIT (or OLD_BIN=PATH)}"
  tree=$(mktemp -d)
  trap 'git worktree remove --force "$tree"' EXIT
  git worktree add --detach "$tree" "$base"
  cargo build --locked --release --bin gmmdet --manifest-path "$tree/Cargo.toml"
  old="$tree/target/release/gmmdet"
fi
cargo build --locked --release --bin gmmdet
new="$PWD/target/release/gmmdet"
isas=()
[ -n "${OLD_ISAS:-}" ] && isas=(--isas "$OLD_ISAS")
cargo bench --locked --bench compare_scores -- --old "$old" --new "$new" "${isas[@]}" --out "${OUT:-bench/results}"

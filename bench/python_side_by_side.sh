#!/usr/bin/env bash
# Makes the venv if needed, then runs the Python side-by-side benchmark.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup --venv-only
exec .venv/bin/python bench/python_side_by_side.py "$@"

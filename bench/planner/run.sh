#!/usr/bin/env bash
# Fast Downward (PyPI up-fast-downward==1.0.0, a benchmark baseline, never a runtime
# dependency) against `nesypr solve` on the asset suites. Writes bench/results/planner.json
# and bench/results/planner.md. Arguments go to run.py (e.g. `--every 5`, `--suites minecraft`,
# `--merge` to keep the recorded rows of the other suites).
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=bench/.venv-fd
if ! "$VENV/bin/python" -c "import up_fast_downward" 2>/dev/null; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "up-fast-downward==1.0.0"
fi
cargo build --release --bin nesypr
# A renamed copy: a part already running keeps its binary (no "text file busy").
cp target/release/nesypr "$VENV/nesypr.$$" && mv -f "$VENV/nesypr.$$" "$VENV/nesypr"
exec "$VENV/bin/python" bench/planner/run.py "$@"

#!/usr/bin/env bash
# Makes the pinned benchmark venv (benches/requirements-bench.txt) in target/bench-venv if it
# is missing, and prints its path. Benchmarks only; the tests use .venv (requirements.txt).
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/bench-venv
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv" >&2
    "$venv/bin/pip" install -q --disable-pip-version-check -r benches/requirements-bench.txt >&2
fi
echo "$venv"

#!/usr/bin/env bash
# CarRacing vector envs from Python side by side (benches/python_vector.py): wmrun's native
# vector env against EnvPool and gymnasium's Sync/AsyncVectorEnv, 8 envs on 2 threads.
# Makes the pinned benchmark venv (benches/requirements-bench.txt) in target/bench-venv and
# builds the wmrun module into it in release mode.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=$(bash benches/bench-venv.sh)
VIRTUAL_ENV="$PWD/$venv" "$venv/bin/maturin" develop --quiet --release --locked --manifest-path python/Cargo.toml
"$venv/bin/python" benches/python_vector.py "$@"

#!/usr/bin/env bash
# Issue 7's benchmark: stable-baselines3 PPO on wmrun/CarRacing-v0 (the native env through the
# `wmrun` Python module) vs gymnasium's CarRacing-v3, same steps, same run (benches/sb3_speed.py).
# Makes the torch venv (benches/torch-venv.sh) and builds the module into it, in release mode.
#   bash benches/sb3.sh                     # 4096 PPO steps per env
#   bash benches/sb3.sh --steps 8192 --threads 1
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/maturin ] || { echo "error: .venv missing: run 'bash .ci/test' once (it makes .venv)" >&2; exit 1; }
py="$(bash benches/torch-venv.sh | tail -n 1)"
VIRTUAL_ENV="$PWD/target/torch-venv" .venv/bin/maturin develop --release --quiet --locked --manifest-path python/Cargo.toml
exec "$py" benches/sb3_speed.py "$@"

#!/usr/bin/env bash
# CarRacing speed, side by side in one run: wmrun's `carracing`, Gymnasium's CarRacing-v3 and
# EnvPool's C++ CarRacing-v3, each one env on one thread with 96x96 pixels; prints the ratios.
# Makes a pinned benchmark venv (benches/requirements-bench.txt) in target/bench-venv.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=$(bash benches/bench-venv.sh)
cargo build --release -q
ours=$(target/release/wmrun bench --env carracing --steps 20000 | awk '/^1 env, 1 thread/ {print $5}')
gym=$("$venv/bin/python" benches/gym_carracing.py --steps 1000 --timing-only | awk '/with 96x96 pixel observations/ {print $(NF-1)}')
pool=$("$venv/bin/python" benches/envpool_carracing.py --steps 5000 | awk '{print $NF}')
echo "steps/s, one env on one thread, 96x96 pixels"
printf '%-28s %12s\n' "wmrun carracing" "$ours" "gymnasium CarRacing-v3" "$gym" "envpool CarRacing-v3" "$pool"
python3 -c "o,g,p=$ours,$gym,$pool; print(f'wmrun / gymnasium = {o/g:.1f}x, wmrun / envpool = {o/p:.1f}x')"

#!/usr/bin/env bash
# Lockstep over zenoh vs in-process: round trip and steps/s with 96x96x3 observations, for 1, 2
# and 4 simulators (each its own process on a loopback port from 7600). The program is
# envs/zenoh/examples/zenoh_bench.rs; docs/RESULTS.md has measured figures.
#   bash benches/zenoh.sh                 # 20000 steps per measurement
#   bash benches/zenoh.sh --steps 5000 --sims 1,2
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p wm-env-zenoh --example zenoh_bench
exec "${CARGO_TARGET_DIR:-target}/release/examples/zenoh_bench" "$@"

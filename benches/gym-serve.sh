#!/usr/bin/env bash
# Issue 7: parallel sampling of GIL-bound Python envs. One process holds one GIL, so a vector env
# of gym: envs inside wmrun steps them one at a time whatever its thread count; N `wmrun serve`
# processes, each holding one Python env, driven as `zenoh:<pattern>` over loopback, step N at once.
# Measures both with `wmrun bench` (steps/s summed over envs), same run.
#   bash benches/gym-serve.sh                               # CarRacing-v3, 1 and 2 servers
#   ENV=gym:highway-fast-v0 SERVERS="1 2 4" STEPS=400 bash benches/gym-serve.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ENV="${ENV:-gym:CarRacing-v3}"
SERVERS="${SERVERS:-1 2}"
STEPS="${STEPS:-2000}"
if [ -z "${WMRUN:-}" ]; then
  cargo build --release --locked -q
  # The gym bridge, opened by wmrun from beside it (docs/GYM.md).
  PYO3_PYTHON="${PYO3_PYTHON:-$PWD/.venv/bin/python}" cargo build --release --locked -q -p wm-env-gym-cdylib
  WMRUN=target/release/wmrun
fi
W="$WMRUN"
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT
max=1
for n in $SERVERS; do [ "$n" -gt "$max" ] && max=$n; done
echo "== in process: $ENV, $max envs in one VecEnv (one GIL)"
$W bench --env "$ENV" --steps "$STEPS" --num-envs "$max"
for n in $SERVERS; do
  echo "== $n \`wmrun serve\` process(es) of $ENV, driven as zenoh:gserve-*"
  eps=()
  for i in $(seq 1 "$n"); do
    port=$((7700 + i))
    $W serve --env "$ENV" --name "gserve-$i" --listen "tcp/127.0.0.1:$port" >"target/gym-serve-$i.log" 2>&1 &
    pids+=($!)
    eps+=("\"tcp/127.0.0.1:$port\"")
  done
  connect="[$(IFS=,; echo "${eps[*]}")]"
  $W bench --env 'zenoh:gserve-*' --set "connect=$connect" --set connect_timeout=120 \
    --steps "$STEPS" --num-envs "$n"
  cleanup; pids=()
done

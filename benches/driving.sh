#!/usr/bin/env bash
# The experiment of issue 18 (a benchmark, not a test): the default ppo-latent, the paper's
# loop (--preset paper) and the pixel baseline on carracing, 2M env frames each, then
# `wmrun eval RUN --episodes 100` on every finished run and the eval curves and table of
# benches/driving.py in $OUT.
#
#   bash benches/driving.sh                                  # every run below, one after another
#   RUNS="latent-s0 latent-s1" bash benches/driving.sh       # some of them
#
# Runs (name: command):
#   latent-sN: wmrun --env carracing --policy ppo-latent --seed N            (N = 0, 1, 2)
#   paper-sN:  ... --preset paper --set run.total_steps=1976000 --set eval.every=5
#              (no action repeat: 2M frames less 24 pretraining episodes)
#   pixels-sN: wmrun --env carracing --policy ppo-pixels --seed N
# Hours on 2 cores: a latent run takes about 16 minutes, a paper one about an hour, a pixel
# one several. Every run is a `wmrun train` run directory under $OUT: an interrupted script
# resumes each unfinished run exactly (`wmrun train --resume`) and skips finished ones. Copy
# the small files of finished runs (config.toml, metrics.jsonl, eval.json) into the
# repository (docs/results/issue18/) so the experiment can grow over several sessions.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/driving}"
RUNS="${RUNS:-latent-s0 latent-s1 latent-s2 paper-s0 pixels-s0 paper-s1 paper-s2 pixels-s1 pixels-s2}"
if [ -z "${WMRUN:-}" ]; then
  cargo build --release --locked
  WMRUN=target/release/wmrun
fi
W="$WMRUN"
mkdir -p "$OUT"
for name in $RUNS; do
  kind="${name%-s*}"
  seed="${name##*-s}"
  dir="$OUT/$name"
  if [ -f "$dir/eval.json" ]; then
    echo "== $name: finished"; continue
  fi
  case "$kind" in
    latent) args=(--env carracing --policy ppo-latent) ;;
    paper) args=(--env carracing --policy ppo-latent --preset paper --set run.total_steps=1976000 --set eval.every=5) ;;
    pixels) args=(--env carracing --policy ppo-pixels) ;;
    *) echo "unknown run $name" >&2; exit 2 ;;
  esac
  echo "== $name"
  if [ -f "$dir/config.toml" ]; then
    $W train --resume "$dir"
  else
    $W train "${args[@]}" --seed "$seed" --set "run.out_dir=\"$OUT\"" --set "run.name=\"$name\""
  fi
  $W eval "$dir" --episodes 100
done
finished=()
for name in $RUNS; do
  [ -f "$OUT/$name/eval.json" ] && finished+=("$OUT/$name")
done
if [ ${#finished[@]} -gt 0 ]; then
  .venv/bin/python benches/driving.py "$OUT/driving" "${finished[@]}"
fi

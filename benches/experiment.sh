#!/usr/bin/env bash
# The experiment of issue 6 (a benchmark, not a test): ppo-latent (the paper's method) and
# ppo-pixels (vanilla PPO on stacked frames) on carracing, the same env-step budget, several
# seeds each, then a plot and a table (benches/experiment.py) in $OUT.
#
#   bash benches/experiment.sh                 # defaults: 3 seeds, 180,000 steps each (about 2 h
#                                              # on a quiet 2-core machine, ppo-pixels most of it)
#   STEPS=300000 SEEDS="0 1 2" bash benches/experiment.sh
#
# Every run is a normal `wmrun train` run directory under $OUT, resumable with
# `wmrun train --resume`. A run that finished a budget records it in `done`; running the script
# again with a larger STEPS continues every run from its last checkpoint to the new budget
# (resume is exact, so that is the same as one longer run), and an interrupted script picks up
# where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS="${STEPS:-180000}"
SEEDS="${SEEDS:-0 1 2}"
POLICIES="${POLICIES:-ppo-latent ppo-pixels}"
OUT="${OUT:-runs/experiment}"
EXTRA="${EXTRA:-}"
# WMRUN=path/to/wmrun uses that binary instead of building the release one.
if [ -z "${WMRUN:-}" ]; then
  cargo build --release --locked
  WMRUN=target/release/wmrun
fi
W="$WMRUN"
mkdir -p "$OUT"
for seed in $SEEDS; do
  for policy in $POLICIES; do
    name="$policy-s$seed"
    if [ -f "$OUT/$name/done" ] && [ "$(cat "$OUT/$name/done" 2>/dev/null || echo 0)" -ge "$STEPS" ] 2>/dev/null; then
      echo "== $name: done already ($(cat "$OUT/$name/done") env steps)"; continue
    fi
    echo "== $name ($STEPS env steps)"
    if [ -f "$OUT/$name/checkpoints/latest" ]; then
      $W train --resume "$OUT/$name" --set "run.total_steps=$STEPS"
    else
      # shellcheck disable=SC2086
      $W train --env carracing --policy "$policy" --set "run.seed=$seed" --set "run.total_steps=$STEPS" \
        --set "run.out_dir=\"$OUT\"" --set "run.name=\"$name\"" $EXTRA
    fi
    echo "$STEPS" > "$OUT/$name/done"
  done
done
.venv/bin/python benches/experiment.py "$OUT"

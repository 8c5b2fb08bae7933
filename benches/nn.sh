#!/usr/bin/env bash
# Neural-network speed, side by side in one run (issues 5 and 4): the world model's layers and
# training loops on our real model code (plugins/vae-mdnrnn/examples/nn_bench.rs, wm-nn's fast
# kernels, and plain candle for the cheap rows) and on PyTorch CPU with the same architecture
# (benches/nn_torch.py, in the pinned benchmark venv target/torch-venv), with the same number
# of threads (RAYON_NUM_THREADS / torch.set_num_threads). Prints the tables; the JSON lines
# are kept in target/nn-bench/<time>/.
#
# Environment: THREADS (default "2 1"), REPEATS (7), ROUNDS (3: ours then PyTorch, that many
# times over, and the table takes the median of the rounds' ratios: a shared machine's speed
# drifts by more than the gaps between the two within minutes), FRAMES (10000), CANDLE (1:
# also time the plain-candle kernels on the cheap rows, once; 0: skip), OMP_WAIT_POLICY for
# PyTorch (default passive: on a shared machine OpenMP's spinning threads made PyTorch up to
# 2.7x slower; on an idle one `active` can be a little faster).
set -euo pipefail
cd "$(dirname "$0")/.."
threads="${THREADS:-2 1}"
repeats="${REPEATS:-7}"
frames="${FRAMES:-10000}"
py="$(bash benches/torch-venv.sh | tail -n 1)"
cargo build --release -q -p wm-vae-mdnrnn --example nn_bench
bin="${CARGO_TARGET_DIR:-target}/release/examples/nn_bench"
out="target/nn-bench/$(date +%Y%m%d-%H%M%S)"
mkdir -p "$out"
echo "== $(date -u '+%F %T') UTC, load average $(cut -d' ' -f1-3 /proc/loadavg), results in $out" >&2
cheap="vae_train_b32,vae_fwd_b32,adam_vae,lstm_fwdbwd,encode_b8,encode_b16"
rounds="${ROUNDS:-3}"
for r in $(seq "$rounds"); do
    for t in $threads; do
        echo "== round $r of $rounds, $t thread(s): ours (fast kernels), $(date -u '+%T') UTC" >&2
        RAYON_NUM_THREADS=$t "$bin" --kernels fast --repeats "$repeats" --frames "$frames" > "$out/ours-t$t-r$r.jsonl"
        echo "== round $r of $rounds, $t thread(s): PyTorch" >&2
        OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-passive}" OMP_NUM_THREADS=$t "$py" benches/nn_torch.py --threads "$t" --repeats "$repeats" --frames "$frames" > "$out/torch-t$t-r$r.jsonl"
    done
done
for t in $threads; do
    if [ "${CANDLE:-1}" != 0 ]; then
        echo "== $t thread(s): ours (candle kernels, cheap rows only)" >&2
        RAYON_NUM_THREADS=$t "$bin" --kernels candle --repeats 3 --rows "$cheap" > "$out/candle-t$t.jsonl"
        candle_arg=(--candle "$out/candle-t$t.jsonl")
    else
        candle_arg=()
    fi
    ours_files=() torch_files=()
    for r in $(seq "$rounds"); do
        ours_files+=("$out/ours-t$t-r$r.jsonl")
        torch_files+=("$out/torch-t$t-r$r.jsonl")
    done
    python3 benches/nn_table.py --threads "$t" --ours "${ours_files[@]}" --torch "${torch_files[@]}" \
        "${candle_arg[@]}" | tee "$out/table-t$t.md"
done
echo "== done $(date -u '+%F %T') UTC, load average $(cut -d' ' -f1-3 /proc/loadavg)" >&2

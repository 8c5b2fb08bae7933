"""Does averaging the policy's weights over neighbouring iterations steady the agent? (issue 18)

    python benches/averaged.py [--window 3] [--from 150] RUN_DIR

RUN_DIR is a `wmrun train` run with `eval.keep = true`, whose validations left their agents in
`checkpoints/eval-K`. For every kept iteration K (with WINDOW - 1 kept ones before it) this
writes `checkpoints/avgW-K`: the policy parameters (`param.*`) averaged over the WINDOW kept
checkpoints ending at K; the input statistics, optimiser state and world model are K's. Each is
then validated as the run validated its own agents (`wmrun eval RUN --checkpoint avgW-K --seed
2000000 --episodes <eval.episodes>`, reports cached in `RUN/avgval/`), and the live and
averaged validation means are printed side by side from iteration FROM on, with the best of each.
`WMRUN` names the binary (default `target/release/wmrun`). Needs `safetensors` and `numpy`.
"""

import argparse
import json
import os
import pathlib
import re
import shutil
import subprocess

from safetensors.numpy import load_file, save_file

from selection import VALIDATION_SEED, evaluations, run_eval_episodes


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--window", type=int, default=3)
    ap.add_argument("--from", dest="start", type=int, default=0)
    ap.add_argument("run")
    a = ap.parse_args()
    run, w = pathlib.Path(a.run), a.window
    cdir = run / "checkpoints"
    kept = sorted(int(m.group(1)) for d in os.listdir(cdir) if (m := re.fullmatch(r"eval-(\d+)", d)))
    live = dict(evaluations(run))
    episodes = run_eval_episodes(run)
    binary = os.environ.get("WMRUN", "target/release/wmrun")
    rows = []
    for i in range(w - 1, len(kept)):
        k = kept[i]
        dst = cdir / f"avg{w}-{k:08}"
        if not (dst / "policy.safetensors").exists():
            tensors = [load_file(cdir / f"eval-{j:08}" / "policy.safetensors") for j in kept[i + 1 - w:i + 1]]
            out = dict(tensors[-1])
            for name, value in out.items():
                if name.startswith("param."):
                    out[name] = (sum(t[name].astype("float64") for t in tensors) / w).astype(value.dtype)
            dst.mkdir(exist_ok=True)
            for f in ["world_model.safetensors", "best.json"]:
                shutil.copy(cdir / f"eval-{k:08}" / f, dst / f)
            save_file(out, dst / "policy.safetensors.tmp")
            os.replace(dst / "policy.safetensors.tmp", dst / "policy.safetensors")
        report = run / "avgval" / f"{dst.name}.json"
        if k >= a.start and not report.exists():
            report.parent.mkdir(exist_ok=True)
            subprocess.run([binary, "eval", str(run), "--checkpoint", dst.name, "--seed", str(VALIDATION_SEED),
                            "--episodes", str(episodes), "--threads", "1", "--json", str(report)],
                           check=True, capture_output=True)
        if report.exists():
            returns = json.loads(report.read_text())["returns"]
            rows.append((k, live[k], sum(returns) / len(returns)))
    print(f"| iteration | live (validation) | averaged over {w} |\n| ---: | ---: | ---: |")
    for k, lv, av in rows:
        print(f"| {k} | {lv:.1f} | {av:.1f} |")
    if rows:
        bl, ba = max(rows, key=lambda r: r[1]), max(rows, key=lambda r: r[2])
        print(f"\nbest live: iteration {bl[0]} ({bl[1]:.1f}); best averaged: iteration {ba[0]} ({ba[2]:.1f})")


if __name__ == "__main__":
    main()

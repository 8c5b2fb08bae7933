"""How the rule that chooses a run's agent changes its test score (issue 18).

    python benches/selection.py [--every 5,10,20] OUT.md RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a `wmrun train` run with `eval.keep = true`, so every validation evaluation
(`eval.every`, 20 tracks from seed 2,000,000) left its agent in `checkpoints/eval-N`. For
each rule "validate every K iterations (`--every`, default K = 5, 10, 20; each K a
multiple of the run's `eval.every`), keep the best", this picks the agent
the rule would have kept, using the validation scores only (the run's last evaluation is
always one of them, as in training), then tests that agent with `wmrun eval RUN --checkpoint
eval-N --episodes 100` (tracks 1,000,000 on; the reports are cached as
`RUN/selection/eval-N.json`). Writes the table to OUT.md and prints it. `WMRUN` names the
binary (default `target/release/wmrun`).
"""

import json
import os
import pathlib
import subprocess
import sys


def validations(run):
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [(r["iteration"], r["eval/return_mean"]) for r in rows if r.get("eval/return_mean") is not None]


def chosen(vals, every):
    last = vals[-1][0]
    allowed = [(it, v) for it, v in vals if it % every == 0 or it == last]
    best = allowed[0]
    for it, v in allowed[1:]:
        if v > best[1]:  # the first of equal scores stays, as in training
            best = (it, v)
    return best


def test(run, iteration):
    out = run / "selection" / f"eval-{iteration:08}.json"
    if not out.exists():
        out.parent.mkdir(exist_ok=True)
        binary = os.environ.get("WMRUN", "target/release/wmrun")
        subprocess.run(
            [binary, "eval", str(run), "--checkpoint", f"eval-{iteration:08}", "--episodes", "100",
             "--threads", "1", "--json", str(out)],
            check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def main():
    args = sys.argv[1:]
    rules = (5, 10, 20)
    if args[:1] == ["--every"] and len(args) > 1:
        rules = tuple(int(k) for k in args[1].split(","))
        args = args[2:]
    if len(args) < 2:
        sys.exit(__doc__)
    out = pathlib.Path(args[0])
    header = "| run | " + " | ".join(f"every {k}: chosen (validation) | test" for k in rules) + " |"
    lines = [header, "| --- |" + " --- | --- |" * len(rules)]
    means = {k: [] for k in rules}
    for arg in args[1:]:
        run = pathlib.Path(arg)
        vals = validations(run)
        cells = []
        for k in rules:
            it, v = chosen(vals, k)
            rep = test(run, it)
            means[k].append(rep["mean"])
            share = rep.get("share_at_threshold")
            share = f", {share * 100:.0f}%" if share is not None else ""
            cells += [f"{it} ({v:.1f})", f"{rep['mean']:.1f} +- {rep['std']:.1f}, min {rep['min']:.0f}{share}"]
        lines.append(f"| {run.name} | " + " | ".join(cells) + " |")
    lines.append("| mean | " + " | ".join(f" | **{sum(m) / len(m):.1f}**" for m in means.values()) + " |")
    text = "\n".join(lines) + "\n"
    out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

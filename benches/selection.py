"""How the rule that chooses a run's agent changes its test score (issue 18).

    python benches/selection.py [--every 10,20] [--validation 20,100] [--candidates] OUT.md RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a `wmrun train` run with `eval.keep = true`, so every validation evaluation
(`eval.every`, `eval.episodes` tracks from seed 2,000,000) left its agent in
`checkpoints/eval-N`. A rule is "validate every K iterations on N tracks, keep the best":
K from `--every` (default 5, 10, 20; each a multiple of the run's `eval.every`), N from
`--validation` (default: the run's own `eval.episodes`). For each rule this picks the agent
the rule would have kept, using validation scores only (the run's last evaluation is always
one of them, as in training), then tests that agent with `wmrun eval RUN --checkpoint eval-N
--episodes 100` (tracks 1,000,000 on).

Validation on fewer tracks than the run's own is read from the run's `eval/iter-N.json`
(every validation track's return, written by the run; older runs have none). Validation on
more is measured afresh: `wmrun eval RUN
--checkpoint eval-N --seed 2000000 --episodes <largest N>`, the first N returns of which are
what a run with `eval.episodes = N` would have scored (episode i is track 2,000,000 + i, and
the evaluations never touch the training). The script checks that the first `eval.episodes`
of them give the run's own validation score to the digit and stops if not.

Reports are cached in `RUN/selection/` (`eval-N.json` the test, `validation-eval-N.json` the
validation). Writes the table to OUT.md and prints it; `--candidates` adds a table of every
candidate (validation scores and test score, so the test score of the rule's pick can be set
beside the best on test). `WMRUN` names the binary (default `target/release/wmrun`).
"""

import json
import os
import pathlib
import subprocess
import sys

VALIDATION_SEED = 2_000_000


def evaluations(run):
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [(r["iteration"], r["eval/return_mean"]) for r in rows if r.get("eval/return_mean") is not None]


def run_eval_episodes(run):
    text = (run / "config.toml").read_text()
    section = None
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line.strip("[]")
        elif section == "eval" and line.startswith("episodes"):
            return int(line.split("=")[1])
    return 20


def wmrun_eval(run, iteration, out, seed, episodes):
    if not out.exists():
        out.parent.mkdir(exist_ok=True)
        binary = os.environ.get("WMRUN", "target/release/wmrun")
        subprocess.run(
            [binary, "eval", str(run), "--checkpoint", f"eval-{iteration:08}", "--episodes", str(episodes),
             "--seed", str(seed), "--threads", "1", "--json", str(out)],
            check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def test(run, iteration):
    return wmrun_eval(run, iteration, run / "selection" / f"eval-{iteration:08}.json", 1_000_000, 100)


def validation(run, iteration, n, own_n, own_score, largest):
    """The mean over the first n validation tracks of the agent kept at `iteration`."""
    if n == own_n:
        return own_score
    logged = run / "eval" / f"iter-{iteration:08}.json"
    if logged.exists():  # the run's own track-by-track report
        returns = json.loads(logged.read_text())["returns"]
        if len(returns) >= n:
            return sum(returns[:n]) / n
    out = run / "selection" / f"validation-eval-{iteration:08}.json"
    rep = wmrun_eval(run, iteration, out, VALIDATION_SEED, largest)
    returns = rep["returns"]
    if len(returns) < largest:
        out.unlink()
        rep = wmrun_eval(run, iteration, out, VALIDATION_SEED, largest)
        returns = rep["returns"]
    if len(returns) >= own_n:
        again = sum(returns[:own_n]) / own_n
        if abs(again - own_score) > 1e-3 * max(1.0, abs(own_score)):
            sys.exit(f"{run}: eval-{iteration:08} scores {again} on the first {own_n} validation tracks, "
                     f"the run logged {own_score}: the evaluation is not reproducible")
    return sum(returns[:n]) / n


def chosen(scores, every, last):
    allowed = [(it, v) for it, v in scores if it % every == 0 or it == last]
    best = allowed[0]
    for it, v in allowed[1:]:
        if v > best[1]:  # the first of equal scores stays, as in training
            best = (it, v)
    return best


def numbers(arg):
    return tuple(int(k) for k in arg.split(","))


def summary(rep):
    share = rep.get("share_at_threshold")
    share = f", {share * 100:.0f}%" if share is not None else ""
    return f"{rep['mean']:.1f} +- {rep['std']:.1f}, min {rep['min']:.0f}{share}"


def main():
    args = sys.argv[1:]
    every, sizes, candidates = (5, 10, 20), None, False
    while args[:1] and args[0].startswith("--"):
        flag = args.pop(0)
        if flag == "--candidates":
            candidates = True
        elif flag == "--every" and args:
            every = numbers(args.pop(0))
        elif flag == "--validation" and args:
            sizes = numbers(args.pop(0))
        else:
            sys.exit(__doc__)
    if len(args) < 2:
        sys.exit(__doc__)
    out = pathlib.Path(args[0])
    runs = [pathlib.Path(a) for a in args[1:]]
    rules = [(k, n) for k in every for n in (sizes or (None,))]

    def label(k, n):
        return f"every {k}" + (f", {n} tracks" if n is not None else "")

    header = "| run | " + " | ".join(f"{label(k, n)}: chosen (validation) | test" for k, n in rules) + " |"
    lines = [header, "| --- |" + " --- | --- |" * len(rules)]
    means = {r: [] for r in rules}
    detail, detail_sizes = [], None
    for run in runs:
        own = evaluations(run)
        own_n = run_eval_episodes(run)
        last = own[-1][0]
        wanted = sorted({n if n is not None else own_n for _, n in rules})
        largest = max(wanted)
        table = {n: [(it, validation(run, it, n, own_n, v, largest)) for it, v in own
                     if any(it % k == 0 or it == last for k in every)] for n in wanted}
        cells = []
        for k, n in rules:
            it, v = chosen(table[n if n is not None else own_n], k, last)
            rep = test(run, it)
            means[(k, n)].append(rep["mean"])
            cells += [f"{it} ({v:.1f})", summary(rep)]
        lines.append(f"| {run.name} | " + " | ".join(cells) + " |")
        if candidates:
            detail_sizes = detail_sizes or wanted
            for i, (it, _) in enumerate(table[wanted[0]]):
                vals = " | ".join(f"{table[n][i][1]:.1f}" for n in wanted)
                detail.append(f"| {run.name} | {it} | {vals} | {summary(test(run, it))} |")
    lines.append("| mean | " + " | ".join(f" | **{sum(m) / len(m):.1f}**" for m in means.values()) + " |")
    text = "\n".join(lines) + "\n"
    if candidates:
        text += ("\n| run | iteration | " + " | ".join(f"validation, {n} tracks" for n in detail_sizes)
                 + " | test |\n| --- | --- |" + " --- |" * len(detail_sizes) + " --- |\n" + "\n".join(detail) + "\n")
    out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

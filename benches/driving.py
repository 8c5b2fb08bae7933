"""Eval curves and the table of the driving experiment (issue 18) from run directories.

    python benches/driving.py OUT_PREFIX RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a `wmrun train` run with `eval.every` set (its metrics.jsonl has
`eval/return_mean` lines, `frames` and `wall_time_s`; wall time excludes the evaluations).
Runs whose names differ only in a trailing `-s<seed>` are one configuration: the plot shows
their mean with the min-max band, the table one row per run. Writes OUT_PREFIX.png (eval mean
over env frames and over wall-clock minutes) and OUT_PREFIX.md (the table), and prints the
table. The 100-track reports in a run directory (`eval.json` from `wmrun eval RUN --episodes
100`, and `eval-best.json` or `eval-latest.json` beside it) add their scores to the row: the
run's agent (checkpoint `best`, the default of `wmrun eval` since the sixth session) and its
latest checkpoint, each as its report's `checkpoint` field says.
"""

import json
import pathlib
import re
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def evals(run):
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [r for r in rows if r.get("eval/return_mean") is not None]


def first(rows, target, key):
    return next((r[key] for r in rows if r["eval/return_mean"] >= target), None)


def at(rows, frames):
    """The eval mean of the last evaluation at or before `frames` (None if none)."""
    before = [r for r in rows if r["frames"] <= frames * 1.02]
    return before[-1]["eval/return_mean"] if before else None


def fmt(x, unit=""):
    if x is None:
        return "-"
    if unit == "M":
        return f"{x / 1e6:.2f}M"
    if unit == "min":
        return f"{x / 60:.1f}"
    return f"{x:.0f}"


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    out = pathlib.Path(sys.argv[1])
    runs = [pathlib.Path(p) for p in sys.argv[2:]]
    data = {r: evals(r) for r in runs}
    groups = {}
    for r in runs:
        if data[r]:
            groups.setdefault(re.sub(r"-s\d+$", "", r.name), []).append(r)
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    for label, members in groups.items():
        for ax, key, scale in ((axes[0], "frames", 1e6), (axes[1], "wall_time_s", 60.0)):
            start = max(data[m][0][key] for m in members)
            end = min(data[m][-1][key] for m in members)
            grid = np.linspace(start, end, 200)
            ys = np.array(
                [np.interp(grid, [r[key] for r in data[m]], [r["eval/return_mean"] for r in data[m]]) for m in members]
            )
            name = f"{label} ({len(members)} seed{'s' * (len(members) > 1)})"
            if len(members) == 1:
                rows = data[members[0]]
                ax.plot([r[key] / scale for r in rows], [r["eval/return_mean"] for r in rows], marker=".", label=name)
            else:
                (line,) = ax.plot(grid / scale, ys.mean(0), label=name)
                ax.fill_between(grid / scale, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.2)
    for ax, xlabel in ((axes[0], "env frames (millions; a run that pretrains counts its pretraining)"), (axes[1], "wall-clock minutes (evaluations excluded, pretraining as above)")):
        ax.axhline(900, color="grey", lw=0.8, ls="--")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("eval mean return, deterministic policy")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle("carracing: mean return on held-out tracks during training")
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)

    header = (
        "| run | eval @0.5M | @1M | @2M | best (frames) | frames to 500 / 800 / 900 | minutes to 500 / 800 / 900 "
        "| us per frame | 100 tracks: the run's agent (best) | 100 tracks: latest |\n"
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n"
    )
    lines = []
    for r in runs:
        rows = data[r]
        if not rows:
            continue
        best = max(rows, key=lambda x: x["eval/return_mean"])
        frames = " / ".join(fmt(first(rows, t, "frames"), "M") for t in (500, 800, 900))
        minutes = " / ".join(fmt(first(rows, t, "wall_time_s"), "min") for t in (500, 800, 900))
        last = rows[-1]
        us = 1e6 * last["wall_time_s"] / max(last["frames"], 1)
        scores = {"best": "-", "latest": "-"}
        for name in ("eval.json", "eval-best.json", "eval-latest.json"):
            ej = r / name
            if not ej.exists():
                continue
            e = json.loads(ej.read_text())
            share = e.get("share_at_threshold")
            kind = "best" if e.get("checkpoint") == "best" else "latest"
            scores[kind] = f"{e['mean']:.1f} +- {e['std']:.1f}, min {e['min']:.0f}" + (
                f", {100 * share:.0f}% >= 900" if share is not None else ""
            )
        lines.append(
            f"| {r.name} | {fmt(at(rows, 0.5e6))} | {fmt(at(rows, 1e6))} | {fmt(at(rows, 2e6))} "
            f"| {best['eval/return_mean']:.0f} ({fmt(best['frames'], 'M')}) | {frames} | {minutes} | {us:.0f} | {scores['best']} | {scores['latest']} |"
        )
    table = header + "\n".join(lines) + "\n"
    out.with_suffix(".md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()

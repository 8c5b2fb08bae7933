"""Plot and table of the issue-6 experiment from the run directories under one folder.

    python benches/experiment.py runs/experiment

Reads every <policy>-s<seed>/metrics.jsonl, writes experiment.png (mean return vs env steps
and vs wall-clock time, mean over seeds with the min-max spread) and experiment.md (best mean
return of each policy, the env steps and wall time at which ppo-latent first reaches
ppo-pixels' best, time per iteration, parameter count) into that folder, and prints the table.
"""

import json
import pathlib
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def load(run):
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [r for r in rows if r.get("return_mean") is not None]


def curves(root, policy):
    out = []
    for run in sorted(root.glob(f"{policy}-s*")):
        rows = load(run)
        if rows:
            out.append(rows)
    return out


def on_grid(runs, key, grid):
    return np.array([np.interp(grid, [r[key] for r in rows], [r["return_mean"] for r in rows]) for rows in runs])


def first_reach(runs, target, key):
    hits = []
    for rows in runs:
        hit = next((r[key] for r in rows if r["return_mean"] >= target), None)
        hits.append(hit)
    return hits


def main():
    root = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "runs/experiment")
    data = {p: curves(root, p) for p in ("ppo-latent", "ppo-pixels")}
    if not all(data.values()):
        sys.exit(f"need runs of both policies under {root}")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for policy, runs in data.items():
        for ax, key, label in ((axes[0], "env_steps", "env steps"), (axes[1], "wall_time_s", "wall-clock seconds")):
            end = min(rows[-1][key] for rows in runs)
            grid = np.linspace(0, end, 200)
            y = on_grid(runs, key, grid)
            ax.plot(grid, y.mean(0), label=f"{policy} ({len(runs)} seeds)")
            ax.fill_between(grid, y.min(0), y.max(0), alpha=0.2)
            ax.set_xlabel(label)
            ax.set_ylabel("mean return (last 100 episodes)")
    axes[0].legend()
    fig.suptitle(f"carracing: ppo-latent vs ppo-pixels ({root})")
    fig.tight_layout()
    fig.savefig(root / "experiment.png", dpi=110)

    best = {p: max(max(r["return_mean"] for r in rows) for rows in runs) for p, runs in data.items()}
    mean_best = {p: float(np.mean([max(r["return_mean"] for r in rows) for rows in runs])) for p, runs in data.items()}
    target = mean_best["ppo-pixels"]
    steps = first_reach(data["ppo-latent"], target, "env_steps")
    walls = first_reach(data["ppo-latent"], target, "wall_time_s")
    pix_steps = first_reach(data["ppo-pixels"], target, "env_steps")
    pix_walls = first_reach(data["ppo-pixels"], target, "wall_time_s")
    lines = [
        f"# Experiment: {root}",
        "",
        "| | ppo-latent | ppo-pixels |",
        "| --- | --- | --- |",
        f"| seeds | {len(data['ppo-latent'])} | {len(data['ppo-pixels'])} |",
        f"| env steps per run | {data['ppo-latent'][0][-1]['env_steps']} | {data['ppo-pixels'][0][-1]['env_steps']} |",
        f"| best mean return, mean over seeds (max) | {mean_best['ppo-latent']:.1f} ({best['ppo-latent']:.1f}) "
        f"| {mean_best['ppo-pixels']:.1f} ({best['ppo-pixels']:.1f}) |",
    ]
    per_it = {}
    for p, runs in data.items():
        per_it[p] = float(np.mean([np.median(np.diff([0] + [r["wall_time_s"] for r in rows])) for rows in runs]))
    lines.append(f"| wall time per iteration (s, median) | {per_it['ppo-latent']:.2f} | {per_it['ppo-pixels']:.2f} |")
    lines.append(
        f"| env steps at which ppo-latent first reaches ppo-pixels' mean best ({target:.1f}), per seed | "
        f"{', '.join(str(s) if s is not None else 'not reached' for s in steps)} | "
        f"{', '.join(str(s) if s is not None else '-' for s in pix_steps)} |"
    )
    lines.append(
        f"| wall time (s) at that point, per seed | "
        f"{', '.join(f'{w:.0f}' if w is not None else 'not reached' for w in walls)} | "
        f"{', '.join(f'{w:.0f}' if w is not None else '-' for w in pix_walls)} |"
    )
    # The paper's claim in one number: ppo-latent's time to ppo-pixels' best over ppo-pixels'
    # own (means over the seeds that got there; the paper says about 0.2).
    got = [w for w in walls if w is not None]
    pix_got = [w for w in pix_walls if w is not None]
    if got and pix_got:
        ratio = f"{np.mean(got) / np.mean(pix_got):.2f} ({len(got)} of {len(walls)} ppo-latent seeds got there)"
    else:
        ratio = "-"
    lines.append(f"| wall time to ppo-pixels' mean best, ppo-latent / ppo-pixels | {ratio} | |")
    params = {p: data[p][0][-1].get("policy/parameters") for p in ("ppo-latent", "ppo-pixels")}
    lines.append(f"| policy parameters | {params['ppo-latent']:.0f} | {params['ppo-pixels']:.0f} |")
    text = "\n".join(lines) + "\n"
    (root / "experiment.md").write_text(text)
    print(text)
    print(f"plot: {root / 'experiment.png'}")


if __name__ == "__main__":
    main()

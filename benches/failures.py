"""How a CarRacing agent's 100-track evaluation falls short of 900, track by track (issue 18).

    python benches/failures.py RUN_DIR [RUN_DIR ...]

Reads each RUN_DIR's `eval.json` (`wmrun eval RUN --episodes 100 --json RUN/eval.json`) and
its `config.toml` (`env.frame_skip` and `env.max_steps`; 4 and 250 if absent), and sorts the
episodes into three kinds:

- **lap**: the episode ended before its last decision, so the lap rule fired (at least 95% of
  the tiles visited and the car back on the start tile). Its frames are the lap time.
- **lost**: the episode ran to its end and returned under 600 (the car left the road and did
  not come back, or stood still; docs/RESULTS.md, "What the lost tracks are").
- **short**: the episode ran to its end and returned 600 or more without the lap rule firing.
  Each of a track's N tiles is worth 1000/N and every frame costs 0.1, so the fraction visited is
  `(return + 0.1 x frames) / 1000` exactly; under 0.95 it means tiles were skipped (the car
  cut a bend or ran off and rejoined the road further on), not only that the lap took longer
  than the episode.

Prints one row per run (mean, laps and their median frames, lost, short and the mean visited
fraction of the short ones) and the share of each kind over all runs given. When the report
has `tiles_skipped` (each track's tiles left behind unvisited at its end, which `wmrun eval`
writes for carracing since the nineteenth session), a last column gives the share of the
laps and of the short tracks that left 4 or more (a cut across a hairpin leaves 4-11) and
their mean count.
"""

import json
import pathlib
import statistics
import sys
import tomllib


def env_steps(run):
    """(frame_skip, max_steps) of the run's env: from its config.toml, else the default's 4 and 250."""
    cfg = run / "config.toml"
    env = tomllib.loads(cfg.read_text()).get("env", {}) if cfg.exists() else {}
    skip = int(env.get("frame_skip", 4))
    return skip, int(env.get("max_steps", 1000 // skip))


def kinds(run):
    """(report, laps' frames, lost returns, short runs' visited fractions) of one run."""
    report = json.loads((run / "eval.json").read_text())
    skip, max_steps = env_steps(run)
    laps, lost, short = [], [], []
    skipped = report.get("tiles_skipped") or [None] * len(report["returns"])
    cuts = {"lap": [], "short": []}
    for ret, length, sk in zip(report["returns"], report["lengths"], skipped):
        frames = length * skip
        if length < max_steps:
            laps.append(frames)
            cuts["lap"].append(sk)
        elif ret < 600:
            lost.append(ret)
        else:
            short.append((ret + 0.1 * frames) / 1000)
            cuts["short"].append(sk)
    return report, laps, lost, short, cuts


def cut_column(report, cuts):
    """Laps and short tracks that left 4+ tiles behind, and their mean count; '-' without data."""
    if not report.get("tiles_skipped"):
        return "-"
    parts = []
    for kind, label in (("lap", "laps"), ("short", "short")):
        counts = cuts[kind]
        if counts:
            parts.append(f"{label} {sum(c >= 4 for c in counts)}/{len(counts)}, mean {statistics.mean(counts):.1f}")
    return "; ".join(parts) or "-"


def main(argv):
    if not argv:
        print(__doc__)
        return 2
    totals = [0, 0, 0]
    print(
        "| run | mean | laps (median frames) | lost (< 600) | short of a lap (mean tiles visited) "
        "| tiles skipped (4+ / tracks, mean) |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for arg in argv:
        run = pathlib.Path(arg)
        if not (run / "eval.json").exists():
            print(f"{run}: no eval.json (run `wmrun eval {run} --episodes 100 --json {run}/eval.json`)", file=sys.stderr)
            continue
        report, laps, lost, short, cuts = kinds(run)
        totals = [totals[0] + len(laps), totals[1] + len(lost), totals[2] + len(short)]
        lap_frames = f"{statistics.median(laps):.0f}" if laps else "-"
        visited = f"{statistics.mean(short):.3f}" if short else "-"
        print(
            f"| {run.name} | {report['mean']:.1f} | {len(laps)} ({lap_frames}) | {len(lost)} "
            f"| {len(short)} ({visited}) | {cut_column(report, cuts)} |"
        )
    n = sum(totals)
    if n:
        print(f"\nall {n} tracks: laps {totals[0] / n:.1%}, lost {totals[1] / n:.1%}, short of a lap {totals[2] / n:.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

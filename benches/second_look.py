"""A second look before a run keeps its agent (issue 18).

    python benches/second_look.py [--every 5] [--top 3] [--tracks 100] RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a `wmrun train` run with `eval.keep = true`. The rule tested: validate every
EVERY iterations as the run did, then validate the TOP best of those agents again on TRACKS
validation tracks (from 2,000,000, so the run's own tracks come first) and keep the best of
them. For each run this prints the agent the plain rule keeps and the one the second look
keeps, each with its test score on the 100 tracks of `wmrun eval RUN --episodes 100` (from
1,000,000). Reports are cached in `RUN/selection/` as `benches/selection.py` does.
`WMRUN` names the binary (default `target/release/wmrun`).
"""

import argparse
import pathlib

from selection import VALIDATION_SEED, evaluations, test, wmrun_eval


def mean(report):
    return sum(report["returns"]) / len(report["returns"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--top", type=int, default=3)
    ap.add_argument("--tracks", type=int, default=100)
    ap.add_argument("runs", nargs="+")
    a = ap.parse_args()
    for run in map(pathlib.Path, a.runs):
        val = evaluations(run)
        last = val[-1][0]
        val = [v for v in val if v[0] % a.every == 0 or v[0] == last]
        top = sorted(val, key=lambda v: -v[1])[: a.top]
        second = []
        for k, _ in top:
            out = run / "selection" / f"validation{a.tracks}-eval-{k:08}.json"
            second.append((mean(wmrun_eval(run, k, out, VALIDATION_SEED, a.tracks)), k))
        _, pick = max(second)
        tests = {}
        for k in {top[0][0], pick}:
            tests[k] = mean(test(run, k))
        looks = ", ".join(f"{k}: {m:.1f}" for m, k in second)
        print(f"{run.name}: every {a.every} keeps {top[0][0]} ({top[0][1]:.1f}), test {tests[top[0][0]]:.1f}; "
              f"top {a.top} on {a.tracks} tracks ({looks}) keeps {pick}, test {tests[pick]:.1f}")


if __name__ == "__main__":
    main()

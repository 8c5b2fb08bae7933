"""Drive an exported agent (`wmrun export`) outside wmrun, in numpy, and compare with `wmrun eval`.

    python benches/exported_eval.py EXPORT_DIR [--episodes 100] [--seed 1000000]
                                    [--compare RUN/eval.json] [--json OUT.json]

Plays `--episodes` tracks, seeds `--seed`, `--seed + 1`, ... (track i has seed `seed + i`,
as in `wmrun eval`), on wmrun's native CarRacing through its gymnasium vector env, 20 tracks
at a time, with `wmrun.load_agent(EXPORT_DIR)` choosing every action (numpy only). The env is
made with the config in the export's `agent.json`. Prints mean +- std, min and the share of
tracks at 900 or more. With `--compare`, a `wmrun eval --json` report of the same agent and
seeds, it also prints how many tracks give the same return (within 0.01) and lists the ones
that do not.

A track can end differently in the two: wmrun's networks run in candle and these in numpy, so
their actions agree to about 1e-6 (python/tests/test_export.py checks a trace to 1e-4), and a
deterministic policy that steers a chaotic car on the edge of the road can turn that last bit
into another lap. The means over many tracks are what to compare.
"""

import argparse
import json
import sys
import time

import numpy as np

import wmrun

BATCH = 20


def play(agent, config, seed, episodes):
    """Each track's return and length, tracks `seed .. seed + episodes`, in seed order."""
    returns, lengths = [], []
    for start in range(0, episodes, BATCH):
        n = min(BATCH, episodes - start)
        env = wmrun.WmrunVectorEnv("carracing", n, **config)
        obs, _ = env.reset(seed=seed + start)
        agent.reset(batch=n)
        ret = np.zeros(n)
        length = np.zeros(n, dtype=np.int64)
        live = np.ones(n, dtype=bool)
        while live.any():
            actions = agent.act(obs)
            obs, reward, terminated, truncated, _ = env.step(actions)
            ret[live] += reward[live]
            length[live] += 1
            live &= ~(terminated | truncated)
        env.close()
        returns.extend(ret.tolist())
        lengths.extend(length.tolist())
        print(f"  tracks {start}..{start + n}: mean {ret.mean():.1f}", file=sys.stderr, flush=True)
    return returns, lengths


def summary(returns, threshold=900.0):
    r = np.asarray(returns)
    return {
        "mean": float(r.mean()),
        "std": float(r.std()),
        "min": float(r.min()),
        "max": float(r.max()),
        "share_at_threshold": float((r >= threshold).mean()),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("export_dir")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1_000_000)
    ap.add_argument("--compare", help="a `wmrun eval --json` report of the same agent and seeds")
    ap.add_argument("--json", help="write the returns and summary here")
    args = ap.parse_args()

    agent = wmrun.load_agent(args.export_dir)
    env_spec = agent.spec["env"]
    if env_spec.get("name") != "carracing":
        sys.exit(f"{args.export_dir}: an agent for env `{env_spec.get('name')}`; this bench drives carracing")
    config = env_spec["config"]
    t0 = time.perf_counter()
    returns, lengths = play(agent, config, args.seed, args.episodes)
    seconds = time.perf_counter() - t0
    s = summary(returns)
    print(
        f"exported agent in numpy: {args.episodes} tracks from seed {args.seed}: "
        f"{s['mean']:.1f} +- {s['std']:.1f} (min {s['min']:.1f}, {100 * s['share_at_threshold']:.0f}% >= 900) "
        f"[{seconds:.0f} s]"
    )
    out = {"export": args.export_dir, "seed": args.seed, "returns": returns, "lengths": lengths, **s}
    if args.compare:
        with open(args.compare) as f:
            ref = json.load(f)
        if ref.get("seed") != args.seed or len(ref["returns"]) < args.episodes:
            sys.exit(f"{args.compare}: seeds {ref.get('seed')}.. x {len(ref['returns'])}, not {args.seed}.. x {args.episodes}")
        theirs = ref["returns"][: args.episodes]
        differ = [(i, a, b) for i, (a, b) in enumerate(zip(returns, theirs)) if abs(a - b) > 0.01]
        t = summary(theirs)
        print(
            f"wmrun eval ({args.compare}): {t['mean']:.1f} +- {t['std']:.1f} (min {t['min']:.1f}, "
            f"{100 * t['share_at_threshold']:.0f}% >= 900); same return on {args.episodes - len(differ)} of "
            f"{args.episodes} tracks"
        )
        for i, a, b in differ:
            print(f"  track {args.seed + i}: numpy {a:.1f}, wmrun {b:.1f}")
        out["compare"] = {"report": args.compare, **t, "same_tracks": args.episodes - len(differ)}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()

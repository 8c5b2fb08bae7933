"""Per-step cost of the gym: bridge against a plain Python loop on the same gymnasium env.

Usage (in the project venv, after `cargo build --release` and, for the bridge beside it,
`PYO3_PYTHON=.venv/bin/python cargo build --release -p wm-env-gym-cdylib`):

    .venv/bin/python benches/gym_bridge.py [--steps 20000] [--carracing-steps 1000]
        [--highway-steps 300] [--wmrun target/release/wmrun]

For each env (CartPole-v1, CarRacing-v3, highway-fast-v0) it times a plain Python loop (`env.step(action)` with
actions sampled beforehand, `reset()` when an episode ends), then `wmrun bench --env gym:ID`,
which drives the same env through the bridge on one thread via EnvGuard (the first line of its
table: 1 env, 1 thread), and prints both in microseconds per step and their ratio. The env is
made as the bridge makes it: `gymnasium.make(id, render_mode="rgb_array")`, seeded 0.
"""

import argparse
import re
import subprocess
import time

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-fast-v0, as the bridge does for highway ids)
import numpy as np


def python_loop(env_id, steps):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(1024)]
    start = time.perf_counter()
    for i in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[i % len(actions)])
        if terminated or truncated:
            env.reset()
    secs = time.perf_counter() - start
    env.close()
    return secs / steps * 1e6


def bridge(wmrun, env_id, steps):
    out = subprocess.run(
        [wmrun, "bench", "--env", f"gym:{env_id}", "--steps", str(steps), "--num-envs", "1"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    for line in out.splitlines():
        if line.startswith("1 env, 1 thread"):
            return float(re.split(r"\s+", line.strip())[-1])
    raise RuntimeError(f"no '1 env, 1 thread' line in:\n{out}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=20000, help="steps for CartPole-v1")
    p.add_argument("--carracing-steps", type=int, default=1000, help="steps for CarRacing-v3")
    p.add_argument("--highway-steps", type=int, default=300, help="steps for highway-fast-v0")
    p.add_argument("--wmrun", default="target/release/wmrun")
    a = p.parse_args()
    print(f"{'env':<16} {'steps':>7} {'python us/step':>15} {'bridge us/step':>15} {'bridge/python':>14}")
    envs = [("CartPole-v1", a.steps), ("CarRacing-v3", a.carracing_steps), ("highway-fast-v0", a.highway_steps)]
    for env_id, steps in envs:
        py = python_loop(env_id, steps)
        br = bridge(a.wmrun, env_id, steps)
        print(f"{env_id:<16} {steps:>7} {py:>15.2f} {br:>15.2f} {br / py:>14.3f}")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()

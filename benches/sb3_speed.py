"""What a Python user gains by switching CarRacing envs (issue 7): stable-baselines3 PPO trained
for the same number of steps on wmrun's native `wmrun/CarRacing-v0` and on gymnasium's
`CarRacing-v3`, in one run, plus each env stepped alone with seeded random actions.

Run through benches/sb3.sh (it makes the torch venv and installs the `wmrun` module into it).
Prints a markdown table; `--json PATH` also writes the figures.
"""

import argparse
import json
import platform
import time

import gymnasium
import numpy as np
import torch
from stable_baselines3 import PPO

import wmrun  # noqa: F401  (registers the wmrun/ ids)

ENVS = ["wmrun/CarRacing-v0", "CarRacing-v3"]


def env_alone(env_id, steps, seed):
    """Steps per second of the env alone, random actions from a seeded action space."""
    env = gymnasium.make(env_id)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    secs = time.perf_counter() - start
    env.close()
    return steps / secs


def sb3_ppo(env_id, steps, seed, n_steps):
    """Steps per second of SB3 PPO (CnnPolicy, CPU) learning on the env, whole loop."""
    env = gymnasium.make(env_id)
    model = PPO(
        "CnnPolicy",
        env,
        n_steps=n_steps,
        batch_size=64,
        n_epochs=4,
        seed=seed,
        device="cpu",
        verbose=0,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    secs = time.perf_counter() - start
    env.close()
    return steps / secs


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=4096, help="PPO env steps per env (default 4096)")
    ap.add_argument("--n-steps", type=int, default=1024, help="PPO rollout length (default 1024)")
    ap.add_argument("--alone-steps", type=int, default=2000, help="steps of the env-alone loop")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the figures here")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rows = []
    for env_id in ENVS:
        alone = env_alone(env_id, a.alone_steps, a.seed)
        ppo = sb3_ppo(env_id, a.steps, a.seed, a.n_steps)
        rows.append({"env": env_id, "env_alone_steps_per_s": alone, "sb3_ppo_steps_per_s": ppo})
        print(f"{env_id}: env alone {alone:.0f} steps/s, SB3 PPO {ppo:.1f} steps/s", flush=True)
    base = rows[1]
    print()
    print(
        f"SB3 PPO CnnPolicy on CPU, {a.steps} steps per env (n_steps {a.n_steps}, batch 64, "
        f"4 epochs), torch {torch.__version__} on {a.threads} thread(s), {platform.processor() or platform.machine()}"
    )
    print()
    print("| env | env alone, steps/s | SB3 PPO, steps/s | PPO speed vs CarRacing-v3 |")
    print("| --- | ---: | ---: | ---: |")
    for r in rows:
        print(
            f"| {r['env']} | {r['env_alone_steps_per_s']:.0f} | {r['sb3_ppo_steps_per_s']:.1f} "
            f"| {r['sb3_ppo_steps_per_s'] / base['sb3_ppo_steps_per_s']:.2f}x |"
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "torch": torch.__version__, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()

"""CarRacing vector envs from Python, side by side in one run: wmrun's native vector env
(`gymnasium.make_vec("wmrun/CarRacing-v0", vectorization_mode="vector_entry_point")`),
EnvPool's C++ CarRacing-v3, gymnasium's SyncVectorEnv and AsyncVectorEnv over Gymnasium's
CarRacing-v3, and SyncVectorEnv over wmrun's single env. Every env renders 96x96x3 pixel
observations and takes the same Brownian continuous actions, drawn before the clock starts.

Usage (in the benchmark venv that benches/python_vector.sh makes):

    python benches/python_vector.py [--num-envs 8] [--threads 2] [--steps 1000] [--slow-steps 150]

Prints env steps per second (vector steps x num_envs) for each and the ratios to wmrun's.
"""

import argparse
import math
import os
import platform
import time

import gymnasium
import numpy as np

import wmrun


def brownian(steps, n, seed=0):
    rng = np.random.default_rng(seed)
    a = np.zeros((n, 3))
    out = []
    for _ in range(steps):
        a = np.clip(a + math.sqrt(1 / 50) * rng.standard_normal((n, 3)), [-1, 0, 0], [1, 1, 1])
        out.append(a.astype(np.float32))
    return out


def timed(step, actions, warmup=20):
    for a in actions[:warmup]:
        step(a)
    start = time.perf_counter()
    for a in actions[warmup:]:
        step(a)
    return time.perf_counter() - start, len(actions) - warmup


def gym_vector(env, actions):
    env.reset(seed=0)
    secs, k = timed(env.step, actions)
    env.close()
    return secs, k


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=1000, help="vector steps of the fast envs")
    p.add_argument("--slow-steps", type=int, default=150, help="vector steps of the Python ones")
    args = p.parse_args()
    n, t = args.num_envs, args.threads
    fast = brownian(args.steps + 20, n)
    slow = fast[: args.slow_steps + 20]
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    print(f"{n} CarRacing envs, 96x96x3 pixels, {t} threads, on {cpu} ({os.cpu_count()} cores)")
    results = {}

    env = gymnasium.make_vec("wmrun/CarRacing-v0", num_envs=n, vectorization_mode="vector_entry_point", num_threads=t)
    results["wmrun make_vec (vector_entry_point)"] = gym_vector(env, fast)

    try:
        import envpool
    except ImportError:
        envpool = None
    if envpool is not None:
        pool = envpool.make("CarRacing-v3", env_type="gymnasium", num_envs=n, batch_size=n, num_threads=t, seed=0)
        pool.reset()
        results["envpool CarRacing-v3"] = timed(pool.step, fast)
        pool.close()

    env = gymnasium.vector.SyncVectorEnv([lambda: wmrun.WmrunEnv("carracing") for _ in range(n)])
    results["SyncVectorEnv(wmrun CarRacing-v0)"] = gym_vector(env, slow)
    env = gymnasium.make_vec("CarRacing-v3", num_envs=n, vectorization_mode="sync")
    results["SyncVectorEnv(gymnasium CarRacing-v3)"] = gym_vector(env, slow)
    env = gymnasium.make_vec("CarRacing-v3", num_envs=n, vectorization_mode="async")
    results["AsyncVectorEnv(gymnasium CarRacing-v3)"] = gym_vector(env, slow)

    ours = None
    print(f"{'vector env':42s} {'env steps/s':>12s} {'wmrun / it':>11s}")
    for name, (secs, k) in results.items():
        rate = k * n / secs
        ours = ours or rate
        print(f"{name:42s} {rate:12.0f} {ours / rate:10.2f}x")


if __name__ == "__main__":
    main()

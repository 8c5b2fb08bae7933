"""Times EnvPool's C++ CarRacing-v3 with 96x96 pixels, one env on one thread.

Usage (in the benchmark venv made by benches/carracing.sh, never in the test set-up):

    python benches/envpool_carracing.py [--steps 5000]

Prints one line: `envpool CarRacing-v3 steps/s: N`. Actions are Brownian (World Models'
`a <- clip(a + sqrt(1/50) N(0,1))`), drawn before the clock starts.
"""

import argparse
import math
import time

import envpool
import numpy as np


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=5000)
    args = p.parse_args()
    env = envpool.make("CarRacing-v3", env_type="gymnasium", num_envs=1, batch_size=1, num_threads=1, seed=0)
    rng = np.random.default_rng(0)
    a = np.zeros(3)
    actions = []
    for _ in range(args.steps):
        a = np.clip(a + math.sqrt(1 / 50) * rng.standard_normal(3), [-1, 0, 0], [1, 1, 1])
        actions.append(a.astype(np.float32)[None, :])
    env.reset()
    start = time.perf_counter()
    for act in actions:
        env.step(act)
    secs = time.perf_counter() - start
    print(f"envpool CarRacing-v3 steps/s: {args.steps / secs:.1f}")


if __name__ == "__main__":
    main()

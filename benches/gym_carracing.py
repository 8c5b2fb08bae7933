"""Times Gymnasium's CarRacing-v3 and runs the scripted drivers of docs/ENVS.md on it.

Usage (in a venv with `pip install "gymnasium[box2d]==1.*"`, never in the project's test setup):

    python benches/gym_carracing.py [--steps 2000] [--tracks /tmp/gym_tracks.json]

Prints steps/s with Brownian random actions (World Models' `a <- clip(a + sqrt(1/50) N(0,1))`),
with and without rendering, then three scripted drivers on the tracks of seeds 0..4:
full throttle on the start straight, a fixed-steering circle, and a pure-pursuit track
follower. `--tracks` writes those tracks' centre lines (`env.unwrapped.track`) as JSON, so that
`cargo run --release -p wm-env-carracing --example drivers -- FILE` drives the Rust env on the
very same tracks. `--frames DIR` also writes Gymnasium's observations of seed 1 under the action
[0, 0.3, 0] at steps 0, 30, 60 and 120; `... --example drivers -- FILE DIR` compares its own
frames with them.
"""

import argparse
import json
import math
import time

import gymnasium as gym
import numpy as np

DT = 1.0 / 50.0
SEEDS = [0, 1, 2, 3, 4]


def brownian(rng, n):
    a = np.zeros(3)
    out = []
    for _ in range(n):
        a = np.clip(a + math.sqrt(DT) * rng.standard_normal(3), [-1, 0, 0], [1, 1, 1])
        out.append(a.astype(np.float32))
    return out


def timing(steps):
    env = gym.make("CarRacing-v3")
    env.reset(seed=0)
    actions = brownian(np.random.default_rng(1), steps)
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    full = steps / (time.perf_counter() - t0)

    raw = env.unwrapped
    raw.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        raw.car.steer(-float(a[0]))
        raw.car.gas(float(a[1]))
        raw.car.brake(float(a[2]))
        raw.car.step(DT)
        raw.world.Step(DT, 6 * 30, 2 * 30)
    physics = steps / (time.perf_counter() - t0)
    env.close()
    return full, physics


def speed(car):
    v = car.hull.linearVelocity
    return math.hypot(v[0], v[1])


def follow_action(raw):
    """Steer towards the centre-line point 5 ahead of the nearest one; hold about 30 units/s."""
    car = raw.car
    x, y = car.hull.position
    track = raw.track
    i = min(range(len(track)), key=lambda k: (track[k][2] - x) ** 2 + (track[k][3] - y) ** 2)
    _, _, tx, ty = track[(i + 5) % len(track)]
    want = math.atan2(-(tx - x), ty - y)
    err = (want - car.hull.angle + math.pi) % (2 * math.pi) - math.pi
    steer = max(-1.0, min(1.0, -2.0 * err))
    v = speed(car)
    gas = 0.4 if v < 30.0 else 0.0
    brake = 0.3 if v > 35.0 else 0.0
    return np.array([steer, gas, brake], dtype=np.float32)


def drivers():
    env = gym.make("CarRacing-v3")
    raw = env.unwrapped
    tracks = []
    rows = []
    for seed in SEEDS:
        # Full throttle from the start.
        env.reset(seed=seed)
        tracks.append([list(map(float, p)) for p in raw.track])
        v1 = v3 = None
        for k in range(1, 151):
            env.step(np.array([0.0, 1.0, 0.0], dtype=np.float32))
            if k == 50:
                v1 = speed(raw.car)
            if k == 150:
                v3 = speed(raw.car)
        # Gentle start, then full right lock while coasting; radius = speed / yaw rate.
        env.reset(seed=seed)
        for _ in range(50):
            env.step(np.array([0.0, 0.2, 0.0], dtype=np.float32))
        radii, speeds = [], []
        for k in range(100):
            env.step(np.array([1.0, 0.0, 0.0], dtype=np.float32))
            if k >= 50:
                w = abs(raw.car.hull.angularVelocity)
                radii.append(speed(raw.car) / max(w, 1e-9))
                speeds.append(speed(raw.car))
        # Track follower for up to 1000 steps.
        env.reset(seed=seed)
        ret, steps, finished = 0.0, 0, False
        for _ in range(1000):
            _, r, terminated, truncated, info = env.step(follow_action(raw))
            ret += r
            steps += 1
            if terminated or truncated:
                finished = bool(info.get("lap_finished", False))
                break
        rows.append(
            {
                "seed": seed,
                "tiles": len(raw.track),
                "speed_1s": v1,
                "speed_3s": v3,
                "circle_radius": float(np.mean(radii)),
                "circle_speed": float(np.mean(speeds)),
                "follow_tiles_visited": raw.tile_visited_count,
                "follow_return": ret,
                "follow_steps": steps,
                "follow_lap_finished": finished,
            }
        )
    env.close()
    return tracks, rows


FRAME_STEPS = [0, 30, 60, 120]


def frames(out_dir):
    """Observations of seed 1 under action [0, 0.3, 0] at FRAME_STEPS, as binary PPM files."""
    import os

    os.makedirs(out_dir, exist_ok=True)
    env = gym.make("CarRacing-v3")
    obs, _ = env.reset(seed=1)
    for k in range(FRAME_STEPS[-1] + 1):
        if k > 0:
            obs, *_ = env.step(np.array([0.0, 0.3, 0.0], dtype=np.float32))
        if k in FRAME_STEPS:
            with open(os.path.join(out_dir, f"gym_obs_{k}.ppm"), "wb") as f:
                f.write(b"P6\n96 96\n255\n" + obs.astype(np.uint8).tobytes())
    env.close()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--tracks", default=None, help="write the tracks' centre lines here (JSON)")
    ap.add_argument("--frames", default=None, help="write seed 1's observations here (PPM files)")
    ap.add_argument("--timing-only", action="store_true", help="only the speed lines, no drivers")
    args = ap.parse_args()
    if args.frames:
        frames(args.frames)
    full, physics = timing(args.steps)
    print(f"gymnasium {gym.__version__} CarRacing-v3, one thread, {args.steps} Brownian steps")
    print(f"  with 96x96 pixel observations: {full:8.1f} steps/s")
    print(f"  physics only (car.step + world.Step): {physics:8.1f} steps/s")
    if args.timing_only:
        return
    tracks, rows = drivers()
    for r in rows:
        print(
            f"  seed {r['seed']}: {r['tiles']} tiles | full throttle {r['speed_1s']:.1f} after 1 s, "
            f"{r['speed_3s']:.1f} after 3 s | circle radius {r['circle_radius']:.2f} "
            f"at {r['circle_speed']:.1f} | follower {r['follow_tiles_visited']} tiles, "
            f"return {r['follow_return']:.1f} in {r['follow_steps']} steps"
            f"{', lap finished' if r['follow_lap_finished'] else ''}"
        )
    if args.tracks:
        with open(args.tracks, "w") as f:
            json.dump({"seeds": SEEDS, "tracks": tracks}, f)
        print(f"  tracks written to {args.tracks}")


if __name__ == "__main__":
    main()

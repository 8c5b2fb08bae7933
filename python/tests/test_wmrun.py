"""The `wmrun` Python module: native wmrun envs as gymnasium envs."""

import os
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import wmrun

FAST_IDS = ["wmrun/Reach-v0", "wmrun/ReachDiscrete-v0", "wmrun/ReachPixels-v0"]


def test_ids_are_registered_and_plugins_listed():
    for env_id in wmrun.IDS:
        assert env_id in gymnasium.envs.registry
    names = [p[0] for p in wmrun.plugins()]
    assert "reach" in names and "carracing" in names


@pytest.mark.parametrize("env_id", FAST_IDS + ["wmrun/CarRacing-v0"])
def test_gymnasium_check_env(env_id):
    env = gymnasium.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    env.close()
    env.close()


def test_spaces_match_the_native_spec():
    env = gymnasium.make("wmrun/Reach-v0")
    assert env.observation_space == gymnasium.spaces.Box(-1.0, 1.0, (4,), np.float32)
    assert env.action_space.shape == (2,) and env.action_space.dtype == np.float32
    env = gymnasium.make("wmrun/ReachDiscrete-v0")
    assert env.action_space == gymnasium.spaces.Discrete(5)
    env = gymnasium.make("wmrun/ReachPixels-v0", pixel_size=16)
    assert env.observation_space.shape == (16, 16, 3) and env.observation_space.dtype == np.uint8


def rollout(env, seed, steps=60):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs.copy()]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        out.append(obs.copy())
        out.append(np.float64(reward))
        if terminated or truncated:
            obs, _ = env.reset()
            out.append(obs.copy())
    return out


def test_seeded_episodes_repeat_and_differ_across_seeds():
    a = rollout(gymnasium.make("wmrun/Reach-v0"), 5)
    b = rollout(gymnasium.make("wmrun/Reach-v0"), 5)
    c = rollout(gymnasium.make("wmrun/Reach-v0"), 6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="max_stpes"):
        gymnasium.make("wmrun/Reach-v0", max_stpes=3)
    with pytest.raises(ValueError, match="no wmrun env called `nope`"):
        wmrun.WmrunEnv("nope")
    assert wmrun.resolve_config("reach", max_steps=7)["max_steps"] == 7


def test_bad_actions_and_step_after_end_raise():
    env = gymnasium.make("wmrun/Reach-v0", max_steps=2).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="3 values"):
        env.step(np.zeros(3, dtype=np.float32))
    env.reset(seed=0)
    env.step(np.zeros(2))
    _, _, _, truncated, _ = env.step(np.zeros(2))
    assert truncated
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))


def test_stable_baselines3_check_env():
    # The test command runs this in the torch venv (benches/requirements-torch.txt) with
    # WMRUN_REQUIRE_SB3=1, where a missing stable-baselines3 is a failure, not a skip.
    if os.environ.get("WMRUN_REQUIRE_SB3"):
        import stable_baselines3.common.env_checker as sb3_env_checker
    else:
        sb3_env_checker = pytest.importorskip(
            "stable_baselines3.common.env_checker",
            reason="stable-baselines3 (which pulls in torch) is not in this venv",
        )
    # check_env reports what SB3 would not handle well as warnings. The ones expected:
    # ReachPixels' 16x16 frames are below the 36x36 that SB3's default CnnPolicy needs (the
    # env is a small test env; a custom features extractor handles it), and CarRacing's action
    # space is gymnasium CarRacing's own (steer in [-1, 1], gas and brake in [0, 1]), which
    # SB3 flags as not symmetric, as it does for CarRacing-v3.
    expected = {
        "wmrun/ReachPixels-v0": ["minimal resolution for an image is 36x36"],
        "wmrun/CarRacing-v0": ["symmetric and normalized Box action space"],
    }
    unexpected = {}
    for env_id in FAST_IDS + ["wmrun/CarRacing-v0"]:
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            sb3_env_checker.check_env(gymnasium.make(env_id).unwrapped, warn=True)
        allowed = expected.get(env_id, [])
        left = [
            str(w.message)
            for w in seen
            if "stable_baselines3" in w.filename and not any(a in str(w.message) for a in allowed)
        ]
        if left:
            unexpected[env_id] = left
    assert not unexpected, unexpected

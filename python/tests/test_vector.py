"""`gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`: wmrun's native vector env
must play exactly the episodes of gymnasium's own SyncVectorEnv (SAME_STEP autoreset) over the
single native env, with the same seeds."""

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import wmrun


def play(env, steps, seed):
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs.copy()]
    for _ in range(steps):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, reward, terminated, truncated, infos = env.step(a)
        out += [obs.copy(), np.asarray(reward, np.float64), terminated.copy(), truncated.copy()]
        done = terminated | truncated
        if done.any():
            assert infos["_final_obs"].tolist() == done.tolist()
            out += [np.stack([infos["final_obs"][i] for i in np.flatnonzero(done)])]
    return out


@pytest.mark.parametrize("threads", [1, 2])
def test_the_native_vector_plays_the_episodes_of_sync_vector_env(threads):
    native = gymnasium.make_vec(
        "wmrun/Reach-v0", num_envs=3, vectorization_mode="vector_entry_point", max_steps=7, num_threads=threads
    )
    assert isinstance(native.unwrapped, wmrun.WmrunVectorEnv)
    assert native.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    sync = SyncVectorEnv(
        [lambda: wmrun.WmrunEnv("reach", max_steps=7) for _ in range(3)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )
    assert native.observation_space == sync.observation_space
    assert native.action_space == sync.action_space
    a, b = play(native, 40, seed=3), play(sync, 40, seed=3)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    # Another seed, other episodes.
    c = play(native, 40, seed=4)
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))
    native.close()
    native.close()


def test_carracing_vector_with_discrete_actions():
    env = gymnasium.make_vec("wmrun/CarRacing-v0", num_envs=4, continuous=False, max_steps=5)
    assert isinstance(env.unwrapped, wmrun.WmrunVectorEnv)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4, 96, 96, 3) and obs.dtype == np.uint8
    assert env.action_space == gymnasium.spaces.MultiDiscrete([5, 5, 5, 5])
    for k in range(5):
        obs, reward, terminated, truncated, infos = env.step(np.array([3, 1, 2, 0]))
    assert truncated.all() and "final_info" in infos
    assert infos["final_info"]["tiles_visited"].shape == (4,)
    assert obs.shape == (4, 96, 96, 3)
    env.close()


def test_bad_actions_and_config_raise():
    env = wmrun.WmrunVectorEnv("reach", 2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="values"):
        env.step(np.zeros((3, 2), np.float32))
    with pytest.raises(ValueError, match="max_stpes"):
        wmrun.WmrunVectorEnv("reach", 2, max_stpes=3)
    with pytest.raises(ValueError, match="at least 1"):
        wmrun.WmrunVectorEnv("reach", 0)
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=[1, 5])

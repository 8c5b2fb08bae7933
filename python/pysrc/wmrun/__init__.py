"""wmrun's native envs as gymnasium envs.

Importing this package registers gymnasium ids for the envs built into the extension module:

- ``wmrun/Reach-v0``: the ``reach`` env, continuous actions, vector observations;
- ``wmrun/ReachDiscrete-v0``: ``reach`` with ``Discrete(5)`` actions;
- ``wmrun/ReachPixels-v0``: ``reach`` with pixel observations;
- ``wmrun/CarRacing-v0``: the ``carracing`` env (Gymnasium's CarRacing rebuilt in Rust).

Each id also has a native vector env: ``gymnasium.make_vec("wmrun/CarRacing-v0", num_envs=8,
vectorization_mode="vector_entry_point")`` (or ``WmrunVectorEnv("carracing", 8)``) steps all
8 envs in one call on native threads (``num_threads``, default: one per core), with
gymnasium's ``SAME_STEP`` autoreset: an env that ends is reset in the same step, its last
observation and info in ``infos["final_obs"]`` and ``infos["final_info"]``.

Any other config goes through ``gymnasium.make`` keyword arguments, which are the plugin's
config keys (``gymnasium.make("wmrun/Reach-v0", max_steps=50)``), or use
``WmrunEnv("reach", max_steps=50)`` directly. The native env does its own time limit
(``truncated``), so these ids add no ``TimeLimit`` wrapper. The GIL is released while the
native code runs.

``wmrun.load_agent(dir)`` loads an agent that ``wmrun export RUN dir`` wrote and acts with
it in numpy (``wmrun.agent``; docs/EXPORT.md). ``wmrun.load_dataset(dir)`` reads a dataset
that ``wmrun collect`` wrote (``wmrun.dataset``).
"""

import json
import os

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _native

from .agent import Agent, load_agent
from .dataset import Dataset, load_dataset

__all__ = ["WmrunEnv", "WmrunVectorEnv", "IDS", "plugins", "resolve_config", "Agent", "load_agent", "Dataset", "load_dataset"]

_DTYPES = {"u8": np.uint8, "f32": np.float32, "i64": np.int64}


def _bound(v):
    if isinstance(v, str):
        return {"inf": np.inf, "-inf": -np.inf}[v]
    return v


def _space(desc):
    """A gymnasium space from a wmrun space as JSON."""
    kind = desc["type"]
    if kind == "box":
        dtype = _DTYPES[desc["dtype"]]
        shape = tuple(desc["shape"])

        def bounds(b):
            b = [_bound(x) for x in b] if isinstance(b, list) else _bound(b)
            return np.broadcast_to(np.asarray(b, dtype=np.float64), shape).astype(dtype)

        return spaces.Box(low=bounds(desc["low"]), high=bounds(desc["high"]), shape=shape, dtype=dtype)
    if kind == "discrete":
        return spaces.Discrete(desc["n"], start=desc.get("start", 0))
    if kind == "multi_discrete":
        return spaces.MultiDiscrete(np.asarray(desc["nvec"], dtype=np.int64))
    raise ValueError(f"unknown wmrun space {desc!r}")


class WmrunEnv(gymnasium.Env):
    """A native wmrun env plugin (``name``) as a ``gymnasium.Env``; ``config`` are its config keys."""

    # What gymnasium.make sees before making one; each instance states its own.
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, name, render_mode=None, **config):
        self._env = _native.NativeEnv(name, json.dumps(config))
        self.spec_wmrun = json.loads(self._env.spec_json())
        self.observation_space = _space(self.spec_wmrun["observation_space"])
        self.action_space = _space(self.spec_wmrun["action_space"])
        renders = self.spec_wmrun.get("render_size") is not None
        fps = self.spec_wmrun.get("metadata", {}).get("render_fps", 30)
        self.metadata = {"render_modes": ["rgb_array"] if renders else [], "render_fps": fps}
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        obs, info = self._env.reset(seed, json.dumps(options) if options else None)
        return obs, json.loads(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self._env.step(action)
        return obs, reward, terminated, truncated, json.loads(info)

    def render(self):
        if self.render_mode == "rgb_array":
            return self._env.render()
        return None

    def close(self):
        self._env.close()


class WmrunVectorEnv(VectorEnv):
    """``num_envs`` copies of a native wmrun env (``name``) stepped together on ``num_threads``
    native threads, as a ``gymnasium.vector.VectorEnv`` with ``SAME_STEP`` autoreset.

    ``reset(seed=s)`` seeds env ``i`` with ``s + i`` (as gymnasium's vector envs do); later
    automatic resets continue each env's own seeded generator, so a run repeats from its seed.
    ``config`` are the plugin's config keys.
    """

    def __init__(self, name, num_envs, num_threads=None, render_mode=None, **config):
        if num_threads is None:
            num_threads = min(num_envs, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
        self._env = _native.NativeVecEnv(name, num_envs, num_threads, json.dumps(config))
        self.spec_wmrun = json.loads(self._env.spec_json())
        self.num_envs = num_envs
        self.num_threads = num_threads
        self.single_observation_space = _space(self.spec_wmrun["observation_space"])
        self.single_action_space = _space(self.spec_wmrun["action_space"])
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        renders = self.spec_wmrun.get("render_size") is not None
        fps = self.spec_wmrun.get("metadata", {}).get("render_fps", 30)
        self.metadata = {
            "autoreset_mode": AutoresetMode.SAME_STEP,
            "render_modes": ["rgb_array"] if renders else [],
            "render_fps": fps,
        }
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        if isinstance(seed, (list, tuple)):
            # gymnasium allows one seed per env; the native vector takes seed + i.
            if list(seed) != [seed[0] + i for i in range(self.num_envs)]:
                raise ValueError("WmrunVectorEnv seeds env i with seed + i: pass one int")
            seed = seed[0]
        if options:
            raise ValueError("WmrunVectorEnv.reset takes no options")
        return self._env.reset(seed), {}

    def step(self, actions):
        obs, rewards, terminated, truncated, final_obs, infos_json = self._env.step(actions)
        infos = {}
        for i, info in enumerate(json.loads(infos_json)):
            if terminated[i] or truncated[i]:
                infos = self._add_info(infos, {"final_obs": final_obs[i], "final_info": info}, i)
            elif info:
                infos = self._add_info(infos, info, i)
        return obs, rewards, terminated, truncated, infos

    def render(self):
        """The frames of every env (``rgb_array``), or ``None`` without a render mode."""
        if self.render_mode == "rgb_array":
            return tuple(self._env.render(i) for i in range(self.num_envs))
        return None

    def close_extras(self, **kwargs):
        self._env.close()


def plugins():
    """The native env plugins: ``(name, version, description)`` tuples."""
    return _native.plugins()


def resolve_config(name, **config):
    """The config of env ``name`` with every default filled in."""
    return json.loads(_native.resolve_config(name, json.dumps(config)))


IDS = {
    "wmrun/Reach-v0": {"name": "reach"},
    "wmrun/ReachDiscrete-v0": {"name": "reach", "discrete": True},
    "wmrun/ReachPixels-v0": {"name": "reach", "observation": "pixels"},
    "wmrun/CarRacing-v0": {"name": "carracing"},
}

for _id, _kwargs in IDS.items():
    if _id not in gymnasium.envs.registry:
        gymnasium.register(
            _id, entry_point=WmrunEnv, vector_entry_point=WmrunVectorEnv, kwargs=dict(_kwargs)
        )

"""Small gymnasium envs for wm-env-gym's tests, registered when this module is imported.

The Rust tests make them as `gym:wm_test_envs:WmTest/NAME-v0` with this directory in the
`sys_path` config key, so gymnasium imports this module (which registers the ids) first.
"""

import gymnasium
import numpy as np
from gymnasium import spaces

OBS_SPACES = {
    "box_f64": lambda: spaces.Box(low=np.array([-1.0, 0.1]), high=np.array([1.0, np.inf]), dtype=np.float64),
    "box_u8": lambda: spaces.Box(low=0, high=255, shape=(2, 3, 3), dtype=np.uint8),
    "box_i32": lambda: spaces.Box(low=-5, high=5, shape=(4,), dtype=np.int32),
    "discrete": lambda: spaces.Discrete(7, start=-3),
    "multi_discrete": lambda: spaces.MultiDiscrete(np.array([[3, 4], [2, 5]]), start=np.array([[1, 0], [0, -2]])),
    "dict": lambda: spaces.Dict(
        {
            "velocity": spaces.Box(-2.0, 2.0, shape=(2,), dtype=np.float32),
            "gear": spaces.Discrete(4, start=1),
            "sensors": spaces.Tuple((spaces.Box(0, 255, shape=(3,), dtype=np.uint8), spaces.MultiDiscrete([2, 3]))),
            "angle": spaces.Box(-np.pi, np.pi, shape=(), dtype=np.float64),
        }
    ),
    "tuple": lambda: spaces.Tuple((spaces.Discrete(3), spaces.Box(-1.0, 1.0, shape=(2, 2), dtype=np.float32))),
    "multi_binary": lambda: spaces.MultiBinary(4),
}

ACTION_SPACES = {
    "box_f64": lambda: spaces.Box(-1.0, 1.0, shape=(2, 2), dtype=np.float64),
    "box_f32": lambda: spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32),
    "discrete": lambda: spaces.Discrete(5, start=10),
    "multi_discrete": lambda: spaces.MultiDiscrete([3, 4], start=[-1, 2]),
    "dict": lambda: spaces.Dict({"a": spaces.Discrete(2)}),
}


def _plain(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


class SpacesEnv(gymnasium.Env):
    """Observations sampled from the chosen space; `info` carries what the bridge must produce:
    `raw` (the observation as a list) and `flat` (gymnasium.spaces.flatten of it), and the
    received action with its Python type."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, obs="box_f64", action="discrete", render_mode=None):
        self.observation_space = OBS_SPACES[obs]()
        self.action_space = ACTION_SPACES[action]()
        self.render_mode = render_mode
        self.steps = 0

    def _obs(self):
        o = self.observation_space.sample()
        info = {"raw": _plain(o), "flat": spaces.flatten(self.observation_space, o).astype(np.float64).tolist()}
        return o, info

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.observation_space.seed(int(self.np_random.integers(1 << 31)))
        self.steps = 0
        o, info = self._obs()
        info["options"] = options
        return o, info

    def step(self, action):
        self.steps += 1
        o, info = self._obs()
        info["action"] = _plain(action)
        info["action_type"] = type(action).__name__
        info["action_dtype"] = str(getattr(action, "dtype", ""))
        info["action_shape"] = list(np.shape(action))
        return o, 0.5, False, self.steps >= 20, info

    def render(self):
        frame = np.zeros((4, 6, 3), dtype=np.uint8)
        frame[1, 2] = 200
        return frame


def _explode(step):
    raise ValueError(f"boom at step {step}")


class FailingEnv(gymnasium.Env):
    """Raises ValueError inside step() at step `fail_at` of each episode."""

    def __init__(self, fail_at=3, render_mode=None):
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self.fail_at = fail_at
        self.steps = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.steps = 0
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action):
        self.steps += 1
        if self.steps == self.fail_at:
            _explode(self.steps)
        return np.full(2, 0.1 * self.steps, dtype=np.float32), 1.0, False, False, {}


class NeedsBox2D(gymnasium.Env):
    """Fails to construct the way gymnasium's Box2D envs do when Box2D is missing."""

    def __init__(self, render_mode=None):
        try:
            raise ModuleNotFoundError("No module named 'Box2D'", name="Box2D")
        except ImportError as e:
            raise gymnasium.error.DependencyNotInstalled(
                'Box2D is not installed, you can install it by run `pip install swig` followed by `pip install "gymnasium[box2d]"`'
            ) from e


class NeedsHighway(gymnasium.Env):
    """Fails to construct with highway_env missing."""

    def __init__(self, render_mode=None):
        raise ModuleNotFoundError("No module named 'highway_env'", name="highway_env")


gymnasium.register("WmTest/Spaces-v0", entry_point=SpacesEnv)
gymnasium.register("WmTest/Failing-v0", entry_point=FailingEnv)
gymnasium.register("WmTest/NeedsBox2D-v0", entry_point=NeedsBox2D)
gymnasium.register("WmTest/NeedsHighway-v0", entry_point=NeedsHighway)

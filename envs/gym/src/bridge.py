"""wmrun's side of the gymnasium bridge.

wm-env-gym loads this file into the embedded interpreter as the module `_wmrun_gym_bridge`.
It holds what is easier to say in Python: making the env (with the unknown-id and
missing-module diagnostics), describing spaces for the Rust side, turning `info` dicts into
JSON, and formatting exceptions with their tracebacks. The per-step hot path (actions in,
observations out) is in Rust.
"""

import difflib
import json
import math
import sys
import traceback

# Where the interpreter's packages come from, set by the Rust side after its set-up; quoted
# in every missing-module message.
WHERE = "the embedded interpreter's own site-packages"

# Top-level modules whose import registers gymnasium ids, by the prefixes of those ids.
AUTO_IMPORTS = {
    "highway_env": (
        "highway-",
        "highway-fast-",
        "merge-",
        "roundabout-",
        "intersection-",
        "racetrack-",
        "parking-",
        "two-way-",
        "exit-",
        "lane-keeping-",
        "u-turn-",
    ),
}

# The pip package providing a top-level module, where it is not the module's own name.
PIP_PACKAGES = {
    "highway_env": "highway-env",
    "Box2D": "gymnasium[box2d]",
    "box2d": "gymnasium[box2d]",
    "pygame": "pygame (or gymnasium[classic-control])",
    "mujoco": "gymnasium[mujoco]",
    "ale_py": "gymnasium[atari]",
    "gymnasium": "gymnasium",
    "numpy": "numpy",
    "cv2": "opencv-python",
    "PIL": "pillow",
    "yaml": "pyyaml",
    "sklearn": "scikit-learn",
    "zenoh": "eclipse-zenoh",
}


# Envs made by the bridge and not yet closed (see _patch_pygame).
OPEN_ENVS = 0


def configure_process():
    """Process-wide settings, once at set-up (after sys.path is final).

    Without a display, SDL (pygame) uses its `offscreen` video driver straight away instead of
    probing for others (and printing errors about them). pygame, when installed, is imported
    here, from one thread: envs import it lazily inside render(), and two threads doing that
    at once can see a half-imported `pygame.surfarray`."""
    import os

    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
        import pygame.surfarray  # noqa: F401
    except ImportError:
        pass


def _patch_pygame():
    """pygame is process-global, and gymnasium's envs call pygame.quit() in close(): in one
    process with several envs, closing one would break the rendering of all the others (a
    CarRacing step then fails with "font not initialized"). So pygame.quit() is deferred while
    any env made by the bridge is open."""
    pygame = sys.modules.get("pygame")
    if pygame is None or getattr(pygame.quit, "_wmrun_deferred", False):
        return
    real_quit = pygame.quit

    def quit():
        if OPEN_ENVS <= 0:
            real_quit()

    quit._wmrun_deferred = True
    pygame.quit = quit


def close(env):
    """Closes an env made by make()."""
    global OPEN_ENVS
    OPEN_ENVS -= 1
    env.close()


class BridgeError(Exception):
    """An error whose message says everything: shown without a traceback."""


def add_site_dir(path):
    """Adds a site-packages directory (and its .pth files) at the front of sys.path."""
    import site

    before = list(sys.path)
    site.addsitedir(path)
    added = [p for p in sys.path if p not in before]
    sys.path[:] = added + before
    return added


def add_paths(paths):
    """Puts extra directories at the front of sys.path (the `sys_path` config key)."""
    for p in reversed(paths):
        if p in sys.path:
            sys.path.remove(p)
        sys.path.insert(0, p)


def _pip_hint(name):
    top = name.split(".")[0]
    package = PIP_PACKAGES.get(top)
    if package is None:
        return (
            f"Python module `{top}` is missing; install the package that provides it "
            f"(often `pip install {top}`) into {WHERE}."
        )
    return f"Python module `{top}` is missing: install it with `pip install \"{package}\"` into {WHERE}."


def _missing_module(exc):
    """The name of the first missing module in the exception's chain, if any."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, ModuleNotFoundError) and exc.name:
            return exc.name
        exc = exc.__cause__ or exc.__context__
    return None


def _import(module):
    try:
        __import__(module)
    except ModuleNotFoundError as e:
        if e.name and e.name.split(".")[0] == module.split(".")[0]:
            raise BridgeError(_pip_hint(e.name)) from None
        raise


def _close_matches(env_id):
    import gymnasium

    ids = sorted(str(k) for k in gymnasium.envs.registry.keys())
    close = difflib.get_close_matches(env_id, ids, n=8, cutoff=0.6)
    lower = {i.lower(): i for i in ids}
    if not close:
        close = difflib.get_close_matches(env_id.lower(), list(lower), n=8, cutoff=0.6)
        close = [lower[c] for c in close]
    return close


def _render_modes(name):
    """The render modes an id's env class declares (without making it)."""
    import gymnasium
    from gymnasium.envs.registration import load_env_creator

    spec = gymnasium.envs.registry[name]
    creator = spec.entry_point if callable(spec.entry_point) else load_env_creator(spec.entry_point)
    return list((getattr(creator, "metadata", None) or {}).get("render_modes", []))


def make(env_id, kwargs, config, render):
    """gymnasium.make with wmrun's diagnostics, then highway-env's configure + reset."""
    _import("gymnasium")
    import gymnasium

    name = env_id.split(":")[-1]
    if ":" not in env_id and name not in gymnasium.envs.registry:
        for module, prefixes in AUTO_IMPORTS.items():
            if name.startswith(prefixes):
                _import(module)
    if ":" in env_id:
        _import(env_id.split(":")[0])
    if name not in gymnasium.envs.registry:
        matches = _close_matches(name)
        hint = f" Close matches: {', '.join(matches)}." if matches else ""
        known = len(gymnasium.envs.registry)
        raise BridgeError(
            f"unknown gymnasium id `{name}` (gymnasium {gymnasium.__version__} knows {known} ids).{hint}"
            f" Ids of other packages need the package installed into {WHERE}, and an id of your"
            f" own module can be written `module:Id-v0` (the module is imported first; put its"
            f" directory in the `sys_path` config key)."
        )
    kwargs = dict(kwargs)
    if render and "render_mode" not in kwargs and "rgb_array" in _render_modes(name):
        kwargs["render_mode"] = "rgb_array"
    global OPEN_ENVS
    env = gymnasium.make(env_id, **kwargs)
    OPEN_ENVS += 1
    _patch_pygame()
    if config:
        unwrapped = env.unwrapped
        if not hasattr(unwrapped, "configure"):
            close(env)
            raise BridgeError(
                f"the `config` table is for highway-env style envs, but `{name}` "
                f"({type(unwrapped).__name__}) has no configure() method; pass constructor "
                f"arguments in `kwargs` instead"
            )
        unwrapped.configure(_tuples(config))
    return env


def _tuples(v):
    """TOML has no tuples, and highway-env wants shapes and ranges as tuples (it writes
    `(stack_size,) + observation_shape`): lists of numbers become tuples; other lists (of
    names, of tables) stay lists."""
    if isinstance(v, dict):
        return {k: _tuples(x) for k, x in v.items()}
    if isinstance(v, list):
        items = [_tuples(x) for x in v]
        if items and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in items):
            return tuple(items)
        return items
    return v


def _bound(v):
    v = float(v)
    if math.isfinite(v):
        return v
    return "inf" if v > 0 else "-inf"


def describe(space):
    """A JSON-able description of a gymnasium space, or BridgeError naming the space."""
    from gymnasium import spaces

    if isinstance(space, spaces.Box):
        return {
            "kind": "box",
            "shape": [int(s) for s in space.shape],
            "dtype": space.dtype.name,
            "low": [_bound(v) for v in space.low.ravel()],
            "high": [_bound(v) for v in space.high.ravel()],
        }
    if isinstance(space, spaces.Discrete):
        return {"kind": "discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiDiscrete):
        return {
            "kind": "multi_discrete",
            "shape": [int(s) for s in space.nvec.shape],
            "dtype": space.dtype.name,
            "nvec": [int(v) for v in space.nvec.ravel()],
            "start": [int(v) for v in space.start.ravel()],
        }
    if isinstance(space, spaces.Dict):
        items = sorted(space.spaces.items(), key=lambda kv: str(kv[0]))
        return {"kind": "dict", "keys": [str(k) for k, _ in items], "items": [describe(s) for _, s in items]}
    if isinstance(space, spaces.Tuple):
        return {"kind": "tuple", "items": [describe(s) for s in space.spaces]}
    raise BridgeError(
        f"{type(space).__name__} space {space!r} is not supported: the bridge handles Box, "
        f"Discrete, MultiDiscrete, and Dict or Tuple spaces of these"
    )


def describe_json(space):
    """describe(), as a JSON string."""
    return json.dumps(describe(space))


def spec_info(env):
    """Time limit, metadata and versions of a made env, as a JSON string."""
    import gymnasium

    spec = env.spec
    meta = {}
    for k, v in dict(getattr(env, "metadata", {}) or {}).items():
        j = _jsonable(v, 2)
        if j is not _SKIP:
            meta[str(k)] = j
    return json.dumps(
        {
            "max_episode_steps": getattr(spec, "max_episode_steps", None),
            "metadata": meta,
            "gymnasium": gymnasium.__version__,
            "python": sys.version.split()[0],
            "where": WHERE,
        }
    )


_SKIP = object()


def _jsonable(v, depth):
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, int):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    np = sys.modules.get("numpy")
    if np is not None:
        if isinstance(v, np.bool_):
            return bool(v)
        if isinstance(v, np.integer):
            return int(v)
        if isinstance(v, np.floating):
            f = float(v)
            return f if math.isfinite(f) else None
        if isinstance(v, np.ndarray):
            if v.size > 1024:
                return _SKIP
            return _jsonable(v.tolist(), depth)
    if depth <= 0:
        return _SKIP
    if isinstance(v, (list, tuple)):
        out = [_jsonable(x, depth - 1) for x in v]
        return [None if x is _SKIP else x for x in out]
    if isinstance(v, dict):
        out = {}
        for k, x in v.items():
            j = _jsonable(x, depth - 1)
            if j is not _SKIP:
                out[str(k)] = j
        return out
    return _SKIP


def info_json(info):
    """An info dict as a JSON object string: JSON-like values kept, others left out."""
    out = _jsonable(dict(info), 4)
    return json.dumps(out if isinstance(out, dict) else {})


def options_from_json(text):
    """reset() options from JSON."""
    return json.loads(text)


def format_error(exc, what, tb=None):
    """The text of a Python exception for a wmrun error: the traceback, then a hint."""
    if isinstance(exc, BridgeError):
        return str(exc)
    if tb is not None and exc.__traceback__ is None:
        exc.__traceback__ = tb
    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)).rstrip()
    missing = _missing_module(exc)
    hint = f"\n{_pip_hint(missing)}" if missing else ""
    return f"Python raised an exception in {what}:\n{text}{hint}"

"""Rollout datasets that ``wmrun collect`` (and a run's pretraining) write, read in numpy.

A dataset is a directory of ``chunk-NNNNNN.safetensors`` files (the format is in
``core/src/dataset.rs`` and docs/USAGE.md). Each chunk holds whole episodes one after
another::

    observations     [sum(len + 1), *obs_shape]   each episode's observations, its final one included
    actions          [sum(len), *action_shape]
    rewards          [sum(len)] float32
    terminated       [sum(len)] uint8, 1 on the last step of a terminated episode
    episode_lengths  [episodes] int64

with the spaces and the env in its metadata. ``load_dataset(dir)`` joins the chunks in order::

    data = wmrun.load_dataset("runs/data")
    len(data)                  # episodes
    ep = data.episode(0)       # {"observations": [n+1, ...], "actions": [n, ...], ...}
    obs, actions, rewards, next_obs, terminated = data.transitions()
"""

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "wmrun-dataset-v2"
_CHUNK = re.compile(r"^chunk-(\d+)\.(safetensors|wmd)$")


@dataclass
class Dataset:
    """The episodes of a dataset directory, as concatenated numpy arrays."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    episode_lengths: np.ndarray
    observation_space: dict
    action_space: dict
    env: str

    def __post_init__(self):
        lengths = self.episode_lengths.astype(np.int64)
        self._steps = np.concatenate([[0], np.cumsum(lengths)])
        self._obs = np.concatenate([[0], np.cumsum(lengths + 1)])

    def __len__(self):
        return len(self.episode_lengths)

    def episode(self, i):
        """Episode ``i`` as a dict of arrays (``observations`` has one row more than the rest)."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"episode {i} of a dataset of {len(self)}")
        i %= len(self)
        s, e = self._steps[i], self._steps[i + 1]
        return {
            "observations": self.observations[self._obs[i] : self._obs[i + 1]],
            "actions": self.actions[s:e],
            "rewards": self.rewards[s:e],
            "terminated": self.terminated[s:e],
        }

    def episodes(self):
        """Every episode in order, as :meth:`episode` gives it."""
        return (self.episode(i) for i in range(len(self)))

    def transitions(self):
        """``(obs, actions, rewards, next_obs, terminated)`` of every step, one row per step."""
        # Step k of episode i is observation row k + i (each episode adds its final observation).
        episode_of_step = np.repeat(np.arange(len(self)), self.episode_lengths)
        rows = np.arange(int(self._steps[-1])) + episode_of_step
        return (
            self.observations[rows],
            self.actions,
            self.rewards,
            self.observations[rows + 1],
            self.terminated,
        )


def _chunk_header(path, safe_open):
    with safe_open(str(path), framework="numpy") as f:
        meta = f.metadata() or {}
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path} is not a wmrun dataset chunk (format {meta.get('format')!r}, not {FORMAT!r})")
        return json.loads(meta["header"]), {k: f.get_tensor(k) for k in f.keys()}


def load_dataset(path):
    """Reads a dataset directory (or one chunk file) into a :class:`Dataset`.

    Chunks of the first format (``.wmd``) are refused with the command that converts them;
    a chunk whose arrays disagree with its header is refused naming the file.
    """
    from safetensors import safe_open

    path = Path(path)
    if path.is_file():
        chunks = [path]
    elif path.is_dir():
        found = [(int(m.group(1)), p) for p in path.iterdir() if (m := _CHUNK.match(p.name))]
        chunks = [p for _, p in sorted(found)]
    else:
        raise FileNotFoundError(f"no dataset at {path}")
    if not chunks:
        raise ValueError(f"{path} holds no chunk files; record some with `wmrun collect`")
    old = [p for p in chunks if p.suffix == ".wmd"]
    if old:
        where = path if path.is_dir() else path.parent
        raise ValueError(
            f"{old[0]} is a dataset chunk of wmrun's first format: rewrite the dataset as "
            f"safetensors with `wmrun upgrade-dataset {where}`"
        )
    parts = {k: [] for k in ["observations", "actions", "rewards", "terminated", "episode_lengths"]}
    first = None
    for p in chunks:
        header, arrays = _chunk_header(p, safe_open)
        if first is None:
            first = header
        elif (header["observation_space"], header["action_space"]) != (
            first["observation_space"],
            first["action_space"],
        ):
            raise ValueError(f"{p} holds data of other spaces than {chunks[0]}")
        lengths = np.asarray(header["episode_lengths"], dtype=np.int64)
        steps = int(lengths.sum())
        expect = {
            "observations": steps + len(lengths),
            "actions": steps,
            "rewards": steps,
            "terminated": steps,
            "episode_lengths": len(lengths),
        }
        for k, rows in expect.items():
            a = arrays.get(k)
            if a is None or a.shape[0] != rows:
                got = None if a is None else a.shape
                raise ValueError(f"{p}: tensor {k!r} is {got}, its header describes {rows} rows")
            parts[k].append(a)
        if not np.array_equal(arrays["episode_lengths"], lengths):
            raise ValueError(f"{p}: episode_lengths disagree with its header")
    return Dataset(
        **{k: np.concatenate(v) for k, v in parts.items()},
        observation_space=first["observation_space"],
        action_space=first["action_space"],
        env=first["env"],
    )

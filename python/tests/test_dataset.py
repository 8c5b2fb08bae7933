"""Datasets that `wmrun collect` writes, read back in Python with `wmrun.load_dataset`.

Needs the `wmrun` binary ($WMRUN_BIN, else target/debug or target/release of this checkout).
"""

import json
import struct

import numpy as np
import pytest

import wmrun
from test_export import run


def test_a_collected_dataset_loads_with_numpy(tmp_path):
    out = tmp_path / "data"
    run(
        "collect", "--env", "reach", "--episodes", "7", "--num-envs", "3", "--chunk-episodes", "2",
        "--set", "env.max_steps=30", "--out", str(out), "--seed", "4",
    )
    chunks = sorted(p.name for p in out.iterdir())
    assert chunks[0] == "chunk-000000.safetensors" and len(chunks) >= 4, chunks
    data = wmrun.load_dataset(out)
    assert len(data) == 7 and data.env == "reach"
    assert data.observations.dtype == np.float32 and data.observations.shape[1:] == (4,)
    assert data.actions.shape == (int(data.episode_lengths.sum()), 2)
    assert data.observations.shape[0] == data.actions.shape[0] + 7
    for ep in data.episodes():
        n = len(ep["rewards"])
        assert 1 <= n <= 30 and ep["observations"].shape == (n + 1, 4)
        # Only an episode's last step may end it; an episode that did not terminate ran to its limit.
        assert not ep["terminated"][:-1].any()
        assert ep["terminated"][-1] == 1 or n == 30
        assert np.all(np.abs(ep["observations"]) <= 1.0)
    obs, actions, rewards, next_obs, terminated = data.transitions()
    ep = data.episode(1)
    k = len(data.episode(0)["rewards"])
    np.testing.assert_array_equal(obs[k : k + 3], ep["observations"][:3])
    np.testing.assert_array_equal(next_obs[k : k + 3], ep["observations"][1:4])
    np.testing.assert_array_equal(rewards[k : k + 3], ep["rewards"][:3])
    # One chunk alone reads too.
    assert len(wmrun.load_dataset(out / "chunk-000000.safetensors")) == 2


def legacy_chunk(path, obs_list, act_list, rew_list, term_list):
    """A chunk of the first format, byte for byte as wmrun wrote it (core/src/dataset.rs)."""
    header = {
        "observation_space": {"type": "box", "shape": [3], "dtype": "f32", "low": -5.0, "high": 5.0},
        "action_space": {"type": "discrete", "n": 4},
        "episode_lengths": [len(r) for r in rew_list],
        "env": "legacy",
    }
    body = json.dumps(header).encode()
    parts = [b"WMRUNDS1", struct.pack("<I", len(body)), body]
    for o, a, r, t in zip(obs_list, act_list, rew_list, term_list):
        parts += [o.astype("<f4").tobytes(), a.astype("<i8").tobytes(), r.astype("<f4").tobytes(), t.astype("u1").tobytes()]
    path.write_bytes(b"".join(parts))


def test_old_chunks_are_refused_with_the_command_that_upgrades_them(tmp_path):
    rng = np.random.default_rng(0)
    eps = []
    for n in [4, 6]:
        eps.append((
            rng.uniform(-5, 5, (n + 1, 3)).astype(np.float32),
            rng.integers(0, 4, n),
            rng.standard_normal(n).astype(np.float32),
            np.array([0] * (n - 1) + [1], dtype=np.uint8),
        ))
    d = tmp_path / "old"
    d.mkdir()
    legacy_chunk(d / "chunk-000000.wmd", *map(list, zip(*eps)))
    with pytest.raises(ValueError, match=f"wmrun upgrade-dataset {d}"):
        wmrun.load_dataset(d)
    run("upgrade-dataset", str(d))
    assert [p.name for p in d.iterdir()] == ["chunk-000000.safetensors"]
    data = wmrun.load_dataset(d)
    assert data.env == "legacy" and list(data.episode_lengths) == [4, 6]
    for (o, a, r, t), ep in zip(eps, data.episodes()):
        np.testing.assert_array_equal(ep["observations"], o)
        np.testing.assert_array_equal(ep["actions"], a)
        np.testing.assert_array_equal(ep["rewards"], r)
        np.testing.assert_array_equal(ep["terminated"], t)


def test_a_chunk_that_is_not_a_dataset_is_refused(tmp_path):
    from safetensors.numpy import save_file

    save_file({"x": np.zeros(3, np.float32)}, str(tmp_path / "chunk-000000.safetensors"))
    with pytest.raises(ValueError, match="not a wmrun dataset chunk"):
        wmrun.load_dataset(tmp_path)
    with pytest.raises(FileNotFoundError):
        wmrun.load_dataset(tmp_path / "missing")

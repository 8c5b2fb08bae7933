"""`wmrun export` read back in Python: `wmrun.load_agent` must choose the same actions as
the Rust agent on the same observations (the export's trace), with the same log-probabilities,
for a world-model agent on carracing frames (discrete actions) and a vector agent on reach
(continuous: the squashed Gaussian and the Beta head).

Needs the `wmrun` binary: $WMRUN_BIN, else target/debug/wmrun or target/release/wmrun of this
checkout (bash .ci/test builds it before the Python tests).
"""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

import wmrun

# safetensors is imported where it is used: the stable-baselines3 venv collects this file too.


def load_file(path):
    from safetensors.numpy import load_file as load

    return load(path)

REPO = Path(__file__).resolve().parents[2]


def wmrun_bin():
    if os.environ.get("WMRUN_BIN"):
        return os.environ["WMRUN_BIN"]
    for profile in ["debug", "release"]:
        p = REPO / "target" / profile / "wmrun"
        if p.exists():
            return str(p)
    raise AssertionError("no wmrun binary: build it with `cargo build` or set WMRUN_BIN")


def run(*args):
    out = subprocess.run([wmrun_bin(), *args], capture_output=True, text=True)
    assert out.returncode == 0, f"wmrun {' '.join(args)} failed:\n{out.stdout}\n{out.stderr}"
    return out.stdout


def train_and_export(tmp_path, train_args, steps):
    run(
        *train_args,
        "--set", f'run.out_dir="{tmp_path}"',
        "--set", 'run.name="r"',
        "--set", "run.progress=false",
        "--set", "eval.every=0",
    )
    out = tmp_path / "exported"
    run("export", str(tmp_path / "r"), str(out), "--trace-steps", str(steps))
    return out


def replay(out):
    """The exported agent on the trace's observations, resetting where episodes began."""
    agent = wmrun.load_agent(str(out))
    trace = load_file(str(out / "trace.safetensors"))
    chosen, log_probs = [], []
    for obs, first in zip(trace["observations"], trace["first"]):
        if first:
            agent.reset()
        chosen.append(agent.act(obs))
        log_probs.append(agent.last_log_prob)
    # The log-probability of each chosen action depends on every output of the network, so
    # it checks the whole forward pass, not only which action won.
    np.testing.assert_allclose(np.asarray(log_probs), trace["log_probs"], atol=1e-4)
    assert np.ptp(trace["log_probs"]) > 1e-3, "a trace whose log-probabilities never change checks little"
    return np.asarray(chosen), trace["actions"]


def headers(path):
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        return f.metadata(), list(f.keys())


# `z_h` steps the LSTM for the features, `z_h_prev` reads the state before the step.
@pytest.mark.parametrize("features", ["z_h", "z_h_prev"])
def test_world_model_agent_chooses_the_rust_actions(tmp_path, features):
    out = train_and_export(
        tmp_path,
        [
            "--env", "carracing", "--policy", "ppo-latent", "--preset", "discrete",
            "--set", f'world_model.features="{features}"',
            "--set", "pretrain.episodes=2", "--set", "pretrain.vae_epochs=1",
            "--set", "pretrain.rnn_epochs=1", "--set", "run.total_steps=512",
            "--set", "run.num_envs=2", "--set", "run.rollout_steps=128", "--set", "env.max_steps=60",
        ],
        steps=150,
    )
    spec = json.loads((out / "agent.json").read_text())
    assert spec["format"] == "wmrun-agent-v1"
    assert spec["policy"]["name"] == "ppo-latent" and spec["world_model"]["name"] == "vae-mdnrnn"
    meta, keys = headers(out / "policy.safetensors")
    assert meta["format"] == "wmrun-export-v1" and meta["plugin"] == "ppo-latent"
    assert json.loads(meta["architecture"])["head"]["type"] == "categorical"
    # Weights only: no critic, no optimiser state, no fake metadata tensors.
    assert not any(k.startswith(("critic", "adam", "meta")) for k in keys), keys
    meta, keys = headers(out / "world_model.safetensors")
    assert json.loads(meta["architecture"])["features"] == features
    assert meta["plugin"] == "vae-mdnrnn" and not any("dec" in k or "opt" in k for k in keys), keys

    chosen, wanted = replay(out)
    first = load_file(str(out / "trace.safetensors"))["first"]
    assert first.sum() >= 2, "the trace should cross an episode boundary (max_steps 60)"
    assert chosen.dtype == np.int64
    mismatched = np.flatnonzero(chosen != wanted)
    assert mismatched.size == 0, f"actions differ at steps {mismatched[:10]}: {chosen[mismatched[:10]]} vs {wanted[mismatched[:10]]}"

    # The trace's first episode is the very one `wmrun eval` plays on the trace's seed (the
    # agent acts on the same padded batch, so its actions round the same way).
    trace = load_file(str(out / "trace.safetensors"))
    second = int(np.flatnonzero(trace["first"])[1])
    report = tmp_path / "eval1.json"
    run("eval", str(tmp_path / "r"), "--episodes", "1", "--json", str(report))
    played = json.loads(report.read_text())
    assert played["seed"] == 1_000_000 and played["lengths"] == [second]
    traced = float(trace["rewards"][:second].astype(np.float64).sum())
    assert abs(played["returns"][0] - traced) < 1e-2, (played["returns"][0], traced)


@pytest.mark.parametrize(
    "head, setting",
    [("gaussian", "policy.normalize_inputs=true"), ("beta", 'policy.box_head="beta"')],
)
def test_vector_agent_with_a_continuous_head(tmp_path, head, setting):
    out = train_and_export(
        tmp_path,
        [
            "--env", "reach", "--policy", "ppo-latent",
            "--set", "run.total_steps=2048", "--set", setting,
        ],
        steps=200,
    )
    spec = json.loads((out / "agent.json").read_text())
    assert spec["world_model"] is None
    arch = json.loads(headers(out / "policy.safetensors")[0]["architecture"])
    assert arch["head"]["type"] == head
    chosen, wanted = replay(out)
    assert chosen.shape == wanted.shape and chosen.dtype == np.float32
    np.testing.assert_allclose(chosen, wanted, atol=1e-5)
    assert np.abs(wanted).max() <= 1.0


def test_not_an_export_is_refused(tmp_path):
    (tmp_path / "agent.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a wmrun agent"):
        wmrun.load_agent(str(tmp_path))

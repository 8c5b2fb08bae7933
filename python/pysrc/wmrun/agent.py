"""A trained wmrun agent outside wmrun, in numpy: ``load_agent(directory)`` on what
``wmrun export RUN DIR`` wrote (docs/EXPORT.md).

The files are plain safetensors with the architecture in their metadata header, so this
module is only a reader of them and a forward pass: the world model's encoder and LSTM step
(``vae-mdnrnn``) and the policy's actor (``ppo-latent``, ``ppo-pixels``). It needs numpy and
the ``safetensors`` package, nothing of wmrun's native code.

    agent = wmrun.load_agent("exported/")
    obs, _ = env.reset(seed=1)
    agent.reset()
    action = agent.act(obs)              # one observation -> one action
    actions = agent.act(batch_of_obs)    # [B, ...] -> [B, ...] (then reset(batch=B) first)

``act`` is the deterministic policy (the Gaussian's squashed mean, the categorical's
argmax), as ``wmrun eval`` drives; ``last_log_prob`` is then the log-probability of what it
chose under the policy's distribution. The agent's recurrent state moves on with every call,
so call ``reset()`` at every episode's start.
"""

import json
import math
import os

import numpy as np

__all__ = ["Agent", "load_agent", "EXPORT_FORMAT", "AGENT_FORMAT"]

EXPORT_FORMAT = "wmrun-export-v1"
AGENT_FORMAT = "wmrun-agent-v1"


def _read(path):
    """The tensors of an export file and its architecture (from the metadata header)."""
    from safetensors import safe_open

    with safe_open(path, framework="numpy") as f:
        meta = f.metadata() or {}
        if meta.get("format") != EXPORT_FORMAT:
            raise ValueError(
                f"{path} is not a wmrun export (its metadata format is {meta.get('format')!r}, "
                f"expected {EXPORT_FORMAT!r}); make one with `wmrun export RUN DIR`"
            )
        tensors = {k: f.get_tensor(k).astype(np.float32) for k in f.keys()}
    return tensors, json.loads(meta["architecture"]), meta.get("plugin", "")


def _conv2d(x, w, b, stride):
    """``x [B, C, H, W]`` with ``w [O, C, k, k]``, no padding."""
    bsz, c, h, wd = x.shape
    k = w.shape[2]
    ho, wo = (h - k) // stride + 1, (wd - k) // stride + 1
    s = x.strides
    patches = np.lib.stride_tricks.as_strided(
        x, shape=(bsz, c, k, k, ho, wo), strides=(s[0], s[1], s[2], s[3], s[2] * stride, s[3] * stride)
    )
    out = np.einsum("bcijhw,ocij->bohw", patches, w, optimize=True)
    return out + b[None, :, None, None]


def _dense(x, t, name):
    return x @ t[f"{name}.weight"].T + t[f"{name}.bias"]


def _activate(x, activation):
    if activation == "relu":
        return np.maximum(x, 0.0)
    if activation == "tanh":
        return np.tanh(x)
    raise ValueError(f"unknown activation {activation!r}")


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


class _WorldModel:
    """vae-mdnrnn: the encoder to the posterior mean, the LSTM and the mixture head."""

    def __init__(self, path):
        self.t, self.arch, plugin = _read(path)
        if plugin != "vae-mdnrnn":
            raise ValueError(f"{path} holds a {plugin!r} world model; this reader knows vae-mdnrnn")
        a = self.arch
        self.hidden = a["hidden"]
        self.latent = a["latent_dim"]
        enc = a["action_encoding"]
        self.action_width = enc["n"] if enc["type"] == "one_hot" else enc["width"]

    def initial_state(self, batch):
        h, w = self.hidden, self.action_width
        return np.zeros((batch, 2 * h + w), dtype=np.float32)

    def encode(self, obs):
        """``u8`` frames ``[B, ...frame shape]`` to latents ``[B, L]``."""
        f = self.arch["frame"]
        x = obs.astype(np.float32) * np.float32(f["scale"])
        if not f["channels_first"]:
            x = x.transpose(0, 3, 1, 2)
        x = np.ascontiguousarray(x)
        e = self.arch["encoder"]
        for name in e["convolutions"]:
            x = np.maximum(_conv2d(x, self.t[f"{name}.weight"], self.t[f"{name}.bias"], e["stride"]), 0.0)
            x = np.ascontiguousarray(x, dtype=np.float32)
        return _dense(x.reshape(x.shape[0], -1), self.t, e["mean"])

    def _lstm(self, x, h, c):
        l = self.arch["lstm"]
        gates = x @ self.t[l["w_ih"]].T + h @ self.t[l["w_hh"]].T + self.t[l["bias"]]
        i, f, g, o = np.split(gates, 4, axis=1)
        c2 = _sigmoid(f) * c + _sigmoid(i) * np.tanh(g)
        return _sigmoid(o) * np.tanh(c2), c2

    def _split(self, state):
        h = self.hidden
        return state[:, :h], state[:, h : 2 * h], state[:, 2 * h :]

    def _zhat(self, h):
        k, lat = self.arch["head"]["mixtures"], self.latent
        y = _dense(h, self.t, self.arch["head"]["layer"])
        logits = y[:, :k]
        pi = np.exp(logits - logits.max(axis=1, keepdims=True))
        pi = pi / pi.sum(axis=1, keepdims=True)
        mu = y[:, k : k + k * lat].reshape(-1, k, lat)
        return (mu * pi[:, :, None]).sum(axis=1)

    def features(self, z, state):
        h, c, a_prev = self._split(state)
        kind = self.arch["features"]
        if kind == "z_h_prev":
            return np.concatenate([z, h], axis=1)
        h2, _ = self._lstm(np.concatenate([z, a_prev], axis=1), h, c)
        parts = {"z_zhat": [z, None], "z_h": [z, h2], "z_h_zhat": [z, h2, None]}[kind]
        return np.concatenate([p if p is not None else self._zhat(h2) for p in parts], axis=1)

    def encode_actions(self, actions):
        enc = self.arch["action_encoding"]
        if enc["type"] == "one_hot":
            a = np.asarray(actions, dtype=np.int64).reshape(-1) - enc["start"]
            out = np.zeros((a.shape[0], enc["n"]), dtype=np.float32)
            out[np.arange(a.shape[0]), a] = 1.0
            return out
        return np.asarray(actions, dtype=np.float32).reshape(-1, enc["width"])

    def step(self, state, z, actions):
        h, c, _ = self._split(state)
        a = self.encode_actions(actions)
        h2, c2 = self._lstm(np.concatenate([z, a], axis=1), h, c)
        return np.concatenate([h2, c2, a], axis=1).astype(np.float32)


class _Policy:
    """ppo-latent / ppo-pixels: the actor and its action head."""

    def __init__(self, path):
        self.t, self.arch, _ = _read(path)

    def act(self, x):
        a = self.arch
        t = self.t
        if a["trunk"] is not None:
            # ppo-pixels: u8 [B, H, W, C] frames in [0, 1], channels first for the convolutions.
            h = np.ascontiguousarray(x.astype(np.float32) / np.float32(255.0)).transpose(0, 3, 1, 2)
            h = np.ascontiguousarray(h)
            for name, stride in zip(a["trunk"]["convolutions"], a["trunk"]["strides"]):
                h = np.maximum(_conv2d(h, t[f"{name}.weight"], t[f"{name}.bias"], stride), 0.0)
                h = np.ascontiguousarray(h, dtype=np.float32)
            h = h.reshape(h.shape[0], -1)
            for name in a["trunk"]["layers"]:
                h = _activate(_dense(h, t, name), a["activation"])
        else:
            h = np.asarray(x, dtype=np.float32).reshape(x.shape[0], -1)
            n = a["input_normalization"]
            if n is not None:
                h = np.clip((h - t[n["mean"]]) * t[n["scale"]], -n["clip"], n["clip"])
        for name in a["actor"][:-1]:
            h = _activate(_dense(h, t, name), a["activation"])
        out = _dense(h, t, a["actor"][-1])
        return self._choose(out)

    def _choose(self, out):
        """The deterministic actions of actor outputs ``out`` and their log-probabilities."""
        head = self.arch["head"]
        b = out.shape[0]
        if head["type"] == "categorical":
            picks, logp, at = [], np.zeros(b, dtype=np.float64), 0
            for size, start in zip(head["sizes"], head["starts"]):
                logits = out[:, at : at + size].astype(np.float64)
                k = np.argmax(logits, axis=1)
                m = logits.max(axis=1, keepdims=True)
                log_softmax = logits - m - np.log(np.exp(logits - m).sum(axis=1, keepdims=True))
                logp += log_softmax[np.arange(b), k]
                picks.append(k + start)
                at += size
            acts = np.stack(picks, axis=1).astype(np.int64)
            return acts.reshape((b, *head["shape"])), logp
        if head["type"] == "beta":
            return self._beta_act(out, head)
        mu = out.astype(np.float32)
        acts = mu.copy()
        for j, sq in enumerate(head["squash"]):
            if sq is not None:
                c, s = sq
                acts[:, j] = np.clip(c + s * np.tanh(mu[:, j]), c - s, c + s)
        return acts.reshape((b, *head["shape"])), self._gaussian_log_prob(mu, acts.reshape(b, -1))

    @staticmethod
    def _beta_act(out, head):
        """As wmrun's Beta head: concentrations 1 + softplus of the actor's two halves, the
        action the scaled mean; its log-probability that of the action kept 1e-6 inside the
        bounds."""
        b, n = out.shape[0], len(head["bounds"])
        raw = out.astype(np.float32)

        def conc(r):
            return (1.0 + np.maximum(r, 0.0) + np.log1p(np.exp(-np.abs(r)))).astype(np.float32)

        alpha, beta = conc(raw[:, :n]), conc(raw[:, n : 2 * n])
        acts = np.empty((b, n), dtype=np.float32)
        logp = np.zeros(b, dtype=np.float64)
        for j, (lo, w) in enumerate(head["bounds"]):
            lo, w = np.float32(lo), np.float32(w)
            acts[:, j] = np.clip(lo + w * (alpha[:, j] / (alpha[:, j] + beta[:, j])), lo, lo + w)
            x = np.clip((acts[:, j].astype(np.float64) - lo) / w, 1e-6, 1.0 - 1e-6)
            a, bb = alpha[:, j].astype(np.float64), beta[:, j].astype(np.float64)
            ln_b = np.array([math.lgamma(p) + math.lgamma(q) - math.lgamma(p + q) for p, q in zip(a, bb)])
            logp += (a - 1.0) * np.log(x) + (bb - 1.0) * np.log1p(-x) - ln_b - np.log(w)
        return acts.reshape((b, *head["shape"])), logp

    def _gaussian_log_prob(self, mu, acts):
        """As wmrun's head: the action's pre-squash value (its tanh clamped 1e-6 inside the
        bounds), under N(mu, exp(log_std)), with the squashing's change of variables."""
        head = self.arch["head"]
        log_std = self.t[head["log_std"]].astype(np.float64)
        mu = mu.astype(np.float64)
        logp = np.zeros(mu.shape[0])
        edge = 1e-6
        for j, sq in enumerate(head["squash"]):
            x = acts[:, j].astype(np.float64)
            if sq is None:
                u, jac = x, 0.0
            else:
                c, s = sq
                y = np.clip((x - c) / s, -1.0 + edge, 1.0 - edge)
                u = 0.5 * np.log((1.0 + y) / (1.0 - y))
                jac = np.log(s) + np.log(1.0 - y * y)
            zz = (u - mu[:, j]) / np.exp(log_std[j])
            logp += -0.5 * zz * zz - 0.5 * np.log(2.0 * np.pi) - log_std[j] - jac
        return logp


class Agent:
    """An exported wmrun agent: ``act(observation) -> action`` on numpy arrays."""

    def __init__(self, directory):
        path = os.path.join(directory, "agent.json")
        with open(path) as f:
            self.spec = json.load(f)
        if self.spec.get("format") != AGENT_FORMAT:
            raise ValueError(f"{path} is not a wmrun agent (format {self.spec.get('format')!r})")
        self.policy = _Policy(os.path.join(directory, self.spec["policy"]["file"]))
        wm = self.spec.get("world_model")
        self.world_model = _WorldModel(os.path.join(directory, wm["file"])) if wm else None
        self.observation_shape = tuple(self.spec["observation_space"]["shape"])
        self.state = None
        self.last_log_prob = None
        self.reset()

    def reset(self, batch=1):
        """Starts new episodes (``batch`` of them, for batched ``act``)."""
        self.state = self.world_model.initial_state(batch) if self.world_model else None

    def act(self, observation):
        """The deterministic action for one observation, or ``[B]`` actions for ``[B, ...]``."""
        obs = np.asarray(observation)
        single = obs.shape == self.observation_shape
        if single:
            obs = obs[None]
        if obs.shape[1:] != self.observation_shape:
            raise ValueError(f"observation of shape {obs.shape}, expected {self.observation_shape} or [B, ...]")
        if self.world_model is None:
            actions, logp = self.policy.act(obs)
        else:
            if self.state.shape[0] != obs.shape[0]:
                raise ValueError(f"{obs.shape[0]} observations for {self.state.shape[0]} episodes: reset(batch=B)")
            z = self.world_model.encode(obs)
            actions, logp = self.policy.act(self.world_model.features(z, self.state))
            self.state = self.world_model.step(self.state, z, actions)
        self.last_log_prob = logp[0] if single else logp
        return actions[0] if single else actions


def load_agent(directory):
    """The agent that ``wmrun export RUN directory`` wrote."""
    return Agent(directory)

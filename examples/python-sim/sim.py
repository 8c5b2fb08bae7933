#!/usr/bin/env python3
"""An external simulator for wmrun: a gymnasium env (CarRacing-v3 by default, highway-env by
option) served over zenoh with the wmrun protocol (docs/PROTOCOL.md). See README.md.

    python sim.py --name car-0                       # lockstep, tcp/127.0.0.1:7447
    python sim.py --name hw --env highway-fast-v0 --listen tcp/127.0.0.1:7448
    python sim.py --name live --mode streaming --rate 50
    python sim.py --name car-0 --zenoh-secret-file secret   # only agents with the secret open it
"""

import argparse
import sys
import threading
import time

import gymnasium as gym
import numpy as np
import zenoh

import wmrun_zenoh as wz


def log(msg):
    print(f"[python-sim] {msg}", file=sys.stderr, flush=True)


def bound(values):
    v = [float(x) for x in np.asarray(values, dtype=np.float64).ravel()]
    v = [x if np.isfinite(x) else ("inf" if x > 0 else "-inf") for x in v]
    return v[0] if all(x == v[0] for x in v) else v


def space_json(space):
    """A gymnasium space in wmrun's spec JSON, and the numpy dtype of its values on the wire."""
    if isinstance(space, gym.spaces.Box):
        wire = {np.dtype(np.uint8): "u8"}.get(space.dtype, "f32" if space.dtype.kind == "f" else "i64")
        dtype = {"u8": np.uint8, "f32": np.float32, "i64": np.int64}[wire]
        return {"type": "box", "shape": list(space.shape), "dtype": wire,
                "low": bound(space.low), "high": bound(space.high)}, dtype
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "discrete", "n": int(space.n), "start": int(space.start)}, np.int64
    if isinstance(space, gym.spaces.MultiDiscrete):
        return {"type": "multi_discrete", "nvec": [int(n) for n in space.nvec.ravel()]}, np.int64
    raise SystemExit(f"unsupported space {space}: use Box, Discrete or MultiDiscrete")


TAKEOVER_AFTER = 10.0  # s: an owner whose token never showed loses the simulator after this idle


class Owner:
    """The agent that drives the simulator, and its session: requests from it must be sealed
    with key and carry a number window has not taken; replies to it are sealed with key."""

    def __init__(self, agent, name, key, token_seen):
        self.id, self.name, self.key, self.token_seen = agent, name, key, token_seen
        self.last_seen = time.monotonic()
        self.window = wz.ReplayWindow()


def busy(o):
    return (f"busy: {o.name} drives this simulator (one agent at a time); start another simulator "
            f"or wait until that agent closes")


def make_env(env_id, render):
    kwargs = {"render_mode": "rgb_array"} if render else {}
    if env_id not in gym.registry:
        import highway_env  # noqa: F401  (registers highway-fast-v0 and friends)
        gym.register_envs(highway_env)
    return gym.make(env_id, **kwargs)


class Sim:
    def __init__(self, args, secret):
        self.args, self.name, self.secret = args, args.name, secret
        self.env = make_env(args.env, render=not args.no_render)
        self.obs_space, self.obs_dtype = space_json(self.env.observation_space)
        self.act_space, self.act_dtype = space_json(self.env.action_space)
        obs, _ = self.env.reset(seed=args.seed)
        render_size = None
        if not args.no_render:
            frame = self.env.render()
            render_size = [int(frame.shape[0]), int(frame.shape[1])]
        deterministic = args.deterministic if args.deterministic is not None else "CarRacing" in args.env
        self.info = {"protocol": wz.VERSION, "mode": args.mode,
                     "rate_hz": args.rate if args.mode == "streaming" else None,
                     "topics": args.mode == "lockstep",  # also takes step/render on call/*
                     "secret": secret is not None,  # only agents that hold the shared secret open it
                     "spec": {"id": args.env, "observation_space": self.obs_space,
                              "action_space": self.act_space, "render_size": render_size,
                              "max_episode_steps": self.env.spec.max_episode_steps,
                              "deterministic": bool(deterministic), "metadata": {}}}
        self.obs = self.wire_obs(obs)
        self.episode, self.running = 0, False
        self.owner = None  # an Owner
        self.live = set()
        self.lock = threading.Lock()
        self.rejected = 0

    def wire_obs(self, obs):
        return np.asarray(obs, dtype=self.obs_dtype).reshape(self.obs_space.get("shape", []))

    def gym_action(self, a):
        want = self.act_space.get("shape", [len(self.act_space["nvec"])] if "nvec" in self.act_space else [])
        if list(a.shape) != list(want):
            raise ValueError(f"action of shape {list(a.shape)}; this simulator wants {want}")
        if self.act_space["type"] == "discrete":
            return int(a.reshape(()))
        return np.array(a, dtype=self.env.action_space.dtype)

    def agent_event(self, sample):
        agent = int(str(sample.key_expr).rsplit("/", 1)[-1], 16)
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.live.add(agent)
                if self.owner and self.owner.id == agent:
                    self.owner.token_seen = True
            else:
                self.live.discard(agent)
                if self.owner and self.owner.id == agent:
                    log(f"{self.owner.name} is gone; free")
                    self.owner = None

    def handle(self, op, payload):
        """The reply to one request (op: the key's last chunk), as State::handle in server.rs."""
        seq, agent = wz.header_ids(payload)
        try:
            kind, sealed, seq, agent, f = wz.decode(payload)
            if wz.OPS.get(op) != kind:
                raise wz.ProtocolError("unexpected", f"a {kind} message sent to key `{op}`")
        except wz.ProtocolError as e:
            self.rejected += 1
            log(f"rejected a {op} request ({e.reason}): {e} [{self.rejected} rejected so far]")
            code = wz.ERRORS["version" if e.reason == "version" else "malformed"]
            return wz.encode("error", seq, agent, code=code, message=str(e))

        def error(name, message, key=None):
            return wz.encode("error", seq, agent, key, code=wz.ERRORS[name], message=message)

        if kind == "spec_request":
            return wz.encode("spec", seq, agent, info=self.info)
        with self.lock:
            if kind == "open":
                return self.open(seq, agent, f, error)
            # Everything else is a request of the owner's session.
            o = self.owner
            if not o:
                return error("not_open", "no agent has opened this simulator: send an open request first")
            if o.id != agent:
                return error("busy", busy(o))
            why = ("not sealed" if not sealed
                   else "its tag is not the session's" if not wz.verify(payload, o.key)
                   else "its request number was used before (a replay)" if not o.window.accept(seq)
                   else None)
            if why:
                self.rejected += 1
                log(f"rejected a {op} request in the name of {o.name} (unauthenticated): {why} "
                    f"[{self.rejected} rejected so far]")
                return error("unauthenticated", f"a {op} request that is not the session's ({why}): "
                                                f"open the simulator first")
            o.last_seen, key = time.monotonic(), o.key
            if kind == "close":
                log(f"{o.name} closed; free")
                self.owner = None
                return wz.encode("ok", seq, agent, key)
            if self.args.mode == "streaming":
                return error("unsupported", f"simulator `{self.name}` streams: subscribe to "
                                            f"{wz.key(self.name, 'stream/obs')} and publish actions, sealed "
                                            f"with this session, on {wz.key(self.name, 'stream/action')}", key)

        def sealed_error(name, message):
            return error(name, message, key)

        try:
            return self.run(kind, seq, agent, key, f, sealed_error)
        except Exception as e:  # the env failed: tell the agent, keep serving
            return sealed_error("env", f"{type(e).__name__}: {e}")

    def open(self, seq, agent, f, error):
        """An Open (under the lock): check the agent's hello, then take it as the owner unless an
        agent holds the simulator (its own id included) and is not gone; as try_open in server.rs."""
        who = f["name"]
        if not wz.check_hello(self.secret, self.name, agent, f["nonce"], f["proof"]):
            self.rejected += 1
            log(f"refused an open from {who} (unauthenticated): its proof was not made with this simulator's "
                f"shared secret [{self.rejected} rejected so far]")
            why = ("requires a shared secret and the open did not prove it" if self.secret
                   else "has no shared secret, but the agent used one")
            return error("unauthenticated", f"simulator `{self.name}` {why}: give the agent the deployment's "
                                            f"secret (env.zenoh_secret_file or {wz.SECRET_ENV})")
        nonce, proof, key = wz.accept(self.secret, self.name, agent, f["nonce"])
        o = self.owner
        if o:
            gone = o.id not in self.live and (o.token_seen or time.monotonic() - o.last_seen > TAKEOVER_AFTER)
            if not gone:
                return error("busy", busy(o))
            log(f"{o.name} left without closing; {who} takes over")
        log(f"driven by {who}")
        self.owner = Owner(agent, who, key, agent in self.live)
        return wz.encode("opened", seq, agent, nonce=nonce, proof=proof)

    def run(self, kind, seq, agent, key, f, error):
        """A request of the session (outside the lock); every reply is sealed with key."""
        if kind == "reset":
            seed = int(f["seed"]) if f["has_seed"] else None
            obs, info = self.env.reset(seed=seed, options=f["options"] or None)
            self.obs, self.running = self.wire_obs(obs), True
            self.episode += 1
            return wz.encode("reset_reply", seq, agent, key, episode=self.episode, obs=self.obs, info=info)
        if kind == "step":
            if f["episode"] != self.episode:
                return error("stale", f"this step is for episode {f['episode']}, episode {self.episode} is current")
            if not self.running:
                return error("needs_reset", "the episode has ended: reset first")
            try:
                action = self.gym_action(f["action"])
            except ValueError as e:
                return error("shape", str(e))
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.obs, self.running = self.wire_obs(obs), not (terminated or truncated)
            return wz.encode("step_reply", seq, agent, key, reward=reward, terminated=terminated,
                             truncated=truncated, obs=self.obs, info=info)
        if kind == "render":
            if self.args.no_render:
                return error("unsupported", "started with --no-render")
            return wz.encode("frame", seq, agent, key, frame=np.asarray(self.env.render(), dtype=np.uint8))
        return error("malformed", f"a {kind} message is not a request")

    def stream(self, session, stop):
        """Streaming mode: step at --rate with the latest action; reset at episode ends."""
        latest = [None]  # (agent, seq, action)

        def on_action(sample):
            payload = sample.payload.to_bytes()
            try:
                kind, sealed, seq, agent, f = wz.decode(payload)
                if kind != "stream_action":
                    raise wz.ProtocolError("unexpected", f"a {kind} message on the action topic")
                a = self.gym_action(f["action"])
                # Only the owner's actions: sealed with its session key, each numbered anew.
                with self.lock:
                    o = self.owner
                    why = ("no agent has opened this simulator" if not o
                           else f"agent {agent:016x} sent it, {o.name} owns the simulator" if o.id != agent
                           else "not sealed" if not sealed
                           else "its tag is not the session's" if not wz.verify(payload, o.key)
                           else "its number was used before (a replay)" if not o.window.accept(seq)
                           else None)
                    if why:
                        raise wz.ProtocolError("unauthenticated", why)
                    o.last_seen = time.monotonic()
                if latest[0] is None or latest[0][0] != agent or seq > latest[0][1]:
                    latest[0] = (agent, seq, a)
            except (wz.ProtocolError, ValueError) as e:
                self.rejected += 1
                log(f"rejected a streamed action: {e} [{self.rejected} rejected so far]")

        sub = session.declare_subscriber(wz.key(self.name, "stream/action"), on_action)
        pub = session.declare_publisher(wz.key(self.name, "stream/obs"), express=True)
        self.episode, step, applied, n = 1, 0, 0, 0
        period, next_t = 1.0 / self.args.rate, time.monotonic()
        while not stop.is_set():
            reward, term, trunc, info = 0.0, False, False, {}
            with self.lock:
                o = self.owner
            # Only the current owner's action is applied (an earlier owner's is forgotten).
            if latest[0] is not None and o and latest[0][0] == o.id:
                _, applied, a = latest[0]
                obs, reward, term, trunc, info = self.env.step(a)
                self.obs, step = self.wire_obs(obs), step + 1
            n += 1
            # Sealed for the owner, if there is one, so that it can tell them from forgeries.
            pub.put(wz.encode("stream_obs", n, o.id if o else 0, o.key if o else None, episode=self.episode,
                              step=step, action_seq=applied, reward=reward, terminated=term, truncated=trunc,
                              obs=self.obs, info=info))
            if term or trunc:
                obs, _ = self.env.reset()
                self.obs, self.episode, step = self.wire_obs(obs), self.episode + 1, 0
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        sub.undeclare()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", required=True, help="the simulator's name (zenoh:<name> in wmrun)")
    p.add_argument("--env", default="CarRacing-v3", help="gymnasium id (highway-fast-v0 etc. for highway-env)")
    p.add_argument("--listen", action="append", help="endpoint to listen on (default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=[], help="endpoint to connect to (a router)")
    p.add_argument("--zenoh-config", help="a zenoh JSON5 config file (endpoints, TLS, access control)")
    p.add_argument("--zenoh-secret-file", metavar="FILE",
                   help=f"the deployment's shared secret (at least 16 bytes): only agents that hold it open "
                        f"this simulator (default: the {wz.SECRET_ENV} variable, else no secret)")
    p.add_argument("--mode", choices=["lockstep", "streaming"], default="lockstep")
    p.add_argument("--rate", type=float, default=50.0, help="streaming: observations per second")
    p.add_argument("--seed", type=int, default=0, help="seed of the first reset")
    p.add_argument("--no-render", action="store_true", help="do not offer render()")
    p.add_argument("--deterministic", type=lambda s: s.lower() in ("1", "true", "yes"), default=None,
                   help="declare same seed => same episode (default: true for CarRacing)")
    args = p.parse_args()
    try:
        secret = wz.resolve_secret(args.zenoh_secret_file)
    except ValueError as e:
        raise SystemExit(f"python-sim: {e}") from None

    if args.zenoh_config:
        conf = zenoh.Config.from_file(args.zenoh_config)
    else:
        conf = zenoh.Config()
        for k, v in [("mode", '"peer"'), ("scouting/multicast/enabled", "false"),
                     ("scouting/gossip/enabled", "false")]:
            conf.insert_json5(k, v)
        args.listen = args.listen or ["tcp/127.0.0.1:7447"]
    if args.listen:
        conf.insert_json5("listen/endpoints", wz.json.dumps(args.listen))
    if args.connect:
        conf.insert_json5("connect/endpoints", wz.json.dumps(args.connect))

    sim = Sim(args, secret)
    session = zenoh.open(conf)
    agents = session.liveliness().declare_subscriber(wz.key(args.name, "agent/*"), sim.agent_event,
                                                     history=True)
    queryable = session.declare_queryable(wz.key(args.name, "*"))
    call_prefix = f"wmrun/{args.name}/call/"

    def on_call(sample):  # paired topics: a request published on call/<op>, answered on answer/<agent>
        payload = sample.payload.to_bytes()
        reply = sim.handle(str(sample.key_expr)[len(call_prefix):], payload)
        agent = wz.header_ids(payload)[1]
        if agent:
            session.put(wz.key(args.name, f"answer/{agent:016x}"), reply, express=True,
                        congestion_control=zenoh.CongestionControl.BLOCK)

    calls = session.declare_subscriber(wz.key(args.name, "call/*"), on_call)
    stop = threading.Event()
    if args.mode == "streaming":
        threading.Thread(target=sim.stream, args=(session, stop), daemon=True).start()
    token = session.liveliness().declare_token(wz.key(args.name, "alive"))
    print(f"simulator `{args.name}` ({args.env}, {args.mode}) on {', '.join(args.listen or ['the configured endpoints'])}",
          flush=True)
    prefix = f"wmrun/{args.name}/"
    try:
        while True:
            query = queryable.recv()
            op = str(query.key_expr)[len(prefix):]
            payload = query.payload.to_bytes() if query.payload is not None else b""
            query.reply(query.key_expr, sim.handle(op, payload))
            query.drop()  # sends the query's final message now, not when it is collected
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        token.undeclare()
        calls.undeclare()
        agents.undeclare()
        session.close()


if __name__ == "__main__":
    main()

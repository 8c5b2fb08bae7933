//! [`Server`]: any wmrun [`Env`] exposed as a simulator on the zenoh network
//! (`wmrun serve --env ENV --name SIM`).
//!
//! In **lockstep** mode one queryable on `wmrun/<sim>/*` answers `spec`, `open`, `reset`,
//! `step`, `render` and `close` requests, in the zenoh thread that delivers them (no hand-off,
//! so a step costs one network round trip plus the env's own time). One agent at a time drives
//! the simulator: `open` by another agent is refused with a "busy" error until the owner closes,
//! or its liveliness token `wmrun/<sim>/agent/<id>` disappears (its process ended), or it sent
//! nothing for [`ServeOptions::takeover_after`] without ever showing a token. `open` is a
//! handshake ([`wm_zenoh::auth`]) that gives the owner a session key; every later request must be
//! sealed with it (and carry a request number not seen before), and every reply to it is
//! sealed, so another peer cannot act as the owner even with its agent id. With a shared
//! secret ([`NetConfig::secret_file`] or `WMRUN_ZENOH_SECRET`) only agents that hold it can
//! open.
//!
//! In **streaming** mode a thread steps the env at [`ServeOptions::rate_hz`], applying the
//! latest action received on `wmrun/<sim>/stream/action` (none before the first: the current
//! observation is republished), publishes every observation on `wmrun/<sim>/stream/obs`, and
//! resets by itself when an episode ends. Streaming has an owner too: an agent opens the
//! simulator with the same handshake, and then only actions sealed with its session key, each
//! numbered above the last one taken, are applied; while it owns the simulator every
//! observation is sealed with that key, so the owner can tell the simulator's from a forgery
//! (anyone connected can still read them: nothing is encrypted).
//!
//! Requests that do not decode are answered with an error, logged and counted
//! ([`Server::rejections`]); the env is always called through an [`EnvGuard`].

use crate::net::{agent_of_key, alive_key, answer_key, call_key, key, stream_action_key, stream_obs_key};
use crate::protocol::{
    Body, ErrorCode, HEADER_LEN, Kind, Limits, Message, Mode, Reason, Rejections, SIM_LABEL, SimInfo, VERSION,
    WireTensor, decode, encode, encode_sealed,
};
use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use wm_core::{Env, EnvGuard, EnvSpec, Error, Info, Result, Tensor};
use wm_zenoh::auth::{Handshake, ReplayWindow, Secret, SessionKey};
use wm_zenoh::session::{NAMESPACE, NetConfig, log, query_parts};
use zenoh::Wait;
use zenoh::query::Query;
use zenoh::sample::{Sample, SampleKind};

/// How to serve an env.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// The simulator's name (one key chunk).
    pub name: String,
    /// Network settings; `listen` defaults to [`crate::net::DEFAULT_ENDPOINT`] when neither
    /// it nor a config file is given.
    pub net: NetConfig,
    /// Lockstep (default) or streaming.
    pub mode: Mode,
    /// Streaming: observations per second.
    pub rate_hz: f64,
    /// Streaming: the seed of the first reset.
    pub seed: Option<u64>,
    /// Decoder limits.
    pub limits: Limits,
    /// An owner that never showed a liveliness token loses the simulator to another agent
    /// after this long without a request.
    pub takeover_after: Duration,
    /// Lockstep: also take `step` and `render` on paired topics (default true; agents then
    /// use them, see [`SimInfo::topics`]). False serves queries only, as older simulators.
    pub topics: bool,
}

impl ServeOptions {
    /// Lockstep serving of `name` with the default loopback endpoint.
    pub fn new(name: &str) -> Self {
        ServeOptions {
            name: name.to_string(),
            net: NetConfig::default(),
            mode: Mode::Lockstep,
            rate_hz: 50.0,
            seed: None,
            limits: Limits::default(),
            takeover_after: Duration::from_secs(10),
            topics: true,
        }
    }
}

struct Owner {
    id: u64,
    name: String,
    last_seen: Instant,
    token_seen: bool,
    /// The session's key: requests and replies are sealed with it.
    key: SessionKey,
    /// The request numbers taken so far.
    window: ReplayWindow,
}

struct State {
    name: String,
    env: EnvGuard<Box<dyn Env>>,
    info: SimInfo,
    obs: Tensor,
    action: Tensor,
    frame: Option<Tensor>,
    owner: Option<Owner>,
    live_agents: HashSet<u64>,
    episode: u64,
    takeover_after: Duration,
    secret: Option<Secret>,
}

/// A served env. Dropping it (or [`Server::stop`]) withdraws the simulator.
pub struct Server {
    name: String,
    endpoints: Vec<String>,
    rejections: Arc<Rejections>,
    topic_requests: Arc<std::sync::atomic::AtomicU64>,
    stop: Arc<AtomicBool>,
    stream: Option<JoinHandle<()>>,
    session: zenoh::Session,
    _parts: Vec<Box<dyn Send + Sync>>,
}

impl std::fmt::Debug for Server {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Server").field("name", &self.name).finish()
    }
}

/// Replies larger than this are sent from a thread of their own rather than the zenoh thread
/// that delivered the request: with one zenoh runtime thread (`net::RUNTIME_DEFAULT`) a reply
/// that does not fit the transmit queue at once would wait for the very thread it blocks.
/// CarRacing's 96x96x3 frames (27.7 kB) stay inline.
const INLINE_REPLY_BYTES: usize = 48 << 10;

fn error_reply(seq: u64, agent: u64, code: ErrorCode, message: String) -> Vec<u8> {
    encode(seq, agent, &Body::Error { code, message })
}

/// The sequence number and agent of a request too broken to decode, if its header is there.
fn header_ids(bytes: &[u8]) -> (u64, u64) {
    if bytes.len() >= HEADER_LEN {
        let seq = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes"));
        let agent = u64::from_le_bytes(bytes[16..24].try_into().expect("8 bytes"));
        (seq, agent)
    } else {
        (0, 0)
    }
}

impl State {
    /// The reply to one request (`op` is the key's last chunk).
    fn handle(&mut self, op: &str, bytes: &[u8], limits: Limits, rejections: &Rejections) -> Vec<u8> {
        let (seq0, agent0) = header_ids(bytes);
        let m = match decode(bytes, limits) {
            Ok(m) => m,
            Err(e) => {
                let n = rejections.count(e.reason());
                log(format!(
                    "simulator `{}` rejected a {op} request ({}): {e} [{n} rejected so far]",
                    self.name,
                    e.reason().name()
                ));
                let code = if e.reason() == Reason::Version {
                    ErrorCode::Version
                } else {
                    ErrorCode::Malformed
                };
                return error_reply(seq0, agent0, code, e.to_string());
            }
        };
        let Message { header, body } = m;
        if Kind::from_op(op) != Some(header.kind) {
            let n = rejections.count(Reason::Unexpected);
            let why = format!("a {:?} message sent to key `{op}`", header.kind);
            log(format!(
                "simulator `{}` rejected a request (unexpected): {why} [{n} rejected so far]",
                self.name
            ));
            return error_reply(header.seq, header.agent, ErrorCode::Malformed, why);
        }
        let (seq, agent) = (header.seq, header.agent);
        let err = |code: ErrorCode, message: String| error_reply(seq, agent, code, message);
        if let Body::SpecRequest = body {
            return encode(seq, agent, &Body::Spec(Box::new(self.info.clone())));
        }
        if let Body::Open { name: who, hello } = body {
            let hs = Handshake {
                secret: self.secret.as_ref(),
                label: SIM_LABEL,
                context: &self.name,
                id: agent,
            };
            if !hs.check_hello(&hello) {
                let n = rejections.count(Reason::Unauthenticated);
                log(format!(
                    "simulator `{}` refused an open from {who} (unauthenticated): its proof was not made with this \
                     simulator's shared secret [{n} rejected so far]",
                    self.name
                ));
                return err(
                    ErrorCode::Unauthenticated,
                    wm_zenoh::auth::refusal(
                        self.secret.as_ref(),
                        &format!("simulator `{}`", self.name),
                        "agent",
                        "env.zenoh_secret_file",
                    ),
                );
            }
            let (accept, key) = hs.accept(&hello);
            return match self.try_open(agent, who, key) {
                Ok(()) => encode(seq, agent, &Body::Opened { accept }),
                Err(m) => err(ErrorCode::Busy, m),
            };
        }
        // Everything else is a request of the owner's session.
        let owner = match &mut self.owner {
            None => {
                return err(
                    ErrorCode::NotOpen,
                    "no agent has opened this simulator: send an open request first".into(),
                );
            }
            Some(o) if o.id != agent => return err(ErrorCode::Busy, busy_message(o)),
            Some(o) => o,
        };
        let unauthentic = if !header.sealed {
            Some("not sealed")
        } else if owner.key.open(bytes).is_none() {
            Some("its tag is not the session's")
        } else if !owner.window.accept(seq) {
            Some("its request number was used before (a replay)")
        } else {
            None
        };
        if let Some(why) = unauthentic {
            let n = rejections.count(Reason::Unauthenticated);
            log(format!(
                "simulator `{}` rejected a {op} request in the name of {} (unauthenticated): {why} [{n} rejected so \
                 far]",
                self.name, owner.name
            ));
            return err(
                ErrorCode::Unauthenticated,
                format!("a {op} request that is not the session's ({why}): open the simulator first"),
            );
        }
        owner.last_seen = Instant::now();
        let key = owner.key.clone();
        let sealed = |body: &Body<'_>| encode_sealed(seq, agent, body, Some(&key));
        let err = |code: ErrorCode, message: String| sealed(&Body::Error { code, message });
        let env_err = |e: Error| err(ErrorCode::of_error(&e), e.to_string());
        if let Body::Close = body {
            let o = self.owner.take().expect("checked");
            log(format!("simulator `{}`: {} closed; free", self.name, o.name));
            return sealed(&Body::Ok);
        }
        if self.info.mode == Mode::Streaming {
            return err(
                ErrorCode::Unsupported,
                format!(
                    "simulator `{}` streams: subscribe to {} and publish actions, sealed with this session, on {}",
                    self.name,
                    stream_obs_key(&self.name),
                    stream_action_key(&self.name)
                ),
            );
        }
        match body {
            Body::Reset { seed, options } => match self.env.reset(seed, &options, self.obs.view_mut()) {
                Ok(info) => {
                    self.episode += 1;
                    sealed(&Body::ResetReply {
                        episode: self.episode,
                        obs: WireTensor::View(self.obs.view()),
                        info,
                    })
                }
                Err(e) => env_err(e),
            },
            Body::Step { episode, action } => {
                if episode != self.episode {
                    return err(
                        ErrorCode::Stale,
                        format!(
                            "this step is for episode {episode}, but episode {} is current (the simulator was reset \
                             since)",
                            self.episode
                        ),
                    );
                }
                if let Err(e) = action.write_into(&mut self.action.view_mut()) {
                    return env_err(e);
                }
                match self.env.step(self.action.view(), self.obs.view_mut()) {
                    Ok(t) => sealed(&Body::StepReply {
                        reward: t.reward,
                        terminated: t.terminated,
                        truncated: t.truncated,
                        obs: WireTensor::View(self.obs.view()),
                        info: t.info,
                    }),
                    Err(e) => env_err(e),
                }
            }
            Body::Render => {
                let Some(frame) = self.frame.as_mut() else {
                    return err(
                        ErrorCode::Unsupported,
                        format!("env `{}` does not render", self.info.spec.id),
                    );
                };
                match self.env.render(frame.view_mut()) {
                    Ok(()) => sealed(&Body::Frame {
                        frame: WireTensor::View(frame.view()),
                    }),
                    Err(e) => env_err(e),
                }
            }
            other => err(
                ErrorCode::Malformed,
                format!("a {:?} message is not a request", other.kind()),
            ),
        }
    }

    fn try_open(&mut self, agent: u64, who: String, key: SessionKey) -> std::result::Result<(), String> {
        let live = self.live_agents.contains(&agent);
        if let Some(o) = &mut self.owner {
            // The owner's own id opening again is refused as well: a session is not handed to
            // whoever names the owner (its other envs share its session without opening).
            let gone =
                !self.live_agents.contains(&o.id) && (o.token_seen || o.last_seen.elapsed() > self.takeover_after);
            if !gone {
                return Err(busy_message(o));
            }
            log(format!(
                "simulator `{}`: {} left without closing; {who} takes over",
                self.name, o.name
            ));
        }
        log(format!("simulator `{}`: driven by {who}", self.name));
        self.owner = Some(Owner {
            id: agent,
            name: who,
            last_seen: Instant::now(),
            token_seen: live,
            key,
            window: ReplayWindow::default(),
        });
        Ok(())
    }

    fn agent_event(&mut self, id: u64, alive: bool) {
        if alive {
            self.live_agents.insert(id);
            if let Some(o) = self.owner.as_mut().filter(|o| o.id == id) {
                o.token_seen = true;
            }
        } else {
            self.live_agents.remove(&id);
            if self.owner.as_ref().is_some_and(|o| o.id == id) {
                let o = self.owner.take().expect("checked");
                log(format!("simulator `{}`: {} is gone; free", self.name, o.name));
            }
        }
    }
}

fn busy_message(o: &Owner) -> String {
    format!(
        "busy: {} drives this simulator (one agent at a time); start another simulator or wait until that agent \
         closes",
        o.name
    )
}

impl Server {
    /// Serves `env` under `opts.name` and returns once the simulator is reachable.
    pub fn start(env: Box<dyn Env>, opts: ServeOptions) -> Result<Server> {
        wm_zenoh::session::check_name(&opts.name, "simulator name")
            .map_err(|e| Error::config("name", e.to_string()))?;
        if opts.mode == Mode::Streaming && !(opts.rate_hz.is_finite() && opts.rate_hz > 0.0) {
            return Err(Error::config(
                "rate",
                format!("must be a positive rate in Hz, got {}", opts.rate_hz),
            ));
        }
        let env = EnvGuard::new(env)?;
        let spec: EnvSpec = env.spec_ref().clone();
        let mut net = opts.net.clone();
        if net.zenoh_config.is_none() && net.listen.is_none() {
            net.listen = Some(vec![crate::net::DEFAULT_ENDPOINT.to_string()]);
        }
        let secret = net.secret()?;
        let session = net.open()?;
        let endpoints = net.listen.clone().unwrap_or_default();
        let info = SimInfo {
            protocol: VERSION,
            mode: opts.mode,
            rate_hz: (opts.mode == Mode::Streaming).then_some(opts.rate_hz),
            topics: opts.mode == Mode::Lockstep && opts.topics,
            secret: secret.is_some(),
            spec: spec.clone(),
        };
        let state = Arc::new(Mutex::new(State {
            name: opts.name.clone(),
            obs: spec.observation_space.zeros(),
            action: spec.action_space.zeros(),
            frame: spec
                .render_size
                .map(|[h, w]| Tensor::zeros(wm_core::DType::U8, &[h, w, 3])),
            env,
            info,
            owner: None,
            secret,
            live_agents: HashSet::new(),
            episode: 0,
            takeover_after: opts.takeover_after,
        }));
        let rejections = Arc::new(Rejections::default());
        let stop = Arc::new(AtomicBool::new(false));
        let zerr = |what: &str, e: zenoh::Error| Error::other(format!("simulator `{}`: cannot {what}: {e}", opts.name));
        let mut parts: Vec<Box<dyn Send + Sync>> = Vec::new();

        let (st, rj, limits) = (state.clone(), rejections.clone(), opts.limits);
        let prefix = format!("{NAMESPACE}/{}/", opts.name);
        let queryable = session
            .declare_queryable(key(&opts.name, "*"))
            .callback(move |query: Query| {
                let (op, bytes) = query_parts(&query, &prefix);
                let reply = match st.lock() {
                    Ok(mut s) => s.handle(&op, &bytes, limits, &rj),
                    Err(_) => {
                        let (seq, agent) = header_ids(&bytes);
                        error_reply(
                            seq,
                            agent,
                            ErrorCode::Env,
                            "the simulator's env panicked earlier".into(),
                        )
                    }
                };
                if reply.len() > INLINE_REPLY_BYTES {
                    std::thread::spawn(move || {
                        if let Err(e) = query.reply(query.key_expr().clone(), reply).wait() {
                            log(format!("cannot send a reply: {e}"));
                        }
                    });
                } else if let Err(e) = query.reply(query.key_expr().clone(), reply).wait() {
                    log(format!("cannot send a reply: {e}"));
                }
            })
            .wait()
            .map_err(|e| zerr("declare its queryable", e))?;
        parts.push(Box::new(queryable));

        let topic_requests = Arc::new(std::sync::atomic::AtomicU64::new(0));
        if opts.mode == Mode::Lockstep && opts.topics {
            let counter = topic_requests.clone();
            // Paired topics: the same requests as publications, answered on the agent's own
            // answer key, in the zenoh thread that delivers them (as the queryable does).
            let (st, rj, limits) = (state.clone(), rejections.clone(), opts.limits);
            let prefix = format!("{NAMESPACE}/{}/call/", opts.name);
            let (name, replier) = (opts.name.clone(), session.clone());
            let publishers: Mutex<HashMap<u64, zenoh::pubsub::Publisher<'static>>> = Mutex::new(HashMap::new());
            let calls = session
                .declare_subscriber(call_key(&opts.name, "*"))
                .callback(move |sample: Sample| {
                    let op = sample
                        .key_expr()
                        .as_str()
                        .strip_prefix(prefix.as_str())
                        .unwrap_or("")
                        .to_string();
                    let bytes = sample.payload().to_bytes();
                    counter.fetch_add(1, Ordering::Relaxed);
                    let (seq, agent) = header_ids(&bytes);
                    let reply = match st.lock() {
                        Ok(mut s) => s.handle(&op, &bytes, limits, &rj),
                        Err(_) => error_reply(
                            seq,
                            agent,
                            ErrorCode::Env,
                            "the simulator's env panicked earlier".into(),
                        ),
                    };
                    if agent == 0 {
                        // Too short to say who sent it: nobody to answer (handle counted it).
                        return;
                    }
                    if reply.len() > INLINE_REPLY_BYTES {
                        let (session, key) = (replier.clone(), answer_key(&name, agent));
                        std::thread::spawn(move || {
                            let sent = session
                                .put(key, reply)
                                .congestion_control(zenoh::qos::CongestionControl::Block)
                                .express(true)
                                .wait();
                            if let Err(e) = sent {
                                log(format!("cannot send a reply: {e}"));
                            }
                        });
                        return;
                    }
                    let Ok(mut pubs) = publishers.lock() else { return };
                    if !pubs.contains_key(&agent) {
                        if pubs.len() >= 64 {
                            pubs.clear();
                        }
                        match replier
                            .declare_publisher(answer_key(&name, agent))
                            .congestion_control(zenoh::qos::CongestionControl::Block)
                            .express(true)
                            .wait()
                        {
                            Ok(p) => {
                                pubs.insert(agent, p);
                            }
                            Err(e) => {
                                log(format!("cannot answer agent {agent:016x}: {e}"));
                                return;
                            }
                        }
                    }
                    if let Err(e) = pubs[&agent].put(reply).wait() {
                        log(format!("cannot send a reply: {e}"));
                    }
                })
                .wait()
                .map_err(|e| zerr("declare its call subscriber", e))?;
            parts.push(Box::new(calls));
        }

        let st = state.clone();
        let agents = session
            .liveliness()
            .declare_subscriber(format!("{NAMESPACE}/{}/agent/*", opts.name))
            .history(true)
            .callback(move |sample| {
                if let Some(id) = agent_of_key(sample.key_expr().as_str())
                    && let Ok(mut s) = st.lock()
                {
                    s.agent_event(id, sample.kind() == SampleKind::Put);
                }
            })
            .wait()
            .map_err(|e| zerr("watch agent tokens", e))?;
        parts.push(Box::new(agents));

        let stream = if opts.mode == Mode::Streaming {
            Some(start_streaming(
                &session,
                &opts,
                state.clone(),
                rejections.clone(),
                stop.clone(),
            )?)
        } else {
            None
        };

        let token = session
            .liveliness()
            .declare_token(alive_key(&opts.name))
            .wait()
            .map_err(|e| zerr("declare its liveliness token", e))?;
        parts.push(Box::new(token));
        Ok(Server {
            name: opts.name,
            endpoints,
            rejections,
            topic_requests,
            stop,
            stream,
            session,
            _parts: parts,
        })
    }

    /// The simulator's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The endpoints it listens on.
    pub fn endpoints(&self) -> &[String] {
        &self.endpoints
    }

    /// Requests (and streamed actions) rejected so far.
    pub fn rejections(&self) -> &Rejections {
        &self.rejections
    }

    /// Requests received on paired topics so far (the rest came as queries).
    pub fn topic_requests(&self) -> u64 {
        self.topic_requests.load(Ordering::Relaxed)
    }

    /// The zenoh session (for tests that send raw bytes).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Withdraws the simulator: its token, queryable and streaming thread go away.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.stream.take() {
            let _ = t.join();
        }
        self._parts.clear();
        let _ = self.session.close().wait();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Why a streamed action (`bytes`, with `header`) is not the owner's to apply, or `None` when it
/// is: it must come from the agent that opened the simulator, be sealed with its session key,
/// and carry a number not taken before.
fn stream_owner_takes(s: &mut State, bytes: &[u8], header: crate::protocol::Header) -> Option<String> {
    let Some(owner) = s.owner.as_mut() else {
        return Some("no agent has opened this simulator: open it first, then stream actions".into());
    };
    let why = if owner.id != header.agent {
        format!("agent {:016x} sent it, {} owns the simulator", header.agent, owner.name)
    } else if !header.sealed {
        format!("not sealed, in the name of {}", owner.name)
    } else if owner.key.open(bytes).is_none() {
        format!("its tag is not the session's of {}", owner.name)
    } else if !owner.window.accept(header.seq) {
        format!("its number was used before (a replay), in the name of {}", owner.name)
    } else {
        owner.last_seen = Instant::now();
        return None;
    };
    Some(why)
}

/// The streaming loop: reset, then at every tick step with the latest action and publish.
fn start_streaming(
    session: &zenoh::Session,
    opts: &ServeOptions,
    state: Arc<Mutex<State>>,
    rejections: Arc<Rejections>,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<()>> {
    let zerr = |what: &str, e: zenoh::Error| Error::other(format!("simulator `{}`: cannot {what}: {e}", opts.name));
    // The latest action: (agent, seq, action).
    let latest: Arc<Mutex<Option<(u64, u64, Tensor)>>> = Arc::new(Mutex::new(None));
    let (lt, rj, limits, name) = (latest.clone(), rejections.clone(), opts.limits, opts.name.clone());
    let action_space = state.lock().expect("fresh").info.spec.action_space.clone();
    let st = state.clone();
    let subscriber = session
        .declare_subscriber(stream_action_key(&opts.name))
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            let why = match decode(&bytes, limits) {
                Ok(Message {
                    header,
                    body: Body::StreamAction { action },
                }) => {
                    let mut buf = action_space.zeros();
                    match action.write_into(&mut buf.view_mut()) {
                        Ok(()) => match st
                            .lock()
                            .ok()
                            .and_then(|mut s| stream_owner_takes(&mut s, &bytes, header))
                        {
                            Some(why) => (Reason::Unauthenticated, why),
                            None => {
                                let mut l = lt.lock().expect("latest action");
                                let newer = l.as_ref().is_none_or(|(a, s, _)| *a != header.agent || header.seq > *s);
                                if newer {
                                    *l = Some((header.agent, header.seq, buf));
                                }
                                return;
                            }
                        },
                        Err(e) => (Reason::Unexpected, e.to_string()),
                    }
                }
                Ok(m) => (
                    Reason::Unexpected,
                    format!("a {:?} message on the action topic", m.header.kind),
                ),
                Err(e) => (e.reason(), e.to_string()),
            };
            let n = rj.count(why.0);
            log(format!(
                "simulator `{name}` rejected a streamed action ({}): {} [{n} rejected so far]",
                why.0.name(),
                why.1
            ));
        })
        .wait()
        .map_err(|e| zerr("subscribe to actions", e))?;
    let publisher = session
        .declare_publisher(stream_obs_key(&opts.name))
        .express(true)
        .wait()
        .map_err(|e| zerr("declare its observation publisher", e))?;
    let period = Duration::from_secs_f64(1.0 / opts.rate_hz);
    let seed = opts.seed;
    let name = opts.name.clone();
    std::thread::Builder::new()
        .name(format!("wmrun-stream-{name}"))
        .spawn(move || {
            let _subscriber = subscriber;
            let mut s = state.lock().expect("fresh");
            let mut obs_seq = 0u64;
            let mut publish = |s: &State, step: u64, action_seq: u64, t: &wm_core::Transition| {
                obs_seq += 1;
                let body = Body::StreamObs {
                    episode: s.episode,
                    step,
                    action_seq,
                    reward: t.reward,
                    terminated: t.terminated,
                    truncated: t.truncated,
                    obs: WireTensor::View(s.obs.view()),
                    info: t.info.clone(),
                };
                // Sealed for the owner, if there is one; plain for nobody's eyes in particular.
                let bytes = match &s.owner {
                    Some(o) => encode_sealed(obs_seq, o.id, &body, Some(&o.key)),
                    None => encode(obs_seq, 0, &body),
                };
                if let Err(e) = publisher.put(bytes).wait() {
                    log(format!("simulator `{name}`: cannot publish an observation: {e}"));
                }
            };
            let reset = |s: &mut State, seed: Option<u64>| -> bool {
                let State { env, obs, .. } = s;
                match env.reset(seed, &Info::new(), obs.view_mut()) {
                    Ok(_) => {
                        s.episode += 1;
                        true
                    }
                    Err(e) => {
                        log(format!("simulator `{}`: reset failed: {e}", s.name));
                        false
                    }
                }
            };
            if !reset(&mut s, seed) {
                return;
            }
            drop(s);
            let mut step = 0u64;
            let mut next = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                let mut s = state.lock().expect("state");
                // Only the current owner's action is applied (an earlier owner's is forgotten).
                let owner = s.owner.as_ref().map(|o| o.id);
                let action = latest
                    .lock()
                    .expect("latest action")
                    .as_ref()
                    .filter(|(a, _, _)| Some(*a) == owner)
                    .map(|(_, q, a)| (*q, a.clone()));
                match action {
                    None => publish(&s, step, 0, &wm_core::Transition::default()),
                    Some((q, a)) => {
                        let State { env, obs, .. } = &mut *s;
                        match env.step(a.view(), obs.view_mut()) {
                            Ok(t) => {
                                step += 1;
                                publish(&s, step, q, &t);
                                if t.done() {
                                    if !reset(&mut s, None) {
                                        return;
                                    }
                                    step = 0;
                                    publish(&s, step, q, &wm_core::Transition::default());
                                }
                            }
                            Err(e) => {
                                log(format!("simulator `{}`: step failed: {e}; resetting", s.name));
                                if !reset(&mut s, None) {
                                    return;
                                }
                                step = 0;
                            }
                        }
                    }
                }
                drop(s);
                next += period;
                let now = Instant::now();
                if next > now {
                    std::thread::sleep(next - now);
                } else {
                    next = now;
                }
            }
        })
        .map_err(|e| Error::other(format!("cannot start the streaming thread: {e}")))
}

//! Zenoh sessions, key expressions, simulator discovery, and the agent side of a request.
//!
//! Key expressions (all under [`NAMESPACE`]):
//!
//! | key | what |
//! | --- | --- |
//! | `wmrun/<sim>/alive` | liveliness token of a running simulator |
//! | `wmrun/<sim>/{spec,open,reset,step,render,close}` | the simulator's queryable, one request kind per key |
//! | `wmrun/<sim>/agent/<id>` | liveliness token of the agent driving `<sim>` (16 hex digits) |
//! | `wmrun/<sim>/call/{step,render}` | the same requests as publications (paired topics) |
//! | `wmrun/<sim>/answer/<id>` | the simulator's replies to agent `<id>`'s publications |
//! | `wmrun/<sim>/stream/obs`, `wmrun/<sim>/stream/action` | streaming mode topics |
//!
//! Paired topics cost about half a query's round trip; an agent uses them for `step` and
//! `render` when the simulator says it takes them ([`crate::protocol::SimInfo::topics`]) and
//! its subscriber is matched, and queries otherwise (and always for the other requests).
//!
//! Without a zenoh config file, sessions are peers on loopback with multicast and gossip
//! scouting off: simulators listen on `tcp/127.0.0.1:<port>` ([`DEFAULT_ENDPOINT`]) and agents
//! connect to every simulator endpoint they are given (and reconnect by themselves when a
//! simulator comes back).

use crate::protocol::{
    Body, DecodeError, ErrorCode, Kind, Limits, Message, Reason, Rejections, SIM_LABEL, decode, encode_sealed,
};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};
use wm_core::{Error, Result};
use wm_zenoh::auth::{Handshake, Hello, Secret, SessionKey};
use wm_zenoh::session::{NAMESPACE, NetConfig, check_name, log, random_id};
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::query::{ConsolidationMode, QueryTarget};

/// Where a simulator listens, and an agent connects, by default.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// `wmrun/<sim>/call/<op>`: a request published on paired topics.
pub fn call_key(sim: &str, op: &str) -> String {
    format!("{NAMESPACE}/{sim}/call/{op}")
}

/// `wmrun/<sim>/answer/<agent>`: where the simulator publishes its replies to `agent`.
pub fn answer_key(sim: &str, agent: u64) -> String {
    format!("{NAMESPACE}/{sim}/answer/{agent:016x}")
}

/// `wmrun/<sim>/<op>`.
pub fn key(sim: &str, op: &str) -> String {
    format!("{NAMESPACE}/{sim}/{op}")
}

/// The liveliness key of a simulator.
pub fn alive_key(sim: &str) -> String {
    key(sim, "alive")
}

/// The liveliness key of agent `agent` driving `sim`.
pub fn agent_key(sim: &str, agent: u64) -> String {
    format!("{NAMESPACE}/{sim}/agent/{agent:016x}")
}

/// The agent id in an agent liveliness key, if it is one.
pub fn agent_of_key(key: &str) -> Option<u64> {
    let hex = key.rsplit('/').next()?;
    (hex.len() == 16).then(|| u64::from_str_radix(hex, 16).ok()).flatten()
}

/// The topic a streaming simulator publishes observations on.
pub fn stream_obs_key(sim: &str) -> String {
    key(sim, "stream/obs")
}

/// The topic a streaming simulator takes actions from.
pub fn stream_action_key(sim: &str) -> String {
    key(sim, "stream/action")
}

/// Checks a simulator name: one key-expression chunk, no wildcards, no spaces.
pub fn check_sim_name(name: &str) -> Result<()> {
    check_name(name, "simulator name")
}

/// True when `target` is a pattern (it has a `*`) rather than one simulator's name.
pub fn is_pattern(target: &str) -> bool {
    target.contains('*')
}

/// The key-expression chunk of a name or pattern: `*` stays `*`, `car-*` becomes `car-$*`.
pub fn pattern_chunk(pattern: &str) -> Result<String> {
    check_sim_name(&pattern.replace('*', "x"))?;
    if pattern.contains("**") {
        return Err(Error::config("id", format!("pattern `{pattern}`: use a single `*`")));
    }
    if pattern == "*" {
        return Ok("*".into());
    }
    Ok(pattern.replace('*', "$*"))
}

/// True when simulator `name` matches `pattern` (`*` matches any run of characters).
pub fn matches(pattern: &str, name: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == name;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !name.starts_with(first) || name.len() < first.len() + last.len() || !name.ends_with(last) {
        return false;
    }
    let mut rest = &name[first.len()..name.len() - last.len()];
    for p in &parts[1..parts.len() - 1] {
        match rest.find(p) {
            Some(i) => rest = &rest[i + p.len()..],
            None => return false,
        }
    }
    true
}

/// Why a request got no usable answer.
#[derive(Clone, Debug, PartialEq)]
pub enum RequestError {
    /// No simulator answered: it is gone, or did not answer within the timeout.
    Lost(String),
    /// The simulator answered with an error.
    Remote {
        /// The error code.
        code: crate::protocol::ErrorCode,
        /// Its message.
        message: String,
    },
    /// The answer could not be used (decoded but wrong, or the caller's handler failed).
    Failed(Error),
}

impl RequestError {
    /// As a wm-core error about simulator `sim`.
    pub fn into_error(self, sim: &str) -> Error {
        match self {
            RequestError::Lost(why) => Error::other(format!("simulator `{sim}`: {why}")),
            RequestError::Remote { code, message } => code.to_error(sim, &message),
            RequestError::Failed(e) => e,
        }
    }
}

struct Claim {
    envs: usize,
    _token: LivelinessToken,
    /// The paired topics to this simulator, made on first use.
    link: Option<Arc<Mutex<Link>>>,
    /// The session this process opened with the simulator (its envs share it).
    session: Option<SessionKey>,
}

/// How the replies to one request are authenticated.
enum ReplyAuth<'a> {
    /// Outside a session (`spec`): not at all.
    None,
    /// A request of the session: sealed replies only (and unsealed "not open" or "busy"
    /// errors, which can only make the agent open again).
    Session(&'a SessionKey),
    /// `open`: an `Opened` whose accept verifies against the agent's hello.
    Accept(Handshake<'a>, Hello),
}

/// What arrives for a request sent on paired topics.
enum Event {
    /// A reply's bytes.
    Reply(Vec<u8>),
    /// The simulator's liveliness token went away.
    Gone,
}

/// Paired topics to one simulator: a publisher per request kind, and the subscribers of
/// this agent's answers and of the simulator's liveliness, both feeding one channel.
struct Link {
    publishers: HashMap<&'static str, zenoh::pubsub::Publisher<'static>>,
    matched: std::collections::HashSet<&'static str>,
    events: std::sync::mpsc::Receiver<Event>,
    _answers: zenoh::pubsub::Subscriber<()>,
    _alive: zenoh::pubsub::Subscriber<()>,
}

impl Link {
    fn new(session: &zenoh::Session, sim: &str, agent: u64) -> zenoh::Result<Link> {
        let (tx, events) = std::sync::mpsc::channel();
        let tx2 = tx.clone();
        let answers = session
            .declare_subscriber(answer_key(sim, agent))
            .callback(move |s| {
                let _ = tx.send(Event::Reply(s.payload().to_bytes().into_owned()));
            })
            .wait()?;
        let alive = session
            .liveliness()
            .declare_subscriber(alive_key(sim))
            .callback(move |s| {
                if s.kind() == zenoh::sample::SampleKind::Delete {
                    let _ = tx2.send(Event::Gone);
                }
            })
            .wait()?;
        let mut publishers = HashMap::new();
        for op in ["step", "render"] {
            let p = session
                .declare_publisher(call_key(sim, op))
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .express(true)
                .wait()?;
            publishers.insert(op, p);
        }
        Ok(Link {
            publishers,
            matched: Default::default(),
            events,
            _answers: answers,
            _alive: alive,
        })
    }

    /// True when the simulator's subscriber for `op` is known here (asked until it is once;
    /// a restarted simulator gets a new link).
    fn matched(&mut self, op: &'static str) -> bool {
        if self.matched.contains(op) {
            return true;
        }
        let yes = self
            .publishers
            .get(op)
            .and_then(|p| p.matching_status().wait().ok())
            .is_some_and(|m| m.matching());
        if yes {
            self.matched.insert(op);
        }
        yes
    }
}

/// Calls `poll` until it gives something, `spin` has passed or `deadline` has come, yielding
/// the core to any other runnable thread between calls; `None` when it gave nothing.
fn poll_for<R>(spin: Duration, deadline: Instant, mut poll: impl FnMut() -> Option<R>) -> Option<R> {
    if spin.is_zero() {
        return None;
    }
    let end = (Instant::now() + spin).min(deadline);
    loop {
        if let Some(r) = poll() {
            return Some(r);
        }
        if Instant::now() >= end {
            return None;
        }
        std::thread::yield_now();
    }
}

/// What a query's reply channel gave: `Ok(None)` is the deadline passing, an error the query
/// ending without a reply.
fn next_reply(r: zenoh::Result<Option<zenoh::query::Reply>>) -> Next {
    match r {
        Ok(Some(r)) => match r.result() {
            Ok(s) => Next::Bytes(s.payload().to_bytes().into_owned()),
            Err(e) => Next::ZenohError(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
        },
        Ok(None) => Next::Timeout,
        Err(_) => Next::Ended("it is not running, or unreachable".into()),
    }
}

/// Why reply `m` (of the request, `bytes` its raw form) does not pass `auth`, if it does not.
fn unauthentic(auth: &ReplyAuth<'_>, m: &Message<'_>, bytes: &[u8]) -> Option<&'static str> {
    match auth {
        ReplyAuth::None => None,
        ReplyAuth::Session(key) => {
            if m.header.sealed {
                return key
                    .open(bytes)
                    .is_none()
                    .then_some("a reply whose tag is not the session's");
            }
            match &m.body {
                Body::Error {
                    code: ErrorCode::NotOpen | ErrorCode::Busy,
                    ..
                } => None,
                _ => Some("an unsealed reply to a request of the session"),
            }
        }
        ReplyAuth::Accept(hs, hello) => match &m.body {
            Body::Opened { accept } if hs.finish(hello, accept).is_none() => Some(
                "an open accepted with a proof that does not verify: the simulator (or a peer answering in its \
                 name) does not hold this agent's shared secret",
            ),
            _ => None,
        },
    }
}

/// One reply (or why there is none) while a request waits.
enum Next {
    Bytes(Vec<u8>),
    ZenohError(String),
    Timeout,
    Ended(String),
}

/// One agent: a zenoh session, an id that simulators see in every request, and the
/// simulators this process's envs hold. Every env of a process with the same [`NetConfig`]
/// shares one agent ([`Agent::shared`]).
pub struct Agent {
    session: zenoh::Session,
    id: u64,
    name: String,
    net: NetConfig,
    seq: AtomicU64,
    claims: Mutex<HashMap<String, Claim>>,
    published: AtomicU64,
    secret: Option<Secret>,
    opening: Mutex<()>,
    /// Replies this agent rejected.
    pub rejections: Rejections,
}

impl std::fmt::Debug for Agent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Agent")
            .field("id", &self.id)
            .field("name", &self.name)
            .finish()
    }
}

impl Agent {
    /// A new agent with its own session and id.
    pub fn open(net: &NetConfig) -> Result<Arc<Agent>> {
        let secret = net.secret()?;
        let session = net.open()?;
        let id = random_id();
        Ok(Arc::new(Agent {
            secret,
            opening: Mutex::new(()),
            session,
            id,
            name: format!("wmrun pid {} agent {id:016x}", std::process::id()),
            net: net.clone(),
            seq: AtomicU64::new(0),
            claims: Mutex::new(HashMap::new()),
            published: AtomicU64::new(0),
            rejections: Rejections::default(),
        }))
    }

    /// The process's agent for `net`, opened on first use.
    pub fn shared(net: &NetConfig) -> Result<Arc<Agent>> {
        static AGENTS: OnceLock<Mutex<HashMap<NetConfig, Arc<Agent>>>> = OnceLock::new();
        let mut map = AGENTS.get_or_init(Default::default).lock().expect("agent table");
        if let Some(a) = map.get(net) {
            return Ok(a.clone());
        }
        let a = Agent::open(net)?;
        map.insert(net.clone(), a.clone());
        Ok(a)
    }

    /// Requests this agent sent on paired topics so far (the others went as queries).
    pub fn topic_requests(&self) -> u64 {
        self.published.load(Ordering::Relaxed)
    }

    /// The id simulators see.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// The name shown in "busy" errors.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The network settings.
    pub fn net(&self) -> &NetConfig {
        &self.net
    }

    /// The zenoh session.
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// The live simulators whose name matches `target` (a name or a pattern), sorted, as
    /// their liveliness tokens say, waiting at most `timeout` for the answers.
    pub fn list_sims(&self, target: &str, timeout: Duration) -> Result<Vec<String>> {
        let chunk = pattern_chunk(target)?;
        let replies = self
            .session
            .liveliness()
            .get(alive_key(&chunk))
            .timeout(timeout)
            .wait()
            .map_err(|e| Error::other(format!("liveliness query for `{target}` failed: {e}")))?;
        let deadline = Instant::now() + timeout;
        let mut names = Vec::new();
        while let Ok(Some(reply)) = replies.recv_deadline(deadline) {
            if let Ok(sample) = reply.result() {
                let k = sample.key_expr().as_str();
                let name = k
                    .strip_prefix(&format!("{NAMESPACE}/"))
                    .and_then(|r| r.strip_suffix("/alive"));
                if let Some(n) = name.filter(|n| !n.contains('/') && matches(target, n)) {
                    names.push(n.to_string());
                }
            }
        }
        names.sort();
        names.dedup();
        Ok(names)
    }

    /// How many envs of this process hold `sim`.
    pub fn claims(&self, sim: &str) -> usize {
        self.claims.lock().expect("claims").get(sim).map_or(0, |c| c.envs)
    }

    /// Records that one more env of this process holds `sim`, declaring the agent's
    /// liveliness token for it on the first. With `exclusive`, fails (false) when another env
    /// already holds it.
    pub fn claim(&self, sim: &str, exclusive: bool) -> Result<bool> {
        let mut claims = self.claims.lock().expect("claims");
        if let Some(c) = claims.get_mut(sim) {
            if exclusive {
                return Ok(false);
            }
            c.envs += 1;
            return Ok(true);
        }
        let token = self
            .session
            .liveliness()
            .declare_token(agent_key(sim, self.id))
            .wait()
            .map_err(|e| Error::other(format!("cannot declare the agent token for `{sim}`: {e}")))?;
        claims.insert(
            sim.to_string(),
            Claim {
                envs: 1,
                _token: token,
                link: None,
                session: None,
            },
        );
        Ok(true)
    }

    /// Undoes one [`Agent::claim`]; the last one withdraws the agent's token.
    pub fn release(&self, sim: &str) {
        let mut claims = self.claims.lock().expect("claims");
        if let Some(c) = claims.get_mut(sim) {
            c.envs -= 1;
            if c.envs == 0 {
                claims.remove(sim);
            }
        }
    }

    /// True when this agent holds the deployment's shared secret.
    pub fn has_secret(&self) -> bool {
        self.secret.is_some()
    }

    /// True when an env of this process has opened a session with `sim` that its envs share.
    pub fn has_session(&self, sim: &str) -> bool {
        self.claims
            .lock()
            .expect("claims")
            .get(sim)
            .is_some_and(|c| c.session.is_some())
    }

    /// The key of the session this process opened with `sim`, if it has one.
    pub fn session_key(&self, sim: &str) -> Option<SessionKey> {
        self.claims
            .lock()
            .expect("claims")
            .get(sim)
            .and_then(|c| c.session.clone())
    }

    /// The next message number of this agent: requests and streamed actions share one count,
    /// so a simulator's replay window sees every message of the session in one order.
    pub fn next_seq(&self) -> u64 {
        self.seq.fetch_add(1, Ordering::Relaxed) + 1
    }

    /// Forgets the session with `sim` (the simulator said it is not open: it restarted), so
    /// that the next env to claim it opens a new one.
    pub fn forget_session(&self, sim: &str) {
        if let Some(c) = self.claims.lock().expect("claims").get_mut(sim) {
            c.session = None;
        }
    }

    /// Opens a session with `sim` (claimed first): the `open` handshake of
    /// [`wm_zenoh::auth`]. On success later requests to `sim` are sealed with the session's key.
    pub fn open_session(&self, sim: &str, timeout: Duration, limits: Limits) -> std::result::Result<(), RequestError> {
        let hs = Handshake {
            secret: self.secret.as_ref(),
            label: SIM_LABEL,
            context: sim,
            id: self.id,
        };
        // One open at a time, so that envs of this process claiming one simulator together
        // share the session the first of them opens.
        let _one = self.opening.lock().expect("open lock");
        if self.has_session(sim) {
            return Ok(());
        }
        let hello = hs.hello();
        let open = Body::Open {
            name: self.name.clone(),
            hello,
        };
        let key = self.send(
            sim,
            &open,
            Kind::Opened,
            timeout,
            limits,
            false,
            Duration::ZERO,
            ReplyAuth::Accept(hs, hello),
            |m| match m.body {
                Body::Opened { accept } => Ok(hs.finish(&hello, &accept).expect("checked before")),
                _ => Err(Error::other("not an Opened reply")),
            },
        )?;
        if let Some(c) = self.claims.lock().expect("claims").get_mut(sim) {
            c.session = Some(key);
        }
        Ok(())
    }

    /// Sends `body` to simulator `sim` and hands the first valid reply of kind `want` (or an
    /// error reply) to `on_reply`. Replies that do not decode, have another sequence number or
    /// kind are rejected, logged and counted; no valid reply within `timeout` (or the query
    /// ending without one, as when the simulator is gone) is [`RequestError::Lost`].
    pub fn request<T>(
        &self,
        sim: &str,
        body: &Body<'_>,
        want: Kind,
        timeout: Duration,
        limits: Limits,
        on_reply: impl FnOnce(Message<'_>) -> Result<T>,
    ) -> std::result::Result<T, RequestError> {
        self.request_via(sim, body, want, timeout, limits, false, Duration::ZERO, on_reply)
    }

    /// Declares the paired topics to `sim` (this agent's answer subscriber, the simulator's
    /// liveliness subscriber, the call publishers), once per claim of `sim`. Call it after
    /// [`Agent::claim`] and before the `Open` request, so that the simulator knows the answer
    /// subscriber before any publication reaches it. Failing is not an error: requests then
    /// go as queries (logged).
    pub fn prepare_topics(&self, sim: &str) {
        let mut claims = self.claims.lock().expect("claims");
        let Some(claim) = claims.get_mut(sim) else { return };
        if claim.link.is_some() {
            return;
        }
        match Link::new(&self.session, sim, self.id) {
            Ok(l) => claim.link = Some(Arc::new(Mutex::new(l))),
            Err(e) => log(format!("paired topics to `{sim}` unavailable ({e}); using queries")),
        }
    }

    /// The paired topics to `sim` for `op`, when prepared and the simulator's subscriber for
    /// `op` is matched.
    fn link(&self, sim: &str, op: &'static str) -> Option<Arc<Mutex<Link>>> {
        let link = self.claims.lock().expect("claims").get(sim)?.link.clone()?;
        let matched = link.lock().ok()?.matched(op);
        matched.then_some(link)
    }

    /// [`Agent::request`], on paired topics when `topics` (the simulator takes them) and the
    /// request is a `step` or `render`; any other request, or topics not matched yet, use a
    /// query. Paired topics notice a simulator gone through its liveliness token. Each reply
    /// is first waited for by polling for up to `spin` (yielding the core between polls), then
    /// by sleeping ([`crate::ZenohEnvConfig::spin_us`] says why).
    #[allow(clippy::too_many_arguments)]
    pub fn request_via<T>(
        &self,
        sim: &str,
        body: &Body<'_>,
        want: Kind,
        timeout: Duration,
        limits: Limits,
        topics: bool,
        spin: Duration,
        on_reply: impl FnOnce(Message<'_>) -> Result<T>,
    ) -> std::result::Result<T, RequestError> {
        let key = match body.kind() {
            Kind::Reset | Kind::Step | Kind::Render | Kind::Close => {
                let key = self
                    .claims
                    .lock()
                    .expect("claims")
                    .get(sim)
                    .and_then(|c| c.session.clone());
                match key {
                    Some(k) => Some(k),
                    None => {
                        return Err(RequestError::Remote {
                            code: ErrorCode::NotOpen,
                            message: "this agent has no session with the simulator: open it first".into(),
                        });
                    }
                }
            }
            _ => None,
        };
        let auth = key.as_ref().map_or(ReplyAuth::None, ReplyAuth::Session);
        self.send(sim, body, want, timeout, limits, topics, spin, auth, on_reply)
    }

    /// Sends one request, sealed when `auth` is a session's, and waits for its reply.
    #[allow(clippy::too_many_arguments)]
    fn send<T>(
        &self,
        sim: &str,
        body: &Body<'_>,
        want: Kind,
        timeout: Duration,
        limits: Limits,
        topics: bool,
        spin: Duration,
        auth: ReplyAuth<'_>,
        on_reply: impl FnOnce(Message<'_>) -> Result<T>,
    ) -> std::result::Result<T, RequestError> {
        let op = body.kind().op().expect("a request kind");
        let seq = self.next_seq();
        let seal = match &auth {
            ReplyAuth::Session(k) => Some(*k),
            _ => None,
        };
        let payload = encode_sealed(seq, self.id, body, seal);
        let deadline = Instant::now() + timeout;
        let link = if topics && matches!(op, "step" | "render") {
            self.link(sim, op)
        } else {
            None
        };
        if let Some(link) = link {
            let link = link.lock().map_err(|_| RequestError::Lost("a poisoned link".into()))?;
            // Replies to requests that timed out earlier are of no use now; a simulator that
            // went away since the last request is lost now.
            while let Ok(e) = link.events.try_recv() {
                if let Event::Gone = e {
                    return Err(RequestError::Lost(format!(
                        "no simulator answered the {op} request (its liveliness token went away: it stopped)"
                    )));
                }
            }
            link.publishers[op]
                .put(payload)
                .wait()
                .map_err(|e| RequestError::Lost(format!("cannot send the {op} request: {e}")))?;
            self.published.fetch_add(1, Ordering::Relaxed);
            let next = || {
                let polled = poll_for(spin, deadline, || match link.events.try_recv() {
                    Ok(e) => Some(Ok(e)),
                    Err(std::sync::mpsc::TryRecvError::Empty) => None,
                    Err(e) => Some(Err(e)),
                });
                let event = match polled {
                    Some(Ok(e)) => Ok(e),
                    Some(Err(_)) => Err(()),
                    None => link
                        .events
                        .recv_timeout(deadline.saturating_duration_since(Instant::now()))
                        .map_err(|_| ()),
                };
                match event {
                    Ok(Event::Reply(b)) => Next::Bytes(b),
                    Ok(Event::Gone) => Next::Ended("its liveliness token went away (it stopped)".into()),
                    Err(()) => Next::Timeout,
                }
            };
            return self.replies(sim, op, seq, want, timeout, limits, &auth, next, on_reply);
        }
        let replies = self
            .session
            .get(key(sim, op))
            .payload(payload)
            .consolidation(ConsolidationMode::None)
            .target(QueryTarget::All)
            .express(true)
            .timeout(timeout)
            .wait()
            .map_err(|e| RequestError::Lost(format!("cannot send the {op} request: {e}")))?;
        let next = || {
            let polled = poll_for(spin, deadline, || match replies.try_recv() {
                Ok(Some(r)) => Some(Ok(Some(r))),
                Ok(None) => None,
                Err(e) => Some(Err(e)),
            });
            next_reply(polled.unwrap_or_else(|| replies.recv_deadline(deadline)))
        };
        self.replies(sim, op, seq, want, timeout, limits, &auth, next, on_reply)
    }

    /// Takes replies from `next` until one answers request `seq` with `want` (or an error).
    #[allow(clippy::too_many_arguments)]
    fn replies<T>(
        &self,
        sim: &str,
        op: &str,
        seq: u64,
        want: Kind,
        timeout: Duration,
        limits: Limits,
        auth: &ReplyAuth<'_>,
        mut next: impl FnMut() -> Next,
        on_reply: impl FnOnce(Message<'_>) -> Result<T>,
    ) -> std::result::Result<T, RequestError> {
        let mut on_reply = Some(on_reply);
        let mut rejected = None;
        loop {
            let bytes = match next() {
                Next::Bytes(b) => b,
                Next::Timeout => {
                    return Err(RequestError::Lost(format!(
                        "no reply to {op} within {:.1} s{}",
                        timeout.as_secs_f64(),
                        rejected.map(|r| format!(" ({r})")).unwrap_or_default()
                    )));
                }
                Next::Ended(why) => {
                    return Err(RequestError::Lost(format!(
                        "no simulator answered the {op} request ({why}){}",
                        rejected.map(|r| format!("; {r}")).unwrap_or_default()
                    )));
                }
                Next::ZenohError(msg) => {
                    let why = format!("a zenoh error reply: {msg}");
                    self.reject(sim, Reason::Malformed, &why);
                    rejected = Some(why);
                    continue;
                }
            };
            let decoded = decode(&bytes, limits);
            if let Ok(m) = &decoded
                && m.header.seq == seq
                && m.header.agent == self.id
                && let Some(why) = unauthentic(auth, m, &bytes)
            {
                self.reject(sim, Reason::Unauthenticated, why);
                rejected = Some(why.to_string());
                continue;
            }
            match decoded {
                Ok(m) if m.header.seq != seq || m.header.agent != self.id => {
                    let why = format!(
                        "a reply for request {} of agent {:016x}, not {seq} of {:016x}",
                        m.header.seq, m.header.agent, self.id
                    );
                    self.reject(sim, Reason::Unexpected, &why);
                    rejected = Some(why);
                }
                Ok(Message {
                    body: Body::Error { code, message },
                    ..
                }) => return Err(RequestError::Remote { code, message }),
                Ok(m) if m.header.kind == want => {
                    let f = on_reply.take().expect("called once");
                    return f(m).map_err(RequestError::Failed);
                }
                Ok(m) => {
                    let why = format!("a {:?} reply to a {op} request (expected {want:?})", m.header.kind);
                    self.reject(sim, Reason::Unexpected, &why);
                    rejected = Some(why);
                }
                Err(e) => {
                    self.reject_decode(sim, &e);
                    if e.reason() == Reason::Version {
                        // Waiting longer cannot help: say so now.
                        return Err(RequestError::Failed(Error::other(format!("simulator `{sim}`: {e}"))));
                    }
                    rejected = Some(e.to_string());
                }
            }
        }
    }

    fn reject_decode(&self, sim: &str, e: &DecodeError) {
        self.reject(sim, e.reason(), &e.to_string());
    }

    fn reject(&self, sim: &str, reason: Reason, why: &str) {
        let n = self.rejections.count(reason);
        log(format!(
            "rejected a reply from simulator `{sim}` ({}): {why} [{n} rejected so far]",
            reason.name()
        ));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_match_like_globs() {
        assert!(matches("*", "anything"));
        assert!(matches("car-*", "car-1"));
        assert!(matches("car-*", "car-"));
        assert!(!matches("car-*", "bus-1"));
        assert!(matches("*-sim", "a-sim"));
        assert!(matches("a*b*c", "aXXbYYc"));
        assert!(!matches("a*b*c", "aXXcYYb"));
        assert!(matches("exact", "exact") && !matches("exact", "exact2"));
        assert_eq!(pattern_chunk("*").unwrap(), "*");
        assert_eq!(pattern_chunk("car-*").unwrap(), "car-$*");
        assert!(pattern_chunk("a/b").is_err() && pattern_chunk("a**").is_err());
        assert!(check_sim_name("ok_name-1.2").is_ok());
        for bad in ["", "a b", "a/b", "a*", "a$b", "a?", "#", "@x"] {
            assert!(check_sim_name(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn polling_gives_what_comes_and_gives_up_on_time() {
        let far = Instant::now() + Duration::from_secs(60);
        // Something that comes on the third call is returned.
        let mut calls = 0;
        let got = poll_for(Duration::from_secs(5), far, || {
            calls += 1;
            (calls == 3).then_some(calls)
        });
        assert_eq!(got, Some(3));
        // Nothing comes: gives up after `spin`, having polled more than once.
        let (t, mut calls) = (Instant::now(), 0);
        assert_eq!(
            poll_for(Duration::from_millis(20), far, || -> Option<()> {
                calls += 1;
                None
            }),
            None
        );
        assert!(t.elapsed() >= Duration::from_millis(20) && calls > 1, "{calls} calls");
        // A deadline before the end of `spin` wins.
        let t = Instant::now();
        let soon = t + Duration::from_millis(10);
        assert_eq!(poll_for(Duration::from_secs(30), soon, || -> Option<()> { None }), None);
        assert!(t.elapsed() < Duration::from_secs(30));
        // No spin: not polled at all.
        let mut calls = 0;
        assert_eq!(
            poll_for(Duration::ZERO, far, || -> Option<()> {
                calls += 1;
                None
            }),
            None
        );
        assert_eq!(calls, 0);
    }

    #[test]
    fn agent_keys_round_trip() {
        let k = agent_key("sim", 0xabc);
        assert_eq!(k, "wmrun/sim/agent/0000000000000abc");
        assert_eq!(agent_of_key(&k), Some(0xabc));
        assert_eq!(agent_of_key("wmrun/sim/agent/zz"), None);
    }

    #[test]
    fn default_config_is_a_loopback_peer_and_files_are_read() {
        let net = NetConfig {
            zenoh_config: None,
            listen: Some(vec!["tcp/127.0.0.1:7999".into()]),
            connect: None,
            secret_file: None,
        };
        let c = net.to_zenoh().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert!(c.get_json("listen/endpoints").unwrap().contains("127.0.0.1:7999"));
        let dir = std::env::temp_dir().join(format!("wmrun-zenoh-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("z.json5");
        std::fs::write(&f, "{ mode: 'client', connect: { endpoints: ['tcp/127.0.0.1:7998'] } }").unwrap();
        let c = NetConfig {
            zenoh_config: Some(f.clone()),
            ..Default::default()
        }
        .to_zenoh()
        .unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"client\"");
        std::fs::write(&f, "{ mode: ").unwrap();
        let e = NetConfig {
            zenoh_config: Some(f),
            ..Default::default()
        }
        .to_zenoh()
        .unwrap_err();
        assert!(e.to_string().contains("cannot load zenoh config"), "{e}");
    }
}

//! [`RemoteEnv`]: an [`Env`] whose steps run in a lockstep simulator somewhere on the zenoh
//! network (`--env zenoh:<sim>`, or `zenoh:<pattern>` for one of several).
//!
//! Faults: a request that gets no answer within [`ZenohEnvConfig::timeout`] (or whose
//! simulator vanished, which zenoh reports at once) ends the running episode as
//! **truncated**, with the last observation repeated and `info.zenoh_lost` naming the
//! simulator; the loss is logged. The next `reset` waits up to
//! [`ZenohEnvConfig::reconnect_timeout`] for that simulator, or for a pattern any free one
//! with the same spaces, and carries on; a restarted simulator is used again. Replies that
//! cannot be decoded are rejected, logged and counted ([`RemoteEnv::rejections`]).

use crate::net::{Agent, RequestError, check_sim_name, is_pattern, pattern_chunk};
use crate::protocol::{Body, ErrorCode, Kind, Limits, Mode, SimInfo, VERSION, WireTensor};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use wm_core::{Env, EnvSpec, Error, Info, Result, Tensor, TensorView, TensorViewMut, Transition};
use wm_zenoh::session::{NetConfig, log};

/// Configuration of a `zenoh:` env (TOML section `[env]` with `name = "zenoh:<sim>"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohEnvConfig {
    /// The simulator's name, or a pattern with `*` (`car-*`, `*`) to take any free live
    /// simulator whose name matches; filled in from `zenoh:<id>`. Required.
    pub id: String,
    /// Endpoints of the simulators (or of a zenoh router) to connect to. Default
    /// `["tcp/127.0.0.1:7447"]` without `zenoh_config`, else the file's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub connect: Option<Vec<String>>,
    /// Endpoints to listen on. Default: none (or the file's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub listen: Option<Vec<String>>,
    /// A zenoh config file (JSON5) for anything else: client mode and routers, TLS, access
    /// control. `connect` and `listen`, when set, override its endpoints. Default unset.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub zenoh_config: Option<PathBuf>,
    /// A file holding the deployment's shared secret, which the simulators hold too
    /// (docs/PROTOCOL.md, "Sessions"). Default unset: the `WMRUN_ZENOH_SECRET` variable, or
    /// no secret.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub zenoh_secret_file: Option<PathBuf>,
    /// Seconds a request may go unanswered before the simulator counts as lost. Default 10.
    pub timeout: f64,
    /// Seconds to wait for a simulator when the env is made. Default 10.
    pub connect_timeout: f64,
    /// Seconds a `reset` after a lost simulator waits for it (or another match). Default 600.
    pub reconnect_timeout: f64,
    /// Largest message accepted, in bytes. Default 64 MiB.
    pub max_message_bytes: usize,
    /// Send `step` and `render` on paired topics when the simulator takes them (about half
    /// a query's round trip). Default true; false queries always.
    pub topics: bool,
    /// Microseconds an env waits for a `step` or `render` reply by polling (and yielding its
    /// core to any other runnable thread) before it sleeps. Default 1000; 0 sleeps at once.
    /// After a step that took longer than this the next one sleeps at once (a slow simulator),
    /// and a step within it turns polling back on.
    /// Waking a sleeping thread costs tens of microseconds on virtual machines, most of the
    /// lockstep round trip there (docs/RESULTS.md, "Simulators over zenoh"); polling keeps the
    /// core awake for the reply, at the price of CPU time while it waits.
    pub spin_us: u64,
}

impl Default for ZenohEnvConfig {
    fn default() -> Self {
        ZenohEnvConfig {
            id: String::new(),
            connect: None,
            listen: None,
            zenoh_config: None,
            zenoh_secret_file: None,
            timeout: 10.0,
            connect_timeout: 10.0,
            reconnect_timeout: 600.0,
            max_message_bytes: crate::protocol::DEFAULT_MAX_MESSAGE_BYTES,
            topics: true,
            spin_us: 1000,
        }
    }
}

impl ZenohEnvConfig {
    /// Checks the values and fills in the default endpoint.
    pub fn resolved(mut self) -> Result<Self> {
        if self.id.is_empty() {
            return Err(Error::config(
                "id",
                "missing: name the simulator, `zenoh:<sim>` or `zenoh:<pattern>`",
            ));
        }
        pattern_chunk(&self.id)?;
        if !is_pattern(&self.id) {
            check_sim_name(&self.id)?;
        }
        for (k, v) in [
            ("timeout", self.timeout),
            ("connect_timeout", self.connect_timeout),
            ("reconnect_timeout", self.reconnect_timeout),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::config(
                    k,
                    format!("must be a positive number of seconds, got {v}"),
                ));
            }
        }
        if self.spin_us > 1_000_000 {
            return Err(Error::config(
                "spin_us",
                format!(
                    "{} microseconds of polling per reply is more than a second; use 0 to 1000000",
                    self.spin_us
                ),
            ));
        }
        if self.max_message_bytes < 1024 {
            return Err(Error::config("max_message_bytes", "must be at least 1024"));
        }
        if self.zenoh_config.is_none() && self.connect.is_none() {
            self.connect = Some(vec![crate::net::DEFAULT_ENDPOINT.to_string()]);
        }
        if let Some(p) = &self.zenoh_secret_file {
            wm_zenoh::auth::Secret::from_file(p)?;
        }
        Ok(self)
    }

    /// The network part.
    pub fn net(&self) -> NetConfig {
        NetConfig {
            zenoh_config: self.zenoh_config.clone(),
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            secret_file: self.zenoh_secret_file.clone(),
        }
    }
}

fn secs(s: f64) -> Duration {
    Duration::from_secs_f64(s)
}

/// The same spaces (what an agent relies on): a replacement simulator must match.
fn compatible(a: &EnvSpec, b: &EnvSpec) -> Option<String> {
    if a.observation_space != b.observation_space {
        return Some("another observation space".into());
    }
    if a.action_space != b.action_space {
        return Some("another action space".into());
    }
    if a.render_size != b.render_size {
        return Some("another render size".into());
    }
    None
}

/// Asks simulator `sim` for its description.
pub fn fetch_spec(agent: &Agent, sim: &str, timeout: Duration, limits: Limits) -> Result<SimInfo> {
    agent
        .request(sim, &Body::SpecRequest, Kind::Spec, timeout, limits, |m| match m.body {
            Body::Spec(info) => Ok(*info),
            _ => unreachable!("the kind was checked"),
        })
        .map_err(|e| e.into_error(sim))
}

enum OpenError {
    /// Worth trying again later (not there, busy during a reconnect, other spec).
    Retry(String),
    /// Another agent drives it.
    Busy(String),
    /// Never going to work (streaming mode, protocol version).
    Fatal(Error),
}

/// A lockstep simulator driven over zenoh, as an env.
pub struct RemoteEnv {
    agent: Arc<Agent>,
    cfg: ZenohEnvConfig,
    limits: Limits,
    spec: EnvSpec,
    sim: Option<String>,
    episode: u64,
    steps: u64,
    last_obs: Tensor,
    lost_at: Option<Instant>,
    losses: u64,
    closed: bool,
    /// The simulator driven now takes paired topics (and the config allows them).
    topics: bool,
    /// How long the last `step` took (the next one polls only if it was within `spin_us`).
    last_step: Duration,
}

impl std::fmt::Debug for RemoteEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteEnv")
            .field("target", &self.cfg.id)
            .field("sim", &self.sim)
            .finish()
    }
}

impl RemoteEnv {
    /// Connects to the simulator named by `cfg.id` (or one free match of a pattern), through
    /// the process's shared [`Agent`] for the config's network settings.
    pub fn new(cfg: ZenohEnvConfig) -> Result<Self> {
        let cfg = cfg.resolved()?;
        let agent = Agent::shared(&cfg.net())?;
        Self::with_agent(agent, cfg)
    }

    /// Connects through a given agent (tests use two agents in one process).
    pub fn with_agent(agent: Arc<Agent>, cfg: ZenohEnvConfig) -> Result<Self> {
        let cfg = cfg.resolved()?;
        let limits = Limits {
            max_message_bytes: cfg.max_message_bytes,
        };
        let mut env = RemoteEnv {
            agent,
            limits,
            spec: EnvSpec {
                id: String::new(),
                observation_space: wm_core::Space::discrete(1),
                action_space: wm_core::Space::discrete(1),
                render_size: None,
                max_episode_steps: None,
                deterministic: false,
                metadata: Info::new(),
            },
            sim: None,
            episode: 0,
            steps: 0,
            last_obs: Tensor::zeros(wm_core::DType::I64, &[]),
            lost_at: None,
            losses: 0,
            closed: false,
            topics: false,
            last_step: Duration::ZERO,
            cfg,
        };
        let deadline = Instant::now() + secs(env.cfg.connect_timeout);
        let (sim, info) = env.acquire(deadline, None)?;
        env.topics = info.topics && env.cfg.topics;
        env.spec = info.spec;
        env.last_obs = env.spec.observation_space.zeros();
        env.sim = Some(sim);
        Ok(env)
    }

    /// The simulator this env drives now (`None` while it waits for a lost one).
    pub fn sim(&self) -> Option<&str> {
        self.sim.as_deref()
    }

    /// How many times a simulator was lost.
    pub fn losses(&self) -> u64 {
        self.losses
    }

    /// Replies rejected by this env's agent (shared by the envs of the agent).
    pub fn rejections(&self) -> &crate::protocol::Rejections {
        &self.agent.rejections
    }

    /// How long to poll for the next `step` or `render` reply: `spin_us`, unless the last step
    /// took longer than that (a slow simulator: polling would only burn CPU; sleeping costs
    /// little beside its step). A step within `spin_us` again turns polling back on.
    fn spin(&self) -> Duration {
        spin_after(self.cfg.spin_us, self.last_step)
    }

    fn timeout(&self) -> Duration {
        secs(self.cfg.timeout)
    }

    /// Finds and opens a simulator: `cfg.id` itself, or a free match of the pattern. With
    /// `like`, only a simulator with those spaces (a replacement) will do.
    fn acquire(&self, deadline: Instant, like: Option<&EnvSpec>) -> Result<(String, SimInfo)> {
        let target = self.cfg.id.clone();
        let pattern = is_pattern(&target);
        let mut notes: Vec<String>;
        loop {
            notes = Vec::new();
            let candidates = if pattern {
                self.agent
                    .list_sims(&target, self.timeout().min(Duration::from_secs(2)))?
            } else {
                vec![target.clone()]
            };
            if candidates.is_empty() {
                notes.push(format!("no live simulator matches `{target}`"));
            }
            for sim in candidates {
                if pattern && self.agent.claims(&sim) > 0 {
                    notes.push(format!("`{sim}` is used by another env of this process"));
                    continue;
                }
                match self.open(&sim, like, pattern) {
                    Ok(info) => return Ok((sim, info)),
                    Err(OpenError::Fatal(e)) => return Err(e),
                    Err(OpenError::Busy(m)) if !pattern && like.is_none() => {
                        return Err(Error::other(format!("simulator `{sim}` is busy: {m}")));
                    }
                    Err(OpenError::Busy(m)) => notes.push(format!("`{sim}` is busy: {m}")),
                    Err(OpenError::Retry(m)) => notes.push(m),
                }
            }
            if Instant::now() >= deadline {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let waited = if like.is_some() {
            self.cfg.reconnect_timeout
        } else {
            self.cfg.connect_timeout
        };
        let what = if pattern {
            format!("no free simulator matching `{target}`")
        } else {
            format!("simulator `{target}` did not answer")
        };
        Err(Error::other(format!(
            "{what} within {waited} s ({}): {}. Start one with `wmrun serve --env ENV --name NAME` or \
             examples/python-sim, and point env.connect (or env.zenoh_config) at it",
            self.agent.net().describe(),
            notes.join("; ")
        )))
    }

    fn open(&self, sim: &str, like: Option<&EnvSpec>, exclusive: bool) -> std::result::Result<SimInfo, OpenError> {
        let t = self.timeout().min(Duration::from_secs(2));
        let info = match self
            .agent
            .request(sim, &Body::SpecRequest, Kind::Spec, t, self.limits, |m| match m.body {
                Body::Spec(info) => Ok(*info),
                _ => unreachable!("the kind was checked"),
            }) {
            Ok(i) => i,
            Err(RequestError::Lost(why)) => return Err(OpenError::Retry(format!("`{sim}`: {why}"))),
            Err(RequestError::Failed(e)) => return Err(OpenError::Fatal(e)),
            Err(RequestError::Remote { code, message }) => {
                return Err(OpenError::Fatal(code.to_error(sim, &message)));
            }
        };
        if info.protocol != VERSION {
            return Err(OpenError::Fatal(Error::other(format!(
                "simulator `{sim}` speaks wmrun zenoh protocol version {}, this wmrun speaks version {VERSION}",
                info.protocol
            ))));
        }
        if info.mode != Mode::Lockstep {
            return Err(OpenError::Fatal(Error::other(format!(
                "simulator `{sim}` runs in {} mode; zenoh: envs drive lockstep simulators (use \
                 wm_env_zenoh::StreamClient for streaming ones, or restart it in lockstep mode)",
                info.mode
            ))));
        }
        // A rogue or broken simulator must not make this agent allocate what it declares, nor
        // hold it in a session: its sizes are checked before anything else.
        if let Err(e) = check_sizes(sim, &info.spec, self.cfg.max_message_bytes) {
            return Err(OpenError::Fatal(e));
        }
        if info.secret && !self.agent.has_secret() {
            return Err(OpenError::Fatal(Error::other(format!(
                "simulator `{sim}` requires the deployment's shared secret: give this agent the same secret as the \
                 simulator (env.zenoh_secret_file = \"PATH\", or the {} variable)",
                wm_zenoh::auth::SECRET_ENV
            ))));
        }
        if let Some(why) = like.and_then(|s| compatible(s, &info.spec)) {
            return Err(OpenError::Retry(format!("`{sim}` has {why}; skipped")));
        }
        match self.agent.claim(sim, exclusive) {
            Ok(true) => {}
            Ok(false) => {
                return Err(OpenError::Retry(format!(
                    "`{sim}` is used by another env of this process"
                )));
            }
            Err(e) => return Err(OpenError::Fatal(e)),
        }
        if info.topics && self.cfg.topics {
            self.agent.prepare_topics(sim);
        }
        match self.agent.open_session(sim, t, self.limits) {
            Ok(()) => Ok(info),
            Err(e) => {
                self.agent.release(sim);
                Err(match e {
                    RequestError::Remote {
                        code: ErrorCode::Busy,
                        message,
                    } => OpenError::Busy(message),
                    RequestError::Remote {
                        code: ErrorCode::Unauthenticated,
                        message,
                    } => OpenError::Fatal(Error::other(format!("simulator `{sim}` refused this agent: {message}"))),
                    RequestError::Remote { code, message } => OpenError::Fatal(code.to_error(sim, &message)),
                    RequestError::Lost(why) => OpenError::Retry(format!("`{sim}`: {why}")),
                    RequestError::Failed(e) => OpenError::Fatal(e),
                })
            }
        }
    }

    /// Marks the simulator lost (logged); the next `reset` looks for it again.
    fn lose(&mut self, why: &str, during: &str) {
        if let Some(sim) = self.sim.take() {
            self.agent.release(&sim);
            self.losses += 1;
            self.lost_at = Some(Instant::now());
            log(format!(
                "simulator `{sim}` lost {during}: {why}. Ending the episode as truncated; waiting up to {} s for {}",
                self.cfg.reconnect_timeout,
                if is_pattern(&self.cfg.id) {
                    format!("a free simulator matching `{}`", self.cfg.id)
                } else {
                    "it to come back".into()
                }
            ));
        }
    }

    fn reconnect(&mut self, deadline: Instant) -> Result<()> {
        let (sim, info) = self.acquire(deadline, Some(&self.spec.clone()))?;
        self.topics = info.topics && self.cfg.topics;
        let after = self.lost_at.map(|t| t.elapsed().as_secs_f64()).unwrap_or(0.0);
        log(format!("simulator `{sim}` answered after {after:.1} s: carrying on"));
        self.sim = Some(sim);
        Ok(())
    }

    fn lost_means_retry(e: &RequestError) -> bool {
        matches!(
            e,
            RequestError::Lost(_)
                | RequestError::Remote {
                    code: ErrorCode::NotOpen | ErrorCode::Busy,
                    ..
                }
        )
    }

    fn why(e: &RequestError) -> String {
        match e {
            RequestError::Lost(w) => w.clone(),
            RequestError::Remote { message, .. } => message.clone(),
            RequestError::Failed(e) => e.to_string(),
        }
    }
}

/// Refuses a spec whose observations or frames could not arrive in a message of
/// `max_bytes` (or whose sizes overflow), before anything is allocated for them: a rogue
/// or broken simulator must not make the agent allocate what it declares.
fn check_sizes(sim: &str, spec: &EnvSpec, max_bytes: usize) -> Result<()> {
    let bytes = |dims: &[usize], elem: usize| dims.iter().try_fold(elem, |a, &d| a.checked_mul(d));
    let space = &spec.observation_space;
    let obs = bytes(&space.shape(), space.dtype().size());
    let frame = spec.render_size.map(|[h, w]| bytes(&[h, w], 3));
    for (what, size) in [("observations", Some(obs)), ("rendered frames", frame)] {
        match size {
            Some(Some(n)) if n <= max_bytes => {}
            Some(n) => {
                return Err(Error::Shape(format!(
                    "simulator `{sim}` declares {what} of {} bytes, more than the {max_bytes} a message may \
                     carry (env.max_message_bytes); raise that key if the simulator is right",
                    n.map_or("more than fit in memory".to_string(), |n| n.to_string())
                )));
            }
            None => {}
        }
    }
    Ok(())
}

impl Env for RemoteEnv {
    fn spec(&self) -> EnvSpec {
        self.spec.clone()
    }

    fn reset(&mut self, seed: Option<u64>, options: &Info, mut obs: TensorViewMut<'_>) -> Result<Info> {
        if self.closed {
            return Err(Error::other("this zenoh env was closed"));
        }
        let deadline = Instant::now() + secs(self.cfg.reconnect_timeout);
        loop {
            if self.sim.is_none() {
                self.reconnect(deadline)?;
            }
            let sim = self.sim.clone().expect("connected");
            let body = Body::Reset {
                seed,
                options: options.clone(),
            };
            let t = self.timeout();
            let last = &mut self.last_obs;
            let r = self.agent.request(&sim, &body, Kind::ResetReply, t, self.limits, |m| {
                let Body::ResetReply { episode, obs: o, info } = m.body else {
                    unreachable!("the kind was checked")
                };
                o.write_into(&mut obs)?;
                last.view_mut().copy_from(obs.as_view())?;
                Ok((episode, info))
            });
            match r {
                Ok((episode, info)) => {
                    self.episode = episode;
                    self.steps = 0;
                    return Ok(info);
                }
                Err(e) if Self::lost_means_retry(&e) => {
                    if matches!(
                        e,
                        RequestError::Remote {
                            code: ErrorCode::NotOpen,
                            ..
                        }
                    ) {
                        self.agent.forget_session(&sim);
                    }
                    self.lose(&Self::why(&e), "during reset")
                }
                // A reset starts an episode, so no conforming simulator calls it stale.
                Err(RequestError::Remote {
                    code: ErrorCode::Stale,
                    message,
                }) => {
                    return Err(Error::other(format!(
                        "simulator `{sim}` broke the protocol: it answered a reset with a stale-episode \
                         error ({message}), which only a step can get; check the simulator's code"
                    )));
                }
                Err(e) => return Err(e.into_error(&sim)),
            }
        }
    }

    fn step(&mut self, action: TensorView<'_>, mut obs: TensorViewMut<'_>) -> Result<Transition> {
        let Some(sim) = self.sim.clone() else {
            return Err(Error::NeedsReset("the simulator was lost; reset() reconnects".into()));
        };
        let body = Body::Step {
            episode: self.episode,
            action: WireTensor::View(action),
        };
        let t = self.timeout();
        let (topics, spin) = (self.topics, self.spin());
        let started = Instant::now();
        let last = &mut self.last_obs;
        let r = self
            .agent
            .request_via(&sim, &body, Kind::StepReply, t, self.limits, topics, spin, |m| {
                let Body::StepReply {
                    reward,
                    terminated,
                    truncated,
                    obs: o,
                    info,
                } = m.body
                else {
                    unreachable!("the kind was checked")
                };
                o.write_into(&mut obs)?;
                last.view_mut().copy_from(obs.as_view())?;
                Ok(Transition {
                    reward,
                    terminated,
                    truncated,
                    info,
                })
            });
        self.last_step = started.elapsed();
        match r {
            Ok(t) => {
                self.steps += 1;
                Ok(t)
            }
            Err(e) if Self::lost_means_retry(&e) => {
                if matches!(
                    e,
                    RequestError::Remote {
                        code: ErrorCode::NotOpen,
                        ..
                    }
                ) {
                    self.agent.forget_session(&sim);
                }
                let during = format!("at step {} of an episode", self.steps + 1);
                self.lose(&Self::why(&e), &during);
                obs.copy_from(self.last_obs.view())?;
                let mut info = Info::new();
                info.insert("zenoh_lost".into(), sim.clone().into());
                Ok(Transition {
                    reward: 0.0,
                    terminated: false,
                    truncated: true,
                    info,
                })
            }
            Err(RequestError::Remote {
                code: ErrorCode::Stale,
                message,
            }) => Err(Error::other(format!(
                "simulator `{sim}`: {message}. Several envs of this process share it (run.num_envs > 1?): start one \
                 simulator per env and name them with a pattern, e.g. zenoh:{sim}-*"
            ))),
            Err(e) => Err(e.into_error(&sim)),
        }
    }

    fn render(&mut self, mut frame: TensorViewMut<'_>) -> Result<()> {
        let Some(sim) = self.sim.clone() else {
            return Err(Error::other("the simulator was lost; reset() reconnects"));
        };
        let (t, topics, spin) = (self.timeout(), self.topics, self.spin());
        self.agent
            .request_via(&sim, &Body::Render, Kind::Frame, t, self.limits, topics, spin, |m| {
                let Body::Frame { frame: f } = m.body else {
                    unreachable!("the kind was checked")
                };
                f.write_into(&mut frame)
            })
            .map_err(|e| e.into_error(&sim))
    }

    fn close(&mut self) -> Result<()> {
        if self.closed {
            return Ok(());
        }
        self.closed = true;
        if let Some(sim) = self.sim.take() {
            // Only the last env of this agent holding the simulator releases it.
            if self.agent.claims(&sim) == 1 {
                let t = self.timeout().min(Duration::from_secs(1));
                let _ = self
                    .agent
                    .request(&sim, &Body::Close, Kind::Ok, t, self.limits, |_| Ok(()));
            }
            self.agent.release(&sim);
        }
        Ok(())
    }
}

impl Drop for RemoteEnv {
    fn drop(&mut self) {
        let _ = self.close();
    }
}

/// [`RemoteEnv`]'s polling time for a request after a step that took `last_step`.
fn spin_after(spin_us: u64, last_step: Duration) -> Duration {
    let spin = Duration::from_micros(spin_us);
    if last_step <= spin { spin } else { Duration::ZERO }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polling_stops_after_a_slow_step_and_resumes_after_a_fast_one() {
        let us = Duration::from_micros;
        assert_eq!(spin_after(1000, Duration::ZERO), us(1000), "the first step polls");
        assert_eq!(spin_after(1000, us(80)), us(1000));
        assert_eq!(spin_after(1000, us(1000)), us(1000));
        assert_eq!(
            spin_after(1000, us(6000)),
            Duration::ZERO,
            "a slow simulator: sleep at once"
        );
        assert_eq!(spin_after(0, Duration::ZERO), Duration::ZERO, "spin_us = 0 never polls");
    }

    fn cfg(id: &str) -> ZenohEnvConfig {
        ZenohEnvConfig {
            id: id.into(),
            ..Default::default()
        }
    }

    #[test]
    fn config_is_checked_and_names_the_key() {
        let ok = cfg("sim").resolved().unwrap();
        assert_eq!(ok.connect, Some(vec![crate::net::DEFAULT_ENDPOINT.to_string()]));
        assert_eq!(ok.spin_us, 1000);
        let bad = |c: ZenohEnvConfig, key: &str| {
            let e = c.resolved().unwrap_err().to_string();
            assert!(e.contains(key), "{key}: {e}");
        };
        bad(cfg(""), "id");
        bad(cfg("a/b"), "id");
        bad(
            ZenohEnvConfig {
                timeout: 0.0,
                ..cfg("sim")
            },
            "timeout",
        );
        bad(
            ZenohEnvConfig {
                reconnect_timeout: f64::NAN,
                ..cfg("sim")
            },
            "reconnect_timeout",
        );
        bad(
            ZenohEnvConfig {
                spin_us: 2_000_000,
                ..cfg("sim")
            },
            "spin_us",
        );
        bad(
            ZenohEnvConfig {
                max_message_bytes: 10,
                ..cfg("sim")
            },
            "max_message_bytes",
        );
        assert!(
            ZenohEnvConfig {
                spin_us: 0,
                ..cfg("sim")
            }
            .resolved()
            .is_ok()
        );
        // A misspelt key is refused by name.
        let e = serde_json::from_value::<ZenohEnvConfig>(serde_json::json!({"id": "sim", "spin": 5})).unwrap_err();
        assert!(e.to_string().contains("spin"), "{e}");
    }
}

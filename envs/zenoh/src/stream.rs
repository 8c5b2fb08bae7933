//! [`StreamClient`]: the agent side of streaming mode, for real-time simulators that publish
//! observations at their own rate and apply the latest action they received.

use crate::net::{Agent, stream_action_key, stream_obs_key};
use crate::protocol::{Body, Limits, Message, Mode, Reason, SimInfo, WireTensor, decode, encode_sealed};
use crate::remote::fetch_spec;
use std::sync::Arc;
use std::time::{Duration, Instant};
use wm_core::{EnvSpec, Error, Info, Result, Tensor, TensorView};
use wm_zenoh::auth::SessionKey;
use wm_zenoh::session::log;
use zenoh::Wait;
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::sample::Sample;

/// One observation a streaming simulator published.
#[derive(Clone, Debug)]
pub struct StreamObs {
    /// Its sequence number (the simulator numbers its observations from 1).
    pub seq: u64,
    /// The simulator's episode id.
    pub episode: u64,
    /// Steps taken in the episode (0 right after a reset).
    pub step: u64,
    /// Sequence number of the last action the simulator applied (0 before any).
    pub action_seq: u64,
    /// Reward of the last step.
    pub reward: f64,
    /// The last step ended the episode by termination.
    pub terminated: bool,
    /// The last step cut the episode short.
    pub truncated: bool,
    /// The observation.
    pub obs: Tensor,
    /// The step info.
    pub info: Info,
}

/// Subscribes to a streaming simulator's observations and publishes actions to it, in a
/// session it opens as a lockstep env does: the simulator applies only this client's actions
/// until it is dropped (which closes the session), and every observation it takes is sealed
/// with the session's key.
pub struct StreamClient {
    agent: Arc<Agent>,
    sim: String,
    info: SimInfo,
    limits: Limits,
    /// The session's key: actions are sealed with it, observations must be.
    key: SessionKey,
    publisher: Publisher<'static>,
    subscriber: Subscriber<RingChannelHandler<Sample>>,
}

impl std::fmt::Debug for StreamClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamClient").field("sim", &self.sim).finish()
    }
}

impl StreamClient {
    /// Connects to streaming simulator `sim` (waiting up to `timeout` for its spec). Only the
    /// 16 newest observations are kept if they are not received fast enough.
    pub fn connect(agent: Arc<Agent>, sim: &str, timeout: Duration, limits: Limits) -> Result<Self> {
        let deadline = Instant::now() + timeout;
        let info = loop {
            match fetch_spec(&agent, sim, Duration::from_millis(500).min(timeout), limits) {
                Ok(i) => break i,
                Err(e) if Instant::now() >= deadline => return Err(e),
                Err(_) => std::thread::sleep(Duration::from_millis(100)),
            }
        };
        if info.mode != Mode::Streaming {
            return Err(Error::other(format!(
                "simulator `{sim}` runs in {} mode, not streaming; drive it with the zenoh:{sim} env",
                info.mode
            )));
        }
        // The session: the simulator applies only the actions of the agent that opened it.
        match agent.claim(sim, true) {
            Ok(true) => {}
            Ok(false) => {
                return Err(Error::other(format!(
                    "simulator `{sim}` is already streamed by this process: one client per simulator"
                )));
            }
            Err(e) => return Err(e),
        }
        let left = deadline
            .saturating_duration_since(Instant::now())
            .max(Duration::from_secs(1));
        if let Err(e) = agent.open_session(sim, left, limits) {
            agent.release(sim);
            return Err(e.into_error(sim));
        }
        let key = agent.session_key(sim).expect("just opened");
        let s = agent.session().clone();
        let zerr = |what: &str, e: zenoh::Error| Error::other(format!("simulator `{sim}`: cannot {what}: {e}"));
        let subscriber = s
            .declare_subscriber(stream_obs_key(sim))
            .with(RingChannel::new(16))
            .wait()
            .map_err(|e| zerr("subscribe to observations", e));
        let publisher = s
            .declare_publisher(stream_action_key(sim))
            .express(true)
            .wait()
            .map_err(|e| zerr("declare the action publisher", e));
        let (subscriber, publisher) = match (subscriber, publisher) {
            (Ok(s), Ok(p)) => (s, p),
            (Err(e), _) | (_, Err(e)) => {
                agent.release(sim);
                return Err(e);
            }
        };
        Ok(StreamClient {
            agent,
            sim: sim.to_string(),
            info,
            limits,
            key,
            publisher,
            subscriber,
        })
    }

    /// The simulator's spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.info.spec
    }

    /// The simulator's rate, observations per second.
    pub fn rate_hz(&self) -> Option<f64> {
        self.info.rate_hz
    }

    /// Publishes an action; returns its sequence number (observations report the last one
    /// applied in [`StreamObs::action_seq`]).
    pub fn send_action(&mut self, action: TensorView<'_>) -> Result<u64> {
        if let Some(why) = self.info.spec.action_space.why_not_contains(action) {
            return Err(Error::Shape(format!("action for simulator `{}`: {why}", self.sim)));
        }
        let seq = self.agent.next_seq();
        let body = Body::StreamAction {
            action: WireTensor::View(action),
        };
        self.publisher
            .put(encode_sealed(seq, self.agent.id(), &body, Some(&self.key)))
            .wait()
            .map_err(|e| Error::other(format!("cannot publish an action to `{}`: {e}", self.sim)))?;
        Ok(seq)
    }

    /// The next observation, waiting at most `timeout`; `None` if none came. Messages that do
    /// not decode are rejected, logged and counted in the agent's rejections.
    pub fn recv(&self, timeout: Duration) -> Result<Option<StreamObs>> {
        let deadline = Instant::now() + timeout;
        loop {
            let sample = match self.subscriber.recv_deadline(deadline) {
                Ok(Some(s)) => s,
                Ok(None) => return Ok(None),
                Err(e) => return Err(Error::other(format!("observation stream of `{}` ended: {e}", self.sim))),
            };
            let bytes = sample.payload().to_bytes();
            let (reason, why) = match decode(&bytes, self.limits) {
                // Observations published before the session began (or for nobody) are not
                // this client's: skipped, not rejected.
                Ok(m) if m.header.agent != self.agent.id() => continue,
                Ok(m) if !m.header.sealed || self.key.open(&bytes).is_none() => (
                    Reason::Unauthenticated,
                    format!(
                        "an observation in this session's name that {}",
                        if m.header.sealed {
                            "the session's key did not seal"
                        } else {
                            "is not sealed"
                        }
                    ),
                ),
                Ok(Message {
                    header,
                    body:
                        Body::StreamObs {
                            episode,
                            step,
                            action_seq,
                            reward,
                            terminated,
                            truncated,
                            obs,
                            info,
                        },
                }) => {
                    let mut buf = self.info.spec.observation_space.zeros();
                    match obs.write_into(&mut buf.view_mut()) {
                        Ok(()) => {
                            return Ok(Some(StreamObs {
                                seq: header.seq,
                                episode,
                                step,
                                action_seq,
                                reward,
                                terminated,
                                truncated,
                                obs: buf,
                                info,
                            }));
                        }
                        Err(e) => (Reason::Unexpected, e.to_string()),
                    }
                }
                Ok(m) => (
                    Reason::Unexpected,
                    format!("a {:?} message on the observation topic", m.header.kind),
                ),
                Err(e) => (e.reason(), e.to_string()),
            };
            let n = self.agent.rejections.count(reason);
            log(format!(
                "rejected an observation from `{}` ({}): {why} [{n} rejected so far]",
                self.sim,
                reason.name()
            ));
        }
    }
}

impl Drop for StreamClient {
    /// Closes the session, so that the simulator is free for another agent at once.
    fn drop(&mut self) {
        let t = Duration::from_secs(1);
        let _ = self.agent.request(
            &self.sim,
            &Body::Close,
            crate::protocol::Kind::Ok,
            t,
            self.limits,
            |_| Ok(()),
        );
        self.agent.release(&self.sim);
    }
}

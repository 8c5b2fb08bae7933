//! The wire format of wmrun's zenoh protocol, version [`VERSION`] (`docs/PROTOCOL.md` is the
//! specification; this module is its reference implementation).
//!
//! Every message is one zenoh payload: a fixed 24-byte header, then a body whose layout
//! depends on the message kind. All integers and floats are little-endian.
//!
//! ```text
//! header: magic b"WMZN" | version u16 | kind u16 | seq u64 | agent u64
//! sealed: the kind's top bit (0x8000) set and a 16-byte tag after the body
//! str:    len u32 | UTF-8 bytes                      (JSON objects travel as str)
//! tensor: dtype u8 (0 u8, 1 f32, 2 i64) | ndim u8 | ndim x dim u32 | raw element bytes
//! ```
//!
//! Messages of a session (an agent's `reset`, `step`, `render` and `close` after `open`, and
//! the simulator's replies to them) are *sealed*: they end with a [`wm_zenoh::auth::Tag`] under
//! the session's key, which [`decode`] does not check ([`Header::sealed`] says one is there;
//! [`wm_zenoh::auth::SessionKey::open`] checks it on the raw bytes).
//!
//! Decoding never panics and never trusts a length: every declared size is checked against
//! the bytes that are really there and against [`Limits`], and anything wrong is a
//! [`DecodeError`] whose [`DecodeError::reason`] is one of the counted [`Reason`]s.

use serde::{Deserialize, Serialize};
use std::fmt;
use wm_core::{EnvSpec, Error, Info};
use wm_zenoh::auth::{Accept, Hello, SessionKey, TAG_LEN};
/// The wire primitives this protocol shares with the learner's (`wm_zenoh::wire`).
pub use wm_zenoh::wire::{
    DEFAULT_MAX_MESSAGE_BYTES, DecodeError, Limits, MAX_NDIM, Reason, Rejections, SEALED, WireTensor,
};
use wm_zenoh::wire::{Reader, put_str, put_tensor};

/// The first four bytes of every message.
pub const MAGIC: [u8; 4] = *b"WMZN";
/// The protocol version this crate speaks; a message of another version is rejected.
pub const VERSION: u16 = 2;
/// The protocol's name in a version error.
pub const PROTOCOL_NAME: &str = "the wmrun zenoh protocol";
/// The handshake label of the simulator protocol (domain separation from the learner's).
pub const SIM_LABEL: &str = "wmrun-sim-2";
/// Size of the fixed header in bytes.
pub const HEADER_LEN: usize = 24;

/// The kind of a message (header field `kind`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kind {
    /// Agent asks for the simulator's spec (empty body).
    SpecRequest,
    /// The simulator's [`SimInfo`] as JSON.
    Spec,
    /// Agent asks to drive the simulator (body: the agent's name and its handshake hello).
    Open,
    /// Success without data (reply to `Close`).
    Ok,
    /// The simulator's answer to `Open`: its handshake accept (the session starts).
    Opened,
    /// Start an episode (body: optional seed, options JSON).
    Reset,
    /// First observation of an episode.
    ResetReply,
    /// Apply an action (body: episode id, action tensor).
    Step,
    /// Reward, flags and the next observation.
    StepReply,
    /// Ask for an RGB frame (empty body).
    Render,
    /// An RGB frame.
    Frame,
    /// Agent releases the simulator (empty body).
    Close,
    /// A request failed (body: error code, message).
    Error,
    /// Streaming mode: an observation published by the simulator at its own rate.
    StreamObs,
    /// Streaming mode: an action published by the agent.
    StreamAction,
}

impl Kind {
    /// The `kind` field's value.
    pub fn code(self) -> u16 {
        match self {
            Kind::SpecRequest => 1,
            Kind::Spec => 2,
            Kind::Open => 3,
            Kind::Ok => 4,
            Kind::Reset => 5,
            Kind::ResetReply => 6,
            Kind::Step => 7,
            Kind::StepReply => 8,
            Kind::Render => 9,
            Kind::Frame => 10,
            Kind::Close => 11,
            Kind::Opened => 12,
            Kind::Error => 15,
            Kind::StreamObs => 20,
            Kind::StreamAction => 21,
        }
    }

    /// The kind of a `kind` field's value, if it is one.
    pub fn from_code(code: u16) -> Option<Kind> {
        Some(match code {
            1 => Kind::SpecRequest,
            2 => Kind::Spec,
            3 => Kind::Open,
            4 => Kind::Ok,
            5 => Kind::Reset,
            6 => Kind::ResetReply,
            7 => Kind::Step,
            8 => Kind::StepReply,
            9 => Kind::Render,
            10 => Kind::Frame,
            11 => Kind::Close,
            12 => Kind::Opened,
            15 => Kind::Error,
            20 => Kind::StreamObs,
            21 => Kind::StreamAction,
            _ => return None,
        })
    }

    /// For a lockstep request, the last chunk of the key expression it is sent to
    /// (`wmrun/<sim>/<op>`); `None` for replies and streaming messages.
    pub fn op(self) -> Option<&'static str> {
        Some(match self {
            Kind::SpecRequest => "spec",
            Kind::Open => "open",
            Kind::Reset => "reset",
            Kind::Step => "step",
            Kind::Render => "render",
            Kind::Close => "close",
            _ => return None,
        })
    }

    /// The request kind sent to key chunk `op`, the inverse of [`Kind::op`].
    pub fn from_op(op: &str) -> Option<Kind> {
        [
            Kind::SpecRequest,
            Kind::Open,
            Kind::Reset,
            Kind::Step,
            Kind::Render,
            Kind::Close,
        ]
        .into_iter()
        .find(|k| k.op() == Some(op))
    }
}

/// Why a request failed (the `code` of an [`Body::Error`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorCode {
    /// The request could not be decoded.
    Malformed,
    /// The request speaks another protocol version.
    Version,
    /// Another agent drives this lockstep simulator.
    Busy,
    /// The agent has not opened the simulator (or lost it): send `Open` first.
    NotOpen,
    /// The env failed; the message is its error.
    Env,
    /// `step` without a running episode.
    NeedsReset,
    /// The simulator does not do that (e.g. render).
    Unsupported,
    /// The action has the wrong shape or dtype.
    Shape,
    /// The step is for an episode that is no longer current (another env of the same agent
    /// reset the simulator).
    Stale,
    /// The env produced or received an invalid value.
    InvalidValue,
    /// The handshake or a tag did not verify: another secret, no secret where one is
    /// required, or a message not sealed with the session's key.
    Unauthenticated,
    /// A code this version does not know.
    Unknown(u16),
}

impl ErrorCode {
    /// The wire value.
    pub fn code(self) -> u16 {
        match self {
            ErrorCode::Malformed => 1,
            ErrorCode::Version => 2,
            ErrorCode::Busy => 3,
            ErrorCode::NotOpen => 4,
            ErrorCode::Env => 5,
            ErrorCode::NeedsReset => 6,
            ErrorCode::Unsupported => 7,
            ErrorCode::Shape => 8,
            ErrorCode::Stale => 9,
            ErrorCode::InvalidValue => 10,
            ErrorCode::Unauthenticated => 11,
            ErrorCode::Unknown(c) => c,
        }
    }

    /// The code of a wire value.
    pub fn from_code(code: u16) -> ErrorCode {
        match code {
            1 => ErrorCode::Malformed,
            2 => ErrorCode::Version,
            3 => ErrorCode::Busy,
            4 => ErrorCode::NotOpen,
            5 => ErrorCode::Env,
            6 => ErrorCode::NeedsReset,
            7 => ErrorCode::Unsupported,
            8 => ErrorCode::Shape,
            9 => ErrorCode::Stale,
            10 => ErrorCode::InvalidValue,
            11 => ErrorCode::Unauthenticated,
            c => ErrorCode::Unknown(c),
        }
    }

    /// The code for an env error.
    pub fn of_error(e: &Error) -> ErrorCode {
        match e {
            Error::NeedsReset(_) => ErrorCode::NeedsReset,
            Error::Unsupported(_) => ErrorCode::Unsupported,
            Error::Shape(_) => ErrorCode::Shape,
            Error::InvalidValue(_) => ErrorCode::InvalidValue,
            _ => ErrorCode::Env,
        }
    }

    /// The wm-core error an agent reports for this code and message from simulator `sim`.
    pub fn to_error(self, sim: &str, message: &str) -> Error {
        let m = format!("simulator `{sim}`: {message}");
        match self {
            ErrorCode::NeedsReset => Error::NeedsReset(m),
            ErrorCode::Unsupported => Error::Unsupported(m),
            ErrorCode::Shape => Error::Shape(m),
            ErrorCode::InvalidValue => Error::InvalidValue(m),
            _ => Error::Other(m),
        }
    }
}

/// What a simulator says about itself in its [`Body::Spec`] reply.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimInfo {
    /// The protocol version the simulator speaks (the same as the header's).
    pub protocol: u16,
    /// `lockstep` or `streaming`.
    pub mode: Mode,
    /// In streaming mode, the rate at which observations are published.
    #[serde(default)]
    pub rate_hz: Option<f64>,
    /// In lockstep mode, the simulator also takes `step` and `render` requests published on
    /// `wmrun/<sim>/call/<op>` and publishes its replies on `wmrun/<sim>/answer/<agent>`
    /// (paired topics: about half a query's round trip). Absent (false) from simulators that
    /// only answer queries, which agents then query.
    #[serde(default)]
    pub topics: bool,
    /// The simulator requires the deployment's shared secret to open (the handshake checks
    /// it; this only lets an agent without one say so clearly).
    #[serde(default)]
    pub secret: bool,
    /// The env's spaces and promises.
    pub spec: EnvSpec,
}

/// How a simulator is driven.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// One agent sends `Reset` and `Step` requests and the simulator answers each (training).
    Lockstep,
    /// The simulator publishes observations at its own rate and applies the latest action.
    Streaming,
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Mode::Lockstep => "lockstep",
            Mode::Streaming => "streaming",
        })
    }
}

/// The fixed part of every message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// What the body is.
    pub kind: Kind,
    /// The message ends with a session tag (the kind's [`SEALED`] bit).
    pub sealed: bool,
    /// Request sequence number, chosen by the agent; a reply carries its request's.
    /// Streaming observations number themselves.
    pub seq: u64,
    /// The agent a request comes from or a reply goes to (0 in streaming observations).
    pub agent: u64,
}

/// A message body (see the module docs for the layouts).
#[derive(Clone, Debug)]
pub enum Body<'a> {
    /// Ask for the spec.
    SpecRequest,
    /// The simulator's description.
    Spec(Box<SimInfo>),
    /// Ask to drive the simulator; `name` is the agent's name for people (shown in "busy"
    /// errors).
    Open {
        /// Who asks.
        name: String,
        /// The agent's handshake hello (docs/PROTOCOL.md, "Sessions").
        hello: Hello,
    },
    /// Success.
    Ok,
    /// The simulator takes the agent: its handshake accept.
    Opened {
        /// The accept; with the agent's hello it gives the session key.
        accept: Accept,
    },
    /// Start an episode.
    Reset {
        /// The seed, or `None` to continue the simulator's generator.
        seed: Option<u64>,
        /// Env-specific options.
        options: Info,
    },
    /// The first observation of episode `episode`.
    ResetReply {
        /// The simulator's id of the new episode; steps must carry it.
        episode: u64,
        /// The observation.
        obs: WireTensor<'a>,
        /// The reset info.
        info: Info,
    },
    /// Apply `action` in episode `episode`.
    Step {
        /// The episode this step belongs to.
        episode: u64,
        /// The action.
        action: WireTensor<'a>,
    },
    /// The outcome of a step.
    StepReply {
        /// Reward.
        reward: f64,
        /// The episode reached a terminal state.
        terminated: bool,
        /// The episode was cut short.
        truncated: bool,
        /// The next observation.
        obs: WireTensor<'a>,
        /// The step info.
        info: Info,
    },
    /// Ask for a frame.
    Render,
    /// An RGB frame `[h, w, 3]` u8.
    Frame {
        /// The frame.
        frame: WireTensor<'a>,
    },
    /// Release the simulator.
    Close,
    /// A failed request.
    Error {
        /// Why.
        code: ErrorCode,
        /// What happened, for people.
        message: String,
    },
    /// Streaming: an observation.
    StreamObs {
        /// The simulator's episode id.
        episode: u64,
        /// Steps taken in the episode (0 right after a reset).
        step: u64,
        /// Sequence number of the last action applied (0 before any).
        action_seq: u64,
        /// Reward of the last step (0 after a reset).
        reward: f64,
        /// The last step ended the episode by termination (the simulator resets itself).
        terminated: bool,
        /// The last step cut the episode short.
        truncated: bool,
        /// The observation.
        obs: WireTensor<'a>,
        /// The step info.
        info: Info,
    },
    /// Streaming: an action (its sequence number is the header's `seq`).
    StreamAction {
        /// The action.
        action: WireTensor<'a>,
    },
}

impl Body<'_> {
    /// The message kind of this body.
    pub fn kind(&self) -> Kind {
        match self {
            Body::SpecRequest => Kind::SpecRequest,
            Body::Spec(_) => Kind::Spec,
            Body::Open { .. } => Kind::Open,
            Body::Ok => Kind::Ok,
            Body::Opened { .. } => Kind::Opened,
            Body::Reset { .. } => Kind::Reset,
            Body::ResetReply { .. } => Kind::ResetReply,
            Body::Step { .. } => Kind::Step,
            Body::StepReply { .. } => Kind::StepReply,
            Body::Render => Kind::Render,
            Body::Frame { .. } => Kind::Frame,
            Body::Close => Kind::Close,
            Body::Error { .. } => Kind::Error,
            Body::StreamObs { .. } => Kind::StreamObs,
            Body::StreamAction { .. } => Kind::StreamAction,
        }
    }
}

/// A decoded message.
#[derive(Clone, Debug)]
pub struct Message<'a> {
    /// The header.
    pub header: Header,
    /// The body.
    pub body: Body<'a>,
}

/// Encodes a message with this crate's [`VERSION`], not sealed.
pub fn encode(seq: u64, agent: u64, body: &Body<'_>) -> Vec<u8> {
    encode_with_version(VERSION, seq, agent, body, None)
}

/// Encodes a message of a session: sealed with `key` when given, else as [`encode`].
pub fn encode_sealed(seq: u64, agent: u64, body: &Body<'_>, key: Option<&SessionKey>) -> Vec<u8> {
    encode_with_version(VERSION, seq, agent, body, key)
}

/// Encodes a message claiming protocol version `version`, sealed with `key` when given
/// (tests use other versions to check that they are refused).
pub fn encode_with_version(version: u16, seq: u64, agent: u64, body: &Body<'_>, key: Option<&SessionKey>) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_LEN + body_size_hint(body) + TAG_LEN);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&version.to_le_bytes());
    let sealed = if key.is_some() { SEALED } else { 0 };
    out.extend_from_slice(&(body.kind().code() | sealed).to_le_bytes());
    out.extend_from_slice(&seq.to_le_bytes());
    out.extend_from_slice(&agent.to_le_bytes());
    let json = |out: &mut Vec<u8>, m: &Info| {
        let s = serde_json::to_string(m).expect("a JSON map serialises");
        put_str(out, &s);
    };
    match body {
        Body::SpecRequest | Body::Ok | Body::Render | Body::Close => {}
        Body::Spec(info) => put_str(&mut out, &serde_json::to_string(info).expect("SimInfo serialises")),
        Body::Open { name, hello } => {
            put_str(&mut out, name);
            out.extend_from_slice(&hello.nonce);
            out.extend_from_slice(&hello.proof);
        }
        Body::Opened { accept } => {
            out.extend_from_slice(&accept.nonce);
            out.extend_from_slice(&accept.proof);
        }
        Body::Reset { seed, options } => {
            out.push(seed.is_some() as u8);
            out.extend_from_slice(&seed.unwrap_or(0).to_le_bytes());
            json(&mut out, options);
        }
        Body::ResetReply { episode, obs, info } => {
            out.extend_from_slice(&episode.to_le_bytes());
            put_tensor(&mut out, obs);
            json(&mut out, info);
        }
        Body::Step { episode, action } => {
            out.extend_from_slice(&episode.to_le_bytes());
            put_tensor(&mut out, action);
        }
        Body::StepReply {
            reward,
            terminated,
            truncated,
            obs,
            info,
        } => {
            out.extend_from_slice(&reward.to_le_bytes());
            out.push(*terminated as u8);
            out.push(*truncated as u8);
            put_tensor(&mut out, obs);
            json(&mut out, info);
        }
        Body::Frame { frame } => put_tensor(&mut out, frame),
        Body::Error { code, message } => {
            out.extend_from_slice(&code.code().to_le_bytes());
            put_str(&mut out, message);
        }
        Body::StreamObs {
            episode,
            step,
            action_seq,
            reward,
            terminated,
            truncated,
            obs,
            info,
        } => {
            out.extend_from_slice(&episode.to_le_bytes());
            out.extend_from_slice(&step.to_le_bytes());
            out.extend_from_slice(&action_seq.to_le_bytes());
            out.extend_from_slice(&reward.to_le_bytes());
            out.push(*terminated as u8);
            out.push(*truncated as u8);
            put_tensor(&mut out, obs);
            json(&mut out, info);
        }
        Body::StreamAction { action } => put_tensor(&mut out, action),
    }
    if let Some(k) = key {
        k.seal(&mut out);
    }
    out
}

fn body_size_hint(body: &Body<'_>) -> usize {
    let t = |t: &WireTensor<'_>| 2 + 4 * t.shape().len() + t.numel() * t.dtype().size();
    64 + match body {
        Body::ResetReply { obs, .. } | Body::StepReply { obs, .. } | Body::StreamObs { obs, .. } => t(obs),
        Body::Step { action, .. } | Body::StreamAction { action } => t(action),
        Body::Frame { frame } => t(frame),
        _ => 0,
    }
}

/// Decodes a message, checking magic, version, kind, every length and the limits.
pub fn decode(buf: &[u8], limits: Limits) -> std::result::Result<Message<'_>, DecodeError> {
    if buf.len() > limits.max_message_bytes {
        return Err(DecodeError::Oversized {
            len: buf.len(),
            max: limits.max_message_bytes,
        });
    }
    let mut r = Reader::new(buf, limits);
    let magic = r.take(4, "the magic bytes")?;
    if magic != MAGIC {
        return Err(DecodeError::Malformed(format!(
            "bad magic bytes {magic:02x?}: not a wmrun zenoh message (expected \"WMZN\")"
        )));
    }
    let version = r.u16("the version")?;
    if version != VERSION {
        return Err(DecodeError::Version {
            got: version,
            want: VERSION,
            protocol: PROTOCOL_NAME,
        });
    }
    let code = r.u16("the kind")?;
    let sealed = code & SEALED != 0;
    let code = code & !SEALED;
    let kind = Kind::from_code(code).ok_or_else(|| DecodeError::Malformed(format!("unknown message kind {code}")))?;
    let seq = r.u64("the sequence number")?;
    let agent = r.u64("the agent id")?;
    let end = if sealed {
        match buf.len().checked_sub(TAG_LEN) {
            Some(e) if e >= r.position() => e,
            _ => {
                return Err(DecodeError::Truncated {
                    what: "the tag of a sealed message",
                    need: TAG_LEN,
                    have: buf.len() - r.position(),
                });
            }
        }
    } else {
        buf.len()
    };
    let mut r = Reader::new_at(&buf[..end], r.position(), limits);
    let body = match kind {
        Kind::SpecRequest => Body::SpecRequest,
        Kind::Ok => Body::Ok,
        Kind::Render => Body::Render,
        Kind::Close => Body::Close,
        Kind::Spec => {
            let info: SimInfo = r.json("the spec")?;
            Body::Spec(Box::new(info))
        }
        Kind::Open => Body::Open {
            name: r.str("the agent name")?.to_string(),
            hello: Hello {
                nonce: r.array("the agent's nonce")?,
                proof: r.array("the agent's proof")?,
            },
        },
        Kind::Opened => Body::Opened {
            accept: Accept {
                nonce: r.array("the simulator's nonce")?,
                proof: r.array("the simulator's proof")?,
            },
        },
        Kind::Reset => {
            let has = r.bool("the has-seed flag")?;
            let seed = r.u64("the seed")?;
            Body::Reset {
                seed: has.then_some(seed),
                options: r.json("the reset options")?,
            }
        }
        Kind::ResetReply => Body::ResetReply {
            episode: r.u64("the episode id")?,
            obs: r.tensor("the observation")?,
            info: r.json("the reset info")?,
        },
        Kind::Step => Body::Step {
            episode: r.u64("the episode id")?,
            action: r.tensor("the action")?,
        },
        Kind::StepReply => Body::StepReply {
            reward: r.f64("the reward")?,
            terminated: r.bool("the terminated flag")?,
            truncated: r.bool("the truncated flag")?,
            obs: r.tensor("the observation")?,
            info: r.json("the step info")?,
        },
        Kind::Frame => Body::Frame {
            frame: r.tensor("the frame")?,
        },
        Kind::Error => Body::Error {
            code: ErrorCode::from_code(r.u16("the error code")?),
            message: r.str("the error message")?.to_string(),
        },
        Kind::StreamObs => Body::StreamObs {
            episode: r.u64("the episode id")?,
            step: r.u64("the step count")?,
            action_seq: r.u64("the action sequence number")?,
            reward: r.f64("the reward")?,
            terminated: r.bool("the terminated flag")?,
            truncated: r.bool("the truncated flag")?,
            obs: r.tensor("the observation")?,
            info: r.json("the step info")?,
        },
        Kind::StreamAction => Body::StreamAction {
            action: r.tensor("the action")?,
        },
    };
    if r.position() != end {
        return Err(DecodeError::Malformed(format!(
            "{} trailing bytes after a {kind:?} message",
            end - r.position()
        )));
    }
    Ok(Message {
        header: Header {
            kind,
            sealed,
            seq,
            agent,
        },
        body,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use wm_core::{DType, Space, Tensor};

    fn sample_bodies<'a>(obs: &'a Tensor, act: &'a Tensor) -> Vec<Body<'a>> {
        let mut info = Info::new();
        info.insert("lives".into(), 3.into());
        let spec = EnvSpec {
            id: "reach".into(),
            observation_space: Space::uniform_box(&[2], DType::F32, f64::NEG_INFINITY, f64::INFINITY),
            action_space: Space::discrete(4),
            render_size: Some([8, 8]),
            max_episode_steps: Some(10),
            deterministic: true,
            metadata: Info::new(),
        };
        vec![
            Body::SpecRequest,
            Body::Spec(Box::new(SimInfo {
                protocol: VERSION,
                mode: Mode::Lockstep,
                rate_hz: None,
                topics: true,
                secret: false,
                spec,
            })),
            Body::Open {
                name: "tester".into(),
                hello: Hello {
                    nonce: [7; 16],
                    proof: [8; 16],
                },
            },
            Body::Opened {
                accept: Accept {
                    nonce: [9; 16],
                    proof: [10; 16],
                },
            },
            Body::Ok,
            Body::Reset {
                seed: Some(7),
                options: info.clone(),
            },
            Body::Reset {
                seed: None,
                options: Info::new(),
            },
            Body::ResetReply {
                episode: 3,
                obs: WireTensor::View(obs.view()),
                info: info.clone(),
            },
            Body::Step {
                episode: 3,
                action: WireTensor::View(act.view()),
            },
            Body::StepReply {
                reward: -0.1,
                terminated: false,
                truncated: true,
                obs: WireTensor::View(obs.view()),
                info: info.clone(),
            },
            Body::Render,
            Body::Frame {
                frame: WireTensor::View(obs.view()),
            },
            Body::Close,
            Body::Error {
                code: ErrorCode::Busy,
                message: "busy: agent x".into(),
            },
            Body::StreamObs {
                episode: 1,
                step: 2,
                action_seq: 9,
                reward: 1.5,
                terminated: true,
                truncated: false,
                obs: WireTensor::View(obs.view()),
                info,
            },
            Body::StreamAction {
                action: WireTensor::View(act.view()),
            },
        ]
    }

    fn same(a: &Body<'_>, b: &Body<'_>) -> bool {
        use Body::*;
        match (a, b) {
            (SpecRequest, SpecRequest) | (Ok, Ok) | (Render, Render) | (Close, Close) => true,
            (Spec(x), Spec(y)) => x == y,
            (Open { name: x, hello: h1 }, Open { name: y, hello: h2 }) => x == y && h1 == h2,
            (Opened { accept: a1 }, Opened { accept: a2 }) => a1 == a2,
            (Reset { seed: s1, options: o1 }, Reset { seed: s2, options: o2 }) => s1 == s2 && o1 == o2,
            (
                ResetReply { episode, obs, info },
                ResetReply {
                    episode: e2,
                    obs: o2,
                    info: i2,
                },
            ) => episode == e2 && obs.same_as(o2) && info == i2,
            (
                Step { episode, action },
                Step {
                    episode: e2,
                    action: a2,
                },
            ) => episode == e2 && action.same_as(a2),
            (
                StepReply {
                    reward,
                    terminated,
                    truncated,
                    obs,
                    info,
                },
                StepReply {
                    reward: r2,
                    terminated: t2,
                    truncated: u2,
                    obs: o2,
                    info: i2,
                },
            ) => {
                reward.to_bits() == r2.to_bits() && terminated == t2 && truncated == u2 && obs.same_as(o2) && info == i2
            }
            (Frame { frame }, Frame { frame: f2 }) => frame.same_as(f2),
            (Error { code, message }, Error { code: c2, message: m2 }) => code == c2 && message == m2,
            (
                StreamObs {
                    episode,
                    step,
                    action_seq,
                    reward,
                    terminated,
                    truncated,
                    obs,
                    info,
                },
                StreamObs {
                    episode: e2,
                    step: s2,
                    action_seq: a2,
                    reward: r2,
                    terminated: t2,
                    truncated: u2,
                    obs: o2,
                    info: i2,
                },
            ) => {
                (episode, step, action_seq, terminated, truncated) == (e2, s2, a2, t2, u2)
                    && reward.to_bits() == r2.to_bits()
                    && obs.same_as(o2)
                    && info == i2
            }
            (StreamAction { action }, StreamAction { action: a2 }) => action.same_as(a2),
            _ => false,
        }
    }

    fn tensors<'a>(b: &Body<'a>) -> Vec<WireTensor<'a>> {
        match b {
            Body::ResetReply { obs, .. } | Body::StepReply { obs, .. } | Body::StreamObs { obs, .. } => vec![*obs],
            Body::Step { action, .. } | Body::StreamAction { action } => vec![*action],
            Body::Frame { frame } => vec![*frame],
            _ => vec![],
        }
    }

    #[test]
    fn every_message_kind_round_trips() {
        let obs = Tensor::from_u8(&[4, 4, 3], (0..48).collect()).unwrap();
        let act = Tensor::from_f32(&[3], vec![-1.0, 0.25, f32::MIN_POSITIVE]).unwrap();
        for body in sample_bodies(&obs, &act) {
            let h = wm_zenoh::auth::Handshake {
                secret: None,
                label: "test",
                context: "sim",
                id: 1,
            };
            let (_, key) = h.accept(&h.hello());
            for sealed in [false, true] {
                let bytes = encode_sealed(42, 0xdead_beef, &body, sealed.then_some(&key));
                let m = decode(&bytes, Limits::default()).unwrap_or_else(|e| panic!("{:?}: {e}", body.kind()));
                assert_eq!(
                    m.header,
                    Header {
                        kind: body.kind(),
                        sealed,
                        seq: 42,
                        agent: 0xdead_beef
                    }
                );
                assert!(same(&body, &m.body), "{body:?} came back as {:?}", m.body);
                assert_eq!(
                    key.open(&bytes).is_some(),
                    sealed,
                    "only a sealed message carries the key's tag"
                );
            }
        }
    }

    #[test]
    fn tensors_of_every_dtype_round_trip_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let tensors = [
            Tensor::from_u8(&[96, 96, 3], (0..96 * 96 * 3).map(|_| rng.random()).collect()).unwrap(),
            Tensor::from_f32(&[2, 5], (0..10).map(|_| f32::from_bits(rng.random())).collect()).unwrap(),
            Tensor::from_i64(&[], vec![-3]).unwrap(),
            Tensor::from_i64(&[0, 4], vec![]).unwrap(),
        ];
        for t in &tensors {
            let body = Body::Frame {
                frame: WireTensor::View(t.view()),
            };
            let bytes = encode(1, 2, &body);
            let Body::Frame { frame } = decode(&bytes, Limits::default()).unwrap().body else {
                panic!("not a frame")
            };
            assert!(frame.to_tensor().bitwise_eq(t), "{:?}", t.shape());
            let mut wrong = Tensor::zeros(DType::F32, &[7]);
            assert!(matches!(frame.write_into(&mut wrong.view_mut()), Err(Error::Shape(_))));
        }
    }

    #[test]
    fn versions_truncations_and_limits_are_named() {
        let obs = Tensor::from_u8(&[8], vec![1; 8]).unwrap();
        let body = Body::ResetReply {
            episode: 1,
            obs: WireTensor::View(obs.view()),
            info: Info::new(),
        };
        let bytes = encode_with_version(VERSION + 1, 1, 1, &body, None);
        let e = decode(&bytes, Limits::default()).unwrap_err();
        assert_eq!(
            e,
            DecodeError::Version {
                got: VERSION + 1,
                want: VERSION,
                protocol: PROTOCOL_NAME
            }
        );
        assert!(
            e.to_string().contains(&format!("version {}", VERSION + 1))
                && e.to_string().contains(&format!("version {VERSION}")),
            "{e}"
        );
        let good = encode(1, 1, &body);
        for cut in 0..good.len() {
            let e = decode(&good[..cut], Limits::default()).unwrap_err();
            assert_eq!(e.reason(), Reason::Truncated, "cut at {cut}: {e}");
        }
        let mut long = good.clone();
        long.push(0);
        assert_eq!(
            decode(&long, Limits::default()).unwrap_err().reason(),
            Reason::Malformed
        );
        let small = Limits { max_message_bytes: 40 };
        assert_eq!(decode(&good, small).unwrap_err().reason(), Reason::Oversized);
        // A tensor claiming 2^32 x 2^32 elements is oversized, not an allocation.
        let mut huge = good[..HEADER_LEN + 8].to_vec();
        huge.extend_from_slice(&[0, 2, 255, 255, 255, 255, 255, 255, 255, 255]);
        assert_eq!(
            decode(&huge, Limits::default()).unwrap_err().reason(),
            Reason::Oversized
        );
        let mut bad = good.clone();
        bad[0] = b'X';
        assert!(
            decode(&bad, Limits::default())
                .unwrap_err()
                .to_string()
                .contains("magic")
        );
    }

    /// The property test of the decoder: random bytes, random mutations of valid messages and
    /// random truncations never panic, and whatever decodes re-encodes to the same bytes.
    #[test]
    fn random_bytes_never_crash_the_decoder() {
        let obs = Tensor::from_u8(&[4, 4, 3], (0..48).collect()).unwrap();
        let act = Tensor::from_f32(&[3], vec![0.5, -0.5, 0.0]).unwrap();
        let valid: Vec<Vec<u8>> = sample_bodies(&obs, &act).iter().map(|b| encode(5, 6, b)).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(2024);
        let limits = Limits {
            max_message_bytes: 4096,
        };
        let (mut decoded, mut rejected) = (0, 0);
        for i in 0..200_000 {
            let bytes: Vec<u8> = match i % 4 {
                0 => {
                    let n = rng.random_range(0..64);
                    (0..n).map(|_| rng.random()).collect()
                }
                1 => {
                    // A valid header, then noise.
                    let mut b = valid[rng.random_range(0..valid.len())][..HEADER_LEN].to_vec();
                    let n = rng.random_range(0..80);
                    b.extend((0..n).map(|_| rng.random::<u8>()));
                    b
                }
                2 => {
                    let mut b = valid[rng.random_range(0..valid.len())].clone();
                    for _ in 0..rng.random_range(1..4) {
                        let j = rng.random_range(0..b.len());
                        b[j] = rng.random();
                    }
                    b
                }
                _ => {
                    let b = &valid[rng.random_range(0..valid.len())];
                    b[..rng.random_range(0..b.len())].to_vec()
                }
            };
            match decode(&bytes, limits) {
                Ok(m) => {
                    decoded += 1;
                    let fuzz_key = {
                        let h = wm_zenoh::auth::Handshake {
                            secret: None,
                            label: "fuzz",
                            context: "sim",
                            id: 1,
                        };
                        h.accept(&h.hello_with([0; 16])).1
                    };
                    let again = encode_sealed(
                        m.header.seq,
                        m.header.agent,
                        &m.body,
                        m.header.sealed.then_some(&fuzz_key),
                    );
                    let back = decode(&again, limits).expect("a re-encoded message decodes");
                    assert_eq!(back.header, m.header);
                    let (a, b) = (tensors(&m.body), tensors(&back.body));
                    assert!(
                        a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| x.same_as(y)),
                        "{:?}",
                        m.body
                    );
                }
                Err(e) => {
                    rejected += 1;
                    assert!(!e.to_string().is_empty());
                }
            }
        }
        eprintln!("fuzz zenoh protocol: 200000 inputs, {decoded} accepted, {rejected} refused, none panicked");
        assert!(
            decoded > 100 && rejected > 100_000,
            "{decoded} decoded, {rejected} rejected"
        );
    }

    #[test]
    fn rejections_are_counted_by_reason() {
        let r = Rejections::default();
        assert_eq!(r.summary(), "none");
        r.count(Reason::Truncated);
        assert_eq!(r.count(Reason::Version), 2);
        assert_eq!(r.get(Reason::Version), 1);
        assert_eq!(r.summary(), "truncated 1, wrong version 1");
    }

    #[test]
    fn request_kinds_map_to_key_chunks() {
        for k in [
            Kind::SpecRequest,
            Kind::Open,
            Kind::Reset,
            Kind::Step,
            Kind::Render,
            Kind::Close,
        ] {
            assert_eq!(Kind::from_op(k.op().unwrap()), Some(k));
            assert_eq!(Kind::from_code(k.code()), Some(k));
        }
        assert_eq!(Kind::from_op("alive"), None);
        assert_eq!(Kind::StepReply.op(), None);
    }
}

//! # wm-workers: distributed training over zenoh
//!
//! Rollout workers and their learner: the transport behind `run.workers` and `wmrun worker`
//! (docs/PROTOCOL.md, "Rollout workers"). Sessions, authentication and the wire primitives
//! are `wm-zenoh`'s, shared with the simulator protocol of `wm-env-zenoh`.
//!
//! A learner named `<name>` declares one queryable, `wmrun/learn/<name>/*`, and a liveliness
//! token `wmrun/learn/<name>/alive`. Workers ask it three things, each a query whose payload
//! and reply are messages of this module (a 12-byte header: magic `WMRL`, version, kind):
//!
//! | key | request | reply |
//! | --- | --- | --- |
//! | `.../join` | `Join` (worker id, name) | `Welcome` (index, worker count, env seed base, run config) or `Refused` |
//! | `.../weights` | `WeightsRequest` (what the worker has) | `Weights` (newer), `NotYet`, or `Stop` |
//! | `.../rollout` | `Rollout` (version, index, a flat tensor dict) | `Ack` (or `Refused`, `Stop`) |
//!
//! The learner also puts an empty sample on `wmrun/learn/<name>/version` when it publishes
//! new weights, so waiting workers ask again at once instead of at their next poll. Each
//! worker holds a liveliness token `wmrun/learn/<name>/worker/<id>`; when it goes, the
//! learner frees the worker's index for another.
//!
//! **Sessions.** `Join` carries the worker's handshake hello and `Welcome` the learner's
//! accept ([`wm_zenoh::auth`]); everything after is sealed with the session's key, the worker's
//! requests numbered (the header's `seq`, each number taken once), each reply carrying its
//! request's number. A worker takes only sealed replies of the learner it joined; the learner
//! takes requests for an index only from the session that joined it. With a shared secret
//! ([`NetConfig::secret_file`]) peers without it can neither join nor answer as the learner.
//!
//! Weights carry whole checkpoint files (what `Policy::save` and `WorldModel::save` write),
//! so any plugin works; the world model's files travel only when the worker does not have
//! that world-model version yet.

#![warn(missing_docs)]
#![forbid(unsafe_code)]

use std::collections::VecDeque;
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wm_core::{Error, Result, TensorDict};
use wm_zenoh::auth::{Accept, Handshake, Hello, ReplayWindow, Secret, SessionKey, TAG_LEN};
use wm_zenoh::session::{NAMESPACE, NetConfig, check_name, log, query_parts, random_id};
use wm_zenoh::wire::{DecodeError, Limits, Reader, Reason, Rejections, SEALED, WireTensor, put_str, put_tensor};
use zenoh::Wait;
use zenoh::query::{ConsolidationMode, QueryTarget};
use zenoh::sample::SampleKind;

/// Magic bytes of every learner message.
pub const MAGIC: [u8; 4] = *b"WMRL";
/// Version of the learner messages; a message of another version is refused, naming both.
pub const VERSION: u16 = 3;
/// The handshake label of the learner protocol (domain separation from the simulator's).
pub const LEARN_LABEL: &str = "wmrun-learn-3";
/// Size of the header: magic, version, kind, seq.
pub const HEADER_LEN: usize = 12;
/// Largest learner message accepted (a rollout of pixel observations is large).
pub const MAX_MESSAGE_BYTES: usize = 1 << 30;

/// The key of operation `op` of learner `name`.
pub fn learn_key(name: &str, op: &str) -> String {
    format!("{NAMESPACE}/learn/{name}/{op}")
}

/// The files of one weights version: `(file name, bytes)`.
pub type Files = Vec<(String, Vec<u8>)>;

/// Weights a worker collects its next rollout with.
#[derive(Clone, Debug, PartialEq)]
pub struct Weights {
    /// Version (the learner's iteration); rollouts carry it back.
    pub version: u64,
    /// Version of the world model in `files` (it changes only when the world model learns).
    pub world_model_version: u64,
    /// Seed of this rollout's action sampling (each worker mixes its index in).
    pub seed: u64,
    /// Send the raw frames of the rollout (the learner trains its world model on them).
    pub frames: bool,
    /// Send the world model's latents and states (imagination starts from them).
    pub latents: bool,
    /// Checkpoint files: the policy's, and the world model's unless the worker has this
    /// world-model version already.
    pub files: Files,
}

/// What a worker learns when it joins.
#[derive(Clone, Debug, PartialEq)]
pub struct Welcome {
    /// This worker's index, `0..workers`: it runs envs `index * m .. (index + 1) * m` of the
    /// run's `num_envs = workers * m`.
    pub index: u32,
    /// Number of workers the learner waits for.
    pub workers: u32,
    /// Base seed of the episodes (`VecEnv::with_episode_seeds_from`).
    pub seed_base: u64,
    /// The run's config, TOML with presets applied.
    pub config: String,
    /// The learner's handshake accept.
    pub accept: Accept,
}

/// One message between a learner and a worker.
#[derive(Clone, Debug, PartialEq)]
pub enum Msg {
    /// A worker asks for an index.
    Join {
        /// The worker's random id.
        worker: u64,
        /// A name for people (host and process).
        name: String,
        /// The worker's handshake hello.
        hello: Hello,
    },
    /// The learner's answer to `Join`.
    Welcome(Welcome),
    /// A request refused, and why.
    Refused {
        /// For people.
        message: String,
    },
    /// A worker asks for weights newer than `have_version`.
    WeightsRequest {
        /// The worker's id.
        worker: u64,
        /// The version it has (0: none).
        have_version: u64,
        /// The world-model version it has (`u64::MAX`: none).
        have_world_model: u64,
    },
    /// Weights.
    Weights(Weights),
    /// No newer weights yet; the current version.
    NotYet {
        /// The learner's current version.
        version: u64,
    },
    /// The run is over (or the learner stopped); workers exit.
    Stop {
        /// Why.
        message: String,
    },
    /// A worker's rollout.
    Rollout {
        /// The worker's id.
        worker: u64,
        /// Its index.
        index: u32,
        /// The weights version it was collected with.
        version: u64,
        /// The rollout as a flat dict (see wmrun's `rollout` module).
        dict: TensorDict,
    },
    /// A rollout received.
    Ack,
}

impl Msg {
    fn code(&self) -> u16 {
        match self {
            Msg::Join { .. } => 1,
            Msg::Welcome(_) => 2,
            Msg::Refused { .. } => 3,
            Msg::WeightsRequest { .. } => 4,
            Msg::Weights(_) => 5,
            Msg::NotYet { .. } => 6,
            Msg::Stop { .. } => 7,
            Msg::Rollout { .. } => 8,
            Msg::Ack => 9,
        }
    }
}

fn put_bytes(out: &mut Vec<u8>, b: &[u8]) {
    out.extend_from_slice(&(b.len() as u64).to_le_bytes());
    out.extend_from_slice(b);
}

/// Encodes a message, not sealed.
pub fn encode(msg: &Msg) -> Vec<u8> {
    encode_with_version(VERSION, msg)
}

/// Encodes a message of a session: numbered `seq` and sealed with `key`.
pub fn encode_sealed(msg: &Msg, seq: u32, key: &SessionKey) -> Vec<u8> {
    seal(&encode(msg), seq, key)
}

/// Seals an encoded, unsealed message with `key` as the reply to (or request) `seq`.
pub fn seal(encoded: &[u8], seq: u32, key: &SessionKey) -> Vec<u8> {
    let mut out = Vec::with_capacity(encoded.len() + TAG_LEN);
    out.extend_from_slice(encoded);
    let kind = u16::from_le_bytes([out[6], out[7]]) | SEALED;
    out[6..8].copy_from_slice(&kind.to_le_bytes());
    out[8..12].copy_from_slice(&seq.to_le_bytes());
    key.seal(&mut out);
    out
}

/// Encodes a message claiming version `version` (tests check that others are refused).
pub fn encode_with_version(version: u16, msg: &Msg) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&msg.code().to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    match msg {
        Msg::Join { worker, name, hello } => {
            out.extend_from_slice(&worker.to_le_bytes());
            put_str(&mut out, name);
            out.extend_from_slice(&hello.nonce);
            out.extend_from_slice(&hello.proof);
        }
        Msg::Welcome(w) => {
            out.extend_from_slice(&w.index.to_le_bytes());
            out.extend_from_slice(&w.workers.to_le_bytes());
            out.extend_from_slice(&w.seed_base.to_le_bytes());
            put_str(&mut out, &w.config);
            out.extend_from_slice(&w.accept.nonce);
            out.extend_from_slice(&w.accept.proof);
        }
        Msg::Refused { message } | Msg::Stop { message } => put_str(&mut out, message),
        Msg::WeightsRequest {
            worker,
            have_version,
            have_world_model,
        } => {
            for v in [worker, have_version, have_world_model] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        Msg::Weights(w) => {
            for v in [w.version, w.world_model_version, w.seed] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.push(w.frames as u8);
            out.push(w.latents as u8);
            out.extend_from_slice(&(w.files.len() as u32).to_le_bytes());
            for (name, bytes) in &w.files {
                put_str(&mut out, name);
                put_bytes(&mut out, bytes);
            }
        }
        Msg::NotYet { version } => out.extend_from_slice(&version.to_le_bytes()),
        Msg::Rollout {
            worker,
            index,
            version,
            dict,
        } => {
            out.extend_from_slice(&worker.to_le_bytes());
            out.extend_from_slice(&index.to_le_bytes());
            out.extend_from_slice(&version.to_le_bytes());
            out.extend_from_slice(&(dict.len() as u32).to_le_bytes());
            for (name, t) in dict.iter() {
                put_str(&mut out, name);
                put_tensor(&mut out, &WireTensor::View(t.view()));
            }
        }
        Msg::Ack => {}
    }
    out
}

fn limits() -> Limits {
    Limits {
        max_message_bytes: MAX_MESSAGE_BYTES,
    }
}

/// A decoded message and its framing.
#[derive(Clone, Debug, PartialEq)]
pub struct Framed {
    /// The message.
    pub msg: Msg,
    /// It ends with a session tag (checked by the receiver with the session's key).
    pub sealed: bool,
    /// The request number (0 outside a session).
    pub seq: u32,
}

/// Decodes a message, checking magic, version, kind and every length; trailing bytes are an
/// error. A sealed message's tag is not checked here.
pub fn decode(buf: &[u8]) -> std::result::Result<Msg, DecodeError> {
    decode_framed(buf).map(|f| f.msg)
}

/// [`decode`], with the framing.
pub fn decode_framed(buf: &[u8]) -> std::result::Result<Framed, DecodeError> {
    if buf.len() > MAX_MESSAGE_BYTES {
        return Err(DecodeError::Oversized {
            len: buf.len(),
            max: MAX_MESSAGE_BYTES,
        });
    }
    let mut r = Reader::new(buf, limits());
    if r.take(4, "the magic bytes")? != MAGIC {
        return Err(DecodeError::Malformed(
            "not a wmrun learner message (bad magic bytes)".into(),
        ));
    }
    let version = r.u16("the version")?;
    if version != VERSION {
        return Err(DecodeError::Version {
            got: version,
            want: VERSION,
            protocol: "the wmrun learner protocol",
        });
    }
    let code = r.u16("the kind")?;
    let sealed = code & SEALED != 0;
    let code = code & !SEALED;
    let seq = r.u32("the request number")?;
    let end = if sealed {
        match buf.len().checked_sub(TAG_LEN) {
            Some(e) if e >= HEADER_LEN => e,
            _ => {
                return Err(DecodeError::Truncated {
                    what: "the tag of a sealed message",
                    need: TAG_LEN,
                    have: buf.len() - HEADER_LEN,
                });
            }
        }
    } else {
        buf.len()
    };
    let mut r = Reader::new(&buf[..end], limits());
    r.take(HEADER_LEN, "the header")?;
    let msg = match code {
        1 => Msg::Join {
            worker: r.u64("the worker id")?,
            name: r.str("the worker name")?.to_string(),
            hello: Hello {
                nonce: r.array("the worker's nonce")?,
                proof: r.array("the worker's proof")?,
            },
        },
        2 => Msg::Welcome(Welcome {
            index: r.u32("the index")?,
            workers: r.u32("the worker count")?,
            seed_base: r.u64("the seed base")?,
            config: r.str("the config")?.to_string(),
            accept: Accept {
                nonce: r.array("the learner's nonce")?,
                proof: r.array("the learner's proof")?,
            },
        }),
        3 => Msg::Refused {
            message: r.str("the message")?.to_string(),
        },
        4 => Msg::WeightsRequest {
            worker: r.u64("the worker id")?,
            have_version: r.u64("the version")?,
            have_world_model: r.u64("the world-model version")?,
        },
        5 => {
            let version = r.u64("the version")?;
            let world_model_version = r.u64("the world-model version")?;
            let seed = r.u64("the seed")?;
            let frames = r.bool("frames")?;
            let latents = r.bool("latents")?;
            let n = r.u32("the file count")? as usize;
            let mut files = Vec::with_capacity(n.min(64));
            for _ in 0..n {
                let name = r.str("a file name")?.to_string();
                let len = r.u64("a file length")? as usize;
                files.push((name, r.take(len, "a file")?.to_vec()));
            }
            Msg::Weights(Weights {
                version,
                world_model_version,
                seed,
                frames,
                latents,
                files,
            })
        }
        6 => Msg::NotYet {
            version: r.u64("the version")?,
        },
        7 => Msg::Stop {
            message: r.str("the message")?.to_string(),
        },
        8 => {
            let worker = r.u64("the worker id")?;
            let index = r.u32("the index")?;
            let version = r.u64("the version")?;
            let n = r.u32("the tensor count")? as usize;
            let mut dict = TensorDict::new();
            for _ in 0..n {
                let name = r.str("a tensor name")?.to_string();
                let t = r.tensor("a tensor")?.to_tensor();
                dict.insert(name, t);
            }
            Msg::Rollout {
                worker,
                index,
                version,
                dict,
            }
        }
        9 => Msg::Ack,
        other => return Err(DecodeError::Malformed(format!("unknown learner message kind {other}"))),
    };
    if r.remaining() != 0 {
        return Err(DecodeError::Malformed(format!(
            "{} bytes after the end of the message",
            r.remaining()
        )));
    }
    Ok(Framed { msg, sealed, seq })
}

/// A rollout the learner received.
#[derive(Debug)]
pub struct Received {
    /// The worker's index.
    pub index: u32,
    /// The weights version it was collected with.
    pub version: u64,
    /// The rollout.
    pub dict: TensorDict,
}

/// What [`Learner::gather`] collected for one version.
#[derive(Debug, Default)]
pub struct Gathered {
    /// Rollouts, one per worker index, in index order.
    pub rollouts: Vec<Received>,
    /// Rollouts of older versions dropped while waiting.
    pub stale: u64,
    /// Indices that sent nothing usable before the timeout.
    pub missing: Vec<u32>,
}

struct Slot {
    worker: u64,
    name: String,
    /// The session the worker joined with.
    key: SessionKey,
    window: ReplayWindow,
}

struct Shared {
    name: String,
    secret: Option<Secret>,
    workers: usize,
    seed_base: u64,
    config: String,
    slots: Vec<Option<Slot>>,
    /// Current weights, encoded (unsealed) with and without the world model's files.
    full: Option<Arc<Vec<u8>>>,
    light: Option<Arc<Vec<u8>>>,
    version: u64,
    world_model_version: u64,
    stopped: Option<String>,
    rollouts: Sender<Received>,
}

/// The worker id a request names (every request but `Join` is in a session).
fn worker_of(msg: &Msg) -> Option<u64> {
    match msg {
        Msg::WeightsRequest { worker, .. } | Msg::Rollout { worker, .. } => Some(*worker),
        _ => None,
    }
}

impl Shared {
    fn handle(
        &mut self,
        op: &str,
        raw: &[u8],
        decoded: std::result::Result<Framed, DecodeError>,
        rejections: &Rejections,
    ) -> Vec<u8> {
        let Framed { msg, sealed, seq } = match decoded {
            Ok(m) => m,
            Err(e) => {
                rejections.count(e.reason());
                log(format!("learner: rejected a `{op}` request: {e}"));
                return encode(&Msg::Refused {
                    message: format!("the learner could not read the request: {e}"),
                });
            }
        };
        if let Msg::Join { worker, name, hello } = msg {
            if op != "join" {
                rejections.count(Reason::Unexpected);
                return encode(&Msg::Refused {
                    message: format!("a join message is not a `{op}` request"),
                });
            }
            return self.join(worker, name, hello, rejections);
        }
        // A request of a session: the slot's key must have sealed it, with a new number.
        let slot = worker_of(&msg).and_then(|w| self.slots.iter_mut().flatten().find(|s| s.worker == w));
        let Some(slot) = slot else {
            rejections.count(Reason::Unauthenticated);
            return encode(&Msg::Refused {
                message: "this worker holds no index of the learner (it never joined, or its index was freed): join \
                          again"
                    .into(),
            });
        };
        if !sealed || slot.key.open(raw).is_none() || !slot.window.accept(seq as u64) {
            let n = rejections.count(Reason::Unauthenticated);
            log(format!(
                "learner: rejected a `{op}` request in the name of worker `{}` (unauthenticated: not sealed with its \
                 session's key, or a replayed number) [{n} rejected so far]",
                slot.name
            ));
            return encode(&Msg::Refused {
                message: "a request that is not the worker's session's: join again".into(),
            });
        }
        let key = slot.key.clone();
        let reply = |m: &Msg| encode_sealed(m, seq, &key);
        if let Some(why) = &self.stopped {
            return reply(&Msg::Stop { message: why.clone() });
        }
        match (op, msg) {
            (
                "weights",
                Msg::WeightsRequest {
                    have_version,
                    have_world_model,
                    ..
                },
            ) => match (&self.full, &self.light) {
                (Some(full), Some(light)) if have_version < self.version => {
                    let b = if have_world_model == self.world_model_version {
                        light
                    } else {
                        full
                    };
                    seal(b, seq, &key)
                }
                _ => reply(&Msg::NotYet { version: self.version }),
            },
            (
                "rollout",
                Msg::Rollout {
                    worker,
                    index,
                    version,
                    dict,
                },
            ) => {
                let owner = self.slots.get(index as usize).and_then(|s| s.as_ref());
                if owner.is_none_or(|s| s.worker != worker) {
                    rejections.count(Reason::Unexpected);
                    return reply(&Msg::Refused {
                        message: format!("index {index} is not this worker's (it was given to another); join again"),
                    });
                }
                let _ = self.rollouts.send(Received { index, version, dict });
                reply(&Msg::Ack)
            }
            (op, m) => {
                rejections.count(Reason::Unexpected);
                reply(&Msg::Refused {
                    message: format!("a {m:?} message is not a `{op}` request"),
                })
            }
        }
    }

    /// A worker's join: checks its proof, gives it a free index and a session.
    fn join(&mut self, worker: u64, name: String, hello: Hello, rejections: &Rejections) -> Vec<u8> {
        if let Some(why) = &self.stopped {
            return encode(&Msg::Stop { message: why.clone() });
        }
        let hs = Handshake {
            secret: self.secret.as_ref(),
            label: LEARN_LABEL,
            context: &self.name,
            id: worker,
        };
        if !hs.check_hello(&hello) {
            let n = rejections.count(Reason::Unauthenticated);
            log(format!(
                "learner: refused worker `{name}` (unauthenticated): its proof was not made with this learner's shared \
                 secret [{n} rejected so far]"
            ));
            return encode(&Msg::Refused {
                message: wm_zenoh::auth::refusal(
                    self.secret.as_ref(),
                    &format!("learner `{}`", self.name),
                    "worker",
                    "--zenoh-secret-file",
                ),
            });
        }
        if self.slots.iter().flatten().any(|s| s.worker == worker) {
            // An index is never handed to whoever names its worker: a worker that must join
            // again does so under a new id.
            rejections.count(Reason::Unauthenticated);
            return encode(&Msg::Refused {
                message: format!("worker id {worker:016x} holds an index already; join under a new id"),
            });
        }
        let Some(i) = self.slots.iter().position(|s| s.is_none()) else {
            let names: Vec<String> = self.slots.iter().flatten().map(|s| format!("`{}`", s.name)).collect();
            return encode(&Msg::Refused {
                message: format!(
                    "the learner has its {} workers already ({}); raise run.workers or stop one",
                    self.workers,
                    names.join(", ")
                ),
            });
        };
        let (accept, key) = hs.accept(&hello);
        log(format!("learner: worker `{name}` joined as index {i}"));
        let welcome = Msg::Welcome(Welcome {
            index: i as u32,
            workers: self.workers as u32,
            seed_base: self.seed_base,
            config: self.config.clone(),
            accept,
        });
        let bytes = encode_sealed(&welcome, 0, &key);
        self.slots[i] = Some(Slot {
            worker,
            name,
            key,
            window: ReplayWindow::default(),
        });
        bytes
    }
}

/// The learner's side: hands out indices and weights, receives rollouts.
pub struct Learner {
    name: String,
    session: zenoh::Session,
    stop: Arc<std::sync::atomic::AtomicBool>,
    service: Option<std::thread::JoinHandle<()>>,
    shared: Arc<Mutex<Shared>>,
    rollouts: Receiver<Received>,
    rejections: Arc<Rejections>,
    endpoints: Vec<String>,
    _parts: Vec<Box<dyn Send + Sync>>,
}

impl std::fmt::Debug for Learner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Learner")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

impl Learner {
    /// Starts learner `name` for `workers` workers, giving them `config` (TOML) and the
    /// episode seed base. Without a zenoh config or `listen` endpoints it listens on
    /// [`DEFAULT_ENDPOINT`].
    pub fn start(net: &NetConfig, name: &str, workers: usize, config: String, seed_base: u64) -> Result<Learner> {
        check_name(name, "learner name").map_err(|e| Error::config("run.learner_name", e.to_string()))?;
        if workers == 0 {
            return Err(Error::config("run.workers", "a learner needs at least one worker"));
        }
        let mut net = net.clone();
        if net.zenoh_config.is_none() && net.listen.is_none() {
            net.listen = Some(vec![DEFAULT_ENDPOINT.to_string()]);
        }
        let secret = net.secret()?;
        let session = net.open()?;
        let (tx, rx) = channel();
        let shared = Arc::new(Mutex::new(Shared {
            name: name.to_string(),
            secret,
            workers,
            seed_base,
            config,
            slots: (0..workers).map(|_| None).collect(),
            full: None,
            light: None,
            version: 0,
            world_model_version: 0,
            stopped: None,
            rollouts: tx,
        }));
        let rejections = Arc::new(Rejections::default());
        let zerr = |what: &str, e: zenoh::Error| Error::other(format!("learner `{name}`: cannot {what}: {e}"));
        let mut parts: Vec<Box<dyn Send + Sync>> = Vec::new();
        // Requests are served on a thread of the learner's own, not in a zenoh callback:
        // replies (weights) and requests (rollouts) are large, and with one zenoh runtime
        // thread (`net::RUNTIME_DEFAULT`) a callback that waits for a large reply to go out
        // would wait for itself.
        let queryable = session
            .declare_queryable(learn_key(name, "*"))
            .wait()
            .map_err(|e| zerr("declare its queryable", e))?;
        let (sh, rj) = (shared.clone(), rejections.clone());
        let prefix = format!("{}/", learn_key(name, "").trim_end_matches('/'));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stopping = stop.clone();
        let service = std::thread::Builder::new()
            .name("wmrun-learner".into())
            .spawn(move || {
                while !stopping.load(std::sync::atomic::Ordering::Relaxed) {
                    let query = match queryable.recv_timeout(Duration::from_millis(100)) {
                        Ok(Some(q)) => q,
                        Ok(None) => continue,
                        Err(_) => break,
                    };
                    let (op, bytes) = query_parts(&query, &prefix);
                    // Decoded before taking the lock: a rollout is large.
                    let decoded = decode_framed(&bytes);
                    let reply = match sh.lock() {
                        Ok(mut s) => s.handle(&op, &bytes, decoded, &rj),
                        Err(_) => encode(&Msg::Stop {
                            message: "the learner failed".into(),
                        }),
                    };
                    if let Err(e) = query.reply(query.key_expr().clone(), reply).wait() {
                        log(format!("learner: cannot send a reply: {e}"));
                    }
                }
            })
            .map_err(|e| Error::other(format!("learner `{name}`: cannot start its thread: {e}")))?;
        let sh = shared.clone();
        let watch = session
            .liveliness()
            .declare_subscriber(learn_key(name, "worker/*"))
            .callback(move |sample| {
                if sample.kind() != SampleKind::Delete {
                    return;
                }
                let id = sample
                    .key_expr()
                    .as_str()
                    .rsplit('/')
                    .next()
                    .and_then(|h| u64::from_str_radix(h, 16).ok());
                if let (Some(id), Ok(mut s)) = (id, sh.lock()) {
                    for (i, slot) in s.slots.iter_mut().enumerate() {
                        if slot.as_ref().is_some_and(|x| x.worker == id) {
                            log(format!(
                                "learner: worker `{}` (index {i}) is gone; its index is free",
                                slot.as_ref().map(|x| x.name.as_str()).unwrap_or("")
                            ));
                            *slot = None;
                        }
                    }
                }
            })
            .wait()
            .map_err(|e| zerr("watch worker tokens", e))?;
        parts.push(Box::new(watch));
        let token = session
            .liveliness()
            .declare_token(learn_key(name, "alive"))
            .wait()
            .map_err(|e| zerr("declare its liveliness token", e))?;
        parts.push(Box::new(token));
        Ok(Learner {
            name: name.to_string(),
            session,
            stop,
            service: Some(service),
            shared,
            rollouts: rx,
            rejections,
            endpoints: net.listen.clone().unwrap_or_default(),
            _parts: parts,
        })
    }

    /// The endpoints it listens on (empty when a zenoh config file says).
    pub fn endpoints(&self) -> &[String] {
        &self.endpoints
    }

    /// Requests rejected so far.
    pub fn rejections(&self) -> &Rejections {
        &self.rejections
    }

    /// Workers holding an index now.
    pub fn connected(&self) -> usize {
        self.shared
            .lock()
            .map(|s| s.slots.iter().flatten().count())
            .unwrap_or(0)
    }

    /// Makes `w` the current weights and wakes waiting workers. Files whose name starts with
    /// `world_model` are left out for workers that have `w.world_model_version` already.
    pub fn publish(&self, w: Weights) -> Result<()> {
        let light = Weights {
            files: w
                .files
                .iter()
                .filter(|(n, _)| !n.starts_with("world_model"))
                .cloned()
                .collect(),
            ..w.clone()
        };
        let (full, light) = (encode(&Msg::Weights(w.clone())), encode(&Msg::Weights(light)));
        {
            let mut s = self
                .shared
                .lock()
                .map_err(|_| Error::other("the learner's state is poisoned"))?;
            s.full = Some(Arc::new(full));
            s.light = Some(Arc::new(light));
            s.version = w.version;
            s.world_model_version = w.world_model_version;
        }
        if let Err(e) = self
            .session
            .put(learn_key(&self.name, "version"), Vec::<u8>::new())
            .wait()
        {
            log(format!("learner: cannot announce version {}: {e}", w.version));
        }
        Ok(())
    }

    /// Waits for a rollout of `version` (or up to `max_staleness` versions older) from every
    /// index. Older rollouts are dropped and counted. Once `timeout` has passed and at least
    /// one rollout is in, it returns with the rest listed as missing; with none it keeps
    /// waiting, calling `waiting(seconds, connected workers)` every 10 s, until `give_up`,
    /// which is an error.
    pub fn gather(
        &self,
        version: u64,
        max_staleness: u64,
        timeout: Duration,
        give_up: Duration,
        mut waiting: impl FnMut(f64, usize),
    ) -> Result<Gathered> {
        let workers = self.shared.lock().map(|s| s.workers).unwrap_or(0);
        let start = Instant::now();
        let mut next_note = Duration::from_secs(10);
        let mut by_index: Vec<Option<Received>> = (0..workers).map(|_| None).collect();
        let mut stale = 0;
        let mut queue = VecDeque::new();
        loop {
            while let Ok(r) = self.rollouts.try_recv() {
                queue.push_back(r);
            }
            while let Some(r) = queue.pop_front() {
                if r.version + max_staleness < version || r.version > version || r.index as usize >= workers {
                    stale += 1;
                    continue;
                }
                let slot = &mut by_index[r.index as usize];
                if slot.as_ref().is_none_or(|old| old.version < r.version) {
                    if slot.is_some() {
                        stale += 1;
                    }
                    *slot = Some(r);
                } else {
                    stale += 1;
                }
            }
            let have = by_index.iter().flatten().count();
            let waited = start.elapsed();
            if have == workers || (have > 0 && waited >= timeout) {
                let missing = (0..workers as u32)
                    .filter(|&i| by_index[i as usize].is_none())
                    .collect();
                return Ok(Gathered {
                    rollouts: by_index.into_iter().flatten().collect(),
                    stale,
                    missing,
                });
            }
            if waited >= give_up {
                return Err(Error::other(format!(
                    "no rollout of version {version} from any worker within {:.0} s ({} of {workers} workers joined); start them with `wmrun worker --learner {} --connect <this learner's endpoint>`",
                    give_up.as_secs_f64(),
                    self.connected(),
                    self.name
                )));
            }
            if have == 0 && waited >= next_note {
                waiting(waited.as_secs_f64(), self.connected());
                next_note += Duration::from_secs(10);
            }
            if let Ok(r) = self.rollouts.recv_timeout(Duration::from_millis(50)) {
                queue.push_back(r);
            }
        }
    }

    /// Ends the run: every later request of a worker is answered with `Stop`.
    pub fn stop(&self, why: &str) {
        if let Ok(mut s) = self.shared.lock() {
            s.stopped = Some(why.to_string());
        }
        let _ = self
            .session
            .put(learn_key(&self.name, "version"), Vec::<u8>::new())
            .wait();
    }
}

impl Drop for Learner {
    fn drop(&mut self) {
        self.stop("the learner stopped");
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.service.take() {
            let _ = t.join();
        }
    }
}

/// The default endpoint a learner listens on (one port above `wmrun serve`'s).
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7448";

/// What [`WorkerLink::next_weights`] got.
#[derive(Debug)]
pub enum Next {
    /// Newer weights.
    Weights(Weights),
    /// The run is over.
    Stop(String),
}

/// A worker's side of the link to its learner.
pub struct WorkerLink {
    name: String,
    id: u64,
    session: zenoh::Session,
    wake: Receiver<()>,
    timeout: Duration,
    key: SessionKey,
    seq: std::sync::atomic::AtomicU32,
    rejections: Rejections,
    _parts: Vec<Box<dyn Send + Sync>>,
}

impl std::fmt::Debug for WorkerLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerLink")
            .field("learner", &self.name)
            .field("id", &format_args!("{:016x}", self.id))
            .finish_non_exhaustive()
    }
}

/// How [`ask`] takes replies.
enum Expect<'a> {
    /// A `Welcome` sealed with the key its accept gives (or a refusal).
    Welcome(Handshake<'a>, Hello),
    /// Replies sealed with the session's key, numbered as the request.
    Session(&'a SessionKey, u32),
}

/// Sends `msg` (already encoded as `payload`) to learner `name`'s `op` and takes the first
/// reply that `expect` accepts; others (a peer answering in the learner's name) are counted
/// and skipped. Without one, an unsealed refusal of the learner is the answer (it refuses
/// requests it cannot place in a session); else an error.
fn ask(
    session: &zenoh::Session,
    name: &str,
    op: &str,
    payload: Vec<u8>,
    timeout: Duration,
    expect: Expect<'_>,
    rejections: &Rejections,
) -> Result<(Msg, Option<SessionKey>)> {
    let replies = session
        .get(learn_key(name, op))
        .payload(payload)
        .consolidation(ConsolidationMode::None)
        .target(QueryTarget::All)
        .timeout(timeout)
        .wait()
        .map_err(|e| Error::other(format!("cannot send the {op} request: {e}")))?;
    let mut refusal = None;
    let mut problem = None;
    while let Ok(r) = replies.recv() {
        let bytes = match r.result() {
            Ok(s) => s.payload().to_bytes().into_owned(),
            Err(e) => {
                problem = Some(format!(
                    "the learner answered {op} with a zenoh error: {}",
                    String::from_utf8_lossy(&e.payload().to_bytes())
                ));
                continue;
            }
        };
        let f = match decode_framed(&bytes) {
            Ok(f) => f,
            Err(e) => {
                rejections.count(e.reason());
                problem = Some(format!("the learner's reply to {op} could not be read: {e}"));
                continue;
            }
        };
        if !f.sealed {
            match f.msg {
                Msg::Refused { .. } | Msg::Stop { .. } if refusal.is_none() => refusal = Some(f.msg),
                _ => {
                    rejections.count(Reason::Unauthenticated);
                    problem = Some(format!("an unsealed reply to {op}, skipped"));
                }
            }
            continue;
        }
        let key = match (&expect, &f.msg) {
            (Expect::Welcome(hs, hello), Msg::Welcome(w)) => hs.finish(hello, &w.accept),
            (Expect::Welcome(..), _) => None,
            (Expect::Session(k, seq), _) => (f.seq == *seq).then(|| (*k).clone()),
        };
        match key {
            Some(k) if k.open(&bytes).is_some() => return Ok((f.msg, Some(k))),
            _ => {
                let n = rejections.count(Reason::Unauthenticated);
                log(format!(
                    "worker: skipped a reply to {op} that is not sealed by learner `{name}`'s session (a peer \
                     answering in its name, or another shared secret) [{n} rejected so far]"
                ));
                problem = Some(format!(
                    "a reply to {op} not sealed by the learner's session (another shared secret?)"
                ));
            }
        }
    }
    if let Some(m) = refusal {
        return Ok((m, None));
    }
    Err(Error::other(problem.unwrap_or_else(|| {
        format!(
            "no learner answered the {op} request within {:.0} s",
            timeout.as_secs_f64()
        )
    })))
}

impl WorkerLink {
    /// Connects to learner `name` and joins it, trying for `timeout` (the learner may not be
    /// up yet). `timeout` is also how long later requests wait for the learner. Each attempt
    /// joins under a new worker id (and liveliness token): the learner never gives an index
    /// to an id that holds one.
    pub fn join(net: &NetConfig, name: &str, worker_name: &str, timeout: Duration) -> Result<(WorkerLink, Welcome)> {
        check_name(name, "learner name").map_err(|e| Error::config("--learner", e.to_string()))?;
        let secret = net.secret()?;
        let session = net.open()?;
        let zerr = |what: &str, e: zenoh::Error| Error::other(format!("worker: cannot {what}: {e}"));
        let (tx, wake) = channel();
        let sub = session
            .declare_subscriber(learn_key(name, "version"))
            .callback(move |_| {
                let _ = tx.send(());
            })
            .wait()
            .map_err(|e| zerr("subscribe to the learner's versions", e))?;
        let rejections = Rejections::default();
        let start = Instant::now();
        loop {
            let id = random_id();
            let token = session
                .liveliness()
                .declare_token(learn_key(name, &format!("worker/{id:016x}")))
                .wait()
                .map_err(|e| zerr("declare its liveliness token", e))?;
            let hs = Handshake {
                secret: secret.as_ref(),
                label: LEARN_LABEL,
                context: name,
                id,
            };
            let hello = hs.hello();
            let join = encode(&Msg::Join {
                worker: id,
                name: worker_name.to_string(),
                hello,
            });
            let asked = ask(
                &session,
                name,
                "join",
                join,
                Duration::from_secs(2),
                Expect::Welcome(hs, hello),
                &rejections,
            );
            match asked {
                Ok((Msg::Welcome(w), Some(key))) => {
                    let link = WorkerLink {
                        name: name.to_string(),
                        id,
                        session,
                        wake,
                        timeout,
                        key,
                        seq: std::sync::atomic::AtomicU32::new(0),
                        rejections,
                        _parts: vec![Box::new(token), Box::new(sub)],
                    };
                    return Ok((link, w));
                }
                Ok((Msg::Refused { message }, _)) => {
                    return Err(Error::other(format!("learner `{name}` refused this worker: {message}")));
                }
                Ok((Msg::Stop { message }, _)) => {
                    return Err(Error::other(format!("learner `{name}` has stopped: {message}")));
                }
                Ok((other, _)) => {
                    return Err(Error::other(format!("learner `{name}` answered join with {other:?}")));
                }
                Err(e) if start.elapsed() >= timeout => {
                    return Err(Error::other(format!(
                        "no learner `{name}` answered within {:.0} s ({}; {e}); start it with `wmrun train ... --set \
                         run.workers.count=N`{}",
                        timeout.as_secs_f64(),
                        net.describe(),
                        if secret.is_some() {
                            " with the same shared secret"
                        } else {
                            ""
                        }
                    )));
                }
                Err(_) => {
                    drop(token);
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
        }
    }

    /// This worker's id.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Replies this worker skipped (not sealed by its learner's session, unreadable).
    pub fn rejections(&self) -> &Rejections {
        &self.rejections
    }

    fn ask(&self, op: &str, msg: &Msg, timeout: Duration) -> Result<Msg> {
        let seq = self.seq.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        let payload = encode_sealed(msg, seq, &self.key);
        let expect = Expect::Session(&self.key, seq);
        ask(
            &self.session,
            &self.name,
            op,
            payload,
            timeout,
            expect,
            &self.rejections,
        )
        .map(|(m, _)| m)
    }

    /// Waits for weights newer than `have_version` (asking again when the learner announces
    /// a version, and every half second), for at most the link's timeout.
    pub fn next_weights(&self, have_version: u64, have_world_model: Option<u64>) -> Result<Next> {
        let req = Msg::WeightsRequest {
            worker: self.id,
            have_version,
            have_world_model: have_world_model.unwrap_or(u64::MAX),
        };
        let start = Instant::now();
        let mut last_err = None;
        while start.elapsed() < self.timeout {
            while self.wake.try_recv().is_ok() {}
            match self.ask("weights", &req, self.timeout.min(Duration::from_secs(30))) {
                Ok(Msg::Weights(w)) => return Ok(Next::Weights(w)),
                Ok(Msg::Stop { message }) => return Ok(Next::Stop(message)),
                Ok(Msg::NotYet { .. }) => {
                    last_err = None;
                    let _ = self.wake.recv_timeout(Duration::from_millis(500));
                }
                Ok(Msg::Refused { message }) => return Err(Error::other(format!("the learner refused: {message}"))),
                Ok(other) => return Err(Error::other(format!("the learner answered weights with {other:?}"))),
                Err(e) => {
                    last_err = Some(e.to_string());
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
        }
        Err(Error::other(format!(
            "no new weights from learner `{}` within {:.0} s ({})",
            self.name,
            self.timeout.as_secs_f64(),
            last_err.unwrap_or_else(|| "it is still learning, or stuck".into())
        )))
    }

    /// Sends a rollout. `Ok(None)` when received, `Ok(Some(why))` when the run is over.
    pub fn send_rollout(&self, index: u32, version: u64, dict: TensorDict) -> Result<Option<String>> {
        let msg = Msg::Rollout {
            worker: self.id,
            index,
            version,
            dict,
        };
        match self.ask("rollout", &msg, self.timeout)? {
            Msg::Ack => Ok(None),
            Msg::Stop { message } => Ok(Some(message)),
            Msg::Refused { message } => Err(Error::other(format!("the learner refused the rollout: {message}"))),
            other => Err(Error::other(format!("the learner answered a rollout with {other:?}"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use wm_core::Tensor;

    fn samples() -> Vec<Msg> {
        vec![
            Msg::Join {
                worker: 7,
                name: "host:1".into(),
                hello: Hello {
                    nonce: [1; 16],
                    proof: [2; 16],
                },
            },
            Msg::Welcome(Welcome {
                index: 1,
                workers: 2,
                seed_base: 9,
                config: "[run]\nseed = 1\n".into(),
                accept: Accept {
                    nonce: [3; 16],
                    proof: [4; 16],
                },
            }),
            Msg::Refused { message: "no".into() },
            Msg::WeightsRequest {
                worker: 7,
                have_version: 3,
                have_world_model: u64::MAX,
            },
            Msg::Weights(Weights {
                version: 4,
                world_model_version: 1,
                seed: 5,
                frames: true,
                latents: false,
                files: vec![
                    ("policy.safetensors".into(), vec![1, 2, 3]),
                    ("world_model.safetensors".into(), vec![]),
                ],
            }),
            Msg::NotYet { version: 4 },
            Msg::Stop { message: "done".into() },
            Msg::Rollout {
                worker: 7,
                index: 1,
                version: 4,
                dict: TensorDict::new()
                    .with("a", Tensor::from_f32(&[2, 3], vec![0.5; 6]).unwrap())
                    .with("b", Tensor::from_i64(&[0], vec![]).unwrap())
                    .with("c", Tensor::from_u8(&[1, 1, 2], vec![3, 4]).unwrap()),
            },
            Msg::Ack,
        ]
    }

    #[test]
    fn every_message_round_trips() {
        let h = Handshake {
            secret: None,
            label: LEARN_LABEL,
            context: "t",
            id: 7,
        };
        let (_, key) = h.accept(&h.hello());
        for m in samples() {
            assert_eq!(decode(&encode(&m)).unwrap(), m);
            let sealed = encode_sealed(&m, 9, &key);
            let f = decode_framed(&sealed).unwrap();
            assert_eq!((f.msg, f.sealed, f.seq), (m.clone(), true, 9));
            assert!(key.open(&sealed).is_some(), "the tag verifies");
            let mut forged = sealed.clone();
            forged[HEADER_LEN] ^= 1;
            assert!(key.open(&forged).is_none(), "a changed body does not");
        }
    }

    #[test]
    fn other_versions_truncations_and_trailing_bytes_are_refused() {
        for m in samples() {
            let other = VERSION + 1;
            let e = decode(&encode_with_version(other, &m)).unwrap_err();
            assert!(e.to_string().contains(&format!("version {other}")), "{e}");
            let b = encode(&m);
            for cut in 0..b.len() {
                assert!(decode(&b[..cut]).is_err(), "{m:?} cut at {cut}");
            }
            let mut long = b.clone();
            long.push(0);
            assert!(decode(&long).is_err());
        }
    }

    /// Random bytes, and random corruptions of valid messages, never panic the decoder.
    #[test]
    fn random_bytes_never_panic() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let valid: Vec<Vec<u8>> = samples().iter().map(encode).collect();
        let mut accepted = 0;
        for i in 0..20_000 {
            let mut b = if i % 2 == 0 {
                (0..rng.random_range(0..96)).map(|_| rng.random()).collect()
            } else {
                valid[i % valid.len()].clone()
            };
            if !b.is_empty() {
                for _ in 0..rng.random_range(1..4) {
                    let k = rng.random_range(0..b.len());
                    b[k] = rng.random();
                }
            }
            if decode(&b).is_ok() {
                accepted += 1;
            }
        }
        eprintln!(
            "fuzz learner/worker messages: 20000 inputs, {accepted} accepted, {} refused, none panicked",
            20_000 - accepted
        );
    }
}

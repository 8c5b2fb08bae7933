//! Zenoh sessions as wmrun opens them: how to reach the network ([`NetConfig`]: a zenoh
//! config file, endpoints, the deployment's secret), the runtime wmrun's processes use, the
//! key namespace, names that become key chunks, and ids.
//!
//! Without a zenoh config file, sessions are peers on loopback with multicast and gossip
//! scouting off; the explicit `listen` and `connect` endpoints go on top.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use wm_core::{Error, Result};
use zenoh::Wait;

/// The first chunk of every key expression.
pub const NAMESPACE: &str = "wmrun";
const FORBIDDEN: &[char] = &['/', '*', '$', '?', '#', '@'];

/// Checks a name that becomes a key-expression chunk (a simulator's, a learner's): one
/// chunk, no wildcards, no spaces. `what` names it in the error ("simulator name").
pub fn check_name(name: &str, what: &str) -> Result<()> {
    if name.is_empty() {
        return Err(Error::config("id", format!("the {what} is empty")));
    }
    if let Some(c) = name.chars().find(|c| FORBIDDEN.contains(c) || c.is_whitespace()) {
        return Err(Error::config(
            "id",
            format!("{what} `{name}` contains {c:?}; names are one zenoh key chunk without / * $ ? # @ or spaces"),
        ));
    }
    Ok(())
}

/// The zenoh runtime wmrun's processes use unless `ZENOH_RUNTIME` says otherwise: every
/// task handed over to one application runtime of one worker thread. On a 2-core machine this
/// halves a lockstep round trip (fewer threads taking turns: docs/RESULTS.md, "Simulators over
/// zenoh"). zenoh reads it once, when its first session opens.
pub const RUNTIME_DEFAULT: &str =
    "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))";

/// Sets `ZENOH_RUNTIME` to [`RUNTIME_DEFAULT`] unless it is set already.
///
/// # Safety
/// Changes the process environment: call it first thing in `main`, before any other thread
/// starts (the `wmrun` binary and the benchmarks do).
pub unsafe fn use_runtime_default() {
    if std::env::var_os("ZENOH_RUNTIME").is_none() {
        // SAFETY: the caller guarantees no other thread runs yet.
        unsafe { std::env::set_var("ZENOH_RUNTIME", RUNTIME_DEFAULT) };
    }
}

/// How to reach the zenoh network.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct NetConfig {
    /// A zenoh config file (JSON5): endpoints, routers, TLS, access control. Without it the
    /// loopback defaults of the module docs apply.
    pub zenoh_config: Option<PathBuf>,
    /// Endpoints to listen on; `None`: none (agents) or the file's.
    pub listen: Option<Vec<String>>,
    /// Endpoints to connect to; `None`: the file's, or nothing.
    pub connect: Option<Vec<String>>,
    /// A file holding the deployment's shared secret (docs/PROTOCOL.md, "Sessions"); `None`:
    /// the `WMRUN_ZENOH_SECRET` variable, or no secret.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub secret_file: Option<PathBuf>,
}

impl NetConfig {
    /// The zenoh config: the file (if any), else the loopback defaults, then the explicit
    /// `listen` and `connect` endpoints on top.
    pub fn to_zenoh(&self) -> Result<zenoh::Config> {
        let set = |c: &mut zenoh::Config, k: &str, v: &str| {
            c.insert_json5(k, v)
                .map_err(|e| Error::config("zenoh_config", format!("cannot set {k} = {v}: {e}")))
        };
        let mut c = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| {
                Error::config(
                    "zenoh_config",
                    format!("cannot load zenoh config {}: {e}", path.display()),
                )
            })?,
            None => {
                let mut c = zenoh::Config::default();
                set(&mut c, "mode", "\"peer\"")?;
                set(&mut c, "scouting/multicast/enabled", "false")?;
                set(&mut c, "scouting/gossip/enabled", "false")?;
                set(&mut c, "listen/endpoints", "[]")?;
                set(
                    &mut c,
                    "connect/retry",
                    "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}",
                )?;
                c
            }
        };
        let list = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
        if let Some(l) = &self.listen {
            set(&mut c, "listen/endpoints", &list(l))?;
        }
        if let Some(l) = &self.connect {
            set(&mut c, "connect/endpoints", &list(l))?;
        }
        Ok(c)
    }

    /// The deployment's shared secret: [`NetConfig::secret_file`]'s, else the
    /// [`crate::auth::SECRET_ENV`] variable's, else none.
    pub fn secret(&self) -> Result<Option<crate::auth::Secret>> {
        crate::auth::Secret::resolve(self.secret_file.as_deref())
    }

    /// Opens a zenoh session with this config.
    pub fn open(&self) -> Result<zenoh::Session> {
        let c = self.to_zenoh()?;
        zenoh::open(c)
            .wait()
            .map_err(|e| Error::other(format!("cannot open a zenoh session ({}): {e}", self.describe())))
    }

    /// A short description for messages: the file, or the endpoints.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(p) = &self.zenoh_config {
            parts.push(format!("zenoh config {}", p.display()));
        }
        if let Some(l) = &self.listen {
            parts.push(format!("listening on {}", l.join(", ")));
        }
        if let Some(c) = &self.connect {
            parts.push(format!("connecting to {}", c.join(", ")));
        }
        if parts.is_empty() {
            "zenoh defaults".into()
        } else {
            parts.join("; ")
        }
    }
}

/// A query's request kind (the rest of its key after `prefix`, empty when the key does not
/// start with it) and its payload's bytes (empty without a payload).
pub fn query_parts(query: &zenoh::query::Query, prefix: &str) -> (String, Vec<u8>) {
    let op = query.key_expr().as_str().strip_prefix(prefix).unwrap_or("").to_string();
    let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    (op, bytes)
}

/// Prints a log line of the zenoh plugin on stderr.
pub fn log(msg: impl AsRef<str>) {
    eprintln!("[wmrun zenoh] {}", msg.as_ref());
}

/// A fresh random non-zero id.
pub fn random_id() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(COUNTER.fetch_add(1, Ordering::Relaxed));
    h.write_u32(std::process::id());
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0),
    );
    h.finish().max(1)
}

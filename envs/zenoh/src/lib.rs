//! # zenoh: wmrun envs across the zenoh network
//!
//! - The env family `zenoh:` ([`RemoteEnv`]): `--env zenoh:<sim>` drives a lockstep simulator
//!   named `<sim>` anywhere on the zenoh network; `--env zenoh:<pattern>` (`car-*`, `*`) takes a
//!   free live simulator whose name matches, so a vector env of N envs spreads over N
//!   simulators ([`list_sims`] shows which are live). Config keys: [`ZenohEnvConfig`].
//! - [`Server`]: any `Box<dyn Env>` as a simulator (`wmrun serve --env ENV --name SIM`), in
//!   lockstep or streaming mode.
//! - [`StreamClient`]: the agent side of streaming mode.
//! - [`protocol`]: the versioned wire format of simulators (`docs/PROTOCOL.md`), which a
//!   Python peer implements with eclipse-zenoh and numpy (`examples/python-sim/`).
//!
//! Sessions, peer authentication and the wire primitives are `wm-zenoh`'s, shared with the
//! learner and rollout workers of distributed training (`wm-workers`).
//!
//! Defaults need no router and no multicast: peers on loopback, simulators listening on
//! `tcp/127.0.0.1:7447` (or the port they are given), agents connecting to the endpoints in
//! `connect`. A zenoh JSON5 file (`zenoh_config`, `--zenoh-config`) sets anything else.

#![warn(missing_docs)]
#![forbid(unsafe_code)]

pub mod net;
pub mod protocol;
pub mod remote;
pub mod server;
pub mod stream;

pub use net::Agent;
pub use protocol::{Mode, SimInfo};
pub use remote::{RemoteEnv, ZenohEnvConfig};
pub use server::{ServeOptions, Server};
pub use stream::{StreamClient, StreamObs};
pub use wm_zenoh::NetConfig;
/// The zenoh crate this one is built on (for raw sessions next to the wmrun ones).
pub use zenoh;

use std::time::Duration;
use wm_core::plugin::{Factory, Json, parse_config};
use wm_core::{Env, Result, StaticPlugin};

fn make(config: &Json) -> Result<Box<dyn Env>> {
    let cfg: ZenohEnvConfig = parse_config(config)?;
    Ok(Box::new(RemoteEnv::new(cfg)?))
}

/// Validates a `zenoh:` config and fills in its defaults.
pub fn resolve(config: &Json) -> Result<Json> {
    let cfg: ZenohEnvConfig = parse_config(config)?;
    Ok(serde_json::to_value(cfg.resolved()?)?)
}

/// The live simulators matching `cfg.id` (a name or a pattern), sorted: what a `zenoh:`
/// env with this config can pick from.
pub fn list_sims(cfg: &ZenohEnvConfig, timeout: Duration) -> Result<Vec<String>> {
    let cfg = cfg.clone().resolved()?;
    Agent::shared(&cfg.net())?.list_sims(&cfg.id, timeout)
}

/// The plugins of this crate: the `zenoh:` env family.
pub const PLUGINS: &[StaticPlugin] = &[StaticPlugin {
    name: "zenoh:",
    version: env!("CARGO_PKG_VERSION"),
    description: "a simulator over zenoh: zenoh:<sim>, or zenoh:<pattern> for one of several (wmrun serve, examples/python-sim)",
    factory: Factory::Env(make),
    resolve_config: resolve,
}];

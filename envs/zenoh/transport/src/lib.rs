//! # wm-zenoh: what wmrun's zenoh protocols share
//!
//! Two jobs travel over zenoh: simulators and the agents that drive them (`wm-env-zenoh`:
//! the `zenoh:` env family and `wmrun serve`), and distributed training's learner and rollout
//! workers (`wm-workers`). Both open their sessions, authenticate their peers and frame their
//! messages with this crate:
//!
//! - [`session`]: [`NetConfig`] (a zenoh config file, endpoints, the shared secret), the
//!   zenoh runtime wmrun uses, the key namespace, names and ids;
//! - [`auth`]: the handshake, session keys, message tags, the replay window and the
//!   deployment's secret (docs/PROTOCOL.md, "Sessions");
//! - [`wire`]: tensors, strings, the checked reader, limits and the counted reasons a
//!   message is rejected.

#![warn(missing_docs)]

pub mod auth;
pub mod session;
pub mod wire;

pub use session::NetConfig;
/// The zenoh crate this one is built on.
pub use zenoh;

//! # wmrun
//!
//! The `wmrun` application: the plugin [`registry`] (built-in plugins plus libraries loaded
//! at run time), run [`config`]uration, the generic [`train`]ing driver and its phases
//! ([`pretrain`], [`rollout`], [`imagine`], [`refit`], [`checkpoint`]), [`eval`]uation,
//! and the command-line interface in `main.rs`. The interfaces themselves live in `wm-core`
//! and the C ABI in `wm-abi`.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod agent;
pub mod bench;
pub(crate) mod buffer;
pub mod checkpoint;
pub mod collect;
pub mod config;
pub mod dream;
pub mod eval;
pub mod export;
pub mod files;
pub mod gym_eval;
pub(crate) mod imagine;
pub mod pictures;
pub mod plot;
pub mod presets;
pub(crate) mod pretrain;
pub mod progress;
pub(crate) mod refit;
pub mod registry;
pub(crate) mod rollout;
pub(crate) mod rows;
pub(crate) mod runlog;
pub mod serve;
pub mod stall;
pub mod train;
pub mod train_wm;
pub(crate) mod trainer;
pub mod workers;

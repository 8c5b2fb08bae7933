//! # wmrun
//!
//! The `wmrun` application: the plugin [`registry`] (built-in plugins plus libraries loaded
//! at run time), run [`config`]uration, the generic [`train`]ing driver, [`eval`]uation,
//! and the command-line interface in `main.rs`. The interfaces themselves live in `wm-core`
//! and the C ABI in `wm-abi`.

#![warn(missing_docs)]

pub mod bench;
pub mod collect;
pub mod config;
pub mod dream;
pub mod eval;
pub mod export;
pub mod files;
pub mod pictures;
pub mod plot;
pub mod presets;
pub mod registry;
pub(crate) mod rollout;
pub mod serve;
pub mod stall;
pub mod train;
pub mod train_wm;
pub mod workers;

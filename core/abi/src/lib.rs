//! # wm-abi
//!
//! wmrun's plugin ABI, version [`ffi::ABI_VERSION`]: plain C across the boundary, so plugins
//! may be written in Rust (with [`export_plugins!`], no `unsafe` needed) or in C (with
//! `include/wmrun_plugin.h`).
//!
//! - [`ffi`]: the `#[repr(C)]` descriptors and function tables.
//! - [`export`]: the plugin side behind [`export_plugins!`]: panics caught, instances poisoned.
//! - [`host`]: the loader and the wrappers that make a loaded plugin a `wm_core::Env`,
//!   `Policy` or `WorldModel`.
//! - [`conv`]: tensor and sink conversions used by both sides.

#![warn(missing_docs)]

pub mod conv;
pub mod export;
pub mod ffi;
pub mod host;

pub use host::{PluginHandle, load_library};

/// The C header describing this ABI, for C and C++ plugin authors.
pub const C_HEADER: &str = include_str!("../include/wmrun_plugin.h");

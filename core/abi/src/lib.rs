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

//!
//! # Safety
//!
//! All of wmrun's `unsafe` code that crosses the plugin boundary is in this crate, and every
//! `unsafe` block in it relies on these invariants (its `SAFETY` comment names which):
//!
//! - **(A1) Lifetimes.** A pointer obtained from a library (its descriptors, tables,
//!   function pointers, instances) is used only while an `Arc` of that library is held, and
//!   libraries are opened with `RTLD_NODELETE`, so their code stays mapped for the process.
//! - **(A2) Tables.** A function table is read only by `host::read_table`: null, alignment
//!   and `struct_size` (at least one field, a whole number of pointer-sized fields) are checked
//!   before anything is read, and at most `struct_size` bytes are copied into a zeroed Rust
//!   struct whose fields are all `usize` or `Option<extern "C" fn>`, for which zero is valid
//!   (what an older plugin lacks becomes `None`).
//! - **(A3) Borrowed memory.** A call into a plugin passes pointers only to memory the caller
//!   owns and keeps alive for the whole call (byte slices, tensor views, sinks); the plugin may
//!   not keep them after it returns (the header's contract). Outputs come back only through
//!   sinks, which copy them into memory Rust owns, within the lengths they declare.
//! - **(A4) One user per instance.** An instance pointer is used by one thread at a time
//!   (every call takes `&mut self`; wrappers are `Send`, not `Sync`) and destroyed exactly
//!   once, in `Drop`.
//! - **(A5) No unwinding across the boundary.** The exporting side runs every plugin call
//!   inside `catch_unwind` and returns a status instead of a panic; the host calls a
//!   library's entry point inside `catch_unwind` too.
//! - **(A6) Strings.** A C string from a plugin is checked for null and read with `CStr`
//!   (NUL-terminated, as the header requires) into an owned `String`.

#![warn(missing_docs)]

pub mod conv;
pub mod export;
pub mod ffi;
pub mod host;

pub use host::{PluginHandle, load_library};

/// The C header describing this ABI, for C and C++ plugin authors.
pub const C_HEADER: &str = include_str!("../include/wmrun_plugin.h");

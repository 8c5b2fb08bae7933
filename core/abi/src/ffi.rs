//! The `#[repr(C)]` types of the plugin ABI, mirrored one for one in `include/wmrun_plugin.h`.
//!
//! Rules of the boundary:
//! - The host owns every buffer. Inputs are borrowed for the duration of a call; outputs are
//!   written into host memory: fixed-shape outputs (observations, frames) into a tensor the
//!   host passes, variable outputs into memory the host hands out through a [`WmTensorSink`]
//!   or a [`WmSink`] (bytes: JSON, error messages).
//! - Every function returns an `i32` status (`wm_core::status`); on failure it may write a
//!   message to its `err` sink.
//! - Strings and configs are UTF-8 JSON passed as `(pointer, length)`.
//! - Every table starts with its own size in bytes, so tables can grow without breaking
//!   older hosts or plugins.

use std::ffi::{c_char, c_void};

/// The ABI version this crate speaks. A host refuses a library of any other version.
pub const ABI_VERSION: u32 = 1;

/// The one symbol every plugin library exports: `const WmLibrary *wmrun_plugin_entry(void)`.
pub const ENTRY_SYMBOL: &str = "wmrun_plugin_entry";

/// Signature of the entry symbol.
pub type EntryFn = unsafe extern "C" fn() -> *const WmLibrary;

/// Borrowed bytes `(ptr, len)`; `ptr` may be null when `len` is 0.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct WmBytes {
    /// First byte.
    pub ptr: *const u8,
    /// Number of bytes.
    pub len: usize,
}

impl WmBytes {
    /// Borrows a byte slice.
    pub fn from_slice(s: &[u8]) -> Self {
        WmBytes {
            ptr: s.as_ptr(),
            len: s.len(),
        }
    }

    /// The bytes.
    ///
    /// # Safety
    /// `ptr` must point to `len` readable bytes that outlive `'a` (or `len` must be 0).
    pub unsafe fn as_slice<'a>(&self) -> &'a [u8] {
        if self.len == 0 || self.ptr.is_null() {
            &[]
        } else {
            unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
        }
    }
}

/// A host-owned byte sink: the plugin calls `write` (possibly several times) to append bytes.
#[repr(C)]
pub struct WmSink {
    /// Host context, passed back to `write`.
    pub ctx: *mut c_void,
    /// Appends `len` bytes at `data`.
    pub write: Option<unsafe extern "C" fn(ctx: *mut c_void, data: *const u8, len: usize)>,
}

/// A tensor: dtype code (0 u8, 1 f32, 2 i64), shape and contiguous row-major data.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct WmTensor {
    /// `WMRUN_DTYPE_*`.
    pub dtype: u32,
    /// Number of dimensions.
    pub ndim: u32,
    /// `ndim` extents.
    pub shape: *const usize,
    /// The elements (read-only for inputs, writable for outputs).
    pub data: *mut c_void,
    /// Number of elements (the product of the shape).
    pub numel: usize,
}

/// A named tensor (for batches).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct WmNamedTensor {
    /// Name, UTF-8.
    pub name: WmBytes,
    /// The tensor.
    pub tensor: WmTensor,
}

/// A host-owned allocator of output tensors: the plugin asks for a named tensor of a dtype and
/// shape and fills the zeroed memory it gets back (null on failure).
#[repr(C)]
pub struct WmTensorSink {
    /// Host context.
    pub ctx: *mut c_void,
    /// Returns memory for `numel(shape)` elements of `dtype`, or null.
    pub alloc: Option<
        unsafe extern "C" fn(
            ctx: *mut c_void,
            name: WmBytes,
            dtype: u32,
            ndim: u32,
            shape: *const usize,
        ) -> *mut c_void,
    >,
}

/// The scalar results of an env step.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct WmStepResult {
    /// Reward.
    pub reward: f64,
    /// 1 when the episode terminated.
    pub terminated: u8,
    /// 1 when the episode was truncated.
    pub truncated: u8,
}

/// Env functions. `inst` is the pointer `create` returned.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct WmEnvVTable {
    /// `sizeof(WmEnvVTable)` as the plugin was built.
    pub struct_size: usize,
    /// Writes the `EnvSpec` as JSON to `out`.
    pub spec: Option<unsafe extern "C" fn(inst: *mut c_void, out: *const WmSink, err: *const WmSink) -> i32>,
    /// Resets (seed used when `has_seed` is 1), fills `obs`, writes the info JSON to `info`.
    pub reset: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            has_seed: u8,
            seed: u64,
            options: WmBytes,
            obs: *const WmTensor,
            info: *const WmSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// Steps with `action`, fills `obs` and `result`, writes the info JSON (may write nothing).
    pub step: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            action: *const WmTensor,
            obs: *const WmTensor,
            result: *mut WmStepResult,
            info: *const WmSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// Fills an RGB `[h, w, 3]` u8 frame (null: the env does not render).
    pub render: Option<unsafe extern "C" fn(inst: *mut c_void, frame: *const WmTensor, err: *const WmSink) -> i32>,
    /// Releases resources; may be called twice.
    pub close: Option<unsafe extern "C" fn(inst: *mut c_void, err: *const WmSink) -> i32>,
    /// Frees the instance. Never fails; called exactly once.
    pub destroy: Option<unsafe extern "C" fn(inst: *mut c_void)>,
}

/// Policy functions.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct WmPolicyVTable {
    /// `sizeof(WmPolicyVTable)` as the plugin was built.
    pub struct_size: usize,
    /// Writes the `PolicySpec` as JSON.
    pub spec: Option<unsafe extern "C" fn(inst: *mut c_void, out: *const WmSink, err: *const WmSink) -> i32>,
    /// Acts on a `[B, F...]` batch; allocates and fills `actions` `[B, A...]`, `log_probs` `[B]`
    /// f32 and `values` `[B]` f32 through `out`. `deterministic` 1 or 0 (then draws from `seed`).
    pub act: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            inputs: *const WmTensor,
            deterministic: u8,
            seed: u64,
            out: *const WmTensorSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// Learns from `n` named tensors; writes metrics as a JSON object of numbers.
    pub learn: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            batch: *const WmNamedTensor,
            n: usize,
            metrics: *const WmSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// Saves to a path (UTF-8).
    pub save: Option<unsafe extern "C" fn(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32>,
    /// Loads from a path (UTF-8).
    pub load: Option<unsafe extern "C" fn(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32>,
    /// Frees the instance.
    pub destroy: Option<unsafe extern "C" fn(inst: *mut c_void)>,
    /// Writes a weights-only export to a path (UTF-8; `Policy::export`). Added after the
    /// first release of ABI 1: a plugin built before it has a shorter table, read as null.
    pub export: Option<unsafe extern "C" fn(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32>,
}

/// World-model functions. Outputs go through `out` under the names documented per function.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct WmWorldModelVTable {
    /// `sizeof(WmWorldModelVTable)` as the plugin was built.
    pub struct_size: usize,
    /// Writes the `WorldModelSpec` as JSON.
    pub spec: Option<unsafe extern "C" fn(inst: *mut c_void, out: *const WmSink, err: *const WmSink) -> i32>,
    /// `obs` `[B, O...]` to `z` `[B, L]`.
    pub encode: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            obs: *const WmTensor,
            out: *const WmTensorSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// `z` `[B, L]` to `obs` `[B, O...]`.
    pub decode: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            z: *const WmTensor,
            out: *const WmTensorSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// `state` `[B, S]`.
    pub initial_state: Option<
        unsafe extern "C" fn(inst: *mut c_void, batch: usize, out: *const WmTensorSink, err: *const WmSink) -> i32,
    >,
    /// Outputs `state`, `weights`, `means`, `stds`, `reward`, `done`.
    pub predict: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            state: *const WmTensor,
            z: *const WmTensor,
            action: *const WmTensor,
            out: *const WmTensorSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// Outputs `features` `[B, F]`.
    pub features: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            z: *const WmTensor,
            state: *const WmTensor,
            out: *const WmTensorSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// From a prediction's named tensors, outputs `z` `[B, L]`.
    pub sample: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            prediction: *const WmNamedTensor,
            n: usize,
            temperature: f32,
            seed: u64,
            out: *const WmTensorSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// Trains on named sequence tensors; writes metrics JSON.
    pub train: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            batch: *const WmNamedTensor,
            n: usize,
            metrics: *const WmSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// Saves to a path.
    pub save: Option<unsafe extern "C" fn(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32>,
    /// Loads from a path.
    pub load: Option<unsafe extern "C" fn(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32>,
    /// Frees the instance.
    pub destroy: Option<unsafe extern "C" fn(inst: *mut c_void)>,
    /// Like `train` without updating: writes the held-out metrics JSON (may be null).
    pub evaluate: Option<
        unsafe extern "C" fn(
            inst: *mut c_void,
            batch: *const WmNamedTensor,
            n: usize,
            metrics: *const WmSink,
            err: *const WmSink,
        ) -> i32,
    >,
    /// Writes a weights-only export to a path (`WorldModel::export`); null in tables built
    /// before it existed.
    pub export: Option<unsafe extern "C" fn(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32>,
}

/// One plugin of a library.
#[repr(C)]
pub struct WmPluginDesc {
    /// `sizeof(WmPluginDesc)` as the plugin was built.
    pub struct_size: usize,
    /// `WMRUN_KIND_ENV` (1), `WMRUN_KIND_POLICY` (2) or `WMRUN_KIND_WORLD_MODEL` (3).
    pub kind: u32,
    /// Name, NUL-terminated UTF-8.
    pub name: *const c_char,
    /// Version, NUL-terminated.
    pub version: *const c_char,
    /// One-line description, NUL-terminated.
    pub description: *const c_char,
    /// Plugin context passed back to `resolve_config` and `create`.
    pub ctx: *const c_void,
    /// Validates a JSON config and writes it back with defaults filled in (may be null).
    pub resolve_config: Option<
        unsafe extern "C" fn(ctx: *const c_void, config: WmBytes, out: *const WmSink, err: *const WmSink) -> i32,
    >,
    /// Creates an instance from a JSON config and a JSON context (spaces, seed).
    pub create: Option<
        unsafe extern "C" fn(
            ctx: *const c_void,
            config: WmBytes,
            context: WmBytes,
            instance: *mut *mut c_void,
            err: *const WmSink,
        ) -> i32,
    >,
    /// `WmEnvVTable`, `WmPolicyVTable` or `WmWorldModelVTable`, by `kind`.
    pub vtable: *const c_void,
}

/// What `wmrun_plugin_entry` returns. `abi_version` stays the first field in every version.
#[repr(C)]
pub struct WmLibrary {
    /// Must equal the host's [`ABI_VERSION`].
    pub abi_version: u32,
    /// Number of plugins.
    pub num_plugins: u32,
    /// `sizeof(WmPluginDesc)` as the plugin was built: the stride of `plugins`.
    pub plugin_desc_size: usize,
    /// The plugin descriptors.
    pub plugins: *const WmPluginDesc,
}

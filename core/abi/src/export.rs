//! The plugin side of the ABI: turns a `&'static [StaticPlugin]` into a `WmLibrary` whose
//! functions catch every panic, poison the instance that panicked, and translate errors into
//! status codes. Plugin authors reach it only through [`crate::export_plugins!`].
//!
//! Its `unsafe` blocks rely on the crate's invariants (A3: what the host passes lives for the
//! call; A4: an instance is used by one thread at a time; A5: every call runs inside
//! `catch_unwind`), see the crate documentation.

use crate::conv::{dict_from_ffi, json_arg, path_arg, sink_tensor, sink_write, view, view_mut};
use crate::ffi::*;
use std::ffi::{CString, c_char, c_void};
use std::panic::{AssertUnwindSafe, catch_unwind};
use wm_core::check::panic_message;
use wm_core::{
    ActMode, Env, Error, Factory, Info, Mixture, Policy, PolicyContext, Prediction, Result, StaticPlugin, Tensor,
    WorldModel, WorldModelContext, status,
};

struct Instance<T> {
    poisoned: Option<String>,
    obj: T,
}

/// Runs `f` on the instance behind `inst`: refuses a poisoned instance, catches panics (and
/// poisons the instance), and writes error messages to `err`.
unsafe fn call<T>(inst: *mut c_void, err: *const WmSink, f: impl FnOnce(&mut T) -> Result<()>) -> i32 {
    let Some(inst) = (unsafe { (inst as *mut Instance<T>).as_mut() }) else {
        unsafe { sink_write(err, b"null instance pointer") };
        return status::ERROR;
    };
    if let Some(first) = &inst.poisoned {
        let e = Error::Poisoned(first.clone());
        unsafe { sink_write(err, e.abi_message().as_bytes()) };
        return e.status();
    }
    match catch_unwind(AssertUnwindSafe(|| f(&mut inst.obj))) {
        Ok(Ok(())) => status::OK,
        Ok(Err(e)) => {
            if let Error::Panic(m) = &e {
                inst.poisoned = Some(m.clone());
            }
            unsafe { sink_write(err, e.abi_message().as_bytes()) };
            e.status()
        }
        Err(payload) => {
            let m = panic_message(payload.as_ref());
            inst.poisoned = Some(m.clone());
            unsafe { sink_write(err, m.as_bytes()) };
            status::PANIC
        }
    }
}

/// Runs a function that has no instance (create, resolve_config), catching panics.
unsafe fn call_free(err: *const WmSink, f: impl FnOnce() -> Result<()>) -> i32 {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => status::OK,
        Ok(Err(e)) => {
            unsafe { sink_write(err, e.abi_message().as_bytes()) };
            e.status()
        }
        Err(payload) => {
            unsafe { sink_write(err, panic_message(payload.as_ref()).as_bytes()) };
            status::PANIC
        }
    }
}

unsafe fn destroy<T>(inst: *mut c_void) {
    if !inst.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            drop(unsafe { Box::from_raw(inst as *mut Instance<T>) })
        }));
    }
}

unsafe fn write_json(out: *const WmSink, v: &impl serde::Serialize) -> Result<()> {
    let bytes = serde_json::to_vec(v)?;
    unsafe { sink_write(out, &bytes) };
    Ok(())
}

// ---- env --------------------------------------------------------------------------------

type EnvObj = Box<dyn Env>;

unsafe extern "C" fn env_spec(inst: *mut c_void, out: *const WmSink, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |e: &mut EnvObj| write_json(out, &e.spec())) }
}

unsafe extern "C" fn env_reset(
    inst: *mut c_void,
    has_seed: u8,
    seed: u64,
    options: WmBytes,
    obs: *const WmTensor,
    info: *const WmSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |e: &mut EnvObj| {
            let options = match json_arg(options)? {
                serde_json::Value::Null => Info::new(),
                serde_json::Value::Object(m) => m,
                other => {
                    return Err(Error::other(format!(
                        "reset options must be a JSON object, got {other}"
                    )));
                }
            };
            let i = e.reset((has_seed != 0).then_some(seed), &options, view_mut(obs)?)?;
            if !i.is_empty() {
                write_json(info, &i)?;
            }
            Ok(())
        })
    }
}

unsafe extern "C" fn env_step(
    inst: *mut c_void,
    action: *const WmTensor,
    obs: *const WmTensor,
    result: *mut WmStepResult,
    info: *const WmSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |e: &mut EnvObj| {
            let t = e.step(view(action)?, view_mut(obs)?)?;
            let r = result.as_mut().ok_or_else(|| Error::other("null step result"))?;
            *r = WmStepResult {
                reward: t.reward,
                terminated: t.terminated as u8,
                truncated: t.truncated as u8,
            };
            if !t.info.is_empty() {
                write_json(info, &t.info)?;
            }
            Ok(())
        })
    }
}

unsafe extern "C" fn env_render(inst: *mut c_void, frame: *const WmTensor, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |e: &mut EnvObj| e.render(view_mut(frame)?)) }
}

unsafe extern "C" fn env_close(inst: *mut c_void, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |e: &mut EnvObj| e.close()) }
}

unsafe extern "C" fn env_destroy(inst: *mut c_void) {
    unsafe { destroy::<EnvObj>(inst) }
}

static ENV_VTABLE: WmEnvVTable = WmEnvVTable {
    struct_size: std::mem::size_of::<WmEnvVTable>(),
    spec: Some(env_spec),
    reset: Some(env_reset),
    step: Some(env_step),
    render: Some(env_render),
    close: Some(env_close),
    destroy: Some(env_destroy),
};

// ---- policy -----------------------------------------------------------------------------

type PolicyObj = Box<dyn Policy>;

unsafe extern "C" fn policy_spec(inst: *mut c_void, out: *const WmSink, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |p: &mut PolicyObj| write_json(out, &p.spec())) }
}

unsafe extern "C" fn policy_act(
    inst: *mut c_void,
    inputs: *const WmTensor,
    deterministic: u8,
    seed: u64,
    out: *const WmTensorSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |p: &mut PolicyObj| {
            let mode = if deterministic != 0 {
                ActMode::Deterministic
            } else {
                ActMode::Stochastic { seed }
            };
            let a = p.act(view(inputs)?, mode)?;
            sink_tensor(out, "actions", &a.actions)?;
            sink_tensor(out, "log_probs", &Tensor::vector(a.log_probs))?;
            sink_tensor(out, "values", &Tensor::vector(a.values))
        })
    }
}

unsafe extern "C" fn policy_learn(
    inst: *mut c_void,
    batch: *const WmNamedTensor,
    n: usize,
    metrics: *const WmSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |p: &mut PolicyObj| {
            write_json(metrics, &p.learn(&dict_from_ffi(batch, n)?)?)
        })
    }
}

unsafe extern "C" fn policy_save(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |p: &mut PolicyObj| p.save(&path_arg(path)?)) }
}

unsafe extern "C" fn policy_load(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |p: &mut PolicyObj| p.load(&path_arg(path)?)) }
}

unsafe extern "C" fn policy_export(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |p: &mut PolicyObj| p.export(&path_arg(path)?)) }
}

unsafe extern "C" fn policy_destroy(inst: *mut c_void) {
    unsafe { destroy::<PolicyObj>(inst) }
}

static POLICY_VTABLE: WmPolicyVTable = WmPolicyVTable {
    struct_size: std::mem::size_of::<WmPolicyVTable>(),
    spec: Some(policy_spec),
    act: Some(policy_act),
    learn: Some(policy_learn),
    save: Some(policy_save),
    load: Some(policy_load),
    destroy: Some(policy_destroy),
    export: Some(policy_export),
};

// ---- world model ------------------------------------------------------------------------

type WmObj = Box<dyn WorldModel>;

unsafe extern "C" fn wm_spec(inst: *mut c_void, out: *const WmSink, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |w: &mut WmObj| write_json(out, &w.spec())) }
}

unsafe extern "C" fn wm_encode(
    inst: *mut c_void,
    obs: *const WmTensor,
    out: *const WmTensorSink,
    err: *const WmSink,
) -> i32 {
    unsafe { call(inst, err, |w: &mut WmObj| sink_tensor(out, "z", &w.encode(view(obs)?)?)) }
}

unsafe extern "C" fn wm_decode(
    inst: *mut c_void,
    z: *const WmTensor,
    out: *const WmTensorSink,
    err: *const WmSink,
) -> i32 {
    unsafe { call(inst, err, |w: &mut WmObj| sink_tensor(out, "obs", &w.decode(view(z)?)?)) }
}

unsafe extern "C" fn wm_initial_state(
    inst: *mut c_void,
    batch: usize,
    out: *const WmTensorSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |w: &mut WmObj| {
            sink_tensor(out, "state", &w.initial_state(batch)?)
        })
    }
}

/// Writes a prediction as the named outputs of `predict`.
unsafe fn sink_prediction(out: *const WmTensorSink, p: &Prediction) -> Result<()> {
    unsafe {
        sink_tensor(out, "state", &p.state)?;
        sink_tensor(out, "weights", &p.mixture.weights)?;
        sink_tensor(out, "means", &p.mixture.means)?;
        sink_tensor(out, "stds", &p.mixture.stds)?;
        sink_tensor(out, "reward", &Tensor::vector(p.reward.clone()))?;
        sink_tensor(out, "done", &Tensor::vector(p.done.clone()))
    }
}

unsafe extern "C" fn wm_predict(
    inst: *mut c_void,
    state: *const WmTensor,
    z: *const WmTensor,
    action: *const WmTensor,
    out: *const WmTensorSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |w: &mut WmObj| {
            sink_prediction(out, &w.predict(view(state)?, view(z)?, view(action)?)?)
        })
    }
}

unsafe extern "C" fn wm_features(
    inst: *mut c_void,
    z: *const WmTensor,
    state: *const WmTensor,
    out: *const WmTensorSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |w: &mut WmObj| {
            sink_tensor(out, "features", &w.features(view(z)?, view(state)?)?)
        })
    }
}

unsafe extern "C" fn wm_sample(
    inst: *mut c_void,
    prediction: *const WmNamedTensor,
    n: usize,
    temperature: f32,
    seed: u64,
    out: *const WmTensorSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |w: &mut WmObj| {
            let d = dict_from_ffi(prediction, n)?;
            let f32s = |name: &str| -> Result<Vec<f32>> { Ok(d.get(name)?.view().expect_f32(name)?.to_vec()) };
            let p = Prediction {
                state: d.get("state")?.clone(),
                mixture: Mixture {
                    weights: d.get("weights")?.clone(),
                    means: d.get("means")?.clone(),
                    stds: d.get("stds")?.clone(),
                },
                reward: f32s("reward")?,
                done: f32s("done")?,
            };
            sink_tensor(out, "z", &w.sample(&p, temperature, seed)?)
        })
    }
}

unsafe extern "C" fn wm_train(
    inst: *mut c_void,
    batch: *const WmNamedTensor,
    n: usize,
    metrics: *const WmSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |w: &mut WmObj| {
            write_json(metrics, &w.train(&dict_from_ffi(batch, n)?)?)
        })
    }
}

unsafe extern "C" fn wm_export(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |w: &mut WmObj| w.export(&path_arg(path)?)) }
}

unsafe extern "C" fn wm_evaluate(
    inst: *mut c_void,
    batch: *const WmNamedTensor,
    n: usize,
    metrics: *const WmSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call(inst, err, |w: &mut WmObj| {
            write_json(metrics, &w.evaluate(&dict_from_ffi(batch, n)?)?)
        })
    }
}

unsafe extern "C" fn wm_save(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |w: &mut WmObj| w.save(&path_arg(path)?)) }
}

unsafe extern "C" fn wm_load(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32 {
    unsafe { call(inst, err, |w: &mut WmObj| w.load(&path_arg(path)?)) }
}

unsafe extern "C" fn wm_destroy(inst: *mut c_void) {
    unsafe { destroy::<WmObj>(inst) }
}

static WM_VTABLE: WmWorldModelVTable = WmWorldModelVTable {
    struct_size: std::mem::size_of::<WmWorldModelVTable>(),
    spec: Some(wm_spec),
    encode: Some(wm_encode),
    decode: Some(wm_decode),
    initial_state: Some(wm_initial_state),
    predict: Some(wm_predict),
    features: Some(wm_features),
    sample: Some(wm_sample),
    train: Some(wm_train),
    save: Some(wm_save),
    load: Some(wm_load),
    destroy: Some(wm_destroy),
    evaluate: Some(wm_evaluate),
    export: Some(wm_export),
};

// ---- descriptors ------------------------------------------------------------------------

unsafe extern "C" fn plugin_resolve(
    ctx: *const c_void,
    config: WmBytes,
    out: *const WmSink,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call_free(err, || {
            let p = (ctx as *const StaticPlugin)
                .as_ref()
                .ok_or_else(|| Error::other("null plugin context"))?;
            write_json(out, &(p.resolve_config)(&json_arg(config)?)?)
        })
    }
}

unsafe extern "C" fn plugin_create(
    ctx: *const c_void,
    config: WmBytes,
    context: WmBytes,
    instance: *mut *mut c_void,
    err: *const WmSink,
) -> i32 {
    unsafe {
        call_free(err, || {
            let p = (ctx as *const StaticPlugin)
                .as_ref()
                .ok_or_else(|| Error::other("null plugin context"))?;
            let slot = instance.as_mut().ok_or_else(|| Error::other("null instance slot"))?;
            let config = json_arg(config)?;
            let context = json_arg(context)?;
            let parse_ctx = |what: &str| Error::other(format!("the host passed a malformed {what} context"));
            let ptr = match p.factory {
                Factory::Env(f) => Box::into_raw(Box::new(Instance {
                    poisoned: None,
                    obj: f(&config)?,
                })) as *mut c_void,
                Factory::Policy(f) => {
                    let c: PolicyContext = serde_json::from_value(context).map_err(|_| parse_ctx("policy"))?;
                    Box::into_raw(Box::new(Instance {
                        poisoned: None,
                        obj: f(&config, &c)?,
                    })) as *mut c_void
                }
                Factory::WorldModel(f) => {
                    let c: WorldModelContext = serde_json::from_value(context).map_err(|_| parse_ctx("world-model"))?;
                    Box::into_raw(Box::new(Instance {
                        poisoned: None,
                        obj: f(&config, &c)?,
                    })) as *mut c_void
                }
            };
            *slot = ptr;
            Ok(())
        })
    }
}

/// The descriptors of one library, built once by the entry function.
pub struct Exported {
    library: WmLibrary,
    _descs: Vec<WmPluginDesc>,
    _strings: Vec<CString>,
}

// SAFETY: everything behind the raw pointers is immutable and 'static (or owned by self).
unsafe impl Send for Exported {}
unsafe impl Sync for Exported {}

fn c_string(s: &str, keep: &mut Vec<CString>) -> *const c_char {
    let c = CString::new(s.replace('\0', " ")).expect("NULs were replaced");
    let p = c.as_ptr();
    keep.push(c);
    p
}

impl Exported {
    /// Builds the library descriptor for `plugins`.
    pub fn new(plugins: &'static [StaticPlugin]) -> Self {
        let mut strings = Vec::new();
        let descs: Vec<WmPluginDesc> = plugins
            .iter()
            .map(|p| WmPluginDesc {
                struct_size: std::mem::size_of::<WmPluginDesc>(),
                kind: p.factory.kind().code(),
                name: c_string(p.name, &mut strings),
                version: c_string(p.version, &mut strings),
                description: c_string(p.description, &mut strings),
                ctx: p as *const StaticPlugin as *const c_void,
                resolve_config: Some(plugin_resolve),
                create: Some(plugin_create),
                vtable: match p.factory {
                    Factory::Env(_) => &ENV_VTABLE as *const WmEnvVTable as *const c_void,
                    Factory::Policy(_) => &POLICY_VTABLE as *const WmPolicyVTable as *const c_void,
                    Factory::WorldModel(_) => &WM_VTABLE as *const WmWorldModelVTable as *const c_void,
                },
            })
            .collect();
        let library = WmLibrary {
            abi_version: ABI_VERSION,
            num_plugins: descs.len() as u32,
            plugin_desc_size: std::mem::size_of::<WmPluginDesc>(),
            plugins: descs.as_ptr(),
        };
        Exported {
            library,
            _descs: descs,
            _strings: strings,
        }
    }

    /// The descriptor the entry symbol returns.
    pub fn library(&self) -> *const WmLibrary {
        &self.library
    }
}

/// Exports a list of plugins from a `cdylib` as the library's one entry symbol,
/// `wmrun_plugin_entry`. The plugin author writes no `unsafe`:
///
/// ```ignore
/// // src/lib.rs of a crate with `crate-type = ["cdylib"]`
/// wm_abi::export_plugins!(my_plugins::PLUGINS);
/// ```
///
/// Use it once per library, in a crate that is built only as a `cdylib` (two libraries
/// exporting the symbol cannot be linked into one binary).
#[macro_export]
macro_rules! export_plugins {
    ($plugins:expr) => {
        /// The wmrun plugin entry point (generated by `wm_abi::export_plugins!`).
        #[unsafe(no_mangle)]
        pub extern "C" fn wmrun_plugin_entry() -> *const $crate::ffi::WmLibrary {
            static LIBRARY: ::std::sync::OnceLock<$crate::export::Exported> = ::std::sync::OnceLock::new();
            ::std::panic::catch_unwind(|| {
                LIBRARY
                    .get_or_init(|| $crate::export::Exported::new($plugins))
                    .library()
            })
            .unwrap_or(::std::ptr::null())
        }
    };
}

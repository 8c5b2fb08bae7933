//! The host side of the ABI: loads plugin libraries and wraps their instances in the wm-core
//! traits, so the rest of wmrun cannot tell a loaded plugin from a built-in one.
//!
//! Libraries are opened with `RTLD_NOW | RTLD_LOCAL | RTLD_NODELETE`: every handle and
//! instance holds an `Arc` of its library, and even after the last one is gone the code stays
//! mapped, so a thread or thread-local destructor the plugin left behind can never jump into
//! unmapped memory.

use crate::conv::{Collected, ffi_named, ffi_tensor, ffi_tensor_mut, tensor_sink, vec_sink};
use crate::ffi::*;
use std::ffi::{CStr, c_char, c_void};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use wm_core::{
    ActMode, ActOutput, Env, EnvSpec, Error, Info, Json, Metrics, Mixture, PluginKind, Policy, PolicyContext,
    PolicySpec, Prediction, Result, Tensor, TensorDict, TensorView, TensorViewMut, Transition, WorldModel,
    WorldModelContext, WorldModelSpec, status,
};

/// An open plugin library.
pub struct Library {
    path: PathBuf,
    _lib: libloading::Library,
}

impl Library {
    /// Where it was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// One plugin found in a loaded library.
#[derive(Clone)]
pub struct PluginHandle {
    lib: Arc<Library>,
    /// Kind of plugin.
    pub kind: PluginKind,
    /// Name.
    pub name: String,
    /// Version.
    pub version: String,
    /// Description.
    pub description: String,
    ctx: *const c_void,
    resolve: Option<unsafe extern "C" fn(*const c_void, WmBytes, *const WmSink, *const WmSink) -> i32>,
    create: unsafe extern "C" fn(*const c_void, WmBytes, WmBytes, *mut *mut c_void, *const WmSink) -> i32,
    vtable: *const c_void,
}

// SAFETY (A1): the pointers are to immutable data of a library kept loaded by `lib`.
unsafe impl Send for PluginHandle {}
unsafe impl Sync for PluginHandle {}

/// Reads a table whose first field is its size, zero-filling what an older plugin lacks.
/// A size smaller than that field, or not a whole number of fields (pointer-sized: a size
/// field and function pointers), is refused before any pointer is read, naming the size.
unsafe fn read_table<T: Copy>(ptr: *const c_void) -> std::result::Result<T, String> {
    if ptr.is_null() {
        return Err("the table pointer is null".into());
    }
    let word = std::mem::size_of::<usize>();
    if !(ptr as usize).is_multiple_of(std::mem::align_of::<usize>()) {
        return Err(format!("the table at {ptr:p} is not aligned to {word} bytes"));
    }
    // SAFETY (A2): non-null and aligned (checked above); the first field is the size.
    let size = unsafe { *(ptr as *const usize) };
    if size < word || !size.is_multiple_of(word) {
        return Err(format!(
            "its struct_size is {size}, not a whole number of {word}-byte fields"
        ));
    }
    let mut out = std::mem::MaybeUninit::<T>::zeroed();
    let n = size.min(std::mem::size_of::<T>());
    // SAFETY (A2): at most `size` bytes the plugin declared, into a zeroed `T`.
    unsafe {
        std::ptr::copy_nonoverlapping(ptr as *const u8, out.as_mut_ptr() as *mut u8, n);
        // Every field is a usize or an Option of a function pointer, for which zero is valid.
        Ok(out.assume_init())
    }
}

unsafe fn c_str(p: *const c_char, what: &str) -> Result<String> {
    if p.is_null() {
        return Err(Error::Load(format!("plugin {what} is a null pointer")));
    }
    // SAFETY (A6): non-null (checked above) and NUL-terminated by the header's contract.
    Ok(unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned())
}

const RTLD_NODELETE: i32 = 0x1000;

/// Opens `path` and returns its plugins, with errors that say what is wrong and what to do:
/// a missing file, a file that is not a shared library, no entry symbol, another ABI version.
pub fn load_library(path: &Path) -> Result<Vec<PluginHandle>> {
    if !path.exists() {
        return Err(Error::Load(format!(
            "{}: no such file (check the path given with --plugin or WMRUN_PLUGIN_PATH)",
            path.display()
        )));
    }
    if path.is_dir() {
        return Err(Error::Load(format!(
            "{} is a directory, not a plugin library (put directories in WMRUN_PLUGIN_PATH)",
            path.display()
        )));
    }
    use libloading::os::unix::{RTLD_LOCAL, RTLD_NOW};
    // SAFETY (A1): loading a library runs its initialisers, which is the contract of a
    // plugin; RTLD_NODELETE keeps it mapped.
    let lib = unsafe { libloading::os::unix::Library::open(Some(path), RTLD_NOW | RTLD_LOCAL | RTLD_NODELETE) }.map_err(|e| {
        Error::Load(format!("{} could not be loaded as a shared library ({e}); a plugin is a .so built as a cdylib or from C with -shared -fPIC", path.display()))
    })?;
    let lib: libloading::Library = lib.into();
    let entry: EntryFn = unsafe {
        *lib.get::<EntryFn>(format!("{ENTRY_SYMBOL}\0").as_bytes()).map_err(|_| {
            Error::Load(format!(
                "{} has no `{ENTRY_SYMBOL}` symbol: it is not a wmrun plugin (export one with wm_abi::export_plugins! or WMRUN_PLUGIN_ENTRY from wmrun_plugin.h)",
                path.display()
            ))
        })?
    };
    let lib = Arc::new(Library {
        path: path.to_path_buf(),
        _lib: lib,
    });
    let desc = std::panic::catch_unwind(|| unsafe { entry() }).unwrap_or(std::ptr::null());
    let library = unsafe { desc.as_ref() }
        .ok_or_else(|| Error::Load(format!("{}: {ENTRY_SYMBOL}() returned null", path.display())))?;
    if library.abi_version != ABI_VERSION {
        return Err(Error::Load(format!(
            "{} was built for wmrun plugin ABI version {}, but this wmrun speaks version {ABI_VERSION}: rebuild the plugin against this wmrun's wm-abi or wmrun_plugin.h",
            path.display(),
            library.abi_version
        )));
    }
    let min = std::mem::offset_of!(WmPluginDesc, vtable) + std::mem::size_of::<*const c_void>();
    let align = std::mem::align_of::<WmPluginDesc>();
    if library.num_plugins > 0
        && (library.plugins.is_null()
            || library.plugin_desc_size < min
            || !library.plugin_desc_size.is_multiple_of(align)
            || !(library.plugins as usize).is_multiple_of(align))
    {
        return Err(Error::Load(format!(
            "{}: malformed plugin table (descriptor size {}: at least {min} and a multiple of {align}, \
             at an address aligned to {align})",
            path.display(),
            library.plugin_desc_size
        )));
    }
    let mut out = Vec::new();
    for i in 0..library.num_plugins as usize {
        let d = unsafe { &*((library.plugins as *const u8).add(i * library.plugin_desc_size) as *const WmPluginDesc) };
        let name = unsafe { c_str(d.name, "name")? };
        let kind = PluginKind::from_code(d.kind).ok_or_else(|| {
            Error::Load(format!(
                "{}: plugin `{name}` has unknown kind {}",
                path.display(),
                d.kind
            ))
        })?;
        let create = d
            .create
            .ok_or_else(|| Error::Load(format!("{}: plugin `{name}` has no create function", path.display())))?;
        if d.vtable.is_null() {
            return Err(Error::Load(format!(
                "{}: plugin `{name}` has no function table",
                path.display()
            )));
        }
        out.push(PluginHandle {
            lib: lib.clone(),
            kind,
            version: unsafe { c_str(d.version, "version")? },
            description: unsafe { c_str(d.description, "description").unwrap_or_default() },
            name,
            ctx: d.ctx,
            resolve: d.resolve_config,
            create,
            vtable: d.vtable,
        });
    }
    Ok(out)
}

/// Runs a C call with an error sink and turns its status into a `Result`.
fn ffi_call(f: impl FnOnce(*const WmSink) -> i32) -> Result<()> {
    let mut msg = Vec::new();
    let sink = vec_sink(&mut msg);
    let code = f(&sink);
    if code == status::OK {
        Ok(())
    } else {
        let text = String::from_utf8_lossy(&msg).into_owned();
        Err(Error::from_status(
            code,
            if text.is_empty() {
                format!("plugin returned status {code} with no message")
            } else {
                text
            },
        ))
    }
}

fn parse_json<T: serde::de::DeserializeOwned>(bytes: &[u8], what: &str, plugin: &str) -> Result<T> {
    serde_json::from_slice(bytes)
        .map_err(|e| Error::other(format!("plugin `{plugin}` returned a malformed {what}: {e}")))
}

impl PluginHandle {
    /// Path of the library it came from.
    pub fn path(&self) -> &Path {
        self.lib.path()
    }

    /// Validates `config` and fills in defaults (returns the config unchanged if the plugin
    /// does not implement it).
    pub fn resolve_config(&self, config: &Json) -> Result<Json> {
        let Some(f) = self.resolve else {
            return Ok(config.clone());
        };
        let cfg = serde_json::to_vec(config)?;
        let mut out = Vec::new();
        let sink = vec_sink(&mut out);
        ffi_call(|err| unsafe { f(self.ctx, WmBytes::from_slice(&cfg), &sink, err) })?;
        parse_json(&out, "resolved config", &self.name)
    }

    fn create_instance(&self, want: PluginKind, config: &Json, context: &Json) -> Result<*mut c_void> {
        if self.kind != want {
            return Err(Error::other(format!(
                "plugin `{}` is a {} plugin, not a {want} plugin",
                self.name, self.kind
            )));
        }
        let cfg = serde_json::to_vec(config)?;
        let ctx = serde_json::to_vec(context)?;
        let mut inst: *mut c_void = std::ptr::null_mut();
        ffi_call(|err| unsafe {
            (self.create)(
                self.ctx,
                WmBytes::from_slice(&cfg),
                WmBytes::from_slice(&ctx),
                &mut inst,
                err,
            )
        })?;
        if inst.is_null() {
            return Err(Error::other(format!(
                "plugin `{}` reported success but created no instance",
                self.name
            )));
        }
        Ok(inst)
    }

    /// Creates an env instance.
    pub fn create_env(&self, config: &Json) -> Result<Box<dyn Env>> {
        let vt: WmEnvVTable = unsafe { read_table(self.vtable) }
            .map_err(|why| Error::Load(format!("plugin `{}`: malformed env table: {why}", self.name)))?;
        let missing = [
            ("spec", vt.spec.is_none()),
            ("reset", vt.reset.is_none()),
            ("step", vt.step.is_none()),
            ("destroy", vt.destroy.is_none()),
        ];
        if let Some((f, _)) = missing.iter().find(|(_, m)| *m) {
            return Err(Error::Load(format!(
                "plugin `{}`: its env table has no `{f}` function",
                self.name
            )));
        }
        let inst = self.create_instance(PluginKind::Env, config, &Json::Object(Default::default()))?;
        let mut env = DynEnv {
            _lib: self.lib.clone(),
            vt,
            inst,
            name: self.name.clone(),
            poisoned: None,
            spec: None,
        };
        env.spec = Some(read_spec(
            &mut env,
            vt.spec.expect("checked above"),
            inst,
            "env spec",
            &self.name,
        )?);
        Ok(Box::new(env))
    }

    /// Creates a policy instance for `context`.
    pub fn create_policy(&self, config: &Json, context: &PolicyContext) -> Result<Box<dyn Policy>> {
        let vt: WmPolicyVTable = unsafe { read_table(self.vtable) }
            .map_err(|why| Error::Load(format!("plugin `{}`: malformed policy table: {why}", self.name)))?;
        if vt.spec.is_none() || vt.act.is_none() || vt.destroy.is_none() {
            return Err(Error::Load(format!(
                "plugin `{}`: its policy table needs spec, act and destroy",
                self.name
            )));
        }
        let inst = self.create_instance(PluginKind::Policy, config, &serde_json::to_value(context)?)?;
        let mut p = DynPolicy {
            _lib: self.lib.clone(),
            vt,
            inst,
            name: self.name.clone(),
            poisoned: None,
            spec: None,
        };
        p.spec = Some(read_spec(
            &mut p,
            vt.spec.expect("checked above"),
            inst,
            "policy spec",
            &self.name,
        )?);
        Ok(Box::new(p))
    }

    /// Creates a world-model instance for `context`.
    pub fn create_world_model(&self, config: &Json, context: &WorldModelContext) -> Result<Box<dyn WorldModel>> {
        let vt: WmWorldModelVTable = unsafe { read_table(self.vtable) }
            .map_err(|why| Error::Load(format!("plugin `{}`: malformed world-model table: {why}", self.name)))?;
        let required = [
            vt.spec.is_none(),
            vt.encode.is_none(),
            vt.initial_state.is_none(),
            vt.predict.is_none(),
            vt.features.is_none(),
            vt.destroy.is_none(),
        ];
        if required.iter().any(|m| *m) {
            return Err(Error::Load(format!(
                "plugin `{}`: its world-model table needs spec, encode, initial_state, predict, features and destroy",
                self.name
            )));
        }
        let inst = self.create_instance(PluginKind::WorldModel, config, &serde_json::to_value(context)?)?;
        let mut w = DynWorldModel {
            _lib: self.lib.clone(),
            vt,
            inst,
            name: self.name.clone(),
            poisoned: None,
            spec: None,
        };
        w.spec = Some(read_spec(
            &mut w,
            vt.spec.expect("checked above"),
            inst,
            "world-model spec",
            &self.name,
        )?);
        Ok(Box::new(w))
    }
}

/// The shared behaviour of instances: host-side poisoning after a panic.
trait Poisonable {
    fn poisoned(&mut self) -> &mut Option<String>;

    /// Every call into an instance goes through here (A3, A4: `&mut self`, and the sink
    /// lives for the call).
    fn call(&mut self, f: impl FnOnce(*const WmSink) -> i32) -> Result<()> {
        if let Some(first) = self.poisoned() {
            return Err(Error::Poisoned(first.clone()));
        }
        let r = ffi_call(f);
        match &r {
            Err(Error::Panic(m)) | Err(Error::Poisoned(m)) => *self.poisoned() = Some(m.clone()),
            _ => {}
        }
        r
    }
}

/// The `spec` function every table starts with.
type SpecFn = unsafe extern "C" fn(*mut c_void, *const WmSink, *const WmSink) -> i32;

/// Calls an instance's `spec` function (through its poisoning guard) and decodes the JSON.
fn read_spec<T: Spec>(
    target: &mut impl Poisonable,
    f: SpecFn,
    inst: *mut c_void,
    what: &str,
    plugin: &str,
) -> Result<T> {
    let mut out = Vec::new();
    let sink = vec_sink(&mut out);
    target.call(|err| unsafe { f(inst, &sink, err) })?;
    decode_spec(&out, what, plugin)
}

/// A spec a plugin returns: parsed from JSON, then checked before the host sizes anything by it.
trait Spec: serde::de::DeserializeOwned {
    fn validate(&self) -> Result<()>;
}

impl Spec for EnvSpec {
    fn validate(&self) -> Result<()> {
        EnvSpec::validate(self)
    }
}

impl Spec for PolicySpec {
    fn validate(&self) -> Result<()> {
        PolicySpec::validate(self)
    }
}

impl Spec for WorldModelSpec {
    fn validate(&self) -> Result<()> {
        WorldModelSpec::validate(self)
    }
}

/// The spec JSON a plugin wrote, parsed and checked (sizes within bounds, spaces well formed).
fn decode_spec<T: Spec>(bytes: &[u8], what: &str, plugin: &str) -> Result<T> {
    let spec: T = parse_json(bytes, what, plugin)?;
    spec.validate()
        .map_err(|e| Error::Load(format!("plugin `{plugin}` returned an unusable {what}: {e}")))?;
    Ok(spec)
}

/// A table entry that writes the instance to a path (`save`, `export`): it reads the instance
/// only, so a poisoned one is refused up front and a failure does not poison it.
type PathFn = unsafe extern "C" fn(inst: *mut c_void, path: WmBytes, err: *const WmSink) -> i32;

fn write_to_path(
    name: &str,
    poisoned: Option<&str>,
    inst: *mut c_void,
    f: Option<PathFn>,
    what: &str,
    path: &Path,
) -> Result<()> {
    let f = f.ok_or_else(|| unsupported(name, what))?;
    let p = path_bytes(path)?;
    if let Some(m) = poisoned {
        return Err(Error::Poisoned(m.to_string()));
    }
    ffi_call(|err| unsafe { f(inst, WmBytes::from_slice(&p), err) })
}

fn unsupported(name: &str, what: &str) -> Error {
    Error::Unsupported(format!("plugin `{name}` does not implement {what}"))
}

/// Parses a metrics object; `null` (how JSON writes NaN) becomes NaN again.
fn metrics_from(bytes: &[u8], name: &str) -> Result<Metrics> {
    if bytes.is_empty() {
        return Ok(Metrics::new());
    }
    let m: std::collections::BTreeMap<String, Option<f64>> = parse_json(bytes, "metrics", name)?;
    Ok(m.into_iter().map(|(k, v)| (k, v.unwrap_or(f64::NAN))).collect())
}

fn info_from(bytes: &[u8], name: &str) -> Result<Info> {
    if bytes.is_empty() {
        Ok(Info::new())
    } else {
        parse_json(bytes, "info", name)
    }
}

/// An env instance living in a loaded library.
struct DynEnv {
    _lib: Arc<Library>,
    vt: WmEnvVTable,
    inst: *mut c_void,
    name: String,
    poisoned: Option<String>,
    spec: Option<EnvSpec>,
}

// SAFETY (A4): the Env contract makes an instance usable from any one thread at a time, and
// the wrapper is used through `&mut self` only.
unsafe impl Send for DynEnv {}

impl Poisonable for DynEnv {
    fn poisoned(&mut self) -> &mut Option<String> {
        &mut self.poisoned
    }
}

impl Env for DynEnv {
    fn spec(&self) -> EnvSpec {
        self.spec.clone().expect("spec is read at creation")
    }

    fn reset(&mut self, seed: Option<u64>, options: &Info, mut obs: TensorViewMut<'_>) -> Result<Info> {
        let f = self.vt.reset.expect("checked at creation");
        let opts = if options.is_empty() {
            Vec::new()
        } else {
            serde_json::to_vec(options)?
        };
        let t = ffi_tensor_mut(&mut obs);
        let mut info = Vec::new();
        let sink = vec_sink(&mut info);
        let inst = self.inst;
        self.call(|err| unsafe {
            f(
                inst,
                seed.is_some() as u8,
                seed.unwrap_or(0),
                WmBytes::from_slice(&opts),
                &t,
                &sink,
                err,
            )
        })?;
        info_from(&info, &self.name)
    }

    fn step(&mut self, action: TensorView<'_>, mut obs: TensorViewMut<'_>) -> Result<Transition> {
        let f = self.vt.step.expect("checked at creation");
        let a = ffi_tensor(&action);
        let t = ffi_tensor_mut(&mut obs);
        let mut result = WmStepResult::default();
        let mut info = Vec::new();
        let sink = vec_sink(&mut info);
        let inst = self.inst;
        self.call(|err| unsafe { f(inst, &a, &t, &mut result, &sink, err) })?;
        Ok(Transition {
            reward: result.reward,
            terminated: result.terminated != 0,
            truncated: result.truncated != 0,
            info: info_from(&info, &self.name)?,
        })
    }

    fn render(&mut self, mut frame: TensorViewMut<'_>) -> Result<()> {
        let f = self.vt.render.ok_or_else(|| unsupported(&self.name, "render"))?;
        let t = ffi_tensor_mut(&mut frame);
        let inst = self.inst;
        self.call(|err| unsafe { f(inst, &t, err) })
    }

    fn close(&mut self) -> Result<()> {
        let Some(f) = self.vt.close else {
            return Ok(());
        };
        let inst = self.inst;
        self.call(|err| unsafe { f(inst, err) })
    }
}

impl Drop for DynEnv {
    fn drop(&mut self) {
        if let Some(d) = self.vt.destroy {
            unsafe { d(self.inst) }
        }
    }
}

/// A policy instance living in a loaded library.
struct DynPolicy {
    _lib: Arc<Library>,
    vt: WmPolicyVTable,
    inst: *mut c_void,
    name: String,
    poisoned: Option<String>,
    spec: Option<PolicySpec>,
}

// SAFETY (A4): as for DynEnv.
unsafe impl Send for DynPolicy {}

impl Poisonable for DynPolicy {
    fn poisoned(&mut self) -> &mut Option<String> {
        &mut self.poisoned
    }
}

fn path_bytes(path: &Path) -> Result<Vec<u8>> {
    path.to_str()
        .map(|s| s.as_bytes().to_vec())
        .ok_or_else(|| Error::Io(format!("{} is not valid UTF-8", path.display())))
}

impl Policy for DynPolicy {
    fn spec(&self) -> PolicySpec {
        self.spec.clone().expect("spec is read at creation")
    }

    fn act(&mut self, inputs: TensorView<'_>, mode: ActMode) -> Result<ActOutput> {
        let f = self.vt.act.expect("checked at creation");
        let t = ffi_tensor(&inputs);
        let mut c = Collected::default();
        let sink = tensor_sink(&mut c);
        let (det, seed) = match mode {
            ActMode::Deterministic => (1, 0),
            ActMode::Stochastic { seed } => (0, seed),
        };
        let inst = self.inst;
        self.call(|err| unsafe { f(inst, &t, det, seed, &sink, err) })?;
        Ok(ActOutput {
            actions: c.take("actions")?,
            log_probs: c.take_f32_vec("log_probs")?,
            values: c.take_f32_vec("values")?,
        })
    }

    fn learn(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let f = self.vt.learn.ok_or_else(|| unsupported(&self.name, "learn"))?;
        let named = ffi_named(batch);
        let mut out = Vec::new();
        let sink = vec_sink(&mut out);
        let inst = self.inst;
        self.call(|err| unsafe { f(inst, named.as_ptr(), named.len(), &sink, err) })?;
        metrics_from(&out, &self.name)
    }

    fn save(&self, path: &Path) -> Result<()> {
        write_to_path(
            &self.name,
            self.poisoned.as_deref(),
            self.inst,
            self.vt.save,
            "save",
            path,
        )
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let f = self.vt.load.ok_or_else(|| unsupported(&self.name, "load"))?;
        let p = path_bytes(path)?;
        let inst = self.inst;
        self.call(|err| unsafe { f(inst, WmBytes::from_slice(&p), err) })
    }

    fn export(&self, path: &Path) -> Result<()> {
        write_to_path(
            &self.name,
            self.poisoned.as_deref(),
            self.inst,
            self.vt.export,
            "export",
            path,
        )
    }
}

impl Drop for DynPolicy {
    fn drop(&mut self) {
        if let Some(d) = self.vt.destroy {
            unsafe { d(self.inst) }
        }
    }
}

/// A world-model instance living in a loaded library.
struct DynWorldModel {
    _lib: Arc<Library>,
    vt: WmWorldModelVTable,
    inst: *mut c_void,
    name: String,
    poisoned: Option<String>,
    spec: Option<WorldModelSpec>,
}

// SAFETY (A4): as for DynEnv.
unsafe impl Send for DynWorldModel {}

impl Poisonable for DynWorldModel {
    fn poisoned(&mut self) -> &mut Option<String> {
        &mut self.poisoned
    }
}

impl DynWorldModel {
    fn collect(&mut self, f: impl FnOnce(*mut c_void, *const WmTensorSink, *const WmSink) -> i32) -> Result<Collected> {
        let mut c = Collected::default();
        let sink = tensor_sink(&mut c);
        let inst = self.inst;
        self.call(|err| f(inst, &sink, err))?;
        Ok(c)
    }
}

fn prediction_from(mut c: Collected) -> Result<Prediction> {
    Ok(Prediction {
        state: c.take("state")?,
        mixture: Mixture {
            weights: c.take("weights")?,
            means: c.take("means")?,
            stds: c.take("stds")?,
        },
        reward: c.take_f32_vec("reward")?,
        done: c.take_f32_vec("done")?,
    })
}

impl WorldModel for DynWorldModel {
    fn spec(&self) -> WorldModelSpec {
        self.spec.clone().expect("spec is read at creation")
    }

    fn encode(&mut self, obs: TensorView<'_>) -> Result<Tensor> {
        let f = self.vt.encode.expect("checked at creation");
        let t = ffi_tensor(&obs);
        self.collect(|i, s, e| unsafe { f(i, &t, s, e) })?.take("z")
    }

    fn decode(&mut self, z: TensorView<'_>) -> Result<Tensor> {
        let f = self.vt.decode.ok_or_else(|| unsupported(&self.name, "decode"))?;
        let t = ffi_tensor(&z);
        self.collect(|i, s, e| unsafe { f(i, &t, s, e) })?.take("obs")
    }

    fn initial_state(&mut self, batch: usize) -> Result<Tensor> {
        let f = self.vt.initial_state.expect("checked at creation");
        self.collect(|i, s, e| unsafe { f(i, batch, s, e) })?.take("state")
    }

    fn predict(&mut self, state: TensorView<'_>, z: TensorView<'_>, action: TensorView<'_>) -> Result<Prediction> {
        let f = self.vt.predict.expect("checked at creation");
        let (st, zt, at) = (ffi_tensor(&state), ffi_tensor(&z), ffi_tensor(&action));
        prediction_from(self.collect(|i, s, e| unsafe { f(i, &st, &zt, &at, s, e) })?)
    }

    fn features(&mut self, z: TensorView<'_>, state: TensorView<'_>) -> Result<Tensor> {
        let f = self.vt.features.expect("checked at creation");
        let (zt, st) = (ffi_tensor(&z), ffi_tensor(&state));
        self.collect(|i, s, e| unsafe { f(i, &zt, &st, s, e) })?
            .take("features")
    }

    fn sample(&mut self, p: &Prediction, temperature: f32, seed: u64) -> Result<Tensor> {
        let Some(f) = self.vt.sample else {
            return p.mixture.sample_seeded(seed, temperature);
        };
        let d = TensorDict::new()
            .with("state", p.state.clone())
            .with("weights", p.mixture.weights.clone())
            .with("means", p.mixture.means.clone())
            .with("stds", p.mixture.stds.clone())
            .with("reward", Tensor::vector(p.reward.clone()))
            .with("done", Tensor::vector(p.done.clone()));
        let named = ffi_named(&d);
        self.collect(|i, s, e| unsafe { f(i, named.as_ptr(), named.len(), temperature, seed, s, e) })?
            .take("z")
    }

    fn train(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let f = self.vt.train.ok_or_else(|| unsupported(&self.name, "train"))?;
        let named = ffi_named(batch);
        let mut out = Vec::new();
        let sink = vec_sink(&mut out);
        let inst = self.inst;
        self.call(|err| unsafe { f(inst, named.as_ptr(), named.len(), &sink, err) })?;
        metrics_from(&out, &self.name)
    }

    fn evaluate(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let f = self.vt.evaluate.ok_or_else(|| unsupported(&self.name, "evaluate"))?;
        let named = ffi_named(batch);
        let mut out = Vec::new();
        let sink = vec_sink(&mut out);
        let inst = self.inst;
        self.call(|err| unsafe { f(inst, named.as_ptr(), named.len(), &sink, err) })?;
        metrics_from(&out, &self.name)
    }

    fn save(&self, path: &Path) -> Result<()> {
        write_to_path(
            &self.name,
            self.poisoned.as_deref(),
            self.inst,
            self.vt.save,
            "save",
            path,
        )
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let f = self.vt.load.ok_or_else(|| unsupported(&self.name, "load"))?;
        let p = path_bytes(path)?;
        let inst = self.inst;
        self.call(|err| unsafe { f(inst, WmBytes::from_slice(&p), err) })
    }

    fn export(&self, path: &Path) -> Result<()> {
        write_to_path(
            &self.name,
            self.poisoned.as_deref(),
            self.inst,
            self.vt.export,
            "export",
            path,
        )
    }
}

impl Drop for DynWorldModel {
    fn drop(&mut self) {
        if let Some(d) = self.vt.destroy {
            unsafe { d(self.inst) }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wm_core::{DType, Space};

    /// Corrupted spec JSON (sizes made huge, bytes overwritten, cut) is decoded or refused,
    /// never a panic, and a spec whose sizes would not fit in memory is refused before the host
    /// allocates for it.
    #[test]
    fn corrupted_specs_never_panic() {
        let env = EnvSpec {
            id: "carracing".into(),
            observation_space: Space::uniform_box(&[96, 96, 3], DType::U8, 0.0, 255.0),
            action_space: Space::discrete(5),
            render_size: Some([96, 96]),
            max_episode_steps: Some(1000),
            deterministic: true,
            metadata: Info::from_iter([("reward_threshold".to_string(), Json::from(900.0))]),
        };
        let policy = PolicySpec {
            input_space: Space::uniform_box(&[64], DType::F32, f64::NEG_INFINITY, f64::INFINITY),
            action_space: Space::MultiDiscrete { nvec: vec![3, 2] },
        };
        let wm = WorldModelSpec {
            observation_space: Space::uniform_box(&[64, 64, 3], DType::U8, 0.0, 255.0),
            action_space: Space::uniform_box(&[3], DType::F32, -1.0, 1.0),
            latent_dim: 32,
            state_dim: 512,
            num_mixtures: 5,
            feature_dim: 288,
        };
        let valid = vec![
            serde_json::to_vec(&env).unwrap(),
            serde_json::to_vec(&policy).unwrap(),
            serde_json::to_vec(&wm).unwrap(),
        ];
        assert!(decode_spec::<EnvSpec>(&valid[0], "env spec", "t").is_ok());
        let t = wm_core::mutate::fuzz("plugin spec JSON", &valid, 6_000, 51, |b| {
            let e = decode_spec::<EnvSpec>(b, "env spec", "t").is_ok();
            let p = decode_spec::<PolicySpec>(b, "policy spec", "t").is_ok();
            let w = decode_spec::<WorldModelSpec>(b, "world-model spec", "t").is_ok();
            e || p || w
        });
        assert!(t.refused > 2_000, "{t}");
        let mut huge = env.clone();
        huge.observation_space = Space::uniform_box(&[1 << 20, 1 << 20, 3], DType::U8, 0.0, 255.0);
        let e = decode_spec::<EnvSpec>(&serde_json::to_vec(&huge).unwrap(), "env spec", "big")
            .unwrap_err()
            .to_string();
        assert!(e.contains("plugin `big`") && e.contains("elements"), "{e}");
    }
}

//! The embedded interpreter: which Python environment it sees, its one-time set-up, and Python
//! exceptions as wmrun errors.
//!
//! The interpreter is the one wm-env-gym was built against (pyo3 picks it from `PYO3_PYTHON`;
//! its `libpython` is found through an rpath). Its packages come from the first of:
//!
//! 1. the `WMRUN_PYTHON` environment variable: a Python executable, a venv, or a prefix;
//! 2. the env config key `python` (the same forms);
//! 3. a `.venv` in the current directory or in one of its parents;
//! 4. the `.venv` of the source tree this crate was built from (the repo's project venv);
//! 5. otherwise only the interpreter's own site-packages.
//!
//! The chosen site-packages directory goes to the front of `sys.path` (with its `.pth`
//! files). A venv must be of the same Python minor version as the interpreter. One process has
//! one interpreter, so the first env made decides; a later env asking for another Python
//! environment is an error.

use pyo3::prelude::*;
use pyo3::types::PyModule;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use wm_core::{Error, Result};

/// The environment variable that names the Python environment to use (overrides the config).
pub const PYTHON_VAR: &str = "WMRUN_PYTHON";

/// The Python minor version this crate was built against, e.g. `3.11`.
pub const PYTHON_VERSION: &str = env!("WM_GYM_PYTHON_VERSION");

const LIBPYTHON: &str = env!("WM_GYM_LIBPYTHON");
const BRIDGE_SOURCE: &std::ffi::CStr = pyo3::ffi::c_str!(include_str!("bridge.py"));

/// The set-up interpreter: the bridge module and the Python environment in use.
pub struct Interpreter {
    /// `bridge.py`, loaded as `_wmrun_gym_bridge`.
    pub bridge: Py<PyModule>,
    /// `numpy.ascontiguousarray`.
    pub ascontiguousarray: Py<PyAny>,
    /// The site-packages directories added to `sys.path` (empty: the interpreter's own only).
    pub sites: Vec<PathBuf>,
    /// Where they came from, for messages.
    pub source: String,
}

impl Interpreter {
    /// A one-line description of the Python environment, for messages.
    pub fn describe(&self) -> String {
        match self.sites.first() {
            Some(s) => format!("the Python environment at {} (chosen by {})", s.display(), self.source),
            None => format!(
                "the embedded Python {PYTHON_VERSION}'s own site-packages (no venv found: set {PYTHON_VAR} or the `python` config key)"
            ),
        }
    }
}

static INTERPRETER: Mutex<Option<&'static Interpreter>> = Mutex::new(None);

/// The site-packages directories of a Python executable, venv or prefix.
pub fn site_packages_of(path: &Path) -> Result<Vec<PathBuf>> {
    let not_found = || Error::other(format!("{} does not exist", path.display()));
    let meta = std::fs::metadata(path).map_err(|_| not_found())?;
    let root = if meta.is_dir() {
        path.to_path_buf()
    } else {
        match path.parent().and_then(Path::parent) {
            Some(r) => r.to_path_buf(),
            None => return query_interpreter(path),
        }
    };
    if root.join("pyvenv.cfg").is_file() {
        let site = root
            .join("lib")
            .join(format!("python{PYTHON_VERSION}"))
            .join("site-packages");
        if site.is_dir() {
            return Ok(vec![site]);
        }
        let found: Vec<String> = std::fs::read_dir(root.join("lib"))
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with("python"))
                    .collect()
            })
            .unwrap_or_default();
        return Err(Error::other(format!(
            "the venv at {} has no lib/python{PYTHON_VERSION}/site-packages (it has: {}): this wmrun embeds Python \
             {PYTHON_VERSION}; make the venv with python{PYTHON_VERSION}, or rebuild with PYO3_PYTHON={}/bin/python",
            root.display(),
            if found.is_empty() {
                "nothing".to_string()
            } else {
                found.join(", ")
            },
            root.display()
        )));
    }
    if meta.is_dir() {
        let exe = root.join("bin").join("python3");
        if exe.exists() {
            return query_interpreter(&exe);
        }
        return Err(Error::other(format!(
            "{} is neither a venv (no pyvenv.cfg) nor a Python prefix (no bin/python3)",
            root.display()
        )));
    }
    query_interpreter(path)
}

/// Asks a (non-venv) interpreter for its version and site-packages.
fn query_interpreter(exe: &Path) -> Result<Vec<PathBuf>> {
    let out = Command::new(exe)
        .args([
            "-c",
            "import sys, site; print('%d.%d' % sys.version_info[:2]); print('\\n'.join(site.getsitepackages()))",
        ])
        .output()
        .map_err(|e| Error::other(format!("cannot run {}: {e}", exe.display())))?;
    if !out.status.success() {
        return Err(Error::other(format!(
            "{} failed: {}",
            exe.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut lines = text.lines();
    let version = lines.next().unwrap_or_default();
    if version != PYTHON_VERSION {
        return Err(Error::other(format!(
            "{} is Python {version}, but this wmrun embeds Python {PYTHON_VERSION}: use a Python {PYTHON_VERSION} \
             environment, or rebuild with PYO3_PYTHON={}",
            exe.display(),
            exe.display()
        )));
    }
    Ok(lines.map(PathBuf::from).filter(|p| p.is_dir()).collect())
}

/// Picks the Python environment by the documented order; `None` is the interpreter's own.
fn choose(config_python: Option<&Path>) -> Result<Option<(Vec<PathBuf>, String)>> {
    if let Some(v) = std::env::var_os(PYTHON_VAR).filter(|v| !v.is_empty()) {
        let p = PathBuf::from(v);
        let sites = site_packages_of(&p).map_err(|e| Error::other(format!("{PYTHON_VAR}={}: {e}", p.display())))?;
        return Ok(Some((sites, format!("{PYTHON_VAR}={}", p.display()))));
    }
    if let Some(p) = config_python {
        let sites = site_packages_of(p).map_err(|e| Error::config("python", e.to_string()))?;
        return Ok(Some((
            sites,
            format!("the config key python = {:?}", p.display().to_string()),
        )));
    }
    if let Ok(cwd) = std::env::current_dir() {
        for dir in cwd.ancestors() {
            let venv = dir.join(".venv");
            if venv.join("pyvenv.cfg").is_file() {
                let sites = site_packages_of(&venv)?;
                return Ok(Some((
                    sites,
                    format!("{} (found from the current directory)", venv.display()),
                )));
            }
        }
    }
    let repo_venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv");
    if repo_venv.join("pyvenv.cfg").is_file() {
        let venv = repo_venv.canonicalize().unwrap_or(repo_venv);
        let sites = site_packages_of(&venv)?;
        return Ok(Some((
            sites,
            format!("{} (the project venv of the wmrun sources)", venv.display()),
        )));
    }
    Ok(None)
}

/// Makes libpython's symbols global, so that Python's C extension modules (numpy), which do
/// not link libpython themselves, resolve them even when this crate lives in a plugin library
/// opened with `RTLD_LOCAL`.
fn promote_libpython() {
    use libloading::os::unix::{Library, RTLD_GLOBAL, RTLD_NOW};
    // SAFETY: libpython is already loaded (this crate links it), so opening it again runs no
    // initialisers; the handle is kept for the life of the process.
    if let Ok(lib) = unsafe { Library::open(Some(LIBPYTHON), RTLD_NOW | RTLD_GLOBAL) } {
        std::mem::forget(lib);
    }
}

/// The interpreter, set up on first use with the Python environment of `config_python` (see
/// the module docs for the order).
pub fn interpreter(config_python: Option<&Path>) -> Result<&'static Interpreter> {
    let mut slot = INTERPRETER.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(interp) = *slot {
        if std::env::var_os(PYTHON_VAR).is_none_or(|v| v.is_empty())
            && let Some(p) = config_python
        {
            let sites = site_packages_of(p).map_err(|e| Error::config("python", e.to_string()))?;
            if sites != interp.sites {
                return Err(Error::config(
                    "python",
                    format!(
                        "asks for the Python environment of {}, but this process already uses {}; one process embeds one Python",
                        p.display(),
                        interp.describe()
                    ),
                ));
            }
        }
        return Ok(interp);
    }
    let chosen = choose(config_python)?;
    promote_libpython();
    Python::initialize();
    let interp = Python::attach(|py| -> Result<Interpreter> {
        let setup_err = |e: PyErr| Error::other(format!("setting up the embedded Python failed: {e}"));
        let bridge = PyModule::from_code(py, BRIDGE_SOURCE, c"wmrun/envs/gym/src/bridge.py", c"_wmrun_gym_bridge")
            .map_err(setup_err)?;
        let (sites, source) = chosen.clone().unwrap_or_default();
        for s in &sites {
            bridge
                .call_method1("add_site_dir", (s.display().to_string(),))
                .map_err(setup_err)?;
        }
        bridge.call_method0("configure_process").map_err(setup_err)?;
        if let Some(site) = sites.first()
            && let Some(venv) = site.ancestors().nth(3)
            && venv.join("bin/python").exists()
        {
            py.import("sys")
                .and_then(|sys| sys.setattr("executable", venv.join("bin/python").display().to_string()))
                .map_err(setup_err)?;
        }
        let mut interp = Interpreter {
            bridge: bridge.clone().unbind(),
            ascontiguousarray: py.None(),
            sites,
            source,
        };
        bridge.setattr("WHERE", interp.describe()).map_err(setup_err)?;
        let numpy = py
            .import("numpy")
            .map_err(|e| format_py_error(py, &interp, e, "importing numpy"))?;
        interp.ascontiguousarray = numpy.getattr("ascontiguousarray").map_err(setup_err)?.unbind();
        Ok(interp)
    })?;
    let interp: &'static Interpreter = Box::leak(Box::new(interp));
    *slot = Some(interp);
    Ok(interp)
}

/// A Python exception as an [`Error::Other`] carrying the formatted traceback and, for a
/// missing module, the pip package that provides it. `what` names the call (`step()`).
pub fn format_py_error(py: Python<'_>, interp: &Interpreter, err: PyErr, what: &str) -> Error {
    let text = interp
        .bridge
        .bind(py)
        .call_method1("format_error", (err.value(py), what, err.traceback(py)))
        .and_then(|t| t.extract::<String>());
    match text {
        Ok(t) => Error::Other(t),
        Err(_) => Error::Other(format!("Python raised an exception in {what}: {err}")),
    }
}

//! # wmrun-py: wmrun's native envs inside Python
//!
//! The extension module `wmrun._native`, built by maturin (`python/pyproject.toml`) and
//! wrapped by the pure-Python package `wmrun` (`python/pysrc/wmrun/__init__.py`), which turns
//! each native env into a `gymnasium.Env` and registers ids such as `wmrun/Reach-v0`.
//!
//! A [`NativeEnv`] is a wmrun env behind [`EnvGuard`] with its own observation buffer.
//! Observations come back as new numpy arrays; actions are read from anything numpy can turn
//! into an array of the action space's dtype (a Python `int` for `Discrete`). The GIL is
//! released while the native env runs (`reset`, `step`, `render`), so native envs stepped from
//! several Python threads run in parallel.
//!
//! A [`NativeVecEnv`] is `N` of them in one [`VecEnv`] on worker threads (`SAME_STEP`
//! autoreset), which the package wraps as a `gymnasium.vector.VectorEnv`: one call from
//! Python steps every env, with the GIL released.

#![warn(missing_docs)]
#![forbid(unsafe_code)]

use numpy::{Element, PyArray1, PyArrayDyn, PyArrayMethods};
use pyo3::exceptions::{PyNotImplementedError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use std::sync::Mutex;
use wm_core::plugin::Factory;
use wm_core::vec_env::VecEnv;
use wm_core::{DType, Env, EnvGuard, EnvSpec, Error, Info, Json, Space, StaticPlugin, Tensor};

/// The native env plugins this module offers.
fn plugin_lists() -> [&'static [StaticPlugin]; 2] {
    [wm_env_reach::PLUGINS, wm_env_carracing::PLUGINS]
}

fn env_plugin(name: &str) -> PyResult<&'static StaticPlugin> {
    let all: Vec<&'static StaticPlugin> = plugin_lists()
        .into_iter()
        .flatten()
        .filter(|p| matches!(p.factory, Factory::Env(_)))
        .collect();
    all.iter().copied().find(|p| p.name == name).ok_or_else(|| {
        let names: Vec<&str> = all.iter().map(|p| p.name).collect();
        PyValueError::new_err(format!("no wmrun env called `{name}`; available: {}", names.join(", ")))
    })
}

/// A wmrun error as the Python exception that fits it.
fn py_error(e: Error) -> PyErr {
    let text = e.to_string();
    match e {
        Error::Config { .. } | Error::Shape(_) | Error::InvalidValue(_) => PyValueError::new_err(text),
        Error::Unsupported(_) => PyNotImplementedError::new_err(text),
        _ => PyRuntimeError::new_err(text),
    }
}

fn parse_json(text: Option<&str>, what: &str) -> PyResult<Json> {
    match text {
        None => Ok(Json::Null),
        Some(t) => serde_json::from_str(t).map_err(|e| PyValueError::new_err(format!("{what}: invalid JSON: {e}"))),
    }
}

/// A tensor as a new numpy array of its shape (a Python `int` for a scalar `i64`, the value of
/// a `Discrete` space).
fn to_numpy<'py>(py: Python<'py>, t: &Tensor) -> PyResult<Bound<'py, PyAny>> {
    let shape = t.shape().to_vec();
    if shape.is_empty()
        && let Some(v) = t.as_i64()
    {
        return Ok(v[0].into_pyobject(py)?.into_any());
    }
    let flat = if let Some(v) = t.as_u8() {
        PyArray1::from_slice(py, v).into_any()
    } else if let Some(v) = t.as_f32() {
        PyArray1::from_slice(py, v).into_any()
    } else {
        PyArray1::from_slice(py, t.as_i64().expect("u8, f32 or i64")).into_any()
    };
    if shape.len() == 1 {
        Ok(flat)
    } else {
        flat.call_method1("reshape", (shape,))
    }
}

/// Reads `value` as `n` elements of `T`, through `numpy.ascontiguousarray(value, dtype)`.
fn read_array<T: Element + Copy>(
    ascontiguousarray: &Bound<'_, PyAny>,
    value: &Bound<'_, PyAny>,
    dtype: &str,
    n: usize,
) -> PyResult<Vec<T>> {
    let arr = ascontiguousarray.call1((value, dtype))?;
    let arr = arr.cast::<PyArrayDyn<T>>()?;
    let ro = arr.try_readonly()?;
    let v = ro.as_slice().map_err(|e| PyValueError::new_err(e.to_string()))?;
    if v.len() != n {
        return Err(PyValueError::new_err(format!(
            "the action has {} values, the action space wants {n}",
            v.len()
        )));
    }
    Ok(v.to_vec())
}

/// A Python action as a tensor of `space`.
fn action_tensor(ascontiguousarray: &Bound<'_, PyAny>, space: &Space, value: &Bound<'_, PyAny>) -> PyResult<Tensor> {
    let shape = space.shape();
    let n = space.numel();
    let t = match space.dtype() {
        DType::I64 if shape.is_empty() => Ok(Tensor::scalar_i64(value.extract::<i64>()?)),
        DType::I64 => Tensor::from_i64(&shape, read_array(ascontiguousarray, value, "int64", n)?),
        DType::F32 => Tensor::from_f32(&shape, read_array(ascontiguousarray, value, "float32", n)?),
        DType::U8 => Tensor::from_u8(&shape, read_array(ascontiguousarray, value, "uint8", n)?),
    };
    t.map_err(py_error)
}

struct Inner {
    env: EnvGuard<Box<dyn Env>>,
    obs: Tensor,
}

/// A native wmrun env, driven from Python (the `wmrun` package wraps it as a `gymnasium.Env`).
#[pyclass(module = "wmrun._native")]
pub struct NativeEnv {
    inner: Mutex<Inner>,
    spec: EnvSpec,
    ascontiguousarray: Py<PyAny>,
}

impl NativeEnv {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[pymethods]
impl NativeEnv {
    /// Makes the native env plugin `name` with its config given as a JSON object (or `None`
    /// for the defaults).
    #[new]
    #[pyo3(signature = (name, config_json=None))]
    fn new(py: Python<'_>, name: &str, config_json: Option<&str>) -> PyResult<Self> {
        let plugin = env_plugin(name)?;
        let config = parse_json(config_json, "config")?;
        let Factory::Env(make) = plugin.factory else {
            unreachable!("env_plugin keeps env plugins only")
        };
        let env = py.detach(|| make(&config).and_then(EnvGuard::new)).map_err(py_error)?;
        let spec = env.spec_ref().clone();
        let obs = spec.observation_space.zeros();
        Ok(NativeEnv {
            inner: Mutex::new(Inner { env, obs }),
            spec,
            ascontiguousarray: py.import("numpy")?.getattr("ascontiguousarray")?.unbind(),
        })
    }

    /// The env's spec (spaces, render size, time limit, determinism) as JSON.
    fn spec_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.spec).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Starts an episode; returns `(observation, info as JSON)`.
    #[pyo3(signature = (seed=None, options_json=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
        options_json: Option<&str>,
    ) -> PyResult<(Bound<'py, PyAny>, String)> {
        let options = match parse_json(options_json, "options")? {
            Json::Object(m) => m,
            Json::Null => Info::new(),
            other => return Err(PyValueError::new_err(format!("options must be a dict, got {other}"))),
        };
        let mut guard = self.lock();
        let inner = &mut *guard;
        let info = py
            .detach(|| inner.env.reset(seed, &options, inner.obs.view_mut()))
            .map_err(py_error)?;
        Ok((
            to_numpy(py, &inner.obs)?,
            serde_json::to_string(&info).unwrap_or_default(),
        ))
    }

    /// Applies an action; returns `(observation, reward, terminated, truncated, info as JSON)`.
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, f64, bool, bool, String)> {
        let action = action_tensor(self.ascontiguousarray.bind(py), &self.spec.action_space, action)?;
        let mut guard = self.lock();
        let inner = &mut *guard;
        let t = py
            .detach(|| inner.env.step(action.view(), inner.obs.view_mut()))
            .map_err(py_error)?;
        Ok((
            to_numpy(py, &inner.obs)?,
            t.reward,
            t.terminated,
            t.truncated,
            serde_json::to_string(&t.info).unwrap_or_default(),
        ))
    }

    /// The current frame, a `uint8` array `(h, w, 3)`.
    fn render<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let [h, w] = self
            .spec
            .render_size
            .ok_or_else(|| PyNotImplementedError::new_err(format!("env `{}` does not render", self.spec.id)))?;
        let mut frame = Tensor::zeros(DType::U8, &[h, w, 3]);
        let mut guard = self.lock();
        let inner = &mut *guard;
        py.detach(|| inner.env.render(frame.view_mut())).map_err(py_error)?;
        to_numpy(py, &frame)
    }

    /// Releases the env; calling it twice is fine.
    fn close(&self, py: Python<'_>) -> PyResult<()> {
        let mut guard = self.lock();
        let inner = &mut *guard;
        py.detach(|| inner.env.close()).map_err(py_error)
    }
}

struct VecInner {
    envs: VecEnv,
}

/// `N` copies of a native wmrun env stepped together by [`VecEnv`] on `threads` threads,
/// with gymnasium's `SAME_STEP` autoreset (the `wmrun` package wraps it as a
/// `gymnasium.vector.VectorEnv`). The GIL is released while the envs step.
#[pyclass(module = "wmrun._native")]
pub struct NativeVecEnv {
    inner: Mutex<VecInner>,
    spec: EnvSpec,
    num_envs: usize,
    ascontiguousarray: Py<PyAny>,
}

impl NativeVecEnv {
    fn lock(&self) -> std::sync::MutexGuard<'_, VecInner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The `(observation, reward, terminated, truncated, final observation, infos)` of one
/// vector step, as numpy arrays (and the infos as one JSON list).
type VecStepOut<'py> = (
    Bound<'py, PyAny>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Option<Bound<'py, PyAny>>,
    String,
);

#[pymethods]
impl NativeVecEnv {
    /// Makes `num_envs` copies of the native env plugin `name` (config as a JSON object, or
    /// `None` for the defaults), stepped on `threads` threads.
    #[new]
    #[pyo3(signature = (name, num_envs, threads, config_json=None))]
    fn new(py: Python<'_>, name: &str, num_envs: usize, threads: usize, config_json: Option<&str>) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let plugin = env_plugin(name)?;
        let config = parse_json(config_json, "config")?;
        let Factory::Env(make) = plugin.factory else {
            unreachable!("env_plugin keeps env plugins only")
        };
        let envs = py
            .detach(|| {
                let envs = (0..num_envs)
                    .map(|_| make(&config))
                    .collect::<wm_core::Result<Vec<_>>>()?;
                VecEnv::new(envs, threads.clamp(1, num_envs))
            })
            .map_err(py_error)?;
        let spec = envs.spec().clone();
        Ok(NativeVecEnv {
            inner: Mutex::new(VecInner { envs }),
            spec,
            num_envs,
            ascontiguousarray: py.import("numpy")?.getattr("ascontiguousarray")?.unbind(),
        })
    }

    /// The spec of one env (spaces, render size, time limit, determinism) as JSON.
    fn spec_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.spec).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Resets every env (env `i` with seed `seed + i`, or unseeded); returns the
    /// observations `[N, ...]`.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyAny>> {
        let mut guard = self.lock();
        let inner = &mut *guard;
        py.detach(|| inner.envs.reset(seed).map(|_| ())).map_err(py_error)?;
        to_numpy(py, inner.envs.observations())
    }

    /// Steps every env with its row of `actions` (`[N, ...]`); an env whose episode ends is
    /// reset in the same call. Returns `(observations, rewards, terminated, truncated,
    /// final observations, infos)`: the final observations are `None` when no env ended, and
    /// otherwise valid in the rows of the envs that ended; the infos are a JSON list of each env's info (its last step's where it ended).
    fn step<'py>(&self, py: Python<'py>, actions: &Bound<'py, PyAny>) -> PyResult<VecStepOut<'py>> {
        let space = &self.spec.action_space;
        let n = self.num_envs;
        let shape: Vec<usize> = std::iter::once(n).chain(space.shape()).collect();
        let total = n * space.numel();
        let a = self.ascontiguousarray.bind(py);
        let actions = match space.dtype() {
            DType::I64 => Tensor::from_i64(&shape, read_array(a, actions, "int64", total)?),
            DType::F32 => Tensor::from_f32(&shape, read_array(a, actions, "float32", total)?),
            DType::U8 => Tensor::from_u8(&shape, read_array(a, actions, "uint8", total)?),
        }
        .map_err(py_error)?;
        let mut guard = self.lock();
        let inner = &mut *guard;
        let step = py.detach(|| inner.envs.step(actions.view())).map_err(py_error)?;
        let any_done = (0..n).any(|i| step.done(i));
        let fin = if any_done {
            Some(to_numpy(py, inner.envs.final_observations())?)
        } else {
            None
        };
        let infos = serde_json::to_string(&step.infos).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok((
            to_numpy(py, inner.envs.observations())?,
            PyArray1::from_vec(py, step.rewards),
            PyArray1::from_vec(py, step.terminated),
            PyArray1::from_vec(py, step.truncated),
            fin,
            infos,
        ))
    }

    /// The current frame of env `i`, a `uint8` array `(h, w, 3)`.
    fn render<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyAny>> {
        if self.spec.render_size.is_none() {
            return Err(PyNotImplementedError::new_err(format!(
                "env `{}` does not render",
                self.spec.id
            )));
        }
        let mut guard = self.lock();
        let inner = &mut *guard;
        let frame = py.detach(|| inner.envs.render(i)).map_err(py_error)?;
        to_numpy(py, &frame)
    }

    /// Releases the envs and their threads; calling it twice is fine.
    fn close(&self, py: Python<'_>) -> PyResult<()> {
        let mut guard = self.lock();
        let inner = &mut *guard;
        py.detach(|| inner.envs.close()).map_err(py_error)
    }
}

/// The native env plugins: `(name, version, description)` for each.
#[pyfunction]
fn plugins() -> Vec<(&'static str, &'static str, &'static str)> {
    plugin_lists()
        .into_iter()
        .flatten()
        .filter(|p| matches!(p.factory, Factory::Env(_)))
        .map(|p| (p.name, p.version, p.description))
        .collect()
}

/// The config of env `name` with every default filled in, as JSON.
#[pyfunction]
#[pyo3(signature = (name, config_json=None))]
fn resolve_config(name: &str, config_json: Option<&str>) -> PyResult<String> {
    let plugin = env_plugin(name)?;
    let config = (plugin.resolve_config)(&parse_json(config_json, "config")?).map_err(py_error)?;
    serde_json::to_string(&config).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

/// The extension module `wmrun._native`.
#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeEnv>()?;
    m.add_class::<NativeVecEnv>()?;
    m.add_function(wrap_pyfunction!(plugins, m)?)?;
    m.add_function(wrap_pyfunction!(resolve_config, m)?)?;
    Ok(())
}

//! [`GymEnv`]: a gymnasium env behind wmrun's [`Env`] interface.
//!
//! Every call attaches to the interpreter (takes the GIL) for as long as Python runs and the
//! values cross, and detaches when it returns: nothing holds the GIL between calls.

use crate::GymConfig;
use crate::python::{Interpreter, format_py_error, interpreter};
use crate::space::{Layout, PySpace, action_layout, flat_layout_json, observation_layout};
use numpy::{Element, PyArray1, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{IntoPyDict, PyDict, PyTuple};
use pyo3::{IntoPyObjectExt, intern};
use wm_core::{DType, Env, EnvSpec, Error, Info, Json, Result, TensorView, TensorViewMut, Transition};

/// A gymnasium env, made by `gymnasium.make`, seen through wmrun's [`Env`] interface.
pub struct GymEnv {
    env: Py<PyAny>,
    interp: &'static Interpreter,
    spec: EnvSpec,
    obs: Layout,
    act: Layout,
    seed: u64,
    seeded: bool,
    closed: bool,
}

impl std::fmt::Debug for GymEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GymEnv").field("spec", &self.spec).finish()
    }
}

fn describe_space(py: Python<'_>, interp: &Interpreter, space: &Bound<'_, PyAny>, what: &str) -> Result<PySpace> {
    let text: String = interp
        .bridge
        .bind(py)
        .call_method1(intern!(py, "describe_json"), (space,))
        .and_then(|t| t.extract())
        .map_err(|e| format_py_error(py, interp, e, what))?;
    serde_json::from_str(&text).map_err(|e| Error::other(format!("{what}: cannot read its description {text}: {e}")))
}

impl GymEnv {
    /// Makes the env of `cfg` (see [`GymConfig`] for the keys): `gymnasium.make(id, **kwargs)`,
    /// then `env.unwrapped.configure(config)` when `config` is not empty, then
    /// `reset(seed=cfg.seed)` so that highway-env's spaces reflect the configuration, then
    /// the spaces are read (and one frame rendered to learn its size).
    pub fn new(cfg: &GymConfig) -> Result<Self> {
        if cfg.id.is_empty() {
            return Err(Error::config(
                "id",
                "missing: name the gymnasium env, e.g. `--env gym:CartPole-v1` or `id = \"CartPole-v1\"`",
            ));
        }
        let interp = interpreter(cfg.python.as_deref())?;
        let deterministic = cfg.deterministic.unwrap_or_else(|| crate::known_deterministic(&cfg.id));
        Python::attach(|py| {
            let bridge = interp.bridge.bind(py);
            let err = |what: &str| {
                let what = format!("{what} of gym env `{}`", cfg.id);
                move |e: PyErr| format_py_error(py, interp, e, &what)
            };
            if !cfg.sys_path.is_empty() {
                let paths: Vec<String> = cfg.sys_path.iter().map(|p| p.display().to_string()).collect();
                bridge.call_method1("add_paths", (paths,)).map_err(err("sys_path"))?;
            }
            let from_json = |v: &Info, what: &str| {
                bridge
                    .call_method1("options_from_json", (serde_json::to_string(v)?,))
                    .map_err(err(what))
            };
            let kwargs = from_json(&cfg.kwargs, "kwargs")?;
            let config = from_json(&cfg.config, "config")?;
            let env = bridge
                .call_method1("make", (&cfg.id, kwargs, config, cfg.render))
                .map_err(err("gymnasium.make"))?;
            let close_on_err = |e: Error| {
                let _ = bridge.call_method1("close", (&env,));
                e
            };
            (|| {
                let kwargs = [("seed", cfg.seed)]
                    .into_py_dict(py)
                    .map_err(err("the first reset()"))?;
                env.call_method("reset", (), Some(&kwargs))
                    .map_err(err("the first reset()"))?;
                let obs_space = env.getattr("observation_space").map_err(err("observation_space"))?;
                let act_space = env.getattr("action_space").map_err(err("action_space"))?;
                let obs_desc = describe_space(py, interp, &obs_space, "the observation space")?;
                let act_desc = describe_space(py, interp, &act_space, "the action space")?;
                let (observation_space, obs) = observation_layout(&obs_desc)?;
                let (action_space, act) = action_layout(&act_desc)?;
                let info: String = bridge
                    .call_method1("spec_info", (&env,))
                    .and_then(|t| t.extract())
                    .map_err(err("reading the spec"))?;
                let info: Json = serde_json::from_str(&info)?;
                let mut metadata = Info::new();
                for key in ["metadata", "gymnasium", "python", "where"] {
                    metadata.insert(key.into(), info[key].clone());
                }
                if let Layout::Flat { space, .. } = &obs {
                    metadata.insert("observation_layout".into(), flat_layout_json(space));
                }
                let rgb = env
                    .getattr("render_mode")
                    .and_then(|m| m.extract::<Option<String>>())
                    .map_err(err("render_mode"))?
                    .is_some_and(|m| m == "rgb_array");
                let render_size = if cfg.render && rgb {
                    let frame = env.call_method0("render").map_err(err("render()"))?;
                    Some(frame_size(&frame).ok_or_else(|| {
                        Error::other(format!(
                            "gym env `{}`: render() gave {} instead of an RGB array [h, w, 3] of uint8; \
                             set `render = false`",
                            cfg.id,
                            frame.repr().map(|r| r.to_string()).unwrap_or_default()
                        ))
                    })?)
                } else {
                    None
                };
                let spec = EnvSpec {
                    id: format!("gym:{}", cfg.id),
                    observation_space,
                    action_space,
                    render_size,
                    max_episode_steps: info["max_episode_steps"].as_u64(),
                    deterministic,
                    metadata,
                };
                Ok(GymEnv {
                    env: env.clone().unbind(),
                    interp,
                    spec,
                    obs,
                    act,
                    seed: cfg.seed,
                    seeded: false,
                    closed: false,
                })
            })()
            .map_err(close_on_err)
        })
    }

    fn error(&self, py: Python<'_>, what: &str) -> impl FnOnce(PyErr) -> Error {
        let what = format!("{what} of gym env `{}`", self.spec.id);
        let interp = self.interp;
        move |e| format_py_error(py, interp, e, &what)
    }

    fn closed_error(&self) -> Error {
        Error::other(format!("gym env `{}` was closed", self.spec.id))
    }

    /// Writes an observation into the host buffer.
    fn write_obs(&self, py: Python<'_>, value: &Bound<'_, PyAny>, mut out: TensorViewMut<'_>) -> Result<()> {
        let want = &self.spec.observation_space;
        if out.dtype() != want.dtype() || out.shape() != want.shape().as_slice() {
            return Err(Error::Shape(format!(
                "observation buffer {} {:?}; gym env `{}` observes {} {:?}",
                out.dtype(),
                out.shape(),
                self.spec.id,
                want.dtype(),
                want.shape()
            )));
        }
        // The buffer has the space's dtype and shape from here on.
        let np = self.interp.ascontiguousarray.bind(py);
        let what = || format!("gym env `{}` observation", self.spec.id);
        match &self.obs {
            Layout::Box { host, .. } => match host {
                DType::F32 => copy_array(np, value, "float32", out.as_f32_mut().expect("f32 buffer"), &what),
                DType::U8 => copy_array(np, value, "uint8", out.as_u8_mut().expect("u8 buffer"), &what),
                DType::I64 => copy_array(np, value, "int64", out.as_i64_mut().expect("i64 buffer"), &what),
            },
            Layout::Discrete => {
                let v: i64 = value
                    .extract()
                    .map_err(|e| Error::Shape(format!("{}: expected an integer for a Discrete space: {e}", what())))?;
                out.as_i64_mut().expect("i64 buffer")[0] = v;
                Ok(())
            }
            Layout::MultiDiscrete { start, .. } => {
                let buf = out.as_i64_mut().expect("i64 buffer");
                copy_array(np, value, "int64", buf, &what)?;
                buf.iter_mut().zip(start).for_each(|(v, s)| *v -= s);
                Ok(())
            }
            Layout::Flat { space, len } => {
                let buf = out.as_f32_mut().expect("f32 buffer");
                let written = write_flat(np, space, value, buf, &what())?;
                debug_assert_eq!(written, *len);
                Ok(())
            }
        }
    }

    /// The action as the Python env wants it.
    fn action<'py>(&self, py: Python<'py>, action: TensorView<'_>) -> Result<Bound<'py, PyAny>> {
        let want = &self.spec.action_space;
        if action.dtype() != want.dtype() || action.shape() != want.shape().as_slice() {
            return Err(Error::Shape(format!(
                "action of dtype {} and shape {:?}; gym env `{}` wants {} {:?}",
                action.dtype(),
                action.shape(),
                self.spec.id,
                want.dtype(),
                want.shape()
            )));
        }
        // The action has the space's dtype and shape from here on.
        let pyerr = |e: PyErr| Error::other(format!("converting the action for gym env `{}`: {e}", self.spec.id));
        let shaped =
            |arr: Bound<'py, PyAny>, shape: &[usize], py_dtype: &str, host: &str| -> PyResult<Bound<'py, PyAny>> {
                let arr = if py_dtype != host {
                    arr.call_method1(intern!(py, "astype"), (py_dtype,))?
                } else {
                    arr
                };
                if shape.len() == 1 {
                    Ok(arr)
                } else {
                    arr.call_method1(intern!(py, "reshape"), (PyTuple::new(py, shape)?,))
                }
            };
        match &self.act {
            Layout::Discrete => action.as_i64().expect("i64 action")[0]
                .into_bound_py_any(py)
                .map_err(pyerr),
            Layout::Box { host, py_dtype, shape } => {
                let arr = match host {
                    DType::F32 => PyArray1::from_slice(py, action.as_f32().expect("f32 action")).into_any(),
                    DType::U8 => PyArray1::from_slice(py, action.as_u8().expect("u8 action")).into_any(),
                    DType::I64 => PyArray1::from_slice(py, action.as_i64().expect("i64 action")).into_any(),
                };
                shaped(arr, shape, py_dtype, host.name_numpy()).map_err(pyerr)
            }
            Layout::MultiDiscrete { shape, py_dtype, start } => {
                let v: Vec<i64> = action
                    .as_i64()
                    .expect("i64 action")
                    .iter()
                    .zip(start)
                    .map(|(a, s)| a + s)
                    .collect();
                shaped(PyArray1::from_vec(py, v).into_any(), shape, py_dtype, "int64").map_err(pyerr)
            }
            Layout::Flat { .. } => unreachable!("action_layout never flattens"),
        }
    }

    fn info(&self, py: Python<'_>, info: &Bound<'_, PyAny>) -> Result<Info> {
        if info.cast::<PyDict>().is_ok_and(|d| d.is_empty()) {
            return Ok(Info::new());
        }
        let text: String = self
            .interp
            .bridge
            .bind(py)
            .call_method1(intern!(py, "info_json"), (info,))
            .and_then(|t| t.extract())
            .map_err(self.error(py, "reading info"))?;
        Ok(serde_json::from_str(&text)?)
    }
}

trait NumpyName {
    fn name_numpy(self) -> &'static str;
}

impl NumpyName for DType {
    fn name_numpy(self) -> &'static str {
        match self {
            DType::U8 => "uint8",
            DType::F32 => "float32",
            DType::I64 => "int64",
        }
    }
}

/// `[h, w]` of an RGB frame array, if it is one.
fn frame_size(frame: &Bound<'_, PyAny>) -> Option<[usize; 2]> {
    let arr = frame.cast::<PyArrayDyn<u8>>().ok()?;
    match arr.shape() {
        &[h, w, 3] if h > 0 && w > 0 => Some([h, w]),
        _ => None,
    }
}

/// Copies a numpy array (or anything numpy can make one of) into `dst`: straight from the
/// array's buffer when it is C-contiguous and of dtype `T`, else through
/// `numpy.ascontiguousarray(value, dtype)` (which casts).
fn copy_array<T: Element + Copy>(
    ascontiguousarray: &Bound<'_, PyAny>,
    value: &Bound<'_, PyAny>,
    dtype: &str,
    dst: &mut [T],
    what: &dyn Fn() -> String,
) -> Result<()> {
    let mut copy = |arr: &Bound<'_, PyArrayDyn<T>>| -> Result<bool> {
        if !arr.is_c_contiguous() {
            return Ok(false);
        }
        let ro = arr
            .try_readonly()
            .map_err(|e| Error::other(format!("{}: cannot read the array: {e}", what())))?;
        let src = ro
            .as_slice()
            .map_err(|e| Error::other(format!("{}: cannot read the array: {e}", what())))?;
        if src.len() != dst.len() {
            return Err(Error::Shape(format!(
                "{}: {} values of shape {:?}, but the space has {}",
                what(),
                src.len(),
                arr.shape(),
                dst.len()
            )));
        }
        dst.copy_from_slice(src);
        Ok(true)
    };
    if let Ok(arr) = value.cast::<PyArrayDyn<T>>()
        && copy(arr)?
    {
        return Ok(());
    }
    let converted = ascontiguousarray
        .call1((value, dtype))
        .map_err(|e| Error::Shape(format!("{}: not convertible to a {dtype} array: {e}", what())))?;
    let arr = converted
        .cast::<PyArrayDyn<T>>()
        .map_err(|e| Error::Shape(format!("{}: not convertible to a {dtype} array: {e}", what())))?;
    if copy(arr)? {
        Ok(())
    } else {
        Err(Error::other(format!("{}: numpy gave a non-contiguous array", what())))
    }
}

/// Flattens `value` of `space` into the front of `out` (see [`crate::space`] for the layout);
/// returns the number of values written.
fn write_flat(
    np: &Bound<'_, PyAny>,
    space: &PySpace,
    value: &Bound<'_, PyAny>,
    out: &mut [f32],
    what: &str,
) -> Result<usize> {
    let bad = |e: PyErr| Error::Shape(format!("{what}: {e}"));
    match space {
        PySpace::Box { shape, .. } => {
            let n: usize = shape.iter().product();
            copy_array(np, value, "float32", &mut out[..n], &|| what.to_string())?;
            Ok(n)
        }
        PySpace::Discrete { n, start } => {
            let n = *n as usize;
            let v = value.extract::<i64>().map_err(bad)? - start;
            out[..n].fill(0.0);
            if v < 0 || v as usize >= n {
                return Err(Error::InvalidValue(format!(
                    "{what}: Discrete value {} outside {start}..{}",
                    v + start,
                    start + n as i64
                )));
            }
            out[v as usize] = 1.0;
            Ok(n)
        }
        PySpace::MultiDiscrete { nvec, start, .. } => {
            let mut values = vec![0i64; nvec.len()];
            copy_array(np, value, "int64", &mut values, &|| what.to_string())?;
            let mut offset = 0;
            for ((&v, &k), &s) in values.iter().zip(nvec).zip(start) {
                let k = k as usize;
                out[offset..offset + k].fill(0.0);
                let i = v - s;
                if i < 0 || i as usize >= k {
                    return Err(Error::InvalidValue(format!(
                        "{what}: MultiDiscrete value {v} outside {s}..{}",
                        s + k as i64
                    )));
                }
                out[offset + i as usize] = 1.0;
                offset += k;
            }
            Ok(offset)
        }
        PySpace::Dict { keys, items } => {
            let mut offset = 0;
            for (k, item) in keys.iter().zip(items) {
                let v = value.get_item(k).map_err(bad)?;
                offset += write_flat(np, item, &v, &mut out[offset..], &format!("{what}[{k:?}]"))?;
            }
            Ok(offset)
        }
        PySpace::Tuple { items } => {
            let mut offset = 0;
            for (i, item) in items.iter().enumerate() {
                let v = value.get_item(i).map_err(bad)?;
                offset += write_flat(np, item, &v, &mut out[offset..], &format!("{what}[{i}]"))?;
            }
            Ok(offset)
        }
    }
}

impl Env for GymEnv {
    fn spec(&self) -> EnvSpec {
        self.spec.clone()
    }

    fn reset(&mut self, seed: Option<u64>, options: &Info, obs: TensorViewMut<'_>) -> Result<Info> {
        if self.closed {
            return Err(self.closed_error());
        }
        let seed = match seed {
            Some(s) => Some(s),
            None if !self.seeded => Some(self.seed),
            None => None,
        };
        self.seeded = true;
        Python::attach(|py| {
            let kwargs = PyDict::new(py);
            let set = |k: &str, v: Bound<'_, PyAny>| kwargs.set_item(k, v).map_err(self.error(py, "reset()"));
            if let Some(s) = seed {
                set("seed", s.into_bound_py_any(py).map_err(self.error(py, "reset()"))?)?;
            }
            if !options.is_empty() {
                let opts = self
                    .interp
                    .bridge
                    .bind(py)
                    .call_method1("options_from_json", (serde_json::to_string(options)?,))
                    .map_err(self.error(py, "reset() options"))?;
                set("options", opts)?;
            }
            let out = self
                .env
                .bind(py)
                .call_method(intern!(py, "reset"), (), Some(&kwargs))
                .map_err(self.error(py, "reset()"))?;
            let pair = out.cast::<PyTuple>().ok().filter(|t| t.len() == 2).ok_or_else(|| {
                Error::other(format!(
                    "gym env `{}`: reset() returned {}, expected (observation, info)",
                    self.spec.id,
                    out.get_type().name().map(|n| n.to_string()).unwrap_or_default()
                ))
            })?;
            self.write_obs(py, &pair.get_item(0).expect("2-tuple"), obs)?;
            self.info(py, &pair.get_item(1).expect("2-tuple"))
        })
    }

    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition> {
        if self.closed {
            return Err(self.closed_error());
        }
        Python::attach(|py| {
            let a = self.action(py, action)?;
            let out = self
                .env
                .bind(py)
                .call_method1(intern!(py, "step"), (a,))
                .map_err(self.error(py, "step()"))?;
            let t = out.cast::<PyTuple>().ok().filter(|t| t.len() == 5).ok_or_else(|| {
                Error::other(format!(
                    "gym env `{}`: step() returned {}, expected (observation, reward, terminated, truncated, info)",
                    self.spec.id,
                    out.repr().map(|r| r.to_string()).unwrap_or_default()
                ))
            })?;
            let item = |i: usize| t.get_item(i).expect("5-tuple");
            self.write_obs(py, &item(0), obs)?;
            let reward: f64 = item(1).extract().map_err(|e| {
                Error::InvalidValue(format!("gym env `{}`: the reward is not a number: {e}", self.spec.id))
            })?;
            let flag = |i: usize, name: &str| {
                item(i).is_truthy().map_err(|e| {
                    Error::InvalidValue(format!("gym env `{}`: `{name}` is not a bool: {e}", self.spec.id))
                })
            };
            Ok(Transition {
                reward,
                terminated: flag(2, "terminated")?,
                truncated: flag(3, "truncated")?,
                info: self.info(py, &item(4))?,
            })
        })
    }

    fn render(&mut self, mut frame: TensorViewMut<'_>) -> Result<()> {
        if self.closed {
            return Err(self.closed_error());
        }
        let Some([h, w]) = self.spec.render_size else {
            return Err(Error::Unsupported(format!(
                "gym env `{}` was made with render = false",
                self.spec.id
            )));
        };
        Python::attach(|py| {
            let f = self
                .env
                .bind(py)
                .call_method0(intern!(py, "render"))
                .map_err(self.error(py, "render()"))?;
            if frame.dtype() != DType::U8 || frame.shape() != [h, w, 3] {
                return Err(Error::Shape(format!(
                    "render buffer {} {:?}; gym env `{}` renders u8 [{h}, {w}, 3]",
                    frame.dtype(),
                    frame.shape(),
                    self.spec.id
                )));
            }
            if frame_size(&f) != Some([h, w]) {
                return Err(Error::Shape(format!(
                    "gym env `{}`: render() gave {}, expected a uint8 array of shape ({h}, {w}, 3)",
                    self.spec.id,
                    f.repr().map(|r| r.to_string()).unwrap_or_default()
                )));
            }
            let np = self.interp.ascontiguousarray.bind(py);
            copy_array(np, &f, "uint8", frame.as_u8_mut().expect("u8 frame"), &|| {
                format!("gym env `{}` frame", self.spec.id)
            })
        })
    }

    fn close(&mut self) -> Result<()> {
        if self.closed {
            return Ok(());
        }
        self.closed = true;
        Python::attach(|py| {
            self.interp
                .bridge
                .bind(py)
                .call_method1(intern!(py, "close"), (self.env.bind(py),))
                .map(|_| ())
                .map_err(self.error(py, "close()"))
        })
    }
}

impl Drop for GymEnv {
    fn drop(&mut self) {
        if !self.closed {
            self.closed = true;
            let _ = Python::try_attach(|py| {
                self.interp
                    .bridge
                    .bind(py)
                    .call_method1("close", (self.env.bind(py),))
                    .map(|_| ())
            });
        }
    }
}

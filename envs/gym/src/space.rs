//! Gymnasium spaces as wmrun spaces, and the layouts that move values between the two.
//!
//! The Python side (`describe()` in `bridge.py`) describes a gymnasium space as JSON
//! ([`PySpace`]); [`observation_layout`] and [`action_layout`] turn that into a wmrun
//! [`Space`] plus a [`Layout`] saying how values cross:
//!
//! | gymnasium | wmrun | values |
//! | --- | --- | --- |
//! | `Box` of `uint8` (or `bool`) | `Box` `u8` | copied |
//! | `Box` of `float16/32/64` | `Box` `f32` | cast to `f32`; bounds rounded to `f32` |
//! | `Box` of any other integer type | `Box` `i64` | cast to `i64` |
//! | `Discrete(n, start)` | `Discrete { n, start }` | the same integer |
//! | `MultiDiscrete(nvec, start)` | `MultiDiscrete` over `nvec` flattened | observations shifted by `-start`, actions by `+start` |
//! | `Dict`, `Tuple` of the above (nested too) | `Box` `f32 [N]` | flattened, observations only |
//!
//! **Flattening layout** (the same as `gymnasium.spaces.flatten` on a `Dict` built from a plain
//! dict): a `Dict`'s entries in **sorted key order**, a `Tuple`'s in order, each entry
//! flattened and concatenated; a `Box` entry contributes its elements row-major (cast to
//! `f32`, with its bounds), a `Discrete(n)` entry a one-hot vector of `n` values, a
//! `MultiDiscrete` entry one one-hot vector per element, concatenated. One-hot values have
//! bounds `[0, 1]`. The env's `EnvSpec::metadata["observation_layout"]` lists every entry
//! with its offset and length. Any other space (`MultiBinary`, `Text`, `Graph`, `Sequence`,
//! ...) is an error that names it.

use serde::Deserialize;
use serde_json::json;
use wm_core::space::Bounds;
use wm_core::{BoxSpace, DType, Error, Json, Result, Space};

/// A gymnasium space as `bridge.py`'s `describe()` writes it.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PySpace {
    /// `gymnasium.spaces.Box`.
    Box {
        /// Shape of a value.
        shape: Vec<usize>,
        /// numpy dtype name (`float32`, `uint8`, ...).
        dtype: String,
        /// Lower bounds, one per element (row-major).
        low: Vec<Num>,
        /// Upper bounds, one per element (row-major).
        high: Vec<Num>,
    },
    /// `gymnasium.spaces.Discrete`.
    Discrete {
        /// Number of values.
        n: u64,
        /// Smallest value.
        start: i64,
    },
    /// `gymnasium.spaces.MultiDiscrete`.
    MultiDiscrete {
        /// Shape of `nvec` (usually one dimension).
        shape: Vec<usize>,
        /// numpy dtype name of values.
        dtype: String,
        /// Number of values of each element, row-major.
        nvec: Vec<u64>,
        /// Smallest value of each element, row-major.
        start: Vec<i64>,
    },
    /// `gymnasium.spaces.Dict`, entries in sorted key order.
    Dict {
        /// The keys, sorted.
        keys: Vec<String>,
        /// The entries' spaces, in the order of `keys`.
        items: Vec<PySpace>,
    },
    /// `gymnasium.spaces.Tuple`.
    Tuple {
        /// The entries' spaces.
        items: Vec<PySpace>,
    },
}

/// A bound as JSON carries it: a number, or `"inf"` / `"-inf"`.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum Num {
    /// A finite number.
    F(f64),
    /// `"inf"` or `"-inf"`.
    S(InfName),
}

/// The names of the infinities.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
pub enum InfName {
    /// Positive infinity.
    #[serde(rename = "inf")]
    Inf,
    /// Negative infinity.
    #[serde(rename = "-inf")]
    NegInf,
}

impl Num {
    /// The value as an `f64`.
    pub fn value(self) -> f64 {
        match self {
            Num::F(v) => v,
            Num::S(InfName::Inf) => f64::INFINITY,
            Num::S(InfName::NegInf) => f64::NEG_INFINITY,
        }
    }
}

/// How values of one space cross between numpy and wmrun tensors.
#[derive(Clone, Debug, PartialEq)]
pub enum Layout {
    /// A box: numpy arrays of `py_dtype` and `shape`, host tensors of `host`.
    Box {
        /// The host dtype.
        host: DType,
        /// The numpy dtype name on the Python side.
        py_dtype: String,
        /// The shape.
        shape: Vec<usize>,
    },
    /// A Python integer, an `i64` scalar on the host.
    Discrete,
    /// An integer array; the host sees `value - start`, flattened to one dimension.
    MultiDiscrete {
        /// The numpy shape of `nvec`.
        shape: Vec<usize>,
        /// The numpy dtype name.
        py_dtype: String,
        /// Per-element offsets.
        start: Vec<i64>,
    },
    /// A `Dict` or `Tuple` flattened into an `f32` vector of `len` values (observations only).
    Flat {
        /// The space, walked to flatten each value.
        space: PySpace,
        /// Number of flattened values.
        len: usize,
    },
}

fn host_dtype(dtype: &str) -> Option<DType> {
    match dtype {
        "uint8" | "bool" => Some(DType::U8),
        "float16" | "float32" | "float64" => Some(DType::F32),
        "int8" | "int16" | "int32" | "int64" | "uint16" | "uint32" | "uint64" => Some(DType::I64),
        _ => None,
    }
}

/// Rounds a bound to the value the host dtype can hold, so that every value cast to that dtype
/// stays within it (rounding to nearest is monotonic).
fn host_bound(v: f64, dtype: DType) -> f64 {
    match dtype {
        DType::F32 => v as f32 as f64,
        DType::U8 => v.clamp(0.0, 255.0),
        DType::I64 => v.clamp(i64::MIN as f64, i64::MAX as f64),
    }
}

fn bounds(values: Vec<f64>) -> Bounds {
    match values.first() {
        Some(&first) if values.iter().all(|v| v.to_bits() == first.to_bits()) => Bounds::Scalar(first),
        _ => Bounds::PerElement(values),
    }
}

fn box_space(shape: &[usize], dtype: &str, low: &[Num], high: &[Num], what: &str) -> Result<(Space, DType)> {
    let host = host_dtype(dtype).ok_or_else(|| {
        Error::Unsupported(format!(
            "{what}: a Box of dtype {dtype} is not supported (the bridge takes unsigned bytes, bools, floats and integers)"
        ))
    })?;
    let n: usize = shape.iter().product();
    if low.len() != n || high.len() != n {
        return Err(Error::Shape(format!(
            "{what}: Box of shape {shape:?} described with {} low and {} high bounds",
            low.len(),
            high.len()
        )));
    }
    let (mut lo, mut hi): (Vec<f64>, Vec<f64>) = low
        .iter()
        .zip(high)
        .map(|(l, h)| (host_bound(l.value(), host), host_bound(h.value(), host)))
        .unzip();
    if dtype == "bool" {
        lo.iter_mut().for_each(|v| *v = v.max(0.0));
        hi.iter_mut().for_each(|v| *v = v.min(1.0));
    }
    Ok((
        Space::Box(BoxSpace {
            shape: shape.to_vec(),
            dtype: host,
            low: bounds(lo),
            high: bounds(hi),
        }),
        host,
    ))
}

fn multi_discrete(nvec: &[u64], start: &[i64], what: &str) -> Result<Space> {
    if nvec.len() != start.len() {
        return Err(Error::Shape(format!(
            "{what}: MultiDiscrete with {} nvec entries and {} starts",
            nvec.len(),
            start.len()
        )));
    }
    Ok(Space::MultiDiscrete { nvec: nvec.to_vec() })
}

/// The wmrun observation space for a gymnasium one, and how observations cross.
pub fn observation_layout(space: &PySpace) -> Result<(Space, Layout)> {
    let what = "observation space";
    match space {
        PySpace::Box {
            shape,
            dtype,
            low,
            high,
        } => {
            let (s, host) = box_space(shape, dtype, low, high, what)?;
            Ok((
                s,
                Layout::Box {
                    host,
                    py_dtype: dtype.clone(),
                    shape: shape.clone(),
                },
            ))
        }
        PySpace::Discrete { n, start } => Ok((Space::Discrete { n: *n, start: *start }, Layout::Discrete)),
        PySpace::MultiDiscrete {
            shape,
            dtype,
            nvec,
            start,
        } => Ok((
            multi_discrete(nvec, start, what)?,
            Layout::MultiDiscrete {
                shape: shape.clone(),
                py_dtype: dtype.clone(),
                start: start.clone(),
            },
        )),
        PySpace::Dict { .. } | PySpace::Tuple { .. } => {
            let mut low = Vec::new();
            let mut high = Vec::new();
            flat_bounds(space, &mut low, &mut high)?;
            let len = low.len();
            if len == 0 {
                return Err(Error::Shape(format!("{what}: a Dict or Tuple with no values")));
            }
            Ok((
                Space::box_per_element(&[len], DType::F32, low, high),
                Layout::Flat {
                    space: space.clone(),
                    len,
                },
            ))
        }
    }
}

/// Appends the flattened bounds of `space` (see the module docs for the layout).
fn flat_bounds(space: &PySpace, low: &mut Vec<f64>, high: &mut Vec<f64>) -> Result<()> {
    match space {
        PySpace::Box {
            shape,
            dtype,
            low: l,
            high: h,
        } => {
            if host_dtype(dtype).is_none() {
                return Err(Error::Unsupported(format!(
                    "observation space: a Box of dtype {dtype} inside a Dict or Tuple is not supported"
                )));
            }
            let n: usize = shape.iter().product();
            if l.len() != n || h.len() != n {
                return Err(Error::Shape(format!(
                    "observation space: Box of shape {shape:?} described with {} low and {} high bounds",
                    l.len(),
                    h.len()
                )));
            }
            low.extend(l.iter().map(|v| host_bound(v.value(), DType::F32)));
            high.extend(h.iter().map(|v| host_bound(v.value(), DType::F32)));
        }
        PySpace::Discrete { n, .. } => {
            low.extend(std::iter::repeat_n(0.0, *n as usize));
            high.extend(std::iter::repeat_n(1.0, *n as usize));
        }
        PySpace::MultiDiscrete { nvec, .. } => {
            let total: u64 = nvec.iter().sum();
            low.extend(std::iter::repeat_n(0.0, total as usize));
            high.extend(std::iter::repeat_n(1.0, total as usize));
        }
        PySpace::Dict { items, .. } | PySpace::Tuple { items } => {
            for item in items {
                flat_bounds(item, low, high)?;
            }
        }
    }
    Ok(())
}

/// The flattened layout as JSON: one `{"path", "kind", "offset", "len"}` object per leaf, in
/// order (`path` joins Dict keys and Tuple indices with `.`).
pub fn flat_layout_json(space: &PySpace) -> Json {
    fn walk(space: &PySpace, path: &str, offset: &mut usize, out: &mut Vec<Json>) {
        let mut leaf = |kind: &str, len: usize, out: &mut Vec<Json>| {
            out.push(json!({"path": path, "kind": kind, "offset": *offset, "len": len}));
            *offset += len;
        };
        match space {
            PySpace::Box { shape, .. } => leaf("box", shape.iter().product(), out),
            PySpace::Discrete { n, .. } => leaf("one_hot", *n as usize, out),
            PySpace::MultiDiscrete { nvec, .. } => leaf("one_hots", nvec.iter().sum::<u64>() as usize, out),
            PySpace::Dict { keys, items } => {
                for (k, item) in keys.iter().zip(items) {
                    let p = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    walk(item, &p, offset, out);
                }
            }
            PySpace::Tuple { items } => {
                for (i, item) in items.iter().enumerate() {
                    let p = if path.is_empty() {
                        i.to_string()
                    } else {
                        format!("{path}.{i}")
                    };
                    walk(item, &p, offset, out);
                }
            }
        }
    }
    let mut out = Vec::new();
    walk(space, "", &mut 0, &mut out);
    Json::Array(out)
}

/// The wmrun action space for a gymnasium one, and how actions cross.
pub fn action_layout(space: &PySpace) -> Result<(Space, Layout)> {
    match space {
        PySpace::Dict { .. } | PySpace::Tuple { .. } => Err(Error::Unsupported(
            "action space: Dict and Tuple action spaces are not supported (only observations are flattened); \
             wrap the env in a gymnasium wrapper that exposes a Box, Discrete or MultiDiscrete action space"
                .into(),
        )),
        PySpace::Box {
            shape,
            dtype,
            low,
            high,
        } => {
            let (s, host) = box_space(shape, dtype, low, high, "action space")?;
            Ok((
                s,
                Layout::Box {
                    host,
                    py_dtype: dtype.clone(),
                    shape: shape.clone(),
                },
            ))
        }
        PySpace::Discrete { n, start } => Ok((Space::Discrete { n: *n, start: *start }, Layout::Discrete)),
        PySpace::MultiDiscrete {
            shape,
            dtype,
            nvec,
            start,
        } => Ok((
            multi_discrete(nvec, start, "action space")?,
            Layout::MultiDiscrete {
                shape: shape.clone(),
                py_dtype: dtype.clone(),
                start: start.clone(),
            },
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> PySpace {
        serde_json::from_str(s).unwrap()
    }

    #[test]
    fn float64_boxes_become_f32_with_rounded_bounds() {
        let s = parse(r#"{"kind":"box","shape":[2],"dtype":"float64","low":["-inf",0.1],"high":[1.0,"inf"]}"#);
        let (space, layout) = observation_layout(&s).unwrap();
        let Space::Box(b) = &space else { panic!("{space:?}") };
        assert_eq!(b.dtype, DType::F32);
        assert_eq!(b.low, Bounds::PerElement(vec![f64::NEG_INFINITY, 0.1f32 as f64]));
        assert_eq!(b.high, Bounds::PerElement(vec![1.0, f64::INFINITY]));
        assert!(matches!(layout, Layout::Box { host: DType::F32, ref py_dtype, .. } if py_dtype == "float64"));
        space.validate().unwrap();
    }

    #[test]
    fn byte_and_integer_boxes() {
        let s = parse(r#"{"kind":"box","shape":[1,2],"dtype":"uint8","low":[0,0],"high":[255,255]}"#);
        let (space, _) = observation_layout(&s).unwrap();
        assert_eq!(space, Space::uniform_box(&[1, 2], DType::U8, 0.0, 255.0));
        let s = parse(r#"{"kind":"box","shape":[2],"dtype":"int32","low":[-3,-4],"high":[3,4]}"#);
        let (space, layout) = action_layout(&s).unwrap();
        assert_eq!(
            space,
            Space::box_per_element(&[2], DType::I64, vec![-3.0, -4.0], vec![3.0, 4.0])
        );
        assert!(matches!(layout, Layout::Box { host: DType::I64, .. }));
        let s = parse(r#"{"kind":"box","shape":[1],"dtype":"complex64","low":[0],"high":[1]}"#);
        let e = observation_layout(&s).unwrap_err().to_string();
        assert!(e.contains("complex64"), "{e}");
    }

    #[test]
    fn discrete_keeps_its_start() {
        let s = parse(r#"{"kind":"discrete","n":5,"start":-2}"#);
        assert_eq!(
            action_layout(&s).unwrap(),
            (Space::Discrete { n: 5, start: -2 }, Layout::Discrete)
        );
    }

    #[test]
    fn multi_discrete_is_flattened() {
        let s = parse(r#"{"kind":"multi_discrete","shape":[2,2],"dtype":"int64","nvec":[2,3,4,5],"start":[0,1,0,0]}"#);
        let (space, layout) = action_layout(&s).unwrap();
        assert_eq!(space, Space::MultiDiscrete { nvec: vec![2, 3, 4, 5] });
        assert!(matches!(layout, Layout::MultiDiscrete { ref start, .. } if start == &[0, 1, 0, 0]));
    }

    #[test]
    fn dict_and_tuple_flatten_in_documented_order() {
        let s = parse(
            r#"{"kind":"dict","keys":["a","b"],"items":[
                {"kind":"discrete","n":3,"start":0},
                {"kind":"tuple","items":[
                    {"kind":"box","shape":[2],"dtype":"float32","low":[-1,-2],"high":[1,2]},
                    {"kind":"multi_discrete","shape":[2],"dtype":"int64","nvec":[2,2],"start":[0,0]}
                ]}
            ]}"#,
        );
        let (space, layout) = observation_layout(&s).unwrap();
        assert_eq!(
            space,
            Space::box_per_element(
                &[9],
                DType::F32,
                vec![0.0, 0.0, 0.0, -1.0, -2.0, 0.0, 0.0, 0.0, 0.0],
                vec![1.0, 1.0, 1.0, 1.0, 2.0, 1.0, 1.0, 1.0, 1.0]
            )
        );
        assert!(matches!(layout, Layout::Flat { len: 9, .. }));
        let l = flat_layout_json(&s);
        assert_eq!(
            l,
            json!([
                {"path": "a", "kind": "one_hot", "offset": 0, "len": 3},
                {"path": "b.0", "kind": "box", "offset": 3, "len": 2},
                {"path": "b.1", "kind": "one_hots", "offset": 5, "len": 4},
            ])
        );
        let e = action_layout(&s).unwrap_err().to_string();
        assert!(e.contains("Dict and Tuple action spaces"), "{e}");
    }
}

//! Parameters with seeded initialisation, a global-norm-clipped Adam(W), and atomic
//! safetensors checkpoints that hold the weights and the optimiser state.
//!
//! candle's own initialisers draw from an unseeded generator on the CPU, so every parameter
//! here is drawn from a ChaCha8 generator seeded by the caller, in name order: the same seed
//! gives the same network, bit for bit.

use candle_core::{DType, Device, Tensor, Var, backprop::GradStore};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use wm_core::{Error, Result};
use wm_nn::{AdamWConfig, Backend};

/// Converts a candle error into a wmrun error.
pub fn ce(e: candle_core::Error) -> Error {
    Error::other(format!("candle: {e}"))
}

/// Named parameters, kept in name order.
#[derive(Default)]
pub struct Params {
    vars: BTreeMap<String, Var>,
}

impl Params {
    /// Adds a parameter of `shape` drawn uniformly from `[-bound, bound]`.
    pub fn uniform(&mut self, rng: &mut ChaCha8Rng, name: &str, shape: &[usize], bound: f64) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n)
            .map(|_| ((rng.random::<f64>() * 2.0 - 1.0) * bound) as f32)
            .collect();
        let t = Tensor::from_vec(data, shape, &Device::Cpu).map_err(ce)?;
        let v = Var::from_tensor(&t).map_err(ce)?;
        let out = v.as_tensor().clone();
        if self.vars.insert(name.to_string(), v).is_some() {
            return Err(Error::other(format!("parameter {name} defined twice")));
        }
        Ok(out)
    }

    /// Adds a parameter filled with `value`.
    pub fn constant(&mut self, name: &str, shape: &[usize], value: f32) -> Result<Tensor> {
        let t = Tensor::full(value, shape, &Device::Cpu).map_err(ce)?;
        let v = Var::from_tensor(&t).map_err(ce)?;
        let out = v.as_tensor().clone();
        self.vars.insert(name.to_string(), v);
        Ok(out)
    }

    /// `(name, var)` in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&String, &Var)> {
        self.vars.iter()
    }

    /// Number of scalar parameters.
    pub fn count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// Only the parameters whose name starts with `prefix`.
    pub fn with_prefix(&self, prefix: &str) -> Vec<(String, Var)> {
        self.vars
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }
}

/// Adam with decoupled weight decay (AdamW) and optional global grad-norm clipping.
pub struct Adam {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
    /// Learning rate.
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
    clip: Option<f64>,
    backend: Backend,
}

impl Adam {
    /// An optimiser over `vars`, updating them with `backend`'s kernels (fast: in place, one
    /// pass; candle: tensor ops).
    pub fn new(
        vars: Vec<(String, Var)>,
        lr: f64,
        weight_decay: f64,
        clip: Option<f64>,
        backend: Backend,
    ) -> Result<Self> {
        let zeros = |v: &Var| Tensor::zeros(v.shape(), DType::F32, &Device::Cpu).map_err(ce);
        let m = vars.iter().map(|(_, v)| zeros(v)).collect::<Result<_>>()?;
        let v2 = vars.iter().map(|(_, v)| zeros(v)).collect::<Result<_>>()?;
        Ok(Adam {
            vars,
            m,
            v: v2,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            clip,
            backend,
        })
    }

    /// One update from `grads`; returns the global gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore) -> Result<f64> {
        let params: Vec<&Tensor> = self.vars.iter().map(|(_, v)| v.as_tensor()).collect();
        let gs: Vec<Option<&Tensor>> = params.iter().map(|p| grads.get(p)).collect();
        let norm = wm_nn::grad_norm(&gs, self.backend).map_err(ce)?;
        if !norm.is_finite() {
            return Err(Error::InvalidValue(format!(
                "gradient norm is {norm}; the update was skipped"
            )));
        }
        let scale = match self.clip {
            Some(c) if norm > c => c / norm,
            _ => 1.0,
        };
        self.step += 1;
        let cfg = AdamWConfig {
            lr: self.lr,
            beta1: self.beta1,
            beta2: self.beta2,
            eps: self.eps,
            weight_decay: self.weight_decay,
        };
        wm_nn::adamw_update(
            &params,
            &gs,
            &mut self.m,
            &mut self.v,
            self.step,
            scale,
            &cfg,
            self.backend,
        )
        .map_err(ce)?;
        Ok(norm)
    }

    /// Updates taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    fn state_tensors(&self, prefix: &str, out: &mut HashMap<String, Tensor>) -> Result<()> {
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("{prefix}.m.{name}"), self.m[i].clone());
            out.insert(format!("{prefix}.v.{name}"), self.v[i].clone());
        }
        let step = Tensor::from_vec(vec![self.step as f32], 1, &Device::Cpu).map_err(ce)?;
        out.insert(format!("{prefix}.step"), step);
        Ok(())
    }
}

/// Writes parameters and optimiser states to `path` as safetensors, atomically.
pub fn save(path: &Path, params: &Params, optimisers: &[(&str, &Adam)], meta: &[(&str, f32)]) -> Result<()> {
    let mut map: HashMap<String, Tensor> = HashMap::new();
    for (name, var) in params.iter() {
        map.insert(format!("param.{name}"), var.as_tensor().clone());
    }
    for (prefix, opt) in optimisers {
        opt.state_tensors(&format!("opt.{prefix}"), &mut map)?;
    }
    for (k, v) in meta {
        map.insert(
            format!("meta.{k}"),
            Tensor::from_vec(vec![*v], 1, &Device::Cpu).map_err(ce)?,
        );
    }
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| Error::Io(format!("cannot create {}: {e}", dir.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        path.file_name().unwrap_or_default().to_string_lossy(),
        std::process::id()
    ));
    candle_core::safetensors::save(&map, &tmp)
        .map_err(|e| Error::Io(format!("cannot write {}: {e}", tmp.display())))?;
    wm_core::sync_file(&tmp)?;
    wm_core::persist(&tmp, path)
}

/// Loads what [`save`] wrote. Every tensor is checked (presence, shape, finiteness) before
/// anything is changed, so a corrupt or mismatched file leaves the model as it was.
pub fn load(path: &Path, params: &Params, optimisers: &mut [(&str, &mut Adam)], meta: &[(&str, f32)]) -> Result<()> {
    let bytes =
        std::fs::read(path).map_err(|e| Error::Io(format!("cannot read checkpoint {}: {e}", path.display())))?;
    let map = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| {
        Error::Io(format!(
            "{} is not a readable safetensors checkpoint ({e})",
            path.display()
        ))
    })?;
    let get = |k: &str, shape: &[usize]| -> Result<Tensor> {
        let t = map.get(k).ok_or_else(|| {
            Error::Shape(format!(
                "{} has no tensor `{k}`: it was saved by another model",
                path.display()
            ))
        })?;
        if t.dims() != shape {
            return Err(Error::Shape(format!(
                "{}: `{k}` has shape {:?}, this model needs {shape:?} (the checkpoint is for another configuration)",
                path.display(),
                t.dims()
            )));
        }
        t.to_dtype(DType::F32).map_err(ce)
    };
    for (k, want) in meta {
        let got = get(&format!("meta.{k}"), &[1])?.to_vec1::<f32>().map_err(ce)?[0];
        if got != *want {
            return Err(Error::Shape(format!(
                "{}: {k} is {got} in the checkpoint but {want} in this model",
                path.display()
            )));
        }
    }
    let mut new_params = Vec::new();
    for (name, var) in params.iter() {
        let t = get(&format!("param.{name}"), var.dims())?;
        let finite = t
            .abs()
            .map_err(ce)?
            .max_all()
            .map_err(ce)?
            .to_scalar::<f32>()
            .map_err(ce)?
            .is_finite();
        if !finite {
            return Err(Error::InvalidValue(format!(
                "{}: parameter {name} holds NaN or infinity",
                path.display()
            )));
        }
        new_params.push((var.clone(), t));
    }
    let mut new_opt = Vec::new();
    for (prefix, opt) in optimisers.iter() {
        let mut ms = Vec::new();
        let mut vs = Vec::new();
        for (name, var) in &opt.vars {
            ms.push(get(&format!("opt.{prefix}.m.{name}"), var.dims())?);
            vs.push(get(&format!("opt.{prefix}.v.{name}"), var.dims())?);
        }
        let step = get(&format!("opt.{prefix}.step"), &[1])?.to_vec1::<f32>().map_err(ce)?[0] as u64;
        new_opt.push((ms, vs, step));
    }
    for (var, t) in new_params {
        var.set(&t).map_err(ce)?;
    }
    for ((_, opt), (ms, vs, step)) in optimisers.iter_mut().zip(new_opt) {
        opt.m = ms;
        opt.v = vs;
        opt.step = step;
    }
    Ok(())
}

/// A seeded generator for initialisation.
pub fn init_rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0x5741_5645)
}

//! The networks and their optimiser: seeded parameters, fully connected and convolutional
//! actor-critics, and an Adam whose state is plain vectors (so a checkpoint holds it exactly).
//!
//! candle's CPU initialisers draw from an unseeded generator, so every parameter is drawn
//! here from the policy's ChaCha8 generator, in creation order: the same seed gives the same
//! network, bit for bit. Weights and biases use PyTorch's default `U(-1/sqrt(fan_in),
//! 1/sqrt(fan_in))`; the actor's output layer is scaled by 0.01 (CleanRL's choice, so the
//! first policy is close to its mean) and its bias starts at 0.

use crate::config::{Activation, PpoConfig};
use candle_core::{D, DType, Device, Tensor, Var, backprop::GradStore};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use wm_core::{Error, Result};

/// Converts a candle error into a wmrun error.
pub fn ce(e: candle_core::Error) -> Error {
    Error::other(format!("candle: {e}"))
}

/// Parameters in creation order, with their names (for checkpoints).
#[derive(Default)]
pub struct Params {
    /// `(name, variable)`.
    pub vars: Vec<(String, Var)>,
}

impl Params {
    fn add(&mut self, name: &str, shape: &[usize], data: Vec<f32>) -> Result<Tensor> {
        if self.vars.iter().any(|(n, _)| n == name) {
            return Err(Error::other(format!("parameter {name} defined twice")));
        }
        let t = Tensor::from_vec(data, shape, &Device::Cpu).map_err(ce)?;
        let v = Var::from_tensor(&t).map_err(ce)?;
        let out = v.as_tensor().clone();
        self.vars.push((name.to_string(), v));
        Ok(out)
    }

    /// A parameter drawn from `U(-bound, bound)`.
    pub fn uniform(&mut self, rng: &mut ChaCha8Rng, name: &str, shape: &[usize], bound: f64) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let data = (0..n)
            .map(|_| (rng.random_range(-1.0..1.0f64) * bound) as f32)
            .collect();
        self.add(name, shape, data)
    }

    /// A parameter filled with `value`.
    pub fn constant(&mut self, name: &str, shape: &[usize], value: f32) -> Result<Tensor> {
        self.add(name, shape, vec![value; shape.iter().product()])
    }

    /// Sets parameter `name` to `data` (of its shape), or an error naming a missing one.
    pub fn fill(&mut self, name: &str, data: Vec<f32>) -> Result<()> {
        let (_, var) = self
            .vars
            .iter()
            .find(|(n, _)| n == name)
            .ok_or_else(|| Error::other(format!("no parameter {name}")))?;
        let t = Tensor::from_vec(data, var.shape(), &Device::Cpu).map_err(ce)?;
        var.set(&t).map_err(ce)
    }

    /// Number of scalar parameters.
    pub fn count(&self) -> usize {
        self.vars.iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// Scalar parameters of the variables whose name starts with `prefix`.
    pub fn count_prefix(&self, prefix: &str) -> usize {
        self.vars
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, v)| v.elem_count())
            .sum()
    }
}

/// `y = x W^T + b`.
pub struct Linear {
    w: Tensor,
    b: Tensor,
}

impl Linear {
    /// `Linear(d_in, d_out)`, its weights scaled by `gain` (bias 0 when `gain` is not 1).
    pub fn new(p: &mut Params, rng: &mut ChaCha8Rng, name: &str, d_in: usize, d_out: usize, gain: f64) -> Result<Self> {
        let bound = 1.0 / (d_in as f64).sqrt();
        let w = p.uniform(rng, &format!("{name}.weight"), &[d_out, d_in], bound * gain)?;
        let b = if gain == 1.0 {
            p.uniform(rng, &format!("{name}.bias"), &[d_out], bound)?
        } else {
            p.constant(&format!("{name}.bias"), &[d_out], 0.0)?
        };
        Ok(Linear { w, b })
    }

    /// Applies the layer to `[B, d_in]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.matmul(&self.w.t().map_err(ce)?)
            .map_err(ce)?
            .broadcast_add(&self.b)
            .map_err(ce)
    }
}

fn activate(x: &Tensor, a: Activation) -> Result<Tensor> {
    match a {
        Activation::Relu => x.relu(),
        Activation::Tanh => x.tanh(),
    }
    .map_err(ce)
}

/// Hidden layers then an output layer.
pub struct Mlp {
    layers: Vec<Linear>,
    out: Linear,
    activation: Activation,
}

impl Mlp {
    /// `d_in -> hidden... -> d_out`.
    pub fn new(
        p: &mut Params,
        rng: &mut ChaCha8Rng,
        name: &str,
        d_in: usize,
        cfg: &PpoConfig,
        d_out: usize,
        out_gain: f64,
    ) -> Result<Self> {
        let mut layers = Vec::new();
        let mut d = d_in;
        for (i, &h) in cfg.hidden.iter().enumerate() {
            layers.push(Linear::new(p, rng, &format!("{name}.{i}"), d, h, 1.0)?);
            d = h;
        }
        let out = Linear::new(p, rng, &format!("{name}.out"), d, d_out, out_gain)?;
        Ok(Mlp {
            layers,
            out,
            activation: cfg.activation,
        })
    }

    /// Applies the network to `[B, d_in]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for l in &self.layers {
            h = activate(&l.forward(&h)?, self.activation)?;
        }
        self.out.forward(&h)
    }
}

/// A convolution with bias, no padding.
struct Conv {
    w: Tensor,
    b: Tensor,
    stride: usize,
}

/// The convolutional trunk of `ppo-pixels`: convolutions with ReLU, flattened, then the
/// fully connected `hidden` layers with the configured activation.
pub struct Cnn {
    convs: Vec<Conv>,
    kernels: wm_nn::Backend,
    layers: Vec<Linear>,
    activation: Activation,
    /// Width of the trunk's output.
    pub out_dim: usize,
}

impl Cnn {
    /// A trunk for `[H, W, C]` inputs.
    pub fn new(p: &mut Params, rng: &mut ChaCha8Rng, input: [usize; 3], cfg: &PpoConfig) -> Result<Self> {
        let [mut h, mut w, mut c] = input;
        if cfg.kernels == wm_nn::Backend::Fast {
            wm_nn::tune_allocator();
        }
        let mut convs = Vec::new();
        for (i, ((&co, &k), &s)) in cfg
            .conv_channels
            .iter()
            .zip(&cfg.conv_kernels)
            .zip(&cfg.conv_strides)
            .enumerate()
        {
            if h < k || w < k {
                return Err(Error::config(
                    "conv_kernels",
                    format!(
                        "convolution {i} (kernel {k}) does not fit its {h}x{w} input (the observation is {}x{}): \
                         use smaller conv_kernels / conv_strides, or fewer layers",
                        input[0], input[1]
                    ),
                ));
            }
            let bound = 1.0 / ((c * k * k) as f64).sqrt();
            let wt = p.uniform(rng, &format!("conv.{i}.weight"), &[co, c, k, k], bound)?;
            let b = p.uniform(rng, &format!("conv.{i}.bias"), &[co], bound)?;
            convs.push(Conv { w: wt, b, stride: s });
            h = (h - k) / s + 1;
            w = (w - k) / s + 1;
            c = co;
        }
        let mut d = h * w * c;
        let mut layers = Vec::new();
        for (i, &width) in cfg.hidden.iter().enumerate() {
            layers.push(Linear::new(p, rng, &format!("trunk.{i}"), d, width, 1.0)?);
            d = width;
        }
        Ok(Cnn {
            convs,
            kernels: cfg.kernels,
            layers,
            activation: cfg.activation,
            out_dim: d,
        })
    }

    /// Applies the trunk to `[B, H, W, C]` f32 inputs in `[0, 1]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.permute((0, 3, 1, 2)).map_err(ce)?.contiguous().map_err(ce)?;
        for c in &self.convs {
            h = wm_nn::conv2d(&h, &c.w, Some(&c.b), c.stride, 0, wm_nn::Act::Relu, self.kernels).map_err(ce)?;
        }
        let mut h = h.flatten_from(1).map_err(ce)?;
        for l in &self.layers {
            h = activate(&l.forward(&h)?, self.activation)?;
        }
        Ok(h)
    }
}

/// Adam with a global gradient-norm clip. Its moments live in plain vectors, updated in
/// place, so they are saved and restored exactly.
pub struct Adam {
    /// First moments, one vector per parameter (in [`Params`] order).
    pub m: Vec<Vec<f32>>,
    /// Second moments.
    pub v: Vec<Vec<f32>>,
    /// Updates taken.
    pub steps: u64,
    eps: f32,
}

impl Adam {
    /// Zero state for `params`.
    pub fn new(params: &Params, eps: f64) -> Self {
        let zeros = || params.vars.iter().map(|(_, v)| vec![0.0f32; v.elem_count()]).collect();
        Adam {
            m: zeros(),
            v: zeros(),
            steps: 0,
            eps: eps as f32,
        }
    }

    /// One update of `params` from `grads` at learning rate `lr`, after scaling the gradients
    /// so their global norm is at most `clip`. Returns the norm before clipping; a non-finite
    /// norm is an error and nothing is changed.
    pub fn step(&mut self, params: &Params, grads: &GradStore, lr: f64, clip: f64) -> Result<f64> {
        let mut gs = Vec::with_capacity(params.vars.len());
        let mut sq = 0.0f64;
        for (_, var) in &params.vars {
            let g = match grads.get(var.as_tensor()) {
                Some(g) => g.flatten_all().map_err(ce)?.to_vec1::<f32>().map_err(ce)?,
                None => vec![0.0; var.elem_count()],
            };
            sq += g.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>();
            gs.push(g);
        }
        let norm = sq.sqrt();
        if !norm.is_finite() {
            return Err(Error::other(format!(
                "PPO diverged: the policy's gradient norm is {norm}, so the update was not applied (the \
                 inputs and rewards it learns from are checked finite before this; look for a jump of \
                 policy/approx_kl in metrics.jsonl). Train again with a lower policy.learning_rate or \
                 with policy.target_kl set (e.g. 0.03); the run's checkpoints up to here are kept"
            )));
        }
        let scale = if norm > clip { (clip / norm) as f32 } else { 1.0 };
        self.steps += 1;
        let t = self.steps as i32;
        let (b1, b2) = (0.9f32, 0.999f32);
        let (bc1, bc2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        let step_size = lr as f32 / bc1;
        for (i, (_, var)) in params.vars.iter().enumerate() {
            let mut p = var.flatten_all().map_err(ce)?.to_vec1::<f32>().map_err(ce)?;
            let (m, v) = (&mut self.m[i], &mut self.v[i]);
            for j in 0..p.len() {
                let g = gs[i][j] * scale;
                m[j] = b1 * m[j] + (1.0 - b1) * g;
                v[j] = b2 * v[j] + (1.0 - b2) * g * g;
                p[j] -= step_size * m[j] / ((v[j] / bc2).sqrt() + self.eps);
            }
            let t = Tensor::from_vec(p, var.shape(), &Device::Cpu).map_err(ce)?;
            var.set(&t).map_err(ce)?;
        }
        Ok(norm)
    }
}

/// `[B, ...]` core tensor data as a candle `[B, d]` f32 tensor; `u8` data is scaled to `[0, 1]`.
pub fn flat_inputs(data: &wm_core::TensorView<'_>, rows: &[usize]) -> Result<Tensor> {
    let b = data.shape().first().copied().unwrap_or(0);
    let d = data.numel() / b.max(1);
    let mut out = Vec::with_capacity(rows.len() * d);
    match data.dtype() {
        wm_core::DType::F32 => {
            let s = data.as_f32().expect("f32");
            for &r in rows {
                out.extend_from_slice(&s[r * d..(r + 1) * d]);
            }
        }
        wm_core::DType::U8 => {
            let s = data.as_u8().expect("u8");
            for &r in rows {
                out.extend(s[r * d..(r + 1) * d].iter().map(|&x| x as f32 / 255.0));
            }
        }
        wm_core::DType::I64 => {
            let s = data.as_i64().expect("i64");
            for &r in rows {
                out.extend(s[r * d..(r + 1) * d].iter().map(|&x| x as f32));
            }
        }
    }
    if let Some(bad) = out.iter().position(|x| !x.is_finite()) {
        return Err(Error::InvalidValue(format!(
            "policy input element {bad} of the batch is {} (a NaN or infinite observation or feature)",
            out[bad]
        )));
    }
    Tensor::from_vec(out, (rows.len(), d), &Device::Cpu).map_err(ce)
}

/// Row-wise sum over the last axis of `[B, K]`, as `[B]`.
pub fn sum_last(x: &Tensor) -> Result<Tensor> {
    x.sum(D::Minus1).map_err(ce)
}

/// A candle tensor as f32 values.
pub fn to_vec(x: &Tensor) -> Result<Vec<f32>> {
    x.flatten_all()
        .map_err(ce)?
        .to_dtype(DType::F32)
        .map_err(ce)?
        .to_vec1::<f32>()
        .map_err(ce)
}

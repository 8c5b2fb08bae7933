//! # vae-mdnrnn
//!
//! The World Models world model (Ha & Schmidhuber 2018), as the paper (*Increasing Data
//! Efficiency of Driving Agent By World Model*) uses it, on candle:
//!
//! - **V**: a convolutional VAE over `u8 [H, W, C]` frames (H = W, e.g. 64 or 96; C = 3 for
//!   RGB, 1 for grayscale, or stacked frames): encoder 32-64-128-256 channels, kernel 4,
//!   stride 2, ReLU; mean and log-sigma heads of size `latent_dim` (32); a decoder that
//!   mirrors the encoder with transposed convolutions (World Models' own decoder uses kernels
//!   5-5-6-6 for 64 pixels; mirroring works for any size and is documented here as our
//!   choice). Loss: summed squared error plus KL with World Models' KL tolerance.
//! - **M**: an LSTM (`hidden` 256) over `[z_t, a_t]` with a `mixtures`-component diagonal
//!   Gaussian mixture head over `z_{t+1}` (shared weights across dimensions), trained with
//!   the exact mixture negative log-likelihood (log-sum-exp over components), plus a reward
//!   head (squared error) and a done head (logistic loss).
//!
//! **Recurrent state**: `[h, c, a_prev]`, `2 * hidden + A` values (`A` the action width,
//! one-hot for discrete actions). `predict(state, z_t, a_t)` runs the LSTM on `[z_t, a_t]`
//! and stores `a_t` as `a_prev`.
//!
//! **Features for the policy** (`features`): the LSTM is stepped from the state at `t` on the
//! input `[z_t, a_prev]`, i.e. conditioned on the previous action (the policy has not chosen
//! `a_t` yet; at the start of an episode `a_prev` is zero), giving the hidden state `h'_t`,
//! which has seen every frame of the episode up to `z_t`. From it:
//! - `"z_zhat"` (the paper's): `[z_t, ẑ_{t+1}]` (`2 * latent_dim` values), `ẑ_{t+1}` the
//!   **mixture mean** `Σ_k π_k μ_k` of the prediction from `h'_t`;
//! - `"z_h"` (World Models' controller input): `[z_t, h'_t]` (`latent_dim + hidden`), the
//!   memory that carries the car's motion, which one frame's `z` cannot;
//! - `"z_h_zhat"`: `[z_t, h'_t, ẑ_{t+1}]`;
//! - `"z_h_prev"` (World Models' exact loop): `[z_t, h_t]`, `h_t` the hidden state **in**
//!   the state at `t`, before the LSTM has seen `z_t` (it has seen every frame and action up
//!   to `z_{t-1}, a_{t-1}`; zeros at an episode's start). `features` does not step the LSTM,
//!   so a step of the env costs one LSTM step (`predict`), not two.
//!
//! Every parameter is drawn from a generator seeded by the run's seed, so the same seed
//! gives the same model; checkpoints are safetensors files holding the weights and both
//! Adam states, written atomically and checked in full before anything is loaded.
#![forbid(unsafe_code)]

pub mod model;
pub mod params;

use candle_core::{DType as CDType, Device, Tensor as CTensor};
use model::{Backend, Lstm, MdnHead, Vae};
use params::{Adam, Params, ce, init_rng};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use wm_core::batch::sequences;
use wm_core::plugin::{Factory, Json, parse_config, resolve_config};
use wm_core::space::standard_normal;
use wm_core::{
    DType, Error, Metrics, Mixture, Prediction, Result, Space, StaticPlugin, Tensor, TensorDict, TensorView,
    WorldModel, WorldModelContext, WorldModelSpec,
};

/// Configuration (TOML section `[world_model]`). Defaults follow World Models and the paper.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Size of the latent `z`. Default 32.
    pub latent_dim: usize,
    /// LSTM hidden size. Default 256.
    pub hidden: usize,
    /// Mixture components. Default 5.
    pub mixtures: usize,
    /// KL tolerance per latent dimension (World Models: 0.5). Default 0.5.
    pub kl_tolerance: f64,
    /// VAE learning rate (Adam). Default 1e-4.
    pub vae_lr: f64,
    /// LSTM learning rate (Adam). Default 1e-3.
    pub rnn_lr: f64,
    /// Frames per VAE update: a training batch's frames are covered in shuffled steps of
    /// this many. Default 32.
    pub vae_batch: usize,
    /// Global gradient-norm clip of both optimisers. Default 1.0.
    pub grad_clip: f64,
    /// Kernels for the convolutions, the LSTM and the optimisers: `"fast"` (`wm-nn`'s CPU
    /// kernels) or `"candle"` (plain candle ops). Same parameters and checkpoints either way.
    /// Default `"fast"`.
    pub kernels: Backend,
    /// What the policy sees (module docs): `"z_zhat"` (the paper's `[z, ẑ]`), `"z_h"`
    /// (`[z, h']`), `"z_h_zhat"` or `"z_h_prev"` (`[z, h]`, one LSTM step per env step).
    /// Default `"z_zhat"`.
    pub features: Features,
}

/// The policy features a [`VaeMdnRnn`] gives (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Features {
    /// `[z_t, ẑ_{t+1}]`, the paper's.
    ZZhat,
    /// `[z_t, h'_t]`, World Models' controller input after a step on `[z_t, a_prev]`.
    ZH,
    /// `[z_t, h'_t, ẑ_{t+1}]`.
    ZHZhat,
    /// `[z_t, h_t]`, `h_t` the state's hidden part before `z_t` (no LSTM step).
    ZHPrev,
}

impl Features {
    /// The number of feature values for a latent of `latent` and an LSTM of `hidden` units.
    pub fn dim(self, latent: usize, hidden: usize) -> usize {
        match self {
            Features::ZZhat => 2 * latent,
            Features::ZH | Features::ZHPrev => latent + hidden,
            Features::ZHZhat => 2 * latent + hidden,
        }
    }
}

impl Default for Config {
    fn default() -> Self {
        Config {
            latent_dim: 32,
            hidden: 256,
            mixtures: 5,
            kl_tolerance: 0.5,
            vae_lr: 1e-4,
            rnn_lr: 1e-3,
            vae_batch: 32,
            grad_clip: 1.0,
            kernels: Backend::Fast,
            features: Features::ZZhat,
        }
    }
}

/// The world model.
pub struct VaeMdnRnn {
    cfg: Config,
    obs_space: Space,
    action_space: Space,
    size: usize,
    channels: usize,
    /// Observations are `[C, S, S]` (channels first, as highway-env's Grayscale) rather
    /// than `[S, S, C]`.
    channels_first: bool,
    action_width: usize,
    params: Params,
    vae: Vae,
    lstm: Lstm,
    head: MdnHead,
    vae_opt: Adam,
    rnn_opt: Adam,
    seed: u64,
}

fn candle(t: &Tensor) -> Result<CTensor> {
    let shape = t.shape().to_vec();
    match t.view().data() {
        wm_core::tensor::DataRef::F32(v) => CTensor::from_slice(v, shape, &Device::Cpu).map_err(ce),
        wm_core::tensor::DataRef::U8(v) => CTensor::from_slice(v, shape, &Device::Cpu)
            .map_err(ce)?
            .to_dtype(CDType::F32)
            .map_err(ce),
        wm_core::tensor::DataRef::I64(v) => CTensor::from_slice(v, shape, &Device::Cpu)
            .map_err(ce)?
            .to_dtype(CDType::F32)
            .map_err(ce),
    }
}

fn to_core(t: &CTensor) -> Result<Tensor> {
    let shape = t.dims().to_vec();
    let v = t.flatten_all().map_err(ce)?.to_vec1::<f32>().map_err(ce)?;
    Tensor::from_f32(&shape, v)
}

impl VaeMdnRnn {
    /// A model for `context`'s spaces: observations `u8 [S, S, C]` (channels last) or
    /// `u8 [C, S, S]` (channels first; chosen when the first two sizes differ and the last
    /// two agree), actions a Box or Discrete.
    pub fn new(cfg: Config, context: &WorldModelContext) -> Result<Self> {
        let (size, channels, channels_first) = match &context.observation_space {
            Space::Box(b) if b.dtype == DType::U8 && b.shape.len() == 3 && b.shape[0] == b.shape[1] => {
                (b.shape[0], b.shape[2], false)
            }
            Space::Box(b) if b.dtype == DType::U8 && b.shape.len() == 3 && b.shape[1] == b.shape[2] => {
                (b.shape[1], b.shape[0], true)
            }
            other => {
                return Err(Error::Unsupported(format!(
                    "vae-mdnrnn needs square u8 image observations, [S, S, C] or [C, S, S], got {}; \
                     use `linear` for vector observations (for highway-env's Grayscale observation \
                     set `observation_shape` to a square, e.g. `[env.config.observation] \
                     observation_shape = [64, 64]`)",
                    serde_json::to_string(other).unwrap_or_default()
                )));
            }
        };
        let action_width = match &context.action_space {
            Space::Box(b) => b.shape.iter().product(),
            Space::Discrete { n, .. } => *n as usize,
            Space::MultiDiscrete { .. } => {
                return Err(Error::Unsupported(
                    "vae-mdnrnn supports Box and Discrete actions".into(),
                ));
            }
        };
        for (k, v) in [
            ("latent_dim", cfg.latent_dim),
            ("hidden", cfg.hidden),
            ("mixtures", cfg.mixtures),
            ("vae_batch", cfg.vae_batch),
        ] {
            if v == 0 {
                return Err(Error::config(k, "must be at least 1"));
            }
        }
        if cfg.kernels == Backend::Fast {
            wm_nn::tune_allocator();
        }
        let mut params = Params::default();
        let mut rng = init_rng(context.seed);
        let k = cfg.kernels;
        let vae = Vae::new(&mut params, &mut rng, channels, size, cfg.latent_dim, k)?;
        let lstm = Lstm::new(&mut params, &mut rng, cfg.latent_dim + action_width, cfg.hidden, k)?;
        let head = MdnHead::new(&mut params, &mut rng, cfg.hidden, cfg.mixtures, cfg.latent_dim, k)?;
        let clip = Some(cfg.grad_clip).filter(|c| *c > 0.0);
        let vae_opt = Adam::new(params.with_prefix("vae."), cfg.vae_lr, 0.0, clip, k)?;
        let rnn_opt = Adam::new(params.with_prefix("rnn."), cfg.rnn_lr, 0.0, clip, k)?;
        Ok(VaeMdnRnn {
            cfg,
            obs_space: context.observation_space.clone(),
            action_space: context.action_space.clone(),
            size,
            channels,
            channels_first,
            action_width,
            params,
            vae,
            lstm,
            head,
            vae_opt,
            rnn_opt,
            seed: context.seed,
        })
    }

    /// Number of trainable parameters.
    pub fn parameter_count(&self) -> usize {
        self.params.count()
    }

    /// The layout of one observation.
    fn frame_shape(&self) -> [usize; 3] {
        if self.channels_first {
            [self.channels, self.size, self.size]
        } else {
            [self.size, self.size, self.channels]
        }
    }

    /// `u8 [B, S, S, C]` (or `[B, C, S, S]`) to `f32 [B, C, S, S]` in [0, 1].
    fn frames(&self, obs: TensorView<'_>) -> Result<CTensor> {
        let want = self.frame_shape();
        let b = match obs.shape().split_first() {
            Some((&b, rest)) if rest == want => b,
            _ => {
                return Err(Error::Shape(format!(
                    "observations of shape {:?}, expected [B, {want:?}...]",
                    obs.shape()
                )));
            }
        };
        let px = obs
            .as_u8()
            .ok_or_else(|| Error::Shape(format!("observations must be u8, got {}", obs.dtype())))?;
        let [d1, d2, d3] = want;
        // One pass from u8 (channels last, unless the space is channels first) to f32 in
        // [0, 1], channels first: the same values as candle's `to_dtype`, `permute` and
        // `/ 255` (`v * (1 / 255) + 0`), without a strided pass and two temporaries.
        let scale = (1.0f64 / 255.0) as f32;
        let mut v = Vec::with_capacity(px.len());
        if self.channels_first {
            v.extend(px.iter().map(|&p| p as f32 * scale));
        } else {
            let (plane, c) = (d1 * d2, d3);
            for img in px.chunks_exact(plane * c) {
                for ch in 0..c {
                    v.extend(img[ch..].iter().step_by(c).map(|&p| p as f32 * scale));
                }
            }
        }
        let shape = if self.channels_first {
            (b, d1, d2, d3)
        } else {
            (b, d3, d1, d2)
        };
        CTensor::from_vec(v, shape, &Device::Cpu).map_err(ce)
    }

    /// Actions `[B, A...]` as `f32 [B, A]` (one-hot for discrete actions).
    fn actions(&self, a: TensorView<'_>) -> Result<CTensor> {
        let b = *a
            .shape()
            .first()
            .ok_or_else(|| Error::Shape("actions need a batch axis".into()))?;
        let v: Vec<f32> = match &self.action_space {
            Space::Box(_) => (0..a.numel()).map(|i| a.get_f64(i) as f32).collect(),
            Space::Discrete { n, start } => {
                let ids = a
                    .as_i64()
                    .ok_or_else(|| Error::Shape("discrete actions are i64".into()))?;
                let mut v = vec![0.0; b * *n as usize];
                for (r, &k) in ids.iter().enumerate() {
                    let j = k - start;
                    if j < 0 || j >= *n as i64 {
                        return Err(Error::InvalidValue(format!("action {k} outside Discrete({n})")));
                    }
                    v[r * *n as usize + j as usize] = 1.0;
                }
                v
            }
            Space::MultiDiscrete { .. } => unreachable!("refused at creation"),
        };
        if v.len() != b * self.action_width {
            return Err(Error::Shape(format!(
                "actions of shape {:?}, expected [B, {}]",
                a.shape(),
                self.action_width
            )));
        }
        CTensor::from_vec(v, (b, self.action_width), &Device::Cpu).map_err(ce)
    }

    fn split_state(&self, state: TensorView<'_>) -> Result<(CTensor, CTensor, CTensor)> {
        let h = self.cfg.hidden;
        let width = 2 * h + self.action_width;
        let b = match state.shape() {
            [b, w] if *w == width => *b,
            s => return Err(Error::Shape(format!("state of shape {s:?}, expected [B, {width}]"))),
        };
        let s = CTensor::from_slice(state.expect_f32("state")?, (b, width), &Device::Cpu).map_err(ce)?;
        Ok((
            s.narrow(1, 0, h).map_err(ce)?,
            s.narrow(1, h, h).map_err(ce)?,
            s.narrow(1, 2 * h, self.action_width).map_err(ce)?,
        ))
    }

    fn latents(&self, z: TensorView<'_>) -> Result<CTensor> {
        match z.shape() {
            [b, l] if *l == self.cfg.latent_dim => {
                CTensor::from_slice(z.expect_f32("latents")?, (*b, *l), &Device::Cpu).map_err(ce)
            }
            s => Err(Error::Shape(format!(
                "latents of shape {s:?}, expected [B, {}]",
                self.cfg.latent_dim
            ))),
        }
    }

    /// The VAE losses over `frames` (`[N, C, H, W]`): with `update`, one Adam step per
    /// `vae_batch` frames, in a shuffled order, covering every frame once; without, one pass
    /// over all of them. Returns the mean `(reconstruction, kl, grad norm)`.
    pub fn vae_step(&mut self, frames: &CTensor, rng: &mut ChaCha8Rng, update: bool) -> Result<(f64, f64, f64)> {
        let n = frames.dim(0).map_err(ce)?;
        let mut order: Vec<u32> = (0..n as u32).collect();
        if update {
            rand::seq::SliceRandom::shuffle(order.as_mut_slice(), rng);
        }
        let size = if update { self.cfg.vae_batch } else { n.max(1) };
        let (mut recon_sum, mut kl_sum, mut norm_sum, mut steps) = (0.0, 0.0, 0.0, 0usize);
        let s = |t: &CTensor| t.to_scalar::<f32>().map(|v| v as f64).map_err(ce);
        for part in order.chunks(size) {
            let take = part.len();
            let idx = CTensor::from_vec(part.to_vec(), take, &Device::Cpu).map_err(ce)?;
            let x = frames.index_select(&idx, 0).map_err(ce)?;
            let eps: Vec<f32> = (0..take * self.cfg.latent_dim)
                .map(|_| standard_normal(rng) as f32)
                .collect();
            let eps = CTensor::from_vec(eps, (take, self.cfg.latent_dim), &Device::Cpu).map_err(ce)?;
            let (loss, recon, kl) = self.vae.loss(&x, &eps, self.cfg.kl_tolerance)?;
            if update {
                norm_sum += self.vae_opt.step(&loss.backward().map_err(ce)?)?;
            }
            recon_sum += s(&recon)? * take as f64;
            kl_sum += s(&kl)? * take as f64;
            steps += 1;
        }
        let n = n.max(1) as f64;
        Ok((recon_sum / n, kl_sum / n, norm_sum / steps.max(1) as f64))
    }

    /// The LSTM losses on latent sequences `z [B, T+1, L]` with actions `[B, T, A]`, rewards
    /// and dones `[B, T]` (a done resets the state after its step), and with `update` one Adam
    /// step. Returns the metrics `train` reports.
    pub fn rnn_step(&mut self, z: &CTensor, a: &CTensor, r: &CTensor, d: &CTensor, update: bool) -> Result<Metrics> {
        let (b, t1, l) = z.dims3().map_err(ce)?;
        let t = t1 - 1;
        let x = CTensor::cat(&[&z.narrow(1, 0, t).map_err(ce)?, a], 2).map_err(ce)?;
        // A finished episode does not leak its memory into the next one.
        let keep = (1.0 - d).map_err(ce)?;
        let h = self.lstm.sequence(&x, &keep)?;
        let h = h.reshape((b * t, self.cfg.hidden)).map_err(ce)?;
        let target = z.narrow(1, 1, t).map_err(ce)?.reshape((b * t, l)).map_err(ce)?;
        let r = r.reshape(b * t).map_err(ce)?;
        let d = d.reshape(b * t).map_err(ce)?;
        // [nll per dimension, reward squared error, done logistic loss], each a mean.
        let losses = self.head.loss(&h, &target, &r, &d)?;
        let loss = losses.sum_all().map_err(ce)?;
        let v = losses.to_vec1::<f32>().map_err(ce)?;
        let mut m = Metrics::from([
            ("rnn/nll_per_dim".to_string(), v[0] as f64),
            ("rnn/reward_mse".to_string(), v[1] as f64),
            ("rnn/done_bce".to_string(), v[2] as f64),
        ]);
        if update {
            let norm = self.rnn_opt.step(&loss.backward().map_err(ce)?)?;
            m.insert("rnn/grad_norm".into(), norm);
        }
        Ok(m)
    }

    fn meta(&self) -> Vec<(&'static str, f32)> {
        vec![
            ("latent_dim", self.cfg.latent_dim as f32),
            ("hidden", self.cfg.hidden as f32),
            ("mixtures", self.cfg.mixtures as f32),
            ("size", self.size as f32),
            ("channels", self.channels as f32),
            ("action_width", self.action_width as f32),
        ]
    }
}

impl WorldModel for VaeMdnRnn {
    fn spec(&self) -> WorldModelSpec {
        WorldModelSpec {
            observation_space: self.obs_space.clone(),
            action_space: self.action_space.clone(),
            latent_dim: self.cfg.latent_dim,
            state_dim: 2 * self.cfg.hidden + self.action_width,
            num_mixtures: self.cfg.mixtures,
            feature_dim: self.cfg.features.dim(self.cfg.latent_dim, self.cfg.hidden),
        }
    }

    fn encode(&mut self, obs: TensorView<'_>) -> Result<Tensor> {
        let (mu, _) = self.vae.encode(&self.frames(obs)?)?;
        to_core(&mu)
    }

    fn decode(&mut self, z: TensorView<'_>) -> Result<Tensor> {
        let y = self.vae.decode(&self.latents(z)?)?;
        let y = if self.channels_first {
            y
        } else {
            y.permute((0, 2, 3, 1)).map_err(ce)?
        };
        let y = (y * 255.0).map_err(ce)?.round().map_err(ce)?;
        let y = y.clamp(0f32, 255f32).map_err(ce)?.to_dtype(CDType::U8).map_err(ce)?;
        let shape = y.dims().to_vec();
        Tensor::from_u8(&shape, y.flatten_all().map_err(ce)?.to_vec1::<u8>().map_err(ce)?)
    }

    fn initial_state(&mut self, batch: usize) -> Result<Tensor> {
        Ok(Tensor::zeros(
            DType::F32,
            &[batch, 2 * self.cfg.hidden + self.action_width],
        ))
    }

    fn predict(&mut self, state: TensorView<'_>, z: TensorView<'_>, action: TensorView<'_>) -> Result<Prediction> {
        let (h, c, _) = self.split_state(state)?;
        let z = self.latents(z)?;
        let a = self.actions(action)?;
        if z.dim(0).map_err(ce)? != h.dim(0).map_err(ce)? || a.dim(0).map_err(ce)? != h.dim(0).map_err(ce)? {
            return Err(Error::Shape(
                "state, latents and actions must have the same batch size".into(),
            ));
        }
        let x = CTensor::cat(&[&z, &a], 1).map_err(ce)?;
        let (h2, c2) = self.lstm.step(&x, &h, &c)?;
        let out = self.head.forward(&h2)?;
        let state = CTensor::cat(&[&h2, &c2, &a], 1).map_err(ce)?;
        let done = candle_nn::ops::sigmoid(&out.done_logit).map_err(ce)?;
        Ok(Prediction {
            state: to_core(&state)?,
            mixture: Mixture {
                weights: to_core(&out.log_pi.exp().map_err(ce)?)?,
                means: to_core(&out.mu)?,
                stds: to_core(&out.logsigma.exp().map_err(ce)?)?,
            },
            reward: out.reward.to_vec1::<f32>().map_err(ce)?,
            done: done.to_vec1::<f32>().map_err(ce)?,
        })
    }

    fn features(&mut self, z: TensorView<'_>, state: TensorView<'_>) -> Result<Tensor> {
        let (h, c, a_prev) = self.split_state(state)?;
        let zc = self.latents(z)?;
        if zc.dim(0).map_err(ce)? != h.dim(0).map_err(ce)? {
            return Err(Error::Shape("state and latents must have the same batch size".into()));
        }
        // `z_h_prev` reads the memory as it stands; the others step it on `[z_t, a_prev]`.
        let h2 = match self.cfg.features {
            Features::ZHPrev => h,
            _ => {
                let x = CTensor::cat(&[&zc, &a_prev], 1).map_err(ce)?;
                self.lstm.step(&x, &h, &c)?.0
            }
        };
        let zhat = || -> Result<CTensor> {
            let out = self.head.forward(&h2)?;
            let pi = out.log_pi.exp().map_err(ce)?.unsqueeze(2).map_err(ce)?;
            out.mu.broadcast_mul(&pi).map_err(ce)?.sum(1).map_err(ce)
        };
        let f = match self.cfg.features {
            Features::ZZhat => CTensor::cat(&[&zc, &zhat()?], 1),
            Features::ZH | Features::ZHPrev => CTensor::cat(&[&zc, &h2], 1),
            Features::ZHZhat => CTensor::cat(&[&zc, &h2, &zhat()?], 1),
        };
        to_core(&f.map_err(ce)?)
    }

    fn train(&mut self, batch: &TensorDict) -> Result<Metrics> {
        self.run(batch, true)
    }

    fn evaluate(&mut self, batch: &TensorDict) -> Result<Metrics> {
        self.run(batch, false)
    }

    /// The encoder (to the posterior mean), the LSTM and the mixture head, with the
    /// architecture and the exact step the host takes with them (docs/EXPORT.md); no
    /// decoder, no optimiser state.
    fn export(&self, path: &Path) -> Result<()> {
        let keep = |name: &str| {
            (name.starts_with("vae.enc") || name.starts_with("vae.mu.") || name.starts_with("rnn."))
                && !name.starts_with("vae.dec")
        };
        let tensors: Vec<(String, CTensor)> = self
            .params
            .iter()
            .filter(|(n, _)| keep(n))
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect();
        let action_encoding = match &self.action_space {
            Space::Discrete { n, start } => serde_json::json!({"type": "one_hot", "n": n, "start": start}),
            _ => serde_json::json!({"type": "raw", "width": self.action_width}),
        };
        let architecture = serde_json::json!({
            "observation_space": self.obs_space,
            "action_space": self.action_space,
            "frame": {
                "shape": self.frame_shape(),
                "channels_first": self.channels_first,
                "scale": 1.0 / 255.0,
            },
            "encoder": {
                "convolutions": ["vae.enc0", "vae.enc1", "vae.enc2", "vae.enc3"],
                "kernel": 4,
                "stride": 2,
                "activation": "relu",
                "mean": "vae.mu",
            },
            "latent_dim": self.cfg.latent_dim,
            "hidden": self.cfg.hidden,
            "lstm": {"w_ih": "rnn.lstm.w_ih", "w_hh": "rnn.lstm.w_hh", "bias": "rnn.lstm.bias", "gates": "ifgo"},
            "action_encoding": action_encoding,
            "head": {"layer": "rnn.head", "mixtures": self.cfg.mixtures},
            "features": self.cfg.features,
            "state": ["h", "c", "previous_action"],
        });
        let bytes = wm_nn::export::safetensors_bytes(&tensors, "vae-mdnrnn", &architecture.to_string())
            .map_err(|e| Error::other(format!("cannot export vae-mdnrnn: {e}")))?;
        wm_core::write_atomic(path, &bytes)
    }

    fn save(&self, path: &Path) -> Result<()> {
        params::save(
            path,
            &self.params,
            &[("vae", &self.vae_opt), ("rnn", &self.rnn_opt)],
            &self.meta(),
        )
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let meta = self.meta();
        params::load(
            path,
            &self.params,
            &mut [("vae", &mut self.vae_opt), ("rnn", &mut self.rnn_opt)],
            &meta,
        )
    }
}

impl VaeMdnRnn {
    /// Computes the losses of a sequence batch and, when `update`, takes one step of the
    /// parts the batch's phase selects.
    fn run(&mut self, batch: &TensorDict, update: bool) -> Result<Metrics> {
        let phase = sequences::phase(batch)?;
        let obs = batch.get(sequences::OBS)?;
        let actions = batch.get(sequences::ACTIONS)?;
        let (b, t1) = match obs.shape() {
            [b, t1, ..] if *t1 >= 2 => (*b, *t1),
            s => {
                return Err(Error::Shape(format!(
                    "obs of shape {s:?}, expected [B, T+1, ...] with T >= 1"
                )));
            }
        };
        let t = t1 - 1;
        let flat: Vec<usize> = std::iter::once(b * t1)
            .chain(obs.shape()[2..].iter().copied())
            .collect();
        let frames = self.frames(obs.clone().reshape(&flat)?.view())?;
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ (self.vae_opt_steps() << 1));
        let mut m = Metrics::new();
        if phase != sequences::PHASE_DYNAMICS {
            let (recon, kl, vnorm) = self.vae_step(&frames, &mut rng, update)?;
            m.insert("vae/reconstruction".into(), recon);
            m.insert("vae/kl".into(), kl);
            if update {
                m.insert("vae/grad_norm".into(), vnorm);
            }
        }
        if phase == sequences::PHASE_REPRESENTATION {
            return Ok(m);
        }
        // The LSTM trains on the (now updated) encoder's means, without gradients into V.
        let (mu, _) = self.vae.encode(&frames)?;
        let z = mu.detach().reshape((b, t1, self.cfg.latent_dim)).map_err(ce)?;
        let a_flat: Vec<usize> = std::iter::once(b * t)
            .chain(actions.shape()[2..].iter().copied())
            .collect();
        let a = self
            .actions(actions.clone().reshape(&a_flat)?.view())?
            .reshape((b, t, self.action_width))
            .map_err(ce)?;
        let r = candle(batch.get(sequences::REWARDS)?)?;
        let d = candle(batch.get(sequences::DONES)?)?;
        if r.dims() != [b, t] || d.dims() != [b, t] {
            return Err(Error::Shape(format!(
                "rewards {:?} and dones {:?}, expected [{b}, {t}]",
                r.dims(),
                d.dims()
            )));
        }
        m.extend(self.rnn_step(&z, &a, &r, &d, update)?);
        Ok(m)
    }

    fn vae_opt_steps(&self) -> u64 {
        self.vae_opt.steps()
    }
}

fn make(config: &Json, context: &WorldModelContext) -> Result<Box<dyn WorldModel>> {
    Ok(Box::new(VaeMdnRnn::new(parse_config(config)?, context)?))
}

/// The plugins of this crate: the `vae-mdnrnn` world model.
pub const PLUGINS: &[StaticPlugin] = &[StaticPlugin {
    name: "vae-mdnrnn",
    version: env!("CARGO_PKG_VERSION"),
    description: "World Models: conv VAE + LSTM with a Gaussian-mixture head (candle)",
    factory: Factory::WorldModel(make),
    resolve_config: resolve_config::<Config>,
}];

#[cfg(test)]
mod tests;

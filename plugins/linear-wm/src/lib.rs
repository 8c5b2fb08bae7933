//! # linear
//!
//! A linear-Gaussian world model for envs with small `f32` vector observations (such as
//! `reach`): the latent is the observation itself (`z = o`), and the next latent, the reward
//! and the done flag are linear in `x = [z, a, 1]` (a discrete action one-hot encoded),
//! fitted by ridge-regularised least squares on every transition seen so far (the sufficient
//! statistics `XᵀX` and `XᵀY` accumulate across `train` calls, so more data always helps).
//! The prediction is one Gaussian component whose per-dimension standard deviation is the
//! residual error of the fit.
//!
//! The recurrent state is the last action taken (`[B, A]`), so the policy features
//! `[z_t, ẑ_{t+1}]` predict the next latent as if the previous action were repeated.
//!
//! It exists to exercise the world-model interface end to end on cheap envs, and as a
//! baseline a learned model must beat; pixel envs need `vae-mdnrnn`.

// The least-squares code indexes several matrices with the same loop variables; index loops
// read closer to the maths than iterator chains there.
#![forbid(unsafe_code)]
#![allow(clippy::needless_range_loop)]

use serde::{Deserialize, Serialize};
use std::path::Path;
use wm_core::batch::sequences;
use wm_core::plugin::{Factory, Json, parse_config, resolve_config};
use wm_core::{
    DType, Error, Metrics, Mixture, Prediction, Result, Space, StaticPlugin, Tensor, TensorDict, TensorView,
    WorldModel, WorldModelContext, WorldModelSpec,
};

/// Configuration (TOML section `[world_model]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinearConfig {
    /// Ridge regularisation added to the diagonal of `XᵀX`. Default 1e-3.
    pub ridge: f64,
    /// Smallest predicted standard deviation. Default 1e-3.
    pub min_std: f64,
}

impl Default for LinearConfig {
    fn default() -> Self {
        LinearConfig {
            ridge: 1e-3,
            min_std: 1e-3,
        }
    }
}

/// The linear world model.
pub struct LinearWorldModel {
    cfg: LinearConfig,
    obs_space: Space,
    action_space: Space,
    l: usize,
    a: usize,
    /// `XᵀX`, `d x d` with `d = l + a + 1`.
    xtx: Vec<f64>,
    /// `XᵀY`, `d x (l + 2)`: next latent, reward, done.
    xty: Vec<f64>,
    /// Sum of squared residuals per output and the transition count.
    sse: Vec<f64>,
    count: f64,
    /// Weights `d x (l + 2)`.
    w: Vec<f64>,
}

#[derive(Serialize, Deserialize)]
struct Saved {
    format: String,
    l: usize,
    a: usize,
    xtx: Vec<f64>,
    xty: Vec<f64>,
    sse: Vec<f64>,
    count: f64,
    w: Vec<f64>,
}

const FORMAT: &str = "wmrun-linear-wm-v1";

/// Width of an action once flattened (one-hot for discrete spaces).
fn action_width(space: &Space) -> usize {
    match space {
        Space::Box(_) => space.numel(),
        Space::Discrete { n, .. } => *n as usize,
        Space::MultiDiscrete { nvec } => nvec.iter().map(|&k| k as usize).sum(),
    }
}

impl LinearWorldModel {
    /// A model for `context`'s spaces. The observations must be an `f32` box.
    pub fn new(cfg: LinearConfig, context: &WorldModelContext) -> Result<Self> {
        if context.observation_space.dtype() != DType::F32 {
            return Err(Error::Unsupported(format!(
                "the linear world model needs f32 vector observations, got {}; use a pixel world model (vae-mdnrnn) for images",
                context.observation_space.dtype()
            )));
        }
        if cfg.ridge < 0.0 || cfg.min_std <= 0.0 {
            return Err(Error::config("ridge", "ridge must be >= 0 and min_std > 0"));
        }
        let l = context.observation_space.numel();
        let a = action_width(&context.action_space);
        let d = l + a + 1;
        let outs = l + 2;
        // Start from the identity dynamics (z' = z), zero reward and done.
        let mut w = vec![0.0; d * outs];
        for i in 0..l {
            w[i * outs + i] = 1.0;
        }
        Ok(LinearWorldModel {
            cfg,
            obs_space: context.observation_space.clone(),
            action_space: context.action_space.clone(),
            l,
            a,
            xtx: vec![0.0; d * d],
            xty: vec![0.0; d * outs],
            sse: vec![0.0; outs],
            count: 0.0,
            w,
        })
    }

    fn d(&self) -> usize {
        self.l + self.a + 1
    }

    fn outs(&self) -> usize {
        self.l + 2
    }

    /// Flattens one action row (one-hot for discrete spaces).
    fn action_row(&self, a: TensorView<'_>, out: &mut Vec<f64>) -> Result<()> {
        match &self.action_space {
            Space::Box(_) => (0..a.numel()).for_each(|i| out.push(a.get_f64(i))),
            Space::Discrete { n, start } => {
                let k = a
                    .as_i64()
                    .ok_or_else(|| Error::Shape("discrete actions are i64".into()))?[0]
                    - start;
                (0..*n as i64).for_each(|j| out.push((j == k) as u8 as f64));
            }
            Space::MultiDiscrete { nvec } => {
                let v = a
                    .as_i64()
                    .ok_or_else(|| Error::Shape("multi-discrete actions are i64".into()))?;
                for (x, &k) in v.iter().zip(nvec) {
                    (0..k as i64).for_each(|j| out.push((j == *x) as u8 as f64));
                }
            }
        }
        Ok(())
    }

    fn rows(&self, what: &str, t: TensorView<'_>, width: usize) -> Result<usize> {
        match t.shape().split_first() {
            Some((&b, _)) if t.numel() == b * width => Ok(b),
            _ => Err(Error::Shape(format!(
                "{what} of shape {:?}, expected [B, {width}]",
                t.shape()
            ))),
        }
    }

    fn x_row(&self, z: &[f32], flat_action: &[f64]) -> Vec<f64> {
        let mut x: Vec<f64> = z.iter().map(|&v| v as f64).collect();
        x.extend_from_slice(flat_action);
        x.push(1.0);
        x
    }

    fn apply(&self, x: &[f64]) -> Vec<f64> {
        let outs = self.outs();
        (0..outs)
            .map(|o| x.iter().enumerate().map(|(i, xi)| xi * self.w[i * outs + o]).sum())
            .collect()
    }

    fn std(&self, o: usize) -> f64 {
        if self.count < 2.0 {
            1.0
        } else {
            (self.sse[o] / self.count).sqrt().max(self.cfg.min_std)
        }
    }

    /// Solves `(XᵀX + ridge I) W = XᵀY` by Cholesky factorisation.
    fn refit(&mut self) -> Result<()> {
        let (d, outs) = (self.d(), self.outs());
        let mut m = self.xtx.clone();
        for i in 0..d {
            m[i * d + i] += self.cfg.ridge.max(1e-9);
        }
        for j in 0..d {
            let mut s = m[j * d + j];
            for k in 0..j {
                s -= m[j * d + k] * m[j * d + k];
            }
            if s <= 0.0 {
                return Err(Error::other(
                    "least-squares system is not positive definite; raise `ridge`",
                ));
            }
            m[j * d + j] = s.sqrt();
            for i in j + 1..d {
                let mut s = m[i * d + j];
                for k in 0..j {
                    s -= m[i * d + k] * m[j * d + k];
                }
                m[i * d + j] = s / m[j * d + j];
            }
        }
        for o in 0..outs {
            let mut y: Vec<f64> = (0..d).map(|i| self.xty[i * outs + o]).collect();
            for i in 0..d {
                for k in 0..i {
                    y[i] -= m[i * d + k] * y[k];
                }
                y[i] /= m[i * d + i];
            }
            for i in (0..d).rev() {
                for k in i + 1..d {
                    y[i] -= m[k * d + i] * y[k];
                }
                y[i] /= m[i * d + i];
            }
            for i in 0..d {
                self.w[i * outs + o] = y[i];
            }
        }
        Ok(())
    }
}

impl LinearWorldModel {
    /// Accumulates (when `accumulate`) the least-squares statistics of a batch and refits;
    /// returns the latent error of the fit before this batch either way.
    fn fit(&mut self, batch: &TensorDict, accumulate: bool) -> Result<Metrics> {
        let obs = batch.get(sequences::OBS)?;
        let actions = batch.get(sequences::ACTIONS)?;
        let rewards = batch.get(sequences::REWARDS)?;
        let dones = batch.get(sequences::DONES)?;
        let (bsz, t) = match rewards.shape() {
            [b, t] => (*b, *t),
            s => {
                return Err(Error::Shape(format!("rewards of shape {s:?}, expected [B, T]")));
            }
        };
        if obs.numel() != bsz * (t + 1) * self.l {
            return Err(Error::Shape(format!(
                "obs of shape {:?}, expected [{bsz}, {}, {:?}]",
                obs.shape(),
                t + 1,
                self.obs_space.shape()
            )));
        }
        let o = obs.view().expect_f32("obs")?;
        let r = rewards.view().expect_f32("rewards")?;
        let dn = dones.view();
        let (l, d, outs) = (self.l, self.d(), self.outs());
        let mut sq_err = 0.0;
        let mut n = 0usize;
        for s in 0..bsz {
            let seq = actions.view().row(s)?;
            for k in 0..t {
                let base = (s * (t + 1) + k) * l;
                let mut flat = Vec::with_capacity(self.a);
                self.action_row(seq.row(k)?, &mut flat)?;
                let x = self.x_row(&o[base..base + l], &flat);
                let mut y: Vec<f64> = o[base + l..base + 2 * l].iter().map(|&v| v as f64).collect();
                y.push(r[s * t + k] as f64);
                y.push(dn.get_f64(s * t + k));
                let pred = self.apply(&x);
                for (q, (yq, pq)) in y.iter().zip(&pred).enumerate() {
                    let e = yq - pq;
                    if accumulate {
                        self.sse[q] += e * e;
                    }
                    if q < l {
                        sq_err += e * e;
                    }
                }
                n += 1;
                if !accumulate {
                    continue;
                }
                for i in 0..d {
                    for j in 0..d {
                        self.xtx[i * d + j] += x[i] * x[j];
                    }
                    for q in 0..outs {
                        self.xty[i * outs + q] += x[i] * y[q];
                    }
                }
                self.count += 1.0;
            }
        }
        if accumulate {
            self.refit()?;
        }
        Ok(Metrics::from([
            ("latent_mse_before_fit".to_string(), sq_err / (n.max(1) * l) as f64),
            ("transitions_seen".to_string(), self.count),
        ]))
    }
}

impl WorldModel for LinearWorldModel {
    fn spec(&self) -> WorldModelSpec {
        WorldModelSpec {
            observation_space: self.obs_space.clone(),
            action_space: self.action_space.clone(),
            latent_dim: self.l,
            state_dim: self.a,
            num_mixtures: 1,
            feature_dim: 2 * self.l,
        }
    }

    fn encode(&mut self, obs: TensorView<'_>) -> Result<Tensor> {
        let b = self.rows("observations", obs, self.l)?;
        Tensor::from_f32(&[b, self.l], obs.expect_f32("observations")?.to_vec())
    }

    fn decode(&mut self, z: TensorView<'_>) -> Result<Tensor> {
        let b = self.rows("latents", z, self.l)?;
        let mut shape = vec![b];
        shape.extend(self.obs_space.shape());
        Tensor::from_f32(&shape, z.expect_f32("latents")?.to_vec())
    }

    fn initial_state(&mut self, batch: usize) -> Result<Tensor> {
        Ok(Tensor::zeros(DType::F32, &[batch, self.a]))
    }

    fn predict(&mut self, state: TensorView<'_>, z: TensorView<'_>, action: TensorView<'_>) -> Result<Prediction> {
        let b = self.rows("latents", z, self.l)?;
        let bs = self.rows("state", state, self.a)?;
        if bs != b || action.shape().first() != Some(&b) {
            return Err(Error::Shape(format!(
                "batch sizes differ: latents {b}, state {bs}, actions {:?}",
                action.shape()
            )));
        }
        let zs = z.expect_f32("latents")?;
        let l = self.l;
        let (mut means, mut stds, mut reward, mut done, mut next_state) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in 0..b {
            let mut flat = Vec::with_capacity(self.a);
            self.action_row(action.row(r)?, &mut flat)?;
            let y = self.apply(&self.x_row(&zs[r * l..(r + 1) * l], &flat));
            means.extend(y[..l].iter().map(|&v| v as f32));
            stds.extend((0..l).map(|o| self.std(o) as f32));
            reward.push(y[l] as f32);
            done.push(y[l + 1].clamp(0.0, 1.0) as f32);
            next_state.extend(flat.iter().map(|&v| v as f32));
        }
        Ok(Prediction {
            state: Tensor::from_f32(&[b, self.a], next_state)?,
            mixture: Mixture {
                weights: Tensor::from_f32(&[b, 1], vec![1.0; b])?,
                means: Tensor::from_f32(&[b, 1, l], means)?,
                stds: Tensor::from_f32(&[b, 1, l], stds)?,
            },
            reward,
            done,
        })
    }

    fn features(&mut self, z: TensorView<'_>, state: TensorView<'_>) -> Result<Tensor> {
        let b = self.rows("latents", z, self.l)?;
        let st = state.expect_f32("state")?;
        let zs = z.expect_f32("latents")?;
        let l = self.l;
        let mut out = Vec::with_capacity(b * 2 * l);
        for r in 0..b {
            let flat: Vec<f64> = st[r * self.a..(r + 1) * self.a].iter().map(|&v| v as f64).collect();
            let y = self.apply(&self.x_row(&zs[r * l..(r + 1) * l], &flat));
            out.extend_from_slice(&zs[r * l..(r + 1) * l]);
            out.extend(y[..l].iter().map(|&v| v as f32));
        }
        Tensor::from_f32(&[b, 2 * l], out)
    }

    fn train(&mut self, batch: &TensorDict) -> Result<Metrics> {
        self.fit(batch, true)
    }

    fn evaluate(&mut self, batch: &TensorDict) -> Result<Metrics> {
        self.fit(batch, false)
    }

    fn save(&self, path: &Path) -> Result<()> {
        let s = Saved {
            format: FORMAT.into(),
            l: self.l,
            a: self.a,
            xtx: self.xtx.clone(),
            xty: self.xty.clone(),
            sse: self.sse.clone(),
            count: self.count,
            w: self.w.clone(),
        };
        wm_core::write_atomic(path, &serde_json::to_vec(&s)?)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let bytes =
            std::fs::read(path).map_err(|e| Error::Io(format!("cannot read checkpoint {}: {e}", path.display())))?;
        let s: Saved = serde_json::from_slice(&bytes).map_err(|e| {
            Error::Io(format!(
                "{} is not a linear world-model checkpoint ({e})",
                path.display()
            ))
        })?;
        if s.format != FORMAT {
            return Err(Error::Io(format!(
                "{} has format {:?}, expected {FORMAT:?}",
                path.display(),
                s.format
            )));
        }
        let (d, outs) = (s.l + s.a + 1, s.l + 2);
        if (s.l, s.a) != (self.l, self.a)
            || s.xtx.len() != d * d
            || s.xty.len() != d * outs
            || s.w.len() != d * outs
            || s.sse.len() != outs
        {
            return Err(Error::Shape(format!(
                "{} holds a model with latent {} and action width {}; this model has latent {} and action width {}",
                path.display(),
                s.l,
                s.a,
                self.l,
                self.a
            )));
        }
        (self.xtx, self.xty, self.sse, self.count, self.w) = (s.xtx, s.xty, s.sse, s.count, s.w);
        Ok(())
    }
}

fn make(config: &Json, context: &WorldModelContext) -> Result<Box<dyn WorldModel>> {
    Ok(Box::new(LinearWorldModel::new(parse_config(config)?, context)?))
}

/// The plugins of this crate: the `linear` world model.
pub const PLUGINS: &[StaticPlugin] = &[StaticPlugin {
    name: "linear",
    version: env!("CARGO_PKG_VERSION"),
    description: "least-squares linear-Gaussian dynamics for small vector observations",
    factory: Factory::WorldModel(make),
    resolve_config: resolve_config::<LinearConfig>,
}];

#[cfg(test)]
mod tests {
    use super::*;
    use wm_core::check::{assert_world_model_conforms, default_spaces};

    fn ctx() -> WorldModelContext {
        WorldModelContext {
            observation_space: Space::uniform_box(&[2], DType::F32, -10.0, 10.0),
            action_space: Space::uniform_box(&[1], DType::F32, -1.0, 1.0),
            seed: 0,
        }
    }

    #[test]
    fn passes_the_conformance_suite() {
        assert_world_model_conforms("linear", default_spaces(), |c| make(&Json::Null, c));
    }

    #[test]
    fn learns_exact_linear_dynamics() {
        // z' = [z0 + a, 0.5 z1], reward = z0.
        let mut m = LinearWorldModel::new(LinearConfig::default(), &ctx()).unwrap();
        let (b, t) = (4, 20);
        let mut obs = Vec::new();
        let mut acts = Vec::new();
        let mut rew = Vec::new();
        for s in 0..b {
            let mut z = [s as f32 * 0.3 - 0.5, 1.0 + s as f32];
            for k in 0..t {
                obs.extend_from_slice(&z);
                let a = ((k * 7 + s) % 5) as f32 / 5.0 - 0.4;
                acts.push(a);
                rew.push(z[0]);
                z = [z[0] + a, 0.5 * z[1]];
            }
            obs.extend_from_slice(&z);
        }
        let batch = TensorDict::new()
            .with(sequences::OBS, Tensor::from_f32(&[b, t + 1, 2], obs).unwrap())
            .with(sequences::ACTIONS, Tensor::from_f32(&[b, t, 1], acts).unwrap())
            .with(sequences::REWARDS, Tensor::from_f32(&[b, t], rew).unwrap())
            .with(sequences::DONES, Tensor::from_u8(&[b, t], vec![0; b * t]).unwrap());
        m.train(&batch).unwrap();
        let z = Tensor::from_f32(&[1, 2], vec![0.2, 4.0]).unwrap();
        let s = m.initial_state(1).unwrap();
        let a = Tensor::from_f32(&[1, 1], vec![0.3]).unwrap();
        let p = m.predict(s.view(), z.view(), a.view()).unwrap();
        let mu = p.mixture.means.as_f32().unwrap();
        assert!((mu[0] - 0.5).abs() < 1e-3 && (mu[1] - 2.0).abs() < 1e-3, "{mu:?}");
        assert!((p.reward[0] - 0.2).abs() < 1e-3, "{:?}", p.reward);
    }

    #[test]
    fn wrong_shaped_checkpoint_is_refused_and_state_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wm.json");
        let m = LinearWorldModel::new(LinearConfig::default(), &ctx()).unwrap();
        m.save(&path).unwrap();
        let c3 = WorldModelContext {
            observation_space: Space::uniform_box(&[3], DType::F32, -1.0, 1.0),
            ..ctx()
        };
        let mut other = LinearWorldModel::new(LinearConfig::default(), &c3).unwrap();
        let before = other.w.clone();
        let e = other.load(&path).unwrap_err();
        assert!(e.to_string().contains("latent 2"), "{e}");
        assert_eq!(other.w, before);
        std::fs::write(&path, b"\x00garbage").unwrap();
        assert!(
            other
                .load(&path)
                .unwrap_err()
                .to_string()
                .contains("not a linear world-model checkpoint")
        );
    }
}

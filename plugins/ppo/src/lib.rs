//! # ppo
//!
//! Proximal policy optimisation (Schulman et al. 2017), one implementation that reads top to
//! bottom, behind two plugins:
//!
//! - **`ppo-latent`**: the paper's actor-critic on a world model's features `[z_t, ẑ_t+1]`
//!   (or on any vector observation): an actor `Linear(F,64)-ReLU-Linear(64,A)` with a learned
//!   log-std and a separate critic `Linear(F,64)-ReLU-Linear(64,1)`. With F = 64 the
//!   `Linear(64,64)` trunk is the paper's 4160 weights.
//! - **`ppo-pixels`**: the vanilla baseline, a CNN on stacked frames (default the Nature CNN:
//!   32x8 s4, 64x4 s2, 64x3 s1, then 512) shared by an actor and a critic head.
//!
//! Both share every hyperparameter ([`config::PpoConfig`]). One [`Policy::learn`] call is one
//! PPO update on a rollout: GAE with the bootstrap on truncation and never on termination
//! ([`gae`]), then `update_epochs` passes of `num_minibatches` shuffled minibatches of the
//! clipped surrogate, the (optionally clipped) value loss and the entropy bonus, with
//! per-minibatch advantage normalisation and a global gradient-norm clip. Action heads are in
//! [`dist`]; networks and the optimiser in [`net`].
//!
//! Every random draw comes from seeded generators: parameters from the run seed, minibatch
//! order from the policy's own ChaCha8 (saved in checkpoints), action sampling from the seed
//! the host passes to `act`. A checkpoint holds the weights, Adam's moments, the generator's
//! position, the update counter and the reward normaliser, so a loaded policy continues
//! exactly as the saved one would have.
#![forbid(unsafe_code)]

pub mod config;
pub mod dist;
pub mod gae;
pub mod net;

use candle_core::{DType as CDType, Device, Tensor as CTensor};
use config::{Anneal, PpoConfig};
use dist::Head;
use net::{Adam, Cnn, Linear, Mlp, Params, ce, flat_inputs, to_vec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
use std::path::Path;
use wm_core::batch::rollout;
use wm_core::plugin::{Factory, Json, parse_config};
use wm_core::{
    ActMode, ActOutput, Error, Metrics, Policy, PolicyContext, PolicySpec, Result, Space, StaticPlugin, TensorDict,
    TensorView,
};

/// Which network a [`Ppo`] uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Separate fully connected actor and critic (`ppo-latent`).
    Latent,
    /// A shared convolutional trunk (`ppo-pixels`).
    Pixels,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Latent => "ppo-latent",
            Kind::Pixels => "ppo-pixels",
        }
    }
}

enum Net {
    Mlp { actor: Mlp, critic: Mlp },
    Cnn { trunk: Cnn, actor: Linear, critic: Linear },
}

/// Running mean and variance (Chan et al.'s parallel update), for reward normalisation.
#[derive(Clone, Debug, PartialEq)]
struct RunningStat {
    mean: f64,
    var: f64,
    count: f64,
}

impl RunningStat {
    fn update(&mut self, xs: &[f64]) {
        if xs.is_empty() {
            return;
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let total = self.count + n;
        let delta = mean - self.mean;
        self.mean += delta * n / total;
        self.var = (self.var * self.count + var * n + delta * delta * self.count * n / total) / total;
        self.count = total;
    }
}

/// Per-element running mean and variance of the policy inputs (`normalize_inputs`).
#[derive(Clone, Debug, PartialEq)]
struct InputStat {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: f64,
    /// Env columns of the rollouts that update it (the first rollout's); batches of another
    /// width (imagined rollouts) are normalised without changing it.
    width: usize,
}

/// How far a normalised input may be from 0.
const INPUT_CLIP: f32 = 10.0;

impl InputStat {
    fn new(d: usize) -> Self {
        InputStat {
            mean: vec![0.0; d],
            var: vec![1.0; d],
            count: 1e-4,
            width: 0,
        }
    }

    /// Adds the rows of `x` (`[B * d]`), Chan et al.'s parallel update per element.
    fn update(&mut self, x: &[f32]) {
        let d = self.mean.len();
        let b = x.len() / d.max(1);
        if b == 0 {
            return;
        }
        let n = b as f64;
        let total = self.count + n;
        for j in 0..d {
            let m = (0..b).map(|r| x[r * d + j] as f64).sum::<f64>() / n;
            let v = (0..b).map(|r| (x[r * d + j] as f64 - m).powi(2)).sum::<f64>() / n;
            let delta = m - self.mean[j];
            self.mean[j] += delta * n / total;
            self.var[j] = (self.var[j] * self.count + v * n + delta * delta * self.count * n / total) / total;
        }
        self.count = total;
    }

    /// Standardises rows of `d` values in place.
    fn apply(&self, x: &mut [f32]) {
        let d = self.mean.len();
        let scale: Vec<f32> = self.var.iter().map(|v| (1.0 / (v + 1e-8).sqrt()) as f32).collect();
        let mean: Vec<f32> = self.mean.iter().map(|&m| m as f32).collect();
        for row in x.chunks_exact_mut(d) {
            for j in 0..d {
                row[j] = ((row[j] - mean[j]) * scale[j]).clamp(-INPUT_CLIP, INPUT_CLIP);
            }
        }
    }
}

/// The PPO learner behind `ppo-latent` and `ppo-pixels`.
pub struct Ppo {
    kind: Kind,
    cfg: PpoConfig,
    spec: PolicySpec,
    head: Head,
    input_shape: Vec<usize>,
    params: Params,
    net: Net,
    log_std: Option<CTensor>,
    adam: Adam,
    rng: ChaCha8Rng,
    updates: u64,
    /// The learning rate reaches 0 after this many updates (0: constant); `None` for
    /// `"auto"` without the host's plan, an error at the first `learn` (acting needs none).
    anneal_updates: Option<u64>,
    return_stat: RunningStat,
    /// Discounted returns per env column, for reward normalisation (empty until the first update).
    running_returns: Vec<f64>,
    /// Input statistics (`normalize_inputs`, `ppo-latent` only).
    input_stat: Option<InputStat>,
}

const FORMAT: &str = "wmrun-ppo-v1";

impl Ppo {
    /// A learner of `kind` for `context`'s spaces, initialised from `context.seed`.
    pub fn new(kind: Kind, cfg: PpoConfig, context: &PolicyContext) -> Result<Self> {
        cfg.validate()?;
        let anneal_updates = cfg.anneal_updates.updates(context.planned_updates).ok();
        let head = Head::new(&context.action_space, cfg.box_head)?;
        let input_shape = context.input_space.shape();
        if matches!(
            context.input_space,
            Space::Discrete { .. } | Space::MultiDiscrete { .. }
        ) {
            return Err(Error::Unsupported(format!(
                "{} reads Box inputs (vectors, features or frames), not {:?}",
                kind.name(),
                context.input_space
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(context.seed ^ 0x5050_4f5f_494e_4954);
        let mut params = Params::default();
        let a = head.param_dim();
        let net = match kind {
            Kind::Latent => {
                let d: usize = input_shape.iter().product();
                Net::Mlp {
                    actor: Mlp::new(&mut params, &mut rng, "actor", d, &cfg, a, 0.01)?,
                    critic: Mlp::new(&mut params, &mut rng, "critic", d, &cfg, 1, 1.0)?,
                }
            }
            Kind::Pixels => {
                let [h, w, c] = <[usize; 3]>::try_from(input_shape.clone()).map_err(|_| {
                    Error::Unsupported(format!(
                        "ppo-pixels needs [H, W, C] frame inputs, got shape {input_shape:?} \
                         (for vector observations or world-model features use ppo-latent)"
                    ))
                })?;
                let trunk = Cnn::new(&mut params, &mut rng, [h, w, c], &cfg)?;
                let actor = Linear::new(&mut params, &mut rng, "actor.out", trunk.out_dim, a, 0.01)?;
                let critic = Linear::new(&mut params, &mut rng, "critic.out", trunk.out_dim, 1, 1.0)?;
                Net::Cnn { trunk, actor, critic }
            }
        };
        if !cfg.init_action.is_empty() {
            let bias = head.initial_bias(&cfg.init_action)?;
            params.fill("actor.out.bias", bias)?;
        }
        if cfg.final_log_std.is_some() {
            if head.std_dim() == 0 {
                return Err(Error::config(
                    "final_log_std",
                    format!("caps a Gaussian head's log std; {:?} has none", context.action_space),
                ));
            }
            if cfg.anneal_updates == Anneal::Updates(0) {
                return Err(Error::config(
                    "final_log_std",
                    "falls over the anneal's updates: set anneal_updates (a count or \"auto\") too",
                ));
            }
        }
        let log_std = match head.std_dim() {
            0 => None,
            n => Some(params.constant("actor.log_std", &[n], cfg.init_log_std as f32)?),
        };
        let adam = Adam::new(&params, cfg.adam_eps);
        if cfg.normalize_inputs && kind == Kind::Pixels {
            return Err(Error::config(
                "normalize_inputs",
                "is for ppo-latent's vector inputs; ppo-pixels scales frames to [0, 1]",
            ));
        }
        let input_stat = cfg
            .normalize_inputs
            .then(|| InputStat::new(input_shape.iter().product()));
        Ok(Ppo {
            kind,
            spec: PolicySpec {
                input_space: context.input_space.clone(),
                action_space: context.action_space.clone(),
            },
            head,
            input_shape,
            params,
            net,
            log_std,
            adam,
            rng: ChaCha8Rng::seed_from_u64(context.seed ^ 0x5050_4f5f_4d42),
            updates: 0,
            anneal_updates,
            return_stat: RunningStat {
                mean: 0.0,
                var: 1.0,
                count: 1e-4,
            },
            running_returns: Vec::new(),
            input_stat,
            cfg,
        })
    }

    /// Number of scalar parameters (actor, critic, trunk and log-std).
    pub fn parameter_count(&self) -> usize {
        self.params.count()
    }

    /// Number of scalar parameters of the actor's and the critic's first hidden layers
    /// (`ppo-latent`: the paper's `Linear(64,64)` is 4160 each) — 0 for `ppo-pixels`.
    pub fn first_layer_parameters(&self) -> usize {
        match self.net {
            Net::Mlp { .. } => self.params.count_prefix("actor.0."),
            Net::Cnn { .. } => 0,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &PpoConfig {
        &self.cfg
    }

    /// Rows `rows` of a `[B, ...]` input batch as the network's input tensor.
    fn input_tensor(&self, data: &TensorView<'_>, rows: &[usize]) -> Result<CTensor> {
        let mut x = flat_inputs(data, rows)?;
        if let Some(stat) = &self.input_stat {
            let (b, d) = x.dims2().map_err(ce)?;
            let mut v = x.flatten_all().map_err(ce)?.to_vec1::<f32>().map_err(ce)?;
            stat.apply(&mut v);
            x = CTensor::from_vec(v, (b, d), &Device::Cpu).map_err(ce)?;
        }
        match self.net {
            Net::Mlp { .. } => Ok(x),
            Net::Cnn { .. } => {
                let mut shape = vec![rows.len()];
                shape.extend(&self.input_shape);
                x.reshape(shape).map_err(ce)
            }
        }
    }

    /// Actor outputs `[B, P]` and values `[B]`.
    fn forward(&self, x: &CTensor) -> Result<(CTensor, CTensor)> {
        let (out, v) = match &self.net {
            Net::Mlp { actor, critic } => (actor.forward(x)?, critic.forward(x)?),
            Net::Cnn { trunk, actor, critic } => {
                let h = trunk.forward(x)?;
                (actor.forward(&h)?, critic.forward(&h)?)
            }
        };
        Ok((out, v.squeeze(1).map_err(ce)?))
    }

    /// Critic values of every row of `data` (`[B, ...]`), in chunks.
    fn values_of(&self, data: &TensorView<'_>) -> Result<Vec<f32>> {
        let b = data.shape().first().copied().unwrap_or(0);
        let mut out = Vec::with_capacity(b);
        for start in (0..b).step_by(256) {
            let rows: Vec<usize> = (start..(start + 256).min(b)).collect();
            let x = self.input_tensor(data, &rows)?;
            out.extend(to_vec(&self.forward(&x)?.1)?);
        }
        Ok(out)
    }

    fn check_inputs(&self, inputs: &TensorView<'_>, lead: usize, what: &str) -> Result<usize> {
        let shape = inputs.shape();
        if shape.len() < lead || shape[lead..] != self.input_shape[..] {
            return Err(Error::Shape(format!(
                "{what} has shape {shape:?}; {} expects {lead} batch axes then {:?}",
                self.kind.name(),
                self.input_shape
            )));
        }
        Ok(shape[..lead].iter().product())
    }

    /// The anneal's length in updates: the planned count the host gave, else the config's.
    fn anneal_len(&self) -> Result<u64> {
        match self.anneal_updates {
            Some(n) => Ok(n),
            None => self.cfg.anneal_updates.updates(None),
        }
    }

    fn learning_rate(&self) -> Result<f64> {
        let anneal = self.anneal_len()?;
        if anneal == 0 {
            return Ok(self.cfg.learning_rate);
        }
        let frac = (1.0 - (self.updates as f64 / anneal as f64)).max(0.0);
        // The linear anneal is computed as it always was, so its runs stay bit for bit the same.
        let frac = if self.cfg.anneal_power == 1.0 {
            frac
        } else {
            frac.powf(self.cfg.anneal_power)
        };
        Ok(self.cfg.learning_rate * frac)
    }

    /// `final_log_std`: holds the log std at or under its ceiling after `self.updates` updates.
    fn cap_log_std(&mut self) -> Result<()> {
        let (Some(fin), Some(log_std)) = (self.cfg.final_log_std, &self.log_std) else {
            return Ok(());
        };
        let frac = (self.updates as f64 / self.anneal_len()?.max(1) as f64).min(1.0);
        let cap = (self.cfg.init_log_std + (fin - self.cfg.init_log_std) * frac) as f32;
        let capped: Vec<f32> = to_vec(log_std)?.into_iter().map(|x| x.min(cap)).collect();
        self.params.fill("actor.log_std", capped)
    }

    /// Rewards scaled by the running standard deviation of the discounted return.
    fn normalise_rewards(&mut self, rewards: &[f32], dones: &[bool], n: usize) -> Vec<f32> {
        if !self.cfg.normalize_rewards {
            return rewards.to_vec();
        }
        // Statistics follow the real envs' columns; batches of another width (imagined
        // rollouts) are scaled by the current statistics without changing them.
        if self.running_returns.is_empty() {
            self.running_returns = vec![0.0; n];
        }
        if self.running_returns.len() == n {
            let mut seen = Vec::with_capacity(rewards.len());
            for (i, &r) in rewards.iter().enumerate() {
                let e = i % n;
                self.running_returns[e] = self.running_returns[e] * self.cfg.gamma + r as f64;
                seen.push(self.running_returns[e]);
                if dones[i] {
                    self.running_returns[e] = 0.0;
                }
            }
            self.return_stat.update(&seen);
        }
        let scale = (self.return_stat.var + 1e-8).sqrt() as f32;
        rewards.iter().map(|r| r / scale).collect()
    }
}

fn f32s<'a>(batch: &'a TensorDict, name: &str, len: usize) -> Result<&'a [f32]> {
    let t = batch.get(name)?;
    let v = t
        .as_f32()
        .ok_or_else(|| Error::Shape(format!("rollout `{name}` must be f32, got {}", t.dtype().name())))?;
    if v.len() != len {
        return Err(Error::Shape(format!(
            "rollout `{name}` has shape {:?}, expected {len} values",
            t.shape()
        )));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::InvalidValue(format!(
            "rollout `{name}` element {i} is {} (NaN or infinite): the update was not made",
            v[i]
        )));
    }
    Ok(v)
}

fn u8s<'a>(batch: &'a TensorDict, name: &str, len: usize) -> Result<&'a [u8]> {
    let t = batch.get(name)?;
    match t.as_u8() {
        Some(v) if v.len() == len => Ok(v),
        _ => Err(Error::Shape(format!(
            "rollout `{name}` must be u8 with {len} values, got {} {:?}",
            t.dtype().name(),
            t.shape()
        ))),
    }
}

fn scalar(x: &CTensor) -> Result<f64> {
    Ok(x.to_dtype(CDType::F32).map_err(ce)?.to_scalar::<f32>().map_err(ce)? as f64)
}

fn mean(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        0.0
    } else {
        xs.iter().sum::<f64>() / xs.len() as f64
    }
}

/// `1 - Var(returns - values) / Var(returns)`: how much of the return the critic explains.
fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let var = |x: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = x.collect();
        let m = mean(&v);
        mean(&v.iter().map(|a| (a - m).powi(2)).collect::<Vec<_>>())
    };
    let vr = var(&mut returns.iter().map(|&r| r as f64));
    if vr == 0.0 {
        return f64::NAN;
    }
    1.0 - var(&mut returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64)) / vr
}

/// The clipped surrogate `mean(max(-A r, -A clip(r, 1-c, 1+c)))` with `r = exp(logp - old)`,
/// and the value loss `0.5 mean((v - R)^2)`, or with `clip_vloss`
/// `0.5 mean(max((v - R)^2, (old_v + clip(v - old_v, -c, c) - R)^2))`. Returns both losses
/// and `logp - old`.
pub fn losses(
    cfg: &PpoConfig,
    logp: &CTensor,
    old_logp: &CTensor,
    adv: &CTensor,
    v: &CTensor,
    old_v: &CTensor,
    ret: &CTensor,
) -> Result<(CTensor, CTensor, CTensor)> {
    let c = cfg.clip_coef;
    let log_ratio = (logp - old_logp).map_err(ce)?;
    let ratio = log_ratio.exp().map_err(ce)?;
    let pg1 = (adv * &ratio).map_err(ce)?.neg().map_err(ce)?;
    let pg2 = (adv * ratio.clamp(1.0 - c, 1.0 + c).map_err(ce)?)
        .map_err(ce)?
        .neg()
        .map_err(ce)?;
    let pg_loss = pg1.maximum(&pg2).map_err(ce)?.mean_all().map_err(ce)?;
    let sq = (v - ret).map_err(ce)?.sqr().map_err(ce)?;
    let per = if cfg.clip_vloss {
        let clipped = (old_v + (v - old_v).map_err(ce)?.clamp(-c, c).map_err(ce)?).map_err(ce)?;
        sq.maximum(&(clipped - ret).map_err(ce)?.sqr().map_err(ce)?)
            .map_err(ce)?
    } else {
        sq
    };
    let v_loss = per.mean_all().map_err(ce)?.affine(0.5, 0.0).map_err(ce)?;
    Ok((pg_loss, v_loss, log_ratio))
}

impl Policy for Ppo {
    fn spec(&self) -> PolicySpec {
        self.spec.clone()
    }

    fn act(&mut self, inputs: TensorView<'_>, mode: ActMode) -> Result<ActOutput> {
        let b = self.check_inputs(&inputs, 1, "the input batch")?;
        let rows: Vec<usize> = (0..b).collect();
        let x = self.input_tensor(&inputs, &rows)?;
        let (out, v) = self.forward(&x)?;
        let out_v = to_vec(&out)?;
        let log_std = match &self.log_std {
            Some(t) => to_vec(t)?,
            None => Vec::new(),
        };
        let mut rng = match mode {
            ActMode::Stochastic { seed } => Some(ChaCha8Rng::seed_from_u64(seed)),
            ActMode::Deterministic => None,
        };
        let actions = self.head.choose(&out_v, &log_std, b, rng.as_mut())?;
        let log_probs = self.head.log_probs(&out, self.log_std.as_ref(), &actions.view())?;
        Ok(ActOutput {
            actions,
            log_probs,
            values: to_vec(&v)?,
        })
    }

    fn learn(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let cfg = self.cfg.clone();
        // This update's learning rate; first, so a missing schedule changes no state.
        let lr = self.learning_rate()?;
        // ---- the rollout ---------------------------------------------------------------
        let rshape = batch.get(rollout::REWARDS)?.shape().to_vec();
        let [t_len, n] = <[usize; 2]>::try_from(rshape.clone())
            .map_err(|_| Error::Shape(format!("rollout `rewards` must be [T, N], got {rshape:?}")))?;
        let total = t_len * n;
        let inputs = batch.get(rollout::INPUTS)?.view();
        if self.check_inputs(&inputs, 2, "rollout `inputs`")? != total {
            return Err(Error::Shape(format!(
                "rollout `inputs` {:?} does not match [T, N] = [{t_len}, {n}]",
                inputs.shape()
            )));
        }
        let inputs = TensorView::new(
            &[total]
                .into_iter()
                .chain(self.input_shape.iter().copied())
                .collect::<Vec<_>>(),
            inputs.data(),
        )?
        .to_tensor();
        let inputs = inputs.view();
        let actions_t = batch.get(rollout::ACTIONS)?;
        let mut ashape = vec![total];
        ashape.extend(self.spec.action_space.shape());
        let actions = actions_t.clone().reshape(&ashape).map_err(|_| {
            Error::Shape(format!(
                "rollout `actions` {:?} does not match [T, N] + the action shape",
                actions_t.shape()
            ))
        })?;
        let actions = actions.view();
        let old_logp = f32s(batch, rollout::LOG_PROBS, total)?;
        let old_values = f32s(batch, rollout::VALUES, total)?;
        let terminated = u8s(batch, rollout::TERMINATED, total)?;
        let truncated = u8s(batch, rollout::TRUNCATED, total)?;
        let rewards_raw = f32s(batch, rollout::REWARDS, total)?;
        let dones: Vec<bool> = (0..total).map(|i| terminated[i] != 0 || truncated[i] != 0).collect();
        let rewards = self.normalise_rewards(rewards_raw, &dones, n);

        // ---- bootstrap values: after the last step, and at truncations ----------------
        let next = batch.get(rollout::NEXT_INPUTS)?.view();
        if self.check_inputs(&next, 1, "rollout `next_inputs`")? != n {
            return Err(Error::Shape(format!(
                "rollout `next_inputs` {:?} must hold {n} rows",
                next.shape()
            )));
        }
        let last_values = self.values_of(&next)?;
        let tidx = batch.get(rollout::TRUNCATED_INDEX)?;
        let tidx = tidx
            .as_i64()
            .ok_or_else(|| Error::Shape("rollout `truncated_index` must be i64".into()))?;
        let tin = batch.get(rollout::TRUNCATED_INPUTS)?.view();
        if self.check_inputs(&tin, 1, "rollout `truncated_inputs`")? != tidx.len() {
            return Err(Error::Shape(
                "rollout `truncated_inputs` must have one row per truncated index".into(),
            ));
        }
        let tvals = self.values_of(&tin)?;
        let mut truncated_values = Vec::with_capacity(tidx.len());
        for (&i, &v) in tidx.iter().zip(&tvals) {
            if i < 0 || i as usize >= total {
                return Err(Error::Shape(format!(
                    "rollout `truncated_index` {i} is outside [0, {total})"
                )));
            }
            truncated_values.push((i as usize, v));
        }
        let g = gae::gae(
            &gae::Trajectory {
                t: t_len,
                n,
                rewards: &rewards,
                values: old_values,
                terminated,
                truncated,
                truncated_values: &truncated_values,
                last_values: &last_values,
            },
            cfg.gamma as f32,
            cfg.gae_lambda as f32,
        );

        // ---- epochs of minibatch updates ------------------------------------------------
        let mb = total.div_ceil(cfg.num_minibatches).max(1);
        let dev = &Device::Cpu;
        let (mut pg_l, mut v_l, mut ent_l, mut kl_l, mut clip_l, mut norm_l) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut order: Vec<usize> = (0..total).collect();
        let mut epochs_run = 0;
        'epochs: for _ in 0..cfg.update_epochs {
            epochs_run += 1;
            for i in (1..total).rev() {
                order.swap(i, self.rng.random_range(0..=i));
            }
            let mut epoch_kl = Vec::new();
            for rows in order.chunks(mb) {
                let k = rows.len();
                let x = self.input_tensor(&inputs, rows)?;
                let targets = self.head.targets(&actions, rows)?;
                let (out, v) = self.forward(&x)?;
                let (logp, ent) = self.head.log_prob_entropy(&out, self.log_std.as_ref(), &targets)?;
                let pick = |src: &[f32]| rows.iter().map(|&r| src[r]).collect::<Vec<f32>>();
                let mut adv = pick(&g.advantages);
                if cfg.norm_adv && k > 1 {
                    let m = adv.iter().sum::<f32>() / k as f32;
                    let sd = (adv.iter().map(|a| (a - m).powi(2)).sum::<f32>() / (k - 1) as f32).sqrt();
                    adv.iter_mut().for_each(|a| *a = (*a - m) / (sd + 1e-8));
                }
                let adv = CTensor::from_vec(adv, k, dev).map_err(ce)?;
                let old = CTensor::from_vec(pick(old_logp), k, dev).map_err(ce)?;
                let ret = CTensor::from_vec(pick(&g.returns), k, dev).map_err(ce)?;
                let old_v = CTensor::from_vec(pick(old_values), k, dev).map_err(ce)?;
                let (pg_loss, v_loss, log_ratio) = losses(&cfg, &logp, &old, &adv, &v, &old_v, &ret)?;
                let c = cfg.clip_coef;
                let ent_mean = ent.mean_all().map_err(ce)?;
                let loss = ((&pg_loss - (&ent_mean * cfg.ent_coef).map_err(ce)?).map_err(ce)?
                    + (&v_loss * cfg.vf_coef).map_err(ce)?)
                .map_err(ce)?;
                let grads = loss.backward().map_err(ce)?;
                let norm = self.adam.step(&self.params, &grads, lr, cfg.max_grad_norm)?;
                let lr_v = to_vec(&log_ratio)?;
                let kl = lr_v.iter().map(|&l| ((l.exp() - 1.0) - l) as f64).sum::<f64>() / k as f64;
                let clipped = lr_v.iter().filter(|&&l| (l.exp() - 1.0).abs() as f64 > c).count() as f64 / k as f64;
                pg_l.push(scalar(&pg_loss)?);
                v_l.push(scalar(&v_loss)?);
                ent_l.push(scalar(&ent_mean)?);
                kl_l.push(kl);
                epoch_kl.push(kl);
                clip_l.push(clipped);
                norm_l.push(norm);
            }
            if let Some(target) = cfg.target_kl
                && mean(&epoch_kl) > target
            {
                break 'epochs;
            }
        }
        self.updates += 1;
        self.cap_log_std()?;
        // The next rollout is collected (and learnt from) under statistics that include this one.
        if let Some(stat) = &mut self.input_stat {
            if stat.width == 0 {
                stat.width = n;
            }
            if stat.width == n {
                stat.update(
                    inputs.as_f32().ok_or_else(|| {
                        Error::Shape("normalize_inputs needs f32 inputs (vectors or features)".into())
                    })?,
                );
            }
        }

        let mut m = Metrics::new();
        m.insert("loss/policy".into(), mean(&pg_l));
        m.insert("loss/value".into(), mean(&v_l));
        m.insert("entropy".into(), mean(&ent_l));
        m.insert("approx_kl".into(), mean(&kl_l));
        m.insert("clip_fraction".into(), mean(&clip_l));
        m.insert("grad_norm".into(), mean(&norm_l));
        m.insert("explained_variance".into(), explained_variance(old_values, &g.returns));
        m.insert("learning_rate".into(), lr);
        m.insert("epochs".into(), epochs_run as f64);
        m.insert("updates".into(), self.updates as f64);
        m.insert("parameters".into(), self.params.count() as f64);
        m.insert(
            "value_mean".into(),
            mean(&old_values.iter().map(|&v| v as f64).collect::<Vec<_>>()),
        );
        if let Some(ls) = &self.log_std {
            m.insert(
                "action_std".into(),
                mean(
                    &to_vec(&ls.exp().map_err(ce)?)?
                        .iter()
                        .map(|&x| x as f64)
                        .collect::<Vec<_>>(),
                ),
            );
        }
        Ok(m)
    }

    fn save(&self, path: &Path) -> Result<()> {
        let dev = &Device::Cpu;
        let mut map: HashMap<String, CTensor> = HashMap::new();
        for (i, (name, var)) in self.params.vars.iter().enumerate() {
            let shape = var.shape().clone();
            map.insert(format!("param.{name}"), var.as_tensor().clone());
            map.insert(
                format!("adam.m.{name}"),
                CTensor::from_vec(self.adam.m[i].clone(), &shape, dev).map_err(ce)?,
            );
            map.insert(
                format!("adam.v.{name}"),
                CTensor::from_vec(self.adam.v[i].clone(), &shape, dev).map_err(ce)?,
            );
        }
        let format = format!("{FORMAT}:{}", self.kind.name());
        map.insert(
            "meta.format".into(),
            CTensor::from_vec(format.into_bytes(), (format_len(self.kind),), dev).map_err(ce)?,
        );
        let pos = self.rng.get_word_pos();
        let counters = vec![
            self.adam.steps as i64,
            self.updates as i64,
            self.rng.get_stream() as i64,
            pos as u64 as i64,
            (pos >> 64) as u64 as i64,
        ];
        map.insert(
            "state.counters".into(),
            CTensor::from_vec(counters, 5, dev).map_err(ce)?,
        );
        map.insert(
            "state.rng_seed".into(),
            CTensor::from_vec(self.rng.get_seed().to_vec(), 32, dev).map_err(ce)?,
        );
        let s = &self.return_stat;
        map.insert(
            "state.return_stat".into(),
            CTensor::from_vec(vec![s.mean, s.var, s.count], 3, dev).map_err(ce)?,
        );
        let rr = self.running_returns.clone();
        let len = rr.len();
        map.insert(
            "state.running_returns".into(),
            CTensor::from_vec(rr, len, dev).map_err(ce)?,
        );
        if let Some(st) = &self.input_stat {
            let mut v = vec![st.count, st.width as f64];
            v.extend(&st.mean);
            v.extend(&st.var);
            let len = v.len();
            map.insert("state.input_stat".into(), CTensor::from_vec(v, len, dev).map_err(ce)?);
        }
        let bytes = safetensors::serialize(&map, None)
            .map_err(|e| Error::Io(format!("cannot encode the checkpoint {}: {e}", path.display())))?;
        wm_core::write_atomic(path, &bytes)
    }

    /// The actor (and, for `ppo-pixels`, its convolutional trunk; a Gaussian head's learned
    /// log standard deviation is the actor's `actor.log_std`) and the input statistics, with the architecture that
    /// says how to apply them (docs/EXPORT.md); no critic, no optimiser state.
    fn export(&self, path: &Path) -> Result<()> {
        let keep = |name: &str| name.starts_with("actor.") || name.starts_with("conv.") || name.starts_with("trunk.");
        let mut tensors: Vec<(String, CTensor)> = self
            .params
            .vars
            .iter()
            .filter(|(n, _)| keep(n))
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect();
        let dev = &Device::Cpu;
        let normalization = match &self.input_stat {
            Some(stat) => {
                let d = stat.mean.len();
                let mean: Vec<f32> = stat.mean.iter().map(|&m| m as f32).collect();
                let scale: Vec<f32> = stat.var.iter().map(|v| (1.0 / (v + 1e-8).sqrt()) as f32).collect();
                tensors.push(("input.mean".into(), CTensor::from_vec(mean, d, dev).map_err(ce)?));
                tensors.push(("input.scale".into(), CTensor::from_vec(scale, d, dev).map_err(ce)?));
                serde_json::json!({"mean": "input.mean", "scale": "input.scale", "clip": INPUT_CLIP})
            }
            None => Json::Null,
        };
        let layers = |prefix: &str, n: usize| -> Vec<String> { (0..n).map(|i| format!("{prefix}.{i}")).collect() };
        let (trunk, actor) = match &self.net {
            Net::Mlp { .. } => (Json::Null, {
                let mut l = layers("actor", self.cfg.hidden.len());
                l.push("actor.out".into());
                l
            }),
            Net::Cnn { .. } => (
                serde_json::json!({
                    "convolutions": layers("conv", self.cfg.conv_channels.len()),
                    "strides": self.cfg.conv_strides,
                    "layers": layers("trunk", self.cfg.hidden.len()),
                }),
                vec!["actor.out".to_string()],
            ),
        };
        let head = match &self.head {
            dist::Head::Gaussian { shape, squash } => serde_json::json!({
                "type": "gaussian",
                "shape": shape,
                "squash": squash,
                "log_std": "actor.log_std",
            }),
            dist::Head::Beta { shape, bounds } => serde_json::json!({
                "type": "beta",
                "shape": shape,
                "bounds": bounds,
            }),
            dist::Head::Categorical { sizes, starts, shape } => serde_json::json!({
                "type": "categorical",
                "sizes": sizes,
                "starts": starts,
                "shape": shape,
            }),
        };
        let architecture = serde_json::json!({
            "kind": self.kind.name(),
            "input_space": self.spec.input_space,
            "action_space": self.spec.action_space,
            "input_normalization": normalization,
            "trunk": trunk,
            "actor": actor,
            "activation": self.cfg.activation,
            "head": head,
        });
        let bytes = wm_nn::export::safetensors_bytes(&tensors, self.kind.name(), &architecture.to_string())
            .map_err(|e| Error::other(format!("cannot export {}: {e}", self.kind.name())))?;
        wm_core::write_atomic(path, &bytes)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let bytes =
            std::fs::read(path).map_err(|e| Error::Io(format!("cannot read checkpoint {}: {e}", path.display())))?;
        let map = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| {
            Error::Io(format!(
                "{} is not a readable safetensors checkpoint ({e}); it may be truncated or corrupt",
                path.display()
            ))
        })?;
        let get = |k: &str| {
            map.get(k).ok_or_else(|| {
                Error::Shape(format!(
                    "{} has no tensor `{k}`: it was not written by {}",
                    path.display(),
                    self.kind.name()
                ))
            })
        };
        let format = get("meta.format")?.to_vec1::<u8>().map_err(ce)?;
        let want = format!("{FORMAT}:{}", self.kind.name());
        if format != want.as_bytes() {
            return Err(Error::Shape(format!(
                "{} is a `{}` checkpoint, not `{want}`",
                path.display(),
                String::from_utf8_lossy(&format)
            )));
        }
        let mut new_params = Vec::new();
        let mut ms = Vec::new();
        let mut vs = Vec::new();
        for (name, var) in &self.params.vars {
            let load_one = |k: String| -> Result<CTensor> {
                let t = get(&k)?;
                if t.dims() != var.dims() {
                    return Err(Error::Shape(format!(
                        "{}: `{k}` has shape {:?}, this policy needs {:?} (the checkpoint is for other spaces or layer sizes)",
                        path.display(),
                        t.dims(),
                        var.dims()
                    )));
                }
                let t = t.to_dtype(CDType::F32).map_err(ce)?;
                if to_vec(&t)?.iter().any(|x| !x.is_finite()) {
                    return Err(Error::InvalidValue(format!(
                        "{}: `{k}` holds NaN or infinity",
                        path.display()
                    )));
                }
                Ok(t)
            };
            new_params.push(load_one(format!("param.{name}"))?);
            ms.push(to_vec(&load_one(format!("adam.m.{name}"))?)?);
            vs.push(to_vec(&load_one(format!("adam.v.{name}"))?)?);
        }
        let c = get("state.counters")?.to_vec1::<i64>().map_err(ce)?;
        let seed = get("state.rng_seed")?.to_vec1::<u8>().map_err(ce)?;
        let stat = get("state.return_stat")?.to_vec1::<f64>().map_err(ce)?;
        let rr = get("state.running_returns")?.to_vec1::<f64>().map_err(ce)?;
        if c.len() != 5 || seed.len() != 32 || stat.len() != 3 {
            return Err(Error::Shape(format!(
                "{}: the training state tensors have the wrong sizes",
                path.display()
            )));
        }
        let input_stat = match &self.input_stat {
            None => None,
            Some(cur) => {
                let d = cur.mean.len();
                let v = get("state.input_stat")
                    .map_err(|_| {
                        Error::Shape(format!(
                            "{} has no input statistics, and this policy has normalize_inputs = true: \
                             it was saved with normalize_inputs = false",
                            path.display()
                        ))
                    })?
                    .to_vec1::<f64>()
                    .map_err(ce)?;
                if v.len() != 2 + 2 * d || v.iter().any(|x| !x.is_finite()) {
                    return Err(Error::Shape(format!(
                        "{}: `state.input_stat` has {} values, expected {} finite ones",
                        path.display(),
                        v.len(),
                        2 + 2 * d
                    )));
                }
                Some(InputStat {
                    count: v[0],
                    width: v[1] as usize,
                    mean: v[2..2 + d].to_vec(),
                    var: v[2 + d..].to_vec(),
                })
            }
        };
        // Everything is read and checked: now change the policy.
        for ((_, var), t) in self.params.vars.iter().zip(new_params) {
            var.set(&t).map_err(ce)?;
        }
        self.adam.m = ms;
        self.adam.v = vs;
        self.adam.steps = c[0] as u64;
        self.updates = c[1] as u64;
        let mut s = [0u8; 32];
        s.copy_from_slice(&seed);
        self.rng = ChaCha8Rng::from_seed(s);
        self.rng.set_stream(c[2] as u64);
        self.rng
            .set_word_pos(((c[4] as u64 as u128) << 64) | c[3] as u64 as u128);
        self.return_stat = RunningStat {
            mean: stat[0],
            var: stat[1],
            count: stat[2],
        };
        self.running_returns = rr;
        self.input_stat = input_stat;
        Ok(())
    }
}

fn format_len(kind: Kind) -> usize {
    FORMAT.len() + 1 + kind.name().len()
}

/// Parses a `ppo-latent` config (missing keys take the latent defaults).
fn latent_config(config: &Json) -> Result<PpoConfig> {
    let cfg: PpoConfig = parse_config(config)?;
    cfg.validate()?;
    Ok(cfg)
}

/// Parses a `ppo-pixels` config: missing keys take the pixel defaults.
fn pixels_config(config: &Json) -> Result<PpoConfig> {
    let mut merged = serde_json::to_value(PpoConfig::pixels())?;
    match config {
        Json::Null => {}
        Json::Object(user) => {
            let base = merged.as_object_mut().expect("a struct serialises to an object");
            for (k, v) in user {
                base.insert(k.clone(), v.clone());
            }
        }
        other => {
            return Err(Error::config(
                "<root>",
                format!("expected a table of keys, got {other}"),
            ));
        }
    }
    let cfg: PpoConfig = parse_config(&merged)?;
    cfg.validate()?;
    Ok(cfg)
}

fn make_latent(config: &Json, context: &PolicyContext) -> Result<Box<dyn Policy>> {
    Ok(Box::new(Ppo::new(Kind::Latent, latent_config(config)?, context)?))
}

fn make_pixels(config: &Json, context: &PolicyContext) -> Result<Box<dyn Policy>> {
    Ok(Box::new(Ppo::new(Kind::Pixels, pixels_config(config)?, context)?))
}

fn resolve_latent(config: &Json) -> Result<Json> {
    Ok(serde_json::to_value(latent_config(config)?)?)
}

fn resolve_pixels(config: &Json) -> Result<Json> {
    Ok(serde_json::to_value(pixels_config(config)?)?)
}

/// The plugins of this crate: `ppo-latent` and `ppo-pixels`.
pub const PLUGINS: &[StaticPlugin] = &[
    StaticPlugin {
        name: "ppo-latent",
        version: env!("CARGO_PKG_VERSION"),
        description: "PPO with the paper's Linear(64,64) actor-critic on world-model features or vector observations",
        factory: Factory::Policy(make_latent),
        resolve_config: resolve_latent,
    },
    StaticPlugin {
        name: "ppo-pixels",
        version: env!("CARGO_PKG_VERSION"),
        description: "vanilla PPO with a CNN (Nature CNN by default) on stacked frames",
        factory: Factory::Policy(make_pixels),
        resolve_config: resolve_pixels,
    },
];

#[cfg(test)]
mod tests;

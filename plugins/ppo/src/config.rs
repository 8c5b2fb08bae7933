//! Every hyperparameter of both learners, in one place (TOML section `[policy]`).
//!
//! The defaults are the paper's public code: 10 epochs of
//! 12 minibatches, clip 0.1, GAE lambda 0.95, gamma 0.99, learning rate 1e-4, Adam eps 1e-5,
//! gradient-norm clip 10, no entropy bonus, normalised advantages. `ppo-latent` and
//! `ppo-pixels` share them; only the network differs.

use serde::{Deserialize, Serialize};
use wm_core::{Error, Result};

/// Hidden-layer activation of the fully connected layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// `max(0, x)` (the paper's actor-critic).
    Relu,
    /// `tanh(x)` (CleanRL's continuous-control default).
    Tanh,
}

/// The distribution of the actions of a Box action space.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoxHead {
    /// A diagonal Gaussian with a learned, state-independent log standard deviation, each
    /// bounded element squashed into its bounds by `tanh` (CleanRL's continuous head).
    SquashedGaussian,
    /// A Beta distribution per element, scaled to its bounds, with both concentrations
    /// `1 + softplus(.)` of the actor's output (state-dependent; no `init_log_std`). Every
    /// element must be bounded. The well-tuned pixel PPOs of CarRacing use it.
    Beta,
}

/// The length of the learning-rate anneal: `anneal_updates = N` or `anneal_updates = "auto"`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Anneal {
    /// Over this many updates (0: no anneal).
    Updates(u64),
    /// Over the updates the host plans for the run.
    Auto,
}

impl Anneal {
    /// The number of updates to anneal over (0: none), given the host's plan.
    pub fn updates(self, planned: Option<u64>) -> Result<u64> {
        match (self, planned) {
            (Anneal::Updates(n), _) => Ok(n),
            (Anneal::Auto, Some(n)) => Ok(n),
            (Anneal::Auto, None) => Err(Error::config(
                "anneal_updates",
                "\"auto\" anneals over the run's planned updates, but this host did not say how many it \
                 plans (PolicyContext.planned_updates); set a count instead",
            )),
        }
    }
}

impl Serialize for Anneal {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Anneal::Updates(n) => s.serialize_u64(*n),
            Anneal::Auto => s.serialize_str("auto"),
        }
    }
}

impl<'de> Deserialize<'de> for Anneal {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Anneal;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number of updates (0 for none) or \"auto\" (the run's length)")
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<Anneal, E> {
                Ok(Anneal::Updates(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<Anneal, E> {
                u64::try_from(v)
                    .map(Anneal::Updates)
                    .map_err(|_| E::invalid_value(serde::de::Unexpected::Signed(v), &self))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<Anneal, E> {
                match v {
                    "auto" => Ok(Anneal::Auto),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// The PPO configuration. Every field has a default; see the module docs for where they come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Adam learning rate. Default 1e-4.
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0 over this many updates (calls of `learn`):
    /// a count, `0` to keep it constant, or `"auto"` for the run's own length (the host's
    /// planned number of updates, [`wm_core::PolicyContext::planned_updates`]; resuming a run
    /// with a larger `run.total_steps` stretches what is left of the schedule). Default 0.
    pub anneal_updates: Anneal,
    /// The shape of that anneal: the rate at update `u` of `N` is
    /// `learning_rate * (1 - u / N) ^ anneal_power`. `1` (the default) is the linear anneal;
    /// above 1 the rate starts the same and falls sooner, so the late updates are smaller;
    /// below 1 it stays high for longer and falls steeply at the end.
    pub anneal_power: f64,
    /// Adam epsilon. Default 1e-5.
    pub adam_eps: f64,
    /// Discount. Default 0.99 (the paper's text says 0.95, its code 0.99).
    pub gamma: f64,
    /// GAE lambda. Default 0.95.
    pub gae_lambda: f64,
    /// Passes over each rollout. Default 10.
    pub update_epochs: usize,
    /// Minibatches per pass. Default 12.
    pub num_minibatches: usize,
    /// Surrogate clipping range. Default 0.1.
    pub clip_coef: f64,
    /// Clip the value loss around the old values with the same range. Default true.
    pub clip_vloss: bool,
    /// Entropy bonus coefficient. Default 0.
    pub ent_coef: f64,
    /// Value loss coefficient. Default 0.5.
    pub vf_coef: f64,
    /// Global gradient-norm clip. Default 10 (the paper's text says 100, its code 10).
    pub max_grad_norm: f64,
    /// Normalise advantages per minibatch. Default true.
    pub norm_adv: bool,
    /// Stop the epochs of an update early once the approximate KL exceeds this. Default none.
    pub target_kl: Option<f64>,
    /// Scale rewards by a running standard deviation of the discounted return (gymnasium's
    /// `NormalizeReward`). Default false.
    pub normalize_rewards: bool,
    /// `ppo-latent`: standardise every input element by a running mean and standard deviation
    /// (gymnasium's `NormalizeObservation`), clipped to +-10. The statistics are updated
    /// after each update from that rollout's inputs, so a rollout is collected and learnt
    /// from under the same statistics; they are saved in checkpoints. Default false.
    pub normalize_inputs: bool,
    /// Initial log standard deviation of the Gaussian head. Default 0.
    pub init_log_std: f64,
    /// A falling ceiling on the Gaussian head's log standard deviation: after update `u` of
    /// the anneal's `N` (`anneal_updates`, which must be set), each element of the log std is
    /// held at or under `init_log_std + (final_log_std - init_log_std) * min(u / N, 1)`, so the
    /// noisy policy that is trained comes closer, over the run, to the deterministic one that
    /// is evaluated. Default none (the log std is learnt freely).
    pub final_log_std: Option<f64>,
    /// The first policy's mean action, one value per element of a Box action space, in the
    /// space's units (the squashed Gaussian's output bias starts at `atanh` of the value
    /// scaled into `(-1, 1)`, kept within +-0.95 of the bounds). Empty (the default): the
    /// middle of each bound. For instance `[0.0, 0.3]` on carracing's `[steer, throttle]`
    /// starts a car that drives forward instead of one that brakes as often as it accelerates.
    pub init_action: Vec<f64>,
    /// The head of a Box action space: `squashed_gaussian` (default) or `beta`.
    pub box_head: BoxHead,
    /// Widths of the fully connected hidden layers: the actor's and the critic's trunks for
    /// `ppo-latent` (default `[64]`: the paper's `Linear(64,64)`), the shared layers after the
    /// convolutions for `ppo-pixels` (default `[512]`).
    pub hidden: Vec<usize>,
    /// Activation of the fully connected hidden layers. Default `relu`.
    pub activation: Activation,
    /// `ppo-pixels`: output channels of each convolution. Default `[32, 64, 64]` (Nature CNN).
    pub conv_channels: Vec<usize>,
    /// `ppo-pixels`: kernel size of each convolution. Default `[8, 4, 3]`.
    pub conv_kernels: Vec<usize>,
    /// `ppo-pixels`: stride of each convolution. Default `[4, 2, 1]`.
    pub conv_strides: Vec<usize>,
    /// Convolution kernels: `fast` (wm-nn's im2col + GEMM ops, default) or `candle` (plain
    /// candle ops, the reference).
    pub kernels: wm_nn::Backend,
}

impl PpoConfig {
    /// The defaults of `ppo-latent`.
    pub fn latent() -> Self {
        PpoConfig {
            learning_rate: 1e-4,
            anneal_updates: Anneal::Updates(0),
            anneal_power: 1.0,
            adam_eps: 1e-5,
            gamma: 0.99,
            gae_lambda: 0.95,
            update_epochs: 10,
            num_minibatches: 12,
            clip_coef: 0.1,
            clip_vloss: true,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 10.0,
            norm_adv: true,
            target_kl: None,
            normalize_rewards: false,
            normalize_inputs: false,
            init_log_std: 0.0,
            final_log_std: None,
            init_action: Vec::new(),
            box_head: BoxHead::SquashedGaussian,
            hidden: vec![64],
            activation: Activation::Relu,
            conv_channels: vec![32, 64, 64],
            conv_kernels: vec![8, 4, 3],
            conv_strides: vec![4, 2, 1],
            kernels: wm_nn::Backend::Fast,
        }
    }

    /// The defaults of `ppo-pixels`: the same PPO, a 512-wide layer after the convolutions.
    pub fn pixels() -> Self {
        PpoConfig {
            hidden: vec![512],
            ..Self::latent()
        }
    }

    /// Checks every value, naming the key of the first bad one.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("learning_rate", self.learning_rate),
            ("adam_eps", self.adam_eps),
            ("clip_coef", self.clip_coef),
            ("max_grad_norm", self.max_grad_norm),
            ("anneal_power", self.anneal_power),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::config(k, format!("must be a finite number > 0, got {v}")));
            }
        }
        for (k, v) in [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::config(k, format!("must be in [0, 1], got {v}")));
            }
        }
        for (k, v) in [("ent_coef", self.ent_coef), ("vf_coef", self.vf_coef)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::config(k, format!("must be a finite number >= 0, got {v}")));
            }
        }
        if !self.init_log_std.is_finite() {
            return Err(Error::config("init_log_std", "must be finite"));
        }
        if let Some(f) = self.final_log_std
            && !f.is_finite()
        {
            return Err(Error::config("final_log_std", format!("must be finite, got {f}")));
        }
        if let Some(v) = self.init_action.iter().find(|v| !v.is_finite()) {
            return Err(Error::config("init_action", format!("values must be finite, got {v}")));
        }
        if self.update_epochs == 0 || self.num_minibatches == 0 {
            return Err(Error::config(
                if self.update_epochs == 0 {
                    "update_epochs"
                } else {
                    "num_minibatches"
                },
                "must be at least 1",
            ));
        }
        if let Some(kl) = self.target_kl
            && !(kl.is_finite() && kl > 0.0)
        {
            return Err(Error::config("target_kl", format!("must be > 0, got {kl}")));
        }
        if self.hidden.contains(&0) {
            return Err(Error::config("hidden", "layer widths must be at least 1"));
        }
        let n = self.conv_channels.len();
        if self.conv_kernels.len() != n || self.conv_strides.len() != n || n == 0 {
            return Err(Error::config(
                "conv_channels",
                format!(
                    "conv_channels, conv_kernels and conv_strides must be non-empty and of one length, got {}, {} and {}",
                    n,
                    self.conv_kernels.len(),
                    self.conv_strides.len()
                ),
            ));
        }
        if self.conv_channels.contains(&0) || self.conv_kernels.contains(&0) || self.conv_strides.contains(&0) {
            return Err(Error::config(
                "conv_channels",
                "channels, kernels and strides must be at least 1",
            ));
        }
        Ok(())
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self::latent()
    }
}

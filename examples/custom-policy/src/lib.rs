//! Example of a user-written policy plugin: a linear policy improved by random-search hill
//! climbing. Each `learn` call scores the current weights by the rollout's mean reward;
//! if they beat the best weights so far they become the best, otherwise the best are
//! restored; then a seeded Gaussian perturbation proposes the next weights.
//!
//! Continuous actions: `tanh(W x + b)` scaled into the box (deterministic), plus Gaussian
//! noise of `noise` (stochastic, clipped to the box). Discrete actions: argmax of `W x + b`
//! (deterministic), a softmax draw (stochastic).
//!
//! ```text
//! cargo build -p wmrun-example-custom-policy
//! wmrun --plugin target/debug/libwmrun_example_custom_policy.so --env reach --policy hill-climb
//! ```
#![forbid(unsafe_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use wm_core::batch::rollout;
use wm_core::plugin::{Factory, Json, parse_config, resolve_config};
use wm_core::space::standard_normal;
use wm_core::{
    ActMode, ActOutput, Error, Metrics, Policy, PolicyContext, PolicySpec, Result, Space, StaticPlugin, Tensor,
    TensorDict, TensorView,
};

/// Config keys of `hill-climb` (all optional).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Standard deviation of weight perturbations. Default 0.1.
    pub step_size: f64,
    /// Standard deviation of action noise (continuous actions). Default 0.1.
    pub noise: f64,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            step_size: 0.1,
            noise: 0.1,
        }
    }
}

#[derive(Clone, Serialize, Deserialize)]
struct State {
    weights: Vec<f64>,
    best: Vec<f64>,
    best_score: Option<f64>,
    rng_seed: u64,
    updates: u64,
}

/// The hill-climbing linear policy.
pub struct HillClimb {
    cfg: Config,
    spec: PolicySpec,
    inputs: usize,
    outputs: usize,
    state: State,
}

impl HillClimb {
    fn logits(&self, x: &[f64]) -> Vec<f64> {
        (0..self.outputs)
            .map(|o| {
                let row = &self.state.weights[o * (self.inputs + 1)..(o + 1) * (self.inputs + 1)];
                row[self.inputs] + row[..self.inputs].iter().zip(x).map(|(w, v)| w * v).sum::<f64>()
            })
            .collect()
    }
}

impl Policy for HillClimb {
    fn spec(&self) -> PolicySpec {
        self.spec.clone()
    }

    fn act(&mut self, inputs: TensorView<'_>, mode: ActMode) -> Result<ActOutput> {
        let b = *inputs
            .shape()
            .first()
            .ok_or_else(|| Error::Shape("inputs need a batch axis".into()))?;
        if inputs.numel() != b * self.inputs {
            return Err(Error::Shape(format!(
                "inputs of shape {:?}, expected [B, {}]",
                inputs.shape(),
                self.inputs
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(match mode {
            ActMode::Stochastic { seed } => seed,
            ActMode::Deterministic => 0,
        });
        let mut rows = Vec::with_capacity(b);
        for r in 0..b {
            let x: Vec<f64> = (0..self.inputs).map(|i| inputs.get_f64(r * self.inputs + i)).collect();
            let z = self.logits(&x);
            let row = match &self.spec.action_space {
                Space::Box(bx) => {
                    let v = z
                        .iter()
                        .enumerate()
                        .map(|(i, &zi)| {
                            let (lo, hi) = (bx.low.at(i), bx.high.at(i));
                            let mut a = lo + (zi.tanh() + 1.0) / 2.0 * (hi - lo);
                            if mode != ActMode::Deterministic {
                                a += self.cfg.noise * standard_normal(&mut rng) * (hi - lo) / 2.0;
                            }
                            a.clamp(lo, hi) as f32
                        })
                        .collect();
                    Tensor::from_f32(&bx.shape, v)?
                }
                Space::Discrete { start, .. } => {
                    let k = if mode == ActMode::Deterministic {
                        z.iter()
                            .enumerate()
                            .max_by(|a, b| a.1.total_cmp(b.1))
                            .map(|(i, _)| i)
                            .unwrap_or(0)
                    } else {
                        let m = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                        let e: Vec<f64> = z.iter().map(|v| (v - m).exp()).collect();
                        let mut u = rng.random::<f64>() * e.iter().sum::<f64>();
                        e.iter()
                            .position(|p| {
                                u -= p;
                                u < 0.0
                            })
                            .unwrap_or(e.len() - 1)
                    };
                    Tensor::scalar_i64(start + k as i64)
                }
                Space::MultiDiscrete { .. } => {
                    return Err(Error::Unsupported(
                        "hill-climb supports Box and Discrete actions".into(),
                    ));
                }
            };
            rows.push(row);
        }
        let views: Vec<_> = rows.iter().map(|t| t.view()).collect();
        Ok(ActOutput {
            actions: Tensor::stack(&views)?,
            log_probs: vec![0.0; b],
            values: vec![0.0; b],
        })
    }

    fn learn(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let r = batch.get(rollout::REWARDS)?.view();
        let score = r.expect_f32("rewards")?.iter().map(|&v| v as f64).sum::<f64>() / r.numel().max(1) as f64;
        let s = &mut self.state;
        if s.best_score.is_none_or(|b| score > b) {
            s.best_score = Some(score);
            s.best = s.weights.clone();
        }
        let mut rng = ChaCha8Rng::seed_from_u64(s.rng_seed.wrapping_add(s.updates));
        s.weights = s
            .best
            .iter()
            .map(|w| w + self.cfg.step_size * standard_normal(&mut rng))
            .collect();
        s.updates += 1;
        Ok(Metrics::from([
            ("score".to_string(), score),
            ("best_score".to_string(), s.best_score.unwrap_or(score)),
        ]))
    }

    fn save(&self, path: &Path) -> Result<()> {
        wm_core::write_atomic(path, &serde_json::to_vec(&self.state)?)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
        let s: State = serde_json::from_slice(&bytes)
            .map_err(|e| Error::Io(format!("{} is not a hill-climb checkpoint: {e}", path.display())))?;
        if s.weights.len() != self.state.weights.len() {
            return Err(Error::Shape(format!(
                "{} holds {} weights, this policy has {}",
                path.display(),
                s.weights.len(),
                self.state.weights.len()
            )));
        }
        self.state = s;
        Ok(())
    }
}

fn make(config: &Json, ctx: &PolicyContext) -> Result<Box<dyn Policy>> {
    let cfg: Config = parse_config(config)?;
    let inputs = ctx.input_space.numel();
    let outputs = match &ctx.action_space {
        Space::Box(_) => ctx.action_space.numel(),
        Space::Discrete { n, .. } => *n as usize,
        Space::MultiDiscrete { .. } => {
            return Err(Error::Unsupported(
                "hill-climb supports Box and Discrete actions".into(),
            ));
        }
    };
    let mut rng = ChaCha8Rng::seed_from_u64(ctx.seed);
    let weights: Vec<f64> = (0..outputs * (inputs + 1))
        .map(|_| 0.1 * standard_normal(&mut rng))
        .collect();
    Ok(Box::new(HillClimb {
        cfg,
        spec: PolicySpec {
            input_space: ctx.input_space.clone(),
            action_space: ctx.action_space.clone(),
        },
        inputs,
        outputs,
        state: State {
            best: weights.clone(),
            weights,
            best_score: None,
            rng_seed: ctx.seed,
            updates: 0,
        },
    }))
}

/// The plugins of this library.
pub const PLUGINS: &[StaticPlugin] = &[StaticPlugin {
    name: "hill-climb",
    version: env!("CARGO_PKG_VERSION"),
    description: "linear policy by random-search hill climbing (example user plugin)",
    factory: Factory::Policy(make),
    resolve_config: resolve_config::<Config>,
}];

wm_abi::export_plugins!(PLUGINS);

//! # random
//!
//! A policy that ignores its input and draws actions uniformly from the action space (with
//! gymnasium's rules for unbounded boxes). Deterministic mode returns the centre of the
//! space (0 where a bound is infinite, `start` for `Discrete`), so it is reproducible too.
//! It has no critic (values are 0) and nothing to learn: `learn` only counts samples.
//!
//! The crate also provides [`brownian`], the exploration policy used to collect a world
//! model's first data.
#![forbid(unsafe_code)]

pub mod brownian;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use wm_core::batch::rollout;
use wm_core::plugin::{Factory, Json, no_config};
use wm_core::{
    ActMode, ActOutput, Error, Metrics, Policy, PolicyContext, PolicySpec, Result, Space, StaticPlugin, Tensor,
    TensorDict, TensorView,
};

/// The random policy.
pub struct RandomPolicy {
    spec: PolicySpec,
    samples_seen: u64,
}

#[derive(Serialize, Deserialize)]
struct Saved {
    format: String,
    samples_seen: u64,
    action_space: Space,
}

const FORMAT: &str = "wmrun-random-policy-v1";

impl RandomPolicy {
    /// A random policy over `context`'s action space.
    pub fn new(context: &PolicyContext) -> Self {
        RandomPolicy {
            spec: PolicySpec {
                input_space: context.input_space.clone(),
                action_space: context.action_space.clone(),
            },
            samples_seen: 0,
        }
    }

    fn log_prob(&self) -> f32 {
        match &self.spec.action_space {
            Space::Box(b) => {
                let n = b.shape.iter().product::<usize>();
                let mut lp = 0.0f64;
                for i in 0..n {
                    let w = b.high.at(i) - b.low.at(i);
                    // Point masses (w == 0) and unbounded elements contribute 0 here.
                    if w.is_finite() && w > 0.0 {
                        lp -= w.ln();
                    }
                }
                lp as f32
            }
            Space::Discrete { n, .. } => -(*n as f32).ln(),
            Space::MultiDiscrete { nvec } => -nvec.iter().map(|&k| (k as f32).ln()).sum::<f32>(),
        }
    }

    fn centre(&self) -> Tensor {
        match &self.spec.action_space {
            Space::Box(b) => {
                let n: usize = b.shape.iter().product();
                let mid = |i: usize| {
                    let (lo, hi) = (b.low.at(i), b.high.at(i));
                    if lo.is_finite() && hi.is_finite() {
                        (lo + hi) / 2.0
                    } else if lo.is_finite() {
                        lo
                    } else if hi.is_finite() {
                        hi
                    } else {
                        0.0
                    }
                };
                let mut t = self.spec.action_space.zeros();
                match t.dtype() {
                    wm_core::DType::F32 => {
                        t = Tensor::from_f32(&b.shape, (0..n).map(|i| mid(i) as f32).collect()).expect("shape")
                    }
                    wm_core::DType::U8 => {
                        t = Tensor::from_u8(&b.shape, (0..n).map(|i| mid(i).floor() as u8).collect()).expect("shape")
                    }
                    wm_core::DType::I64 => {
                        t = Tensor::from_i64(&b.shape, (0..n).map(|i| mid(i).floor() as i64).collect()).expect("shape")
                    }
                }
                t
            }
            Space::Discrete { start, .. } => Tensor::scalar_i64(*start),
            Space::MultiDiscrete { nvec } => Tensor::from_i64(&[nvec.len()], vec![0; nvec.len()]).expect("shape"),
        }
    }
}

impl Policy for RandomPolicy {
    fn spec(&self) -> PolicySpec {
        self.spec.clone()
    }

    fn act(&mut self, inputs: TensorView<'_>, mode: ActMode) -> Result<ActOutput> {
        let want = self.spec.input_space.shape();
        let b = match inputs.shape().split_first() {
            Some((&b, rest)) if rest == want.as_slice() => b,
            _ => {
                return Err(Error::Shape(format!(
                    "inputs of shape {:?}, expected [B, {want:?}...]",
                    inputs.shape()
                )));
            }
        };
        let rows: Vec<Tensor> = match mode {
            ActMode::Deterministic => (0..b).map(|_| self.centre()).collect(),
            ActMode::Stochastic { seed } => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                (0..b).map(|_| self.spec.action_space.sample(&mut rng)).collect()
            }
        };
        let views: Vec<_> = rows.iter().map(|t| t.view()).collect();
        let actions = if b == 0 {
            self.spec.action_space.zeros_batch(0)
        } else {
            Tensor::stack(&views)?
        };
        let lp = if mode == ActMode::Deterministic {
            0.0
        } else {
            self.log_prob()
        };
        Ok(ActOutput {
            actions,
            log_probs: vec![lp; b],
            values: vec![0.0; b],
        })
    }

    fn learn(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let rewards = batch.get(rollout::REWARDS)?;
        self.samples_seen += rewards.numel() as u64;
        let mean = rewards
            .view()
            .expect_f32("rewards")?
            .iter()
            .map(|&r| r as f64)
            .sum::<f64>()
            / rewards.numel().max(1) as f64;
        Ok(Metrics::from([
            ("samples_seen".to_string(), self.samples_seen as f64),
            ("reward_mean".to_string(), mean),
        ]))
    }

    fn save(&self, path: &Path) -> Result<()> {
        let s = Saved {
            format: FORMAT.into(),
            samples_seen: self.samples_seen,
            action_space: self.spec.action_space.clone(),
        };
        wm_core::write_atomic(path, &serde_json::to_vec_pretty(&s)?)
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let bytes =
            std::fs::read(path).map_err(|e| Error::Io(format!("cannot read checkpoint {}: {e}", path.display())))?;
        let s: Saved = serde_json::from_slice(&bytes)
            .map_err(|e| Error::Io(format!("{} is not a random-policy checkpoint ({e})", path.display())))?;
        if s.format != FORMAT {
            return Err(Error::Io(format!(
                "{} has format {:?}, expected {FORMAT:?}",
                path.display(),
                s.format
            )));
        }
        if s.action_space != self.spec.action_space {
            return Err(Error::Shape(format!(
                "{} was saved for another action space",
                path.display()
            )));
        }
        self.samples_seen = s.samples_seen;
        Ok(())
    }
}

fn make(config: &Json, context: &PolicyContext) -> Result<Box<dyn Policy>> {
    no_config(config)?;
    Ok(Box::new(RandomPolicy::new(context)))
}

/// The plugins of this crate: the `random` and `brownian` policies.
pub const PLUGINS: &[StaticPlugin] = &[
    StaticPlugin {
        name: "random",
        version: env!("CARGO_PKG_VERSION"),
        description: "uniformly random actions (baseline; learns nothing)",
        factory: Factory::Policy(make),
        resolve_config: no_config,
    },
    brownian::PLUGIN,
];

#[cfg(test)]
mod tests {
    use super::*;
    use wm_core::check::{assert_policy_conforms, default_spaces};

    #[test]
    fn passes_the_conformance_suite() {
        assert_policy_conforms("random", |ctx| make(&Json::Null, ctx));
    }

    #[test]
    fn load_rejects_a_corrupt_checkpoint_and_keeps_state() {
        let (input_space, action_space) = default_spaces().remove(0);
        let mut p = RandomPolicy::new(&PolicyContext {
            input_space,
            action_space,
            seed: 0,
            planned_updates: None,
        });
        p.samples_seen = 7;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.json");
        std::fs::write(&path, b"{ not json").unwrap();
        let e = p.load(&path).unwrap_err();
        assert!(e.to_string().contains("not a random-policy checkpoint"), "{e}");
        assert_eq!(p.samples_seen, 7);
    }
}

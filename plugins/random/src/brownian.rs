//! `brownian`: the exploration policy World Models and the paper collect their first data
//! with. Continuous actions follow a clipped random walk, `a <- clip(a + sqrt(1/50) N(0, 1))`
//! per element, started from a uniform draw; discrete actions repeat the previous one with
//! probability 0.9 and are otherwise drawn uniformly. The walk of each batch row is kept
//! between calls (row `i` is env `i` of a vector env) and across episodes.
//! Deterministic mode repeats the current actions.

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

/// Config of `brownian`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BrownianConfig {
    /// Standard deviation of a continuous step. Default `sqrt(1/50)`.
    pub step_std: f64,
    /// Probability that a discrete action repeats. Default 0.9.
    pub repeat: f64,
}

impl Default for BrownianConfig {
    fn default() -> Self {
        BrownianConfig {
            step_std: (1.0f64 / 50.0).sqrt(),
            repeat: 0.9,
        }
    }
}

/// The Brownian exploration policy.
pub struct Brownian {
    cfg: BrownianConfig,
    spec: PolicySpec,
    current: Vec<Tensor>,
}

#[derive(Serialize, Deserialize)]
struct Saved {
    format: String,
    current: Vec<Vec<f64>>,
}

const FORMAT: &str = "wmrun-brownian-v1";

impl Brownian {
    fn next(&self, prev: Option<&Tensor>, rng: &mut ChaCha8Rng) -> Result<Tensor> {
        let space = &self.spec.action_space;
        let Some(prev) = prev else { return Ok(space.sample(rng)) };
        match space {
            Space::Box(b) => {
                let p = prev
                    .as_f32()
                    .ok_or_else(|| Error::Unsupported("brownian needs f32 box actions".into()))?;
                let v = p
                    .iter()
                    .enumerate()
                    .map(|(i, &x)| {
                        let y = x as f64 + self.cfg.step_std * standard_normal(rng);
                        y.clamp(b.low.at(i), b.high.at(i)) as f32
                    })
                    .collect();
                Tensor::from_f32(&b.shape, v)
            }
            Space::Discrete { .. } | Space::MultiDiscrete { .. } => {
                if rng.random::<f64>() < self.cfg.repeat {
                    Ok(prev.clone())
                } else {
                    Ok(space.sample(rng))
                }
            }
        }
    }
}

impl Policy for Brownian {
    fn spec(&self) -> PolicySpec {
        self.spec.clone()
    }

    fn act(&mut self, inputs: TensorView<'_>, mode: ActMode) -> Result<ActOutput> {
        let b = *inputs
            .shape()
            .first()
            .ok_or_else(|| Error::Shape("inputs need a batch axis".into()))?;
        let rows: Vec<Tensor> = match mode {
            ActMode::Deterministic => {
                let mut rng = ChaCha8Rng::seed_from_u64(0);
                (0..b)
                    .map(|i| {
                        self.current
                            .get(i)
                            .cloned()
                            .map_or_else(|| self.next(None, &mut rng), Ok)
                    })
                    .collect::<Result<_>>()?
            }
            ActMode::Stochastic { seed } => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let rows: Vec<Tensor> = (0..b)
                    .map(|i| self.next(self.current.get(i), &mut rng))
                    .collect::<Result<_>>()?;
                self.current = rows.clone();
                rows
            }
        };
        let views: Vec<_> = rows.iter().map(|t| t.view()).collect();
        Ok(ActOutput {
            actions: Tensor::stack(&views)?,
            log_probs: vec![0.0; b],
            values: vec![0.0; b],
        })
    }

    fn learn(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let n = batch.get(rollout::REWARDS)?.numel();
        Ok(Metrics::from([("samples".to_string(), n as f64)]))
    }

    fn save(&self, path: &Path) -> Result<()> {
        let current = self
            .current
            .iter()
            .map(|t| (0..t.numel()).map(|i| t.view().get_f64(i)).collect())
            .collect();
        wm_core::write_atomic(
            path,
            &serde_json::to_vec(&Saved {
                format: FORMAT.into(),
                current,
            })?,
        )
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
        let s: Saved = serde_json::from_slice(&bytes)
            .map_err(|e| Error::Io(format!("{} is not a brownian checkpoint ({e})", path.display())))?;
        if s.format != FORMAT {
            return Err(Error::Io(format!(
                "{} has format {:?}, expected {FORMAT:?}",
                path.display(),
                s.format
            )));
        }
        let space = &self.spec.action_space;
        let mut current = Vec::new();
        for v in s.current {
            if v.len() != space.numel() {
                return Err(Error::Shape(format!(
                    "{} holds actions of {} values, this space has {}",
                    path.display(),
                    v.len(),
                    space.numel()
                )));
            }
            let t = match space.dtype() {
                wm_core::DType::F32 => Tensor::from_f32(&space.shape(), v.iter().map(|&x| x as f32).collect())?,
                wm_core::DType::I64 => Tensor::from_i64(&space.shape(), v.iter().map(|&x| x as i64).collect())?,
                wm_core::DType::U8 => Tensor::from_u8(&space.shape(), v.iter().map(|&x| x as u8).collect())?,
            };
            current.push(t);
        }
        self.current = current;
        Ok(())
    }
}

fn make(config: &Json, context: &PolicyContext) -> Result<Box<dyn Policy>> {
    let cfg: BrownianConfig = parse_config(config)?;
    if !(0.0..=1.0).contains(&cfg.repeat) || cfg.step_std < 0.0 {
        return Err(Error::config("repeat", "repeat must be in [0, 1] and step_std >= 0"));
    }
    Ok(Box::new(Brownian {
        cfg,
        spec: PolicySpec {
            input_space: context.input_space.clone(),
            action_space: context.action_space.clone(),
        },
        current: Vec::new(),
    }))
}

/// The `brownian` plugin.
pub const PLUGIN: StaticPlugin = StaticPlugin {
    name: "brownian",
    version: env!("CARGO_PKG_VERSION"),
    description: "Brownian-motion exploration (World Models' data collection policy)",
    factory: Factory::Policy(make),
    resolve_config: resolve_config::<BrownianConfig>,
};

#[cfg(test)]
mod tests {
    use super::*;
    use wm_core::check::assert_policy_conforms;

    #[test]
    fn passes_the_conformance_suite() {
        assert_policy_conforms("brownian", |ctx| make(&Json::Null, ctx));
    }

    #[test]
    fn steps_are_small_and_stay_in_bounds() {
        let ctx = PolicyContext {
            input_space: Space::uniform_box(&[1], wm_core::DType::F32, 0.0, 1.0),
            action_space: Space::box_per_element(&[3], wm_core::DType::F32, vec![-1.0, 0.0, 0.0], vec![1.0; 3]),
            seed: 0,
            planned_updates: None,
        };
        let mut p = make(&Json::Null, &ctx).unwrap();
        let x = Tensor::zeros(wm_core::DType::F32, &[2, 1]);
        let mut prev = p.act(x.view(), ActMode::Stochastic { seed: 0 }).unwrap().actions;
        let mut max_step = 0.0f32;
        for s in 1..500 {
            let a = p.act(x.view(), ActMode::Stochastic { seed: s }).unwrap().actions;
            for (i, (u, v)) in a.as_f32().unwrap().iter().zip(prev.as_f32().unwrap()).enumerate() {
                assert!(ctx.action_space.contains(a.view().row(i / 3).unwrap()));
                max_step = max_step.max((u - v).abs());
            }
            prev = a;
        }
        assert!(max_step < 0.7 && max_step > 0.2, "{max_step}");
    }
}

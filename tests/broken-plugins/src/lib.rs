//! A corpus of deliberately broken env plugins. Each is a small variation of one correct
//! env (`Walker`: a point moving on a line towards +1), broken in one way:
//!
//! - `broken-panic-step`: panics in `step` at the third step;
//! - `broken-nan-reward`: returns a NaN reward at the fifth step;
//! - `broken-wrong-shape`: writes 3 values into its 2-element observation;
//! - `broken-stale-buffer`: writes only the first observation element on `step`, relying on
//!   the buffer still holding the rest from the previous call;
//! - `broken-nondeterministic`: mixes a process-wide counter into its observations while
//!   declaring itself deterministic;
//! - `broken-config`: rejects any config whose `size` is not within 1..=10 (and unknown keys).
//!
//! The library is also an rlib so tests can use the same plugins statically.

use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicU64, Ordering};
use wm_core::plugin::{Factory, Json, parse_config, resolve_config};
use wm_core::{DType, Env, EnvSpec, Error, Info, Result, Space, StaticPlugin, TensorView, TensorViewMut, Transition};

/// How a walker is broken.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// Not broken.
    None,
    /// Panics in step 3.
    PanicStep,
    /// NaN reward at step 5.
    NanReward,
    /// Writes 3 values into a 2-element observation.
    WrongShape,
    /// Writes only element 0 on step.
    StaleBuffer,
    /// Depends on a global counter.
    Nondeterministic,
}

static GLOBAL: AtomicU64 = AtomicU64::new(0);

/// A point on `[-1, 1]` pushed by the action; the observation is `[x, steps / 20]`.
pub struct Walker {
    fault: Fault,
    x: f32,
    steps: u32,
    seed: u64,
}

impl Walker {
    /// A walker with `fault`.
    pub fn new(fault: Fault) -> Self {
        Walker {
            fault,
            x: 0.0,
            steps: 0,
            seed: 0,
        }
    }
}

impl Env for Walker {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            id: "walker".into(),
            observation_space: Space::uniform_box(&[2], DType::F32, -10.0, 10.0),
            action_space: Space::uniform_box(&[1], DType::F32, -1.0, 1.0),
            render_size: None,
            max_episode_steps: Some(20),
            deterministic: true,
            metadata: Info::new(),
        }
    }

    fn reset(&mut self, seed: Option<u64>, _options: &Info, mut obs: TensorViewMut<'_>) -> Result<Info> {
        if let Some(s) = seed {
            self.seed = s;
        }
        self.seed = self
            .seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        self.x = ((self.seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5;
        self.steps = 0;
        obs.write_f32(&[self.x, 0.0])?;
        Ok(Info::new())
    }

    fn step(&mut self, action: TensorView<'_>, mut obs: TensorViewMut<'_>) -> Result<Transition> {
        let a = action.expect_f32("action")?[0].clamp(-1.0, 1.0);
        self.steps += 1;
        self.x = (self.x + 0.1 * a).clamp(-1.0, 1.0);
        let mut reward = a as f64 * 0.1;
        let t = self.steps as f32 / 20.0;
        match self.fault {
            Fault::PanicStep if self.steps == 3 => panic!("walker exploded at step 3"),
            Fault::NanReward if self.steps == 5 => reward = f64::NAN,
            Fault::WrongShape => obs.write_f32(&[self.x, t, 0.0])?,
            Fault::StaleBuffer => obs.as_f32_mut().ok_or_else(|| Error::Shape("f32".into()))?[0] = self.x,
            Fault::Nondeterministic => {
                let g = GLOBAL.fetch_add(1, Ordering::Relaxed) as f32;
                obs.write_f32(&[self.x, t + (g % 7.0) * 1e-3])?;
            }
            _ => obs.write_f32(&[self.x, t])?,
        }
        Ok(Transition {
            reward,
            terminated: self.x >= 1.0,
            truncated: self.steps >= 20 && self.x < 1.0,
            info: Info::new(),
        })
    }
}

fn make_with(fault: Fault) -> Result<Box<dyn Env>> {
    Ok(Box::new(Walker::new(fault)))
}

fn panic_step(_: &Json) -> Result<Box<dyn Env>> {
    make_with(Fault::PanicStep)
}
fn nan_reward(_: &Json) -> Result<Box<dyn Env>> {
    make_with(Fault::NanReward)
}
fn wrong_shape(_: &Json) -> Result<Box<dyn Env>> {
    make_with(Fault::WrongShape)
}
fn stale_buffer(_: &Json) -> Result<Box<dyn Env>> {
    make_with(Fault::StaleBuffer)
}
fn nondeterministic(_: &Json) -> Result<Box<dyn Env>> {
    make_with(Fault::Nondeterministic)
}
fn healthy(_: &Json) -> Result<Box<dyn Env>> {
    make_with(Fault::None)
}

/// Config of `broken-config`.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StrictConfig {
    /// Must be within 1..=10.
    pub size: u32,
}

fn strict(config: &Json) -> Result<Box<dyn Env>> {
    let c: StrictConfig = parse_config(config)?;
    if !(1..=10).contains(&c.size) {
        return Err(Error::config("size", format!("{} is outside 1..=10", c.size)));
    }
    make_with(Fault::None)
}

const fn env(name: &'static str, description: &'static str, f: fn(&Json) -> Result<Box<dyn Env>>) -> StaticPlugin {
    StaticPlugin {
        name,
        version: "0.0.1",
        description,
        factory: Factory::Env(f),
        resolve_config: wm_core::plugin::no_config,
    }
}

/// The corpus (plus `walker`, the unbroken original).
pub const PLUGINS: &[StaticPlugin] = &[
    env("walker", "the unbroken original", healthy),
    env("broken-panic-step", "panics in step 3", panic_step),
    env("broken-nan-reward", "NaN reward at step 5", nan_reward),
    env(
        "broken-wrong-shape",
        "writes 3 values into a 2-element observation",
        wrong_shape,
    ),
    env(
        "broken-stale-buffer",
        "writes only part of its observation buffer",
        stale_buffer,
    ),
    env(
        "broken-nondeterministic",
        "claims determinism, uses a global counter",
        nondeterministic,
    ),
    StaticPlugin {
        name: "broken-config",
        version: "0.0.1",
        description: "rejects configs",
        factory: Factory::Env(strict),
        resolve_config: resolve_config::<StrictConfig>,
    },
];

wm_abi::export_plugins!(PLUGINS);

//! Example of a user-written env plugin: the classic mountain car (Moore 1990, as in
//! gymnasium's `MountainCar-v0`), built as a `cdylib` and used with
//!
//! ```text
//! cargo build -p wmrun-example-custom-env
//! wmrun --plugin target/debug/libwmrun_example_custom_env.so check mountain-car
//! wmrun --plugin target/debug/libwmrun_example_custom_env.so --env mountain-car --policy random
//! ```
//!
//! The whole plugin is this file: a config struct, an `Env` impl, a factory, the plugin
//! list, and one `export_plugins!` line. There is no `unsafe`.

use serde::{Deserialize, Serialize};
use wm_core::plugin::{Factory, Json, parse_config, resolve_config};
use wm_core::{DType, Env, EnvSpec, Error, Info, Result, Space, StaticPlugin, TensorView, TensorViewMut, Transition};

/// Config keys of `mountain-car` (all optional).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Steps before truncation. Default 200.
    pub max_steps: u64,
    /// Engine force. Default 0.001.
    pub force: f64,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            max_steps: 200,
            force: 0.001,
        }
    }
}

/// The mountain car: push left (0), nothing (1) or right (2) to reach the flag at 0.5.
pub struct MountainCar {
    cfg: Config,
    rng: u64,
    pos: f64,
    vel: f64,
    steps: u64,
}

impl MountainCar {
    fn uniform(&mut self) -> f64 {
        // xorshift64*: a generator seeded by reset(seed), so episodes are reproducible.
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        (self.rng.wrapping_mul(0x2545F4914F6CDD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

impl Env for MountainCar {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            id: "mountain-car".into(),
            observation_space: Space::box_per_element(&[2], DType::F32, vec![-1.2, -0.07], vec![0.6, 0.07]),
            action_space: Space::discrete(3),
            render_size: Some([40, 60]),
            max_episode_steps: Some(self.cfg.max_steps),
            deterministic: true,
            metadata: Info::new(),
        }
    }

    fn reset(&mut self, seed: Option<u64>, _options: &Info, mut obs: TensorViewMut<'_>) -> Result<Info> {
        if let Some(s) = seed {
            self.rng = s.wrapping_mul(0x9E3779B97F4A7C15) | 1;
        }
        self.pos = -0.6 + 0.2 * self.uniform();
        self.vel = 0.0;
        self.steps = 0;
        obs.write_f32(&[self.pos as f32, self.vel as f32])?;
        Ok(Info::new())
    }

    fn step(&mut self, action: TensorView<'_>, mut obs: TensorViewMut<'_>) -> Result<Transition> {
        let a = action.as_i64().ok_or_else(|| Error::Shape("actions are i64".into()))?[0];
        if !(0..3).contains(&a) {
            return Err(Error::InvalidValue(format!("action {a} is not 0, 1 or 2")));
        }
        self.vel = (self.vel + (a - 1) as f64 * self.cfg.force - 0.0025 * (3.0 * self.pos).cos()).clamp(-0.07, 0.07);
        self.pos = (self.pos + self.vel).clamp(-1.2, 0.6);
        if self.pos <= -1.2 && self.vel < 0.0 {
            self.vel = 0.0;
        }
        self.steps += 1;
        let terminated = self.pos >= 0.5;
        obs.write_f32(&[self.pos as f32, self.vel as f32])?;
        Ok(Transition {
            reward: -1.0,
            terminated,
            truncated: !terminated && self.steps >= self.cfg.max_steps,
            info: Info::new(),
        })
    }

    fn render(&mut self, mut frame: TensorViewMut<'_>) -> Result<()> {
        let px = frame.as_u8_mut().ok_or_else(|| Error::Shape("frames are u8".into()))?;
        let (h, w) = (40usize, 60usize);
        let car_x = ((self.pos + 1.2) / 1.8 * (w - 1) as f64) as usize;
        for y in 0..h {
            for x in 0..w {
                let xs = -1.2 + 1.8 * x as f64 / (w - 1) as f64;
                let ground = ((0.45 * (3.0 * xs).sin() + 0.55) * (h - 8) as f64) as usize + 4;
                let p = &mut px[((h - 1 - y) * w + x) * 3..][..3];
                let rgb = if x.abs_diff(car_x) <= 1 && y.abs_diff(ground) <= 2 {
                    [220, 40, 40]
                } else if y < ground {
                    [90, 160, 70]
                } else {
                    [200, 220, 240]
                };
                p.copy_from_slice(&rgb);
            }
        }
        Ok(())
    }
}

fn make(config: &Json) -> Result<Box<dyn Env>> {
    let cfg: Config = parse_config(config)?;
    if cfg.max_steps == 0 {
        return Err(Error::config("max_steps", "must be at least 1"));
    }
    Ok(Box::new(MountainCar {
        cfg,
        rng: 1,
        pos: -0.5,
        vel: 0.0,
        steps: 0,
    }))
}

/// The plugins of this library.
pub const PLUGINS: &[StaticPlugin] = &[StaticPlugin {
    name: "mountain-car",
    version: env!("CARGO_PKG_VERSION"),
    description: "classic mountain car (example user plugin)",
    factory: Factory::Env(make),
    resolve_config: resolve_config::<Config>,
}];

wm_abi::export_plugins!(PLUGINS);

//! # reach
//!
//! A point in the square `[-1, 1]²` must reach a goal drawn at random at each reset. It is
//! wmrun's built-in test env: small enough to learn in seconds, so the whole runtime (vector
//! envs, learners, world models, plugins, checkpoints) can be exercised end to end.
//!
//! - Observation (`observation = "vector"`, default): `f32 [4]`, `[x, y, goal_x, goal_y]`.
//!   With `observation = "pixels"`: `u8 [S, S, 3]` (`S = pixel_size`), the rendered scene.
//! - Action: `f32 [2]` velocity in `[-1, 1]²` scaled by `max_speed`, or with `discrete = true`
//!   `Discrete(5)`: stay, +x, -x, +y, -y.
//! - Reward: the decrease of the distance to the goal (so a straight path earns the initial
//!   distance), plus 1 on reaching it within `goal_radius`, which terminates the episode.
//!   A step that would leave the square is clamped to its edge.
//! - Truncation after `max_steps` steps. Deterministic for a given seed and actions.
#![forbid(unsafe_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use wm_core::plugin::{Factory, Json, parse_config, resolve_config};
use wm_core::{DType, Env, EnvSpec, Error, Info, Result, Space, StaticPlugin, TensorView, TensorViewMut, Transition};

/// What the agent observes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Observation {
    /// `[x, y, goal_x, goal_y]` as f32.
    Vector,
    /// The rendered scene, `u8 [pixel_size, pixel_size, 3]`.
    Pixels,
}

/// Configuration of the reach env (TOML section `[env]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReachConfig {
    /// Use `Discrete(5)` actions instead of continuous velocities. Default `false`.
    pub discrete: bool,
    /// `vector` (default) or `pixels`.
    pub observation: Observation,
    /// Side of a pixel observation and of `render()` frames. Default 32.
    pub pixel_size: usize,
    /// Steps before truncation. Default 100.
    pub max_steps: u64,
    /// Distance at which the goal counts as reached. Default 0.1.
    pub goal_radius: f64,
    /// Distance moved per step at full action. Default 0.1.
    pub max_speed: f64,
    /// Seed used if the first reset gives none. Default 0.
    pub seed: u64,
}

impl Default for ReachConfig {
    fn default() -> Self {
        ReachConfig {
            discrete: false,
            observation: Observation::Vector,
            pixel_size: 32,
            max_steps: 100,
            goal_radius: 0.1,
            max_speed: 0.1,
            seed: 0,
        }
    }
}

/// The reach env.
pub struct Reach {
    cfg: ReachConfig,
    rng: ChaCha8Rng,
    pos: [f64; 2],
    goal: [f64; 2],
    steps: u64,
}

impl Reach {
    /// A reach env with `cfg`, validated.
    pub fn new(cfg: ReachConfig) -> Result<Self> {
        if !(8..=512).contains(&cfg.pixel_size) {
            return Err(Error::config(
                "pixel_size",
                format!("{} is outside 8..=512", cfg.pixel_size),
            ));
        }
        if cfg.max_steps == 0 {
            return Err(Error::config("max_steps", "must be at least 1"));
        }
        if !(cfg.goal_radius > 0.0 && cfg.goal_radius < 1.0) {
            return Err(Error::config(
                "goal_radius",
                format!("{} is outside (0, 1)", cfg.goal_radius),
            ));
        }
        if !(cfg.max_speed > 0.0 && cfg.max_speed <= 1.0) {
            return Err(Error::config(
                "max_speed",
                format!("{} is outside (0, 1]", cfg.max_speed),
            ));
        }
        Ok(Reach {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cfg,
            pos: [0.0; 2],
            goal: [0.5; 2],
            steps: 0,
        })
    }

    fn distance(&self) -> f64 {
        ((self.pos[0] - self.goal[0]).powi(2) + (self.pos[1] - self.goal[1]).powi(2)).sqrt()
    }

    fn observe(&self, mut obs: TensorViewMut<'_>) -> Result<()> {
        match self.cfg.observation {
            Observation::Vector => obs.write_f32(&[
                self.pos[0] as f32,
                self.pos[1] as f32,
                self.goal[0] as f32,
                self.goal[1] as f32,
            ]),
            Observation::Pixels => {
                let s = self.cfg.pixel_size;
                let buf = obs
                    .as_u8_mut()
                    .ok_or_else(|| Error::Shape("pixel observations need a u8 buffer".into()))?;
                if buf.len() != s * s * 3 {
                    return Err(Error::Shape(format!(
                        "pixel buffer of {} bytes, expected {}",
                        buf.len(),
                        s * s * 3
                    )));
                }
                self.draw(buf, s);
                Ok(())
            }
        }
    }

    /// Draws the scene into an RGB `size x size` buffer: the goal in green, the agent in red,
    /// with one-pixel anti-aliased edges.
    fn draw(&self, buf: &mut [u8], size: usize) {
        let to_px = |v: f64| (v + 1.0) * 0.5 * size as f64;
        let (gx, gy, ax, ay) = (
            to_px(self.goal[0]),
            to_px(self.goal[1]),
            to_px(self.pos[0]),
            to_px(self.pos[1]),
        );
        let r_goal = (self.cfg.goal_radius * 0.5 * size as f64).max(1.5);
        let r_agent = (0.06 * 0.5 * size as f64).max(1.2);
        for py in 0..size {
            for px in 0..size {
                let (cx, cy) = (px as f64 + 0.5, py as f64 + 0.5);
                let cover =
                    |x: f64, y: f64, r: f64| (r - ((cx - x).powi(2) + (cy - y).powi(2)).sqrt() + 0.5).clamp(0.0, 1.0);
                let mut rgb = [30.0, 30.0, 40.0];
                let g = cover(gx, gy, r_goal);
                let a = cover(ax, ay, r_agent);
                for (c, (gc, ac)) in rgb.iter_mut().zip([(60.0, 230.0), (200.0, 40.0), (80.0, 40.0)]) {
                    *c = *c * (1.0 - g) + gc * g;
                    *c = *c * (1.0 - a) + ac * a;
                }
                let i = ((size - 1 - py) * size + px) * 3;
                for k in 0..3 {
                    buf[i + k] = rgb[k].round() as u8;
                }
            }
        }
    }
}

impl Env for Reach {
    fn spec(&self) -> EnvSpec {
        let s = self.cfg.pixel_size;
        let observation_space = match self.cfg.observation {
            Observation::Vector => Space::uniform_box(&[4], DType::F32, -1.0, 1.0),
            Observation::Pixels => Space::uniform_box(&[s, s, 3], DType::U8, 0.0, 255.0),
        };
        let action_space = if self.cfg.discrete {
            Space::discrete(5)
        } else {
            Space::uniform_box(&[2], DType::F32, -1.0, 1.0)
        };
        let mut metadata = Info::new();
        metadata.insert("reward_threshold".into(), Json::from(1.5));
        EnvSpec {
            id: "reach".into(),
            observation_space,
            action_space,
            render_size: Some([s, s]),
            max_episode_steps: Some(self.cfg.max_steps),
            deterministic: true,
            metadata,
        }
    }

    fn reset(&mut self, seed: Option<u64>, _options: &Info, obs: TensorViewMut<'_>) -> Result<Info> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        self.pos = [self.rng.random_range(-0.9..0.9), self.rng.random_range(-0.9..0.9)];
        loop {
            self.goal = [self.rng.random_range(-0.9..0.9), self.rng.random_range(-0.9..0.9)];
            if self.distance() > 3.0 * self.cfg.goal_radius {
                break;
            }
        }
        self.steps = 0;
        self.observe(obs)?;
        Ok(Info::new())
    }

    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition> {
        let v = if self.cfg.discrete {
            let a = action
                .as_i64()
                .ok_or_else(|| Error::Shape("discrete actions are i64".into()))?[0];
            match a {
                0 => [0.0, 0.0],
                1 => [1.0, 0.0],
                2 => [-1.0, 0.0],
                3 => [0.0, 1.0],
                4 => [0.0, -1.0],
                other => {
                    return Err(Error::InvalidValue(format!("action {other} is outside Discrete(5)")));
                }
            }
        } else {
            let a = action.expect_f32("reach actions")?;
            if a.iter().any(|x| x.is_nan()) {
                return Err(Error::InvalidValue("NaN action".into()));
            }
            [a[0].clamp(-1.0, 1.0) as f64, a[1].clamp(-1.0, 1.0) as f64]
        };
        let before = self.distance();
        for (p, d) in self.pos.iter_mut().zip(v) {
            *p = (*p + d * self.cfg.max_speed).clamp(-1.0, 1.0);
        }
        self.steps += 1;
        let after = self.distance();
        let terminated = after <= self.cfg.goal_radius;
        let reward = before - after + if terminated { 1.0 } else { 0.0 };
        let truncated = !terminated && self.steps >= self.cfg.max_steps;
        self.observe(obs)?;
        Ok(Transition {
            reward,
            terminated,
            truncated,
            info: Info::new(),
        })
    }

    fn render(&mut self, mut frame: TensorViewMut<'_>) -> Result<()> {
        let s = self.cfg.pixel_size;
        let buf = frame
            .as_u8_mut()
            .ok_or_else(|| Error::Shape("render buffers are u8".into()))?;
        self.draw(buf, s);
        Ok(())
    }
}

fn make(config: &Json) -> Result<Box<dyn Env>> {
    Ok(Box::new(Reach::new(parse_config(config)?)?))
}

/// The plugins of this crate: the `reach` env.
pub const PLUGINS: &[StaticPlugin] = &[StaticPlugin {
    name: "reach",
    version: env!("CARGO_PKG_VERSION"),
    description: "a point that must reach a goal in the plane (built-in test env)",
    factory: Factory::Env(make),
    resolve_config: resolve_config::<ReachConfig>,
}];

#[cfg(test)]
mod tests {
    use super::*;
    use wm_core::check::assert_env_conforms;
    use wm_core::{EnvExt, Tensor};

    #[test]
    fn passes_the_conformance_suite_in_every_mode() {
        let configs = [
            serde_json::json!({}),
            serde_json::json!({"discrete": true}),
            serde_json::json!({"observation": "pixels", "pixel_size": 16}),
        ];
        assert_env_conforms("reach", &configs, make);
    }

    #[test]
    fn walking_straight_to_the_goal_pays_the_distance_plus_one() {
        let mut env = Reach::new(ReachConfig::default()).unwrap();
        let (obs, _) = env.reset_owned(Some(3)).unwrap();
        let o = obs.as_f32().unwrap().to_vec();
        let start = env.distance();
        let seen = ((o[0] - o[2]).powi(2) + (o[1] - o[3]).powi(2)).sqrt() as f64;
        assert!((seen - start).abs() < 1e-6, "the observation shows the true positions");
        let mut total = 0.0;
        for _ in 0..100 {
            let d = [env.goal[0] - env.pos[0], env.goal[1] - env.pos[1]];
            let n = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-9);
            let a = Tensor::vector(vec![(d[0] / n) as f32, (d[1] / n) as f32]);
            let (_, t) = env.step_owned(&a).unwrap();
            total += t.reward;
            if t.terminated {
                break;
            }
        }
        let expected = start - env.distance() + 1.0;
        assert!((total - expected).abs() < 1e-9, "{total} vs {expected}");
        assert!(env.distance() <= 0.1);
    }

    #[test]
    fn bad_config_names_the_key() {
        let e = make(&serde_json::json!({"goal_radius": 2.0})).err().unwrap();
        assert!(e.to_string().contains("goal_radius"), "{e}");
        let e = make(&serde_json::json!({"goal_radis": 0.2})).err().unwrap();
        assert!(e.to_string().contains("goal_radis"), "{e}");
    }
}

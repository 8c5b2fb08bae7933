//! `wmrun eval RUN --env gym:CarRacing-v3`: an agent trained on wmrun's `carracing` drives
//! Gymnasium's own CarRacing through the bridge, seen and steered exactly as its training env
//! showed it the road. [`AsTrained`] wraps Gymnasium's env so that it has the trained env's
//! spaces and steps:
//!
//! - **frames**: Gymnasium's `96 x 96` RGB observation, area-averaged to the run's
//!   `frame_size` (64 for the default; wmrun's env draws its 64-pixel view of the same
//!   field directly, anti-aliased, which is close to an area average of the 96-pixel one);
//! - **actions**: the run's action space; `throttle_axis`'s `[steer, throttle]` becomes
//!   Gymnasium's `[steer, gas, brake]` (gas `max(t, 0)`, brake `max(-t, 0)`), the same map as
//!   wmrun's env; `continuous = false` is Gymnasium's own `Discrete(5)`;
//! - **time**: each decision is repeated `frame_skip` times with the rewards summed (ending
//!   early when Gymnasium's episode ends), and an episode is truncated after `max_steps`
//!   decisions (Gymnasium's own limit is 1000 frames, the same episode).
//!
//! Everything else is Gymnasium's: its tracks (its generator seeded by the eval seed, so not
//! the tracks wmrun's env makes from the same seed), its physics, its reward, including the
//! tiles it credits at reset (docs/ENVS.md, bug 1). Grayscale, stacked or vector observations
//! and custom discrete action sets are refused with the key that asks for them.

use crate::agent::make_envs;
use crate::config::RunConfig;
use crate::registry::Registry;
use wm_core::{DType, Env, EnvSpec, Error, Info, Result, Space, Tensor, TensorView, TensorViewMut, Transition};
use wm_env_carracing::{CarRacingConfig, Observation};

/// What the run's env config asks of Gymnasium's env.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Shape {
    frame: usize,
    skip: u32,
    max_steps: u64,
    throttle_axis: bool,
}

/// Gymnasium's CarRacing with the spaces and steps of the run's `carracing` env.
pub struct AsTrained {
    inner: Box<dyn Env>,
    spec: EnvSpec,
    shape: Shape,
    /// Gymnasium's `[96, 96, 3]` frame.
    full: Tensor,
    steps: u64,
}

/// Checks that the run's env config can be shown through Gymnasium's env.
fn shape_of(cfg: &CarRacingConfig) -> Result<Shape> {
    let refuse = |key: &str, why: &str| {
        Err(Error::config(
            format!("env.{key}"),
            format!("{why}: `wmrun eval --env gym:CarRacing-*` shows Gymnasium's RGB frames only"),
        ))
    };
    if cfg.observation != Observation::Pixels {
        return refuse(
            "observation",
            "the run observes vectors, which Gymnasium's env does not give",
        );
    }
    if cfg.grayscale {
        return refuse("grayscale", "the run saw grayscale frames");
    }
    if cfg.frame_stack != 1 {
        return refuse("frame_stack", "the run saw stacked frames");
    }
    if !cfg.discrete_actions.is_empty() {
        return refuse(
            "discrete_actions",
            "the run chose among its own action set, not Gymnasium's five",
        );
    }
    Ok(Shape {
        frame: cfg.frame_size,
        skip: cfg.frame_skip.max(1),
        max_steps: cfg.max_steps,
        throttle_axis: cfg.continuous && cfg.throttle_axis,
    })
}

/// `n` of Gymnasium's `id` (`CarRacing-v3`) envs, each showing itself as the run `config`'s
/// carracing env (`trained` is that env's spec: the agent's spaces).
pub fn gym_envs(
    registry: &Registry,
    config: &RunConfig,
    trained: &EnvSpec,
    id: &str,
    n: usize,
) -> Result<Vec<Box<dyn Env>>> {
    if config.env.name != "carracing" {
        return Err(Error::config(
            "--env",
            format!(
                "`{id}` evaluates runs trained on `carracing`; this run trained on `{}`",
                config.env.name
            ),
        ));
    }
    let cfg: CarRacingConfig = serde_json::from_value(config.env.config.clone())
        .map_err(|e| Error::config("env", format!("the run's carracing config: {e}")))?;
    let shape = shape_of(&cfg)?;
    let mut gym = config.clone();
    gym.env.name = id.to_string();
    gym.env.config = serde_json::json!({
        "kwargs": {
            "continuous": cfg.continuous,
            "domain_randomize": cfg.domain_randomize,
            "lap_complete_percent": cfg.lap_complete_percent,
        },
    });
    let inner = make_envs(registry, &mut gym, n)?;
    inner
        .into_iter()
        .map(|e| AsTrained::new(e, trained.clone(), shape).map(|a| Box::new(a) as Box<dyn Env>))
        .collect()
}

impl AsTrained {
    fn new(inner: Box<dyn Env>, trained: EnvSpec, shape: Shape) -> Result<Self> {
        let gspec = inner.spec();
        let want_actions = match (&trained.action_space, shape.throttle_axis) {
            (Space::Box(_), true) => Space::uniform_box(&[3], DType::F32, 0.0, 1.0).shape(),
            (a, _) => a.shape(),
        };
        if gspec.action_space.shape() != want_actions {
            return Err(Error::Unsupported(format!(
                "`{}` takes actions of shape {:?}, the run's agent gives {:?}: is it CarRacing?",
                gspec.id,
                gspec.action_space.shape(),
                trained.action_space.shape()
            )));
        }
        let full_shape = gspec.observation_space.shape();
        if full_shape.len() != 3 || full_shape[2] != 3 || gspec.observation_space.dtype() != DType::U8 {
            return Err(Error::Unsupported(format!(
                "`{}` observes {:?}: expected Gymnasium's u8 [96, 96, 3] frames",
                gspec.id, full_shape
            )));
        }
        let mut spec = trained;
        spec.id = format!(
            "{} (as trained: {} px, {} frames per decision)",
            gspec.id, shape.frame, shape.skip
        );
        spec.render_size = gspec.render_size;
        spec.deterministic = gspec.deterministic;
        Ok(AsTrained {
            inner,
            spec,
            shape,
            full: Tensor::zeros(DType::U8, &full_shape),
            steps: 0,
        })
    }

    /// Writes the last full frame, area-averaged, into `obs`.
    fn show(&self, mut obs: TensorViewMut<'_>) -> Result<()> {
        let src = self.full.as_u8().expect("u8 frame");
        let (h, w) = (self.full.shape()[0], self.full.shape()[1]);
        let out = obs
            .as_u8_mut()
            .ok_or_else(|| Error::Shape("the trained env's observations are not u8 frames".into()))?;
        area_resize(src, h, w, 3, out, self.shape.frame, self.shape.frame);
        Ok(())
    }
}

impl Env for AsTrained {
    fn spec(&self) -> EnvSpec {
        self.spec.clone()
    }

    fn reset(&mut self, seed: Option<u64>, options: &Info, obs: TensorViewMut<'_>) -> Result<Info> {
        self.steps = 0;
        let info = self.inner.reset(seed, options, self.full.view_mut())?;
        self.show(obs)?;
        Ok(info)
    }

    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition> {
        let gym_action = match (self.shape.throttle_axis, action.as_f32()) {
            (true, Some(a)) if a.len() == 2 => Tensor::from_f32(&[3], vec![a[0], a[1].max(0.0), (-a[1]).max(0.0)])?,
            (true, _) => {
                return Err(Error::Shape(format!(
                    "expected a [steer, throttle] f32 action, got shape {:?}",
                    action.shape()
                )));
            }
            (false, _) => action.to_tensor(),
        };
        let mut total = Transition::default();
        for _ in 0..self.shape.skip {
            let t = self.inner.step(gym_action.view(), self.full.view_mut())?;
            let reward = total.reward + t.reward;
            total = t;
            total.reward = reward;
            if total.done() {
                break;
            }
        }
        self.steps += 1;
        if self.steps >= self.shape.max_steps && !total.done() {
            total.truncated = true;
        }
        self.show(obs)?;
        Ok(total)
    }

    fn render(&mut self, frame: TensorViewMut<'_>) -> Result<()> {
        self.inner.render(frame)
    }

    fn close(&mut self) -> Result<()> {
        self.inner.close()
    }
}

/// Area-averages the `h x w x c` u8 image `src` into `oh x ow x c` `out`: each output pixel is
/// the mean of the input area it covers, partial pixels weighted by their overlap.
pub fn area_resize(src: &[u8], h: usize, w: usize, c: usize, out: &mut [u8], oh: usize, ow: usize) {
    let weights = |n: usize, on: usize| -> Vec<Vec<(usize, f32)>> {
        let scale = n as f32 / on as f32;
        (0..on)
            .map(|o| {
                let (lo, hi) = (o as f32 * scale, (o + 1) as f32 * scale);
                let mut ws = Vec::new();
                let mut i = lo.floor() as usize;
                while (i as f32) < hi && i < n {
                    let overlap = (hi.min(i as f32 + 1.0) - lo.max(i as f32)).max(0.0);
                    if overlap > 0.0 {
                        ws.push((i, overlap / scale));
                    }
                    i += 1;
                }
                ws
            })
            .collect()
    };
    let (wy, wx) = (weights(h, oh), weights(w, ow));
    for (oy, ry) in wy.iter().enumerate() {
        for (ox, rx) in wx.iter().enumerate() {
            for ch in 0..c {
                let mut acc = 0.0f32;
                for &(y, fy) in ry {
                    for &(x, fx) in rx {
                        acc += fy * fx * src[(y * w + x) * c + ch] as f32;
                    }
                }
                out[(oy * ow + ox) * c + ch] = acc.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[test]
    fn area_resize_averages_what_each_pixel_covers() {
        // 3 x 3 -> 2 x 2: each output pixel covers 1.5 x 1.5 inputs.
        let src: Vec<u8> = vec![0, 90, 180, 30, 120, 210, 60, 150, 240];
        let mut out = vec![0u8; 4];
        area_resize(&src, 3, 3, 1, &mut out, 2, 2);
        // Top-left: (1 * 0 + 0.5 * 90 + 0.5 * 30 + 0.25 * 120) / 2.25 = 40.
        assert_eq!(out, vec![40, 160, 80, 200]);
        // A uniform image stays uniform; the same size is a copy.
        let flat = vec![77u8; 96 * 96 * 3];
        let mut small = vec![0u8; 64 * 64 * 3];
        area_resize(&flat, 96, 96, 3, &mut small, 64, 64);
        assert!(small.iter().all(|&v| v == 77));
        let mut same = vec![0u8; 9];
        area_resize(&src, 3, 3, 1, &mut same, 3, 3);
        assert_eq!(same, src);
    }

    /// Gymnasium's CarRacing in miniature: `[96, 96, 3]` frames whose value is the step
    /// count, reward 1 per frame, terminated after `end` frames; it keeps the actions it got.
    struct Fake {
        t: u8,
        end: u8,
        actions: Arc<Mutex<Vec<Vec<f32>>>>,
    }

    fn fake(end: u8) -> (Fake, Arc<Mutex<Vec<Vec<f32>>>>) {
        let actions = Arc::new(Mutex::new(Vec::new()));
        (
            Fake {
                t: 0,
                end,
                actions: actions.clone(),
            },
            actions,
        )
    }

    impl Env for Fake {
        fn spec(&self) -> EnvSpec {
            EnvSpec {
                id: "CarRacing-v3".into(),
                observation_space: Space::uniform_box(&[96, 96, 3], DType::U8, 0.0, 255.0),
                action_space: Space::uniform_box(&[3], DType::F32, 0.0, 1.0),
                render_size: None,
                max_episode_steps: Some(1000),
                deterministic: true,
                metadata: Info::new(),
            }
        }
        fn reset(&mut self, _: Option<u64>, _: &Info, mut obs: TensorViewMut<'_>) -> Result<Info> {
            self.t = 0;
            obs.write_u8(&[0; 96 * 96 * 3])?;
            Ok(Info::new())
        }
        fn step(&mut self, action: TensorView<'_>, mut obs: TensorViewMut<'_>) -> Result<Transition> {
            self.t += 1;
            self.actions.lock().unwrap().push(action.as_f32().unwrap().to_vec());
            obs.write_u8(&[self.t; 96 * 96 * 3])?;
            Ok(Transition {
                reward: 1.0,
                terminated: self.t >= self.end,
                ..Default::default()
            })
        }
    }

    /// Frames are resized, `[steer, throttle]` becomes `[steer, gas, brake]`, each decision
    /// repeats `frame_skip` frames with their rewards summed and stops at the episode's end,
    /// and `max_steps` decisions truncate.
    #[test]
    fn gymnasium_steps_as_the_trained_env() {
        let trained = EnvSpec {
            observation_space: Space::uniform_box(&[64, 64, 3], DType::U8, 0.0, 255.0),
            action_space: Space::uniform_box(&[2], DType::F32, -1.0, 1.0),
            ..fake(0).0.spec()
        };
        let shape = Shape {
            frame: 64,
            skip: 4,
            max_steps: 2,
            throttle_axis: true,
        };
        let (six, got) = fake(6);
        let mut env = AsTrained::new(Box::new(six), trained.clone(), shape).unwrap();
        assert_eq!(env.spec().observation_space.shape(), vec![64, 64, 3]);
        let mut obs = Tensor::zeros(DType::U8, &[64, 64, 3]);
        env.reset(Some(1), &Info::new(), obs.view_mut()).unwrap();
        let t = env
            .step(Tensor::from_f32(&[2], vec![0.5, -0.25]).unwrap().view(), obs.view_mut())
            .unwrap();
        assert_eq!((t.reward, t.done()), (4.0, false));
        assert!(obs.as_u8().unwrap().iter().all(|&v| v == 4), "the 4th frame, resized");
        let t = env
            .step(Tensor::from_f32(&[2], vec![-1.0, 0.75]).unwrap().view(), obs.view_mut())
            .unwrap();
        // Two frames left before Gymnasium's episode ends: the repeat stops there.
        assert_eq!((t.reward, t.terminated, t.truncated), (2.0, true, false));
        // The actions Gymnasium got.
        let mut want = vec![vec![0.5, 0.0, 0.25]; 4];
        want.extend(vec![vec![-1.0, 0.75, 0.0]; 2]);
        assert_eq!(*got.lock().unwrap(), want);
        // A long episode is truncated after max_steps decisions.
        let mut long = AsTrained::new(Box::new(fake(100).0), trained, shape).unwrap();
        long.reset(Some(1), &Info::new(), obs.view_mut()).unwrap();
        let a = Tensor::from_f32(&[2], vec![0.0, 1.0]).unwrap();
        assert!(!long.step(a.view(), obs.view_mut()).unwrap().truncated);
        assert!(long.step(a.view(), obs.view_mut()).unwrap().truncated);
    }

    #[test]
    fn what_gymnasium_cannot_show_is_refused_by_key() {
        let base = CarRacingConfig {
            frame_size: 64,
            frame_skip: 4,
            max_steps: 250,
            throttle_axis: true,
            ..Default::default()
        };
        let s = shape_of(&base).unwrap();
        assert_eq!((s.frame, s.skip, s.max_steps, s.throttle_axis), (64, 4, 250, true));
        for (cfg, key) in [
            (
                CarRacingConfig {
                    grayscale: true,
                    ..base.clone()
                },
                "env.grayscale",
            ),
            (
                CarRacingConfig {
                    frame_stack: 4,
                    ..base.clone()
                },
                "env.frame_stack",
            ),
            (
                CarRacingConfig {
                    observation: Observation::Vector,
                    ..base.clone()
                },
                "env.observation",
            ),
            (
                CarRacingConfig {
                    continuous: false,
                    discrete_actions: vec![[0.0, 1.0, 0.0]],
                    ..base.clone()
                },
                "env.discrete_actions",
            ),
        ] {
            let e = shape_of(&cfg).unwrap_err().to_string();
            assert!(e.contains(key), "{e}");
        }
    }
}

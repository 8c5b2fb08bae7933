//! `dream:<env>`: a world model wrapped as an env. A reset resets the base env with the same
//! seed and encodes its first observation; after that every step happens in latent space:
//! the world model predicts the next latent (sampled from its mixture with `temperature`, from
//! the env's seeded generator), the reward and the done probability. The observation is what
//! a policy sees through the world model, `features(z, state)`, so a policy trained in the
//! dream acts unchanged on the real env behind the same world model.

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use wm_core::plugin::{Json, parse_config};
use wm_core::{
    DType, Env, EnvExt, EnvSpec, Error, Info, Result, Space, Tensor, TensorView, TensorViewMut, Transition, WorldModel,
    WorldModelContext,
};

/// Configuration of a `dream:<env>` env (its `[env]` section).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DreamConfig {
    /// The base env (the part of the name after `dream:`).
    pub id: String,
    /// The base env's config.
    #[serde(default)]
    pub base: Json,
    /// The world-model plugin. Default `vae-mdnrnn`.
    #[serde(default = "default_wm")]
    pub world_model: String,
    /// The world model's config.
    #[serde(default)]
    pub world_model_config: Json,
    /// A checkpoint to load into the world model (from `wmrun train-wm` or a training run).
    #[serde(default)]
    pub checkpoint: Option<PathBuf>,
    /// Sampling temperature of the next latent. Default 1.0.
    #[serde(default = "one")]
    pub temperature: f32,
    /// Predicted done probability above which an episode terminates. Default 0.5.
    #[serde(default = "half")]
    pub done_threshold: f32,
    /// Time limit in steps. Default 1000.
    #[serde(default = "thousand")]
    pub max_steps: u64,
    /// Seed of the first reset when it gives none. Default 0.
    #[serde(default)]
    pub seed: u64,
}

impl DreamConfig {
    /// Parses a `dream:` env's config (its `[env]` section) and checks it.
    pub fn parse(config: &Json) -> Result<Self> {
        let cfg: DreamConfig = parse_config(config)?;
        if cfg.temperature.is_nan() || cfg.temperature <= 0.0 || cfg.max_steps == 0 {
            return Err(Error::config(
                "temperature",
                "temperature must be > 0 and max_steps >= 1",
            ));
        }
        if cfg.id.starts_with("dream:") {
            return Err(Error::config("id", "a dream of a dream is not supported"));
        }
        Ok(cfg)
    }
}

fn default_wm() -> String {
    "vae-mdnrnn".into()
}
fn one() -> f32 {
    1.0
}
fn half() -> f32 {
    0.5
}
fn thousand() -> u64 {
    1000
}

/// The dream env.
pub struct DreamEnv {
    cfg: DreamConfig,
    base: Box<dyn Env>,
    base_spec: EnvSpec,
    wm: Box<dyn WorldModel>,
    feature_dim: usize,
    rng: ChaCha8Rng,
    z: Option<Tensor>,
    state: Option<Tensor>,
    steps: u64,
}

impl DreamEnv {
    /// The dream of `base` (the env `cfg.id` made with `cfg.base`) through the world model
    /// that `world_model` makes for the base env's spaces; the checkpoint `cfg.checkpoint`, if
    /// any, is loaded into it.
    pub fn new(
        cfg: DreamConfig,
        base: Box<dyn Env>,
        world_model: impl FnOnce(&WorldModelContext) -> Result<Box<dyn WorldModel>>,
    ) -> Result<Self> {
        let base_spec = base.spec();
        let ctx = WorldModelContext {
            observation_space: base_spec.observation_space.clone(),
            action_space: base_spec.action_space.clone(),
            seed: cfg.seed,
        };
        let mut wm = world_model(&ctx)?;
        if let Some(p) = &cfg.checkpoint {
            wm.load(p)?;
        }
        let feature_dim = wm.spec().feature_dim;
        Ok(DreamEnv {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cfg,
            base,
            base_spec,
            wm,
            feature_dim,
            z: None,
            state: None,
            steps: 0,
        })
    }

    fn observe(&mut self, mut obs: TensorViewMut<'_>) -> Result<()> {
        let (z, s) = (
            self.z.as_ref().expect("after reset"),
            self.state.as_ref().expect("after reset"),
        );
        let f = self.wm.features(z.view(), s.view())?;
        obs.write_f32(f.as_f32().ok_or_else(|| Error::Shape("features must be f32".into()))?)
    }
}

impl Env for DreamEnv {
    fn spec(&self) -> EnvSpec {
        let render_size = match self.base_spec.observation_space.shape().as_slice() {
            [h, w, 3] if self.base_spec.observation_space.dtype() == DType::U8 => Some([*h, *w]),
            _ => None,
        };
        EnvSpec {
            id: format!("dream:{}", self.cfg.id),
            observation_space: Space::uniform_box(&[self.feature_dim], DType::F32, f64::NEG_INFINITY, f64::INFINITY),
            action_space: self.base_spec.action_space.clone(),
            render_size,
            max_episode_steps: Some(self.cfg.max_steps),
            deterministic: self.base_spec.deterministic,
            metadata: Info::new(),
        }
    }

    fn reset(&mut self, seed: Option<u64>, _options: &Info, obs: TensorViewMut<'_>) -> Result<Info> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let base_seed = seed.unwrap_or_else(|| self.rng.next_u64());
        let (first, _) = self.base.reset_owned(Some(base_seed))?;
        let batch = Tensor::stack(&[first.view()])?;
        self.z = Some(self.wm.encode(batch.view())?);
        self.state = Some(self.wm.initial_state(1)?);
        self.steps = 0;
        self.observe(obs)?;
        Ok(Info::new())
    }

    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition> {
        let a = Tensor::stack(&[action])?;
        let (z, s) = (
            self.z.as_ref().expect("after reset"),
            self.state.as_ref().expect("after reset"),
        );
        let p = self.wm.predict(s.view(), z.view(), a.view())?;
        let next = self.wm.sample(&p, self.cfg.temperature, self.rng.next_u64())?;
        let (reward, done) = (p.reward[0] as f64, p.done[0]);
        self.state = Some(p.state);
        self.z = Some(next);
        self.steps += 1;
        self.observe(obs)?;
        let terminated = done > self.cfg.done_threshold;
        Ok(Transition {
            reward,
            terminated,
            truncated: !terminated && self.steps >= self.cfg.max_steps,
            info: Info::new(),
        })
    }

    fn render(&mut self, mut frame: TensorViewMut<'_>) -> Result<()> {
        let z = self
            .z
            .as_ref()
            .ok_or_else(|| Error::NeedsReset("render before reset".into()))?;
        let img = self.wm.decode(z.view())?;
        frame.write_u8(
            img.as_u8()
                .ok_or_else(|| Error::Shape("decoded frames must be u8".into()))?,
        )
    }

    fn close(&mut self) -> Result<()> {
        self.base.close()
    }
}

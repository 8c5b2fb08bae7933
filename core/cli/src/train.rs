//! The training driver behind `wmrun train`: the paper's loop for any env, world model and
//! policy. Phases, each with a progress bar:
//!
//! 0. **Pretraining** (when `run.pretrain_episodes > 0`, a world model is configured and no
//!    `run.world_model_checkpoint` is given): Brownian rollouts are recorded into
//!    `<run>/pretrain/data`, and the world model is trained on them as `wmrun train-wm` does
//!    (VAE, then LSTM; `run.pretrain_vae_epochs`, `run.pretrain_rnn_epochs`, paper: one each).
//! 1. **Real rollouts**: `rollout_steps` steps from each of `num_envs` envs (`SAME_STEP`
//!    autoreset, every episode seeded from the run seed). The policy sees the env observation,
//!    or with a world model `features(encode(obs), state)`, the recurrent state carried
//!    through each episode by `predict` and reset at episode start.
//! 2. **PPO** (or whatever the policy does): `policy.learn(rollout)`; truncated episodes come
//!    with the inputs of their final observation, for bootstrapping.
//! 3. **Imagination** (`run.imagination`, needs a world model): `imagination_starts` rollouts
//!    of `imagination_horizon` steps in the world model, started from real states of the last
//!    rollout (its latents and recurrent states), rewards and dones predicted, the next
//!    latent sampled from the mixture; every rollout is truncated at the horizon so the
//!    critic's value is added there; a rollout that terminates restarts from another real
//!    state. The policy learns from them with a second `learn` call (metrics `imagined/...`).
//! 4. **World-model update** every `world_model_every` iterations (paper: 10) on the last
//!    rollout's real data: windows of `world_model_seq_len` steps that never cross an
//!    episode end, in batches of `world_model_batch`.
//! 5. A metrics line in `metrics.jsonl`, the same scalars in TensorBoard event files
//!    (`<run>/tensorboard`), `curve.svg` and `curve.png` redrawn, and every
//!    `checkpoint_every` iterations (and at the end) a checkpoint written atomically.
//!
//! **Checkpoints and resume.** A checkpoint holds the policy, the world model and
//! `trainer.json`: counters, the return window and curve, the trainer's generator, and for
//! every env its episode index and the actions of its current episode, with the world
//! model's recurrent state. Every episode is seeded (`VecEnv::with_episode_seeds`), so
//! `wmrun train --resume runs/X` rebuilds each env mid-episode by replaying its actions and
//! continues exactly: the same seed and thread count give the same curve as an
//! uninterrupted run. A run killed at any moment loses at most the work since its last
//! checkpoint; metrics lines written after that checkpoint are dropped on resume.

use crate::config::{RunConfig, RunSection};
use crate::plot;
use crate::registry::Registry;
use crate::rollout::{RealData, Rollout, collect};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use wm_core::batch::rollout;
use wm_core::dataset::{Episode, sequence_batch};
use wm_core::plugin::Json;
use wm_core::vec_env::Replay;
use wm_core::{
    ActMode, DType, EnvSpec, Error, Metrics, PluginKind, Policy, PolicyContext, Result, Space, Tensor, TensorDict,
    TensorView, VecEnv, WorldModel, WorldModelContext,
};

/// The models of an agent: a policy, optionally behind a world model.
pub struct Agent {
    /// The world model turning observations into features, if any.
    pub world_model: Option<Box<dyn WorldModel>>,
    /// The policy.
    pub policy: Box<dyn Policy>,
}

/// Builds `num_envs` envs of a config (resolving its env config in place).
pub fn make_envs(registry: &Registry, config: &mut RunConfig, num_envs: usize) -> Result<Vec<Box<dyn wm_core::Env>>> {
    let (env_entry, env_config) = registry
        .lookup(PluginKind::Env, &config.env.name, &config.env.config)
        .map_err(|e| e.in_section("env"))?;
    config.env.config = env_entry.resolve_config(&env_config).map_err(|e| e.in_section("env"))?;
    (0..num_envs)
        .map(|_| env_entry.make_env(&config.env.config).map_err(|e| e.in_section("env")))
        .collect()
}

/// Builds `num_envs` training envs: [`make_envs`], each behind a
/// [`crate::stall::StallLimit`] when `run.stall_steps > 0`.
pub fn training_envs(
    registry: &Registry,
    config: &mut RunConfig,
    num_envs: usize,
) -> Result<Vec<Box<dyn wm_core::Env>>> {
    let envs = make_envs(registry, config, num_envs)?;
    let limit = config.run.stall_steps;
    Ok(if limit == 0 {
        envs
    } else {
        envs.into_iter()
            .map(|e| Box::new(crate::stall::StallLimit::new(e, limit)) as Box<dyn wm_core::Env>)
            .collect()
    })
}

/// How many times a run of `run` calls `Policy::learn`: one update per iteration of
/// `num_envs x rollout_steps` decisions, two with imagination.
pub fn planned_updates(run: &RunSection) -> u64 {
    let per_iter = (run.num_envs * run.rollout_steps).max(1) as u64;
    run.total_steps.div_ceil(per_iter) * if run.imagination { 2 } else { 1 }
}

/// Builds the world model and policy of a config for an env of `spec`, resolving every
/// plugin config.
pub fn make_agent(registry: &Registry, config: &mut RunConfig, spec: &EnvSpec) -> Result<Agent> {
    let mut world_model = None;
    let mut input_space = spec.observation_space.clone();
    if let Some(w) = &mut config.world_model {
        let (entry, wm_config) = registry
            .lookup(PluginKind::WorldModel, &w.name, &w.config)
            .map_err(|e| e.in_section("world_model"))?;
        w.config = entry
            .resolve_config(&wm_config)
            .map_err(|e| e.in_section("world_model"))?;
        let ctx = WorldModelContext {
            observation_space: spec.observation_space.clone(),
            action_space: spec.action_space.clone(),
            seed: config.run.seed,
        };
        let wm = entry
            .make_world_model(&w.config, &ctx)
            .map_err(|e| e.in_section("world_model"))?;
        input_space = Space::uniform_box(&[wm.spec().feature_dim], DType::F32, f64::NEG_INFINITY, f64::INFINITY);
        world_model = Some(wm);
    } else if config.policy.name == "ppo-latent"
        && spec.observation_space.dtype() == DType::U8
        && spec.observation_space.shape().len() == 3
    {
        return Err(Error::config(
            "world_model",
            format!(
                "ppo-latent learns on a world model's features, and `{}` gives frames: add --world-model vae-mdnrnn \
                 (or use ppo-pixels for the pixel baseline)",
                spec.id
            ),
        ));
    }
    if config.run.imagination && world_model.is_none() {
        return Err(Error::config(
            "run.imagination",
            "imagined rollouts need a world model: set [world_model] (or --world-model), or run.imagination = false",
        ));
    }
    let (pentry, policy_config) = registry
        .lookup(PluginKind::Policy, &config.policy.name, &config.policy.config)
        .map_err(|e| e.in_section("policy"))?;
    config.policy.config = pentry
        .resolve_config(&policy_config)
        .map_err(|e| e.in_section("policy"))?;
    let pctx = PolicyContext {
        input_space,
        action_space: spec.action_space.clone(),
        seed: config.run.seed,
        planned_updates: Some(planned_updates(&config.run)),
    };
    let policy = pentry
        .make_policy(&config.policy.config, &pctx)
        .map_err(|e| e.in_section("policy"))?;
    Ok(Agent { world_model, policy })
}

/// Builds the envs, world model and policy of a config, resolving every plugin config.
pub fn build(registry: &Registry, config: &mut RunConfig, num_envs: usize) -> Result<(VecEnv, Agent)> {
    let envs = make_envs(registry, config, num_envs)?;
    let venv = VecEnv::with_episode_seeds(envs, config.run.env_threads)?;
    let spec = venv.spec().clone();
    let agent = make_agent(registry, config, &spec)?;
    Ok((venv, agent))
}

impl Agent {
    /// The policy inputs for a batch of observations under the given world-model state.
    /// Returns `(inputs, latents)`; latents are `None` without a world model.
    pub fn inputs(&mut self, obs: TensorView<'_>, state: Option<&Tensor>) -> Result<(Tensor, Option<Tensor>)> {
        match (&mut self.world_model, state) {
            (Some(wm), Some(s)) => {
                let n = obs.shape().first().copied().unwrap_or(0);
                let spec = wm.spec();
                let z = wm.encode(obs)?;
                crate::rollout::check_rows(&z, n, spec.latent_dim, "latents")?;
                let f = wm.features(z.view(), s.view())?;
                crate::rollout::check_rows(&f, n, spec.feature_dim, "features")?;
                Ok((f, Some(z)))
            }
            _ => Ok((obs.to_tensor(), None)),
        }
    }

    /// Saves the policy (and world model) into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io(format!("cannot create {}: {e}", dir.display())))?;
        self.policy.save(&dir.join(crate::files::POLICY))?;
        if let Some(wm) = &self.world_model {
            wm.save(&dir.join(crate::files::WORLD_MODEL))?;
        }
        Ok(())
    }

    /// Loads the policy (and world model) from `dir`.
    pub fn load(&mut self, dir: &Path) -> Result<()> {
        self.policy.load(&crate::files::existing(dir, crate::files::POLICY))?;
        if let Some(wm) = &mut self.world_model {
            wm.load(&crate::files::existing(dir, crate::files::WORLD_MODEL))?;
        }
        Ok(())
    }
}

/// Copies rows `rows` of a `[B, ...]` state from `fresh` into `state`.
pub(crate) fn reset_rows(state: &mut Tensor, fresh: &Tensor, rows: &[usize]) -> Result<()> {
    let width = state.numel() / state.shape()[0].max(1);
    let src = fresh
        .as_f32()
        .ok_or_else(|| Error::Shape("world-model states must be f32".into()))?
        .to_vec();
    let dst = state
        .as_f32_mut()
        .ok_or_else(|| Error::Shape("world-model states must be f32".into()))?;
    for &r in rows {
        dst[r * width..(r + 1) * width].copy_from_slice(&src[r * width..(r + 1) * width]);
    }
    Ok(())
}

pub(crate) fn stack(items: &[Tensor]) -> Result<Tensor> {
    let v: Vec<_> = items.iter().map(|t| t.view()).collect();
    Tensor::stack(&v)
}

/// Rows `rows` of a `[B, ...]` tensor, stacked.
pub(crate) fn gather(t: &Tensor, rows: &[usize]) -> Result<Tensor> {
    let v = t.view();
    let r: Vec<_> = rows.iter().map(|&i| v.row(i)).collect::<Result<_>>()?;
    Tensor::stack(&r)
}

/// Statistics over the most recent finished episodes.
#[derive(Default, Clone, Serialize, Deserialize)]
pub struct ReturnWindow {
    window: VecDeque<(f64, u64)>,
    cap: usize,
    /// Episodes finished so far.
    pub total: u64,
}

impl ReturnWindow {
    /// A window over the last `cap` episodes.
    pub fn new(cap: usize) -> Self {
        ReturnWindow {
            window: VecDeque::new(),
            cap,
            total: 0,
        }
    }

    /// Adds an episode.
    pub fn push(&mut self, ret: f64, len: u64) {
        self.total += 1;
        self.window.push_back((ret, len));
        while self.window.len() > self.cap {
            self.window.pop_front();
        }
    }

    /// Mean, median and mean length, or `None` before the first episode.
    pub fn summary(&self) -> Option<(f64, f64, f64)> {
        if self.window.is_empty() {
            return None;
        }
        let n = self.window.len() as f64;
        let mean = self.window.iter().map(|x| x.0).sum::<f64>() / n;
        let mut r: Vec<f64> = self.window.iter().map(|x| x.0).collect();
        r.sort_by(|a, b| a.total_cmp(b));
        let median = if r.len() % 2 == 1 {
            r[r.len() / 2]
        } else {
            (r[r.len() / 2 - 1] + r[r.len() / 2]) / 2.0
        };
        let len = self.window.iter().map(|x| x.1 as f64).sum::<f64>() / n;
        Some((mean, median, len))
    }
}

/// What a finished training run reports.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    /// The run directory.
    pub dir: PathBuf,
    /// Iterations run.
    pub iterations: u64,
    /// Env steps taken.
    pub env_steps: u64,
    /// Mean return over the last episodes (`None` if no episode finished).
    pub mean_return: Option<f64>,
    /// Episodes finished.
    pub episodes: u64,
}

/// A generator's exact position, for checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct RngState {
    seed: Vec<u8>,
    stream: u64,
    /// The 128-bit word position, as a decimal string.
    word_pos: String,
}

impl RngState {
    fn of(r: &ChaCha8Rng) -> Self {
        RngState {
            seed: r.get_seed().to_vec(),
            stream: r.get_stream(),
            word_pos: r.get_word_pos().to_string(),
        }
    }

    fn restore(&self) -> Result<ChaCha8Rng> {
        let seed: [u8; 32] = self
            .seed
            .clone()
            .try_into()
            .map_err(|_| Error::Shape("trainer.json: generator seed must be 32 bytes".into()))?;
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|_| Error::Shape("trainer.json: bad generator position".into()))?;
        let mut r = ChaCha8Rng::from_seed(seed);
        r.set_stream(self.stream);
        r.set_word_pos(pos);
        Ok(r)
    }
}

/// One env's place at a checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct EnvState {
    episode: u64,
    /// The current episode's actions, flattened (f32 or i64 by the action space).
    actions_f32: Vec<f32>,
    actions_i64: Vec<i64>,
    steps: usize,
}

/// `checkpoints/trainer.json`: everything but the models.
#[derive(Clone, Serialize, Deserialize)]
struct TrainerState {
    format: String,
    iteration: u64,
    env_steps: u64,
    returns: ReturnWindow,
    history: Vec<(u64, f64)>,
    rng: RngState,
    envs: Vec<EnvState>,
    /// `[N, S]` world-model states, flattened (empty without a world model).
    wm_state: Vec<f32>,
    wall_time_s: f64,
    /// The best evaluation mean so far (`run.eval_every`), whose agent is `checkpoints/best`.
    #[serde(default)]
    best_eval: Option<f64>,
    /// Seconds spent in evaluations during training (not in `wall_time_s`).
    #[serde(default)]
    eval_time_s: f64,
}

const TRAINER_FORMAT: &str = "wmrun-trainer-v1";

impl TrainerState {
    /// Refuses state that JSON cannot hold: serde_json writes NaN and infinity as `null`,
    /// which would make the checkpoint unreadable later. Names the value.
    fn check_finite(&self) -> Result<()> {
        let bad = |what: String, v: f64| {
            Error::InvalidValue(format!(
                "the training state holds {v} in {what}: the checkpoint was not written (the last complete one stays)"
            ))
        };
        if let Some((i, (r, _))) = self
            .returns
            .window
            .iter()
            .enumerate()
            .find(|(_, (r, _))| !r.is_finite())
        {
            return Err(bad(format!("the return of recent episode {i}"), *r));
        }
        if let Some((at, r)) = self.history.iter().find(|(_, r)| !r.is_finite()) {
            return Err(bad(
                format!("the return of the episode that ended at env step {at}"),
                *r,
            ));
        }
        if let Some((i, v)) = self.wm_state.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(bad(
                format!("element {i} of the world model's recurrent state"),
                *v as f64,
            ));
        }
        for (what, v) in [("wall_time_s", self.wall_time_s), ("eval_time_s", self.eval_time_s)] {
            if !v.is_finite() {
                return Err(bad(what.into(), v));
            }
        }
        if let Some(b) = self.best_eval.filter(|b| !b.is_finite()) {
            return Err(bad("best_eval".into(), b));
        }
        Ok(())
    }
}

/// Tracks each env's current episode for checkpoints.
pub(crate) struct EpisodeLog {
    episode: Vec<u64>,
    actions: Vec<Vec<Tensor>>,
}

impl EpisodeLog {
    fn new(n: usize) -> Self {
        EpisodeLog {
            episode: vec![0; n],
            actions: vec![Vec::new(); n],
        }
    }

    pub(crate) fn record(&mut self, actions: &Tensor, dones: &[bool]) -> Result<()> {
        for (i, &d) in dones.iter().enumerate() {
            if d {
                self.episode[i] += 1;
                self.actions[i].clear();
            } else {
                self.actions[i].push(actions.view().row(i)?.to_tensor());
            }
        }
        Ok(())
    }

    fn states(&self) -> Vec<EnvState> {
        self.episode
            .iter()
            .zip(&self.actions)
            .map(|(&episode, acts)| {
                let mut s = EnvState {
                    episode,
                    actions_f32: vec![],
                    actions_i64: vec![],
                    steps: acts.len(),
                };
                for a in acts {
                    match (a.as_f32(), a.as_i64()) {
                        (Some(f), _) => s.actions_f32.extend_from_slice(f),
                        (_, Some(i)) => s.actions_i64.extend_from_slice(i),
                        _ => {}
                    }
                }
                s
            })
            .collect()
    }

    fn from_states(states: &[EnvState], action_space: &Space) -> Result<(Self, Vec<Replay>)> {
        let shape = action_space.shape();
        let width = action_space.numel();
        let mut log = EpisodeLog::new(states.len());
        let mut replays = Vec::new();
        for (i, s) in states.iter().enumerate() {
            // The step count comes from the file: it must describe the actions the file holds
            // before anything is sized by it.
            let held = match action_space.dtype() {
                DType::I64 => s.actions_i64.len(),
                _ => s.actions_f32.len(),
            };
            if s.steps.checked_mul(width) != Some(held) {
                return Err(Error::Shape(format!(
                    "trainer.json: env {i} records {} steps but holds {held} action values ({width} per step)",
                    s.steps
                )));
            }
            let mut acts = Vec::with_capacity(s.steps);
            for k in 0..s.steps {
                let a = match action_space.dtype() {
                    DType::F32 => Tensor::from_f32(
                        &shape,
                        s.actions_f32.get(k * width..(k + 1) * width).ok_or_else(bad)?.to_vec(),
                    ),
                    DType::I64 => Tensor::from_i64(
                        &shape,
                        s.actions_i64.get(k * width..(k + 1) * width).ok_or_else(bad)?.to_vec(),
                    ),
                    DType::U8 => return Err(Error::Unsupported("resuming with u8 actions".into())),
                }?;
                acts.push(a);
            }
            log.episode[i] = s.episode;
            log.actions[i] = acts.clone();
            replays.push(Replay {
                episode: s.episode,
                actions: acts,
            });
        }
        Ok((log, replays))
    }
}

fn bad() -> Error {
    Error::Shape("trainer.json: the recorded actions do not match the action space".into())
}

pub(crate) fn progress_bar(len: u64, progress: bool, template: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if !progress || std::env::var_os("CI").is_some() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(ProgressStyle::with_template(template).expect("valid template"));
    bar
}

/// Phase 0: Brownian rollouts, then the world model trained on them; returns the checkpoint.
///
/// Each step leaves a marker once it is complete: `pretrain/data/complete.json` after the
/// rollouts (with the env config they came from), `pretrain/pretrain.json` after the world
/// model's training. A run stopped in between continues where it stopped: a dataset
/// without its marker is recorded again from the start, a world model without its marker
/// resumes its training (`train_wm_state.json`).
fn pretrain(registry: &Registry, config: &RunConfig, dir: &Path) -> Result<PathBuf> {
    let run = &config.run;
    let wm = config.world_model.as_ref().expect("called with a world model");
    let out = dir.join("pretrain");
    let ckpt = crate::files::existing(&out, crate::files::WORLD_MODEL);
    let source = serde_json::json!({
        "env": config.env.name,
        "env_config": config.env.config,
        "episodes": run.pretrain_episodes,
        "seed": run.seed,
    });
    let done = out.join("pretrain.json");
    if done.exists() && ckpt.exists() {
        return Ok(ckpt);
    }
    let data = out.join("data");
    let data_done = data.join("complete.json");
    match std::fs::read(&data_done) {
        Ok(bytes) => {
            let had: Json = serde_json::from_slice(&bytes).map_err(|e| {
                Error::Io(format!(
                    "{} is corrupt ({e}): delete {} to record it again",
                    data_done.display(),
                    data.display()
                ))
            })?;
            if had != source {
                return Err(Error::other(format!(
                    "{} was recorded for another env config or pretraining ({}), not this run's ({}): \
                     delete {} to record it again",
                    data.display(),
                    had,
                    source,
                    data.display()
                )));
            }
        }
        Err(_) => {
            // Nothing, or an interrupted recording: start it again from the beginning.
            if data.exists() {
                std::fs::remove_dir_all(&data)
                    .map_err(|e| Error::Io(format!("cannot clear the unfinished {}: {e}", data.display())))?;
            }
            eprintln!(
                "pretraining: recording {} Brownian episodes into {}",
                run.pretrain_episodes,
                data.display()
            );
            crate::collect::collect(
                registry,
                &crate::collect::CollectOptions {
                    env: config.env.name.clone(),
                    env_config: config.env.config.clone(),
                    policy: "brownian".into(),
                    policy_config: Json::Null,
                    episodes: run.pretrain_episodes,
                    num_envs: run.num_envs.min(run.pretrain_episodes),
                    threads: run.env_threads,
                    seed: run.seed ^ 0x7072_6574,
                    chunk_episodes: 8,
                    out: data.clone(),
                    progress: run.progress,
                },
            )?;
            wm_core::write_atomic(&data_done, serde_json::to_string_pretty(&source)?.as_bytes())?;
        }
    }
    eprintln!("pretraining: training `{}` on them into {}", wm.name, out.display());
    let resume = out.join("train_wm_state.json").exists() && ckpt.exists();
    if !resume {
        // What an attempt killed before its first epoch left behind.
        for f in crate::files::names(crate::files::WORLD_MODEL).chain(["train_wm_state.json", "train_wm.jsonl"]) {
            let _ = std::fs::remove_file(out.join(f));
        }
    }
    crate::train_wm::train_wm(
        registry,
        &crate::train_wm::TrainWmOptions {
            data,
            world_model: wm.name.clone(),
            config: wm.config.clone(),
            out: out.clone(),
            seed: run.seed,
            seq_len: run.world_model_seq_len,
            batch: run.world_model_batch,
            vae_epochs: run.pretrain_vae_epochs,
            rnn_epochs: run.pretrain_rnn_epochs,
            patience: 3,
            // A pretraining interrupted earlier continues where it stopped.
            resume,
            progress: run.progress,
        },
    )?;
    wm_core::write_atomic(&done, serde_json::to_string_pretty(&source)?.as_bytes())?;
    Ok(ckpt)
}

/// Evaluation seconds of this process (those before a resume are already out of the saved
/// wall time).
fn eval_time_since(eval_time: f64, saved: &Option<TrainerState>) -> f64 {
    eval_time - saved.as_ref().map_or(0.0, |s| s.eval_time_s)
}

/// Saves `agent` as `<run>/checkpoints/best`, replacing the previous best only once the new
/// one is complete.
fn save_best(agent: &Agent, dir: &Path) -> Result<()> {
    let root = dir.join("checkpoints");
    let tmp = root.join("best.tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    agent.save(&tmp)?;
    let best = root.join("best");
    let old = root.join("best.old");
    let _ = std::fs::remove_dir_all(&old);
    if best.exists() {
        std::fs::rename(&best, &old).map_err(|e| Error::Io(format!("cannot replace {}: {e}", best.display())))?;
    }
    std::fs::rename(&tmp, &best).map_err(|e| Error::Io(format!("cannot write {}: {e}", best.display())))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// Env steps recorded for pretraining in `<run>/pretrain/data` (0 if there is none).
fn pretrain_steps(dir: &Path) -> u64 {
    let data = dir.join("pretrain").join("data");
    wm_core::dataset::chunk_paths(&data)
        .unwrap_or_default()
        .iter()
        .filter_map(|p| wm_core::dataset::read_header(p).ok())
        .map(|h| h.episode_lengths.iter().map(|&n| n as u64).sum::<u64>())
        .sum()
}

/// Episode segments of the last rollout, for `sequence_batch`: one per env and episode part.
fn segments(d: &RealData, n: usize) -> Result<Vec<Episode>> {
    let t_len = d.obs.len();
    let mut out = Vec::new();
    for i in 0..n {
        let mut start = 0;
        for t in 0..t_len {
            if d.dones[t * n + i] || t + 1 == t_len {
                let steps = start..=t;
                let mut obs: Vec<TensorView<'_>> =
                    steps.clone().map(|k| d.obs[k].view().row(i)).collect::<Result<_>>()?;
                obs.push(d.next_obs[t].view().row(i)?);
                let acts: Vec<TensorView<'_>> = steps
                    .clone()
                    .map(|k| d.actions[k].view().row(i))
                    .collect::<Result<_>>()?;
                out.push(Episode {
                    obs: Tensor::stack(&obs)?,
                    actions: Tensor::stack(&acts)?,
                    rewards: steps.clone().map(|k| d.rewards[k * n + i]).collect(),
                    terminated: steps.map(|k| d.terminated[k * n + i]).collect(),
                });
                start = t + 1;
            }
        }
    }
    Ok(out)
}

/// Phase 4: the world model learns from the last rollout's windows.
fn update_world_model(
    wm: &mut dyn WorldModel,
    d: &RealData,
    n: usize,
    run: &crate::config::RunSection,
    rng: &mut ChaCha8Rng,
) -> Result<Metrics> {
    let eps = segments(d, n)?;
    let l = run.world_model_seq_len;
    let mut starts = Vec::new();
    for (e, ep) in eps.iter().enumerate() {
        if ep.len() >= l {
            let offset = rng.random_range(0..=(ep.len() - l) % l);
            starts.extend((offset..=ep.len() - l).step_by(l).map(|s| (e, s)));
        }
    }
    for i in (1..starts.len()).rev() {
        starts.swap(i, rng.random_range(0..=i));
    }
    let mut sum = Metrics::new();
    let batches: Vec<&[(usize, usize)]> = starts.chunks(run.world_model_batch).collect();
    for b in &batches {
        let m = wm.train(&sequence_batch(&eps, l, b)?)?;
        for (k, v) in m {
            *sum.entry(k).or_insert(0.0) += v / batches.len() as f64;
        }
    }
    sum.insert("sequences".into(), starts.len() as f64);
    Ok(sum)
}

/// Phase 3: imagined rollouts from real states of the last rollout, as a rollout batch.
fn imagine(
    agent: &mut Agent,
    d: &RealData,
    n: usize,
    run: &crate::config::RunSection,
    rng: &mut ChaCha8Rng,
) -> Result<TensorDict> {
    let wm = agent.world_model.as_mut().expect("imagination needs a world model");
    let action_space = wm.spec().action_space;
    let (h, m) = (run.imagination_horizon, run.imagination_starts);
    let t_len = d.latents.len();
    let pick = |rng: &mut ChaCha8Rng| (rng.random_range(0..t_len), rng.random_range(0..n));
    let starts: Vec<(usize, usize)> = (0..m).map(|_| pick(rng)).collect();
    let row = |v: &[Tensor], (t, i): (usize, usize)| -> Result<Tensor> { v[t].view().row(i).map(|r| r.to_tensor()) };
    let mut z = stack(&starts.iter().map(|&s| row(&d.latents, s)).collect::<Result<Vec<_>>>()?)?;
    let mut s = stack(&starts.iter().map(|&s| row(&d.states, s)).collect::<Result<Vec<_>>>()?)?;
    let (mut inputs, mut actions) = (Vec::with_capacity(h), Vec::with_capacity(h));
    let (mut log_probs, mut values, mut rewards, mut terminated, mut truncated) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut trunc_index, mut trunc_inputs) = (Vec::new(), Vec::new());
    for step in 0..h {
        let f = wm.features(z.view(), s.view())?;
        let out = agent.policy.act(f.view(), ActMode::Stochastic { seed: rng.random() })?;
        crate::rollout::check_act(&out, m, &action_space)?;
        let p = wm.predict(s.view(), z.view(), out.actions.view())?;
        let next = wm.sample(&p, run.imagination_temperature as f32, rng.random())?;
        let ended: Vec<bool> = p
            .done
            .iter()
            .map(|&q| q as f64 > run.imagination_done_threshold)
            .collect();
        if let Some(i) = p.reward.iter().position(|r| !r.is_finite()) {
            return Err(Error::InvalidValue(format!(
                "the world model predicted a reward of {} in imagination (row {i})",
                p.reward[i]
            )));
        }
        let (mut z_next, mut s_next) = (next, p.state);
        if step + 1 == h {
            let f_end = wm.features(z_next.view(), s_next.view())?;
            for (i, &e) in ended.iter().enumerate() {
                if !e {
                    trunc_index.push((step * m + i) as i64);
                    trunc_inputs.push(f_end.view().row(i)?.to_tensor());
                }
            }
        } else {
            // A terminated imagined episode restarts from another real state (SAME_STEP).
            let restart: Vec<usize> = (0..m).filter(|&i| ended[i]).collect();
            if !restart.is_empty() {
                let fresh: Vec<(usize, usize)> = restart.iter().map(|_| pick(rng)).collect();
                let zs = stack(&fresh.iter().map(|&x| row(&d.latents, x)).collect::<Result<Vec<_>>>()?)?;
                let ss = stack(&fresh.iter().map(|&x| row(&d.states, x)).collect::<Result<Vec<_>>>()?)?;
                let idx: Vec<usize> = (0..restart.len()).collect();
                for (k, &i) in restart.iter().enumerate() {
                    copy_row(&mut z_next, i, &gather(&zs, &idx[k..=k])?)?;
                    copy_row(&mut s_next, i, &gather(&ss, &idx[k..=k])?)?;
                }
            }
        }
        inputs.push(f);
        actions.push(out.actions);
        log_probs.extend(out.log_probs);
        values.extend(out.values);
        rewards.extend(p.reward.iter().copied());
        terminated.extend(ended.iter().map(|&e| e as u8));
        truncated.extend((0..m).map(|i| (step + 1 == h && !ended[i]) as u8));
        z = z_next;
        s = s_next;
    }
    let next_inputs = wm.features(z.view(), s.view())?;
    let k = trunc_index.len();
    let trunc = if k == 0 {
        let mut shape = vec![0];
        shape.extend_from_slice(&next_inputs.shape()[1..]);
        Tensor::zeros(DType::F32, &shape)
    } else {
        stack(&trunc_inputs)?
    };
    Ok(TensorDict::new()
        .with(rollout::INPUTS, stack(&inputs)?)
        .with(rollout::ACTIONS, stack(&actions)?)
        .with(rollout::LOG_PROBS, Tensor::from_f32(&[h, m], log_probs)?)
        .with(rollout::VALUES, Tensor::from_f32(&[h, m], values)?)
        .with(rollout::REWARDS, Tensor::from_f32(&[h, m], rewards)?)
        .with(rollout::TERMINATED, Tensor::from_u8(&[h, m], terminated)?)
        .with(rollout::TRUNCATED, Tensor::from_u8(&[h, m], truncated)?)
        .with(rollout::NEXT_INPUTS, next_inputs)
        .with(rollout::TRUNCATED_INDEX, Tensor::from_i64(&[k], trunc_index)?)
        .with(rollout::TRUNCATED_INPUTS, trunc))
}

/// Copies the single row of `src` (`[1, ...]`) into row `i` of `dst`.
pub(crate) fn copy_row(dst: &mut Tensor, i: usize, src: &Tensor) -> Result<()> {
    dst.view_mut().row_mut(i)?.copy_from(src.view().row(0)?)
}

/// Trains as `config` says, writing everything into a new run directory. A run directory
/// that already holds a run is refused (nothing of it is touched): continue it with
/// [`resume`], or use [`train_overwrite`].
pub fn train(registry: &Registry, config: RunConfig) -> Result<TrainSummary> {
    let dir = Path::new(&config.run.out_dir).join(config.run_name());
    if holds_a_run(&dir) {
        return Err(Error::other(format!(
            "{} already holds a run: continue it with `wmrun train --resume {}` (add \
             `--set run.total_steps=N` to train it further), start another with `--set run.name=NEW` \
             (or `--seed N`), or replace it with `--overwrite`",
            dir.display(),
            dir.display()
        )));
    }
    train_with(registry, config, None)
}

/// [`train`], first deleting whatever run is in the run directory.
pub fn train_overwrite(registry: &Registry, config: RunConfig) -> Result<TrainSummary> {
    let dir = Path::new(&config.run.out_dir).join(config.run_name());
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| Error::Io(format!("cannot remove {}: {e}", dir.display())))?;
    }
    train_with(registry, config, None)
}

/// True when `dir` holds anything a run writes.
fn holds_a_run(dir: &Path) -> bool {
    ["config.toml", "metrics.jsonl", "checkpoints", "pretrain"]
        .iter()
        .any(|f| dir.join(f).exists())
}

/// The config keys a resumed run may change (`wmrun train --resume DIR --set KEY=VALUE`):
/// how long it trains and whether it shows progress. Anything else would make the resumed
/// run another run than the one its checkpoints belong to.
pub const RESUME_KEYS: [&str; 2] = ["run.total_steps", "run.progress"];

/// Continues the run in `dir` from its last checkpoint. `sets` (`KEY=VALUE`, keys of
/// [`RESUME_KEYS`] only) are applied to the run's saved config by the same parser as a fresh
/// run's `--set` (e.g. `run.total_steps=960000` to train longer).
pub fn resume(registry: &Registry, dir: &Path, sets: &[String]) -> Result<TrainSummary> {
    for set in sets {
        let key = set.split_once('=').map_or(set.as_str(), |(k, _)| k.trim());
        if !RESUME_KEYS.contains(&key) {
            return Err(Error::config(
                key,
                format!(
                    "a resumed run keeps its config: only {} can be changed",
                    RESUME_KEYS.join(" and ")
                ),
            ));
        }
    }
    let cfg_path = dir.join("config.toml");
    if !cfg_path.exists() {
        return Err(Error::Io(format!(
            "{} has no config.toml: is it a run directory made by `wmrun train`?",
            dir.display()
        )));
    }
    // The same parser as a fresh run's `--set`, so values are typed and checked alike.
    let overrides = crate::config::Overrides {
        sets: sets.to_vec(),
        ..Default::default()
    };
    let mut config = RunConfig::load(Some(&cfg_path), &overrides)?;
    // The run directory stays where it is, even if it was moved since.
    config.run.out_dir = dir.parent().unwrap_or(Path::new(".")).display().to_string();
    config.run.name = Some(dir.file_name().unwrap_or_default().to_string_lossy().into_owned());
    // A run stopped before its first checkpoint (during pretraining, say) starts its
    // training again; pretraining continues where it stopped.
    if !dir.join("checkpoints").join("latest").exists() {
        eprintln!(
            "{} has no checkpoint yet: training starts from the beginning (pretraining continues where it stopped)",
            dir.display()
        );
        let _ = std::fs::remove_file(dir.join("metrics.jsonl"));
        return train_with(registry, config, None);
    }
    let ckpt = latest_checkpoint(dir)?;
    train_with(registry, config, Some(ckpt))
}

/// The directory of a run's latest complete checkpoint (`checkpoints/iter-N`, named by
/// `checkpoints/latest`).
pub fn latest_checkpoint(run_dir: &Path) -> Result<PathBuf> {
    let root = run_dir.join("checkpoints");
    let latest = root.join("latest");
    let name = std::fs::read_to_string(&latest).map_err(|e| {
        Error::Io(format!(
            "{} has no complete checkpoint ({}: {e}); was the run stopped before its first checkpoint?",
            run_dir.display(),
            latest.display()
        ))
    })?;
    let p = root.join(name.trim());
    if !p.is_dir() {
        return Err(Error::Io(format!(
            "{} names {}, which is missing",
            latest.display(),
            p.display()
        )));
    }
    Ok(p)
}

/// Makes `ckpt` the latest checkpoint (an atomic rename of the `latest` pointer), then
/// removes the older ones. Until the pointer moves, the previous checkpoint stays the
/// latest, so a crash while writing never leaves a mix of two checkpoints.
fn commit_checkpoint(run_dir: &Path, ckpt: &Path) -> Result<()> {
    let root = run_dir.join("checkpoints");
    let name = ckpt.file_name().unwrap_or_default().to_string_lossy().into_owned();
    wm_core::write_atomic(&root.join("latest"), name.as_bytes())?;
    if let Ok(entries) = std::fs::read_dir(&root) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if n.starts_with("iter-") && n != name {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    Ok(())
}

fn read_trainer_state(ckpt: &Path) -> Result<TrainerState> {
    let p = ckpt.join("trainer.json");
    let text = std::fs::read_to_string(&p).map_err(|e| {
        Error::Io(format!(
            "cannot read {} ({e}): the run has no complete checkpoint to resume from",
            p.display()
        ))
    })?;
    let st: TrainerState =
        serde_json::from_str(&text).map_err(|e| Error::Io(format!("{} is corrupt ({e})", p.display())))?;
    if st.format != TRAINER_FORMAT {
        return Err(Error::Io(format!(
            "{} is `{}`, expected `{TRAINER_FORMAT}`",
            p.display(),
            st.format
        )));
    }
    Ok(st)
}

/// Keeps the metrics lines of iterations up to `iteration` (work after the last checkpoint
/// of a killed run is redone).
fn truncate_metrics(path: &Path, iteration: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<Json>(l)
                .ok()
                .and_then(|j| j.get("iteration").and_then(|i| i.as_u64()))
                .is_some_and(|i| i <= iteration)
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    wm_core::write_atomic(path, out.as_bytes())
}

/// Redraws `curve.svg` and `curve.png`. A chart that cannot be drawn (no font for its
/// labels) is reported once and training goes on: the curve is a view of metrics.jsonl.
fn draw_curves(dir: &Path, title: &str, history: &[(u64, f64)], smooth: usize) {
    static WARNED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    let drawn = plot::curve(&dir.join("curve.svg"), title, history, smooth)
        .and_then(|_| plot::curve(&dir.join("curve.png"), title, history, smooth));
    if let Err(e) = drawn
        && !WARNED.swap(true, std::sync::atomic::Ordering::Relaxed)
    {
        eprintln!("warning: no learning curve drawn ({e}); metrics.jsonl has every number");
    }
}

fn train_with(registry: &Registry, mut config: RunConfig, resume_from: Option<PathBuf>) -> Result<TrainSummary> {
    let n = config.run.num_envs;
    let dir = Path::new(&config.run.out_dir).join(config.run_name());
    let saved = match &resume_from {
        Some(c) => Some(read_trainer_state(c)?),
        None => None,
    };
    let workers = config.run.workers.count;
    if workers > 0 && !n.is_multiple_of(workers) {
        return Err(Error::config(
            "run.workers.count",
            format!("{workers} workers cannot share run.num_envs = {n} envs evenly; make num_envs a multiple"),
        ));
    }
    // With rollout workers the learner keeps one env only to read the spec.
    let envs = training_envs(registry, &mut config, if workers > 0 { 1 } else { n })?;
    let (mut venv, spec) = if workers > 0 {
        let mut envs = envs;
        let spec = envs[0].spec();
        let _ = envs[0].close();
        (None, spec)
    } else {
        let v = match &saved {
            Some(st) => {
                let space = envs[0].spec().action_space;
                let (_, replays) = EpisodeLog::from_states(&st.envs, &space)?;
                VecEnv::resume(envs, config.run.env_threads, config.run.seed, &replays)?
            }
            None => VecEnv::with_episode_seeds(envs, config.run.env_threads)?,
        };
        let spec: EnvSpec = v.spec().clone();
        (Some(v), spec)
    };
    if config.run.eval_record && config.run.eval_every > 0 && spec.render_size.is_none() {
        return Err(Error::config(
            "run.eval_record",
            format!(
                "env `{}` does not render, so its evaluations cannot be recorded; set it to false",
                spec.id
            ),
        ));
    }
    let mut agent = make_agent(registry, &mut config, &spec)?;
    // Only now, with the envs and the agent made, so a config that fails leaves no empty
    // run directory behind.
    std::fs::create_dir_all(&dir)
        .map_err(|e| Error::Io(format!("cannot create run directory {}: {e}", dir.display())))?;
    let setup_start = Instant::now();
    if saved.is_none() {
        if let Some(wm) = &mut agent.world_model {
            let ckpt = match &config.run.world_model_checkpoint {
                Some(p) => Some(PathBuf::from(p)),
                None if config.run.pretrain_episodes > 0 => Some(pretrain(registry, &config, &dir)?),
                None => None,
            };
            if let Some(p) = ckpt {
                wm.load(&p).map_err(|e| e.in_section("run.world_model_checkpoint"))?;
            }
        }
        let mut to_save = config.clone();
        to_save.run.presets = false;
        wm_core::write_atomic(&dir.join("config.toml"), to_save.to_toml()?.as_bytes())?;
    }
    let run = config.run.clone();
    // Env frames (physics steps): decisions times the env's action repeat, with the world
    // model's pretraining episodes counted too.
    let frame_skip = spec.metadata.get("frame_skip").and_then(|f| f.as_u64()).unwrap_or(1);
    let pretrain_steps = pretrain_steps(&dir);
    let t_len = run.rollout_steps;
    let steps_per_iter = (t_len * n) as u64;
    let iterations = run.total_steps.div_ceil(steps_per_iter);

    let mut rng = ChaCha8Rng::seed_from_u64(run.seed ^ 0x7261_6e64);
    let mut returns = ReturnWindow::new(run.return_window);
    let mut history: Vec<(u64, f64)> = Vec::new();
    let mut env_steps = 0u64;
    let mut first_iteration = 1;
    // A fresh run's wall-clock time includes pretraining, so comparisons with runs that have
    // none (ppo-pixels) are fair.
    let mut wall_before = setup_start.elapsed().as_secs_f64();
    let mut log = EpisodeLog::new(n);
    let mut best_eval: Option<f64> = None;
    let mut eval_time = 0.0f64;
    // The world model's recurrent state of the local envs (the workers keep their own).
    let mut state = match &mut agent.world_model {
        Some(wm) if workers == 0 => Some(wm.initial_state(n)?),
        _ => None,
    };
    match (&saved, &resume_from) {
        (Some(st), Some(ckpt)) => {
            agent.load(ckpt)?;
            if let Some(venv) = &venv
                && !venv.diverged().is_empty()
            {
                eprintln!(
                    "warning: envs {:?} did not replay to their checkpointed state (the env is not deterministic); \
                     they continue from a fresh episode",
                    venv.diverged()
                );
            }
            rng = st.rng.restore()?;
            returns = st.returns.clone();
            history = st.history.clone();
            env_steps = st.env_steps;
            first_iteration = st.iteration + 1;
            wall_before = st.wall_time_s;
            best_eval = st.best_eval;
            eval_time = st.eval_time_s;
            log = EpisodeLog::from_states(&st.envs, &spec.action_space)?.0;
            if let Some(s) = &mut state {
                if s.numel() != st.wm_state.len() {
                    return Err(Error::Shape(
                        "trainer.json: the world-model state has the wrong size".into(),
                    ));
                }
                *s = Tensor::from_f32(s.shape(), st.wm_state.clone())?;
            }
            truncate_metrics(&dir.join("metrics.jsonl"), st.iteration)?;
            eprintln!(
                "resuming {} at iteration {} ({} env steps)",
                dir.display(),
                st.iteration,
                env_steps
            );
        }
        _ => {
            if let Some(venv) = &mut venv {
                venv.reset(Some(run.seed))?;
            }
        }
    }
    let mut remote = if workers > 0 {
        let mut welcome = config.clone();
        welcome.run.presets = false;
        // A resumed run's workers play new episodes, not the first ones again.
        let seed_base = match &saved {
            Some(st) => run.seed ^ st.iteration.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            None => run.seed,
        };
        Some(crate::workers::Remote::start(
            &run,
            welcome.to_toml()?,
            seed_base,
            &dir,
        )?)
    } else {
        None
    };
    let mut metrics_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("metrics.jsonl"))
        .map_err(|e| Error::Io(format!("cannot open metrics file: {e}")))?;
    let mut tb = if run.tensorboard {
        Some(
            wm_tensorboard::EventWriter::create(&dir.join("tensorboard"))
                .map_err(|e| Error::Io(format!("cannot write TensorBoard events in {}: {e}", dir.display())))?,
        )
    } else {
        None
    };
    if let (Some(w), None) = (&mut tb, &saved) {
        // The pretrained world model's pictures, when there are any.
        let png = dir.join("pretrain").join("reconstructions.png");
        if let Ok(bytes) = std::fs::read(&png)
            && bytes.len() > 24
            && bytes.starts_with(b"\x89PNG")
        {
            let be = |i: usize| u32::from_be_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
            w.image_png("world_model/reconstructions", 0, &bytes, be(20), be(16), 3)
                .map_err(|e| Error::Io(format!("cannot write TensorBoard events: {e}")))?;
        }
    }
    let bar = progress_bar(
        iterations * steps_per_iter,
        run.progress,
        "{spinner} train [{elapsed_precise}] {wide_bar} {human_pos}/{human_len} steps ({per_sec}, ETA {eta}) {msg}",
    );
    bar.set_position(env_steps.min(iterations * steps_per_iter));
    let start = Instant::now();

    for iteration in first_iteration..=iterations {
        let iter_start = Instant::now();
        let train_wm = agent.world_model.is_some()
            && run.world_model_every > 0
            && (iteration as usize).is_multiple_of(run.world_model_every);
        // ---- 1. real rollout: here, or from the rollout workers -------------------------------
        let mut worker_metrics = Metrics::new();
        let Rollout {
            batch,
            real,
            episodes,
            n: got,
        } = match (&mut venv, &mut remote) {
            (Some(venv), _) => collect(
                &mut agent,
                venv,
                &mut state,
                Some(&mut log),
                t_len,
                train_wm || run.imagination,
                &mut rng,
                &bar,
            )?,
            (None, Some(remote)) => {
                let seed = rng.random();
                let (r, m) = remote.rollout(&agent, iteration, seed, train_wm, run.imagination, &bar)?;
                worker_metrics = m;
                r
            }
            (None, None) => unreachable!("a run has envs or workers"),
        };
        for ep in &episodes {
            let at = env_steps + (ep.t as u64 + 1) * got as u64;
            returns.push(ep.ret, ep.len);
            history.push((at, ep.ret));
        }
        env_steps += (t_len * got) as u64;
        let rollout_s = iter_start.elapsed().as_secs_f64();

        // ---- 2. learn from it ------------------------------------------------------------------
        let learn_start = Instant::now();
        let policy_metrics = agent.policy.learn(&batch)?;
        drop(batch);

        // ---- 3. imagination -------------------------------------------------------------------
        let mut imagined_metrics = Metrics::new();
        if run.imagination && !real.latents.is_empty() {
            let imagined = imagine(&mut agent, &real, got, &run, &mut rng)?;
            let r = imagined.get(rollout::REWARDS)?.as_f32().unwrap_or(&[]);
            let mean_r = r.iter().map(|&x| x as f64).sum::<f64>() / r.len().max(1) as f64;
            imagined_metrics = agent.policy.learn(&imagined)?;
            imagined_metrics.insert("reward_mean".into(), mean_r);
        }
        let learn_s = learn_start.elapsed().as_secs_f64();

        // ---- 4. world-model update ---------------------------------------------------------
        let wm_start = Instant::now();
        let mut wm_metrics = Metrics::new();
        if train_wm && let Some(wm) = &mut agent.world_model {
            wm_metrics = update_world_model(wm.as_mut(), &real, got, &run, &mut rng)?;
            if let Some(remote) = &mut remote {
                remote.world_model_changed();
            }
        }
        let wm_s = wm_start.elapsed().as_secs_f64();
        drop(real);

        // ---- 5. evaluation on held-out tracks (its time is not training time) ------------------
        let mut eval_metrics = Metrics::new();
        let mut eval_gif = None;
        let eval_now =
            run.eval_every > 0 && ((iteration as usize).is_multiple_of(run.eval_every) || iteration == iterations);
        if eval_now {
            let eval_start = Instant::now();
            let record = run
                .eval_record
                .then(|| dir.join("eval").join(format!("iter-{iteration:08}.gif")));
            if let Some(gif) = &record {
                let parent = gif.parent().expect("a file in eval/");
                std::fs::create_dir_all(parent)
                    .map_err(|e| Error::Io(format!("cannot create {}: {e}", parent.display())))?;
            }
            eval_gif.clone_from(&record);
            let opts = crate::eval::EvalOptions {
                episodes: run.eval_episodes,
                seed: run.eval_seed,
                progress: false,
                record,
                ..Default::default()
            };
            bar.set_message(format!("evaluating on {} tracks", run.eval_episodes));
            let (returns, _) = crate::eval::play(registry, &config, &mut agent, &opts)?;
            let threshold = spec.metadata.get("reward_threshold").and_then(|t| t.as_f64());
            let st = crate::eval::ReturnStats::of(&returns, threshold);
            let mean = st.mean;
            eval_metrics.insert("eval/return_mean".into(), st.mean);
            eval_metrics.insert("eval/return_std".into(), st.std);
            eval_metrics.insert("eval/return_min".into(), st.min);
            if let Some(share) = st.share_at_threshold {
                eval_metrics.insert("eval/share_at_threshold".into(), share);
            }
            if best_eval.is_none_or(|b| mean > b) {
                best_eval = Some(mean);
                save_best(&agent, &dir)?;
            }
            eval_time += eval_start.elapsed().as_secs_f64();
            eval_metrics.insert("time/eval_s".into(), eval_time);
        }

        // ---- 6. metrics, pictures, checkpoints -------------------------------------------------
        let wall = wall_before + start.elapsed().as_secs_f64() - eval_time_since(eval_time, &saved);
        let mut line = serde_json::Map::new();
        let mut scalars: Vec<(String, f64)> = Vec::new();
        line.insert("iteration".into(), Json::from(iteration));
        line.insert("env_steps".into(), Json::from(env_steps));
        line.insert("episodes".into(), Json::from(returns.total));
        let mut put = |k: String, v: f64| {
            line.insert(k.clone(), Json::from(v));
            scalars.push((k, v));
        };
        put("wall_time_s".into(), wall);
        put("frames".into(), ((env_steps + pretrain_steps) * frame_skip) as f64);
        put(
            "steps_per_sec".into(),
            (t_len * got) as f64 / iter_start.elapsed().as_secs_f64().max(1e-9),
        );
        put("time/rollout_s".into(), rollout_s);
        put("time/learn_s".into(), learn_s);
        put("time/world_model_s".into(), wm_s);
        if let Some((mean, median, len)) = returns.summary() {
            put("return_mean".into(), mean);
            put("return_median".into(), median);
            put("length_mean".into(), len);
            bar.set_message(format!("return {mean:.2}"));
        }
        for (k, v) in &policy_metrics {
            put(format!("policy/{k}"), *v);
        }
        for (k, v) in &imagined_metrics {
            put(format!("imagined/{k}"), *v);
        }
        for (k, v) in &wm_metrics {
            put(format!("world_model/{k}"), *v);
        }
        for (k, v) in &worker_metrics {
            put(k.clone(), *v);
        }
        for (k, v) in &eval_metrics {
            put(k.clone(), *v);
        }
        // JSON has no NaN: such values are written as null.
        writeln!(metrics_file, "{}", Json::Object(line))
            .map_err(|e| Error::Io(format!("cannot write metrics: {e}")))?;
        if let Some(w) = &mut tb {
            let v: Vec<(&str, f64)> = scalars
                .iter()
                .filter(|(_, v)| v.is_finite())
                .map(|(k, v)| (k.as_str(), *v))
                .collect();
            w.scalars(env_steps as i64, &v)
                .map_err(|e| Error::Io(format!("cannot write TensorBoard events: {e}")))?;
            // The evaluation's recorded episode, which TensorBoard's image dashboard plays.
            if let Some(gif) = &eval_gif {
                let bytes = std::fs::read(gif).map_err(|e| Error::Io(format!("cannot read {}: {e}", gif.display())))?;
                if bytes.len() >= 10 {
                    let (width, height) = (
                        u16::from_le_bytes([bytes[6], bytes[7]]),
                        u16::from_le_bytes([bytes[8], bytes[9]]),
                    );
                    w.image_gif("eval/episode", env_steps as i64, &bytes, height.into(), width.into())
                        .map_err(|e| Error::Io(format!("cannot write TensorBoard events: {e}")))?;
                }
            }
            w.flush()
                .map_err(|e| Error::Io(format!("cannot write TensorBoard events: {e}")))?;
        }
        let title = format!("{} / {}: episode return", spec.id, config.policy.name);
        draw_curves(&dir, &title, &history, run.return_window.min(20));
        if (run.checkpoint_every > 0 && (iteration as usize).is_multiple_of(run.checkpoint_every))
            || iteration == iterations
        {
            let ckpt = dir.join("checkpoints").join(format!("iter-{iteration:08}"));
            let st = TrainerState {
                format: TRAINER_FORMAT.into(),
                iteration,
                env_steps,
                returns: returns.clone(),
                history: history.clone(),
                rng: RngState::of(&rng),
                envs: if workers > 0 { vec![] } else { log.states() },
                wm_state: state
                    .as_ref()
                    .and_then(|s| s.as_f32().map(|v| v.to_vec()))
                    .unwrap_or_default(),
                wall_time_s: wall,
                best_eval,
                eval_time_s: eval_time,
            };
            st.check_finite()?;
            agent.save(&ckpt)?;
            wm_core::write_atomic(&ckpt.join("trainer.json"), serde_json::to_string(&st)?.as_bytes())?;
            commit_checkpoint(&dir, &ckpt)?;
        }
    }
    bar.finish_and_clear();
    if let Some(venv) = &mut venv {
        venv.close()?;
    }
    if let Some(remote) = remote {
        remote.finish("the run is finished");
    }
    Ok(TrainSummary {
        dir,
        iterations,
        env_steps,
        mean_return: returns.summary().map(|s| s.0),
        episodes: returns.total,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trainer_state_with_absurd_step_counts_is_an_error_not_an_allocation() {
        let space = Space::discrete(5);
        let state = |steps: usize, actions: Vec<i64>| EnvState {
            episode: 3,
            actions_f32: vec![],
            actions_i64: actions,
            steps,
        };
        let (log, replays) = EpisodeLog::from_states(&[state(2, vec![1, 4])], &space).unwrap();
        assert_eq!((log.episode[0], replays[0].actions.len()), (3, 2));
        for bad in [state(usize::MAX, vec![1]), state(1 << 40, vec![]), state(3, vec![1, 4])] {
            let e = EpisodeLog::from_states(&[bad], &space).err().unwrap().to_string();
            assert!(e.contains("trainer.json") && e.contains("action values"), "{e}");
        }
    }
}

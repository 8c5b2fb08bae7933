//! The generic training driver behind `wmrun train`: vector envs, an optional world model
//! that turns observations into policy features, a policy that learns from each rollout,
//! metrics, a learning curve and checkpoints in the run directory.
//!
//! One iteration:
//! 1. collect `rollout_steps` steps from each of `num_envs` envs (`SAME_STEP` autoreset);
//!    the policy sees the env observation, or with a world model `features(encode(obs), state)`,
//!    the state carried through each episode by `predict` and reset at episode start;
//! 2. `policy.learn(rollout)` (names in `wm_core::batch::rollout`; truncated episodes come
//!    with the inputs of their final observation, for bootstrapping);
//! 3. every `world_model_every` iterations, `world_model.train` on the rollout's transitions
//!    (sequences of length 1: `obs[t]`, `action[t]`, the next observation; for a finished
//!    episode the final observation, not the reset one);
//! 4. a metrics line in `metrics.jsonl`, `curve.svg` redrawn, and every `checkpoint_every`
//!    iterations (and at the end) checkpoints written atomically.

use crate::config::RunConfig;
use crate::curve;
use crate::registry::Registry;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use wm_core::batch::{rollout, sequences};
use wm_core::plugin::Json;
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

/// Builds the envs, world model and policy of a config, resolving every plugin config.
pub fn build(registry: &Registry, config: &mut RunConfig, num_envs: usize) -> Result<(VecEnv, Agent)> {
    let (env_entry, env_config) = registry
        .lookup(PluginKind::Env, &config.env.name, &config.env.config)
        .map_err(|e| e.in_section("env"))?;
    config.env.config = env_entry.resolve_config(&env_config).map_err(|e| e.in_section("env"))?;
    let mut envs = Vec::with_capacity(num_envs);
    for _ in 0..num_envs {
        envs.push(
            env_entry
                .make_env(&config.env.config)
                .map_err(|e| e.in_section("env"))?,
        );
    }
    let venv = VecEnv::new(envs, config.run.env_threads)?;
    let spec = venv.spec().clone();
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
    };
    let policy = pentry
        .make_policy(&config.policy.config, &pctx)
        .map_err(|e| e.in_section("policy"))?;
    Ok((venv, Agent { world_model, policy }))
}

impl Agent {
    /// The policy inputs for a batch of observations under the given world-model state.
    /// Returns `(inputs, latents)`; latents are `None` without a world model.
    pub fn inputs(&mut self, obs: TensorView<'_>, state: Option<&Tensor>) -> Result<(Tensor, Option<Tensor>)> {
        match (&mut self.world_model, state) {
            (Some(wm), Some(s)) => {
                let z = wm.encode(obs)?;
                let f = wm.features(z.view(), s.view())?;
                Ok((f, Some(z)))
            }
            _ => Ok((obs.to_tensor(), None)),
        }
    }

    /// Saves the policy (and world model) into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io(format!("cannot create {}: {e}", dir.display())))?;
        self.policy.save(&dir.join("policy.ckpt"))?;
        if let Some(wm) = &self.world_model {
            wm.save(&dir.join("world_model.ckpt"))?;
        }
        Ok(())
    }

    /// Loads the policy (and world model) from `dir`.
    pub fn load(&mut self, dir: &Path) -> Result<()> {
        self.policy.load(&dir.join("policy.ckpt"))?;
        if let Some(wm) = &mut self.world_model {
            wm.load(&dir.join("world_model.ckpt"))?;
        }
        Ok(())
    }
}

/// Copies rows `rows` of a `[B, ...]` state from `fresh` into `state`.
fn reset_rows(state: &mut Tensor, fresh: &Tensor, rows: &[usize]) -> Result<()> {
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

fn stack(items: &[Tensor]) -> Result<Tensor> {
    let v: Vec<_> = items.iter().map(|t| t.view()).collect();
    Tensor::stack(&v)
}

/// Statistics over the most recent finished episodes.
#[derive(Default)]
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

/// Trains as `config` says, writing everything into the run directory.
pub fn train(registry: &Registry, mut config: RunConfig) -> Result<TrainSummary> {
    let num_envs = config.run.num_envs;
    let (mut venv, mut agent) = build(registry, &mut config, num_envs)?;
    let dir = Path::new(&config.run.out_dir).join(config.run_name());
    std::fs::create_dir_all(&dir)
        .map_err(|e| Error::Io(format!("cannot create run directory {}: {e}", dir.display())))?;
    wm_core::write_atomic(&dir.join("config.toml"), config.to_toml()?.as_bytes())?;
    let spec: EnvSpec = venv.spec().clone();
    let run = &config.run;
    let (t_len, n) = (run.rollout_steps, num_envs);
    let steps_per_iter = (t_len * n) as u64;
    let iterations = run.total_steps.div_ceil(steps_per_iter);

    let bar = ProgressBar::new(iterations * steps_per_iter);
    if !run.progress || std::env::var_os("CI").is_some() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} train [{elapsed_precise}] {wide_bar} {human_pos}/{human_len} steps ({per_sec}, ETA {eta}) {msg}",
        )
        .expect("valid template"),
    );

    let mut rng = ChaCha8Rng::seed_from_u64(run.seed ^ 0x7261_6e64);
    venv.reset(Some(run.seed))?;
    let mut state = match &mut agent.world_model {
        Some(wm) => Some(wm.initial_state(n)?),
        None => None,
    };
    let mut returns = ReturnWindow::new(run.return_window);
    let mut metrics_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("metrics.jsonl"))
        .map_err(|e| Error::Io(format!("cannot open metrics file: {e}")))?;
    let mut history: Vec<(u64, f64)> = Vec::new();
    let start = Instant::now();
    let mut env_steps = 0u64;

    for iteration in 1..=iterations {
        let iter_start = Instant::now();
        let mut inputs = Vec::with_capacity(t_len);
        let mut actions = Vec::with_capacity(t_len);
        let (mut log_probs, mut values, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
        let (mut terminated, mut truncated) = (Vec::new(), Vec::new());
        let (mut trunc_index, mut trunc_inputs) = (Vec::new(), Vec::new());
        let (mut wm_obs, mut wm_next, mut wm_act, mut wm_rew, mut wm_done) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let train_wm = agent.world_model.is_some()
            && run.world_model_every > 0
            && (iteration as usize).is_multiple_of(run.world_model_every);

        for t in 0..t_len {
            let obs = venv.observations().clone();
            let (x, z) = agent.inputs(obs.view(), state.as_ref())?;
            let out = agent.policy.act(x.view(), ActMode::Stochastic { seed: rng.random() })?;
            let step = venv.step(out.actions.view())?;
            env_steps += n as u64;
            let done_rows: Vec<usize> = (0..n).filter(|&i| step.done(i)).collect();
            if let (Some(wm), Some(s), Some(z)) = (&mut agent.world_model, &mut state, &z) {
                let pred = wm.predict(s.view(), z.view(), out.actions.view())?;
                *s = pred.state;
                for (i, tr) in step.truncated.iter().enumerate() {
                    if *tr && !step.terminated[i] {
                        let fin = Tensor::stack(&[venv.final_observations().view().row(i)?])?;
                        let zf = wm.encode(fin.view())?;
                        let si = Tensor::stack(&[s.view().row(i)?])?;
                        let f = wm.features(zf.view(), si.view())?;
                        trunc_index.push((t * n + i) as i64);
                        trunc_inputs.push(f.view().row(0)?.to_tensor());
                    }
                }
                if !done_rows.is_empty() {
                    let fresh = wm.initial_state(n)?;
                    reset_rows(s, &fresh, &done_rows)?;
                }
            } else {
                for (i, tr) in step.truncated.iter().enumerate() {
                    if *tr && !step.terminated[i] {
                        trunc_index.push((t * n + i) as i64);
                        trunc_inputs.push(venv.final_observations().view().row(i)?.to_tensor());
                    }
                }
            }
            if train_wm {
                for i in 0..n {
                    wm_obs.push(obs.view().row(i)?.to_tensor());
                    let next = if step.done(i) {
                        venv.final_observations()
                    } else {
                        venv.observations()
                    };
                    wm_next.push(next.view().row(i)?.to_tensor());
                    wm_act.push(out.actions.view().row(i)?.to_tensor());
                    wm_rew.push(step.rewards[i] as f32);
                    wm_done.push(step.terminated[i] as u8);
                }
            }
            inputs.push(x);
            actions.push(out.actions);
            log_probs.extend(out.log_probs);
            values.extend(out.values);
            rewards.extend(step.rewards.iter().map(|&r| r as f32));
            terminated.extend(step.terminated.iter().map(|&d| d as u8));
            truncated.extend(step.truncated.iter().map(|&d| d as u8));
            for ep in venv.drain_episodes() {
                returns.push(ep.episode_return, ep.length);
                history.push((env_steps, ep.episode_return));
            }
            bar.inc(n as u64);
        }
        let obs = venv.observations().clone();
        let (next_inputs, _) = agent.inputs(obs.view(), state.as_ref())?;
        let m = trunc_index.len();
        let mut batch = TensorDict::new()
            .with(rollout::INPUTS, stack(&inputs)?)
            .with(rollout::ACTIONS, stack(&actions)?)
            .with(rollout::LOG_PROBS, Tensor::from_f32(&[t_len, n], log_probs)?)
            .with(rollout::VALUES, Tensor::from_f32(&[t_len, n], values)?)
            .with(rollout::REWARDS, Tensor::from_f32(&[t_len, n], rewards)?)
            .with(rollout::TERMINATED, Tensor::from_u8(&[t_len, n], terminated)?)
            .with(rollout::TRUNCATED, Tensor::from_u8(&[t_len, n], truncated)?)
            .with(rollout::NEXT_INPUTS, next_inputs.clone())
            .with(rollout::TRUNCATED_INDEX, Tensor::from_i64(&[m], trunc_index)?);
        let trunc_tensor = if m == 0 {
            let mut shape = vec![0];
            shape.extend_from_slice(&next_inputs.shape()[1..]);
            Tensor::zeros(next_inputs.dtype(), &shape)
        } else {
            stack(&trunc_inputs)?
        };
        batch.insert(rollout::TRUNCATED_INPUTS, trunc_tensor);
        let policy_metrics = agent.policy.learn(&batch)?;

        let mut wm_metrics = Metrics::new();
        if train_wm {
            let b = wm_obs.len();
            let pairs: Vec<Tensor> = wm_obs
                .iter()
                .zip(&wm_next)
                .map(|(a, c)| Tensor::stack(&[a.view(), c.view()]))
                .collect::<Result<_>>()?;
            let acts: Vec<Tensor> = wm_act
                .iter()
                .map(|a| Tensor::stack(&[a.view()]))
                .collect::<Result<_>>()?;
            let seq = TensorDict::new()
                .with(sequences::OBS, stack(&pairs)?)
                .with(sequences::ACTIONS, stack(&acts)?)
                .with(sequences::REWARDS, Tensor::from_f32(&[b, 1], wm_rew)?)
                .with(sequences::DONES, Tensor::from_u8(&[b, 1], wm_done)?);
            if let Some(wm) = &mut agent.world_model {
                wm_metrics = wm.train(&seq)?;
            }
        }

        let wall = start.elapsed().as_secs_f64();
        let mut line = serde_json::Map::new();
        line.insert("iteration".into(), Json::from(iteration));
        line.insert("env_steps".into(), Json::from(env_steps));
        line.insert("wall_time_s".into(), Json::from(wall));
        line.insert(
            "steps_per_sec".into(),
            Json::from(steps_per_iter as f64 / iter_start.elapsed().as_secs_f64().max(1e-9)),
        );
        line.insert("episodes".into(), Json::from(returns.total));
        if let Some((mean, median, len)) = returns.summary() {
            line.insert("return_mean".into(), Json::from(mean));
            line.insert("return_median".into(), Json::from(median));
            line.insert("length_mean".into(), Json::from(len));
            bar.set_message(format!("return {mean:.2}"));
        }
        for (k, v) in &policy_metrics {
            line.insert(format!("policy/{k}"), Json::from(*v));
        }
        for (k, v) in &wm_metrics {
            line.insert(format!("world_model/{k}"), Json::from(*v));
        }
        writeln!(metrics_file, "{}", Json::Object(line))
            .map_err(|e| Error::Io(format!("cannot write metrics: {e}")))?;
        let title = format!("{} / {}: episode return", spec.id, config.policy.name);
        wm_core::write_atomic(
            &dir.join("curve.svg"),
            curve::svg(&title, &history, config.run.return_window.min(20)).as_bytes(),
        )?;
        if (run.checkpoint_every > 0 && (iteration as usize).is_multiple_of(run.checkpoint_every))
            || iteration == iterations
        {
            agent.save(&dir.join("checkpoints"))?;
            let trainer =
                serde_json::json!({"iteration": iteration, "env_steps": env_steps, "episodes": returns.total});
            wm_core::write_atomic(
                &dir.join("checkpoints").join("trainer.json"),
                trainer.to_string().as_bytes(),
            )?;
        }
    }
    bar.finish_and_clear();
    venv.close()?;
    Ok(TrainSummary {
        dir,
        iterations,
        env_steps,
        mean_return: returns.summary().map(|s| s.0),
        episodes: returns.total,
    })
}

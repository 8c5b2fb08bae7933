//! The training driver behind `wmrun train`: the paper's loop for any env, world model and
//! policy. Phases, each with a progress bar:
//!
//! 0. **Pretraining** (when `pretrain.episodes > 0`, a world model is configured and no
//!    `pretrain.checkpoint` is given): Brownian rollouts are recorded into
//!    `<run>/pretrain/data`, and the world model is trained on them as `wmrun train-wm` does
//!    (VAE, then LSTM; `pretrain.vae_epochs`, `pretrain.rnn_epochs`, paper: one each).
//! 1. **Real rollouts**: `rollout_steps` steps from each of `num_envs` envs (`SAME_STEP`
//!    autoreset, every episode seeded from the run seed). The policy sees the env observation,
//!    or with a world model `features(encode(obs), state)`, the recurrent state carried
//!    through each episode by `predict` and reset at episode start.
//! 2. **PPO** (or whatever the policy does): `policy.learn(rollout)`; truncated episodes come
//!    with the inputs of their final observation, for bootstrapping.
//! 3. **Imagination** (`imagination.enabled`, needs a world model): `imagination.starts`
//!    rollouts of `imagination.horizon` steps in the world model, started from real states of the last
//!    rollout (its latents and recurrent states), rewards and dones predicted, the next
//!    latent sampled from the mixture; every rollout is truncated at the horizon so the
//!    critic's value is added there; a rollout that terminates restarts from another real
//!    state. The policy learns from them with a second `learn` call (metrics `imagined/...`).
//! 4. **Evaluation** every `eval.every` iterations (and at the end): the deterministic
//!    policy on `eval.episodes` held-out tracks, with the world model the policy has just
//!    learnt from (before the update of phase 5); the best-scoring agent is kept as
//!    `checkpoints/best`.
//! 5. **World-model update** every `world_model_training.every` iterations (paper: 10) on
//!    the last rollout's real data: windows of `world_model_training.seq_len` steps that never
//!    cross an episode end, in batches of `world_model_training.batch`. Never in the last
//!    iteration, so the final agent's policy has learnt from its world model's features.
//! 6. A metrics line in `metrics.jsonl`, the same scalars in TensorBoard event files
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

use crate::agent::{make_agent, training_envs};
use crate::checkpoint::{
    EpisodeLog, ReturnWindow, RngState, TRAINER_FORMAT, TrainerState, latest_checkpoint, read_trainer_state, save_best,
    truncate_metrics, write_checkpoint,
};
use crate::config::RunConfig;
use crate::imagine::imagine;
use crate::plot;
use crate::pretrain::{pretrain, pretrain_steps};
use crate::progress::progress_bar;
use crate::refit::{replay_episodes, update_world_model};
use crate::registry::Registry;
use crate::rollout::{Rollout, collect};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use wm_core::batch::rollout;
use wm_core::plugin::Json;
use wm_core::{EnvSpec, Error, Metrics, Result, Tensor, VecEnv};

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

/// Evaluation seconds of this process (those before a resume are already out of the saved
/// wall time).
fn eval_time_since(eval_time: f64, saved: &Option<TrainerState>) -> f64 {
    eval_time - saved.as_ref().map_or(0.0, |s| s.eval_time_s)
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
    if config.eval.record && config.eval.every > 0 && spec.render_size.is_none() {
        return Err(Error::config(
            "eval.record",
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
            let ckpt = match &config.pretrain.checkpoint {
                Some(p) => Some(PathBuf::from(p)),
                None if config.pretrain.episodes > 0 => Some(pretrain(registry, &config, &dir)?),
                None => None,
            };
            if let Some(p) = ckpt {
                wm.load(&p).map_err(|e| e.in_section("pretrain.checkpoint"))?;
            }
        }
        let mut to_save = config.clone();
        to_save.run.presets = false;
        wm_core::write_atomic(&dir.join("config.toml"), to_save.to_toml()?.as_bytes())?;
    }
    let run = config.run.clone();
    let (wmt, imagination, eval) = (
        config.world_model_training.clone(),
        config.imagination.clone(),
        config.eval.clone(),
    );
    let replay = replay_episodes(&config, &dir)?;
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
        // No update in the last iteration: no policy update would follow it, and the run's
        // final agent would pair the policy with features it never saw.
        let train_wm = agent.world_model.is_some()
            && wmt.every > 0
            && (iteration as usize).is_multiple_of(wmt.every)
            && (wmt.until == 0 || env_steps < wmt.until)
            && iteration < iterations;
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
                train_wm || imagination.enabled,
                &mut rng,
                &bar,
            )?,
            (None, Some(remote)) => {
                let seed = rng.random();
                let (r, m) = remote.rollout(&agent, iteration, seed, train_wm, imagination.enabled, &bar)?;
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
        if imagination.enabled && !real.latents.is_empty() {
            let imagined = imagine(&mut agent, &real, got, &imagination, &mut rng)?;
            let r = imagined.get(rollout::REWARDS)?.as_f32().unwrap_or(&[]);
            let mean_r = r.iter().map(|&x| x as f64).sum::<f64>() / r.len().max(1) as f64;
            imagined_metrics = agent.policy.learn(&imagined)?;
            imagined_metrics.insert("reward_mean".into(), mean_r);
        }
        let learn_s = learn_start.elapsed().as_secs_f64();

        // ---- 4. evaluation on held-out tracks (its time is not training time) ------------------
        // Before the world-model update: the agent evaluated (and kept as `best`) is the policy
        // with the world model whose features it has just learnt from.
        let mut eval_metrics = Metrics::new();
        let mut eval_gif = None;
        let eval_now = eval.every > 0 && ((iteration as usize).is_multiple_of(eval.every) || iteration == iterations);
        if eval_now {
            let eval_start = Instant::now();
            let record = eval
                .record
                .then(|| dir.join("eval").join(format!("iter-{iteration:08}.gif")));
            if let Some(gif) = &record {
                let parent = gif.parent().expect("a file in eval/");
                std::fs::create_dir_all(parent)
                    .map_err(|e| Error::Io(format!("cannot create {}: {e}", parent.display())))?;
            }
            eval_gif.clone_from(&record);
            let opts = crate::eval::EvalOptions {
                episodes: eval.episodes,
                seed: eval.seed,
                progress: false,
                record,
                ..Default::default()
            };
            bar.set_message(format!("evaluating on {} tracks", eval.episodes));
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

        // ---- 5. world-model update ---------------------------------------------------------
        let wm_start = Instant::now();
        let mut wm_metrics = Metrics::new();
        if train_wm && let Some(wm) = &mut agent.world_model {
            wm_metrics = update_world_model(wm.as_mut(), &real, got, &replay, &wmt, &mut rng)?;
            if let Some(remote) = &mut remote {
                remote.world_model_changed();
            }
        }
        let wm_s = wm_start.elapsed().as_secs_f64();
        drop(real);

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
            write_checkpoint(&dir, &agent, &st)?;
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

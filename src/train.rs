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
//!
//! The loop is `trainer.rs`'s `Trainer` (setup, one call per iteration, finish); the batch
//! both real rollouts and imagination fill is `buffer.rs`'s `RolloutBuffer`; what each
//! iteration writes is `runlog.rs`.

use crate::checkpoint::latest_checkpoint;
use crate::config::RunConfig;
use crate::registry::Registry;
pub use crate::trainer::TrainSummary;
use crate::trainer::Trainer;
use std::path::{Path, PathBuf};
use wm_core::{Error, Result};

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

/// Sets the run up, runs its iterations, and finishes it ([`Trainer`]).
fn train_with(registry: &Registry, config: RunConfig, resume_from: Option<PathBuf>) -> Result<TrainSummary> {
    let mut trainer = Trainer::setup(registry, config, resume_from)?;
    for iteration in trainer.iterations() {
        trainer.iterate(iteration)?;
    }
    trainer.finish()
}

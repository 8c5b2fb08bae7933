//! Phase 0 of a run: the world model pretrained on Brownian episodes before PPO starts.

use crate::config::RunConfig;
use crate::registry::Registry;
use std::path::{Path, PathBuf};
use wm_core::plugin::Json;
use wm_core::{Error, Result};

/// Phase 0: Brownian rollouts, then the world model trained on them; returns the checkpoint.
///
/// Each step leaves a marker once it is complete: `pretrain/data/complete.json` after the
/// rollouts (with the env config they came from), `pretrain/pretrain.json` after the world
/// model's training. A run stopped in between continues where it stopped: a dataset
/// without its marker is recorded again from the start, a world model without its marker
/// resumes its training (`train_wm_state.json`).
pub(crate) fn pretrain(registry: &Registry, config: &RunConfig, dir: &Path) -> Result<PathBuf> {
    let run = &config.run;
    let wm = config.world_model.as_ref().expect("called with a world model");
    let out = dir.join("pretrain");
    let ckpt = crate::files::existing(&out, crate::files::WORLD_MODEL);
    let source = serde_json::json!({
        "env": config.env.name,
        "env_config": config.env.config,
        "episodes": config.pretrain.episodes,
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
                config.pretrain.episodes,
                data.display()
            );
            crate::collect::collect(
                registry,
                &crate::collect::CollectOptions {
                    env: config.env.name.clone(),
                    env_config: config.env.config.clone(),
                    policy: "brownian".into(),
                    policy_config: Json::Null,
                    episodes: config.pretrain.episodes,
                    num_envs: run.num_envs.min(config.pretrain.episodes),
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
            seq_len: config.world_model_training.seq_len,
            batch: config.world_model_training.batch,
            vae_epochs: config.pretrain.vae_epochs,
            rnn_epochs: config.pretrain.rnn_epochs,
            patience: 3,
            // A pretraining interrupted earlier continues where it stopped.
            resume,
            progress: run.progress,
        },
    )?;
    wm_core::write_atomic(&done, serde_json::to_string_pretty(&source)?.as_bytes())?;
    Ok(ckpt)
}

/// Env steps recorded for pretraining in `<run>/pretrain/data` (0 if there is none).
pub(crate) fn pretrain_steps(dir: &Path) -> u64 {
    let data = dir.join("pretrain").join("data");
    wm_core::dataset::chunk_paths(&data)
        .unwrap_or_default()
        .iter()
        .filter_map(|p| wm_core::dataset::read_header(p).ok())
        .map(|h| h.episode_lengths.iter().map(|&n| n as u64).sum::<u64>())
        .sum()
}

//! `wmrun train-wm`: trains a world model on a dataset made by `wmrun collect`, streaming one
//! chunk file at a time (memory stays bounded by the largest chunk): first the representation
//! (the VAE, `phase` 1), then the dynamics on its latents (the LSTM, `phase` 2). After every
//! epoch the held-out loss is measured without updating (`WorldModel::evaluate`); the best
//! model so far is checkpointed, and a phase stops early after `patience` epochs without
//! improvement. Progress, metrics (`train_wm.jsonl`), pictures (`reconstructions.png`,
//! `dream.gif`) and a resumable state (`train_wm_state.json`) go into the run directory.
//! `--resume` continues from that state and the best checkpoint (weights and optimiser state);
//! a finished run resumed with a larger `--rnn-epochs` trains the dynamics further.
//!
//! Held-out data: the last chunk when there are several, otherwise the last tenth of the
//! episodes of the only chunk (at least one episode).

use crate::pictures::two_rows;
use crate::registry::Registry;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use wm_core::batch::sequences;
use wm_core::dataset::{Episode, chunk_paths, read_chunk, sequence_batch};
use wm_core::plugin::Json;
use wm_core::{Error, Metrics, PluginKind, Result, Tensor, TensorDict, WorldModel, WorldModelContext};

/// Settings of a world-model training run.
#[derive(Clone, Debug)]
pub struct TrainWmOptions {
    /// The dataset directory.
    pub data: PathBuf,
    /// World-model plugin name.
    pub world_model: String,
    /// Its config.
    pub config: Json,
    /// The run directory.
    pub out: PathBuf,
    /// Seed of initialisation and batch order.
    pub seed: u64,
    /// Steps per training sequence.
    pub seq_len: usize,
    /// Sequences per batch.
    pub batch: usize,
    /// Most epochs of the representation phase.
    pub vae_epochs: usize,
    /// Most epochs of the dynamics phase.
    pub rnn_epochs: usize,
    /// Epochs without held-out improvement before a phase stops.
    pub patience: usize,
    /// Continue a run from its saved state.
    pub resume: bool,
    /// Show progress bars.
    pub progress: bool,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct State {
    phase: u8,
    epoch: usize,
    best: Option<f64>,
    bad_epochs: usize,
    finished: bool,
}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct TrainWmSummary {
    /// Best held-out loss of the representation phase.
    pub vae_heldout: Option<f64>,
    /// Best held-out loss of the dynamics phase.
    pub rnn_heldout: Option<f64>,
    /// Files written.
    pub files: Vec<PathBuf>,
}

fn phase_loss(m: &Metrics, phase: u8) -> f64 {
    let keys: &[&str] = if phase == sequences::PHASE_REPRESENTATION {
        &["vae/reconstruction", "vae/kl"]
    } else {
        &[
            "rnn/nll_per_dim",
            "rnn/reward_mse",
            "rnn/done_bce",
            "latent_mse_before_fit",
        ]
    };
    keys.iter().filter_map(|k| m.get(*k)).sum()
}

/// Non-overlapping windows of `t` steps over the episodes long enough, at a random offset.
fn windows(episodes: &[Episode], t: usize, rng: &mut ChaCha8Rng) -> Vec<(usize, usize)> {
    use rand::Rng;
    let mut v = Vec::new();
    for (e, ep) in episodes.iter().enumerate() {
        if ep.len() < t {
            continue;
        }
        let offset = rng.random_range(0..=(ep.len() - t) % t);
        v.extend((offset..=ep.len() - t).step_by(t).map(|s| (e, s)));
    }
    v
}

fn with_phase(mut b: TensorDict, phase: u8) -> Result<TensorDict> {
    b.insert(sequences::PHASE, Tensor::from_u8(&[1], vec![phase])?);
    Ok(b)
}

fn mean_metrics(all: &[Metrics]) -> Metrics {
    let mut out = Metrics::new();
    for m in all {
        for (k, v) in m {
            *out.entry(k.clone()).or_insert(0.0) += v / all.len() as f64;
        }
    }
    out
}

/// Trains as `opts` says.
pub fn train_wm(registry: &Registry, opts: &TrainWmOptions) -> Result<TrainWmSummary> {
    if !opts.resume
        && let Some(f) = crate::files::names(crate::files::WORLD_MODEL)
            .chain(["train_wm_state.json", "train_wm.jsonl"])
            .map(|f| opts.out.join(f))
            .find(|p| p.exists())
    {
        return Err(Error::other(format!(
            "{} already holds a trained world model ({} exists): continue it with `--resume`, \
             or pick another --out",
            opts.out.display(),
            f.display()
        )));
    }
    let chunks = chunk_paths(&opts.data)?;
    if chunks.is_empty() {
        return Err(Error::Io(format!(
            "{} holds no chunk files; record some with `wmrun collect`",
            opts.data.display()
        )));
    }
    let (header, first) = read_chunk(&chunks[0])?;
    let (train_chunks, heldout): (Vec<PathBuf>, Vec<Episode>) = if chunks.len() > 1 {
        let (_, held) = read_chunk(chunks.last().expect("non-empty"))?;
        (chunks[..chunks.len() - 1].to_vec(), held)
    } else {
        let k = (first.len() / 10).max(1).min(first.len().saturating_sub(1));
        if k == 0 {
            return Err(Error::Io(
                "the dataset has one episode: at least two are needed (one is held out)".into(),
            ));
        }
        (chunks.clone(), first[first.len() - k..].to_vec())
    };
    let single_chunk_holdout = chunks.len() == 1;
    let n_held = heldout.len();
    let ctx = WorldModelContext {
        observation_space: header.observation_space.clone(),
        action_space: header.action_space.clone(),
        seed: opts.seed,
    };
    let (entry, cfg) = registry.lookup(PluginKind::WorldModel, &opts.world_model, &opts.config)?;
    let cfg = entry.resolve_config(&cfg).map_err(|e| e.in_section("world_model"))?;
    let mut wm = entry
        .make_world_model(&cfg, &ctx)
        .map_err(|e| e.in_section("world_model"))?;
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::Io(format!("cannot create {}: {e}", opts.out.display())))?;
    let ckpt = crate::files::existing(&opts.out, crate::files::WORLD_MODEL);
    let state_path = opts.out.join("train_wm_state.json");
    let mut state = State {
        phase: sequences::PHASE_REPRESENTATION,
        ..Default::default()
    };
    if opts.resume {
        let bytes = std::fs::read(&state_path)
            .map_err(|e| Error::Io(format!("cannot resume: {}: {e}", state_path.display())))?;
        state = serde_json::from_slice(&bytes)
            .map_err(|e| Error::Io(format!("{} is corrupt: {e}", state_path.display())))?;
        // The state is first saved after an epoch, and the first epoch of a run always saves the
        // checkpoint: without it, the run would go on from a fresh model under the old state.
        if !ckpt.exists() {
            return Err(Error::Io(format!(
                "cannot resume: {} is missing (the state in {} needs it)",
                ckpt.display(),
                state_path.display()
            )));
        }
        wm.load(&ckpt)?;
        // A finished run given more dynamics epochs than it ran trains the dynamics further
        // (unless early stopping ended it); the representation phase, once done, stays done.
        if state.finished
            && state.phase == sequences::PHASE_DYNAMICS
            && state.epoch < opts.rnn_epochs
            && state.bad_epochs < opts.patience.max(1)
        {
            state.finished = false;
        }
    }
    let config_json = serde_json::json!({"world_model": opts.world_model, "config": cfg, "data": opts.data, "seq_len": opts.seq_len, "batch": opts.batch, "seed": opts.seed});
    wm_core::write_atomic(
        &opts.out.join("train_wm_config.json"),
        serde_json::to_string_pretty(&config_json)?.as_bytes(),
    )?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(opts.out.join("train_wm.jsonl"))
        .map_err(|e| Error::Io(format!("cannot open train_wm.jsonl: {e}")))?;
    let mut summary = TrainWmSummary {
        vae_heldout: None,
        rnn_heldout: None,
        files: vec![ckpt.clone()],
    };
    let t = opts.seq_len.max(1);

    while !state.finished {
        let phase = state.phase;
        let max_epochs = if phase == sequences::PHASE_REPRESENTATION {
            opts.vae_epochs
        } else {
            opts.rnn_epochs
        };
        let name = if phase == sequences::PHASE_REPRESENTATION {
            "representation"
        } else {
            "dynamics"
        };
        while state.epoch < max_epochs {
            let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ ((phase as u64) << 32) ^ state.epoch as u64);
            let mut order = train_chunks.clone();
            order.shuffle(&mut rng);
            let bar = ProgressBar::new(order.len() as u64);
            if !opts.progress || std::env::var_os("CI").is_some() {
                bar.set_draw_target(ProgressDrawTarget::hidden());
            }
            bar.set_style(
                ProgressStyle::with_template(&format!("{{spinner}} {name} epoch {}/{max_epochs} [{{elapsed_precise}}] {{wide_bar}} {{pos}}/{{len}} chunks (ETA {{eta}}) {{msg}}", state.epoch + 1))
                    .expect("valid template"),
            );
            let mut train_metrics = Vec::new();
            for path in &order {
                let (_, mut eps) = read_chunk(path)?;
                if single_chunk_holdout {
                    eps.truncate(eps.len() - n_held);
                }
                let mut starts = windows(&eps, t, &mut rng);
                starts.shuffle(&mut rng);
                for b in starts.chunks(opts.batch.max(1)) {
                    let m = wm.train(&with_phase(sequence_batch(&eps, t, b)?, phase)?)?;
                    bar.set_message(format!("loss {:.4}", phase_loss(&m, phase)));
                    train_metrics.push(m);
                }
                bar.inc(1);
            }
            bar.finish_and_clear();
            if train_metrics.is_empty() {
                return Err(Error::Io(format!(
                    "no training episode has {t} steps (the sequence length: `--seq-len`, or \
                     `world_model_training.seq_len` in `wmrun train`); lower it, or collect longer \
                     episodes (`pretrain.episodes` are cut short when the env ends them)"
                )));
            }
            let mut hrng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x6865_6c64);
            let hstarts = windows(&heldout, t, &mut hrng);
            let held: Vec<Metrics> = hstarts
                .chunks(opts.batch.max(1))
                .map(|b| wm.evaluate(&with_phase(sequence_batch(&heldout, t, b)?, phase)?))
                .collect::<Result<_>>()?;
            let train_m = mean_metrics(&train_metrics);
            let held_m = mean_metrics(&held);
            let loss = if held.is_empty() {
                phase_loss(&train_m, phase)
            } else {
                phase_loss(&held_m, phase)
            };
            let improved = state.best.is_none_or(|b| loss < b);
            if improved {
                state.best = Some(loss);
                state.bad_epochs = 0;
                wm.save(&ckpt)?;
            } else {
                state.bad_epochs += 1;
            }
            let mut line = serde_json::Map::new();
            line.insert("phase".into(), Json::from(name));
            line.insert("epoch".into(), Json::from(state.epoch + 1));
            line.insert("heldout_loss".into(), Json::from(loss));
            line.insert("improved".into(), Json::from(improved));
            for (k, v) in &train_m {
                line.insert(format!("train/{k}"), Json::from(*v));
            }
            for (k, v) in &held_m {
                line.insert(format!("heldout/{k}"), Json::from(*v));
            }
            writeln!(log, "{}", Json::Object(line))
                .map_err(|e| Error::Io(format!("cannot write train_wm.jsonl: {e}")))?;
            state.epoch += 1;
            let stop = state.bad_epochs >= opts.patience.max(1);
            wm_core::write_atomic(&state_path, &serde_json::to_vec(&state)?)?;
            if stop {
                break;
            }
        }
        // The next phase starts from the best model of this one.
        if ckpt.exists() {
            wm.load(&ckpt)?;
        }
        if phase == sequences::PHASE_REPRESENTATION {
            summary.vae_heldout = state.best;
            let p = opts.out.join("reconstructions.png");
            draw_reconstructions(wm.as_mut(), &heldout, &p)?;
            summary.files.push(p);
            state = State {
                phase: sequences::PHASE_DYNAMICS,
                ..Default::default()
            };
        } else {
            summary.rnn_heldout = state.best;
            let p = opts.out.join("dream.gif");
            draw_dream(wm.as_mut(), &heldout, &p)?;
            summary.files.push(p);
            state.finished = true;
        }
        wm_core::write_atomic(&state_path, &serde_json::to_vec(&state)?)?;
    }
    Ok(summary)
}

fn is_image(t: &Tensor) -> bool {
    t.shape().len() == 4 && t.dtype() == wm_core::DType::U8
}

/// Eight held-out frames (top) and their reconstructions (bottom), as a PNG.
fn draw_reconstructions(wm: &mut dyn WorldModel, heldout: &[Episode], path: &Path) -> Result<()> {
    let ep = heldout.first().ok_or_else(|| Error::other("no held-out episode"))?;
    if !is_image(&ep.obs) {
        return Ok(());
    }
    let n = ep.obs.shape()[0];
    let picks: Vec<usize> = (0..8).map(|i| i * (n - 1) / 7).collect();
    let frames: Vec<Tensor> = picks
        .iter()
        .map(|&k| ep.obs.view().row(k).map(|r| r.to_tensor()))
        .collect::<Result<_>>()?;
    let batch = Tensor::stack(&frames.iter().map(|f| f.view()).collect::<Vec<_>>())?;
    let z = wm.encode(batch.view())?;
    let rec = wm.decode(z.view())?;
    let recs: Vec<Tensor> = (0..frames.len())
        .map(|i| rec.view().row(i).map(|r| r.to_tensor()))
        .collect::<Result<_>>()?;
    let scale = if frames[0].shape()[0] < 80 { 2 } else { 1 };
    two_rows(&frames, &recs, scale)?.save_png(path)
}

/// An open-loop dream: from the first real frame of a held-out episode, the world model rolls
/// forward on the recorded actions (mixture means, no sampling) and decodes each latent; the
/// GIF shows the real frames (top) above the dream (bottom).
fn draw_dream(wm: &mut dyn WorldModel, heldout: &[Episode], path: &Path) -> Result<()> {
    let ep = heldout.first().ok_or_else(|| Error::other("no held-out episode"))?;
    if !is_image(&ep.obs) {
        return Ok(());
    }
    let steps = ep.len().min(100);
    let first = Tensor::stack(&[ep.obs.view().row(0)?])?;
    let mut z = wm.encode(first.view())?;
    let mut state = wm.initial_state(1)?;
    let mut frames = Vec::with_capacity(steps + 1);
    let scale = if ep.obs.shape()[1] < 80 { 2 } else { 1 };
    for k in 0..=steps {
        let real = ep.obs.view().row(k)?.to_tensor();
        let dreamed = wm.decode(z.view())?.view().row(0)?.to_tensor();
        frames.push(two_rows(&[real], &[dreamed], scale)?.to_tensor());
        if k == steps {
            break;
        }
        let a = Tensor::stack(&[ep.actions.view().row(k)?])?;
        let p = wm.predict(state.view(), z.view(), a.view())?;
        state = p.state;
        z = p.mixture.mean()?;
    }
    crate::pictures::write_gif(path, &frames, 6)
}

//! Phase 4 of a run: the world model refit on the last rollout's real data (windows that
//! never cross an episode end), with windows of the pretraining episodes replayed beside them
//! (`world_model_training.replay`).

use crate::config::RunConfig;
use crate::rollout::RealData;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use wm_core::dataset::{Episode, sequence_batch};
use wm_core::{Error, Metrics, Result, Tensor, TensorView, WorldModel};

/// The pretraining episodes that world-model updates replay (`world_model_training.replay >
/// 0`): the run's own `pretrain/data`, or the `data` folder beside `pretrain.checkpoint`.
pub(crate) fn replay_episodes(config: &RunConfig, dir: &Path) -> Result<Vec<Episode>> {
    let wmt = &config.world_model_training;
    if wmt.replay == 0.0 || wmt.every == 0 || config.world_model.is_none() {
        return Ok(Vec::new());
    }
    let own = dir.join("pretrain").join("data");
    let data = match &config.pretrain.checkpoint {
        _ if own.join("complete.json").exists() => own,
        Some(ckpt) => Path::new(ckpt).parent().unwrap_or(Path::new(".")).join("data"),
        None => own,
    };
    let paths = wm_core::dataset::chunk_paths(&data).map_err(|e| {
        Error::config(
            "world_model_training.replay",
            format!("needs the pretraining episodes, and {e}; pretrain in this run (pretrain.episodes) or set it to 0"),
        )
    })?;
    let mut out = Vec::new();
    for p in &paths {
        out.extend(wm_core::dataset::read_chunk(p)?.1);
    }
    if out.is_empty() {
        return Err(Error::config(
            "world_model_training.replay",
            format!("{} holds no episodes to replay; set it to 0", data.display()),
        ));
    }
    eprintln!(
        "world-model updates replay {} pretraining episodes from {}",
        out.len(),
        data.display()
    );
    Ok(out)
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

/// Phase 4: the world model learns from the last rollout's windows: the first
/// `round(keep * k)` of the `k` batches drawn (`keep` is 1 unless `world_model_training.anneal`
/// shrinks it; the draws do not depend on it).
pub(crate) fn update_world_model(
    wm: &mut dyn WorldModel,
    d: &RealData,
    n: usize,
    replay: &[Episode],
    training: &crate::config::WorldModelTrainingSection,
    keep: f64,
    rng: &mut ChaCha8Rng,
) -> Result<Metrics> {
    let eps = segments(d, n)?;
    let l = training.seq_len;
    let mut starts = Vec::new();
    for (e, ep) in eps.iter().enumerate() {
        if ep.len() >= l {
            let offset = rng.random_range(0..=(ep.len() - l) % l);
            starts.extend((offset..=ep.len() - l).step_by(l).map(|s| (e, s)));
        }
    }
    // Old windows beside the new ones (`world_model_training.replay`), drawn uniformly from the
    // pretraining episodes long enough for a window.
    let fresh = starts.len();
    let long: Vec<usize> = (0..replay.len()).filter(|&e| replay[e].len() >= l).collect();
    let old = if long.is_empty() {
        0
    } else {
        (fresh as f64 * training.replay).round() as usize
    };
    for _ in 0..old {
        let e = long[rng.random_range(0..long.len())];
        starts.push((eps.len() + e, rng.random_range(0..=replay[e].len() - l)));
    }
    let eps: Vec<&Episode> = eps.iter().chain(replay.iter()).collect();
    for i in (1..starts.len()).rev() {
        starts.swap(i, rng.random_range(0..=i));
    }
    let mut sum = Metrics::new();
    let drawn: Vec<&[(usize, usize)]> = starts.chunks(training.batch).collect();
    let take = (drawn.len() as f64 * keep.clamp(0.0, 1.0)).round() as usize;
    let batches = &drawn[..take];
    for b in batches {
        let m = wm.train(&sequence_batch(&eps, l, b)?)?;
        for (k, v) in m {
            *sum.entry(k).or_insert(0.0) += v / batches.len() as f64;
        }
    }
    sum.insert("batches".into(), take as f64);
    sum.insert("batches_drawn".into(), drawn.len() as f64);
    sum.insert("sequences".into(), fresh as f64);
    if old > 0 {
        sum.insert("replayed_sequences".into(), old as f64);
    }
    Ok(sum)
}

//! `wmrun collect`: records rollouts of any env under any policy into a dataset directory
//! (`wm_core::dataset`), in chunk files written atomically; running it again on the same
//! directory appends new chunks. Only whole episodes are written.

use crate::registry::Registry;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use wm_core::dataset::{ChunkHeader, Episode, write_new_chunk};
use wm_core::plugin::Json;
use wm_core::{ActMode, Error, PluginKind, PolicyContext, Result, Tensor, VecEnv};

/// What to collect.
#[derive(Clone, Debug)]
pub struct CollectOptions {
    /// Env name.
    pub env: String,
    /// Env config.
    pub env_config: Json,
    /// Policy name (e.g. `brownian`).
    pub policy: String,
    /// Policy config.
    pub policy_config: Json,
    /// Episodes to record.
    pub episodes: usize,
    /// Parallel envs.
    pub num_envs: usize,
    /// Threads stepping the envs.
    pub threads: usize,
    /// Seed of the envs and the policy.
    pub seed: u64,
    /// Episodes per chunk file.
    pub chunk_episodes: usize,
    /// The dataset directory.
    pub out: PathBuf,
    /// Show a progress bar.
    pub progress: bool,
}

/// What was written.
#[derive(Clone, Debug)]
pub struct CollectSummary {
    /// Chunk files written.
    pub chunks: Vec<PathBuf>,
    /// Episodes written.
    pub episodes: usize,
    /// Steps written.
    pub steps: usize,
    /// Mean episode return.
    pub mean_return: f64,
}

struct Running {
    obs: Vec<Tensor>,
    actions: Vec<Tensor>,
    rewards: Vec<f32>,
    terminated: Vec<u8>,
}

impl Running {
    fn new(first: Tensor) -> Self {
        Running {
            obs: vec![first],
            actions: Vec::new(),
            rewards: Vec::new(),
            terminated: Vec::new(),
        }
    }

    fn finish(self) -> Result<Episode> {
        let stack = |v: &[Tensor]| Tensor::stack(&v.iter().map(|t| t.view()).collect::<Vec<_>>());
        Ok(Episode {
            obs: stack(&self.obs)?,
            actions: stack(&self.actions)?,
            rewards: self.rewards,
            terminated: self.terminated,
        })
    }
}

fn flush(dir: &Path, header: &ChunkHeader, pending: &mut Vec<Episode>, written: &mut Vec<PathBuf>) -> Result<()> {
    if pending.is_empty() {
        return Ok(());
    }
    written.push(write_new_chunk(dir, header, pending)?);
    pending.clear();
    Ok(())
}

/// Collects as `opts` says.
pub fn collect(registry: &Registry, opts: &CollectOptions) -> Result<CollectSummary> {
    if opts.episodes == 0 || opts.num_envs == 0 || opts.chunk_episodes == 0 {
        return Err(Error::config(
            "collect",
            "episodes, num_envs and chunk_episodes must be at least 1",
        ));
    }
    let (entry, env_config) = registry.lookup(PluginKind::Env, &opts.env, &opts.env_config)?;
    let envs = (0..opts.num_envs)
        .map(|_| entry.make_env(&env_config))
        .collect::<Result<Vec<_>>>()?;
    let mut venv = VecEnv::new(envs, opts.threads)?;
    let spec = venv.spec().clone();
    let (pentry, pconfig) = registry.lookup(PluginKind::Policy, &opts.policy, &opts.policy_config)?;
    let ctx = PolicyContext {
        input_space: spec.observation_space.clone(),
        action_space: spec.action_space.clone(),
        seed: opts.seed,
        planned_updates: None,
    };
    let mut policy = pentry.make_policy(&pconfig, &ctx).map_err(|e| e.in_section("policy"))?;
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::Io(format!("cannot create {}: {e}", opts.out.display())))?;
    let header = ChunkHeader {
        observation_space: spec.observation_space.clone(),
        action_space: spec.action_space.clone(),
        episode_lengths: vec![],
        env: opts.env.clone(),
    };
    if let Some(first) = wm_core::dataset::chunk_paths(&opts.out)?.first() {
        let h = wm_core::dataset::read_header(first)?;
        if h.observation_space != header.observation_space || h.action_space != header.action_space {
            return Err(Error::other(format!(
                "{} holds data of other spaces (env `{}`); collect into a new directory",
                opts.out.display(),
                h.env
            )));
        }
    }

    let bar = ProgressBar::new(opts.episodes as u64);
    if !opts.progress || std::env::var_os("CI").is_some() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} collect [{elapsed_precise}] {wide_bar} {pos}/{len} episodes ({per_sec}, ETA {eta})",
        )
        .expect("valid template"),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x636f_6c6c);
    let obs = venv.reset(Some(opts.seed))?.clone();
    let mut running: Vec<Running> = (0..opts.num_envs)
        .map(|i| obs.view().row(i).map(|r| Running::new(r.to_tensor())))
        .collect::<Result<_>>()?;
    let (mut pending, mut written) = (Vec::new(), Vec::new());
    let (mut done, mut steps, mut total_return) = (0usize, 0usize, 0.0f64);
    while done < opts.episodes {
        let out = policy.act(venv.observations().view(), ActMode::Stochastic { seed: rng.random() })?;
        let step = venv.step(out.actions.view())?;
        for (i, run) in running.iter_mut().enumerate() {
            run.actions.push(out.actions.view().row(i)?.to_tensor());
            run.rewards.push(step.rewards[i] as f32);
            run.terminated.push(step.terminated[i] as u8);
            if step.done(i) {
                run.obs.push(venv.final_observations().view().row(i)?.to_tensor());
                let fresh = Running::new(venv.observations().view().row(i)?.to_tensor());
                let ep = std::mem::replace(run, fresh).finish()?;
                if done < opts.episodes {
                    done += 1;
                    steps += ep.len();
                    total_return += ep.rewards.iter().map(|&r| r as f64).sum::<f64>();
                    pending.push(ep);
                    bar.inc(1);
                    if pending.len() >= opts.chunk_episodes {
                        flush(&opts.out, &header, &mut pending, &mut written)?;
                    }
                }
            } else {
                run.obs.push(venv.observations().view().row(i)?.to_tensor());
            }
        }
    }
    flush(&opts.out, &header, &mut pending, &mut written)?;
    bar.finish_and_clear();
    Ok(CollectSummary {
        chunks: written,
        episodes: done,
        steps,
        mean_return: total_return / done as f64,
    })
}

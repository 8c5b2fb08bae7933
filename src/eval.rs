//! `wmrun eval`: runs a trained agent on held-out seeded episodes, by default with its
//! deterministic policy, in a vector env on every core, and reports the return's mean, std,
//! min, max and (for envs that declare a `reward_threshold`, carracing's 900) the share of
//! episodes at or above it; the report is also written as JSON (`eval.json` in the run
//! directory). It can record an episode as an animated GIF.
//!
//! **Seeds.** Episode `i` is seeded `seed + i`, whatever the number of envs or threads (each
//! env of the vector plays episodes `j, j + E, j + 2E, ...` from its own list of seeds), so
//! the same seed range gives the same report (the agent acts on batches of at least
//! [`BATCH_ROWS`] rows, so that the rounding of its nets does not depend on how many envs
//! play). The default range starts at 1,000,000.
//! Training episodes are seeded by [`wm_core::vec_env::episode_seed`] (a SplitMix64 hash of
//! the run seed, the env index and the episode index, spread over all 2^64 values), and
//! pretraining's first episodes by `(run.seed ^ 0x70726574) + i`; before it runs, eval
//! computes every training episode seed the run's checkpoint accounts for and refuses a range
//! that contains one.
//!
//! **The env** is the run's env config as trained, minus what only training uses:
//! `run.stall_steps` never applies here, and episodes run to the env's own end (carracing:
//! 1000 frames or a finished lap).

use crate::agent::{Agent, check_act, make_agent, make_envs};
use crate::config::{Overrides, RunConfig};
use crate::registry::Registry;
use crate::rows::reset_rows;
use serde::Serialize;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use wm_core::vec_env::episode_seed;
use wm_core::{ActMode, Env, EnvSpec, Error, Info, Result, Tensor, TensorView, TensorViewMut, Transition, VecEnv};

/// The seed of the first evaluation episode by default.
pub const DEFAULT_SEED: u64 = 1_000_000;

/// Evaluation settings.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Episodes to run.
    pub episodes: usize,
    /// Seed of the first episode; episode `i` uses `seed + i`.
    pub seed: u64,
    /// Record the first episode's `render()` frames as a GIF here.
    pub record: Option<PathBuf>,
    /// Longest episode in env steps (a safety net for envs without a time limit).
    pub max_steps: u64,
    /// Envs stepped together (0: as many as the episodes, at most 20).
    pub num_envs: usize,
    /// Threads stepping them (0: every core).
    pub threads: usize,
    /// Sample actions from the policy instead of taking its most likely ones.
    pub stochastic: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Play another env that stands in for the trained one: `gym:CarRacing-v3` for a run
    /// trained on `carracing` ([`crate::gym_eval`]). Default none: the run's own env.
    pub env: Option<String>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            episodes: 10,
            seed: DEFAULT_SEED,
            record: None,
            max_steps: 100_000,
            num_envs: 0,
            threads: 0,
            stochastic: false,
            progress: true,
            env: None,
        }
    }
}

/// Results of an evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// The run directory.
    pub run: String,
    /// The checkpoint evaluated (`checkpoints/iter-N`).
    pub checkpoint: String,
    /// Env steps the agent had trained for at that checkpoint.
    pub trained_env_steps: u64,
    /// The env's id.
    pub env: String,
    /// Seeds `seed..seed + episodes`.
    pub seed: u64,
    /// Whether actions were the policy's most likely ones.
    pub deterministic: bool,
    /// Return of each episode, in seed order.
    pub returns: Vec<f64>,
    /// Length of each episode in env steps.
    pub lengths: Vec<u64>,
    /// Each episode's `tiles_skipped` at its last step (carracing: the tiles between the start
    /// and the furthest one reached that no wheel touched, as a cut across a hairpin leaves
    /// them); absent when the env does not report it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tiles_skipped: Option<Vec<u64>>,
    /// The env's declared `reward_threshold` (carracing: 900), if any.
    pub threshold: Option<f64>,
    /// Training episode seeds checked against the range (0 when the checkpoint has none).
    pub training_seeds_checked: usize,
}

/// What the episodes of an evaluation did, each list in seed order.
#[derive(Clone, Debug, PartialEq)]
pub struct Played {
    /// Return of each episode.
    pub returns: Vec<f64>,
    /// Length of each episode in env steps.
    pub lengths: Vec<u64>,
    /// Each episode's `tiles_skipped` step info at its end, when the env reports it for every
    /// episode ([`EvalReport::tiles_skipped`]).
    pub tiles_skipped: Option<Vec<u64>>,
}

/// Summary statistics of a list of episode returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReturnStats {
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
    /// Lowest return.
    pub min: f64,
    /// Highest return.
    pub max: f64,
    /// Share of returns at or above the threshold, when there is one.
    pub share_at_threshold: Option<f64>,
}

impl ReturnStats {
    /// The statistics of `returns` (and their share at or above `threshold`).
    pub fn of(returns: &[f64], threshold: Option<f64>) -> Self {
        let n = returns.len().max(1) as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
        let (min, max) = returns.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &r| {
            (lo.min(r), hi.max(r))
        });
        ReturnStats {
            mean,
            std: var.sqrt(),
            min,
            max,
            share_at_threshold: threshold.map(|t| returns.iter().filter(|&&r| r >= t).count() as f64 / n),
        }
    }
}

impl EvalReport {
    /// The statistics of the returns.
    pub fn stats(&self) -> ReturnStats {
        ReturnStats::of(&self.returns, self.threshold)
    }

    /// The one-line summary `wmrun eval` prints.
    pub fn summary(&self) -> String {
        let ReturnStats {
            mean,
            std,
            min: lo,
            max: hi,
            share_at_threshold,
        } = self.stats();
        let solved = match (self.threshold, share_at_threshold) {
            (Some(t), Some(s)) => format!(", {:.0}% at >= {t}", 100.0 * s),
            _ => String::new(),
        };
        format!(
            "{}: {} episodes, return {mean:.1} +- {std:.1} (min {lo:.1}, max {hi:.1}{solved}); {} policy, seeds {}..{}",
            self.run,
            self.returns.len(),
            if self.deterministic {
                "deterministic"
            } else {
                "stochastic"
            },
            self.seed,
            self.seed + self.returns.len() as u64
        )
    }

    /// The report as pretty JSON, with the summary statistics added.
    pub fn to_json(&self) -> Result<String> {
        let mut v = serde_json::to_value(self)?;
        let st = self.stats();
        let m = v.as_object_mut().expect("a struct is an object");
        m.insert("mean".into(), st.mean.into());
        m.insert("std".into(), st.std.into());
        m.insert("min".into(), st.min.into());
        m.insert("max".into(), st.max.into());
        if let Some(s) = st.share_at_threshold {
            m.insert("share_at_threshold".into(), s.into());
        }
        Ok(serde_json::to_string_pretty(&v)?)
    }
}

/// Plays the episodes of a list of seeds, one after the other, then repeats the last one
/// (whose extra episodes the caller ignores); truncates an episode at `max_steps`.
struct SeedList {
    inner: Box<dyn Env>,
    seeds: Vec<u64>,
    next: usize,
    steps: u64,
    max_steps: u64,
}

impl Env for SeedList {
    fn spec(&self) -> EnvSpec {
        self.inner.spec()
    }

    fn reset(&mut self, _seed: Option<u64>, options: &Info, obs: TensorViewMut<'_>) -> Result<Info> {
        let seed = self.seeds[self.next.min(self.seeds.len() - 1)];
        self.next += 1;
        self.steps = 0;
        self.inner.reset(Some(seed), options, obs)
    }

    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition> {
        let mut t = self.inner.step(action, obs)?;
        self.steps += 1;
        if self.steps >= self.max_steps && !t.done() {
            t.truncated = true;
        }
        Ok(t)
    }

    fn render(&mut self, frame: TensorViewMut<'_>) -> Result<()> {
        self.inner.render(frame)
    }

    fn close(&mut self) -> Result<()> {
        self.inner.close()
    }
}

/// The training episode seeds a run's checkpoint accounts for: every episode each local env
/// started, and pretraining's first seeded episodes. A checkpoint without the loop's state
/// (`checkpoints/best`, kept during training) is checked against the run's latest
/// checkpoint, which accounts for every episode before it and after.
fn training_seeds(config: &RunConfig, run_dir: &Path, ckpt: &Path) -> HashSet<u64> {
    let mut seeds = HashSet::new();
    let Some(st) = trainer_json(run_dir, ckpt) else {
        return seeds;
    };
    let envs = st.get("envs").and_then(|e| e.as_array()).cloned().unwrap_or_default();
    for (i, e) in envs.iter().enumerate() {
        let last = e.get("episode").and_then(|k| k.as_u64()).unwrap_or(0);
        for k in 0..=last {
            seeds.insert(episode_seed(config.run.seed, i, k));
        }
    }
    if config.pretrain.episodes > 0 {
        let base = config.run.seed ^ 0x7072_6574;
        for i in 0..config.run.num_envs.min(config.pretrain.episodes) {
            seeds.insert(base.wrapping_add(i as u64));
        }
    }
    seeds
}

/// The loop's state of checkpoint `ckpt`, else that of the run's latest checkpoint.
fn trainer_json(run_dir: &Path, ckpt: &Path) -> Option<serde_json::Value> {
    let read = |c: &Path| {
        std::fs::read_to_string(c.join("trainer.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    };
    read(ckpt).or_else(|| read(&crate::checkpoint::latest_checkpoint(run_dir).ok()?))
}

/// Env steps the agent of `ckpt` had trained for (a best agent's from its `best.json`).
fn trained_steps(ckpt: &Path) -> u64 {
    if let Some(b) = crate::checkpoint::best_info(ckpt) {
        return b.env_steps;
    }
    std::fs::read_to_string(ckpt.join("trainer.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("env_steps").and_then(|s| s.as_u64()))
        .unwrap_or(0)
}

/// The config a run was trained with (`run_dir/config.toml`).
pub fn run_config(run_dir: &Path) -> Result<RunConfig> {
    let cfg_path = run_dir.join("config.toml");
    if !cfg_path.exists() {
        return Err(Error::Io(format!(
            "{} has no config.toml: is it a run directory made by `wmrun train`?",
            run_dir.display()
        )));
    }
    RunConfig::load(Some(&cfg_path), &Overrides::default())
}

/// The agent of checkpoint `ckpt` for a run's `config`: returns the config as trained (for
/// making its envs again), the config with every plugin resolved, the env's spec, and the
/// agent with the checkpoint loaded.
pub fn agent_of(
    registry: &Registry,
    mut config: RunConfig,
    ckpt: &Path,
) -> Result<(RunConfig, RunConfig, EnvSpec, Agent)> {
    let envs_config = config.clone();
    let probe = make_envs(registry, &mut config, 1)?;
    let spec = probe[0].spec();
    drop(probe);
    let mut agent = make_agent(registry, &mut config, &spec)?;
    agent.load(ckpt)?;
    Ok((envs_config, config, spec, agent))
}

/// Evaluates the agent of `run_dir` ([`crate::checkpoint::checkpoint_dir`]'s `agent`: the best
/// of its validation evaluations, else its latest checkpoint).
pub fn eval(registry: &Registry, run_dir: &Path, opts: &EvalOptions) -> Result<EvalReport> {
    let ckpt = crate::checkpoint::checkpoint_dir(run_dir, crate::checkpoint::AGENT)?;
    eval_checkpoint(registry, run_dir, &ckpt, opts)
}

/// Evaluates the agent of checkpoint directory `ckpt` of the run in `run_dir`.
pub fn eval_checkpoint(registry: &Registry, run_dir: &Path, ckpt: &Path, opts: &EvalOptions) -> Result<EvalReport> {
    if opts.episodes == 0 {
        return Err(Error::config("--episodes", "must be at least 1"));
    }
    let config = run_config(run_dir)?;
    let training = training_seeds(&config, run_dir, ckpt);
    let end = opts
        .seed
        .checked_add(opts.episodes as u64)
        .ok_or_else(|| Error::config("--seed", "seed + episodes passes the largest seed (2^64 - 1)"))?;
    if let Some(s) = (opts.seed..end).find(|s| training.contains(s)) {
        return Err(Error::config(
            "--seed",
            format!(
                "seed {s} of the range {}..{end} was a training episode of this run: pick another --seed \
                 (the default range starts at {DEFAULT_SEED})",
                opts.seed
            ),
        ));
    }
    let (envs_config, _, mut spec, mut agent) = agent_of(registry, config, ckpt)?;
    let played = match &opts.env {
        None => play(registry, &envs_config, &mut agent, opts)?,
        Some(name) => {
            if !name.strip_prefix("gym:").is_some_and(|id| id.starts_with("CarRacing")) {
                return Err(Error::config(
                    "--env",
                    format!(
                        "`{name}`: eval plays a run's own env, or Gymnasium's `gym:CarRacing-v3` for a carracing run"
                    ),
                ));
            }
            let envs = crate::gym_eval::gym_envs(registry, &envs_config, &spec, name, env_count(opts))?;
            spec.id = envs[0].spec().id;
            play_envs(envs, &mut agent, opts)?
        }
    };
    let threshold = spec.metadata.get("reward_threshold").and_then(|t| t.as_f64());
    Ok(EvalReport {
        run: run_dir.display().to_string(),
        checkpoint: ckpt.file_name().unwrap_or_default().to_string_lossy().into_owned(),
        trained_env_steps: trained_steps(ckpt),
        env: spec.id.clone(),
        seed: opts.seed,
        deterministic: !opts.stochastic,
        returns: played.returns,
        lengths: played.lengths,
        tiles_skipped: played.tiles_skipped,
        threshold,
        training_seeds_checked: training.len(),
    })
}

/// Plays `opts.episodes` seeded episodes of `config`'s env (unwrapped: no training-only
/// limits) with `agent`, in a vector env; returns each episode's return and length (and
/// skipped tiles, when the env reports them), in seed order. The agent's models are only read.
pub fn play(registry: &Registry, config: &RunConfig, agent: &mut Agent, opts: &EvalOptions) -> Result<Played> {
    let mut config = config.clone();
    let envs = make_envs(registry, &mut config, env_count(opts))?;
    play_envs(envs, agent, opts)
}

/// The fewest rows of a batch the agent acts on in an evaluation. candle's matrix products
/// round a row differently in batches of different sizes, and a deterministic policy that
/// drives a chaotic car turns that last bit into another lap; so an evaluation of fewer envs
/// pads the agent's batch to this many rows (copies of the first), and an episode's return is
/// the same whether 1 env or 20 play it (the default for 20 episodes or more is 20 envs).
pub const BATCH_ROWS: usize = 20;

/// The `n` envs' actions for observations `obs` (`[n, ...]`), the agent acting on a batch of
/// `width` rows (`obs` then copies of its first row), with the world model's `state` of
/// `width` rows stepped; returns the first `n` actions and their log-probabilities.
pub(crate) fn act_padded(
    agent: &mut Agent,
    obs: &Tensor,
    state: &mut Option<Tensor>,
    width: usize,
    mode: ActMode,
    spec: &EnvSpec,
) -> Result<(Tensor, Vec<f32>)> {
    let n = obs.shape().first().copied().unwrap_or(0);
    let obs = rows_of(obs, (0..width).map(|i| if i < n { i } else { 0 }))?;
    let (x, z) = agent.inputs(obs.view(), state.as_ref())?;
    let out = agent.policy.act(x.view(), mode)?;
    check_act(&out, width, &spec.action_space)?;
    if let (Some(wm), Some(s), Some(z)) = (&mut agent.world_model, state, &z) {
        *s = wm.predict(s.view(), z.view(), out.actions.view())?.state;
    }
    Ok((rows_of(&out.actions, 0..n)?, out.log_probs[..n].to_vec()))
}

/// The rows `rows` of `t` (`[B, ...]`), in that order; `t` itself when they are all of it.
fn rows_of(t: &Tensor, rows: impl Iterator<Item = usize> + Clone) -> Result<Tensor> {
    let b = t.shape().first().copied().unwrap_or(0);
    if rows.clone().eq(0..b) {
        return Ok(t.clone());
    }
    let v = t.view();
    let views = rows.map(|i| v.row(i)).collect::<Result<Vec<_>>>()?;
    Tensor::stack(&views)
}

/// How many envs an evaluation steps together.
fn env_count(opts: &EvalOptions) -> usize {
    match opts.num_envs {
        0 => opts.episodes.min(20),
        k => k.min(opts.episodes),
    }
}

/// [`play`] on the given envs (at least one; as many as [`env_count`] says).
fn play_envs(envs: Vec<Box<dyn Env>>, agent: &mut Agent, opts: &EvalOptions) -> Result<Played> {
    let n = envs.len();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let threads = match opts.threads {
        0 => cores,
        t => t,
    }
    .min(n);
    let spec = envs[0].spec();
    // Env j plays episodes j, j + n, j + 2n, ...
    let per_env: Vec<Vec<u64>> = (0..n)
        .map(|j| (j..opts.episodes).step_by(n).map(|i| opts.seed + i as u64).collect())
        .collect();
    let wrapped: Vec<Box<dyn Env>> = envs
        .into_iter()
        .zip(&per_env)
        .map(|(inner, seeds)| {
            Box::new(SeedList {
                inner,
                seeds: seeds.clone(),
                next: 0,
                steps: 0,
                max_steps: opts.max_steps.max(1),
            }) as Box<dyn Env>
        })
        .collect();
    let mut venv = VecEnv::new(wrapped, threads)?;
    venv.reset(None)?;
    let width = n.max(BATCH_ROWS);
    let mut state = match &mut agent.world_model {
        Some(wm) => Some(wm.initial_state(width)?),
        None => None,
    };
    let mut returns = vec![f64::NAN; opts.episodes];
    let mut lengths = vec![0u64; opts.episodes];
    let mut skipped: Vec<Option<u64>> = vec![None; opts.episodes];
    let mut done_count = vec![0usize; n];
    let mut left = opts.episodes;
    let mut frames: Vec<Tensor> = Vec::new();
    let recording = opts.record.is_some() && spec.render_size.is_some();
    if opts.record.is_some() && !recording {
        return Err(Error::Unsupported(format!(
            "env `{}` does not render: --record needs it",
            spec.id
        )));
    }
    let bar = crate::progress::progress_bar(
        opts.episodes as u64,
        opts.progress,
        "{spinner} eval [{elapsed_precise}] {wide_bar} {pos}/{len} episodes ({per_sec}, ETA {eta}) {msg}",
    );
    let mut rng_seed = opts.seed ^ 0x6576_616c;
    while left > 0 {
        if recording && done_count[0] == 0 {
            frames.push(venv.render(0)?);
        }
        let mode = if opts.stochastic {
            rng_seed = rng_seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ActMode::Stochastic { seed: rng_seed }
        } else {
            ActMode::Deterministic
        };
        let (actions, _) = act_padded(agent, venv.observations(), &mut state, width, mode, &spec)?;
        let step = venv.step(actions.view())?;
        let done_rows: Vec<usize> = (0..n).filter(|&i| step.done(i)).collect();
        for ep in venv.drain_episodes() {
            let j = ep.env_index;
            let k = done_count[j];
            done_count[j] += 1;
            if k < per_env[j].len() {
                let i = j + k * n;
                returns[i] = ep.episode_return;
                lengths[i] = ep.length;
                skipped[i] = step.infos[j].get("tiles_skipped").and_then(|v| v.as_u64());
                left -= 1;
                bar.inc(1);
            }
        }
        if let (Some(wm), Some(s)) = (&mut agent.world_model, &mut state)
            && !done_rows.is_empty()
        {
            let fresh = wm.initial_state(width)?;
            reset_rows(s, &fresh, &done_rows)?;
        }
    }
    bar.finish_and_clear();
    venv.close()?;
    if let Some(path) = &opts.record {
        let fps = spec.metadata.get("render_fps").and_then(|f| f.as_f64()).unwrap_or(20.0);
        crate::pictures::write_gif(path, &frames, (100.0 / fps).round().clamp(2.0, 100.0) as u16)?;
    }
    Ok(Played {
        returns,
        lengths,
        tiles_skipped: skipped.into_iter().collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(sets: &[&str]) -> RunConfig {
        config_of("reach", "ppo-latent", sets)
    }

    fn config_of(env: &str, policy: &str, sets: &[&str]) -> RunConfig {
        let o = Overrides {
            env: Some(env.into()),
            policy: Some(policy.into()),
            sets: sets.iter().map(|s| s.to_string()).collect(),
            ..Default::default()
        };
        RunConfig::from_toml_str("", &o).unwrap()
    }

    /// Episode i is seeded `seed + i` whatever the number of envs and threads: the same
    /// returns, in seed order, from 1 env and from 3 envs on 2 threads; another seed range
    /// gives other episodes.
    #[test]
    fn episodes_follow_their_seeds_not_the_vector() {
        let registry = Registry::builtin();
        let mut cfg = config(&[]);
        let spec = make_envs(&registry, &mut cfg, 1).unwrap()[0].spec();
        let mut agent = make_agent(&registry, &mut cfg, &spec).unwrap();
        let run = |agent: &mut Agent, n: usize, threads: usize, seed: u64| {
            let opts = EvalOptions {
                episodes: 7,
                seed,
                num_envs: n,
                threads,
                progress: false,
                ..Default::default()
            };
            play(&registry, &cfg, agent, &opts).unwrap()
        };
        let one = run(&mut agent, 1, 1, 500);
        let three = run(&mut agent, 3, 2, 500);
        assert_eq!(one, three);
        assert_eq!(one.returns.len(), 7);
        let other = run(&mut agent, 3, 2, 900);
        assert_ne!(one.returns, other.returns);
    }

    /// An env's action does not depend on how many envs the agent acts for (a VAE over
    /// carracing frames and the default's `[z, h]` policy, whose matrix products round a row
    /// differently in a batch of 1 and of 4): the first env's action and world-model state
    /// are the same, bit for bit, alone and beside three others, and so is an episode.
    #[test]
    fn an_envs_action_does_not_depend_on_the_batch() {
        let registry = Registry::builtin();
        let o = Overrides {
            env: Some("carracing".into()),
            policy: Some("ppo-latent".into()),
            sets: vec!["env.max_steps=30".into()],
            ..Default::default()
        };
        let mut cfg = RunConfig::from_toml_str("", &o).unwrap();
        let envs_cfg = cfg.clone();
        let mut envs = make_envs(&registry, &mut cfg, 4).unwrap();
        let spec = envs[0].spec();
        let mut agent = make_agent(&registry, &mut cfg, &spec).unwrap();
        let frames: Vec<Tensor> = envs
            .iter_mut()
            .enumerate()
            .map(|(i, e)| wm_core::EnvExt::reset_owned(e.as_mut(), Some(7 + i as u64)).unwrap().0)
            .collect();
        let four = Tensor::stack(&frames.iter().map(|f| f.view()).collect::<Vec<_>>()).unwrap();
        let one = rows_of(&four, 0..1).unwrap();
        let act = |agent: &mut Agent, obs: &Tensor| {
            let mut state = Some(agent.world_model.as_mut().unwrap().initial_state(BATCH_ROWS).unwrap());
            let (a, _) = act_padded(agent, obs, &mut state, BATCH_ROWS, ActMode::Deterministic, &spec).unwrap();
            let s = state.unwrap();
            (rows_of(&a, 0..1).unwrap(), rows_of(&s, 0..1).unwrap())
        };
        let (a1, s1) = act(&mut agent, &one);
        let (a4, s4) = act(&mut agent, &four);
        assert!(a1.bitwise_eq(&a4), "{:?} against {:?}", a1.as_f32(), a4.as_f32());
        assert!(s1.bitwise_eq(&s4), "the world model's state differs");
        let mut run = |n: usize| {
            let opts = EvalOptions {
                episodes: 4,
                num_envs: n,
                threads: 1,
                progress: false,
                ..Default::default()
            };
            let r = play(&registry, &envs_cfg, &mut agent, &opts).unwrap().returns;
            r.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(run(1), run(4));
    }

    /// A carracing evaluation reports each episode's skipped tiles, in seed order and the same
    /// from 1 env as from 3; an env that does not report them (reach) gives none.
    #[test]
    fn carracing_episodes_report_their_skipped_tiles() {
        let registry = Registry::builtin();
        let play_on = |mut cfg: RunConfig, n: usize| {
            let spec = make_envs(&registry, &mut cfg, 1).unwrap()[0].spec();
            let mut agent = make_agent(&registry, &mut cfg, &spec).unwrap();
            let opts = EvalOptions {
                episodes: 3,
                num_envs: n,
                threads: 1,
                progress: false,
                ..Default::default()
            };
            play(&registry, &cfg, &mut agent, &opts).unwrap()
        };
        let car = config_of(
            "carracing",
            "random",
            &["env.observation=\"vector\"", "env.max_steps=60"],
        );
        let one = play_on(car.clone(), 1);
        assert_eq!(one.tiles_skipped.as_ref().map(|s| s.len()), Some(3), "{one:?}");
        assert_eq!(one, play_on(car, 3));
        assert_eq!(play_on(config(&[]), 1).tiles_skipped, None);
    }

    /// A range that holds a training episode's seed is refused, naming the seed.
    #[test]
    fn training_seeds_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = config(&["run.seed=3", "run.num_envs=2"]);
        let ckpt = dir.path().join("checkpoints").join("iter-1");
        std::fs::create_dir_all(&ckpt).unwrap();
        std::fs::write(
            ckpt.join("trainer.json"),
            r#"{"envs": [{"episode": 4}, {"episode": 0}], "env_steps": 10}"#,
        )
        .unwrap();
        let seeds = training_seeds(&cfg, dir.path(), &ckpt);
        assert_eq!(seeds.len(), 6);
        assert!(seeds.contains(&episode_seed(3, 0, 4)) && seeds.contains(&episode_seed(3, 1, 0)));
        assert!(!seeds.contains(&episode_seed(3, 1, 1)));
        // A best agent (no loop state of its own) is checked against the latest checkpoint.
        let best = dir.path().join("checkpoints").join("best");
        std::fs::create_dir_all(&best).unwrap();
        assert!(
            training_seeds(&cfg, dir.path(), &best).is_empty(),
            "no latest checkpoint yet"
        );
        std::fs::write(dir.path().join("checkpoints").join("latest"), "iter-1").unwrap();
        assert_eq!(training_seeds(&cfg, dir.path(), &best), seeds);
    }
}

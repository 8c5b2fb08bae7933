//! Vector envs: N copies of an env stepped together, optionally on several threads.
//!
//! **Autoreset contract (used everywhere in wmrun): gymnasium's `SAME_STEP`.** When env `i`
//! ends its episode during [`VecEnv::step`], it is reset within that same call: the returned
//! observation row `i` is the first observation of the new episode, the last observation of
//! the finished episode is in [`VecEnv::final_observations`] row `i`, and the step's reward,
//! `terminated` and `truncated` are those of the finished episode's last step. There are no
//! dummy transitions, so learners can bootstrap a truncated episode from its final
//! observation without masking anything.
//!
//! Seeding: `reset(Some(s))` seeds env `i` with `s + i`; automatic resets pass no seed, so each
//! env continues its own seeded generator and a whole run is reproducible from one seed.

use crate::env::{Env, EnvGuard, EnvSpec, Info, Transition};
use crate::tensor::{Tensor, TensorView};
use crate::{Error, Result};
use rayon::prelude::*;

/// Statistics of one finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeStats {
    /// Which env of the vector it ran in.
    pub env_index: usize,
    /// Undiscounted sum of rewards.
    pub episode_return: f64,
    /// Number of steps.
    pub length: u64,
    /// True when it ended by termination, false when truncated.
    pub terminated: bool,
}

/// The per-env results of one vector step.
#[derive(Clone, Debug, Default)]
pub struct VecStep {
    /// Reward of each env.
    pub rewards: Vec<f64>,
    /// Whether each env's episode terminated at this step.
    pub terminated: Vec<bool>,
    /// Whether each env's episode was truncated at this step.
    pub truncated: Vec<bool>,
    /// Each env's info (for a finished episode, the info of its last step).
    pub infos: Vec<Info>,
}

impl VecStep {
    /// Whether env `i`'s episode ended at this step.
    pub fn done(&self, i: usize) -> bool {
        self.terminated[i] || self.truncated[i]
    }
}

struct Slot {
    env: EnvGuard<Box<dyn Env>>,
    episode_return: f64,
    length: u64,
}

/// N envs of one spec, stepped in lockstep with `SAME_STEP` autoreset.
pub struct VecEnv {
    slots: Vec<Slot>,
    spec: EnvSpec,
    obs: Tensor,
    final_obs: Tensor,
    pool: Option<rayon::ThreadPool>,
    finished: Vec<EpisodeStats>,
}

impl VecEnv {
    /// Builds a vector env. All envs must have the same spec. `threads <= 1` steps them in
    /// the calling thread; otherwise a pool of `threads` worker threads steps them in parallel.
    pub fn new(envs: Vec<Box<dyn Env>>, threads: usize) -> Result<Self> {
        let mut slots = Vec::with_capacity(envs.len());
        for env in envs {
            slots.push(Slot {
                env: EnvGuard::new(env)?,
                episode_return: 0.0,
                length: 0,
            });
        }
        let spec = slots
            .first()
            .ok_or_else(|| Error::other("a vector env needs at least one env"))?
            .env
            .spec_ref()
            .clone();
        if let Some(i) = slots.iter().position(|s| s.env.spec_ref() != &spec) {
            return Err(Error::other(format!(
                "env {i} of the vector has a different spec from env 0"
            )));
        }
        let n = slots.len();
        let pool = if threads > 1 && n > 1 {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads.min(n))
                .thread_name(|i| format!("wmrun-env-{i}"))
                .build()
                .map_err(|e| Error::other(format!("cannot start env worker threads: {e}")))?;
            Some(pool)
        } else {
            None
        };
        Ok(VecEnv {
            obs: spec.observation_space.zeros_batch(n),
            final_obs: spec.observation_space.zeros_batch(n),
            slots,
            spec,
            pool,
            finished: Vec::new(),
        })
    }

    /// Number of envs.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Always false: a vector env has at least one env.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// The shared spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Current observations, `[N, ...obs]`.
    pub fn observations(&self) -> &Tensor {
        &self.obs
    }

    /// Final observations of the episodes that ended in the last step (row `i` is valid only
    /// where that step reported env `i` done).
    pub fn final_observations(&self) -> &Tensor {
        &self.final_obs
    }

    /// Resets every env; env `i` gets seed `seed + i` (or no seed).
    pub fn reset(&mut self, seed: Option<u64>) -> Result<&Tensor> {
        let rows = self.obs.view_mut().rows_mut()?;
        let run = |(i, (slot, row)): (usize, (&mut Slot, crate::tensor::TensorViewMut<'_>))| {
            slot.episode_return = 0.0;
            slot.length = 0;
            slot.env
                .reset(seed.map(|s| s.wrapping_add(i as u64)), &Info::new(), row)
                .map(|_| ())
                .map_err(|e| with_index(i, e))
        };
        let results: Vec<Result<()>> = match &self.pool {
            Some(pool) => {
                let chunk = self.slots.len().div_ceil(pool.current_num_threads());
                pool.install(|| {
                    self.slots
                        .par_iter_mut()
                        .zip(rows)
                        .enumerate()
                        .with_min_len(chunk)
                        .map(run)
                        .collect()
                })
            }
            None => self.slots.iter_mut().zip(rows).enumerate().map(run).collect(),
        };
        results.into_iter().collect::<Result<()>>()?;
        Ok(&self.obs)
    }

    /// Steps every env with its row of `actions` (`[N, ...action]`), resetting finished ones.
    pub fn step(&mut self, actions: TensorView<'_>) -> Result<VecStep> {
        let n = self.slots.len();
        if actions.shape().first() != Some(&n) {
            return Err(Error::Shape(format!(
                "actions of shape {:?} for {n} envs; the leading axis must be {n}",
                actions.shape()
            )));
        }
        let obs_rows = self.obs.view_mut().rows_mut()?;
        let final_rows = self.final_obs.view_mut().rows_mut()?;
        let run = |(i, ((slot, obs), mut fin)): (
            usize,
            (
                (&mut Slot, crate::tensor::TensorViewMut<'_>),
                crate::tensor::TensorViewMut<'_>,
            ),
        )|
         -> Result<(Transition, Option<EpisodeStats>)> {
            let mut obs = obs;
            let action = actions.row(i)?;
            let t = slot.env.step(action, obs.reborrow()).map_err(|e| with_index(i, e))?;
            slot.episode_return += t.reward;
            slot.length += 1;
            let mut stats = None;
            if t.done() {
                fin.copy_from(obs.as_view())?;
                stats = Some(EpisodeStats {
                    env_index: i,
                    episode_return: slot.episode_return,
                    length: slot.length,
                    terminated: t.terminated,
                });
                slot.episode_return = 0.0;
                slot.length = 0;
                slot.env.reset(None, &Info::new(), obs).map_err(|e| with_index(i, e))?;
            }
            Ok((t, stats))
        };
        let results: Vec<Result<(Transition, Option<EpisodeStats>)>> = match &self.pool {
            Some(pool) => {
                // One contiguous chunk of envs per thread: no more tasks than threads.
                let chunk = n.div_ceil(pool.current_num_threads());
                pool.install(|| {
                    self.slots
                        .par_iter_mut()
                        .zip(obs_rows)
                        .zip(final_rows)
                        .enumerate()
                        .with_min_len(chunk)
                        .map(run)
                        .collect()
                })
            }
            None => self
                .slots
                .iter_mut()
                .zip(obs_rows)
                .zip(final_rows)
                .enumerate()
                .map(run)
                .collect(),
        };
        let mut out = VecStep {
            rewards: Vec::with_capacity(n),
            terminated: Vec::with_capacity(n),
            truncated: Vec::with_capacity(n),
            infos: Vec::with_capacity(n),
        };
        for r in results {
            let (t, stats) = r?;
            out.rewards.push(t.reward);
            out.terminated.push(t.terminated);
            out.truncated.push(t.truncated);
            out.infos.push(t.info);
            self.finished.extend(stats);
        }
        Ok(out)
    }

    /// Takes the statistics of the episodes finished since the last call.
    pub fn drain_episodes(&mut self) -> Vec<EpisodeStats> {
        std::mem::take(&mut self.finished)
    }

    /// Renders env `i`.
    pub fn render(&mut self, i: usize) -> Result<Tensor> {
        use crate::env::EnvExt;
        let n = self.slots.len();
        self.slots
            .get_mut(i)
            .ok_or_else(|| Error::other(format!("no env {i} in a vector of {n}")))?
            .env
            .render_owned()
    }

    /// Closes every env.
    pub fn close(&mut self) -> Result<()> {
        for (i, s) in self.slots.iter_mut().enumerate() {
            s.env.close().map_err(|e| with_index(i, e))?;
        }
        Ok(())
    }
}

fn with_index(i: usize, e: Error) -> Error {
    match e {
        Error::Other(m) => Error::Other(format!("env {i}: {m}")),
        Error::InvalidValue(m) => Error::InvalidValue(format!("env {i}: {m}")),
        Error::NeedsReset(m) => Error::NeedsReset(format!("env {i}: {m}")),
        Error::Panic(m) => Error::Panic(format!("env {i}: {m}")),
        Error::Shape(m) => Error::Shape(format!("env {i}: {m}")),
        other => other,
    }
}

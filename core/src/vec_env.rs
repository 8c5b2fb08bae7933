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
//! With [`VecEnv::with_episode_seeds`] every reset is seeded instead: episode `k` of env `i`
//! starts from [`episode_seed`]`(s, i, k)`, so any episode can be recreated on its own by
//! resetting with its seed and replaying its actions — which is how [`VecEnv::resume`]
//! brings a vector back to the exact mid-episode state of a checkpoint.
//!
//! Threads: each worker thread owns a contiguous group of envs for the vector's whole life
//! and the calling thread steps the first group itself, so one step costs one hand-off per
//! worker; workers poll briefly for the next job before sleeping.

use crate::env::{Env, EnvExt, EnvGuard, EnvSpec, Info, Transition};
use crate::tensor::{Tensor, TensorView, TensorViewMut};
use crate::{Error, Result};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::mpsc::{Receiver, Sender, TryRecvError, channel};
use std::time::{Duration, Instant};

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

/// The seed of episode `episode` of env `env` in a vector seeded with `base` in
/// episode-seed mode ([`VecEnv::with_episode_seeds`]): a SplitMix64 mix of the three.
pub fn episode_seed(base: u64, env: usize, episode: u64) -> u64 {
    let mut z = base ^ (env as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ episode.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Where one env of a vector stood at a checkpoint: which episode it was in (in
/// episode-seed mode) and the actions taken in that episode so far.
#[derive(Clone, Debug, PartialEq)]
pub struct Replay {
    /// The episode index `k` (0 for the first episode after the seeded reset).
    pub episode: u64,
    /// The actions of episode `k` so far, in order.
    pub actions: Vec<Tensor>,
}

struct Slot {
    index: usize,
    /// The env index its seeds derive from: `index` plus the vector's first seed index.
    seed_index: usize,
    env: EnvGuard<Box<dyn Env>>,
    episode_return: f64,
    length: u64,
    /// Episode-seed mode: the base seed (set by the seeded reset) and the episode index.
    episode_seeds: Option<(u64, u64)>,
}

impl Slot {
    /// The seed of the next reset: `seed` (a seeded reset of the whole vector) or, in
    /// episode-seed mode, the next episode's derived seed.
    fn next_seed(&mut self, seed: Option<u64>) -> Option<u64> {
        match (&mut self.episode_seeds, seed) {
            (Some(es), Some(base)) => {
                *es = (base, 0);
                Some(episode_seed(base, self.seed_index, 0))
            }
            (Some(es), None) => {
                es.1 += 1;
                Some(episode_seed(es.0, self.seed_index, es.1))
            }
            (None, s) => s.map(|s| s.wrapping_add(self.seed_index as u64)),
        }
    }

    fn reset(&mut self, seed: Option<u64>, obs: TensorViewMut<'_>) -> Result<()> {
        self.episode_return = 0.0;
        self.length = 0;
        let seed = self.next_seed(seed);
        self.env
            .reset(seed, &Info::new(), obs)
            .map(|_| ())
            .map_err(|e| with_index(self.index, e))
    }

    /// Steps, and on an episode end copies the final observation into `fin` and resets
    /// (`SAME_STEP`).
    fn step(
        &mut self,
        action: TensorView<'_>,
        mut obs: TensorViewMut<'_>,
        mut fin: TensorViewMut<'_>,
    ) -> Result<(Transition, Option<EpisodeStats>)> {
        let i = self.index;
        let t = self.env.step(action, obs.reborrow()).map_err(|e| with_index(i, e))?;
        self.episode_return += t.reward;
        self.length += 1;
        let mut stats = None;
        if t.done() {
            fin.copy_from(obs.as_view())?;
            stats = Some(EpisodeStats {
                env_index: i,
                episode_return: self.episode_return,
                length: self.length,
                terminated: t.terminated,
            });
            self.episode_return = 0.0;
            self.length = 0;
            let seed = self.next_seed(None);
            self.env.reset(seed, &Info::new(), obs).map_err(|e| with_index(i, e))?;
        }
        Ok((t, stats))
    }
}

/// Work for a worker thread.
enum Job {
    Reset(Option<u64>),
    Step(Vec<Tensor>),
    Render(usize),
    Close,
}

/// One env's results of a step done by a worker.
struct Stepped {
    obs: Tensor,
    final_obs: Option<Tensor>,
    transition: Transition,
    stats: Option<EpisodeStats>,
}

enum Reply {
    Reset(Result<Vec<Tensor>>),
    Stepped(Result<Vec<Stepped>>),
    Frame(Result<Tensor>),
    Closed(Result<()>),
}

/// How long a worker keeps polling for the next job before it sleeps, and how long the
/// caller polls for results. Polling avoids the cost of waking a sleeping thread, which on
/// virtual machines can exceed the duration of a whole env step.
const WORKER_SPIN: Duration = Duration::from_micros(300);
const CALLER_SPIN: Duration = Duration::from_millis(20);

fn recv_spin<T>(rx: &Receiver<T>, spin: Duration) -> Option<T> {
    let start = Instant::now();
    loop {
        match rx.try_recv() {
            Ok(v) => return Some(v),
            Err(TryRecvError::Disconnected) => return None,
            Err(TryRecvError::Empty) if start.elapsed() < spin => std::hint::spin_loop(),
            Err(TryRecvError::Empty) => return rx.recv().ok(),
        }
    }
}

fn caught<T>(f: impl FnOnce() -> Result<T>) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => Err(Error::Panic(crate::check::panic_message(p.as_ref()))),
    }
}

/// [`caught`] for one env: a panic is reported with the env's index.
fn caught_env<T>(i: usize, f: impl FnOnce() -> Result<T>) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => Err(with_index(i, Error::Panic(crate::check::panic_message(p.as_ref())))),
    }
}

/// A thread that owns a contiguous range of the envs and steps them on request.
struct Worker {
    first: usize,
    count: usize,
    jobs: Sender<Job>,
    replies: Receiver<Reply>,
    handle: Option<std::thread::JoinHandle<()>>,
}

fn worker_loop(
    mut slots: Vec<Slot>,
    space: crate::space::Space,
    mut obs: Vec<Tensor>,
    jobs: Receiver<Job>,
    replies: Sender<Reply>,
) {
    let mut fin: Vec<Tensor> = slots.iter().map(|_| space.zeros()).collect();
    while let Some(job) = recv_spin(&jobs, WORKER_SPIN) {
        let reply = match job {
            Job::Reset(seed) => Reply::Reset(caught(|| {
                for (slot, o) in slots.iter_mut().zip(obs.iter_mut()) {
                    let i = slot.index;
                    caught_env(i, || slot.reset(seed, o.view_mut()))?;
                }
                Ok(obs.clone())
            })),
            Job::Step(actions) => Reply::Stepped(caught(|| {
                let mut out = Vec::with_capacity(slots.len());
                for (k, slot) in slots.iter_mut().enumerate() {
                    let i = slot.index;
                    let (t, stats) =
                        caught_env(i, || slot.step(actions[k].view(), obs[k].view_mut(), fin[k].view_mut()))?;
                    let final_obs = t.done().then(|| fin[k].clone());
                    out.push(Stepped {
                        obs: obs[k].clone(),
                        final_obs,
                        transition: t,
                        stats,
                    });
                }
                Ok(out)
            })),
            Job::Render(k) => Reply::Frame(caught(|| slots[k].env.render_owned())),
            Job::Close => Reply::Closed(caught(|| {
                for s in slots.iter_mut() {
                    let i = s.index;
                    s.env.close().map_err(|e| with_index(i, e))?;
                }
                Ok(())
            })),
        };
        if replies.send(reply).is_err() {
            return;
        }
    }
}

/// N envs of one spec, stepped in lockstep with `SAME_STEP` autoreset. A panic in an env
/// (on any thread) becomes an [`Error::Panic`] naming the env.
///
/// With `threads > 1`, the envs are split into `threads` contiguous groups: the calling
/// thread steps the first group itself while one worker thread per other group steps its
/// own, so results never depend on the thread count.
pub struct VecEnv {
    local: Vec<Slot>,
    workers: Vec<Worker>,
    n: usize,
    spec: EnvSpec,
    obs: Tensor,
    final_obs: Tensor,
    finished: Vec<EpisodeStats>,
    diverged: Vec<usize>,
}

impl VecEnv {
    /// Builds a vector env. All envs must have the same spec. `threads <= 1` steps them in
    /// the calling thread; otherwise `threads - 1` worker threads share the work with it.
    pub fn new(envs: Vec<Box<dyn Env>>, threads: usize) -> Result<Self> {
        Self::build(envs, threads, None, None, 0)
    }

    /// [`VecEnv::new`] in episode-seed mode: after `reset(Some(s))`, every episode `k` of
    /// env `i` (the first and every automatic reset) starts from [`episode_seed`]`(s, i, k)`.
    pub fn with_episode_seeds(envs: Vec<Box<dyn Env>>, threads: usize) -> Result<Self> {
        Self::build(envs, threads, Some(0), None, 0)
    }

    /// [`VecEnv::with_episode_seeds`] for a slice of a larger vector: env `i` takes the
    /// seeds of env `first + i` of the whole, so `k` vectors of `m` envs built with
    /// `first = 0, m, 2m, ...` (rollout workers) play exactly the episodes of one vector of
    /// `k * m` envs.
    pub fn with_episode_seeds_from(envs: Vec<Box<dyn Env>>, threads: usize, first: usize) -> Result<Self> {
        Self::build(envs, threads, Some(0), None, first)
    }

    /// An episode-seed-mode vector brought back to where a checkpoint left it: env `i` is
    /// reset with the seed of episode `replays[i].episode` under `base` and steps through
    /// `replays[i].actions`, which gives the exact state of a deterministic env (observation,
    /// return and length so far). No reset is needed afterwards. If an env ends its episode
    /// during the replay (it is not deterministic), it is reset as usual and its replay
    /// stops there; [`VecEnv::diverged`] says which.
    pub fn resume(envs: Vec<Box<dyn Env>>, threads: usize, base: u64, replays: &[Replay]) -> Result<Self> {
        if replays.len() != envs.len() {
            return Err(Error::other(format!(
                "{} replays for {} envs: the checkpoint was made with another number of envs",
                replays.len(),
                envs.len()
            )));
        }
        Self::build(envs, threads, Some(base), Some(replays), 0)
    }

    /// The envs whose replay in [`VecEnv::resume`] ended early (not deterministic).
    pub fn diverged(&self) -> &[usize] {
        &self.diverged
    }

    fn build(
        envs: Vec<Box<dyn Env>>,
        threads: usize,
        episode_seeds: Option<u64>,
        replays: Option<&[Replay]>,
        first_seed_index: usize,
    ) -> Result<Self> {
        let mut slots = Vec::with_capacity(envs.len());
        for (index, env) in envs.into_iter().enumerate() {
            slots.push(Slot {
                index,
                seed_index: first_seed_index + index,
                env: EnvGuard::new(env)?,
                episode_return: 0.0,
                length: 0,
                episode_seeds: episode_seeds.map(|b| (b, 0)),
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
        let mut obs = spec.observation_space.zeros_batch(n);
        let mut final_obs = spec.observation_space.zeros_batch(n);
        let mut diverged = Vec::new();
        if let (Some(replays), Some(base)) = (replays, episode_seeds) {
            let obs_rows = obs.view_mut().rows_mut()?;
            let fin_rows = final_obs.view_mut().rows_mut()?;
            for (((slot, r), mut o), mut f) in slots.iter_mut().zip(replays).zip(obs_rows).zip(fin_rows) {
                let i = slot.index;
                slot.episode_seeds = Some((base, r.episode));
                slot.env
                    .reset(
                        Some(episode_seed(base, slot.seed_index, r.episode)),
                        &Info::new(),
                        o.reborrow(),
                    )
                    .map_err(|e| with_index(i, e))?;
                for a in &r.actions {
                    let (t, _) = caught_env(i, || slot.step(a.view(), o.reborrow(), f.reborrow()))?;
                    if t.done() {
                        diverged.push(i);
                        break;
                    }
                }
            }
        }
        let groups = threads.clamp(1, n);
        let chunk = n.div_ceil(groups);
        let mut rest = slots.split_off(chunk.min(n));
        let mut workers = Vec::new();
        while !rest.is_empty() {
            let tail = rest.split_off(chunk.min(rest.len()));
            let group = std::mem::replace(&mut rest, tail);
            let (first, count) = (group[0].index, group.len());
            let (job_tx, job_rx) = channel();
            let (reply_tx, reply_rx) = channel();
            let space = spec.observation_space.clone();
            let start: Vec<Tensor> = (first..first + count)
                .map(|i| obs.view().row(i).map(|r| r.to_tensor()))
                .collect::<Result<_>>()?;
            let handle = std::thread::Builder::new()
                .name(format!("wmrun-env-{first}"))
                .spawn(move || worker_loop(group, space, start, job_rx, reply_tx))
                .map_err(|e| Error::other(format!("cannot start an env worker thread: {e}")))?;
            workers.push(Worker {
                first,
                count,
                jobs: job_tx,
                replies: reply_rx,
                handle: Some(handle),
            });
        }
        Ok(VecEnv {
            obs,
            final_obs,
            diverged,
            local: slots,
            workers,
            n,
            spec,
            finished: Vec::new(),
        })
    }

    /// Number of envs.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Always false: a vector env has at least one env.
    pub fn is_empty(&self) -> bool {
        self.n == 0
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

    fn send(&self, w: usize, job: Job) -> Result<()> {
        self.workers[w]
            .jobs
            .send(job)
            .map_err(|_| Error::other(format!("env worker thread {w} has stopped")))
    }

    fn reply(&self, w: usize) -> Result<Reply> {
        recv_spin(&self.workers[w].replies, CALLER_SPIN)
            .ok_or_else(|| Error::other(format!("env worker thread {w} has stopped")))
    }

    /// Resets every env; env `i` gets seed `seed + i` (or no seed).
    pub fn reset(&mut self, seed: Option<u64>) -> Result<&Tensor> {
        for w in 0..self.workers.len() {
            self.send(w, Job::Reset(seed))?;
        }
        let mut first_err = None;
        let rows = self.obs.view_mut().rows_mut()?;
        for (slot, row) in self.local.iter_mut().zip(rows) {
            let i = slot.index;
            if let Err(e) = caught_env(i, || slot.reset(seed, row)) {
                first_err.get_or_insert(e);
            }
        }
        for w in 0..self.workers.len() {
            match self.reply(w)? {
                Reply::Reset(Ok(obs)) => {
                    let first = self.workers[w].first;
                    for (k, o) in obs.iter().enumerate() {
                        self.obs.view_mut().row_mut(first + k)?.copy_from(o.view())?;
                    }
                }
                Reply::Reset(Err(e)) => {
                    first_err.get_or_insert(e);
                }
                _ => return Err(Error::other("env worker answered out of turn")),
            }
        }
        match first_err {
            Some(e) => Err(e),
            None => Ok(&self.obs),
        }
    }

    /// Steps every env with its row of `actions` (`[N, ...action]`), resetting finished ones.
    pub fn step(&mut self, actions: TensorView<'_>) -> Result<VecStep> {
        let n = self.n;
        if actions.shape().first() != Some(&n) {
            return Err(Error::Shape(format!(
                "actions of shape {:?} for {n} envs; the leading axis must be {n}",
                actions.shape()
            )));
        }
        for w in 0..self.workers.len() {
            let (first, count) = (self.workers[w].first, self.workers[w].count);
            let rows = (first..first + count)
                .map(|i| actions.row(i).map(|r| r.to_tensor()))
                .collect::<Result<Vec<_>>>()?;
            self.send(w, Job::Step(rows))?;
        }
        let mut out = VecStep {
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            infos: vec![Info::new(); n],
        };
        let mut first_err = None;
        let mut stats = Vec::new();
        {
            let obs_rows = self.obs.view_mut().rows_mut()?;
            let fin_rows = self.final_obs.view_mut().rows_mut()?;
            for ((slot, o), f) in self.local.iter_mut().zip(obs_rows).zip(fin_rows) {
                let i = slot.index;
                match caught_env(i, || slot.step(actions.row(i)?, o, f)) {
                    Ok((t, s)) => {
                        out.rewards[i] = t.reward;
                        out.terminated[i] = t.terminated;
                        out.truncated[i] = t.truncated;
                        out.infos[i] = t.info;
                        stats.extend(s);
                    }
                    Err(e) => {
                        first_err.get_or_insert(e);
                    }
                }
            }
        }
        for w in 0..self.workers.len() {
            match self.reply(w)? {
                Reply::Stepped(Ok(results)) => {
                    let first = self.workers[w].first;
                    for (k, r) in results.into_iter().enumerate() {
                        let i = first + k;
                        self.obs.view_mut().row_mut(i)?.copy_from(r.obs.view())?;
                        if let Some(f) = &r.final_obs {
                            self.final_obs.view_mut().row_mut(i)?.copy_from(f.view())?;
                        }
                        out.rewards[i] = r.transition.reward;
                        out.terminated[i] = r.transition.terminated;
                        out.truncated[i] = r.transition.truncated;
                        out.infos[i] = r.transition.info;
                        stats.extend(r.stats);
                    }
                }
                Reply::Stepped(Err(e)) => {
                    first_err.get_or_insert(e);
                }
                _ => return Err(Error::other("env worker answered out of turn")),
            }
        }
        if let Some(e) = first_err {
            return Err(e);
        }
        stats.sort_by_key(|s| s.env_index);
        self.finished.extend(stats);
        Ok(out)
    }

    /// Takes the statistics of the episodes finished since the last call.
    pub fn drain_episodes(&mut self) -> Vec<EpisodeStats> {
        std::mem::take(&mut self.finished)
    }

    /// Renders env `i`.
    pub fn render(&mut self, i: usize) -> Result<Tensor> {
        if i >= self.n {
            return Err(Error::other(format!("no env {i} in a vector of {}", self.n)));
        }
        if i < self.local.len() {
            return self.local[i].env.render_owned();
        }
        let w = self.workers.iter().position(|w| i < w.first + w.count).expect("i < n");
        self.send(w, Job::Render(i - self.workers[w].first))?;
        match self.reply(w)? {
            Reply::Frame(r) => r,
            _ => Err(Error::other("env worker answered out of turn")),
        }
    }

    /// Closes every env.
    pub fn close(&mut self) -> Result<()> {
        for s in self.local.iter_mut() {
            let i = s.index;
            s.env.close().map_err(|e| with_index(i, e))?;
        }
        for w in 0..self.workers.len() {
            self.send(w, Job::Close)?;
            match self.reply(w)? {
                Reply::Closed(r) => r?,
                _ => return Err(Error::other("env worker answered out of turn")),
            }
        }
        Ok(())
    }
}

impl Drop for VecEnv {
    fn drop(&mut self) {
        for w in &mut self.workers {
            // Closing the job channel ends the worker's loop.
            let (dead, _) = channel();
            drop(std::mem::replace(&mut w.jobs, dead));
            if let Some(h) = w.handle.take() {
                let _ = h.join();
            }
        }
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

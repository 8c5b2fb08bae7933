//! [`Trainer`]: the training loop of `wmrun train` (its phases are described in
//! [`crate::train`]) as setup, one call per iteration, and finish.

use crate::agent::{Agent, make_agent, training_envs};
use crate::checkpoint::{
    BestInfo, EpisodeLog, ReturnWindow, RngState, TRAINER_FORMAT, TrainerState, read_trainer_state, save_best,
    save_evaluated, truncate_metrics, write_checkpoint,
};
use crate::config::{EvalSection, ImaginationSection, RunConfig, RunSection, WorldModelTrainingSection};
use crate::imagine::imagine;
use crate::pretrain::{pretrain, pretrain_steps};
use crate::progress::progress_bar;
use crate::refit::{replay_episodes, update_world_model};
use crate::registry::Registry;
use crate::rollout::{Rollout, collect};
use crate::runlog::{MetricsLine, RunLog};
use indicatif::ProgressBar;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Instant;
use wm_core::batch::rollout;
use wm_core::dataset::Episode;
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

/// What a checkpoint keeps of the loop besides the agent's weights: counters, the return
/// window and curve, the generator, the envs' episode logs and the world model's state.
struct Counters {
    /// The world model's recurrent state of the local envs (the workers keep their own).
    state: Option<Tensor>,
    /// Every env's episode index and actions so far (for exact resume).
    log: EpisodeLog,
    rng: ChaCha8Rng,
    returns: ReturnWindow,
    /// (env step, return) of every finished episode: the learning curve.
    history: Vec<(u64, f64)>,
    env_steps: u64,
    first_iteration: u64,
    /// Wall time before this process's loop (pretraining, or the time saved by a resumed run).
    wall_before: f64,
    best_eval: Option<f64>,
    /// Evaluation seconds in all, and those before a resume (already out of the saved wall
    /// time).
    eval_time: f64,
    eval_time_saved: f64,
}

impl Counters {
    /// A fresh run's: `wall_before` is the time its set-up took (pretraining included, so that
    /// comparisons with runs that have none, as ppo-pixels, are fair).
    fn fresh(n: usize, seed: u64, return_window: usize, state: Option<Tensor>, wall_before: f64) -> Self {
        Counters {
            state,
            log: EpisodeLog::new(n),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7261_6e64),
            returns: ReturnWindow::new(return_window),
            history: Vec::new(),
            env_steps: 0,
            first_iteration: 1,
            wall_before,
            best_eval: None,
            eval_time: 0.0,
            eval_time_saved: 0.0,
        }
    }

    /// A checkpoint's, with the shape of the world model's state checked.
    fn restored(st: &TrainerState, spec: &EnvSpec, mut state: Option<Tensor>) -> Result<Self> {
        if let Some(s) = &mut state {
            if s.numel() != st.wm_state.len() {
                return Err(Error::Shape(
                    "trainer.json: the world-model state has the wrong size".into(),
                ));
            }
            *s = Tensor::from_f32(s.shape(), st.wm_state.clone())?;
        }
        Ok(Counters {
            state,
            log: EpisodeLog::from_states(&st.envs, &spec.action_space)?.0,
            rng: st.rng.restore()?,
            returns: st.returns.clone(),
            history: st.history.clone(),
            env_steps: st.env_steps,
            first_iteration: st.iteration + 1,
            wall_before: st.wall_time_s,
            best_eval: st.best_eval,
            eval_time: st.eval_time_s,
            eval_time_saved: st.eval_time_s,
        })
    }
}

/// One training run in progress: the agent, its envs (or rollout workers), and every counter
/// a checkpoint keeps.
pub(crate) struct Trainer<'r> {
    registry: &'r Registry,
    config: RunConfig,
    dir: PathBuf,
    spec: EnvSpec,
    agent: Agent,
    /// The local envs (none when rollout workers collect).
    venv: Option<VecEnv>,
    /// The rollout workers, if the run has them.
    remote: Option<crate::workers::Remote>,
    /// What a checkpoint keeps of the loop.
    c: Counters,
    iterations: u64,
    /// Pretraining episodes replayed beside each world-model update.
    replay: Vec<Episode>,
    frame_skip: u64,
    pretrain_steps: u64,
    run: RunSection,
    wmt: WorldModelTrainingSection,
    imagination: ImaginationSection,
    eval: EvalSection,
    out: RunLog,
    bar: ProgressBar,
    start: Instant,
}

impl<'r> Trainer<'r> {
    /// Makes the envs and the agent, pretrains the world model (a fresh run) or restores the
    /// checkpoint `resume_from`, and opens what the run writes.
    pub(crate) fn setup(registry: &'r Registry, mut config: RunConfig, resume_from: Option<PathBuf>) -> Result<Self> {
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
        let replay = replay_episodes(&config, &dir)?;
        // Env frames (physics steps): decisions times the env's action repeat, with the world
        // model's pretraining episodes counted too.
        let frame_skip = spec.metadata.get("frame_skip").and_then(|f| f.as_u64()).unwrap_or(1);
        let steps_per_iter = (run.rollout_steps * n) as u64;
        let iterations = run.total_steps.div_ceil(steps_per_iter);
        let state = match &mut agent.world_model {
            Some(wm) if workers == 0 => Some(wm.initial_state(n)?),
            _ => None,
        };
        let c = match (&saved, &resume_from) {
            (Some(st), Some(ckpt)) => {
                agent.load(ckpt)?;
                if let Some(venv) = &venv
                    && !venv.diverged().is_empty()
                {
                    eprintln!(
                        "warning: envs {:?} did not replay to their checkpointed state (the env is not \
                         deterministic); they continue from a fresh episode",
                        venv.diverged()
                    );
                }
                let c = Counters::restored(st, &spec, state)?;
                truncate_metrics(&dir.join("metrics.jsonl"), st.iteration)?;
                eprintln!(
                    "resuming {} at iteration {} ({} env steps)",
                    dir.display(),
                    st.iteration,
                    c.env_steps
                );
                c
            }
            _ => {
                if let Some(venv) = &mut venv {
                    venv.reset(Some(run.seed))?;
                }
                let wall = setup_start.elapsed().as_secs_f64();
                Counters::fresh(n, run.seed, run.return_window, state, wall)
            }
        };
        let remote = if workers > 0 {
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
        let mut out = RunLog::open(&dir, run.tensorboard)?;
        if saved.is_none() {
            out.pretraining_pictures()?;
        }
        let total = iterations * steps_per_iter;
        let bar = progress_bar(
            total,
            run.progress,
            "{spinner} train [{elapsed_precise}] {wide_bar} {human_pos}/{human_len} steps ({per_sec}, ETA {eta}) {msg}",
        );
        bar.set_position(c.env_steps.min(total));
        Ok(Trainer {
            registry,
            pretrain_steps: pretrain_steps(&dir),
            dir,
            spec,
            agent,
            venv,
            remote,
            c,
            iterations,
            replay,
            frame_skip,
            wmt: config.world_model_training.clone(),
            imagination: config.imagination.clone(),
            eval: config.eval.clone(),
            run,
            config,
            out,
            bar,
            start: Instant::now(),
        })
    }

    /// The iterations this process runs (after a resume, from the checkpoint's next one).
    pub(crate) fn iterations(&self) -> std::ops::RangeInclusive<u64> {
        self.c.first_iteration..=self.iterations
    }

    /// One iteration of the loop: phases 1 to 6 of [`crate::train`].
    pub(crate) fn iterate(&mut self, iteration: u64) -> Result<()> {
        let iter_start = Instant::now();
        let (t_len, last) = (self.run.rollout_steps, iteration == self.iterations);
        // No update in the last iteration: no policy update would follow it, and the run's
        // final agent would pair the policy with features it never saw.
        let train_wm = self.agent.world_model.is_some()
            && self.wmt.every > 0
            && (iteration as usize).is_multiple_of(self.wmt.every)
            && (self.wmt.until == 0 || self.c.env_steps < self.wmt.until)
            && !last;
        // ---- 1. real rollout: here, or from the rollout workers -------------------------------
        let mut worker_metrics = Metrics::new();
        let Rollout {
            batch,
            real,
            episodes,
            n: got,
        } = match (&mut self.venv, &mut self.remote) {
            (Some(venv), _) => collect(
                &mut self.agent,
                venv,
                &mut self.c.state,
                Some(&mut self.c.log),
                t_len,
                train_wm || self.imagination.enabled,
                &mut self.c.rng,
                &self.bar,
            )?,
            (None, Some(remote)) => {
                let seed = self.c.rng.random();
                let (r, m) = remote.rollout(
                    &self.agent,
                    iteration,
                    seed,
                    train_wm,
                    self.imagination.enabled,
                    &self.bar,
                )?;
                worker_metrics = m;
                r
            }
            (None, None) => unreachable!("a run has envs or workers"),
        };
        for ep in &episodes {
            let at = self.c.env_steps + (ep.t as u64 + 1) * got as u64;
            self.c.returns.push(ep.ret, ep.len);
            self.c.history.push((at, ep.ret));
        }
        self.c.env_steps += (t_len * got) as u64;
        let rollout_s = iter_start.elapsed().as_secs_f64();

        // ---- 2. learn from it ------------------------------------------------------------------
        let learn_start = Instant::now();
        let policy_metrics = self.agent.policy.learn(&batch)?;
        drop(batch);

        // ---- 3. imagination -------------------------------------------------------------------
        let mut imagined_metrics = Metrics::new();
        if self.imagination.enabled && !real.latents.is_empty() {
            let imagined = imagine(&mut self.agent, &real, got, &self.imagination, &mut self.c.rng)?;
            let r = imagined.get(rollout::REWARDS)?.as_f32().unwrap_or(&[]);
            let mean_r = r.iter().map(|&x| x as f64).sum::<f64>() / r.len().max(1) as f64;
            imagined_metrics = self.agent.policy.learn(&imagined)?;
            imagined_metrics.insert("reward_mean".into(), mean_r);
        }
        let learn_s = learn_start.elapsed().as_secs_f64();

        // ---- 4. evaluation on held-out tracks (its time is not training time) ------------------
        // Before the world-model update: the agent evaluated (and kept as `best`) is the policy
        // with the world model whose features it has just learnt from.
        let eval_now = self.eval.every > 0 && ((iteration as usize).is_multiple_of(self.eval.every) || last);
        let (eval_metrics, eval_gif) = if eval_now {
            self.evaluate(iteration)?
        } else {
            (Metrics::new(), None)
        };

        // ---- 5. world-model update ---------------------------------------------------------
        let wm_start = Instant::now();
        let mut wm_metrics = Metrics::new();
        if train_wm && let Some(wm) = &mut self.agent.world_model {
            // `world_model_training.anneal`: linearly to nothing over the run, as the policy's rate.
            let keep = if self.wmt.anneal {
                1.0 - iteration as f64 / self.iterations as f64
            } else {
                1.0
            };
            wm_metrics = update_world_model(wm.as_mut(), &real, got, &self.replay, &self.wmt, keep, &mut self.c.rng)?;
            // An annealed refit that trained no batch left the world model as it was: the
            // workers' copy is still current.
            let trained = wm_metrics.get("batches").is_some_and(|&b| b > 0.0);
            if trained && let Some(remote) = &mut self.remote {
                remote.world_model_changed();
            }
        }
        let wm_s = wm_start.elapsed().as_secs_f64();
        drop(real);

        // ---- 6. metrics, pictures, checkpoints -------------------------------------------------
        let wall =
            self.c.wall_before + self.start.elapsed().as_secs_f64() - (self.c.eval_time - self.c.eval_time_saved);
        let mut m = MetricsLine::new(iteration, self.c.env_steps, self.c.returns.total);
        m.put("wall_time_s", wall);
        m.put(
            "frames",
            ((self.c.env_steps + self.pretrain_steps) * self.frame_skip) as f64,
        );
        m.put(
            "steps_per_sec",
            (t_len * got) as f64 / iter_start.elapsed().as_secs_f64().max(1e-9),
        );
        m.put("time/rollout_s", rollout_s);
        m.put("time/learn_s", learn_s);
        m.put("time/world_model_s", wm_s);
        if let Some((mean, median, len)) = self.c.returns.summary() {
            m.put("return_mean", mean);
            m.put("return_median", median);
            m.put("length_mean", len);
            self.bar.set_message(format!("return {mean:.2}"));
        }
        m.put_all("policy/", &policy_metrics);
        m.put_all("imagined/", &imagined_metrics);
        m.put_all("world_model/", &wm_metrics);
        m.put_all("", &worker_metrics);
        m.put_all("", &eval_metrics);
        self.out.write(m, self.c.env_steps, eval_gif.as_deref())?;
        let title = format!("{} / {}: episode return", self.spec.id, self.config.policy.name);
        self.out
            .draw_curves(&title, &self.c.history, self.run.return_window.min(20));
        if (self.run.checkpoint_every > 0 && (iteration as usize).is_multiple_of(self.run.checkpoint_every)) || last {
            self.checkpoint(iteration, wall)?;
        }
        Ok(())
    }

    /// Phase 4: the deterministic policy on the held-out tracks; keeps the best agent as
    /// `checkpoints/best`. Returns the `eval/...` metrics and the recorded episode, if any.
    fn evaluate(&mut self, iteration: u64) -> Result<(Metrics, Option<PathBuf>)> {
        let eval_start = Instant::now();
        let mut metrics = Metrics::new();
        let eval_dir = self.dir.join("eval");
        std::fs::create_dir_all(&eval_dir)
            .map_err(|e| Error::Io(format!("cannot create {}: {e}", eval_dir.display())))?;
        let record = self
            .eval
            .record
            .then(|| eval_dir.join(format!("iter-{iteration:08}.gif")));
        let opts = crate::eval::EvalOptions {
            episodes: self.eval.episodes,
            seed: self.eval.seed,
            progress: false,
            record: record.clone(),
            ..Default::default()
        };
        self.bar
            .set_message(format!("evaluating on {} tracks", self.eval.episodes));
        let played = crate::eval::play(self.registry, &self.config, &mut self.agent, &opts)?;
        // Every track's return, in the report format of `wmrun eval --json`, so a rule that
        // chooses the agent on fewer tracks can be judged from the run alone.
        let report = crate::eval::EvalReport {
            run: self.dir.display().to_string(),
            checkpoint: format!("validation at iteration {iteration}"),
            trained_env_steps: self.c.env_steps,
            env: self.spec.id.clone(),
            seed: opts.seed,
            deterministic: !opts.stochastic,
            returns: played.returns,
            lengths: played.lengths,
            tiles_skipped: played.tiles_skipped,
            threshold: self.spec.metadata.get("reward_threshold").and_then(|t| t.as_f64()),
            training_seeds_checked: 0,
        };
        let st = report.stats();
        wm_core::write_atomic(
            &eval_dir.join(format!("iter-{iteration:08}.json")),
            report.to_json()?.as_bytes(),
        )?;
        metrics.insert("eval/return_mean".into(), st.mean);
        metrics.insert("eval/return_std".into(), st.std);
        metrics.insert("eval/return_min".into(), st.min);
        if let Some(share) = st.share_at_threshold {
            metrics.insert("eval/share_at_threshold".into(), share);
        }
        let info = BestInfo {
            iteration,
            env_steps: self.c.env_steps,
            frames: (self.c.env_steps + self.pretrain_steps) * self.frame_skip,
            validation_mean: st.mean,
            validation_episodes: self.eval.episodes,
            validation_seed: self.eval.seed,
        };
        if self.eval.keep {
            save_evaluated(&self.agent, &self.dir, &format!("eval-{iteration:08}"), &info)?;
        }
        if self.c.best_eval.is_none_or(|b| st.mean > b) {
            self.c.best_eval = Some(st.mean);
            save_best(&self.agent, &self.dir, &info)?;
        }
        self.c.eval_time += eval_start.elapsed().as_secs_f64();
        metrics.insert("time/eval_s".into(), self.c.eval_time);
        Ok((metrics, record))
    }

    /// Writes a checkpoint of everything the run needs to continue exactly.
    fn checkpoint(&self, iteration: u64, wall: f64) -> Result<()> {
        let st = TrainerState {
            format: TRAINER_FORMAT.into(),
            iteration,
            env_steps: self.c.env_steps,
            returns: self.c.returns.clone(),
            history: self.c.history.clone(),
            rng: RngState::of(&self.c.rng),
            envs: if self.remote.is_some() {
                vec![]
            } else {
                self.c.log.states()
            },
            wm_state: self
                .c
                .state
                .as_ref()
                .and_then(|s| s.as_f32().map(|v| v.to_vec()))
                .unwrap_or_default(),
            wall_time_s: wall,
            best_eval: self.c.best_eval,
            eval_time_s: self.c.eval_time,
        };
        write_checkpoint(&self.dir, &self.agent, &st, self.run.keep_checkpoints)
    }

    /// Closes the envs, tells the workers the run is over, and reports.
    pub(crate) fn finish(mut self) -> Result<TrainSummary> {
        self.bar.finish_and_clear();
        if let Some(venv) = &mut self.venv {
            venv.close()?;
        }
        if let Some(remote) = self.remote.take() {
            remote.finish("the run is finished");
        }
        Ok(TrainSummary {
            dir: self.dir,
            iterations: self.iterations,
            env_steps: self.c.env_steps,
            mean_return: self.c.returns.summary().map(|s| s.0),
            episodes: self.c.returns.total,
        })
    }
}

//! Rollout workers: `wmrun worker` and the learner side of `run.workers.count > 0`.
//!
//! The learner (an ordinary `wmrun train` whose `[run.workers]` has `count = K`) does
//! everything but the real rollouts: pretraining, PPO, imagination, world-model updates,
//! metrics and checkpoints. Each iteration it publishes versioned weights (the policy's
//! checkpoint file, and the world model's when it changed), waits for one rollout from each
//! of the K workers collected with them, merges them into the rollout of one vector of all
//! their envs and learns from it as a single process would. Worker `k` runs envs
//! `k * m .. (k + 1) * m` of the run's `num_envs = K * m` with those envs' own episode seeds,
//! so the workers together play the episodes one process would.
//!
//! **Stale data.** Workers collect with the newest weights they have and wait for newer ones
//! after each rollout, so in the normal course every rollout is on-policy. A rollout that
//! arrives for an older version (its worker was too slow and the learner went on without it
//! after `timeout_s`) is dropped and counted (`workers/stale`), unless
//! `run.workers.max_staleness` allows it; then PPO's importance ratio against the
//! log-probabilities the worker recorded corrects for the older policy, within its clip.
//!
//! **Faults.** A worker that dies frees its index (its liveliness token goes) and a new one
//! can take it; the learner waits `timeout_s` for missing rollouts, then learns from those
//! that came (`workers/missing`). With none at all for `wait_s` it stops with an error; the
//! last checkpoint stays and `wmrun train --resume` continues. Workers exit when the
//! learner says the run is over, or with an error when it is gone for their `--timeout`.

use crate::agent::Agent;
use crate::registry::Registry;
use crate::rollout::Rollout;
use clap::Args;
use indicatif::ProgressBar;
use std::path::PathBuf;
use std::process::ExitCode;
use wm_core::{Metrics, Result};

/// Arguments of `wmrun worker`.
#[derive(Args, Debug)]
pub struct WorkerArgs {
    /// The learner's name (its `run.workers.name`).
    #[arg(long, default_value = "wmrun")]
    pub learner: String,
    /// An endpoint to connect to: the learner's (default `tcp/127.0.0.1:7448`) or a zenoh
    /// router's (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// A zenoh config file (JSON5); `--connect` overrides its endpoints.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// A file holding the deployment's shared secret (the learner's `run.workers.secret_file`);
    /// default: the `WMRUN_ZENOH_SECRET` variable, or none.
    #[arg(long = "zenoh-secret-file", value_name = "FILE")]
    pub zenoh_secret_file: Option<PathBuf>,
    /// Seconds to wait for the learner (to join, and for each new version of the weights).
    #[arg(long, default_value_t = 600.0)]
    pub timeout: f64,
    /// Threads stepping this worker's envs (default: the run's `env_threads`).
    #[arg(long)]
    pub env_threads: Option<usize>,
    /// Show a progress bar.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub progress: bool,
    /// Run the learner's config even when it makes this worker load code from paths it names
    /// (a `gym:` env's `sys_path` or `python`). Without it such a config is refused: a peer
    /// posing as the learner must not choose code for this machine to run.
    #[arg(long, default_value_t = false)]
    pub trust_learner_code: bool,
}

/// The env config keys of a learner's config that make a worker load code from paths the
/// config names; `Err` names them unless the worker trusts the learner.
#[cfg_attr(not(feature = "zenoh"), allow(dead_code))]
fn check_learner_code(env: &crate::config::PluginSection, trusted: bool) -> Result<()> {
    let set: Vec<&str> = ["sys_path", "python"]
        .into_iter()
        .filter(|k| match env.config.get(*k) {
            None | Some(serde_json::Value::Null) => false,
            Some(serde_json::Value::Array(a)) => !a.is_empty(),
            Some(serde_json::Value::String(s)) => !s.is_empty(),
            Some(_) => true,
        })
        .collect();
    if set.is_empty() || trusted {
        return Ok(());
    }
    Err(wm_core::Error::config(
        "--trust-learner-code",
        format!(
            "the learner's config sets env.{} for `{}`, which would make this worker import Python from paths the \
             learner names; start the worker with --trust-learner-code if you trust that learner (and use a shared \
             secret, docs/PROTOCOL.md \"Threat model\")",
            set.join(" and env."),
            env.name
        ),
    ))
}

/// The learner's link to its workers (see the module docs).
pub(crate) struct Remote {
    #[cfg(feature = "zenoh")]
    learner: wm_workers::Learner,
    #[cfg(feature = "zenoh")]
    dir: PathBuf,
    #[cfg(feature = "zenoh")]
    section: crate::config::WorkersSection,
    #[cfg(feature = "zenoh")]
    world_model: Option<(u64, Vec<u8>)>,
    #[cfg(feature = "zenoh")]
    world_model_version: u64,
    /// `[rollout_steps, num_envs / count]`: the shape of every worker's rollout.
    #[cfg(feature = "zenoh")]
    rollout_shape: [usize; 2],
}

#[cfg(feature = "zenoh")]
impl Remote {
    /// Starts the learner for `run.workers`, handing workers `config` (TOML) and the episode
    /// seed base. Weights are staged in `<run_dir>/.weights`.
    pub(crate) fn start(
        run: &crate::config::RunSection,
        config: String,
        seed_base: u64,
        run_dir: &std::path::Path,
    ) -> Result<Remote> {
        use wm_env_zenoh::NetConfig;
        let w = &run.workers;
        let net = NetConfig {
            zenoh_config: w.zenoh_config.as_ref().map(PathBuf::from),
            listen: (!w.listen.is_empty()).then(|| w.listen.clone()),
            connect: (!w.connect.is_empty()).then(|| w.connect.clone()),
            secret_file: w.secret_file.as_ref().map(PathBuf::from),
        };
        let learner = wm_workers::Learner::start(&net, &w.name, w.count, config, seed_base)
            .map_err(|e| e.in_section("run.workers"))?;
        let on = if learner.endpoints().is_empty() {
            "the endpoints of its zenoh config".to_string()
        } else {
            learner.endpoints().join(", ")
        };
        eprintln!(
            "learner `{}` waits for {} workers on {on}: start each with `wmrun worker --learner {} --connect {}`",
            w.name,
            w.count,
            w.name,
            learner.endpoints().first().map(String::as_str).unwrap_or("<endpoint>")
        );
        Ok(Remote {
            learner,
            dir: run_dir.join(".weights"),
            section: w.clone(),
            world_model: None,
            world_model_version: 0,
            rollout_shape: [run.rollout_steps, run.num_envs / w.count.max(1)],
        })
    }

    /// The world model learned: workers get its new weights with the next version.
    pub(crate) fn world_model_changed(&mut self) {
        self.world_model = None;
    }

    /// Publishes the agent's weights as `version` and gathers the workers' rollouts made with
    /// them, merged; also returns the `workers/...` metrics.
    pub(crate) fn rollout(
        &mut self,
        agent: &Agent,
        version: u64,
        seed: u64,
        frames: bool,
        latents: bool,
        bar: &ProgressBar,
    ) -> Result<(Rollout, Metrics)> {
        use std::time::{Duration, Instant};
        use wm_core::Error;
        use wm_workers::Weights;
        let io = |what: &str, p: &std::path::Path, e: std::io::Error| {
            Error::Io(format!("cannot {what} {}: {e}", p.display()))
        };
        std::fs::create_dir_all(&self.dir).map_err(|e| io("create", &self.dir, e))?;
        let policy_path = self.dir.join(crate::files::POLICY);
        agent.policy.save(&policy_path)?;
        let mut files = vec![(
            crate::files::POLICY.to_string(),
            std::fs::read(&policy_path).map_err(|e| io("read", &policy_path, e))?,
        )];
        if let Some(wm) = &agent.world_model {
            if self.world_model.is_none() {
                let p = self.dir.join(crate::files::WORLD_MODEL);
                wm.save(&p)?;
                self.world_model_version += 1;
                let bytes = std::fs::read(&p).map_err(|e| io("read", &p, e))?;
                self.world_model = Some((self.world_model_version, bytes));
            }
            if let Some((_, bytes)) = &self.world_model {
                files.push((crate::files::WORLD_MODEL.to_string(), bytes.clone()));
            }
        }
        self.learner.publish(Weights {
            version,
            world_model_version: self.world_model_version,
            seed,
            frames,
            latents,
            files,
        })?;
        let start = Instant::now();
        let s = &self.section;
        let g = self.learner.gather(
            version,
            s.max_staleness,
            Duration::from_secs_f64(s.timeout_s),
            Duration::from_secs_f64(s.wait_s),
            |secs, joined| {
                say(
                    bar,
                    format!(
                        "waiting {secs:.0} s for rollouts of version {version} ({joined} of {} workers joined)",
                        s.count
                    ),
                )
            },
        )?;
        let wait_s = start.elapsed().as_secs_f64();
        if !g.missing.is_empty() {
            say(
                bar,
                format!(
                    "version {version}: no rollout from worker(s) {:?} within {:.0} s; learning from the {} that came",
                    g.missing,
                    s.timeout_s,
                    g.rollouts.len()
                ),
            );
        }
        // A worker's rollout of another shape (a bug, or a peer that is not what it says) is
        // left out like a missing one, never merged into the batch.
        let want = self.rollout_shape;
        let mut dicts = Vec::with_capacity(g.rollouts.len());
        let mut misshapen = 0usize;
        for r in g.rollouts {
            let shape = r.dict.get_opt("ppo/log_probs").map(|t| t.shape().to_vec());
            if shape.as_deref() == Some(&want[..]) {
                dicts.push(r.dict);
            } else {
                misshapen += 1;
                say(
                    bar,
                    format!(
                        "version {version}: worker {} sent a rollout of shape {shape:?}, not {want:?} \
                         (rollout_steps x its envs): left out",
                        r.index
                    ),
                );
            }
        }
        if dicts.is_empty() {
            return Err(Error::other(format!(
                "version {version}: no usable rollout came from any worker (run.workers.timeout_s = {})",
                s.timeout_s
            )));
        }
        let merged = crate::rollout::from_dict(&crate::rollout::merge(&dicts)?)?;
        bar.inc((merged.n * merged.batch.get(wm_core::batch::rollout::LOG_PROBS)?.shape()[0]) as u64);
        let mut m = Metrics::new();
        m.insert("workers/rollouts".into(), dicts.len() as f64);
        m.insert("workers/missing".into(), (g.missing.len() + misshapen) as f64);
        m.insert("workers/stale".into(), g.stale as f64);
        m.insert("workers/rejected".into(), self.learner.rejections().total() as f64);
        m.insert("time/wait_s".into(), wait_s);
        Ok((merged, m))
    }

    /// Tells the workers the run is over.
    pub(crate) fn finish(self, why: &str) {
        self.learner.stop(why);
        let _ = std::fs::remove_dir_all(&self.dir);
        // Workers ask again within half a second; give them the answer before the session ends.
        std::thread::sleep(std::time::Duration::from_millis(1500));
    }
}

#[cfg(not(feature = "zenoh"))]
impl Remote {
    pub(crate) fn start(
        _run: &crate::config::RunSection,
        _config: String,
        _seed_base: u64,
        _run_dir: &std::path::Path,
    ) -> Result<Remote> {
        Err(no_zenoh())
    }

    pub(crate) fn world_model_changed(&mut self) {}

    pub(crate) fn rollout(
        &mut self,
        _agent: &Agent,
        _version: u64,
        _seed: u64,
        _frames: bool,
        _latents: bool,
        _bar: &ProgressBar,
    ) -> Result<(Rollout, Metrics)> {
        Err(no_zenoh())
    }

    pub(crate) fn finish(self, _why: &str) {}
}

#[cfg(not(feature = "zenoh"))]
fn no_zenoh() -> wm_core::Error {
    wm_core::Error::other(
        "rollout workers need the `zenoh` feature (on by default), which this wmrun was built without: rebuild with \
         `cargo build --release --features zenoh`",
    )
}

/// Without the `zenoh` feature, `wmrun worker` says how to get it.
#[cfg(not(feature = "zenoh"))]
pub fn worker(registry: &Registry, a: WorkerArgs) -> Result<ExitCode> {
    let _ = (registry, a);
    Err(no_zenoh())
}

/// A log line above the progress bar, or on stderr when there is none.
#[cfg(feature = "zenoh")]
fn say(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// Mixes a worker's index into the learner's rollout seed.
pub fn worker_seed(seed: u64, index: u32) -> u64 {
    seed ^ (index as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// Runs `wmrun worker`: joins the learner, builds its slice of the run's envs and the agent,
/// then collects one rollout per version of the weights until the learner says the run is
/// over.
#[cfg(feature = "zenoh")]
pub fn worker(registry: &Registry, a: WorkerArgs) -> Result<ExitCode> {
    use crate::agent::{make_agent, training_envs};
    use crate::config::{Overrides, RunConfig};
    use crate::progress::progress_bar;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use std::time::Duration;
    use wm_core::{Error, VecEnv};
    use wm_env_zenoh::NetConfig;
    use wm_workers::{Next, WorkerLink};

    if !(a.timeout.is_finite() && a.timeout > 0.0) {
        return Err(Error::config("--timeout", "must be a positive number of seconds"));
    }
    let net = NetConfig {
        zenoh_config: a.zenoh_config.clone(),
        listen: None,
        connect: Some(if a.connect.is_empty() && a.zenoh_config.is_none() {
            vec![wm_workers::DEFAULT_ENDPOINT.to_string()]
        } else {
            a.connect.clone()
        }),
        secret_file: a.zenoh_secret_file.clone(),
    };
    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
    let me = format!("{}:{}", host.trim(), std::process::id());
    let (link, welcome) = WorkerLink::join(&net, &a.learner, &me, Duration::from_secs_f64(a.timeout))?;
    let mut config = RunConfig::from_toml_str(&welcome.config, &Overrides::default())
        .map_err(|e| Error::other(format!("the learner's config does not load here: {e}")))?;
    check_learner_code(&config.env, a.trust_learner_code)?;
    let (index, workers) = (welcome.index, welcome.workers.max(1) as usize);
    let m = config.run.num_envs / workers;
    if m == 0 {
        return Err(Error::other(format!(
            "the learner's run has {} envs for {workers} workers",
            config.run.num_envs
        )));
    }
    let envs = training_envs(registry, &mut config, m)?;
    let threads = a.env_threads.unwrap_or(config.run.env_threads);
    let mut venv = VecEnv::with_episode_seeds_from(envs, threads, index as usize * m)?;
    venv.reset(Some(welcome.seed_base))?;
    let spec = venv.spec().clone();
    let mut agent = make_agent(registry, &mut config, &spec)?;
    let mut state = match &mut agent.world_model {
        Some(wm) => Some(wm.initial_state(m)?),
        None => None,
    };
    let run = &config.run;
    let per_iteration = (run.rollout_steps * run.num_envs) as u64;
    let iterations = run.total_steps.div_ceil(per_iteration);
    eprintln!(
        "worker {index} of {workers} (`{me}`) for learner `{}`: envs {}..{} of `{}`, {} steps per rollout",
        a.learner,
        index as usize * m,
        (index as usize + 1) * m,
        spec.id,
        run.rollout_steps * m
    );
    let bar = progress_bar(
        iterations * (run.rollout_steps * m) as u64,
        a.progress,
        "{spinner} worker [{elapsed_precise}] {wide_bar} {human_pos}/{human_len} steps ({per_sec}, ETA {eta}) {msg}",
    );
    let scratch = std::env::temp_dir().join(format!("wmrun-worker-{:016x}", link.id()));
    std::fs::create_dir_all(&scratch).map_err(|e| Error::Io(format!("cannot create {}: {e}", scratch.display())))?;
    let (mut have, mut have_wm) = (0u64, None);
    let why: String = loop {
        let w = match link.next_weights(have, have_wm)? {
            Next::Weights(w) => w,
            Next::Stop(why) => break why,
        };
        for (name, bytes) in &w.files {
            if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
                return Err(Error::other(format!("the learner sent a file named {name:?}")));
            }
            wm_core::write_atomic(&scratch.join(name), bytes)?;
        }
        let has = |n: &str| w.files.iter().any(|(f, _)| f == n);
        if !has(crate::files::POLICY) {
            return Err(Error::other(format!(
                "the learner's weights have no {}",
                crate::files::POLICY
            )));
        }
        agent
            .policy
            .load(&scratch.join(crate::files::POLICY))
            .map_err(|e| Error::other(format!("the learner's policy weights do not load: {e}")))?;
        if let Some(wm) = &mut agent.world_model
            && has(crate::files::WORLD_MODEL)
        {
            wm.load(&scratch.join(crate::files::WORLD_MODEL))
                .map_err(|e| Error::other(format!("the learner's world-model weights do not load: {e}")))?;
            have_wm = Some(w.world_model_version);
        }
        if agent.world_model.is_some() && have_wm != Some(w.world_model_version) {
            return Err(Error::other(format!(
                "the learner sent no world model for version {} and this worker has none",
                w.world_model_version
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(worker_seed(w.seed, index));
        let r = crate::rollout::collect(
            &mut agent,
            &mut venv,
            &mut state,
            None,
            config.run.rollout_steps,
            w.frames || w.latents,
            &mut rng,
            &bar,
        )?;
        bar.set_message(format!("weights v{}", w.version));
        let dict = crate::rollout::to_dict(&r, w.frames, w.latents)?;
        have = w.version;
        if let Some(why) = link.send_rollout(index, w.version, dict)? {
            break why;
        }
    };
    bar.finish_and_clear();
    let _ = std::fs::remove_dir_all(&scratch);
    let _ = venv.close();
    eprintln!("worker {index}: {why}");
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PluginSection;

    #[test]
    fn a_learner_config_that_loads_code_needs_trust() {
        let env = |config: serde_json::Value| PluginSection {
            name: "gym:CarRacing-v3".into(),
            config,
        };
        assert!(check_learner_code(&env(serde_json::json!({"sys_path": []})), false).is_ok());
        let e = check_learner_code(&env(serde_json::json!({"sys_path": ["/tmp/x"]})), false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("env.sys_path") && e.contains("--trust-learner-code"), "{e}");
        let e = check_learner_code(&env(serde_json::json!({"python": "/opt/py"})), false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("env.python"), "{e}");
        assert!(check_learner_code(&env(serde_json::json!({"sys_path": ["/tmp/x"]})), true).is_ok());
    }
}

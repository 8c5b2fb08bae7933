//! The agent a run trains: its policy, behind a world model when there is one, built from
//! the registry with every plugin config resolved; the envs it trains on; and the checks of
//! what its plugins return before the host uses it.

use crate::config::RunConfig;
use crate::registry::Registry;
use std::path::Path;
use wm_core::{
    ActOutput, DType, EnvSpec, Error, PluginKind, Policy, PolicyContext, Result, Space, Tensor, TensorView, VecEnv,
    WorldModel, WorldModelContext,
};

/// The models of an agent: a policy, optionally behind a world model.
pub struct Agent {
    /// The world model turning observations into features, if any.
    pub world_model: Option<Box<dyn WorldModel>>,
    /// The policy.
    pub policy: Box<dyn Policy>,
}

/// Builds `num_envs` envs of a config (resolving its env config in place).
pub fn make_envs(registry: &Registry, config: &mut RunConfig, num_envs: usize) -> Result<Vec<Box<dyn wm_core::Env>>> {
    let (env_entry, env_config) = registry
        .lookup(PluginKind::Env, &config.env.name, &config.env.config)
        .map_err(|e| e.in_section("env"))?;
    config.env.config = env_entry.resolve_config(&env_config).map_err(|e| e.in_section("env"))?;
    (0..num_envs)
        .map(|_| env_entry.make_env(&config.env.config).map_err(|e| e.in_section("env")))
        .collect()
}

/// Builds `num_envs` training envs: [`make_envs`], each behind a
/// [`crate::stall::StallLimit`] when `run.stall_steps > 0` (terminating the stalled episode
/// when `run.stall_terminates`), and behind a [`crate::stall::SkipLimit`] when
/// `run.skip_tiles > 0`.
pub fn training_envs(
    registry: &Registry,
    config: &mut RunConfig,
    num_envs: usize,
) -> Result<Vec<Box<dyn wm_core::Env>>> {
    let envs = make_envs(registry, config, num_envs)?;
    let (limit, terminate) = (config.run.stall_steps, config.run.stall_terminates);
    let skips = config.run.skip_tiles;
    Ok(envs
        .into_iter()
        .map(|e| {
            let e = if limit == 0 {
                e
            } else {
                Box::new(crate::stall::StallLimit::new(e, limit).terminating(terminate)) as Box<dyn wm_core::Env>
            };
            if skips == 0 {
                e
            } else {
                Box::new(crate::stall::SkipLimit::new(e, skips)) as Box<dyn wm_core::Env>
            }
        })
        .collect())
}

/// How many times a run of `config` calls `Policy::learn`: one update per iteration of
/// `num_envs x rollout_steps` decisions, two with imagination.
pub fn planned_updates(config: &RunConfig) -> u64 {
    let run = &config.run;
    let per_iter = (run.num_envs * run.rollout_steps).max(1) as u64;
    run.total_steps.div_ceil(per_iter) * if config.imagination.enabled { 2 } else { 1 }
}

/// Builds the world model and policy of a config for an env of `spec`, resolving every
/// plugin config.
pub fn make_agent(registry: &Registry, config: &mut RunConfig, spec: &EnvSpec) -> Result<Agent> {
    let mut world_model = None;
    let mut input_space = spec.observation_space.clone();
    if let Some(w) = &mut config.world_model {
        let (entry, wm_config) = registry
            .lookup(PluginKind::WorldModel, &w.name, &w.config)
            .map_err(|e| e.in_section("world_model"))?;
        w.config = entry
            .resolve_config(&wm_config)
            .map_err(|e| e.in_section("world_model"))?;
        let ctx = WorldModelContext {
            observation_space: spec.observation_space.clone(),
            action_space: spec.action_space.clone(),
            seed: config.run.seed,
        };
        let wm = entry
            .make_world_model(&w.config, &ctx)
            .map_err(|e| e.in_section("world_model"))?;
        input_space = Space::uniform_box(&[wm.spec().feature_dim], DType::F32, f64::NEG_INFINITY, f64::INFINITY);
        world_model = Some(wm);
    } else if config.policy.name == "ppo-latent"
        && spec.observation_space.dtype() == DType::U8
        && spec.observation_space.shape().len() == 3
    {
        return Err(Error::config(
            "world_model",
            format!(
                "ppo-latent learns on a world model's features, and `{}` gives frames: add --world-model vae-mdnrnn \
                 (or use ppo-pixels for the pixel baseline)",
                spec.id
            ),
        ));
    }
    if config.imagination.enabled && world_model.is_none() {
        return Err(Error::config(
            "imagination.enabled",
            "imagined rollouts need a world model: set [world_model] (or --world-model), or imagination.enabled = false",
        ));
    }
    let (pentry, policy_config) = registry
        .lookup(PluginKind::Policy, &config.policy.name, &config.policy.config)
        .map_err(|e| e.in_section("policy"))?;
    config.policy.config = pentry
        .resolve_config(&policy_config)
        .map_err(|e| e.in_section("policy"))?;
    let pctx = PolicyContext {
        input_space,
        action_space: spec.action_space.clone(),
        seed: config.run.seed,
        planned_updates: Some(planned_updates(config)),
    };
    let policy = pentry
        .make_policy(&config.policy.config, &pctx)
        .map_err(|e| e.in_section("policy"))?;
    Ok(Agent { world_model, policy })
}

/// Builds the envs, world model and policy of a config, resolving every plugin config.
pub fn build(registry: &Registry, config: &mut RunConfig, num_envs: usize) -> Result<(VecEnv, Agent)> {
    let envs = make_envs(registry, config, num_envs)?;
    let venv = VecEnv::with_episode_seeds(envs, config.run.env_threads)?;
    let spec = venv.spec().clone();
    let agent = make_agent(registry, config, &spec)?;
    Ok((venv, agent))
}

impl Agent {
    /// The policy inputs for a batch of observations under the given world-model state.
    /// Returns `(inputs, latents)`; latents are `None` without a world model.
    pub fn inputs(&mut self, obs: TensorView<'_>, state: Option<&Tensor>) -> Result<(Tensor, Option<Tensor>)> {
        match (&mut self.world_model, state) {
            (Some(wm), Some(s)) => {
                let n = obs.shape().first().copied().unwrap_or(0);
                let spec = wm.spec();
                let z = wm.encode(obs)?;
                check_rows(&z, n, spec.latent_dim, "latents")?;
                let f = wm.features(z.view(), s.view())?;
                check_rows(&f, n, spec.feature_dim, "features")?;
                Ok((f, Some(z)))
            }
            _ => Ok((obs.to_tensor(), None)),
        }
    }

    /// Saves the policy (and world model) into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io(format!("cannot create {}: {e}", dir.display())))?;
        self.policy.save(&dir.join(crate::files::POLICY))?;
        if let Some(wm) = &self.world_model {
            wm.save(&dir.join(crate::files::WORLD_MODEL))?;
        }
        Ok(())
    }

    /// Loads the policy (and world model) from `dir`.
    pub fn load(&mut self, dir: &Path) -> Result<()> {
        self.policy.load(&crate::files::existing(dir, crate::files::POLICY))?;
        if let Some(wm) = &mut self.world_model {
            wm.load(&crate::files::existing(dir, crate::files::WORLD_MODEL))?;
        }
        Ok(())
    }
}

/// Checks a policy's answer for `n` inputs before the host uses it: actions of shape
/// `[n, ...action]` and the action space's dtype, finite float actions, and one
/// log-probability and value per input. A plugin that breaks this gets an error naming
/// what it returned, instead of a panic deeper in the host.
pub(crate) fn check_act(out: &ActOutput, n: usize, space: &Space) -> Result<()> {
    let mut want = vec![n];
    want.extend(space.shape());
    if out.actions.shape() != want.as_slice() || out.actions.dtype() != space.dtype() {
        return Err(Error::Shape(format!(
            "the policy returned {} actions of shape {:?} for {n} inputs; the action space needs {} {want:?}",
            out.actions.dtype(),
            out.actions.shape(),
            space.dtype()
        )));
    }
    if let Some(v) = out.actions.as_f32()
        && let Some(i) = v.iter().position(|x| !x.is_finite())
    {
        return Err(Error::InvalidValue(format!(
            "the policy returned action element {i} = {} (NaN or infinite)",
            v[i]
        )));
    }
    if out.log_probs.len() != n || out.values.len() != n {
        return Err(Error::Shape(format!(
            "the policy returned {} log-probabilities and {} values for {n} inputs (one each per input)",
            out.log_probs.len(),
            out.values.len()
        )));
    }
    Ok(())
}

/// Checks that a world model's output `t` for `n` rows is `[n, width]` f32.
pub(crate) fn check_rows(t: &Tensor, n: usize, width: usize, what: &str) -> Result<()> {
    if t.shape() != [n, width] || t.dtype() != wm_core::DType::F32 {
        return Err(Error::Shape(format!(
            "the world model returned {what} of {} {:?} for {n} rows; its spec says f32 [{n}, {width}]",
            t.dtype(),
            t.shape()
        )));
    }
    Ok(())
}

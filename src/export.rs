//! `wmrun export RUN OUT`: a trained agent as files any program can use (docs/EXPORT.md).
//!
//! `OUT/` receives:
//! - `policy.safetensors` and, for an agent with a world model, `world_model.safetensors`:
//!   weights only, written by the plugins' `export`, each with its architecture in the
//!   safetensors metadata header;
//! - `agent.json`: what ties them together: the env the agent was trained on (id, config,
//!   spaces), which file holds which part, and the per-step loop;
//! - with `--trace-steps N`, `trace.safetensors`: `N` steps of this agent on a seeded
//!   episode of its env, observations and the actions it chose, so that another
//!   implementation (Python's `wmrun.load_agent`, or yours) can be checked against it
//!   action for action.
//!
//! The export is written into a temporary directory beside `OUT` and renamed into place, so
//! an existing `OUT` is never half replaced: it is refused unless `--overwrite`.

use crate::agent::{Agent, make_envs};
use crate::config::RunConfig;
use crate::registry::Registry;
use serde::Serialize;
use std::path::Path;
use wm_core::{ActMode, DType, Error, Result, Tensor, VecEnv};

/// The `format` of `agent.json`.
pub const AGENT_FORMAT: &str = "wmrun-agent-v1";

/// What `wmrun export` does.
#[derive(Clone, Debug, Default)]
pub struct ExportOptions {
    /// Steps of the trace to record (0: none).
    pub trace_steps: usize,
    /// Seed of the trace's first episode.
    pub trace_seed: u64,
    /// Replace an existing `OUT`.
    pub overwrite: bool,
}

/// What was written.
#[derive(Clone, Debug, Serialize)]
pub struct ExportSummary {
    /// The export directory.
    pub out: String,
    /// Files in it.
    pub files: Vec<String>,
}

#[derive(Serialize)]
struct Part {
    name: String,
    file: String,
    config: serde_json::Value,
}

#[derive(Serialize)]
struct AgentSpec {
    format: &'static str,
    env: serde_json::Value,
    observation_space: wm_core::Space,
    action_space: wm_core::Space,
    policy: Part,
    world_model: Option<Part>,
    steps: Vec<&'static str>,
    trace: Option<String>,
    run: String,
    checkpoint: String,
}

/// Exports the agent of checkpoint `ckpt` of the run in `run_dir` into `out`.
pub fn export(
    registry: &Registry,
    run_dir: &Path,
    ckpt: &Path,
    out: &Path,
    opts: &ExportOptions,
) -> Result<ExportSummary> {
    let config = crate::eval::run_config(run_dir)?;
    if out.exists() && !opts.overwrite {
        return Err(Error::Io(format!(
            "{} already exists: export somewhere else, or replace it with --overwrite",
            out.display()
        )));
    }
    let (envs_config, config, spec, mut agent) = crate::eval::agent_of(registry, config, ckpt)?;

    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| Error::Io(format!("cannot create {}: {e}", parent.display())))?;
    let name = out.file_name().unwrap_or_default().to_string_lossy().into_owned();
    let tmp = parent.join(format!(".{name}.tmp{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| Error::Io(format!("cannot create {}: {e}", tmp.display())))?;
    let written = write_parts(
        registry,
        &envs_config,
        &config,
        &spec,
        &mut agent,
        &tmp,
        run_dir,
        ckpt,
        opts,
    );
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let files = written?;
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(|e| Error::Io(format!("cannot replace {}: {e}", out.display())))?;
    }
    std::fs::rename(&tmp, out).map_err(|e| Error::Io(format!("cannot move the export to {}: {e}", out.display())))?;
    wm_core::sync_dir(parent)?;
    Ok(ExportSummary {
        out: out.display().to_string(),
        files,
    })
}

#[allow(clippy::too_many_arguments)]
fn write_parts(
    registry: &Registry,
    envs_config: &RunConfig,
    config: &RunConfig,
    spec: &wm_core::EnvSpec,
    agent: &mut Agent,
    dir: &Path,
    run_dir: &Path,
    ckpt: &Path,
    opts: &ExportOptions,
) -> Result<Vec<String>> {
    let mut files = vec!["agent.json".to_string(), "policy.safetensors".to_string()];
    agent
        .policy
        .export(&dir.join("policy.safetensors"))
        .map_err(|e| e.in_section("policy"))?;
    let world_model = match (&agent.world_model, &config.world_model) {
        (Some(wm), Some(section)) => {
            wm.export(&dir.join("world_model.safetensors"))
                .map_err(|e| e.in_section("world_model"))?;
            files.push("world_model.safetensors".into());
            Some(Part {
                name: section.name.clone(),
                file: "world_model.safetensors".into(),
                config: section.config.clone(),
            })
        }
        _ => None,
    };
    let steps = if world_model.is_some() {
        vec![
            "at an episode's start: state = zeros (the world model's initial state)",
            "z = world_model.encode(observation)",
            "features = world_model.features(z, state)",
            "action = policy.act(features), deterministic",
            "state = world_model.step(state, z, action)",
        ]
    } else {
        vec!["action = policy.act(observation), deterministic"]
    };
    let trace = if opts.trace_steps > 0 {
        record_trace(registry, envs_config, spec, agent, opts, &dir.join("trace.safetensors"))?;
        files.push("trace.safetensors".into());
        Some("trace.safetensors".into())
    } else {
        None
    };
    let agent_spec = AgentSpec {
        format: AGENT_FORMAT,
        env: serde_json::json!({"id": spec.id, "name": config.env.name, "config": config.env.config}),
        observation_space: spec.observation_space.clone(),
        action_space: spec.action_space.clone(),
        policy: Part {
            name: config.policy.name.clone(),
            file: "policy.safetensors".into(),
            config: config.policy.config.clone(),
        },
        world_model,
        steps,
        trace,
        run: run_dir.display().to_string(),
        checkpoint: ckpt.file_name().unwrap_or_default().to_string_lossy().into_owned(),
    };
    let json = serde_json::to_string_pretty(&agent_spec).map_err(|e| Error::other(e.to_string()))?;
    wm_core::write_atomic(&dir.join("agent.json"), json.as_bytes())?;
    Ok(files)
}

/// Plays `opts.trace_steps` steps of the agent on one env, episodes seeded
/// `trace_seed, trace_seed + 1, ...` (the env resets itself at an episode's end), and writes
/// the observation before each step, the action chosen, its log-probability under the
/// policy, the reward it got, and whether the step began an episode (`first`, u8), as
/// safetensors.
///
/// The agent acts as `wmrun eval` has it act: on a batch padded to
/// [`crate::eval::BATCH_ROWS`] rows. A matrix product rounds a row differently in batches of
/// other sizes, and that last bit can send a chaotic car on another path, so only the same
/// padding makes the trace's first episode the very episode `wmrun eval --seed trace_seed`
/// plays (same return, same length).
fn record_trace(
    registry: &Registry,
    config: &RunConfig,
    spec: &wm_core::EnvSpec,
    agent: &mut Agent,
    opts: &ExportOptions,
    path: &Path,
) -> Result<()> {
    let mut config = config.clone();
    let envs = make_envs(registry, &mut config, 1)?;
    let mut venv = VecEnv::new(envs, 1)?;
    venv.reset(Some(opts.trace_seed))?;
    let width = crate::eval::BATCH_ROWS;
    let mut state = match &mut agent.world_model {
        Some(wm) => Some(wm.initial_state(width)?),
        None => None,
    };
    let fresh = state.clone();
    let (mut obs_bytes, mut actions, mut first) = (Vec::new(), Vec::new(), Vec::new());
    let (mut log_probs, mut rewards) = (Vec::new(), Vec::new());
    let mut starts = true;
    for _ in 0..opts.trace_steps {
        let obs = venv.observations().clone();
        first.push(starts as u8);
        let (action, log_prob) = crate::eval::act_padded(agent, &obs, &mut state, width, ActMode::Deterministic, spec)?;
        obs_bytes.push(obs);
        actions.push(action.clone());
        log_probs.extend_from_slice(&log_prob);
        let step = venv.step(action.view())?;
        rewards.push(step.rewards[0] as f32);
        starts = step.done(0);
        if starts && let (Some(s), Some(f)) = (&mut state, &fresh) {
            *s = f.clone();
        }
    }
    let obs = stack(&obs_bytes)?;
    let act = stack(&actions)?;
    let first = Tensor::from_u8(&[first.len()], first)?;
    let log_probs = Tensor::from_f32(&[log_probs.len()], log_probs)?;
    let rewards = Tensor::from_f32(&[rewards.len()], rewards)?;
    let bytes = trace_bytes(&[
        ("observations", &obs),
        ("actions", &act),
        ("log_probs", &log_probs),
        ("rewards", &rewards),
        ("first", &first),
    ])?;
    wm_core::write_atomic(path, &bytes)
}

fn stack(rows: &[Tensor]) -> Result<Tensor> {
    // Each is [1, ...]: drop that axis, then stack along a new first one.
    let views: Vec<_> = rows.iter().map(|t| t.view().row(0)).collect::<Result<_>>()?;
    Tensor::stack(&views)
}

/// A safetensors file of wm-core tensors in their own dtypes.
fn trace_bytes(tensors: &[(&str, &Tensor)]) -> Result<Vec<u8>> {
    let data: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, t)| {
            let (dtype, bytes) = match t.dtype() {
                DType::U8 => (safetensors::Dtype::U8, t.as_u8().unwrap_or(&[]).to_vec()),
                DType::F32 => (
                    safetensors::Dtype::F32,
                    t.as_f32().unwrap_or(&[]).iter().flat_map(|v| v.to_le_bytes()).collect(),
                ),
                DType::I64 => (
                    safetensors::Dtype::I64,
                    t.as_i64().unwrap_or(&[]).iter().flat_map(|v| v.to_le_bytes()).collect(),
                ),
            };
            (name.to_string(), dtype, t.shape().to_vec(), bytes)
        })
        .collect();
    let views = data
        .iter()
        .map(|(n, d, s, b)| {
            safetensors::tensor::TensorView::new(*d, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| Error::other(format!("{n}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let meta = std::collections::HashMap::from([("format".to_string(), "wmrun-trace-v1".to_string())]);
    safetensors::tensor::serialize(views, Some(meta)).map_err(|e| Error::other(e.to_string()))
}

//! `wmrun eval`: runs a trained agent on fresh seeded episodes with its deterministic policy,
//! reports mean ± std of the return, and can record an episode as an animated GIF.

use crate::config::{Overrides, RunConfig};
use crate::registry::Registry;
use crate::train::build;
use std::path::{Path, PathBuf};
use wm_core::{ActMode, EnvExt, Error, Result, Tensor};

/// Evaluation settings.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Episodes to run.
    pub episodes: usize,
    /// Seed of the first episode; episode `i` uses `seed + i`. The default (1,000,000) keeps
    /// evaluation tracks apart from training seeds.
    pub seed: u64,
    /// Record the first episode's `render()` frames as a GIF here.
    pub record: Option<PathBuf>,
    /// Longest episode (a safety net for envs without a time limit).
    pub max_steps: u64,
}

/// Results of an evaluation.
#[derive(Clone, Debug)]
pub struct EvalReport {
    /// Return of each episode.
    pub returns: Vec<f64>,
    /// Length of each episode.
    pub lengths: Vec<u64>,
}

impl EvalReport {
    /// Mean and (population) standard deviation of the returns.
    pub fn mean_std(&self) -> (f64, f64) {
        let n = self.returns.len().max(1) as f64;
        let mean = self.returns.iter().sum::<f64>() / n;
        let var = self.returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
        (mean, var.sqrt())
    }
}

/// Evaluates the agent stored in `run_dir`.
pub fn eval(registry: &Registry, run_dir: &Path, opts: &EvalOptions) -> Result<EvalReport> {
    let cfg_path = run_dir.join("config.toml");
    if !cfg_path.exists() {
        return Err(Error::Io(format!(
            "{} has no config.toml: is it a run directory made by `wmrun train`?",
            run_dir.display()
        )));
    }
    let mut config = RunConfig::load(Some(&cfg_path), &Overrides::default())?;
    config.run.env_threads = 1;
    let (venv, mut agent) = build(registry, &mut config, 1)?;
    drop(venv);
    agent.load(&crate::train::latest_checkpoint(run_dir)?)?;
    let (entry, env_config) = registry.lookup(wm_core::PluginKind::Env, &config.env.name, &config.env.config)?;
    let mut env = wm_core::EnvGuard::new(entry.make_env(&env_config)?)?;
    let mut report = EvalReport {
        returns: Vec::new(),
        lengths: Vec::new(),
    };
    let mut frames: Vec<Tensor> = Vec::new();
    for ep in 0..opts.episodes {
        let (mut obs, _) = env.reset_owned(Some(opts.seed + ep as u64))?;
        let mut state = match &mut agent.world_model {
            Some(wm) => Some(wm.initial_state(1)?),
            None => None,
        };
        let record = ep == 0 && opts.record.is_some();
        let (mut ret, mut len) = (0.0, 0u64);
        loop {
            if record {
                frames.push(env.render_owned()?);
            }
            let batch = Tensor::stack(&[obs.view()])?;
            let (x, z) = agent.inputs(batch.view(), state.as_ref())?;
            let out = agent.policy.act(x.view(), ActMode::Deterministic)?;
            let action = out.actions.view().row(0)?.to_tensor();
            if let (Some(wm), Some(s), Some(z)) = (&mut agent.world_model, &mut state, &z) {
                *s = wm.predict(s.view(), z.view(), out.actions.view())?.state;
            }
            let (next, t) = env.step_owned(&action)?;
            obs = next;
            ret += t.reward;
            len += 1;
            if t.done() || len >= opts.max_steps {
                break;
            }
        }
        report.returns.push(ret);
        report.lengths.push(len);
    }
    if let Some(path) = &opts.record {
        write_gif(path, &frames, 5)?;
    }
    Ok(report)
}

/// Writes RGB `[h, w, 3]` frames as a looping GIF (`delay_cs` hundredths of a second per
/// frame), atomically.
pub fn write_gif(path: &Path, frames: &[Tensor], delay_cs: u16) -> Result<()> {
    let first = frames.first().ok_or_else(|| Error::other("no frames to record"))?;
    let (h, w) = match first.shape() {
        [h, w, 3] => (*h, *w),
        s => {
            return Err(Error::Shape(format!("frames of shape {s:?}, expected [h, w, 3]")));
        }
    };
    let (w16, h16) = (
        u16::try_from(w).map_err(|_| Error::Shape("frame too wide for GIF".into()))?,
        u16::try_from(h).map_err(|_| Error::Shape("frame too tall for GIF".into()))?,
    );
    let mut bytes = Vec::new();
    {
        let mut enc =
            gif::Encoder::new(&mut bytes, w16, h16, &[]).map_err(|e| Error::other(format!("GIF encoder: {e}")))?;
        enc.set_repeat(gif::Repeat::Infinite)
            .map_err(|e| Error::other(format!("GIF encoder: {e}")))?;
        for f in frames {
            let px = f.as_u8().ok_or_else(|| Error::Shape("frames must be u8".into()))?;
            let mut frame = gif::Frame::from_rgb_speed(w16, h16, px, 10);
            frame.delay = delay_cs;
            enc.write_frame(&frame)
                .map_err(|e| Error::other(format!("GIF encoder: {e}")))?;
        }
    }
    wm_core::write_atomic(path, &bytes)
}

//! `wmrun bench --env NAME`: env steps per second, on one thread through the same
//! `EnvGuard` every host uses, and through a `VecEnv` on 1..=N threads. Actions are drawn
//! from the action space with a seeded generator before the clock starts.

use crate::registry::Registry;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::time::Instant;
use wm_core::plugin::Json;
use wm_core::{EnvGuard, Info, PluginKind, Result, Tensor, VecEnv};

/// One measured configuration.
#[derive(Clone, Debug)]
pub struct BenchRow {
    /// What was measured.
    pub label: String,
    /// Env steps per second (summed over envs).
    pub steps_per_sec: f64,
    /// Steps measured.
    pub steps: u64,
}

/// Measures `name` with `config`: `steps` single-env steps, then `num_envs` envs on each
/// thread count in `threads`.
pub fn bench_env(
    registry: &Registry,
    name: &str,
    config: &Json,
    steps: u64,
    num_envs: usize,
    threads: &[usize],
) -> Result<Vec<BenchRow>> {
    let (entry, config) = registry.lookup(PluginKind::Env, name, config)?;
    let config = &config;
    let mut env = EnvGuard::new(entry.make_env(config)?)?;
    let spec = env.spec_ref().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let actions: Vec<Tensor> = (0..1024).map(|_| spec.action_space.sample(&mut rng)).collect();
    let mut obs = spec.observation_space.zeros();
    let mut rows = Vec::new();

    wm_core::Env::reset(&mut env, Some(0), &Info::new(), obs.view_mut())?;
    let start = Instant::now();
    for i in 0..steps {
        let t = wm_core::Env::step(&mut env, actions[i as usize % actions.len()].view(), obs.view_mut())?;
        if t.done() {
            wm_core::Env::reset(&mut env, None, &Info::new(), obs.view_mut())?;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    rows.push(BenchRow {
        label: "1 env, 1 thread".into(),
        steps_per_sec: steps as f64 / secs,
        steps,
    });
    // Released before the vector envs are made: an env holding a resource (a zenoh
    // simulator) would otherwise leave one fewer for them.
    drop(env);

    let batch: Vec<Tensor> = (0..64)
        .map(|k| {
            let rows: Vec<_> = (0..num_envs)
                .map(|i| actions[(k * num_envs + i) % actions.len()].view())
                .collect();
            Tensor::stack(&rows)
        })
        .collect::<Result<_>>()?;
    for &t in threads {
        let envs = (0..num_envs)
            .map(|_| entry.make_env(config))
            .collect::<Result<Vec<_>>>()?;
        let mut venv = VecEnv::new(envs, t)?;
        venv.reset(Some(0))?;
        let iters = (steps / num_envs as u64).max(1);
        let start = Instant::now();
        for k in 0..iters {
            venv.step(batch[k as usize % batch.len()].view())?;
        }
        let secs = start.elapsed().as_secs_f64();
        let total = iters * num_envs as u64;
        rows.push(BenchRow {
            label: format!("{num_envs} envs, {t} thread{}", if t == 1 { "" } else { "s" }),
            steps_per_sec: total as f64 / secs,
            steps: total,
        });
    }
    Ok(rows)
}

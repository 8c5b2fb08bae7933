//! One real rollout (phase 1 of the training loop): collecting it from a vector env through
//! an agent, and its flat form for rollout workers, in which the parts of several workers
//! merge into the rollout one process with all their envs would have collected.
//!
//! The flat form is a [`TensorDict`]: the policy's batch under `ppo/` (the names of
//! [`wm_core::batch::rollout`]), finished episodes under `episodes/` (`t`, the step they
//! ended at; `return`, as the bits of an f64; `length`), and, when asked for, what the
//! learner keeps of the real data under `real/`: the frames (`obs` `[T, N, ...]`, `actions`,
//! `rewards`, `terminated`, `dones`, the last step's next observations `next_last`, and the
//! final observation of every episode that ended before the last step, `final_obs` at flat
//! indices `final_index = t * N + i`), and the world model's `latents` and `states`.

// Without the `zenoh` feature there are no workers, and the flat form is used by tests only.
#![cfg_attr(not(feature = "zenoh"), allow(dead_code))]

use crate::agent::{Agent, check_act, check_rows};
use crate::buffer::RolloutBuffer;
use crate::checkpoint::EpisodeLog;
use crate::rows::{copy_row, gather, reset_rows};
use indicatif::ProgressBar;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use wm_core::{ActMode, Error, Result, Tensor, TensorDict, VecEnv};

/// What one real rollout recorded besides the policy's batch, for imagination and the
/// world-model update. Every list is empty when it was not kept.
#[derive(Default)]
pub(crate) struct RealData {
    /// `[T][N, ...obs]` observations the actions were taken on.
    pub obs: Vec<Tensor>,
    /// `[T][N, ...obs]` observations after each action (the final one at an episode end).
    pub next_obs: Vec<Tensor>,
    pub actions: Vec<Tensor>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<u8>,
    pub dones: Vec<bool>,
    /// `[T][N, L]` latents and `[T][N, S]` world-model states at each step.
    pub latents: Vec<Tensor>,
    pub states: Vec<Tensor>,
}

/// An episode that ended during a rollout.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct EpisodeEnd {
    /// The rollout step it ended at (`0..T`).
    pub t: usize,
    /// Its return.
    pub ret: f64,
    /// Its length.
    pub len: u64,
}

/// One real rollout of `n` envs.
pub(crate) struct Rollout {
    /// The policy's batch (names of [`wm_core::batch::rollout`]).
    pub batch: TensorDict,
    /// Real data kept for imagination and the world model.
    pub real: RealData,
    /// Episodes that ended.
    pub episodes: Vec<EpisodeEnd>,
    /// Envs.
    pub n: usize,
}

/// Collects `t_len` steps from every env of `venv` with `agent`, sampling actions with seeds
/// from `rng`; `state` is the world model's recurrent state, carried across calls. With
/// `keep_real`, the real data is kept too.
#[allow(clippy::too_many_arguments)]
pub(crate) fn collect(
    agent: &mut Agent,
    venv: &mut VecEnv,
    state: &mut Option<Tensor>,
    mut log: Option<&mut EpisodeLog>,
    t_len: usize,
    keep_real: bool,
    rng: &mut ChaCha8Rng,
    bar: &ProgressBar,
) -> Result<Rollout> {
    let n = venv.len();
    let mut real = RealData::default();
    let mut episodes = Vec::new();
    let mut buf = RolloutBuffer::new(t_len, n);
    for t in 0..t_len {
        // The frames are copied only when they are kept: the inputs are made from the env's
        // own buffer (the policy's batch holds the inputs, not the frames).
        let (x, z) = agent.inputs(venv.observations().view(), state.as_ref())?;
        let obs = keep_real.then(|| venv.observations().clone());
        let out = agent.policy.act(x.view(), ActMode::Stochastic { seed: rng.random() })?;
        check_act(&out, n, &venv.spec().action_space)?;
        let step = venv.step(out.actions.view())?;
        let dones: Vec<bool> = (0..n).map(|i| step.done(i)).collect();
        let done_rows: Vec<usize> = (0..n).filter(|&i| dones[i]).collect();
        if keep_real {
            let mut next = venv.observations().clone();
            for &i in &done_rows {
                copy_row(&mut next, i, &gather(venv.final_observations(), &[i])?)?;
            }
            real.next_obs.push(next);
            if let (Some(z), Some(s)) = (&z, &*state) {
                real.latents.push(z.clone());
                real.states.push(s.clone());
            }
        }
        if let (Some(wm), Some(s), Some(z)) = (&mut agent.world_model, &mut *state, &z) {
            let pred = wm.predict(s.view(), z.view(), out.actions.view())?;
            check_rows(
                &pred.state,
                n,
                s.shape().get(1).copied().unwrap_or(0),
                "a recurrent state",
            )?;
            *s = pred.state;
            for (i, tr) in step.truncated.iter().enumerate() {
                if *tr && !step.terminated[i] {
                    let fin = gather(venv.final_observations(), &[i])?;
                    let zf = wm.encode(fin.view())?;
                    let si = gather(s, &[i])?;
                    let f = wm.features(zf.view(), si.view())?;
                    buf.truncate_row(i, f.view().row(0)?.to_tensor());
                }
            }
            if !done_rows.is_empty() {
                let fresh = wm.initial_state(n)?;
                reset_rows(s, &fresh, &done_rows)?;
            }
        } else {
            for (i, tr) in step.truncated.iter().enumerate() {
                if *tr && !step.terminated[i] {
                    buf.truncate_row(i, venv.final_observations().view().row(i)?.to_tensor());
                }
            }
        }
        if let Some(log) = log.as_deref_mut() {
            log.record(&out.actions, &dones)?;
        }
        if let Some(obs) = obs {
            real.obs.push(obs);
            real.actions.push(out.actions.clone());
            real.rewards.extend(step.rewards.iter().map(|&r| r as f32));
            real.terminated.extend(step.terminated.iter().map(|&d| d as u8));
            real.dones.extend(&dones);
        }
        buf.push(
            x,
            out,
            step.rewards.iter().map(|&r| r as f32),
            step.terminated.iter().copied(),
            step.truncated.iter().copied(),
        );
        for ep in venv.drain_episodes() {
            episodes.push(EpisodeEnd {
                t,
                ret: ep.episode_return,
                len: ep.length,
            });
        }
        bar.inc(n as u64);
    }
    let (next_inputs, _) = agent.inputs(venv.observations().view(), state.as_ref())?;
    let batch = buf.into_batch(next_inputs)?;
    Ok(Rollout {
        batch,
        real,
        episodes,
        n,
    })
}

/// A `[0, ...]` tensor with the row shape and dtype of a `[B, ...]` one.
fn empty_like_rows(t: &Tensor) -> Tensor {
    let mut shape = vec![0];
    shape.extend_from_slice(&t.shape()[1..]);
    Tensor::zeros(t.dtype(), &shape)
}

fn views(items: &[Tensor]) -> Vec<wm_core::TensorView<'_>> {
    items.iter().map(|t| t.view()).collect()
}

/// The flat form of a rollout (module docs). `frames` and `latents` pick what of the real
/// data goes in (what is there of it).
pub(crate) fn to_dict(r: &Rollout, frames: bool, latents: bool) -> Result<TensorDict> {
    let mut d = TensorDict::new();
    for (k, v) in r.batch.iter() {
        d.insert(format!("ppo/{k}"), v.clone());
    }
    let e = r.episodes.len();
    d.insert(
        "episodes/t",
        Tensor::from_i64(&[e], r.episodes.iter().map(|x| x.t as i64).collect())?,
    );
    d.insert(
        "episodes/return",
        Tensor::from_i64(&[e], r.episodes.iter().map(|x| x.ret.to_bits() as i64).collect())?,
    );
    d.insert(
        "episodes/length",
        Tensor::from_i64(&[e], r.episodes.iter().map(|x| x.len as i64).collect())?,
    );
    let (real, n) = (&r.real, r.n);
    let t_len = real.obs.len();
    if frames && t_len > 0 {
        d.insert("real/obs", Tensor::stack(&views(&real.obs))?);
        d.insert("real/actions", Tensor::stack(&views(&real.actions))?);
        d.insert("real/rewards", Tensor::from_f32(&[t_len, n], real.rewards.clone())?);
        d.insert(
            "real/terminated",
            Tensor::from_u8(&[t_len, n], real.terminated.clone())?,
        );
        d.insert(
            "real/dones",
            Tensor::from_u8(&[t_len, n], real.dones.iter().map(|&x| x as u8).collect())?,
        );
        d.insert("real/next_last", real.next_obs[t_len - 1].clone());
        let (mut idx, mut fin) = (Vec::new(), Vec::new());
        for t in 0..t_len - 1 {
            for i in 0..n {
                if real.dones[t * n + i] {
                    idx.push((t * n + i) as i64);
                    fin.push(real.next_obs[t].view().row(i)?);
                }
            }
        }
        d.insert("real/final_index", Tensor::from_i64(&[idx.len()], idx)?);
        d.insert(
            "real/final_obs",
            if fin.is_empty() {
                empty_like_rows(&real.obs[0])
            } else {
                Tensor::stack(&fin)?
            },
        );
    }
    if latents && !real.latents.is_empty() {
        d.insert("real/latents", Tensor::stack(&views(&real.latents))?);
        d.insert("real/states", Tensor::stack(&views(&real.states))?);
    }
    Ok(d)
}

/// Keys laid out `[T, N, ...]` (merged along the env axis).
const BY_ENV: [&str; 14] = [
    "ppo/inputs",
    "ppo/actions",
    "ppo/log_probs",
    "ppo/values",
    "ppo/rewards",
    "ppo/terminated",
    "ppo/truncated",
    "real/obs",
    "real/actions",
    "real/rewards",
    "real/terminated",
    "real/dones",
    "real/latents",
    "real/states",
];
/// Keys of rows (concatenated): per env, or per listed item.
const BY_ROW: [&str; 7] = [
    "ppo/next_inputs",
    "ppo/truncated_inputs",
    "real/next_last",
    "real/final_obs",
    "episodes/t",
    "episodes/return",
    "episodes/length",
];
/// Flat indices `t * N + i` (renumbered).
const INDICES: [&str; 2] = ["ppo/truncated_index", "real/final_index"];

/// Merges the flat rollouts of several workers, in order, into the flat rollout of one vector
/// of all their envs (worker 0's first). They must have the same keys and steps.
pub(crate) fn merge(parts: &[TensorDict]) -> Result<TensorDict> {
    let first = parts.first().ok_or_else(|| Error::other("no rollouts to merge"))?;
    let envs_of = |d: &TensorDict| -> Result<(usize, usize)> {
        let s = d.get("ppo/log_probs")?.shape();
        match s {
            [t, n] => Ok((*t, *n)),
            _ => Err(Error::Shape(format!("a rollout's ppo/log_probs is {s:?}, not [T, N]"))),
        }
    };
    let (t_len, _) = envs_of(first)?;
    let mut ns = Vec::with_capacity(parts.len());
    for (k, p) in parts.iter().enumerate() {
        let (t, n) = envs_of(p)?;
        if t != t_len {
            return Err(Error::Shape(format!(
                "worker rollout {k} has {t} steps, the first {t_len}"
            )));
        }
        let keys: Vec<&str> = p.iter().map(|(k, _)| k).collect();
        let first_keys: Vec<&str> = first.iter().map(|(k, _)| k).collect();
        if keys != first_keys {
            return Err(Error::other(format!(
                "worker rollout {k} has keys {keys:?}, the first {first_keys:?}"
            )));
        }
        ns.push(n);
    }
    let total: usize = ns.iter().sum();
    let mut out = TensorDict::new();
    for (key, t0) in first.iter() {
        let all: Vec<&Tensor> = parts.iter().map(|p| p.get(key)).collect::<Result<_>>()?;
        let merged = if BY_ENV.contains(&key) {
            let mut rows = Vec::with_capacity(t_len * total);
            let rest = t0.shape().get(2..).unwrap_or(&[]).to_vec();
            for t in 0..t_len {
                for (p, &n) in all.iter().zip(&ns) {
                    let tv = p.view().row(t)?;
                    for i in 0..n {
                        rows.push(tv.row(i)?);
                    }
                }
            }
            let mut shape = vec![t_len, total];
            shape.extend_from_slice(&rest);
            if rows.is_empty() {
                Tensor::zeros(t0.dtype(), &shape)
            } else {
                Tensor::stack(&rows)?.reshape(&shape)?
            }
        } else if BY_ROW.contains(&key) {
            let mut rows = Vec::new();
            for p in &all {
                let v = p.view();
                for i in 0..p.shape().first().copied().unwrap_or(0) {
                    rows.push(v.row(i)?);
                }
            }
            if rows.is_empty() {
                t0.clone()
            } else {
                Tensor::stack(&rows)?
            }
        } else if INDICES.contains(&key) {
            let mut v = Vec::new();
            let mut offset = 0;
            for (p, &n) in all.iter().zip(&ns) {
                let idx = p
                    .as_i64()
                    .ok_or_else(|| Error::Shape(format!("a rollout's {key} is not i64")))?;
                for &x in idx {
                    let x = usize::try_from(x).map_err(|_| Error::Shape(format!("a rollout's {key} has {x}")))?;
                    if x >= t_len * n {
                        return Err(Error::Shape(format!("a rollout's {key} has {x}, beyond {t_len} x {n}")));
                    }
                    v.push((x / n * total + offset + x % n) as i64);
                }
                offset += n;
            }
            Tensor::from_i64(&[v.len()], v)?
        } else {
            return Err(Error::other(format!("a worker rollout has the unknown entry `{key}`")));
        };
        out.insert(key.to_string(), merged);
    }
    Ok(out)
}

/// A rollout back from its flat form.
pub(crate) fn from_dict(d: &TensorDict) -> Result<Rollout> {
    let lp = d.get("ppo/log_probs")?;
    let (t_len, n) = match lp.shape() {
        [t, n] => (*t, *n),
        s => return Err(Error::Shape(format!("ppo/log_probs is {s:?}, not [T, N]"))),
    };
    let mut batch = TensorDict::new();
    for (k, v) in d.iter() {
        if let Some(name) = k.strip_prefix("ppo/") {
            batch.insert(name.to_string(), v.clone());
        }
    }
    let i64s = |k: &str| -> Result<&[i64]> {
        d.get(k)?
            .as_i64()
            .ok_or_else(|| Error::Shape(format!("{k} is not i64")))
    };
    let (ts, rets, lens) = (i64s("episodes/t")?, i64s("episodes/return")?, i64s("episodes/length")?);
    if ts.len() != rets.len() || ts.len() != lens.len() {
        return Err(Error::Shape("the episodes/ entries have different lengths".into()));
    }
    let episodes = ts
        .iter()
        .zip(rets)
        .zip(lens)
        .map(|((&t, &r), &l)| EpisodeEnd {
            t: t.max(0) as usize,
            ret: f64::from_bits(r as u64),
            len: l.max(0) as u64,
        })
        .collect();
    let split = |k: &str| -> Result<Vec<Tensor>> {
        let t = d.get(k)?;
        (0..t_len).map(|s| Ok(t.view().row(s)?.to_tensor())).collect()
    };
    let mut real = RealData::default();
    if d.get_opt("real/obs").is_some() {
        real.obs = split("real/obs")?;
        real.actions = split("real/actions")?;
        real.rewards = d
            .get("real/rewards")?
            .as_f32()
            .ok_or_else(|| Error::Shape("real/rewards is not f32".into()))?
            .to_vec();
        real.terminated = d
            .get("real/terminated")?
            .as_u8()
            .ok_or_else(|| Error::Shape("real/terminated is not u8".into()))?
            .to_vec();
        real.dones = d
            .get("real/dones")?
            .as_u8()
            .ok_or_else(|| Error::Shape("real/dones is not u8".into()))?
            .iter()
            .map(|&x| x != 0)
            .collect();
        if real.rewards.len() != t_len * n || real.terminated.len() != t_len * n || real.dones.len() != t_len * n {
            return Err(Error::Shape("the real/ step entries are not [T, N]".into()));
        }
        let mut next: Vec<Tensor> = real.obs[1..].to_vec();
        next.push(d.get("real/next_last")?.clone());
        let fin = d.get("real/final_obs")?;
        for (k, &x) in i64s("real/final_index")?.iter().enumerate() {
            let x = x as usize;
            if x >= t_len * n {
                return Err(Error::Shape(format!("real/final_index has {x}, beyond {t_len} x {n}")));
            }
            next[x / n].view_mut().row_mut(x % n)?.copy_from(fin.view().row(k)?)?;
        }
        real.next_obs = next;
    }
    if d.get_opt("real/latents").is_some() {
        real.latents = split("real/latents")?;
        real.states = split("real/states")?;
    }
    Ok(Rollout {
        batch,
        real,
        episodes,
        n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registry::Registry;
    use rand::SeedableRng;
    use wm_core::PluginKind;
    use wm_core::batch::rollout;

    /// A rollout of `reach` envs `first..first + n` of a vector, with a random policy.
    fn reach_rollout(first: usize, n: usize, t_len: usize) -> Rollout {
        let r = Registry::builtin();
        let cfg = serde_json::json!({"max_steps": 5});
        let e = r.find(PluginKind::Env, "reach").unwrap();
        let envs = (0..n).map(|_| e.make_env(&cfg).unwrap()).collect();
        let mut venv = VecEnv::with_episode_seeds_from(envs, 1, first).unwrap();
        venv.reset(Some(3)).unwrap();
        let mut config = crate::config::RunConfig::load(
            None,
            &crate::config::Overrides {
                env: Some("reach".into()),
                policy: Some("random".into()),
                world_model: Some("linear".into()),
                sets: vec![],
            },
        )
        .unwrap();
        let mut agent = crate::agent::make_agent(&r, &mut config, venv.spec()).unwrap();
        let mut state = Some(agent.world_model.as_mut().unwrap().initial_state(n).unwrap());
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        collect(
            &mut agent,
            &mut venv,
            &mut state,
            None,
            t_len,
            true,
            &mut rng,
            &ProgressBar::hidden(),
        )
        .unwrap()
    }

    #[test]
    fn the_flat_form_round_trips() {
        let r = reach_rollout(0, 3, 12);
        assert!(!r.episodes.is_empty(), "12 steps of 5-step episodes end some");
        let back = from_dict(&to_dict(&r, true, true).unwrap()).unwrap();
        for (k, v) in r.batch.iter() {
            assert!(back.batch.get(k).unwrap().bitwise_eq(v), "{k}");
        }
        assert_eq!(back.episodes, r.episodes);
        let same = |a: &[Tensor], b: &[Tensor]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.bitwise_eq(y));
        assert!(same(&back.real.obs, &r.real.obs));
        assert!(
            same(&back.real.next_obs, &r.real.next_obs),
            "final observations restored"
        );
        assert!(same(&back.real.latents, &r.real.latents));
        assert!(same(&back.real.states, &r.real.states));
        assert_eq!(back.real.dones, r.real.dones);
        assert_eq!(back.real.rewards, r.real.rewards);
        let light = from_dict(&to_dict(&r, false, false).unwrap()).unwrap();
        assert!(light.real.obs.is_empty() && light.real.latents.is_empty());
    }

    /// Two workers' rollouts merged are laid out as one vector of their envs: every env's
    /// column is its worker's column, and flat indices point at the same rows.
    #[test]
    fn merged_rollouts_are_one_vector() {
        let (a, b) = (reach_rollout(0, 2, 12), reach_rollout(2, 3, 12));
        let m =
            from_dict(&merge(&[to_dict(&a, true, true).unwrap(), to_dict(&b, true, true).unwrap()]).unwrap()).unwrap();
        assert_eq!(m.n, 5);
        let col = |r: &Rollout, key: &str, t: usize, i: usize| -> Tensor {
            r.batch
                .get(key)
                .unwrap()
                .view()
                .row(t)
                .unwrap()
                .row(i)
                .unwrap()
                .to_tensor()
        };
        for t in 0..12 {
            for (src, off, n) in [(&a, 0, 2), (&b, 2, 3)] {
                for i in 0..n {
                    for key in [rollout::INPUTS, rollout::ACTIONS, rollout::REWARDS, rollout::TRUNCATED] {
                        assert!(
                            col(&m, key, t, off + i).bitwise_eq(&col(src, key, t, i)),
                            "{key} t {t} env {}",
                            off + i
                        );
                    }
                    let next = |r: &Rollout, j: usize| r.real.next_obs[t].view().row(j).unwrap().to_tensor();
                    assert!(next(&m, off + i).bitwise_eq(&next(src, i)));
                    assert_eq!(m.real.dones[t * 5 + off + i], src.real.dones[t * n + i]);
                }
            }
        }
        // Truncated rows: index t * N + i in the merge holds the same inputs as in its worker.
        let idx = |r: &Rollout| {
            r.batch
                .get(rollout::TRUNCATED_INDEX)
                .unwrap()
                .as_i64()
                .unwrap()
                .to_vec()
        };
        let inp = |r: &Rollout, k: usize| {
            r.batch
                .get(rollout::TRUNCATED_INPUTS)
                .unwrap()
                .view()
                .row(k)
                .unwrap()
                .to_tensor()
        };
        let (mi, ai, bi) = (idx(&m), idx(&a), idx(&b));
        assert_eq!(mi.len(), ai.len() + bi.len());
        assert!(!ai.is_empty());
        for (k, &x) in ai.iter().enumerate() {
            let x = x as usize;
            let want = (x / 2 * 5 + x % 2) as i64;
            let j = mi.iter().position(|&y| y == want).expect("renumbered index");
            assert!(inp(&m, j).bitwise_eq(&inp(&a, k)));
        }
        for (k, &x) in bi.iter().enumerate() {
            let x = x as usize;
            let want = (x / 3 * 5 + 2 + x % 3) as i64;
            let j = mi.iter().position(|&y| y == want).expect("renumbered index");
            assert!(inp(&m, j).bitwise_eq(&inp(&b, k)));
        }
        assert_eq!(m.episodes.len(), a.episodes.len() + b.episodes.len());
    }

    #[test]
    fn mismatched_rollouts_do_not_merge() {
        let (a, b) = (reach_rollout(0, 2, 12), reach_rollout(2, 2, 10));
        let e = merge(&[to_dict(&a, true, true).unwrap(), to_dict(&b, true, true).unwrap()])
            .err()
            .unwrap();
        assert!(e.to_string().contains("steps"), "{e}");
        let e = merge(&[to_dict(&a, true, true).unwrap(), to_dict(&a, false, true).unwrap()])
            .err()
            .unwrap();
        assert!(e.to_string().contains("keys"), "{e}");
        let mut odd = to_dict(&a, false, false).unwrap();
        odd.insert("ppo/surprise", Tensor::vector(vec![1.0]));
        assert!(merge(&[odd.clone(), odd]).is_err());
    }
}

#[cfg(test)]
mod plugin_output_tests {
    use super::*;
    use crate::registry::Registry;
    use rand::SeedableRng;
    use wm_core::{ActOutput, Metrics, PluginKind, Policy, PolicySpec};

    /// A policy that answers with whatever it was built to: too few rows, NaN, too few values.
    struct Broken {
        spec: PolicySpec,
        kind: u8,
    }

    impl Policy for Broken {
        fn spec(&self) -> PolicySpec {
            self.spec.clone()
        }
        fn act(&mut self, inputs: wm_core::TensorView<'_>, _: ActMode) -> Result<ActOutput> {
            let n = inputs.shape()[0];
            let a = self.spec.action_space.shape()[0];
            let (rows, fill, values) = match self.kind {
                0 => (n - 1, 0.0, n),
                1 => (n, f32::NAN, n),
                _ => (n, 0.0, n - 1),
            };
            Ok(ActOutput {
                actions: Tensor::from_f32(&[rows, a], vec![fill; rows * a])?,
                log_probs: vec![0.0; n],
                values: vec![0.0; values],
            })
        }
        fn learn(&mut self, _: &TensorDict) -> Result<Metrics> {
            Ok(Metrics::new())
        }
        fn save(&self, _: &std::path::Path) -> Result<()> {
            Ok(())
        }
        fn load(&mut self, _: &std::path::Path) -> Result<()> {
            Ok(())
        }
    }

    /// Wrong-shaped actions, NaN actions and a missing value are errors that say what the
    /// policy returned, not panics in the host.
    #[test]
    fn bad_policy_outputs_are_errors_not_panics() {
        let r = Registry::builtin();
        let e = r.find(PluginKind::Env, "reach").unwrap();
        for (kind, says) in [(0u8, "actions of shape"), (1, "NaN"), (2, "values")] {
            let envs = (0..3).map(|_| e.make_env(&serde_json::Value::Null).unwrap()).collect();
            let mut venv = VecEnv::new(envs, 1).unwrap();
            venv.reset(Some(0)).unwrap();
            let spec = venv.spec().clone();
            let mut agent = crate::agent::Agent {
                world_model: None,
                policy: Box::new(Broken {
                    spec: PolicySpec {
                        input_space: spec.observation_space.clone(),
                        action_space: spec.action_space.clone(),
                    },
                    kind,
                }),
            };
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
            let bar = indicatif::ProgressBar::hidden();
            let err = match collect(&mut agent, &mut venv, &mut None, None, 4, false, &mut rng, &bar) {
                Err(e) => e.to_string(),
                Ok(_) => panic!("kind {kind}: a broken policy output was accepted"),
            };
            assert!(err.contains(says), "kind {kind}: {err}");
        }
    }
}

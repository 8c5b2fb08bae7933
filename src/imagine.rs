//! Phase 3 of a run: imagined rollouts in the world model, from real states of the last
//! rollout, as a batch the policy learns from.

use crate::agent::Agent;
use crate::buffer::RolloutBuffer;
use crate::rollout::RealData;
use crate::rows::{copy_row, gather, stack};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use wm_core::{ActMode, Error, Result, Tensor, TensorDict};

/// Phase 3: imagined rollouts from real states of the last rollout, as a rollout batch.
pub(crate) fn imagine(
    agent: &mut Agent,
    d: &RealData,
    n: usize,
    run: &crate::config::ImaginationSection,
    rng: &mut ChaCha8Rng,
) -> Result<TensorDict> {
    let wm = agent.world_model.as_mut().expect("imagination needs a world model");
    let action_space = wm.spec().action_space;
    let (h, m) = (run.horizon, run.starts);
    let t_len = d.latents.len();
    let pick = |rng: &mut ChaCha8Rng| (rng.random_range(0..t_len), rng.random_range(0..n));
    let starts: Vec<(usize, usize)> = (0..m).map(|_| pick(rng)).collect();
    let row = |v: &[Tensor], (t, i): (usize, usize)| -> Result<Tensor> { v[t].view().row(i).map(|r| r.to_tensor()) };
    let mut z = stack(&starts.iter().map(|&s| row(&d.latents, s)).collect::<Result<Vec<_>>>()?)?;
    let mut s = stack(&starts.iter().map(|&s| row(&d.states, s)).collect::<Result<Vec<_>>>()?)?;
    let mut buf = RolloutBuffer::new(h, m);
    for step in 0..h {
        let f = wm.features(z.view(), s.view())?;
        let out = agent.policy.act(f.view(), ActMode::Stochastic { seed: rng.random() })?;
        crate::agent::check_act(&out, m, &action_space)?;
        let p = wm.predict(s.view(), z.view(), out.actions.view())?;
        let next = wm.sample(&p, run.temperature as f32, rng.random())?;
        let ended: Vec<bool> = p.done.iter().map(|&q| q as f64 > run.done_threshold).collect();
        if let Some(i) = p.reward.iter().position(|r| !r.is_finite()) {
            return Err(Error::InvalidValue(format!(
                "the world model predicted a reward of {} in imagination (row {i})",
                p.reward[i]
            )));
        }
        let (mut z_next, mut s_next) = (next, p.state);
        if step + 1 == h {
            let f_end = wm.features(z_next.view(), s_next.view())?;
            for (i, &e) in ended.iter().enumerate() {
                if !e {
                    buf.truncate_row(i, f_end.view().row(i)?.to_tensor());
                }
            }
        } else {
            // A terminated imagined episode restarts from another real state (SAME_STEP).
            let restart: Vec<usize> = (0..m).filter(|&i| ended[i]).collect();
            if !restart.is_empty() {
                let fresh: Vec<(usize, usize)> = restart.iter().map(|_| pick(rng)).collect();
                let zs = stack(&fresh.iter().map(|&x| row(&d.latents, x)).collect::<Result<Vec<_>>>()?)?;
                let ss = stack(&fresh.iter().map(|&x| row(&d.states, x)).collect::<Result<Vec<_>>>()?)?;
                let idx: Vec<usize> = (0..restart.len()).collect();
                for (k, &i) in restart.iter().enumerate() {
                    copy_row(&mut z_next, i, &gather(&zs, &idx[k..=k])?)?;
                    copy_row(&mut s_next, i, &gather(&ss, &idx[k..=k])?)?;
                }
            }
        }
        buf.push(
            f,
            out,
            p.reward.iter().copied(),
            ended.iter().copied(),
            ended.iter().map(|&e| step + 1 == h && !e),
        );
        z = z_next;
        s = s_next;
    }
    let next_inputs = wm.features(z.view(), s.view())?;
    buf.into_batch(next_inputs)
}

//! Phase 3 of a run: imagined rollouts in the world model, from real states of the last
//! rollout, as a batch the policy learns from.

use crate::agent::Agent;
use crate::rollout::RealData;
use crate::rows::{copy_row, gather, stack};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use wm_core::batch::rollout;
use wm_core::{ActMode, DType, Error, Result, Tensor, TensorDict};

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
    let (mut inputs, mut actions) = (Vec::with_capacity(h), Vec::with_capacity(h));
    let (mut log_probs, mut values, mut rewards, mut terminated, mut truncated) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut trunc_index, mut trunc_inputs) = (Vec::new(), Vec::new());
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
                    trunc_index.push((step * m + i) as i64);
                    trunc_inputs.push(f_end.view().row(i)?.to_tensor());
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
        inputs.push(f);
        actions.push(out.actions);
        log_probs.extend(out.log_probs);
        values.extend(out.values);
        rewards.extend(p.reward.iter().copied());
        terminated.extend(ended.iter().map(|&e| e as u8));
        truncated.extend((0..m).map(|i| (step + 1 == h && !ended[i]) as u8));
        z = z_next;
        s = s_next;
    }
    let next_inputs = wm.features(z.view(), s.view())?;
    let k = trunc_index.len();
    let trunc = if k == 0 {
        let mut shape = vec![0];
        shape.extend_from_slice(&next_inputs.shape()[1..]);
        Tensor::zeros(DType::F32, &shape)
    } else {
        stack(&trunc_inputs)?
    };
    Ok(TensorDict::new()
        .with(rollout::INPUTS, stack(&inputs)?)
        .with(rollout::ACTIONS, stack(&actions)?)
        .with(rollout::LOG_PROBS, Tensor::from_f32(&[h, m], log_probs)?)
        .with(rollout::VALUES, Tensor::from_f32(&[h, m], values)?)
        .with(rollout::REWARDS, Tensor::from_f32(&[h, m], rewards)?)
        .with(rollout::TERMINATED, Tensor::from_u8(&[h, m], terminated)?)
        .with(rollout::TRUNCATED, Tensor::from_u8(&[h, m], truncated)?)
        .with(rollout::NEXT_INPUTS, next_inputs)
        .with(rollout::TRUNCATED_INDEX, Tensor::from_i64(&[k], trunc_index)?)
        .with(rollout::TRUNCATED_INPUTS, trunc))
}

//! The rollout buffer: what the policy learns from, filled step by step by real collection
//! (`rollout.rs`) and by imagination (`imagine.rs`) alike, and turned into the batch of
//! [`wm_core::batch::rollout`]'s names.

use crate::rows::stack;
use wm_core::batch::rollout;
use wm_core::{ActOutput, Result, Tensor, TensorDict};

/// `t_len` steps of `n` parallel episodes: the policy's inputs and outputs, rewards and ends,
/// and the inputs of the final observation of every episode cut short (for bootstrapping).
pub(crate) struct RolloutBuffer {
    n: usize,
    inputs: Vec<Tensor>,
    actions: Vec<Tensor>,
    log_probs: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
    trunc_index: Vec<i64>,
    trunc_inputs: Vec<Tensor>,
}

impl RolloutBuffer {
    /// An empty buffer for up to `t_len` steps of `n` rows.
    pub(crate) fn new(t_len: usize, n: usize) -> Self {
        RolloutBuffer {
            n,
            inputs: Vec::with_capacity(t_len),
            actions: Vec::with_capacity(t_len),
            log_probs: Vec::with_capacity(t_len * n),
            values: Vec::with_capacity(t_len * n),
            rewards: Vec::with_capacity(t_len * n),
            terminated: Vec::with_capacity(t_len * n),
            truncated: Vec::with_capacity(t_len * n),
            trunc_index: Vec::new(),
            trunc_inputs: Vec::new(),
        }
    }

    /// Steps recorded so far.
    pub(crate) fn len(&self) -> usize {
        self.inputs.len()
    }

    /// Records that row `i` of the current step (the one [`RolloutBuffer::push`] records next)
    /// was cut short, with the policy's inputs of its final observation.
    pub(crate) fn truncate_row(&mut self, i: usize, final_inputs: Tensor) {
        self.trunc_index.push((self.len() * self.n + i) as i64);
        self.trunc_inputs.push(final_inputs);
    }

    /// Records one step: the inputs `x` the policy acted on, what it returned, and for every
    /// row the reward, whether the episode terminated, and whether it was cut short.
    pub(crate) fn push(
        &mut self,
        x: Tensor,
        out: ActOutput,
        rewards: impl IntoIterator<Item = f32>,
        terminated: impl IntoIterator<Item = bool>,
        truncated: impl IntoIterator<Item = bool>,
    ) {
        self.inputs.push(x);
        self.actions.push(out.actions);
        self.log_probs.extend(out.log_probs);
        self.values.extend(out.values);
        self.rewards.extend(rewards);
        self.terminated.extend(terminated.into_iter().map(u8::from));
        self.truncated.extend(truncated.into_iter().map(u8::from));
    }

    /// The batch, with `next_inputs`, the policy's inputs after the last step.
    pub(crate) fn into_batch(self, next_inputs: Tensor) -> Result<TensorDict> {
        let (t, n) = (self.len(), self.n);
        let m = self.trunc_index.len();
        let trunc = if m == 0 {
            let mut shape = vec![0];
            shape.extend_from_slice(&next_inputs.shape()[1..]);
            Tensor::zeros(next_inputs.dtype(), &shape)
        } else {
            stack(&self.trunc_inputs)?
        };
        Ok(TensorDict::new()
            .with(rollout::INPUTS, stack(&self.inputs)?)
            .with(rollout::ACTIONS, stack(&self.actions)?)
            .with(rollout::LOG_PROBS, Tensor::from_f32(&[t, n], self.log_probs)?)
            .with(rollout::VALUES, Tensor::from_f32(&[t, n], self.values)?)
            .with(rollout::REWARDS, Tensor::from_f32(&[t, n], self.rewards)?)
            .with(rollout::TERMINATED, Tensor::from_u8(&[t, n], self.terminated)?)
            .with(rollout::TRUNCATED, Tensor::from_u8(&[t, n], self.truncated)?)
            .with(rollout::NEXT_INPUTS, next_inputs)
            .with(rollout::TRUNCATED_INDEX, Tensor::from_i64(&[m], self.trunc_index)?)
            .with(rollout::TRUNCATED_INPUTS, trunc))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn out(actions: Vec<f32>, v: f32) -> ActOutput {
        let n = actions.len();
        ActOutput {
            actions: Tensor::from_f32(&[n, 1], actions).unwrap(),
            log_probs: vec![-1.0; n],
            values: vec![v; n],
        }
    }

    #[test]
    fn steps_and_cut_episodes_land_where_the_batch_names_them() {
        let mut b = RolloutBuffer::new(2, 3);
        let x = |v: f32| Tensor::from_f32(&[3, 2], vec![v; 6]).unwrap();
        b.push(
            x(0.0),
            out(vec![1.0, 2.0, 3.0], 0.5),
            [1.0, 0.0, 2.0],
            [false, true, false],
            [false; 3],
        );
        // Row 2 of step 1 is cut short: flat index 1 * 3 + 2.
        b.truncate_row(2, Tensor::from_f32(&[2], vec![7.0, 8.0]).unwrap());
        b.push(
            x(1.0),
            out(vec![4.0, 5.0, 6.0], 0.25),
            [0.0; 3],
            [false; 3],
            [false, false, true],
        );
        let d = b.into_batch(x(2.0)).unwrap();
        assert_eq!(d.get(rollout::INPUTS).unwrap().shape(), &[2, 3, 2]);
        assert_eq!(d.get(rollout::ACTIONS).unwrap().shape(), &[2, 3, 1]);
        assert_eq!(
            d.get(rollout::VALUES).unwrap().as_f32().unwrap(),
            &[0.5, 0.5, 0.5, 0.25, 0.25, 0.25]
        );
        assert_eq!(
            d.get(rollout::TERMINATED).unwrap().as_u8().unwrap(),
            &[0, 1, 0, 0, 0, 0]
        );
        assert_eq!(d.get(rollout::TRUNCATED).unwrap().as_u8().unwrap(), &[0, 0, 0, 0, 0, 1]);
        assert_eq!(d.get(rollout::TRUNCATED_INDEX).unwrap().as_i64().unwrap(), &[5]);
        assert_eq!(d.get(rollout::TRUNCATED_INPUTS).unwrap().as_f32().unwrap(), &[7.0, 8.0]);
    }

    #[test]
    fn no_cut_episode_gives_an_empty_table_of_the_inputs_row_shape() {
        let mut b = RolloutBuffer::new(1, 2);
        b.push(
            Tensor::zeros(wm_core::DType::F32, &[2, 4]),
            out(vec![0.0, 1.0], 0.0),
            [0.0; 2],
            [false; 2],
            [false; 2],
        );
        let d = b.into_batch(Tensor::zeros(wm_core::DType::F32, &[2, 4])).unwrap();
        assert_eq!(d.get(rollout::TRUNCATED_INPUTS).unwrap().shape(), &[0, 4]);
        assert_eq!(d.get(rollout::TRUNCATED_INDEX).unwrap().shape(), &[0]);
    }
}

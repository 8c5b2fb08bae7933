//! Generalised advantage estimation over a `[T, N]` rollout, with the two ways an episode
//! can end kept apart: a **terminated** step has no future (its next value is 0); a
//! **truncated** step was cut off by a time limit, so its future is worth the critic's value
//! of the final observation, which is added to the step's reward (`r + gamma * V(final)`)
//! before the step is treated as the end of the trajectory. This is the bootstrap on
//! truncation, never on termination.

/// Advantages and returns (advantage + value), both `[T * N]`, row-major in `t`.
#[derive(Clone, Debug, PartialEq)]
pub struct Gae {
    /// `A_t`.
    pub advantages: Vec<f32>,
    /// `A_t + V(s_t)`: the value targets.
    pub returns: Vec<f32>,
}

/// The inputs of [`gae`], all row-major `[T, N]` unless said otherwise.
pub struct Trajectory<'a> {
    /// Steps per env.
    pub t: usize,
    /// Envs.
    pub n: usize,
    /// Rewards.
    pub rewards: &'a [f32],
    /// Critic values of the inputs each action was taken on.
    pub values: &'a [f32],
    /// 1 where the episode terminated at that step.
    pub terminated: &'a [u8],
    /// 1 where the episode was truncated at that step.
    pub truncated: &'a [u8],
    /// `(flat index t * N + n, V(final observation))` of the truncated steps.
    pub truncated_values: &'a [(usize, f32)],
    /// `[N]` critic values of the inputs after the last step.
    pub last_values: &'a [f32],
}

/// Computes GAE(`gamma`, `lambda`) over `traj`.
pub fn gae(traj: &Trajectory<'_>, gamma: f32, lambda: f32) -> Gae {
    let (t_len, n) = (traj.t, traj.n);
    let mut rewards = traj.rewards.to_vec();
    for &(i, v) in traj.truncated_values {
        // A step that is both terminated and truncated is a termination.
        if traj.terminated[i] == 0 {
            rewards[i] += gamma * v;
        }
    }
    let mut adv = vec![0.0f32; t_len * n];
    for env in 0..n {
        let mut last = 0.0f32;
        for t in (0..t_len).rev() {
            let i = t * n + env;
            let ended = traj.terminated[i] != 0 || traj.truncated[i] != 0;
            let next_value = if t + 1 == t_len {
                traj.last_values[env]
            } else {
                traj.values[i + n]
            };
            let live = if ended { 0.0 } else { 1.0 };
            let delta = rewards[i] + gamma * next_value * live - traj.values[i];
            last = delta + gamma * lambda * live * last;
            adv[i] = last;
        }
    }
    let returns = adv.iter().zip(traj.values).map(|(a, v)| a + v).collect();
    Gae {
        advantages: adv,
        returns,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }

    /// One env, four steps: a termination at t=1 (no bootstrap) and a truncation at t=3
    /// (bootstrap with V(final) = 10), computed by hand.
    #[test]
    fn hand_computed_with_termination_and_truncation() {
        let (g, l) = (0.9f32, 0.5f32);
        let rewards = [1.0, 2.0, 3.0, 4.0];
        let values = [0.5, 1.0, 1.5, 2.0];
        let terminated = [0, 1, 0, 0];
        let truncated = [0, 0, 0, 1];
        let traj = Trajectory {
            t: 4,
            n: 1,
            rewards: &rewards,
            values: &values,
            terminated: &terminated,
            truncated: &truncated,
            truncated_values: &[(3, 10.0)],
            last_values: &[100.0],
        };
        let out = gae(&traj, g, l);
        // t=3: truncated: delta = 4 + 0.9*10 - 2 = 11 (the last value 100 is not used).
        let a3 = 11.0;
        // t=2: delta = 3 + 0.9*2 - 1.5 = 3.3; A = 3.3 + 0.45*11 = 8.25
        let a2 = 3.3 + g * l * a3;
        // t=1: terminated: delta = 2 - 1 = 1; nothing flows back from t=2.
        let a1 = 1.0;
        // t=0: delta = 1 + 0.9*1 - 0.5 = 1.4; A = 1.4 + 0.45*1
        let a0 = 1.4 + g * l * a1;
        close(&out.advantages, &[a0, a1, a2, a3]);
        close(&out.returns, &[a0 + 0.5, a1 + 1.0, a2 + 1.5, a3 + 2.0]);
    }

    /// Without any episode end, the last value is bootstrapped; with lambda = 1 the
    /// returns are the discounted sums.
    #[test]
    fn bootstraps_last_value_and_keeps_envs_apart() {
        let rewards = [1.0, 0.0, 1.0, 0.0]; // [T=2, N=2]
        let values = [0.0; 4];
        let z = [0u8; 4];
        let traj = Trajectory {
            t: 2,
            n: 2,
            rewards: &rewards,
            values: &values,
            terminated: &z,
            truncated: &z,
            truncated_values: &[],
            last_values: &[2.0, 4.0],
        };
        let out = gae(&traj, 0.5, 1.0);
        // env 0: rewards 1, 1, then V=2: R1 = 1 + 0.5*2 = 2, R0 = 1 + 0.5*2 = 2.
        // env 1: rewards 0, 0, then V=4: R1 = 2, R0 = 1.
        close(&out.returns, &[2.0, 1.0, 2.0, 2.0]);
    }

    /// A step both terminated and truncated is a termination: no bootstrap.
    #[test]
    fn termination_wins_over_truncation() {
        let traj = Trajectory {
            t: 1,
            n: 1,
            rewards: &[1.0],
            values: &[0.0],
            terminated: &[1],
            truncated: &[1],
            truncated_values: &[(0, 50.0)],
            last_values: &[7.0],
        };
        close(&gae(&traj, 0.9, 0.9).returns, &[1.0]);
    }
}

//! The early end of hopeless *training* episodes (`run.stall_steps`): an env wrapper that
//! truncates an episode after `limit` env steps in a row without a positive reward. On
//! carracing a positive reward is a new tile, so a car that has left the road, spun or
//! stopped stops filling the rollout with hundreds of steps on the grass.
//!
//! By default the episode is *truncated*, not terminated: the learner bootstraps it from the
//! critic's value, so the cut does not pretend the task ended. With `run.stall_terminates`
//! it is *terminated*: nothing is bootstrapped, so the stall costs the agent everything it
//! would have earned after it. Only training envs are wrapped
//! (`wmrun eval` runs the unmodified env), the wrapper adds `"stalled": true` to the info of
//! the step that cut an episode, and it draws nothing random: the same actions give the same
//! cuts, so resume (which replays the current episode's actions) stays exact.

use wm_core::{Env, EnvSpec, Info, Result, TensorView, TensorViewMut, Transition};

/// Truncates an episode after `limit` steps in a row without a positive reward.
pub struct StallLimit<E: Env = Box<dyn Env>> {
    inner: E,
    limit: u64,
    terminate: bool,
    since_progress: u64,
}

impl<E: Env> StallLimit<E> {
    /// Wraps `inner`; `limit` must be at least 1.
    pub fn new(inner: E, limit: u64) -> Self {
        StallLimit {
            inner,
            limit: limit.max(1),
            terminate: false,
            since_progress: 0,
        }
    }

    /// With `terminate`, a stall ends the episode as terminated rather than truncated.
    pub fn terminating(mut self, terminate: bool) -> Self {
        self.terminate = terminate;
        self
    }
}

impl<E: Env> Env for StallLimit<E> {
    fn spec(&self) -> EnvSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: Option<u64>, options: &Info, obs: TensorViewMut<'_>) -> Result<Info> {
        self.since_progress = 0;
        self.inner.reset(seed, options, obs)
    }

    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition> {
        let mut t = self.inner.step(action, obs)?;
        if t.reward > 0.0 {
            self.since_progress = 0;
        } else {
            self.since_progress += 1;
        }
        if !t.done() && self.since_progress >= self.limit {
            if self.terminate {
                t.terminated = true;
            } else {
                t.truncated = true;
            }
            t.info.insert("stalled".into(), true.into());
        }
        Ok(t)
    }

    fn render(&mut self, frame: TensorViewMut<'_>) -> Result<()> {
        self.inner.render(frame)
    }

    fn close(&mut self) -> Result<()> {
        self.inner.close()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wm_core::{DType, EnvExt, Space, Tensor};

    /// Pays `rewards[k]` at step `k`, never ends by itself.
    struct Script {
        rewards: Vec<f64>,
        k: usize,
    }

    impl Env for Script {
        fn spec(&self) -> EnvSpec {
            EnvSpec {
                id: "script".into(),
                observation_space: Space::uniform_box(&[1], DType::F32, 0.0, 1.0),
                action_space: Space::Discrete { n: 2, start: 0 },
                render_size: None,
                max_episode_steps: None,
                deterministic: true,
                metadata: Info::new(),
            }
        }
        fn reset(&mut self, _: Option<u64>, _: &Info, mut obs: TensorViewMut<'_>) -> Result<Info> {
            self.k = 0;
            obs.write_f32(&[0.0])?;
            Ok(Info::new())
        }
        fn step(&mut self, _: TensorView<'_>, mut obs: TensorViewMut<'_>) -> Result<Transition> {
            let reward = self.rewards[self.k];
            self.k += 1;
            obs.write_f32(&[0.0])?;
            Ok(Transition {
                reward,
                ..Default::default()
            })
        }
    }

    /// The step (1-based) at which the wrapper ends the episode, checking that it ends it the
    /// way `terminate` says.
    fn run_as(rewards: &[f64], limit: u64, terminate: bool) -> Option<usize> {
        let mut env = StallLimit::new(
            Script {
                rewards: rewards.to_vec(),
                k: 0,
            },
            limit,
        )
        .terminating(terminate);
        env.reset_owned(Some(0)).unwrap();
        let a = Tensor::from_i64(&[], vec![0]).unwrap();
        for k in 0..rewards.len() {
            let (_, t) = env.step_owned(&a).unwrap();
            if t.done() {
                assert_eq!((t.terminated, t.truncated), (terminate, !terminate));
                assert_eq!(t.info.get("stalled"), Some(&true.into()));
                return Some(k + 1);
            }
        }
        None
    }

    fn run(rewards: &[f64], limit: u64) -> Option<usize> {
        run_as(rewards, limit, false)
    }

    #[test]
    fn truncates_after_limit_steps_without_progress() {
        // Progress at steps 1 and 4, then nothing: the cut comes 3 steps after step 4.
        let r = [-0.1, 3.0, -0.1, -0.1, 3.0, -0.1, -0.1, -0.1, -0.1, -0.1];
        assert_eq!(run(&r, 3), Some(8));
        assert_eq!(run(&r, 1), Some(1));
        // Zero rewards are no progress either.
        assert_eq!(run(&[0.0; 5], 5), Some(5));
        // Steady progress is never cut.
        assert_eq!(run(&[1.0; 50], 3), None);
    }

    #[test]
    fn terminates_instead_when_asked() {
        let r = [-0.1, 3.0, -0.1, -0.1, 3.0, -0.1, -0.1, -0.1, -0.1, -0.1];
        assert_eq!(run_as(&r, 3, true), Some(8));
        assert_eq!(run_as(&[1.0; 50], 3, true), None);
    }

    #[test]
    fn reset_starts_the_count_again() {
        let mut env = StallLimit::new(
            Script {
                rewards: vec![-1.0; 10],
                k: 0,
            },
            4,
        );
        let a = Tensor::from_i64(&[], vec![0]).unwrap();
        env.reset_owned(Some(0)).unwrap();
        for _ in 0..3 {
            assert!(!env.step_owned(&a).unwrap().1.truncated);
        }
        env.reset_owned(Some(1)).unwrap();
        for _ in 0..3 {
            assert!(!env.step_owned(&a).unwrap().1.truncated);
        }
        assert!(env.step_owned(&a).unwrap().1.truncated);
    }
}

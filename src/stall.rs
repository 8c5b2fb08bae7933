//! The early end of hopeless *training* episodes: [`StallLimit`] (`run.stall_steps`)
//! truncates an episode after `limit` env steps in a row without a positive reward, and
//! [`SkipLimit`] (`run.skip_tiles`) terminates one whose car has left `limit` tiles of the
//! track behind it unvisited. On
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

use wm_core::{Env, EnvSpec, Error, Info, Result, TensorView, TensorViewMut, Transition};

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

/// Ends a training episode, as *terminated*, once the car has left `limit` tiles behind it
/// unvisited (`run.skip_tiles`).
///
/// The count comes from the env's step info, `"tiles_skipped"` (carracing reports it: the
/// tiles between the start and the furthest one reached that were never touched); an env
/// that does not report it is an error at its first step. A car that cuts across a hairpin
/// leaves the bend's tiles behind, and the lap rule (95% of the tiles) then often never
/// fires: without this limit training sees only the tiles' small reward, with it the cut
/// costs everything the agent would have earned after. The step that ends an episode gets
/// `"skipped": true` in its info. Like [`StallLimit`], it draws nothing random and keeps no
/// state of its own, so resume stays exact.
pub struct SkipLimit<E: Env = Box<dyn Env>> {
    inner: E,
    limit: u64,
}

impl<E: Env> SkipLimit<E> {
    /// Wraps `inner`; `limit` must be at least 1.
    pub fn new(inner: E, limit: u64) -> Self {
        SkipLimit {
            inner,
            limit: limit.max(1),
        }
    }
}

impl<E: Env> Env for SkipLimit<E> {
    fn spec(&self) -> EnvSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: Option<u64>, options: &Info, obs: TensorViewMut<'_>) -> Result<Info> {
        self.inner.reset(seed, options, obs)
    }

    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition> {
        let mut t = self.inner.step(action, obs)?;
        let skipped = t.info.get("tiles_skipped").and_then(|v| v.as_u64()).ok_or_else(|| {
            Error::config(
                "run.skip_tiles",
                format!(
                    "env `{}` does not report `tiles_skipped` in its step info, so training \
                     episodes cannot end on skipped tiles: use an env that does (carracing) or \
                     set run.skip_tiles = 0",
                    self.inner.spec().id
                ),
            )
        })?;
        if !t.done() && skipped >= self.limit {
            t.terminated = true;
            t.info.insert("skipped".into(), true.into());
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

    /// Pays `rewards[k]` at step `k` and, with `skipped`, reports `skipped[k]` as its
    /// `tiles_skipped`; never ends by itself.
    struct Script {
        rewards: Vec<f64>,
        skipped: Option<Vec<u64>>,
        k: usize,
    }

    impl Script {
        fn paying(rewards: &[f64]) -> Self {
            Script {
                rewards: rewards.to_vec(),
                skipped: None,
                k: 0,
            }
        }

        fn skipping(skipped: &[u64]) -> Self {
            Script {
                rewards: vec![-0.4; skipped.len()],
                skipped: Some(skipped.to_vec()),
                k: 0,
            }
        }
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
            let mut info = Info::new();
            if let Some(skipped) = &self.skipped {
                info.insert("tiles_skipped".into(), skipped[self.k].into());
            }
            let reward = self.rewards[self.k];
            self.k += 1;
            obs.write_f32(&[0.0])?;
            Ok(Transition {
                reward,
                info,
                ..Default::default()
            })
        }
    }

    /// The step (1-based) at which the wrapper ends the episode, checking that it ends it the
    /// way `terminate` says.
    fn run_as(rewards: &[f64], limit: u64, terminate: bool) -> Option<usize> {
        let mut env = StallLimit::new(Script::paying(rewards), limit).terminating(terminate);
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
        let mut env = StallLimit::new(Script::paying(&[-1.0; 10]), 4);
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

    #[test]
    fn skipped_tiles_terminate_once_they_reach_the_limit() {
        let run_skips = |skipped: &[u64], limit: u64| {
            let mut env = SkipLimit::new(Script::skipping(skipped), limit);
            env.reset_owned(Some(0)).unwrap();
            let a = Tensor::from_i64(&[], vec![0]).unwrap();
            for k in 0..skipped.len() {
                let (_, t) = env.step_owned(&a).unwrap();
                if t.done() {
                    assert!(t.terminated && !t.truncated, "a skip is terminal");
                    assert_eq!(t.info.get("skipped"), Some(&true.into()));
                    return Some(k + 1);
                }
                assert_eq!(t.info.get("skipped"), None);
            }
            None
        };
        // Tiles skipped and picked up again, under the limit, are not cut; the limit is.
        assert_eq!(run_skips(&[0, 1, 2, 0, 0, 3, 4, 4], 4), Some(7));
        assert_eq!(run_skips(&[0, 1, 2, 0, 0, 3, 0, 0], 4), None);
        assert_eq!(run_skips(&[2, 3], 1), Some(1));
    }

    #[test]
    fn skips_need_an_env_that_reports_them() {
        let mut env = SkipLimit::new(Script::paying(&[1.0; 3]), 5);
        env.reset_owned(Some(0)).unwrap();
        let a = Tensor::from_i64(&[], vec![0]).unwrap();
        let err = env.step_owned(&a).unwrap_err().to_string();
        assert!(
            err.contains("run.skip_tiles") && err.contains("tiles_skipped") && err.contains("script"),
            "{err}"
        );
    }
}

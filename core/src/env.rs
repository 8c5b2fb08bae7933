//! The `Env` interface, gymnasium's contract with host-owned buffers.
//!
//! An env is reset with an optional seed and then stepped with actions until it reports
//! `terminated` (the task ended: goal reached, car off the playfield) or `truncated` (cut
//! short from outside the task: a time limit). The host owns every observation buffer: it
//! passes a [`TensorViewMut`] of the observation space's shape and dtype and the env must write
//! **every element** of it. Buffers are reused and may hold anything on entry (the
//! conformance suite fills them with noise), so an env must never read them.
//!
//! Seeding: `reset(Some(seed))` reseeds every random generator the env owns, so the same seed
//! and the same actions give the same episode bit for bit (when `EnvSpec::deterministic`).
//! `reset(None)` continues from the env's current generator; before any seed the env uses the
//! seed of its config (0 unless set).
//!
//! Episode end: after `terminated` or `truncated`, the next call must be `reset`. Hosts call
//! envs through [`EnvGuard`], which turns a `step` after the end into [`Error::NeedsReset`] and
//! rejects NaN rewards and non-finite float observations, so env authors need not.

use crate::space::Space;
use crate::tensor::{DType, Tensor, TensorView, TensorViewMut};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// Free-form per-step information, a JSON object (gymnasium's `info` dict).
pub type Info = serde_json::Map<String, serde_json::Value>;

/// What an env is: its spaces and the promises it makes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSpec {
    /// Identifier, e.g. `reach` or `carracing`.
    pub id: String,
    /// Space of observations.
    pub observation_space: Space,
    /// Space of actions.
    pub action_space: Space,
    /// Size of a `render()` frame as `[height, width]` (RGB, u8), or `None` if it cannot render.
    #[serde(default)]
    pub render_size: Option<[usize; 2]>,
    /// The time limit after which the env reports `truncated`, if any.
    #[serde(default)]
    pub max_episode_steps: Option<u64>,
    /// True when the same seed and actions always give the same episode, bit for bit.
    #[serde(default)]
    pub deterministic: bool,
    /// Anything else worth knowing (frame rate, reward threshold, ...).
    #[serde(default)]
    pub metadata: Info,
}

impl EnvSpec {
    /// Checks that the spec is well formed before a host allocates anything for it: both
    /// spaces valid ([`Space::validate`], at most [`crate::space::MAX_ELEMENTS`] values),
    /// and a rendered frame of at most that many pixels.
    pub fn validate(&self) -> Result<()> {
        self.observation_space
            .validate()
            .map_err(|e| Error::Shape(format!("env `{}` observation space: {e}", self.id)))?;
        self.action_space
            .validate()
            .map_err(|e| Error::Shape(format!("env `{}` action space: {e}", self.id)))?;
        if let Some([h, w]) = self.render_size
            && h.checked_mul(w).is_none_or(|n| n > crate::space::MAX_ELEMENTS)
        {
            return Err(Error::Shape(format!(
                "env `{}` renders frames of {h} x {w} pixels, more than {}",
                self.id,
                crate::space::MAX_ELEMENTS
            )));
        }
        Ok(())
    }
}

/// The result of one step (the observation went into the host's buffer).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Transition {
    /// The reward for this step.
    pub reward: f64,
    /// The episode reached a terminal state of the task.
    pub terminated: bool,
    /// The episode was cut short (time limit, lost simulator, ...).
    pub truncated: bool,
    /// Extra information.
    pub info: Info,
}

impl Transition {
    /// True when the episode is over.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A reinforcement-learning environment (see the module docs for the contract).
pub trait Env: Send {
    /// The env's spaces and promises. Must not change over the env's life.
    fn spec(&self) -> EnvSpec;

    /// Starts a new episode, writing the first observation into `obs`.
    /// `options` are env-specific (gymnasium's `options`); unknown options may be ignored.
    fn reset(&mut self, seed: Option<u64>, options: &Info, obs: TensorViewMut<'_>) -> Result<Info>;

    /// Applies `action`, writing the next observation into `obs`.
    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition>;

    /// Draws the current state as an RGB frame of shape `[h, w, 3]` (u8), the
    /// `EnvSpec::render_size`.
    fn render(&mut self, frame: TensorViewMut<'_>) -> Result<()> {
        let _ = frame;
        Err(Error::Unsupported("this env does not render".into()))
    }

    /// Releases resources. Calling it twice is fine; after it only dropping is allowed.
    fn close(&mut self) -> Result<()> {
        Ok(())
    }
}

impl Env for Box<dyn Env> {
    fn spec(&self) -> EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, seed: Option<u64>, options: &Info, obs: TensorViewMut<'_>) -> Result<Info> {
        (**self).reset(seed, options, obs)
    }
    fn step(&mut self, action: TensorView<'_>, obs: TensorViewMut<'_>) -> Result<Transition> {
        (**self).step(action, obs)
    }
    fn render(&mut self, frame: TensorViewMut<'_>) -> Result<()> {
        (**self).render(frame)
    }
    fn close(&mut self) -> Result<()> {
        (**self).close()
    }
}

/// Where an env stands in its episode, as tracked by [`EnvGuard`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpisodeState {
    /// No episode has begun.
    NotStarted,
    /// An episode is running.
    Running,
    /// The last step ended the episode.
    Ended,
    /// The env failed or was closed; it may only be dropped (or reset, after a failure).
    Closed,
}

/// The wrapper through which hosts use every env: it enforces the episode order, checks that
/// actions have the action space's shape and dtype, and rejects invalid outputs (NaN or
/// infinite rewards, non-finite float observations) with errors that name the step.
pub struct EnvGuard<E: Env = Box<dyn Env>> {
    inner: E,
    spec: EnvSpec,
    state: EpisodeState,
    steps: u64,
}

impl<E: Env> EnvGuard<E> {
    /// Wraps `inner`, validating its spec.
    pub fn new(inner: E) -> Result<Self> {
        let spec = inner.spec();
        spec.validate()?;
        Ok(EnvGuard {
            inner,
            spec,
            state: EpisodeState::NotStarted,
            steps: 0,
        })
    }

    /// The cached spec.
    pub fn spec_ref(&self) -> &EnvSpec {
        &self.spec
    }

    /// The episode state.
    pub fn state(&self) -> EpisodeState {
        self.state
    }

    /// Steps taken in the current episode.
    pub fn episode_steps(&self) -> u64 {
        self.steps
    }

    /// The wrapped env.
    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.inner
    }

    fn check_obs(&self, obs: &TensorViewMut<'_>, when: &str) -> Result<()> {
        if obs.dtype() == DType::F32 && !obs.as_view().all_finite() {
            return Err(Error::InvalidValue(format!(
                "env `{}` wrote a non-finite observation {when} (NaN or infinite, or an element it left unwritten)",
                self.spec.id
            )));
        }
        Ok(())
    }
}

impl<E: Env> Env for EnvGuard<E> {
    fn spec(&self) -> EnvSpec {
        self.spec.clone()
    }

    fn reset(&mut self, seed: Option<u64>, options: &Info, mut obs: TensorViewMut<'_>) -> Result<Info> {
        if self.state == EpisodeState::Closed {
            return Err(Error::other(format!(
                "env `{}` was closed; make a new one",
                self.spec.id
            )));
        }
        self.state = EpisodeState::NotStarted;
        let info = self.inner.reset(seed, options, obs.reborrow())?;
        self.check_obs(&obs, "at reset")?;
        self.steps = 0;
        self.state = EpisodeState::Running;
        Ok(info)
    }

    fn step(&mut self, action: TensorView<'_>, mut obs: TensorViewMut<'_>) -> Result<Transition> {
        match self.state {
            EpisodeState::Running => {}
            EpisodeState::NotStarted => {
                return Err(Error::NeedsReset("step() before reset()".into()));
            }
            EpisodeState::Ended => {
                return Err(Error::NeedsReset(format!(
                    "the episode ended after {} steps",
                    self.steps
                )));
            }
            EpisodeState::Closed => return Err(Error::NeedsReset("the env was closed".into())),
        }
        let want = &self.spec.action_space;
        if action.dtype() != want.dtype() || action.shape() != want.shape().as_slice() {
            return Err(Error::Shape(format!(
                "action of dtype {} and shape {:?}; env `{}` wants {} {:?}",
                action.dtype(),
                action.shape(),
                self.spec.id,
                want.dtype(),
                want.shape()
            )));
        }
        let t = self.inner.step(action, obs.reborrow()).inspect_err(|_| {
            self.state = EpisodeState::NotStarted;
        })?;
        self.steps += 1;
        let when = format!("at step {} of the episode", self.steps);
        if !t.reward.is_finite() {
            self.state = EpisodeState::NotStarted;
            return Err(Error::InvalidValue(format!(
                "env `{}` returned reward {} {when}",
                self.spec.id, t.reward
            )));
        }
        self.check_obs(&obs, &when)
            .inspect_err(|_| self.state = EpisodeState::NotStarted)?;
        if t.done() {
            self.state = EpisodeState::Ended;
        }
        Ok(t)
    }

    fn render(&mut self, frame: TensorViewMut<'_>) -> Result<()> {
        match self.spec.render_size {
            Some([h, w]) if frame.shape() == [h, w, 3] && frame.dtype() == DType::U8 => self.inner.render(frame),
            Some([h, w]) => Err(Error::Shape(format!(
                "render buffer {} {:?}; env `{}` renders u8 [{h}, {w}, 3]",
                frame.dtype(),
                frame.shape(),
                self.spec.id
            ))),
            None => Err(Error::Unsupported(format!("env `{}` does not render", self.spec.id))),
        }
    }

    fn close(&mut self) -> Result<()> {
        if self.state == EpisodeState::Closed {
            return Ok(());
        }
        self.state = EpisodeState::Closed;
        self.inner.close()
    }
}

/// Gymnasium-style conveniences that allocate the buffers for you.
pub trait EnvExt: Env {
    /// `reset` returning an owned observation.
    fn reset_owned(&mut self, seed: Option<u64>) -> Result<(Tensor, Info)> {
        let mut obs = self.spec().observation_space.zeros();
        let info = self.reset(seed, &Info::new(), obs.view_mut())?;
        Ok((obs, info))
    }

    /// `step` returning an owned observation.
    fn step_owned(&mut self, action: &Tensor) -> Result<(Tensor, Transition)> {
        let mut obs = self.spec().observation_space.zeros();
        let t = self.step(action.view(), obs.view_mut())?;
        Ok((obs, t))
    }

    /// `render` returning an owned RGB frame.
    fn render_owned(&mut self) -> Result<Tensor> {
        let [h, w] = self
            .spec()
            .render_size
            .ok_or_else(|| Error::Unsupported("this env does not render".into()))?;
        let mut frame = Tensor::zeros(DType::U8, &[h, w, 3]);
        self.render(frame.view_mut())?;
        Ok(frame)
    }
}

impl<E: Env + ?Sized> EnvExt for E {}

//! The `Policy` interface: acts on a batch of inputs and learns from rollouts.

use crate::batch::{Metrics, TensorDict};
use crate::space::Space;
use crate::tensor::{Tensor, TensorView};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What a policy reads and writes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySpec {
    /// Space of one input (an env observation, or a world model's features).
    pub input_space: Space,
    /// Space of one action.
    pub action_space: Space,
}

impl PolicySpec {
    /// Checks both spaces ([`Space::validate`]) before a host allocates anything for them.
    pub fn validate(&self) -> Result<()> {
        self.input_space
            .validate()
            .map_err(|e| Error::Shape(format!("policy input space: {e}")))?;
        self.action_space
            .validate()
            .map_err(|e| Error::Shape(format!("policy action space: {e}")))
    }
}

/// How to choose actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActMode {
    /// The most likely action (the mean of a Gaussian, the argmax of a categorical).
    Deterministic,
    /// Sample from the policy's distribution. All randomness comes from `seed`, which the
    /// caller draws from its own seeded generator, so a run is reproducible.
    Stochastic {
        /// Seed for this call's draws.
        seed: u64,
    },
}

/// The output of [`Policy::act`] for a batch of `B` inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct ActOutput {
    /// `[B, A...]` actions, members of the action space.
    pub actions: Tensor,
    /// `[B]` log-probabilities of those actions under the policy (0 for a deterministic policy).
    pub log_probs: Vec<f32>,
    /// `[B]` value estimates of the inputs (0 for a policy without a critic).
    pub values: Vec<f32>,
}

/// Context a policy is created in: the spaces it must work with and the run's seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyContext {
    /// Space of one input.
    pub input_space: Space,
    /// Space of one action.
    pub action_space: Space,
    /// Seed for weight initialisation and any other randomness at creation.
    #[serde(default)]
    pub seed: u64,
    /// How many times the host plans to call [`Policy::learn`] over the whole run, when it
    /// knows (a training run: its iterations, times two with imagination); `None` when the
    /// policy is only acted with (evaluation, collection) or the host cannot tell. A learner
    /// may derive schedules from it (PPO's `anneal_updates = "auto"`). Left out of the JSON
    /// when `None`, so contexts stay readable by plugins built before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planned_updates: Option<u64>,
}

/// A policy. Inputs and outputs are batch-first.
pub trait Policy: Send {
    /// Spaces.
    fn spec(&self) -> PolicySpec;

    /// Chooses actions for a `[B, F...]` batch of inputs.
    fn act(&mut self, inputs: TensorView<'_>, mode: ActMode) -> Result<ActOutput>;

    /// Learns from a rollout (names and shapes in [`crate::batch::rollout`]); returns metrics.
    fn learn(&mut self, batch: &TensorDict) -> Result<Metrics>;

    /// Writes everything needed to continue exactly (weights, optimiser, counters) to `path`.
    /// Implementations write a temporary file and rename it, so a crash never leaves a
    /// half-written checkpoint.
    fn save(&self, path: &Path) -> Result<()>;

    /// Restores what [`Policy::save`] wrote; a file of another shape or a corrupt one is an
    /// error that leaves the policy unchanged.
    fn load(&mut self, path: &Path) -> Result<()>;

    /// Writes what acting needs and nothing else, for use outside wmrun: a weights-only
    /// safetensors file whose metadata header (`__metadata__`) says how to use them (at least
    /// `format`, and `architecture` as JSON). See `docs/EXPORT.md`. The default says the
    /// policy cannot be exported.
    fn export(&self, path: &Path) -> Result<()> {
        let _ = path;
        Err(crate::Error::Unsupported(
            "this policy cannot be exported (it does not implement Policy::export)".into(),
        ))
    }
}

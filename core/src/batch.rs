//! Named tensors: the batches that learners and world models train on.

use crate::tensor::Tensor;
use crate::{Error, Result};
use std::collections::BTreeMap;

/// Scalar training metrics by name (`loss/policy`, `kl`, ...).
pub type Metrics = BTreeMap<String, f64>;

/// A set of named tensors, e.g. a PPO rollout or a world model's training sequences.
///
/// The names and shapes a rollout uses are fixed by [`rollout`]; sequence batches for world
/// models by [`sequences`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TensorDict {
    entries: BTreeMap<String, Tensor>,
}

impl TensorDict {
    /// An empty dict.
    pub fn new() -> Self {
        Self::default()
    }

    /// Inserts (or replaces) `name`.
    pub fn insert(&mut self, name: impl Into<String>, tensor: Tensor) {
        self.entries.insert(name.into(), tensor);
    }

    /// Builder form of [`TensorDict::insert`].
    pub fn with(mut self, name: impl Into<String>, tensor: Tensor) -> Self {
        self.insert(name, tensor);
        self
    }

    /// The tensor called `name`, or an error listing the names that are present.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.entries.get(name).ok_or_else(|| {
            Error::Shape(format!(
                "batch has no tensor `{name}` (it has: {})",
                self.entries.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })
    }

    /// The tensor called `name`, if present.
    pub fn get_opt(&self, name: &str) -> Option<&Tensor> {
        self.entries.get(name)
    }

    /// Iterates over `(name, tensor)` in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.entries.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// Names and shapes of a rollout batch handed to [`crate::Policy::learn`].
/// `T` is steps per env, `N` envs, `F...` the policy input's shape, `A...` the action's.
pub mod rollout {
    /// `[T, N, F...]` policy inputs seen before each action.
    pub const INPUTS: &str = "inputs";
    /// `[T, N, A...]` actions taken.
    pub const ACTIONS: &str = "actions";
    /// `[T, N]` f32 log-probabilities of the actions when taken.
    pub const LOG_PROBS: &str = "log_probs";
    /// `[T, N]` f32 value estimates when the actions were taken.
    pub const VALUES: &str = "values";
    /// `[T, N]` f32 rewards.
    pub const REWARDS: &str = "rewards";
    /// `[T, N]` u8 (0/1): the episode terminated at this step.
    pub const TERMINATED: &str = "terminated";
    /// `[T, N]` u8 (0/1): the episode was truncated at this step.
    pub const TRUNCATED: &str = "truncated";
    /// `[N, F...]` policy inputs after the last step (to bootstrap the last value).
    pub const NEXT_INPUTS: &str = "next_inputs";
    /// `[M]` i64: flat indices `t * N + n` of the truncated steps.
    pub const TRUNCATED_INDEX: &str = "truncated_index";
    /// `[M, F...]` policy inputs of the final observations of those truncated episodes,
    /// for bootstrapping on truncation (never on termination).
    pub const TRUNCATED_INPUTS: &str = "truncated_inputs";
}

/// Names and shapes of a sequence batch handed to [`crate::WorldModel::train`].
/// `B` sequences of `T` steps.
pub mod sequences {
    /// `[B, T + 1, O...]` observations (one more than actions: the last is the final one).
    pub const OBS: &str = "obs";
    /// `[B, T, A...]` actions.
    pub const ACTIONS: &str = "actions";
    /// `[B, T]` f32 rewards.
    pub const REWARDS: &str = "rewards";
    /// `[B, T]` u8 (0/1): the episode terminated after this step.
    pub const DONES: &str = "dones";
    /// Optional `u8 [1]`: which part of the model to update. [`PHASE_ALL`] when absent.
    pub const PHASE: &str = "phase";
    /// Update every part (representation and dynamics).
    pub const PHASE_ALL: u8 = 0;
    /// Update the representation only (a VAE).
    pub const PHASE_REPRESENTATION: u8 = 1;
    /// Update the dynamics only (an LSTM over the representation's latents).
    pub const PHASE_DYNAMICS: u8 = 2;

    /// The phase of a batch ([`PHASE_ALL`] when it has no `phase` tensor).
    pub fn phase(batch: &crate::TensorDict) -> crate::Result<u8> {
        match batch.get_opt(PHASE) {
            None => Ok(PHASE_ALL),
            Some(t) => match t.as_u8() {
                Some([p]) if *p <= PHASE_DYNAMICS => Ok(*p),
                _ => Err(crate::Error::Shape(format!(
                    "`phase` must be u8 [1] holding 0, 1 or 2, got {:?}",
                    t
                ))),
            },
        }
    }
}

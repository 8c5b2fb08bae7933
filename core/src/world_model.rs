//! The `WorldModel` interface: encode frames to latents, predict the next latent, reward and
//! done under a recurrent state, decode latents, and give a policy its features.
//!
//! The recurrent state is an explicit `[B, S]` f32 tensor owned by the caller, so rollouts
//! can branch (imagination starts from copies of real states) and cross the C ABI as plain
//! data. A state is created by [`WorldModel::initial_state`] at episode start and carried
//! through the episode by [`WorldModel::predict`].

use crate::batch::{Metrics, TensorDict};
use crate::space::{Space, standard_normal};
use crate::tensor::{Tensor, TensorView};
use crate::{Error, Result};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What a world model reads and produces.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldModelSpec {
    /// Space of the observations it encodes.
    pub observation_space: Space,
    /// Space of the actions it is conditioned on.
    pub action_space: Space,
    /// Size of a latent `z`.
    pub latent_dim: usize,
    /// Size of the recurrent state (0 for a memoryless model).
    pub state_dim: usize,
    /// Number of mixture components of the next-latent prediction.
    pub num_mixtures: usize,
    /// Size of the policy features from [`WorldModel::features`].
    pub feature_dim: usize,
}

impl WorldModelSpec {
    /// Checks the spaces ([`Space::validate`]) and that every size is at least 1 (the state
    /// may be 0) and at most [`crate::space::MAX_ELEMENTS`], before a host allocates
    /// anything for them.
    pub fn validate(&self) -> Result<()> {
        self.observation_space
            .validate()
            .map_err(|e| Error::Shape(format!("world-model observation space: {e}")))?;
        self.action_space
            .validate()
            .map_err(|e| Error::Shape(format!("world-model action space: {e}")))?;
        let max = crate::space::MAX_ELEMENTS;
        for (k, v, least) in [
            ("latent_dim", self.latent_dim, 1),
            ("state_dim", self.state_dim, 0),
            ("num_mixtures", self.num_mixtures, 1),
            ("feature_dim", self.feature_dim, 1),
        ] {
            if v < least || v > max {
                return Err(Error::Shape(format!(
                    "world-model spec: {k} = {v}, expected {least}..={max}"
                )));
            }
        }
        Ok(())
    }
}

/// A diagonal Gaussian mixture over next latents for a batch of `B`, with `K` components
/// over `L` dimensions.
#[derive(Clone, Debug, PartialEq)]
pub struct Mixture {
    /// `[B, K]` component weights; each row sums to 1.
    pub weights: Tensor,
    /// `[B, K, L]` component means.
    pub means: Tensor,
    /// `[B, K, L]` component standard deviations (> 0).
    pub stds: Tensor,
}

impl Mixture {
    /// `(B, K, L)`, checking that the three tensors agree.
    pub fn dims(&self) -> Result<(usize, usize, usize)> {
        let (w, m, s) = (self.weights.shape(), self.means.shape(), self.stds.shape());
        match (w, m) {
            ([_, 0], _) => Err(Error::Shape(
                "a mixture with zero components: the world model must predict at least one".into(),
            )),
            ([b, k], [b2, k2, l]) if b == b2 && k == k2 && s == m => Ok((*b, *k, *l)),
            _ => Err(Error::Shape(format!(
                "mixture weights {w:?}, means {m:?}, stds {s:?}: expected [B,K], [B,K,L], [B,K,L]"
            ))),
        }
    }

    /// Draws one latent per batch row: a component by weight, then a Gaussian draw whose
    /// standard deviation is scaled by `sqrt(temperature)`. Component weights are
    /// sharpened or flattened by `temperature` as in World Models (`w^(1/τ)`, renormalised).
    pub fn sample(&self, rng: &mut impl Rng, temperature: f32) -> Result<Tensor> {
        let (b, k, l) = self.dims()?;
        let w = self.weights.view().expect_f32("mixture weights")?;
        let mu = self.means.view().expect_f32("mixture means")?;
        let sd = self.stds.view().expect_f32("mixture stds")?;
        let tau = temperature.max(1e-6) as f64;
        let mut out = Vec::with_capacity(b * l);
        for r in 0..b {
            let row: Vec<f64> = w[r * k..(r + 1) * k]
                .iter()
                .map(|&x| (x as f64).powf(1.0 / tau))
                .collect();
            let total: f64 = row.iter().sum();
            let mut u = rng.random::<f64>() * total;
            let mut c = k - 1;
            for (j, x) in row.iter().enumerate() {
                if u < *x {
                    c = j;
                    break;
                }
                u -= x;
            }
            let base = (r * k + c) * l;
            for d in 0..l {
                let eps = standard_normal(rng) as f32;
                out.push(mu[base + d] + sd[base + d] * tau.sqrt() as f32 * eps);
            }
        }
        Tensor::from_f32(&[b, l], out)
    }

    /// [`Mixture::sample`] with a fresh ChaCha8 generator seeded by `seed`.
    pub fn sample_seeded(&self, seed: u64, temperature: f32) -> Result<Tensor> {
        self.sample(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed), temperature)
    }

    /// `[B, L]`: the mixture mean, `sum_k w_k mu_k`.
    pub fn mean(&self) -> Result<Tensor> {
        let (b, k, l) = self.dims()?;
        let w = self.weights.view().expect_f32("mixture weights")?;
        let mu = self.means.view().expect_f32("mixture means")?;
        let mut out = vec![0.0f32; b * l];
        for r in 0..b {
            for c in 0..k {
                for d in 0..l {
                    out[r * l + d] += w[r * k + c] * mu[(r * k + c) * l + d];
                }
            }
        }
        Tensor::from_f32(&[b, l], out)
    }

    /// `[B]`: `log p(z)` of one `[B, L]` batch of latents, by log-sum-exp over components.
    pub fn log_prob(&self, z: TensorView<'_>) -> Result<Vec<f64>> {
        let (b, k, l) = self.dims()?;
        if z.shape() != [b, l] {
            return Err(Error::Shape(format!(
                "latents {:?}, mixture wants [{b}, {l}]",
                z.shape()
            )));
        }
        let z = z.expect_f32("latents")?;
        let w = self.weights.view().expect_f32("mixture weights")?;
        let mu = self.means.view().expect_f32("mixture means")?;
        let sd = self.stds.view().expect_f32("mixture stds")?;
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        Ok((0..b)
            .map(|r| {
                let terms: Vec<f64> = (0..k)
                    .map(|c| {
                        let base = (r * k + c) * l;
                        let mut lp = (w[r * k + c] as f64).ln();
                        for d in 0..l {
                            let s = sd[base + d] as f64;
                            let x = (z[r * l + d] as f64 - mu[base + d] as f64) / s;
                            lp += -0.5 * x * x - s.ln() - half_log_2pi;
                        }
                        lp
                    })
                    .collect();
                let m = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                m + terms.iter().map(|t| (t - m).exp()).sum::<f64>().ln()
            })
            .collect())
    }
}

/// One step of the dynamics for a batch of `B`.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// `[B, S]` the recurrent state after this step.
    pub state: Tensor,
    /// The distribution of the next latent.
    pub mixture: Mixture,
    /// `[B]` predicted reward of this step.
    pub reward: Vec<f32>,
    /// `[B]` predicted probability that the episode ends after this step.
    pub done: Vec<f32>,
}

/// Context a world model is created in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldModelContext {
    /// Space of the env's observations.
    pub observation_space: Space,
    /// Space of the env's actions.
    pub action_space: Space,
    /// Seed for weight initialisation.
    #[serde(default)]
    pub seed: u64,
}

/// A learned model of an env.
pub trait WorldModel: Send {
    /// Shapes.
    fn spec(&self) -> WorldModelSpec;

    /// `[B, O...]` observations to `[B, L]` latents (the posterior mean: deterministic).
    fn encode(&mut self, obs: TensorView<'_>) -> Result<Tensor>;

    /// `[B, L]` latents to `[B, O...]` observations.
    fn decode(&mut self, z: TensorView<'_>) -> Result<Tensor>;

    /// `[B, S]` the state at the start of an episode.
    fn initial_state(&mut self, batch: usize) -> Result<Tensor>;

    /// One step: from `state` (`[B, S]`), the current latent `z` (`[B, L]`) and the action
    /// taken (`[B, A...]`), the next state and the distribution of the next latent, the
    /// reward and the done probability.
    fn predict(&mut self, state: TensorView<'_>, z: TensorView<'_>, action: TensorView<'_>) -> Result<Prediction>;

    /// `[B, F]` the policy's input at a time step, from the current latent and the state
    /// that summarises the episode so far. Each model documents what the features are.
    fn features(&mut self, z: TensorView<'_>, state: TensorView<'_>) -> Result<Tensor>;

    /// Draws next latents from a prediction with `temperature`, seeded by `seed`.
    fn sample(&mut self, prediction: &Prediction, temperature: f32, seed: u64) -> Result<Tensor> {
        prediction.mixture.sample_seeded(seed, temperature)
    }

    /// One round of training on sequences (names and shapes in [`crate::batch::sequences`];
    /// the optional `phase` selects the part to update).
    fn train(&mut self, batch: &TensorDict) -> Result<Metrics>;

    /// The losses `train` would report on `batch`, without updating anything (held-out
    /// evaluation). Metrics use the same names as `train`'s.
    fn evaluate(&mut self, batch: &TensorDict) -> Result<Metrics> {
        let _ = batch;
        Err(Error::Unsupported(
            "this world model does not evaluate held-out data".into(),
        ))
    }

    /// Saves weights and optimiser state atomically (temporary file, then rename).
    fn save(&self, path: &Path) -> Result<()>;

    /// Loads what [`WorldModel::save`] wrote; a wrong-shaped or corrupt file is an error that
    /// leaves the model unchanged.
    fn load(&mut self, path: &Path) -> Result<()>;

    /// Writes what acting needs (encoding and the recurrent step, no optimiser) as a
    /// weights-only safetensors file whose metadata header says how to use it, as
    /// [`crate::Policy::export`]. The default says the model cannot be exported.
    fn export(&self, path: &Path) -> Result<()> {
        let _ = path;
        Err(crate::Error::Unsupported(
            "this world model cannot be exported (it does not implement WorldModel::export)".into(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_component() -> Mixture {
        Mixture {
            weights: Tensor::from_f32(&[1, 2], vec![0.25, 0.75]).unwrap(),
            means: Tensor::from_f32(&[1, 2, 1], vec![-1.0, 2.0]).unwrap(),
            stds: Tensor::from_f32(&[1, 2, 1], vec![0.5, 1.0]).unwrap(),
        }
    }

    #[test]
    fn log_prob_matches_closed_form() {
        let m = two_component();
        let z = Tensor::from_f32(&[1, 1], vec![0.3]).unwrap();
        let pdf = |x: f64, mu: f64, s: f64| {
            (-(x - mu).powi(2) / (2.0 * s * s)).exp() / (s * (2.0 * std::f64::consts::PI).sqrt())
        };
        let expected = (0.25 * pdf(0.3, -1.0, 0.5) + 0.75 * pdf(0.3, 2.0, 1.0)).ln();
        let got = m.log_prob(z.view()).unwrap()[0];
        assert!((got - expected).abs() < 1e-6, "{got} vs {expected}");
    }

    #[test]
    fn mean_and_seeded_sampling() {
        let m = two_component();
        assert!((m.mean().unwrap().as_f32().unwrap()[0] - 1.25).abs() < 1e-6);
        let a = m.sample_seeded(7, 1.0).unwrap();
        assert!(a.bitwise_eq(&m.sample_seeded(7, 1.0).unwrap()));
        // The empirical mean of many draws approaches the mixture mean.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let n = 20000;
        let s: f32 = (0..n)
            .map(|_| m.sample(&mut rng, 1.0).unwrap().as_f32().unwrap()[0])
            .sum();
        assert!((s / n as f32 - 1.25).abs() < 0.05, "{}", s / n as f32);
    }

    #[test]
    fn dims_reject_inconsistent_shapes() {
        let mut m = two_component();
        m.stds = Tensor::from_f32(&[1, 1, 2], vec![1.0, 1.0]).unwrap();
        assert!(m.dims().is_err());
    }

    /// A mixture of zero components is an error (sampling one chose component `0 - 1`).
    #[test]
    fn zero_components_are_refused() {
        let empty = Mixture {
            weights: Tensor::from_f32(&[1, 0], vec![]).unwrap(),
            means: Tensor::from_f32(&[1, 0, 1], vec![]).unwrap(),
            stds: Tensor::from_f32(&[1, 0, 1], vec![]).unwrap(),
        };
        let e = empty.sample_seeded(1, 1.0).unwrap_err();
        assert!(e.to_string().contains("zero components"), "{e}");
        assert!(
            empty.mean().is_err()
                && empty
                    .log_prob(Tensor::zeros(crate::DType::F32, &[1, 1]).view())
                    .is_err()
        );
    }
}

//! Action distributions: the policy head for each kind of action space.
//!
//! - **Box** (f32): a diagonal Gaussian with a learned, state-independent log standard
//!   deviation. Every bounded element is **squashed** into its bounds, `a = c + s tanh(u)`
//!   (`c` the centre, `s` the half-width), and its log-probability includes the change of
//!   variables, `log N(u; mu, sigma) - log s - log(1 - tanh(u)^2)`, so it is the density of
//!   the action the env actually receives (clipping instead would make the stored
//!   log-probability that of an action never taken). Unbounded elements are not squashed.
//!   The entropy bonus uses the entropy of the Gaussian before squashing (the squashed
//!   one has no closed form). Deterministic actions are `c + s tanh(mu)`.
//! - **Box** with `box_head = "beta"`: one Beta distribution per element, scaled to its
//!   bounds, `a = lo + (hi - lo) x` with `x ~ Beta(alpha, beta)`; the actor gives both
//!   concentrations, `1 + softplus(.)` (so each is at least 1 and the density has no poles).
//!   The log-probability is that of `a` (the Beta's, less `log(hi - lo)`), the entropy the
//!   scaled Beta's, in closed form. Deterministic actions are the mean, `lo + (hi - lo)
//!   alpha / (alpha + beta)`. Samples are `G_a / (G_a + G_b)` of two Gamma draws
//!   (Marsaglia and Tsang) from the seeded generator.
//! - **Discrete** and **MultiDiscrete**: one categorical per element, over logits;
//!   log-probabilities and entropies add up over elements. Deterministic actions are the argmax.
//!
//! Log-probabilities are computed by one function in `act` and in `learn`, from the action
//! as stored, so the first PPO ratio of every update is exactly 1 up to rounding.

use crate::config::BoxHead;
use crate::net::{ce, sum_last, to_vec};
use candle_core::{D, Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use wm_core::space::standard_normal;
use wm_core::{DType, Error, Result, Space, TensorView};

/// How close to the bounds a squashed action's `tanh` (or a Beta action's fraction) may get
/// when it is inverted.
const EDGE: f32 = 1e-6;

/// A Beta concentration from the actor's raw output: `1 + softplus(raw)`, as `softplus`
/// below computes it.
pub fn concentration(raw: f32) -> f32 {
    1.0 + raw.max(0.0) + (-raw.abs()).exp().ln_1p()
}

/// `log(1 + exp(x))` elementwise without overflow: `max(x, 0) + log(1 + exp(-|x|))`.
fn softplus(x: &Tensor) -> Result<Tensor> {
    let tail = x
        .abs()
        .map_err(ce)?
        .neg()
        .map_err(ce)?
        .exp()
        .map_err(ce)?
        .affine(1.0, 1.0)
        .map_err(ce)?
        .log()
        .map_err(ce)?;
    (x.relu().map_err(ce)? + tail).map_err(ce)
}

/// The terms of the shifted series below: `x (x + 1) ... (x + SHIFT - 1)` moves the argument
/// to `y = x + SHIFT >= SHIFT + 1`, where the asymptotic series is accurate to f32 precision.
const SHIFT: usize = 4;

/// `ln Gamma(x)` elementwise for `x >= 1`, differentiable: Stirling's series at `x + 4`
/// (terms to `1 / (1260 y^5)`; error under 1e-8) less `ln(x (x + 1) (x + 2) (x + 3))`.
pub(crate) fn ln_gamma(x: &Tensor) -> Result<Tensor> {
    let y = x.affine(1.0, SHIFT as f64).map_err(ce)?;
    let inv = y.recip().map_err(ce)?;
    let inv2 = inv.sqr().map_err(ce)?;
    // 1/(12 y) - 1/(360 y^3) + 1/(1260 y^5) = inv (1/12 + inv2 (-1/360 + inv2 / 1260)).
    let series = inv2
        .affine(1.0 / 1260.0, -1.0 / 360.0)
        .map_err(ce)?
        .mul(&inv2)
        .map_err(ce)?
        .affine(1.0, 1.0 / 12.0)
        .map_err(ce)?
        .mul(&inv)
        .map_err(ce)?;
    let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let stirling = (y
        .affine(1.0, -0.5)
        .map_err(ce)?
        .mul(&y.log().map_err(ce)?)
        .map_err(ce)?
        - y.affine(1.0, -half_ln_2pi).map_err(ce)?)
    .map_err(ce)?;
    let mut prod = x.clone();
    for k in 1..SHIFT {
        prod = prod.mul(&x.affine(1.0, k as f64).map_err(ce)?).map_err(ce)?;
    }
    ((stirling + series).map_err(ce)? - prod.log().map_err(ce)?).map_err(ce)
}

/// The digamma function elementwise for `x >= 1`: its asymptotic series at `x + 4` (terms to
/// `1 / (252 y^6)`; error under 1e-8) less `sum 1 / (x + k)` for `k < 4`.
pub(crate) fn digamma(x: &Tensor) -> Result<Tensor> {
    let y = x.affine(1.0, SHIFT as f64).map_err(ce)?;
    let inv = y.recip().map_err(ce)?;
    let inv2 = inv.sqr().map_err(ce)?;
    // -1/(2y) - inv2 (1/12 - inv2 (1/120 - inv2 / 252)).
    let series = inv2
        .affine(-1.0 / 252.0, 1.0 / 120.0)
        .map_err(ce)?
        .mul(&inv2)
        .map_err(ce)?
        .affine(-1.0, 1.0 / 12.0)
        .map_err(ce)?
        .mul(&inv2)
        .map_err(ce)?
        .neg()
        .map_err(ce)?;
    let mut out = ((y.log().map_err(ce)? - inv.affine(0.5, 0.0).map_err(ce)?).map_err(ce)? + series).map_err(ce)?;
    for k in 0..SHIFT {
        out = (out - x.affine(1.0, k as f64).map_err(ce)?.recip().map_err(ce)?).map_err(ce)?;
    }
    Ok(out)
}

/// A draw of `Gamma(shape, 1)` for `shape >= 1` (Marsaglia and Tsang's method), from `rng`.
pub fn gamma_sample(rng: &mut ChaCha8Rng, shape: f64) -> f64 {
    let d = shape - 1.0 / 3.0;
    let c = 1.0 / (9.0 * d).sqrt();
    loop {
        let z = standard_normal(rng);
        let v = 1.0 + c * z;
        if v <= 0.0 {
            continue;
        }
        let v = v * v * v;
        let u: f64 = rng.random();
        if u < 1.0 - 0.0331 * z.powi(4) || u.ln() < 0.5 * z * z + d * (1.0 - v + v.ln()) {
            return d * v;
        }
    }
}

/// The action head for one action space.
#[derive(Clone, Debug, PartialEq)]
pub enum Head {
    /// A diagonal Gaussian over the elements of a Box.
    Gaussian {
        /// Shape of one action.
        shape: Vec<usize>,
        /// Per element: `(centre, half-width)` of a bounded element, `None` if unbounded.
        squash: Vec<Option<(f32, f32)>>,
    },
    /// A scaled Beta over each element of a bounded Box.
    Beta {
        /// Shape of one action.
        shape: Vec<usize>,
        /// Per element: `(low, width)` of its bounds.
        bounds: Vec<(f32, f32)>,
    },
    /// One categorical per element.
    Categorical {
        /// Number of choices of each element.
        sizes: Vec<usize>,
        /// Value of the first choice of each element (`Discrete`'s `start`).
        starts: Vec<i64>,
        /// Shape of one action (`[]` for Discrete, `[k]` for MultiDiscrete).
        shape: Vec<usize>,
    },
}

/// What `learn` compares the policy against, recovered from stored actions.
pub enum Targets {
    /// Pre-squash values `u` (`[B, A]`) and the per-row log-Jacobian of the squashing.
    Gaussian {
        /// `[B, A]`.
        u: Tensor,
        /// `[B]` `sum log(s (1 - y^2))` over squashed elements.
        log_jacobian: Tensor,
    },
    /// The actions as fractions `x` of their bounds (`[B, A]`, kept `1e-6` inside (0, 1))
    /// and the constant `sum log(hi - lo)` of the scaling.
    Beta {
        /// `[B, A]`.
        x: Tensor,
        /// `sum log(hi - lo)` over elements.
        log_width: f64,
    },
    /// `[B, 1]` u32 choice indices of each element.
    Categorical(Vec<Tensor>),
}

impl Head {
    /// The head for `space` (a Box's as `box_head` says), or an error naming what is not
    /// supported.
    pub fn new(space: &Space, box_head: BoxHead) -> Result<Head> {
        match space {
            Space::Box(b) if b.dtype == DType::F32 && box_head == BoxHead::Beta => {
                let n: usize = b.shape.iter().product();
                let bounds = (0..n)
                    .map(|i| {
                        let (lo, hi) = (b.low.at(i), b.high.at(i));
                        if lo.is_finite() && hi.is_finite() && hi > lo {
                            Ok((lo as f32, (hi - lo) as f32))
                        } else {
                            Err(Error::config(
                                "box_head",
                                format!(
                                    "\"beta\" needs bounded actions, but element {i} of the action space \
                                     is [{lo}, {hi}]; use \"squashed_gaussian\""
                                ),
                            ))
                        }
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(Head::Beta {
                    shape: b.shape.clone(),
                    bounds,
                })
            }
            Space::Box(b) if b.dtype == DType::F32 => {
                let n: usize = b.shape.iter().product();
                let squash = (0..n)
                    .map(|i| {
                        let (lo, hi) = (b.low.at(i), b.high.at(i));
                        (lo.is_finite() && hi.is_finite() && hi > lo)
                            .then(|| (((lo + hi) / 2.0) as f32, ((hi - lo) / 2.0) as f32))
                    })
                    .collect();
                Ok(Head::Gaussian {
                    shape: b.shape.clone(),
                    squash,
                })
            }
            Space::Box(b) => Err(Error::Unsupported(format!(
                "PPO acts in f32 boxes, Discrete and MultiDiscrete spaces; this action space is a {} box",
                b.dtype.name()
            ))),
            Space::Discrete { n, start } => Ok(Head::Categorical {
                sizes: vec![*n as usize],
                starts: vec![*start],
                shape: vec![],
            }),
            Space::MultiDiscrete { nvec } => Ok(Head::Categorical {
                sizes: nvec.iter().map(|&k| k as usize).collect(),
                starts: vec![0; nvec.len()],
                shape: vec![nvec.len()],
            }),
        }
    }

    /// Width of the actor's output: the means of a Gaussian, the logits of the categoricals.
    pub fn param_dim(&self) -> usize {
        match self {
            Head::Gaussian { squash, .. } => squash.len(),
            Head::Beta { bounds, .. } => 2 * bounds.len(),
            Head::Categorical { sizes, .. } => sizes.iter().sum(),
        }
    }

    /// The actor's output bias that makes `mean` (one value per element, in the action
    /// space's units) the first policy's deterministic action: `atanh` of each squashed
    /// element's value scaled into `(-1, 1)` (kept within +-0.95), the value itself for an
    /// unbounded one. Only the squashed Gaussian head has one; the error names `init_action`.
    pub fn initial_bias(&self, mean: &[f64]) -> Result<Vec<f32>> {
        let Head::Gaussian { squash, .. } = self else {
            return Err(Error::config(
                "init_action",
                "sets the mean of the squashed Gaussian head of a Box action space; \
                 this policy has a Beta or a categorical head (leave init_action empty)",
            ));
        };
        if mean.len() != squash.len() {
            return Err(Error::config(
                "init_action",
                format!(
                    "has {} values but the action space has {} elements",
                    mean.len(),
                    squash.len()
                ),
            ));
        }
        Ok(mean
            .iter()
            .zip(squash)
            .map(|(&m, sq)| match sq {
                Some((c, s)) => ((m as f32 - c) / s).clamp(-0.95, 0.95).atanh(),
                None => m as f32,
            })
            .collect())
    }

    /// Number of elements with a learned log standard deviation (0 for categoricals).
    pub fn std_dim(&self) -> usize {
        match self {
            Head::Gaussian { squash, .. } => squash.len(),
            Head::Beta { .. } | Head::Categorical { .. } => 0,
        }
    }

    /// Draws (or, with `rng = None`, picks the most likely) actions for `B` rows of actor
    /// outputs `out` (`[B * param_dim]`), returning the action tensor `[B, ...shape]`.
    pub fn choose(
        &self,
        out: &[f32],
        log_std: &[f32],
        b: usize,
        mut rng: Option<&mut ChaCha8Rng>,
    ) -> Result<wm_core::Tensor> {
        let p = self.param_dim();
        match self {
            Head::Gaussian { shape, squash } => {
                let mut acts = Vec::with_capacity(b * p);
                for r in 0..b {
                    for (j, sq) in squash.iter().enumerate() {
                        let mu = out[r * p + j];
                        let u = match rng.as_deref_mut() {
                            Some(g) => mu + log_std[j].exp() * standard_normal(g) as f32,
                            None => mu,
                        };
                        acts.push(match sq {
                            Some((c, s)) => (c + s * u.tanh()).clamp(c - s, c + s),
                            None => u,
                        });
                    }
                }
                let mut full = vec![b];
                full.extend(shape);
                wm_core::Tensor::from_f32(&full, acts)
            }
            Head::Beta { shape, bounds } => {
                let n = bounds.len();
                let mut acts = Vec::with_capacity(b * n);
                for r in 0..b {
                    for (j, &(lo, w)) in bounds.iter().enumerate() {
                        let alpha = concentration(out[r * p + j]);
                        let beta = concentration(out[r * p + n + j]);
                        let x = match rng.as_deref_mut() {
                            Some(g) => {
                                let ga = gamma_sample(g, alpha as f64);
                                let gb = gamma_sample(g, beta as f64);
                                (ga / (ga + gb)) as f32
                            }
                            None => alpha / (alpha + beta),
                        };
                        acts.push((lo + w * x).clamp(lo, lo + w));
                    }
                }
                let mut full = vec![b];
                full.extend(shape);
                wm_core::Tensor::from_f32(&full, acts)
            }
            Head::Categorical { sizes, starts, shape } => {
                let mut acts = Vec::with_capacity(b * sizes.len());
                for r in 0..b {
                    let mut off = r * p;
                    for (k, &n) in sizes.iter().enumerate() {
                        let logits = &out[off..off + n];
                        let best = logits.iter().enumerate().fold((0, f32::NEG_INFINITY), |acc, (i, &x)| {
                            if x > acc.1 { (i, x) } else { acc }
                        });
                        let choice = match rng.as_deref_mut() {
                            None => best.0,
                            Some(g) => {
                                let w: Vec<f64> = logits.iter().map(|&x| ((x - best.1) as f64).exp()).collect();
                                let mut u = g.random::<f64>() * w.iter().sum::<f64>();
                                let mut pick = n - 1;
                                for (i, wi) in w.iter().enumerate() {
                                    if u < *wi {
                                        pick = i;
                                        break;
                                    }
                                    u -= wi;
                                }
                                pick
                            }
                        };
                        acts.push(starts[k] + choice as i64);
                        off += n;
                    }
                }
                let mut full = vec![b];
                full.extend(shape);
                wm_core::Tensor::from_i64(&full, acts)
            }
        }
    }

    /// The targets of the stored actions `actions` (`[B', ...]`) at `rows`.
    pub fn targets(&self, actions: &TensorView<'_>, rows: &[usize]) -> Result<Targets> {
        let dev = &Device::Cpu;
        match self {
            Head::Gaussian { squash, .. } => {
                let a = actions.expect_f32("actions")?;
                let p = squash.len();
                let mut u = Vec::with_capacity(rows.len() * p);
                let mut jac = Vec::with_capacity(rows.len());
                for &r in rows {
                    let mut lj = 0.0f32;
                    for (j, sq) in squash.iter().enumerate() {
                        let x = a[r * p + j];
                        match sq {
                            Some((c, s)) => {
                                let y = ((x - c) / s).clamp(-1.0 + EDGE, 1.0 - EDGE);
                                u.push(0.5 * ((1.0 + y) / (1.0 - y)).ln());
                                lj += s.ln() + (1.0 - y * y).ln();
                            }
                            None => u.push(x),
                        }
                    }
                    jac.push(lj);
                }
                Ok(Targets::Gaussian {
                    u: Tensor::from_vec(u, (rows.len(), p), dev).map_err(ce)?,
                    log_jacobian: Tensor::from_vec(jac, rows.len(), dev).map_err(ce)?,
                })
            }
            Head::Beta { bounds, .. } => {
                let a = actions.expect_f32("actions")?;
                let n = bounds.len();
                let mut x = Vec::with_capacity(rows.len() * n);
                for &r in rows {
                    for (j, &(lo, w)) in bounds.iter().enumerate() {
                        x.push(((a[r * n + j] - lo) / w).clamp(EDGE, 1.0 - EDGE));
                    }
                }
                Ok(Targets::Beta {
                    x: Tensor::from_vec(x, (rows.len(), n), dev).map_err(ce)?,
                    log_width: bounds.iter().map(|&(_, w)| (w as f64).ln()).sum(),
                })
            }
            Head::Categorical { sizes, starts, .. } => {
                let a = actions
                    .as_i64()
                    .ok_or_else(|| Error::Shape("discrete actions must be i64".into()))?;
                let k = sizes.len();
                let mut per = Vec::with_capacity(k);
                for (e, (&n, &st)) in sizes.iter().zip(starts).enumerate() {
                    let mut idx = Vec::with_capacity(rows.len());
                    for &r in rows {
                        let c = a[r * k + e] - st;
                        if c < 0 || c >= n as i64 {
                            return Err(Error::InvalidValue(format!(
                                "action {} is outside the action space (element {e} has {n} choices from {st})",
                                a[r * k + e]
                            )));
                        }
                        idx.push(c as u32);
                    }
                    per.push(Tensor::from_vec(idx, (rows.len(), 1), dev).map_err(ce)?);
                }
                Ok(Targets::Categorical(per))
            }
        }
    }

    /// `[B]` log-probabilities of `targets` and `[B]` entropies under actor outputs `out`
    /// (`[B, param_dim]`) and, for a Gaussian, `log_std` (`[A]`); differentiable.
    pub fn log_prob_entropy(
        &self,
        out: &Tensor,
        log_std: Option<&Tensor>,
        targets: &Targets,
    ) -> Result<(Tensor, Tensor)> {
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        match (self, targets) {
            (Head::Gaussian { .. }, Targets::Gaussian { u, log_jacobian }) => {
                let ls = log_std.ok_or_else(|| Error::other("a Gaussian head needs a log-std"))?;
                let ls = ls.unsqueeze(0).map_err(ce)?;
                let z = u
                    .sub(out)
                    .map_err(ce)?
                    .broadcast_div(&ls.exp().map_err(ce)?)
                    .map_err(ce)?;
                let per = z
                    .sqr()
                    .map_err(ce)?
                    .affine(-0.5, -half_log_2pi)
                    .map_err(ce)?
                    .broadcast_sub(&ls)
                    .map_err(ce)?;
                let logp = sum_last(&per)?.sub(log_jacobian).map_err(ce)?;
                let ent_one = ls.affine(1.0, 0.5 + half_log_2pi).map_err(ce)?.sum_all().map_err(ce)?;
                let ent = ent_one.broadcast_as(logp.shape()).map_err(ce)?;
                Ok((logp, ent))
            }
            (Head::Beta { bounds, .. }, Targets::Beta { x, log_width }) => {
                let n = bounds.len();
                let alpha = softplus(&out.narrow(1, 0, n).map_err(ce)?)?
                    .affine(1.0, 1.0)
                    .map_err(ce)?;
                let beta = softplus(&out.narrow(1, n, n).map_err(ce)?)?
                    .affine(1.0, 1.0)
                    .map_err(ce)?;
                let sum = (&alpha + &beta).map_err(ce)?;
                let ln_b = ((ln_gamma(&alpha)? + ln_gamma(&beta)?).map_err(ce)? - ln_gamma(&sum)?).map_err(ce)?;
                let one_minus_x = x.affine(-1.0, 1.0).map_err(ce)?;
                let am1 = alpha.affine(1.0, -1.0).map_err(ce)?;
                let bm1 = beta.affine(1.0, -1.0).map_err(ce)?;
                let per = ((am1.mul(&x.log().map_err(ce)?).map_err(ce)?
                    + bm1.mul(&one_minus_x.log().map_err(ce)?).map_err(ce)?)
                .map_err(ce)?
                    - &ln_b)
                    .map_err(ce)?;
                let logp = sum_last(&per)?.affine(1.0, -log_width).map_err(ce)?;
                let ent_per = (((&ln_b - am1.mul(&digamma(&alpha)?).map_err(ce)?).map_err(ce)?
                    - bm1.mul(&digamma(&beta)?).map_err(ce)?)
                .map_err(ce)?
                    + sum.affine(1.0, -2.0).map_err(ce)?.mul(&digamma(&sum)?).map_err(ce)?)
                .map_err(ce)?;
                let ent = sum_last(&ent_per)?.affine(1.0, *log_width).map_err(ce)?;
                Ok((logp, ent))
            }
            (Head::Categorical { sizes, .. }, Targets::Categorical(idx)) => {
                let mut off = 0;
                let mut logp: Option<Tensor> = None;
                let mut ent: Option<Tensor> = None;
                for (n, ix) in sizes.iter().zip(idx) {
                    let logits = out.narrow(1, off, *n).map_err(ce)?;
                    let lsm = candle_nn::ops::log_softmax(&logits, D::Minus1).map_err(ce)?;
                    let lp = lsm.gather(ix, 1).map_err(ce)?.squeeze(1).map_err(ce)?;
                    let e = sum_last(&(lsm.exp().map_err(ce)? * &lsm).map_err(ce)?)?
                        .neg()
                        .map_err(ce)?;
                    logp = Some(match logp {
                        None => lp,
                        Some(x) => (x + lp).map_err(ce)?,
                    });
                    ent = Some(match ent {
                        None => e,
                        Some(x) => (x + e).map_err(ce)?,
                    });
                    off += n;
                }
                Ok((logp.expect("at least one element"), ent.expect("at least one element")))
            }
            _ => Err(Error::other("action targets do not match the head")),
        }
    }

    /// Log-probabilities of `actions` (all rows) as plain values.
    pub fn log_probs(&self, out: &Tensor, log_std: Option<&Tensor>, actions: &TensorView<'_>) -> Result<Vec<f32>> {
        let b = actions.shape().first().copied().unwrap_or(0);
        let rows: Vec<usize> = (0..b).collect();
        let t = self.targets(actions, &rows)?;
        to_vec(&self.log_prob_entropy(out, log_std, &t)?.0)
    }
}

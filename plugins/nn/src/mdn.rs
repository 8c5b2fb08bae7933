//! The negative log-likelihood of a diagonal Gaussian mixture (a mixture-density network's
//! loss) as one op, forward and backward, instead of a dozen small tensor ops each way.
//!
//! Per row `n`, with `K` components over `L` dimensions, the parameters are the logits `a_k`,
//! the means `mu_kd` and the raw log standard deviations `s_kd` (clamped to `[lo, hi]`:
//! `ls = clamp(s)`, `sigma = e^ls`), and the target is `z_d`. With `x_kd = (z_d - mu_kd) /
//! sigma_kd`, `t_k = log softmax(a)_k + sum_d (-x_kd^2 / 2 - ls_kd - log(2 pi) / 2)` and the
//! responsibilities `w = softmax(t)`, the loss is `-logsumexp_k t_k` and its gradients are
//! `d/da_k = pi_k - w_k`, `d/dmu_kd = -w_k x_kd / sigma_kd`, `d/ds_kd = -w_k (x_kd^2 - 1)`
//! inside the clamp (0 outside), `d/dz_d = sum_k w_k x_kd / sigma_kd`.

use crate::ops::slice;
use crate::simd::exp;
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor, bail};

/// `0.5 * ln(2 pi)`.
const HALF_LOG_2PI: f32 = 0.918_938_5;

/// The op: `(params [N, K + 2KL], z [N, L])` to the per-row loss `[N]`.
pub(crate) struct MixtureNll {
    pub k: usize,
    pub lo: f32,
    pub hi: f32,
}

/// `e^x`, but exactly 0 below -30 (`e^-30` is 1e-13, nothing next to the responsibilities
/// that matter, which add up to 1). Smaller responsibilities times a gradient are subnormal
/// numbers, which cost the CPU a hundred times more in this op and in every later GEMM: an
/// LSTM epoch took 3 s instead of 0.4 s once a few targets fell far from every component,
/// and 0.36 s instead of 0.29 s with the cut at -80.
#[inline(always)]
fn exp0(x: f32) -> f32 {
    if x < -30.0 { 0.0 } else { exp(x) }
}

/// Gradients smaller than this leave the op as 0: no subnormal number reaches the GEMMs after
/// it (a tiny distance `x` can still make one).
const FLUSH: f32 = 1e-30;

/// `max + ln sum exp(v - max)` of `v`.
fn log_sum_exp(v: &[f32]) -> f32 {
    let m = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !m.is_finite() {
        return m;
    }
    m + v.iter().map(|&x| exp0(x - m)).sum::<f32>().ln()
}

impl MixtureNll {
    /// `(N, L)` of a call, checked.
    fn dims(&self, p: &Shape, z: &Shape) -> Result<(usize, usize)> {
        let (n, w) = p.dims2()?;
        let (nz, l) = z.dims2()?;
        if n != nz || self.k == 0 || w != self.k * (1 + 2 * l) {
            bail!(
                "mixture_nll: parameters {p:?} and targets {z:?} do not fit {} components (expected [N, K + 2KL] and [N, L])",
                self.k
            )
        }
        Ok((n, l))
    }

    /// One row: writes `t_k` into `t` and returns the loss.
    fn row(&self, p: &[f32], z: &[f32], t: &mut [f32]) -> f32 {
        let (k, l) = (self.k, z.len());
        let (a, rest) = p.split_at(k);
        let (mu, s) = rest.split_at(k * l);
        let lse_a = log_sum_exp(a);
        for j in 0..k {
            let (mu, s) = (&mu[j * l..][..l], &s[j * l..][..l]);
            let mut c = 0f32;
            for d in 0..l {
                let ls = s[d].clamp(self.lo, self.hi);
                let x = (z[d] - mu[d]) * exp(-ls);
                c += -0.5 * x * x - ls;
            }
            t[j] = c - l as f32 * HALF_LOG_2PI + a[j] - lse_a;
        }
        -log_sum_exp(t)
    }
}

impl CustomOp2 for MixtureNll {
    fn name(&self) -> &'static str {
        "wm-nn-mixture-nll"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, l) = self.dims(l1.shape(), l2.shape())?;
        let (p, z) = (slice(s1, l1, "mixture_nll")?, slice(s2, l2, "mixture_nll")?);
        let w = self.k * (1 + 2 * l);
        let mut t = vec![0f32; self.k];
        let out = (0..n)
            .map(|i| self.row(&p[i * w..][..w], &z[i * l..][..l], &mut t))
            .collect();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }

    fn bwd(&self, params: &Tensor, z: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, l) = self.dims(params.shape(), z.shape())?;
        let (k, w) = (self.k, self.k * (1 + 2 * l));
        let want_z = z.track_op();
        let op = "mixture_nll";
        let (dp, dz) = crate::ops::with_values(params, op, |p| {
            crate::ops::with_values(z, op, |zv| {
                crate::ops::with_values(g, op, |g| {
                    let mut dp = vec![0f32; n * w];
                    let mut dz = vec![0f32; if want_z { n * l } else { 0 }];
                    let mut t = vec![0f32; k];
                    for i in 0..n {
                        let (p, z, gi) = (&p[i * w..][..w], &zv[i * l..][..l], g[i]);
                        let loss = self.row(p, z, &mut t);
                        // -loss = logsumexp(t): responsibilities w_k = e^(t_k + loss).
                        let (a, rest) = p.split_at(k);
                        let (mu, s) = rest.split_at(k * l);
                        let lse_a = log_sum_exp(a);
                        let drow = &mut dp[i * w..][..w];
                        let (da, drest) = drow.split_at_mut(k);
                        let (dmu, ds) = drest.split_at_mut(k * l);
                        for j in 0..k {
                            let resp = exp0(t[j] + loss);
                            da[j] = gi * (exp0(a[j] - lse_a) - resp);
                            for d in 0..l {
                                let e = j * l + d;
                                let inside = s[e] > self.lo && s[e] < self.hi;
                                let ls = s[e].clamp(self.lo, self.hi);
                                let inv_sigma = exp(-ls);
                                let x = (z[d] - mu[e]) * inv_sigma;
                                dmu[e] = -gi * resp * x * inv_sigma;
                                ds[e] = if inside { -gi * resp * (x * x - 1.0) } else { 0.0 };
                                if want_z {
                                    dz[i * l + d] += gi * resp * x * inv_sigma;
                                }
                            }
                        }
                    }
                    for v in dp.iter_mut().chain(dz.iter_mut()) {
                        if v.abs() < FLUSH {
                            *v = 0.0;
                        }
                    }
                    (dp, dz)
                })
            })
        })???;
        let dp = Tensor::from_vec(dp, params.shape(), params.device())?;
        let dz = if want_z {
            Some(Tensor::from_vec(dz, z.shape(), z.device())?)
        } else {
            None
        };
        Ok((params.track_op().then_some(dp), dz))
    }
}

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
use crate::simd::{dispatch, exp};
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
#[inline(always)]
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

    /// One row: writes `t_k` into `t` and returns the loss and the logits' log-sum-exp.
    fn row(&self, p: &[f32], z: &[f32], t: &mut [f32]) -> (f32, f32) {
        row_fwd(self.k, self.lo, self.hi, p, z, t)
    }

    /// One row's gradients, the loss's scaled by `gi`: into `dp` (the row's `K + 2KL`
    /// parameters) and, when given, added into `dz` (`L`). `t` is scratch of `K` values.
    fn row_grad(&self, p: &[f32], z: &[f32], gi: f32, t: &mut [f32], dp: &mut [f32], dz: Option<&mut [f32]>) {
        row_bwd(self.k, self.lo, self.hi, p, z, gi, t, dp, dz)
    }
}

/// Lanes of the per-component sums: 8 partial sums (one AVX2 register), added at the end.
const LANES: usize = 8;

dispatch! {
    /// [`MixtureNll::row`], compiled per instruction set: the sum over the dimensions runs
    /// in [`LANES`] partial sums so that it vectorises.
    fn row_fwd(k: usize, lo: f32, hi: f32, p: &[f32], z: &[f32], t: &mut [f32]) -> (f32, f32) {
        let l = z.len();
        let (a, rest) = p.split_at(k);
        let (mu, s) = rest.split_at(k * l);
        let lse_a = log_sum_exp(a);
        let term = |z: f32, mu: f32, s: f32| {
            let ls = s.clamp(lo, hi);
            let x = (z - mu) * exp(-ls);
            -0.5 * x * x - ls
        };
        for j in 0..k {
            let (mu, s) = (&mu[j * l..][..l], &s[j * l..][..l]);
            let mut acc = [0f32; LANES];
            let (zc, mc, sc) = (z.chunks_exact(LANES), mu.chunks_exact(LANES), s.chunks_exact(LANES));
            let full = l - zc.remainder().len();
            for ((zc, mc), sc) in zc.zip(mc).zip(sc) {
                let (zc, mc, sc): (&[f32; LANES], &[f32; LANES], &[f32; LANES]) =
                    (zc.try_into().expect("lanes"), mc.try_into().expect("lanes"), sc.try_into().expect("lanes"));
                for q in 0..LANES {
                    acc[q] += term(zc[q], mc[q], sc[q]);
                }
            }
            let mut sum = acc.iter().sum::<f32>();
            for d in full..l {
                sum += term(z[d], mu[d], s[d]);
            }
            t[j] = sum - l as f32 * HALF_LOG_2PI + a[j] - lse_a;
        }
        (-log_sum_exp(t), lse_a)
    }
}

dispatch! {
    /// [`MixtureNll::row_grad`], compiled per instruction set.
    #[allow(clippy::too_many_arguments)]
    fn row_bwd(
        k: usize,
        lo: f32,
        hi: f32,
        p: &[f32],
        z: &[f32],
        gi: f32,
        t: &mut [f32],
        dp: &mut [f32],
        dz: Option<&mut [f32]>,
    ) {
        let l = z.len();
        let (loss, lse_a) = row_fwd(k, lo, hi, p, z, t);
        // -loss = logsumexp(t): responsibilities w_k = e^(t_k + loss).
        let (a, rest) = p.split_at(k);
        let (mu, s) = rest.split_at(k * l);
        let (da, drest) = dp.split_at_mut(k);
        let (dmu, ds) = drest.split_at_mut(k * l);
        let mut dz = dz;
        for j in 0..k {
            let resp = exp0(t[j] + loss);
            da[j] = gi * (exp0(a[j] - lse_a) - resp);
            let (mu, s) = (&mu[j * l..][..l], &s[j * l..][..l]);
            let (dmu, ds) = (&mut dmu[j * l..][..l], &mut ds[j * l..][..l]);
            let gr = gi * resp;
            for d in 0..l {
                let inside = s[d] > lo && s[d] < hi;
                let ls = s[d].clamp(lo, hi);
                let inv_sigma = exp(-ls);
                let x = (z[d] - mu[d]) * inv_sigma;
                dmu[d] = -gr * x * inv_sigma;
                ds[d] = if inside { -gr * (x * x - 1.0) } else { 0.0 };
            }
            if let Some(dz) = dz.as_deref_mut() {
                for d in 0..l {
                    let inv_sigma = exp(-s[d].clamp(lo, hi));
                    dz[d] += gr * (z[d] - mu[d]) * inv_sigma * inv_sigma;
                }
            }
        }
    }
}

/// Sets gradients smaller than [`FLUSH`] to 0.
fn flush(v: &mut [f32]) {
    for v in v {
        if v.abs() < FLUSH {
            *v = 0.0;
        }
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
            .map(|i| self.row(&p[i * w..][..w], &z[i * l..][..l], &mut t).0)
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
                        let dzi = want_z.then(|| &mut dz[i * l..][..l]);
                        let (p, z) = (&p[i * w..][..w], &zv[i * l..][..l]);
                        self.row_grad(p, z, g[i], &mut t, &mut dp[i * w..][..w], dzi);
                    }
                    flush(&mut dp);
                    flush(&mut dz);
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

/// The whole loss of a world model's recurrent head as one op: `(y [N, K + 2KL + 2],
/// targets [N, L + 2])` to `[3]`, the means over the rows of the mixture negative
/// log-likelihood per latent dimension, of the reward's squared error and of the done
/// logit's logistic loss. Per row, `y` holds the mixture's parameters (as [`MixtureNll`]
/// reads them), then the predicted reward and the done logit; the targets are the next
/// latent `z`, then the reward `r` and the done flag `d`. Gradients flow to `y` only.
pub(crate) struct MdnRnnLoss {
    pub mdn: MixtureNll,
}

/// `ln(1 + e^-|x|)`, the smooth part of the logistic loss.
fn softplus_neg_abs(x: f32) -> f32 {
    (-x.abs()).exp().ln_1p()
}

impl MdnRnnLoss {
    /// `(N, L)` of a call, checked.
    fn dims(&self, y: &Shape, targets: &Shape) -> Result<(usize, usize)> {
        let (n, w) = y.dims2()?;
        let (nt, lt) = targets.dims2()?;
        let k = self.mdn.k;
        if n != nt || lt < 2 || k == 0 || w != k * (1 + 2 * (lt - 2)) + 2 {
            bail!(
                "mdn_rnn_loss: head outputs {y:?} and targets {targets:?} do not fit {k} components (expected [N, K + 2KL + 2] and [N, L + 2])"
            )
        }
        Ok((n, lt - 2))
    }
}

impl CustomOp2 for MdnRnnLoss {
    fn name(&self) -> &'static str {
        "wm-nn-mdn-rnn-loss"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, l) = self.dims(l1.shape(), l2.shape())?;
        let (y, tg) = (slice(s1, l1, "mdn_rnn_loss")?, slice(s2, l2, "mdn_rnn_loss")?);
        let (w, wt) = (self.mdn.k * (1 + 2 * l), l + 2);
        let mut t = vec![0f32; self.mdn.k];
        let (mut nll, mut se, mut bce) = (0f64, 0f64, 0f64);
        for i in 0..n {
            let (yi, ti) = (&y[i * (w + 2)..][..w + 2], &tg[i * wt..][..wt]);
            nll += self.mdn.row(&yi[..w], &ti[..l], &mut t).0 as f64;
            let dr = yi[w] - ti[l];
            se += (dr * dr) as f64;
            let (x, d) = (yi[w + 1], ti[l + 1]);
            bce += (x.max(0.0) - x * d + softplus_neg_abs(x)) as f64;
        }
        let nn = n.max(1) as f64;
        let out = vec![(nll / nn / l as f64) as f32, (se / nn) as f32, (bce / nn) as f32];
        Ok((CpuStorage::F32(out), Shape::from(3)))
    }

    fn bwd(&self, y: &Tensor, targets: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, l) = self.dims(y.shape(), targets.shape())?;
        if !y.track_op() {
            return Ok((None, None));
        }
        let (w, wt) = (self.mdn.k * (1 + 2 * l), l + 2);
        let op = "mdn_rnn_loss";
        let dy = crate::ops::with_values(y, op, |yv| {
            crate::ops::with_values(targets, op, |tg| {
                crate::ops::with_values(g, op, |g| {
                    let nn = n.max(1) as f32;
                    let (g_nll, g_se, g_bce) = (g[0] / (nn * l as f32), g[1] / nn, g[2] / nn);
                    let mut dy = vec![0f32; n * (w + 2)];
                    let mut t = vec![0f32; self.mdn.k];
                    for i in 0..n {
                        let (yi, ti) = (&yv[i * (w + 2)..][..w + 2], &tg[i * wt..][..wt]);
                        let di = &mut dy[i * (w + 2)..][..w + 2];
                        self.mdn.row_grad(&yi[..w], &ti[..l], g_nll, &mut t, &mut di[..w], None);
                        di[w] = g_se * 2.0 * (yi[w] - ti[l]);
                        let x = yi[w + 1];
                        di[w + 1] = g_bce * (crate::simd::sigmoid(x) - ti[l + 1]);
                    }
                    flush(&mut dy);
                    dy
                })
            })
        })???;
        Ok((Some(Tensor::from_vec(dy, y.shape(), y.device())?), None))
    }
}

//! AdamW (decoupled weight decay) with global gradient-norm clipping.
//!
//! The fast path updates each parameter and its two moment tensors in place, in one pass over
//! their memory, without allocating: candle's storage is reached through nested in-place ops
//! (the parameter, then `m`, then `v`), so nothing else can observe a half-updated tensor. The
//! candle path is the same arithmetic in tensor ops (new tensors every step).

use crate::Backend;
use crate::ops::with_values;
use crate::par::{run_all, threads};
use crate::simd::dispatch;
use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, InplaceOp1, Layout, Result, Tensor, bail};
use std::cell::RefCell;

/// Hyper-parameters of [`adamw_update`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
    /// Decoupled weight decay (0: plain Adam).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// PyTorch's Adam defaults without weight decay: lr 1e-3, betas (0.9, 0.999), eps 1e-8.
    fn default() -> Self {
        AdamWConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Gives `f` mutable access to a contiguous f32 CPU tensor's values, in place.
struct Mutate<F>(RefCell<Option<F>>);

impl<F: FnOnce(&mut [f32]) -> Result<()>> InplaceOp1 for Mutate<F> {
    fn name(&self) -> &'static str {
        "wm-nn-mutate"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> Result<()> {
        let CpuStorage::F32(v) = s else {
            bail!("wm-nn adamw: needs f32 tensors, got {:?}", s.dtype())
        };
        let Some((a, b)) = l.contiguous_offsets() else {
            bail!("wm-nn adamw: needs contiguous tensors")
        };
        let f = self.0.borrow_mut().take().expect("called once");
        f(&mut v[a..b])
    }
}

/// The address of `t`'s storage (tensors with the same one share memory).
fn storage_id(t: &Tensor) -> Result<usize> {
    let (s, _) = t.storage_and_layout();
    match &*s {
        candle_core::Storage::Cpu(CpuStorage::F32(v)) => Ok(v.as_ptr() as usize),
        _ => bail!("wm-nn adamw: needs f32 CPU tensors"),
    }
}

fn mutate(t: &Tensor, f: impl FnOnce(&mut [f32]) -> Result<()>) -> Result<()> {
    t.inplace_op1(&Mutate(RefCell::new(Some(f))))
}

dispatch! {
    fn sum_sq(v: &[f32]) -> f64 {
        let mut total = 0f64;
        for block in v.chunks(4096) {
            let mut acc = [0f32; 16];
            let mut it = block.chunks_exact(16);
            for c in &mut it {
                for (a, x) in acc.iter_mut().zip(c) {
                    *a += x * x;
                }
            }
            let tail: f32 = it.remainder().iter().map(|x| x * x).sum();
            total += acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64;
        }
        total
    }
}

/// Per-step constants of the update.
#[derive(Clone, Copy)]
struct Consts {
    scale: f32,
    b1: f32,
    b2: f32,
    one_m_b1: f32,
    one_m_b2: f32,
    inv_bc1: f32,
    inv_bc2: f32,
    eps: f32,
    lr: f32,
    wd: f32,
}

dispatch! {
    fn update(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: Option<&[f32]>, k: Consts) {
        let n = p.len();
        let (m, v) = (&mut m[..n], &mut v[..n]);
        match g {
            Some(g) => {
                let g = &g[..n];
                for j in 0..n {
                    let gj = g[j] * k.scale;
                    let mj = m[j] * k.b1 + gj * k.one_m_b1;
                    let vj = v[j] * k.b2 + gj * gj * k.one_m_b2;
                    let step = (mj * k.inv_bc1) / ((vj * k.inv_bc2).sqrt() + k.eps) + k.wd * p[j];
                    p[j] -= step * k.lr;
                    m[j] = mj;
                    v[j] = vj;
                }
            }
            None => {
                for j in 0..n {
                    let mj = m[j] * k.b1;
                    let vj = v[j] * k.b2;
                    let step = (mj * k.inv_bc1) / ((vj * k.inv_bc2).sqrt() + k.eps) + k.wd * p[j];
                    p[j] -= step * k.lr;
                    m[j] = mj;
                    v[j] = vj;
                }
            }
        }
    }
}

/// Splits tensor indices into at most `threads()` groups of similar total size.
fn groups(sizes: &[usize]) -> Vec<Vec<usize>> {
    let total: usize = sizes.iter().sum();
    let n = if total < 1 << 16 {
        1
    } else {
        threads().min(sizes.len()).max(1)
    };
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(sizes[i]));
    let mut out = vec![(0usize, Vec::new()); n];
    for i in order {
        let g = out.iter_mut().min_by_key(|g| g.0).expect("n >= 1");
        g.0 += sizes[i];
        g.1.push(i);
    }
    out.into_iter().map(|g| g.1).filter(|g| !g.is_empty()).collect()
}

/// The global L2 norm of `grads` (missing gradients count as zeros).
pub fn grad_norm(grads: &[Option<&Tensor>], backend: Backend) -> Result<f64> {
    if backend.is_candle() || grads.iter().flatten().any(|g| !crate::fast_ok(g)) {
        let mut sq = 0f64;
        for g in grads.iter().flatten() {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        return Ok(sq.sqrt());
    }
    let present: Vec<&Tensor> = grads.iter().flatten().copied().collect();
    let sizes: Vec<usize> = present.iter().map(|g| g.elem_count()).collect();
    let gs = groups(&sizes);
    let mut sums: Vec<Result<f64>> = gs.iter().map(|_| Ok(0.0)).collect();
    let items: Vec<_> = gs.into_iter().zip(sums.iter_mut()).collect();
    run_all(items, |(idx, out)| {
        let mut s = 0f64;
        for i in idx {
            match with_values(present[i], "grad_norm", sum_sq) {
                Ok(v) => s += v,
                Err(e) => {
                    *out = Err(e);
                    return;
                }
            }
        }
        *out = Ok(s);
    });
    let mut sq = 0f64;
    for s in sums {
        sq += s?;
    }
    Ok(sq.sqrt())
}

/// One AdamW update of `params` (each a variable's tensor, changed in place) from `grads`
/// multiplied by `grad_scale` (the clipping factor; 1 for none), with the moments `m` and
/// `v` (same shapes; replaced by new tensors on the candle path, changed in place on the fast
/// path) and `step` the 1-based index of this update (for the bias corrections). A missing
/// gradient counts as zero. `p -= lr * (m_hat / (sqrt(v_hat) + eps) + weight_decay * p)`.
#[allow(clippy::too_many_arguments)]
pub fn adamw_update(
    params: &[&Tensor],
    grads: &[Option<&Tensor>],
    m: &mut [Tensor],
    v: &mut [Tensor],
    step: u64,
    grad_scale: f64,
    cfg: &AdamWConfig,
    backend: Backend,
) -> Result<()> {
    let n = params.len();
    if grads.len() != n || m.len() != n || v.len() != n {
        bail!(
            "wm-nn adamw: {n} parameters but {} gradients, {} and {} moments",
            grads.len(),
            m.len(),
            v.len()
        )
    }
    if step == 0 {
        bail!("wm-nn adamw: steps count from 1")
    }
    for i in 0..n {
        let shape = params[i].shape();
        if m[i].shape() != shape || v[i].shape() != shape || grads[i].is_some_and(|g| g.shape() != shape) {
            bail!("wm-nn adamw: parameter {i} of shape {shape:?} does not match its gradient or moments")
        }
    }
    let t = step.min(i32::MAX as u64) as i32;
    let (bc1, bc2) = (1.0 - cfg.beta1.powi(t), 1.0 - cfg.beta2.powi(t));
    let all_fast = params.iter().all(|t| crate::fast_ok(t))
        && m.iter().chain(v.iter()).all(crate::fast_ok)
        && grads.iter().flatten().all(|g| crate::fast_ok(g));
    if backend.is_candle() || !all_fast {
        for i in 0..n {
            let p = params[i];
            let g = match grads[i] {
                Some(g) => (g * grad_scale)?,
                None => p.zeros_like()?,
            };
            let mi = ((&m[i] * cfg.beta1)? + (&g * (1.0 - cfg.beta1))?)?;
            let vi = ((&v[i] * cfg.beta2)? + (g.sqr()? * (1.0 - cfg.beta2))?)?;
            let mhat = (&mi / bc1)?;
            let denom = ((&vi / bc2)?.sqrt()? + cfg.eps)?;
            let mut upd = (mhat / denom)?;
            if cfg.weight_decay > 0.0 {
                upd = (upd + (p * cfg.weight_decay)?)?;
            }
            let next = (p - (upd * cfg.lr)?)?;
            mutate(p, |pv| with_values(&next, "adamw", |nv| pv.copy_from_slice(nv)))?;
            m[i] = mi;
            v[i] = vi;
        }
        return Ok(());
    }
    let k = Consts {
        scale: grad_scale as f32,
        b1: cfg.beta1 as f32,
        b2: cfg.beta2 as f32,
        one_m_b1: (1.0 - cfg.beta1) as f32,
        one_m_b2: (1.0 - cfg.beta2) as f32,
        inv_bc1: (1.0 / bc1) as f32,
        inv_bc2: (1.0 / bc2) as f32,
        eps: cfg.eps as f32,
        lr: cfg.lr as f32,
        wd: cfg.weight_decay as f32,
    };
    for i in 0..n {
        if params[i].elem_count() == 0 {
            continue;
        }
        let (a, b, c) = (storage_id(params[i])?, storage_id(&m[i])?, storage_id(&v[i])?);
        if a == b || a == c || b == c {
            bail!("wm-nn adamw: parameter {i} shares memory with its moments")
        }
    }
    let grads: Vec<Option<Tensor>> = grads
        .iter()
        .map(|g| g.map(|g| g.contiguous()).transpose())
        .collect::<Result<_>>()?;
    let sizes: Vec<usize> = params.iter().map(|p| p.elem_count()).collect();
    let gs = groups(&sizes);
    let mut results: Vec<Result<()>> = gs.iter().map(|_| Ok(())).collect();
    let (m, v, grads) = (&*m, &*v, &grads);
    let items: Vec<_> = gs.into_iter().zip(results.iter_mut()).collect();
    run_all(items, |(idx, out)| {
        for i in idx {
            let r = mutate(params[i], |pv| {
                mutate(&m[i], |mv| {
                    mutate(&v[i], |vv| match &grads[i] {
                        Some(g) => with_values(g, "adamw", |gv| update(pv, mv, vv, Some(gv), k)),
                        None => {
                            update(pv, mv, vv, None, k);
                            Ok(())
                        }
                    })
                })
            });
            if let Err(e) = r {
                *out = Err(e);
                return;
            }
        }
    });
    results.into_iter().collect()
}

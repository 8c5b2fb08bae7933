//! The candle custom ops around the kernels of [`crate::conv`].

use crate::Act;
use crate::act::act_backward;
use crate::conv::{Need, conv_t_bwd, conv_t_fwd, conv2d_bwd, conv2d_fwd};
use crate::geom::Geom;
use crate::simd::dispatch;
use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor, bail};

/// The `f32` values of a contiguous CPU storage.
pub(crate) fn slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{op}: needs f32 tensors, got {:?}", s.dtype())
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{op}: needs contiguous tensors"),
    }
}

/// Calls `f` with the values of `t` (made contiguous first if needed).
pub(crate) fn with_values<R>(t: &Tensor, op: &str, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    let Storage::Cpu(s) = &*st else {
        bail!("{op}: needs CPU tensors")
    };
    Ok(f(slice(s, l, op)?))
}

/// The sums of the columns of a row-major matrix `width` wide (in f64): a bias's gradient.
pub(crate) fn column_sums(m: &[f32], width: usize) -> Vec<f64> {
    let mut sums = vec![0f64; width];
    for row in m.chunks_exact(width) {
        sums.iter_mut().zip(row).for_each(|(d, &v)| *d += v as f64);
    }
    sums
}

fn tensor(v: Option<Vec<f32>>, like: &Tensor) -> Result<Option<Tensor>> {
    v.map(|v| Tensor::from_vec(v, like.shape(), like.device())).transpose()
}

/// Whether a gradient of `t` is wanted (it is, or depends on, a variable).
fn wants(t: &Tensor) -> bool {
    t.track_op()
}

/// Calls `f` with the gradient before the activation `act`: the values of `dy` for
/// [`Act::Identity`], else `dy * act'` computed from the op's output `res`.
fn with_pre_act_grad<R>(act: Act, res: &Tensor, dy: &Tensor, op: &str, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    with_values(dy, op, |dyv| match act {
        Act::Identity => Ok(f(dyv)),
        _ => with_values(res, op, |yv| f(&act_backward(act, yv, dyv))),
    })?
}

/// `act(conv2d(x, w) + b)` with stride and padding.
pub(crate) struct Conv2d {
    pub stride: usize,
    pub padding: usize,
    pub act: Act,
}

impl Conv2d {
    fn geom(&self, x: &Shape, w: &Shape) -> Result<(usize, Geom, usize)> {
        let (b, c, h, wd) = x.dims4()?;
        let (cout, cin, kh, kw) = w.dims4()?;
        if cin != c || kh != kw {
            bail!("wm-nn conv2d: input {x:?} and kernel {w:?} do not fit (square kernels only)")
        }
        let (s, p) = (self.stride, self.padding);
        if s == 0 || h + 2 * p < kh || wd + 2 * p < kw {
            bail!("wm-nn conv2d: kernel {kh} larger than the padded input {h}x{wd} (padding {p}) or stride 0")
        }
        let g = Geom {
            c,
            h,
            w: wd,
            oh: (h + 2 * p - kh) / s + 1,
            ow: (wd + 2 * p - kw) / s + 1,
            k: kh,
            s,
            p,
        };
        Ok((b, g, cout))
    }
}

impl CustomOp3 for Conv2d {
    fn name(&self) -> &'static str {
        "wm-nn-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, g, cout) = self.geom(l1.shape(), l2.shape())?;
        if l3.shape().dims() != [cout] {
            bail!("wm-nn conv2d: bias of shape {:?}, expected [{cout}]", l3.shape())
        }
        let (x, w, bias) = (
            slice(s1, l1, "conv2d")?,
            slice(s2, l2, "conv2d")?,
            slice(s3, l3, "conv2d")?,
        );
        let y = conv2d_fwd(x, w, bias, b, g, cout, self.act);
        Ok((CpuStorage::F32(y), Shape::from((b, cout, g.oh, g.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, g, cout) = self.geom(x.shape(), w.shape())?;
        let need = Need {
            x: wants(x),
            w: wants(w),
            b: wants(bias),
        };
        let op = "conv2d";
        let (dx, dw, db) = with_values(x, op, |xv| {
            with_values(w, op, |wv| {
                with_pre_act_grad(self.act, res, dy, op, |dyv| conv2d_bwd(xv, wv, dyv, b, g, cout, need))
            })
        })???;
        Ok((tensor(dx, x)?, tensor(dw, w)?, tensor(db, bias)?))
    }
}

/// `act(conv_transpose2d(x, w) + b)` with stride, padding and output padding.
pub(crate) struct ConvTranspose2d {
    pub stride: usize,
    pub padding: usize,
    pub output_padding: usize,
    pub act: Act,
}

impl ConvTranspose2d {
    fn geom(&self, x: &Shape, w: &Shape) -> Result<(usize, Geom, usize)> {
        let (b, cin, h, wd) = x.dims4()?;
        let (cin2, cout, kh, kw) = w.dims4()?;
        if cin != cin2 || kh != kw {
            bail!("wm-nn conv_transpose2d: input {x:?} and kernel {w:?} do not fit (square kernels only)")
        }
        let (s, p, op) = (self.stride, self.padding, self.output_padding);
        if s == 0 || op >= s {
            bail!("wm-nn conv_transpose2d: output padding {op} must be smaller than the stride {s}")
        }
        let big = |n: usize| ((n.max(1) - 1) * s + kh + op).checked_sub(2 * p);
        let (Some(oh), Some(ow)) = (big(h), big(wd)) else {
            bail!("wm-nn conv_transpose2d: padding {p} too large for kernel {kh}")
        };
        let g = Geom {
            c: cout,
            h: oh,
            w: ow,
            oh: h,
            ow: wd,
            k: kh,
            s,
            p,
        };
        Ok((b, g, cin))
    }
}

impl CustomOp3 for ConvTranspose2d {
    fn name(&self) -> &'static str {
        "wm-nn-conv-transpose2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, g, cin) = self.geom(l1.shape(), l2.shape())?;
        if l3.shape().dims() != [g.c] {
            bail!(
                "wm-nn conv_transpose2d: bias of shape {:?}, expected [{}]",
                l3.shape(),
                g.c
            )
        }
        let op = "conv_transpose2d";
        let (x, w, bias) = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        let y = conv_t_fwd(x, w, bias, b, g, cin, self.act);
        Ok((CpuStorage::F32(y), Shape::from((b, g.c, g.h, g.w))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, g, cin) = self.geom(x.shape(), w.shape())?;
        let need = Need {
            x: wants(x),
            w: wants(w),
            b: wants(bias),
        };
        let op = "conv_transpose2d";
        let (dx, dw, db) = with_values(x, op, |xv| {
            with_values(w, op, |wv| {
                with_pre_act_grad(self.act, res, dy, op, |dyv| conv_t_bwd(xv, wv, dyv, b, g, cin, need))
            })
        })???;
        Ok((tensor(dx, x)?, tensor(dw, w)?, tensor(db, bias)?))
    }
}

dispatch! {
    /// `sum((y - t)^2)`: f32 partial sums over 16 lanes per block of 4096, added in f64.
    fn sq_err(y: &[f32], t: &[f32]) -> f64 {
        let mut total = 0f64;
        for (yb, tb) in y.chunks(4096).zip(t.chunks(4096)) {
            let mut acc = [0f32; 16];
            let (mut yi, mut ti) = (yb.chunks_exact(16), tb.chunks_exact(16));
            for (yc, tc) in (&mut yi).zip(&mut ti) {
                for ((a, y), t) in acc.iter_mut().zip(yc).zip(tc) {
                    *a += (y - t) * (y - t);
                }
            }
            let tail: f32 = yi.remainder().iter().zip(ti.remainder()).map(|(y, t)| (y - t) * (y - t)).sum();
            total += acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64;
        }
        total
    }
}

dispatch! {
    /// `d = scale * (y - t)`.
    fn scaled_diff(y: &[f32], t: &[f32], scale: f32, d: &mut [f32]) {
        for ((d, y), t) in d.iter_mut().zip(y).zip(t) {
            *d = scale * (y - t);
        }
    }
}

/// `sum((y - target)^2)` as a scalar.
pub(crate) struct SquaredErrorSum;

impl CustomOp2 for SquaredErrorSum {
    fn name(&self) -> &'static str {
        "wm-nn-squared-error-sum"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = "squared_error_sum";
        if l1.shape() != l2.shape() {
            bail!("{op}: shapes {:?} and {:?} differ", l1.shape(), l2.shape())
        }
        let total = sq_err(slice(s1, l1, op)?, slice(s2, l2, op)?);
        Ok((CpuStorage::F32(vec![total as f32]), Shape::from(())))
    }

    fn bwd(&self, y: &Tensor, t: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let op = "squared_error_sum";
        let scale = 2.0 * g.to_scalar::<f32>()?;
        let dy = with_values(y, op, |yv| {
            with_values(t, op, |tv| {
                let mut d = crate::par::zeros(yv.len());
                scaled_diff(yv, tv, scale, &mut d);
                d
            })
        })??;
        let dy = Tensor::from_vec(dy, y.shape(), y.device())?;
        let dt = if wants(t) { Some(dy.neg()?) } else { None };
        Ok((wants(y).then_some(dy), dt))
    }
}

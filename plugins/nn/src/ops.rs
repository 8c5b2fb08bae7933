//! The candle custom ops around the kernels of [`crate::conv`].

use crate::conv::{Geom, Need, conv_t_bwd, conv_t_fwd, conv2d_bwd, conv2d_fwd};
use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor, bail};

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

fn tensor(v: Option<Vec<f32>>, like: &Tensor) -> Result<Option<Tensor>> {
    v.map(|v| Tensor::from_vec(v, like.shape(), like.device())).transpose()
}

/// Whether a gradient of `t` is wanted (it is, or depends on, a variable).
fn wants(t: &Tensor) -> bool {
    t.track_op()
}

/// `conv2d(x, w) + b` with stride and padding.
pub(crate) struct Conv2d {
    pub stride: usize,
    pub padding: usize,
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
        let y = conv2d_fwd(x, w, bias, b, g, cout);
        Ok((CpuStorage::F32(y), Shape::from((b, cout, g.oh, g.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, g, cout) = self.geom(x.shape(), w.shape())?;
        let need = Need {
            x: wants(x),
            w: wants(w),
            b: wants(bias),
        };
        let (dx, dw, db) = with_values(x, "conv2d", |xv| {
            with_values(w, "conv2d", |wv| {
                with_values(dy, "conv2d", |dyv| conv2d_bwd(xv, wv, dyv, b, g, cout, need))
            })
        })???;
        Ok((tensor(dx, x)?, tensor(dw, w)?, tensor(db, bias)?))
    }
}

/// `conv_transpose2d(x, w) + b` with stride, padding and output padding.
pub(crate) struct ConvTranspose2d {
    pub stride: usize,
    pub padding: usize,
    pub output_padding: usize,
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
        let y = conv_t_fwd(x, w, bias, b, g, cin);
        Ok((CpuStorage::F32(y), Shape::from((b, g.c, g.h, g.w))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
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
                with_values(dy, op, |dyv| conv_t_bwd(xv, wv, dyv, b, g, cin, need))
            })
        })???;
        Ok((tensor(dx, x)?, tensor(dw, w)?, tensor(db, bias)?))
    }
}

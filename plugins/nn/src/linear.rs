//! A fully connected layer `y = x W^T + b` as one op: one GEMM forward (into rows that start
//! as the bias), and in the backward the GEMMs of the gradients that are wanted and the bias
//! gradient's column sums, with no transposed copy, broadcast or reduction of candle's in
//! between.

use crate::gemm::{M, gemm};
use crate::ops::{column_sums, slice, with_values};
use crate::par::gemm_threads;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, bail};

/// The op: `(x [N, I], w [O, I], b [O])` to `y [N, O]`.
pub(crate) struct Linear;

/// `(N, I, O)` of a call, checked.
fn dims(x: &Shape, w: &Shape, b: &Shape) -> Result<(usize, usize, usize)> {
    let (n, i) = x.dims2()?;
    let (o, wi) = w.dims2()?;
    if wi != i || b.dims() != [o] {
        bail!("linear: input {x:?}, weight {w:?} and bias {b:?} do not fit (expected [N, I], [O, I] and [O])")
    }
    Ok((n, i, o))
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "wm-nn-linear"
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
        let (n, i, o) = dims(l1.shape(), l2.shape(), l3.shape())?;
        let (x, w, b) = (
            slice(s1, l1, "linear")?,
            slice(s2, l2, "linear")?,
            slice(s3, l3, "linear")?,
        );
        let mut y = Vec::with_capacity(n * o);
        for _ in 0..n {
            y.extend_from_slice(b);
        }
        gemm(
            n,
            o,
            i,
            &mut y,
            o,
            M::rows(x, i),
            M::t(w, i),
            true,
            gemm_threads(2 * n * i * o),
        );
        Ok((CpuStorage::F32(y), Shape::from((n, o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, i, o) = dims(x.shape(), w.shape(), b.shape())?;
        let th = gemm_threads(2 * n * i * o);
        with_values(g, "linear", |g| {
            let dx = if x.track_op() {
                let mut dx = vec![0f32; n * i];
                with_values(w, "linear", |w| {
                    gemm(n, i, o, &mut dx, i, M::rows(g, o), M::rows(w, i), false, th)
                })?;
                Some(Tensor::from_vec(dx, (n, i), x.device())?)
            } else {
                None
            };
            let dw = if w.track_op() {
                let mut dw = vec![0f32; o * i];
                with_values(x, "linear", |x| {
                    gemm(o, i, n, &mut dw, i, M::t(g, o), M::rows(x, i), false, th)
                })?;
                Some(Tensor::from_vec(dw, (o, i), w.device())?)
            } else {
                None
            };
            let db = if b.track_op() {
                let db: Vec<f32> = column_sums(g, o).into_iter().map(|v| v as f32).collect();
                Some(Tensor::from_vec(db, o, b.device())?)
            } else {
                None
            };
            Ok((dx, dw, db))
        })?
    }
}

//! Row helpers for batch-first tensors `[B, ...]`: one env's row of a batch, rows gathered
//! or replaced, and tensors stacked into a batch.

use wm_core::{Error, Result, Tensor};

/// Copies rows `rows` of a `[B, ...]` state from `fresh` into `state`.
pub(crate) fn reset_rows(state: &mut Tensor, fresh: &Tensor, rows: &[usize]) -> Result<()> {
    let width = state.numel() / state.shape()[0].max(1);
    let src = fresh
        .as_f32()
        .ok_or_else(|| Error::Shape("world-model states must be f32".into()))?
        .to_vec();
    let dst = state
        .as_f32_mut()
        .ok_or_else(|| Error::Shape("world-model states must be f32".into()))?;
    for &r in rows {
        dst[r * width..(r + 1) * width].copy_from_slice(&src[r * width..(r + 1) * width]);
    }
    Ok(())
}

pub(crate) fn stack(items: &[Tensor]) -> Result<Tensor> {
    let v: Vec<_> = items.iter().map(|t| t.view()).collect();
    Tensor::stack(&v)
}

/// Rows `rows` of a `[B, ...]` tensor, stacked.
pub(crate) fn gather(t: &Tensor, rows: &[usize]) -> Result<Tensor> {
    let v = t.view();
    let r: Vec<_> = rows.iter().map(|&i| v.row(i)).collect::<Result<_>>()?;
    Tensor::stack(&r)
}

/// Copies the single row of `src` (`[1, ...]`) into row `i` of `dst`.
pub(crate) fn copy_row(dst: &mut Tensor, i: usize, src: &Tensor) -> Result<()> {
    dst.view_mut().row_mut(i)?.copy_from(src.view().row(0)?)
}

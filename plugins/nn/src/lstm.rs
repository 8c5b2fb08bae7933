//! The LSTM recurrence over a whole sequence as one op, forward and backward (PyTorch's gate
//! order i, f, g, o).
//!
//! The op takes `x [B, T, I]`, `[W_ih | bias] [4H, I + 1]` (the input weights with the bias
//! as one more column) and `W_hh [4H, H]`. The input projection `x W_ih^T + bias` of every
//! step is one GEMM at the start, and its gradients (of the weights, the bias and `x`) are
//! GEMMs at the end of the backward: no tensor of pre-activations goes through candle's
//! autograd. Its output is the hidden states `h [B, T, H]`; the cell states are kept in a
//! shared [`Cells`] handle (constants: no gradient flows back through them). The batch
//! rows are independent, so each thread runs the whole sequence for its share of the rows:
//! one hand-off per op rather than one per step. The forward keeps the activated gates and
//! the states it needs, and the backward (through time) reads them back; the weight gradient
//! of `W_hh` is one GEMM over all steps at the end.
//!
//! `keep [B, T]` resets the state: after step `t` the state carried into step `t + 1` is
//! `keep[b, t] * (h_t, c_t)`, so a 0 ends an episode. The initial state and `keep` get no
//! gradient.

use crate::gemm::{M, gemm};
use crate::ops::{column_sums, slice, with_values};
use crate::par::{MIN_PARALLEL_FLOPS, gemm_threads, ranges, run_all, split_by_ranges, threads, with_scratch, zeros};
use crate::simd::{dispatch, sigmoid, tanh};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, bail};
use std::sync::{Arc, Mutex};

/// What the forward keeps for the backward, all batch-major.
pub(crate) struct Stash {
    /// `[B, T, 4H]` activated gates.
    gates: Vec<f32>,
    /// `[B, T, H]` the hidden state each step starts from.
    prev_h: Vec<f32>,
    /// `[B, T, H]` the cell state each step starts from.
    prev_c: Vec<f32>,
    /// `[B, T, H]` `tanh(c_t)`.
    tanh_c: Vec<f32>,
    /// `[B, T, H]` `c_t`.
    c: Vec<f32>,
}

/// Where the forward leaves its cell states `[B, T, H]`, for the caller to read.
pub(crate) type Cells = Arc<Mutex<Option<Arc<Stash>>>>;

/// The cell states of a finished forward, `[B, T, H]` values.
pub(crate) fn cells(c: &Cells) -> Option<Vec<f32>> {
    c.lock().expect("stash lock").as_ref().map(|s| s.c.clone())
}

/// The recurrence op: `(x, [W_ih | bias], W_hh)` to `h [B, T, H]`.
pub(crate) struct LstmSeq {
    /// `[B, H]` initial hidden state.
    pub h0: Vec<f32>,
    /// `[B, H]` initial cell state.
    pub c0: Vec<f32>,
    /// `[B, T]` state multipliers after each step (`None`: all ones).
    pub keep: Option<Vec<f32>>,
    stash: Cells,
}

impl LstmSeq {
    pub fn new(h0: Vec<f32>, c0: Vec<f32>, keep: Option<Vec<f32>>) -> Self {
        LstmSeq {
            h0,
            c0,
            keep,
            stash: Arc::new(Mutex::new(None)),
        }
    }

    /// The handle the forward leaves its cell states in.
    pub fn cells(&self) -> Cells {
        self.stash.clone()
    }

    /// `(B, T, I, H)` of a call, checked.
    fn dims(&self, x: &Shape, wib: &Shape, w: &Shape) -> Result<(usize, usize, usize, usize)> {
        let (b, t, i) = x.dims3()?;
        let (w4, h) = w.dims2()?;
        if w4 != 4 * h || wib.dims() != [4 * h, i + 1] {
            bail!(
                "wm-nn lstm: input {x:?}, [W_ih | bias] {wib:?} and W_hh {w:?} do not fit (expected [B, T, I], [4H, I + 1] and [4H, H])"
            )
        }
        if self.h0.len() != b * h || self.c0.len() != b * h {
            bail!(
                "wm-nn lstm: initial state of {} values, expected {}",
                self.h0.len(),
                b * h
            )
        }
        if self.keep.as_ref().is_some_and(|k| k.len() != b * t) {
            bail!("wm-nn lstm: keep mask of the wrong size, expected [{b}, {t}]")
        }
        Ok((b, t, i, h))
    }
}

/// Fewest batch rows a part gets: the `gemm` crate's AVX2 microkernels are 6 rows of the
/// batch wide, so a part of 8 rows runs a 6-wide and a 2-wide tile per step (2 threads over a
/// batch of 16 were no faster than one, on AVX2 and on AVX-512 alike).
const MIN_PART_ROWS: usize = 12;

/// How to share a recurrence over `rows` batch rows: `(parts, threads per step GEMM)`. One
/// part per thread (more would only shrink the per-step GEMMs) when each gets
/// `MIN_PART_ROWS` rows; otherwise one part whose per-step GEMMs use all the threads (the
/// `gemm` crate splits their columns, so the values are those of one thread).
fn row_parts(flops: usize, rows: usize) -> (usize, usize) {
    if flops < MIN_PARALLEL_FLOPS || threads() == 1 {
        (1, 1)
    } else if rows >= threads() * MIN_PART_ROWS {
        (threads(), 1)
    } else {
        (1, threads())
    }
}

dispatch! {
    /// Activates the pre-activations `a` (4H) in place and computes the step's states.
    fn cell_fwd(a: &mut [f32], c_prev: &[f32], h_out: &mut [f32], c_out: &mut [f32], tanh_c: &mut [f32]) {
        let h = c_prev.len();
        let (ai, rest) = a.split_at_mut(h);
        let (af, rest) = rest.split_at_mut(h);
        let (ag, ao) = rest.split_at_mut(h);
        let (ao, h_out, c_out, tanh_c) = (&mut ao[..h], &mut h_out[..h], &mut c_out[..h], &mut tanh_c[..h]);
        for j in 0..h {
            let i = sigmoid(ai[j]);
            let f = sigmoid(af[j]);
            let g = tanh(ag[j]);
            let o = sigmoid(ao[j]);
            let c = f * c_prev[j] + i * g;
            let tc = tanh(c);
            ai[j] = i;
            af[j] = f;
            ag[j] = g;
            ao[j] = o;
            c_out[j] = c;
            tanh_c[j] = tc;
            h_out[j] = o * tc;
        }
    }
}

dispatch! {
    /// One step of the backward for one row: from the output gradient `dy` (of `h_t`) and
    /// the carried gradients `dh_next`, `dc_next` (of the state fed to the next step, already
    /// multiplied by `keep`), writes the pre-activation gradients `da` (4H) and the cell
    /// gradient carried to the previous step into `dc_next`.
    #[allow(clippy::too_many_arguments)]
    fn cell_bwd(
        dy: &[f32],
        dh_next: &[f32],
        dc_next: &mut [f32],
        keep: f32,
        gates: &[f32],
        c_prev: &[f32],
        tanh_c: &[f32],
        da: &mut [f32],
    ) {
        let h = c_prev.len();
        let dyh = &dy[..h];
        let (gi, rest) = gates.split_at(h);
        let (gf, rest) = rest.split_at(h);
        let (gg, go) = rest.split_at(h);
        let (dai, rest) = da.split_at_mut(h);
        let (daf, rest) = rest.split_at_mut(h);
        let (dag, dao) = rest.split_at_mut(h);
        let (dh_next, dc_next, tanh_c, go, dao) = (&dh_next[..h], &mut dc_next[..h], &tanh_c[..h], &go[..h], &mut dao[..h]);
        for j in 0..h {
            let (i, f, g, o, tc) = (gi[j], gf[j], gg[j], go[j], tanh_c[j]);
            let dh = dyh[j] + keep * dh_next[j];
            let dc = keep * dc_next[j] + dh * o * (1.0 - tc * tc);
            dai[j] = dc * g * i * (1.0 - i);
            daf[j] = dc * c_prev[j] * f * (1.0 - f);
            dag[j] = dc * i * (1.0 - g * g);
            dao[j] = dh * tc * o * (1.0 - o);
            dc_next[j] = dc * f;
        }
    }
}

dispatch! {
    /// `wt [cols, rows] = w^T` for a row-major `w [rows, cols]`: 16 rows at a time, so the
    /// writes are runs of 16 and the reads 16 sequential streams.
    fn transpose(w: &[f32], rows: usize, cols: usize, wt: &mut [f32]) {
        const R: usize = 16;
        let full = rows / R * R;
        for j0 in (0..full).step_by(R) {
            let block: [&[f32]; R] = std::array::from_fn(|i| &w[(j0 + i) * cols..][..cols]);
            for k in 0..cols {
                let dst = &mut wt[k * rows + j0..][..R];
                for i in 0..R {
                    dst[i] = block[i][k];
                }
            }
        }
        for j in full..rows {
            for k in 0..cols {
                wt[k * rows + j] = w[j * cols + k];
            }
        }
    }
}

impl CustomOp3 for LstmSeq {
    fn name(&self) -> &'static str {
        "wm-nn-lstm"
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
        let (b, t, ni, h) = self.dims(l1.shape(), l2.shape(), l3.shape())?;
        let (x, wib, w) = (slice(s1, l1, "lstm")?, slice(s2, l2, "lstm")?, slice(s3, l3, "lstm")?);
        let g4 = 4 * h;
        let mut y = zeros(b * t * h);
        // The gates start as the bias (written once, no zeroing first), plus x W_ih^T.
        let bias: Vec<f32> = wib.chunks_exact(ni + 1).map(|row| row[ni]).collect();
        let mut gates = Vec::with_capacity(b * t * g4);
        for _ in 0..b * t {
            gates.extend_from_slice(&bias);
        }
        gemm(
            b * t,
            g4,
            ni,
            &mut gates,
            g4,
            M::rows(x, ni),
            M::t(wib, ni + 1),
            true,
            gemm_threads(2 * b * t * g4 * ni),
        );
        let mut st = Stash {
            c: zeros(b * t * h),
            gates,
            prev_h: zeros(b * t * h),
            prev_c: zeros(b * t * h),
            tanh_c: zeros(b * t * h),
        };
        // W_hh^T as a row-major [H, 4H]: the GEMM then streams it without repacking it every step.
        let mut wt = vec![0f32; h * g4];
        transpose(w, g4, h, &mut wt);
        let wt = &wt;
        let (np, gt) = row_parts(2 * b * t * g4 * h, b);
        let rs = ranges(b, np);
        let items: Vec<_> = rs
            .iter()
            .cloned()
            .zip(split_by_ranges(&mut y, &rs, t * h))
            .zip(split_by_ranges(&mut st.c, &rs, t * h))
            .zip(split_by_ranges(&mut st.gates, &rs, t * g4))
            .zip(split_by_ranges(&mut st.prev_h, &rs, t * h))
            .zip(split_by_ranges(&mut st.prev_c, &rs, t * h))
            .zip(split_by_ranges(&mut st.tanh_c, &rs, t * h))
            .collect();
        run_all(items, |((((((range, y), cs), gates), ph), pc), tc)| {
            let nb = range.len();
            for r in 0..nb {
                let row = range.start + r;
                ph[r * t * h..][..h].copy_from_slice(&self.h0[row * h..][..h]);
                pc[r * t * h..][..h].copy_from_slice(&self.c0[row * h..][..h]);
            }
            for s in 0..t {
                gemm(
                    nb,
                    g4,
                    h,
                    &mut gates[s * g4..],
                    t * g4,
                    M::rows(&ph[s * h..], t * h),
                    M::rows(wt, g4),
                    true,
                    gt,
                );
                for r in 0..nb {
                    let i = r * t + s;
                    let (yh, yc) = (&mut y[i * h..][..h], &mut cs[i * h..][..h]);
                    cell_fwd(
                        &mut gates[i * g4..][..g4],
                        &pc[i * h..][..h],
                        yh,
                        yc,
                        &mut tc[i * h..][..h],
                    );
                    if s + 1 < t {
                        let k = self.keep.as_ref().map_or(1.0, |k| k[(range.start + r) * t + s]);
                        for j in 0..h {
                            ph[(i + 1) * h + j] = k * yh[j];
                            pc[(i + 1) * h + j] = k * yc[j];
                        }
                    }
                }
            }
        });
        *self.stash.lock().expect("stash lock") = Some(Arc::new(st));
        Ok((CpuStorage::F32(y), Shape::from((b, t, h))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wib: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, t, ni, h) = self.dims(x.shape(), wib.shape(), w.shape())?;
        let Some(st) = self.stash.lock().expect("stash lock").clone() else {
            bail!("wm-nn lstm: backward without a forward")
        };
        let g4 = 4 * h;
        let mut dgx = zeros(b * t * g4);
        let (np, gt) = row_parts(4 * b * t * g4 * h, b);
        with_values(w, "lstm", |w| {
            with_values(dy, "lstm", |dy| {
                let rs = ranges(b, np);
                let items: Vec<_> = rs.iter().cloned().zip(split_by_ranges(&mut dgx, &rs, t * g4)).collect();
                run_all(items, |(range, da)| {
                    let nb = range.len();
                    with_scratch([nb * h, nb * h], |[dh, dc]| {
                        dh.fill(0.0);
                        dc.fill(0.0);
                        for s in (0..t).rev() {
                            for r in 0..nb {
                                let row = range.start + r;
                                let i = row * t + s;
                                let k = self.keep.as_ref().map_or(1.0, |k| k[i]);
                                cell_bwd(
                                    &dy[i * h..][..h],
                                    &dh[r * h..][..h],
                                    &mut dc[r * h..][..h],
                                    k,
                                    &st.gates[i * g4..][..g4],
                                    &st.prev_c[i * h..][..h],
                                    &st.tanh_c[i * h..][..h],
                                    &mut da[(r * t + s) * g4..][..g4],
                                );
                            }
                            if s > 0 {
                                gemm(
                                    nb,
                                    h,
                                    g4,
                                    dh,
                                    h,
                                    M::rows(&da[s * g4..], t * g4),
                                    M::rows(w, h),
                                    false,
                                    gt,
                                );
                            }
                        }
                    });
                });
            })
        })??;
        let dw = if w.track_op() {
            let mut dw = vec![0f32; g4 * h];
            gemm(
                g4,
                h,
                b * t,
                &mut dw,
                h,
                M::t(&dgx, g4),
                M::rows(&st.prev_h, h),
                false,
                gemm_threads(2 * b * t * g4 * h),
            );
            Some(Tensor::from_vec(dw, (g4, h), w.device())?)
        } else {
            None
        };
        let dwib = if wib.track_op() {
            // [dW_ih | dbias]: dgx^T x in the first I columns, the sums of dgx in the last.
            let mut dwib = vec![0f32; g4 * (ni + 1)];
            with_values(x, "lstm", |xv| {
                gemm(
                    g4,
                    ni,
                    b * t,
                    &mut dwib,
                    ni + 1,
                    M::t(&dgx, g4),
                    M::rows(xv, ni),
                    false,
                    gemm_threads(2 * b * t * g4 * ni),
                )
            })?;
            for (row, d) in dwib.chunks_exact_mut(ni + 1).zip(column_sums(&dgx, g4)) {
                row[ni] = d as f32;
            }
            Some(Tensor::from_vec(dwib, (g4, ni + 1), wib.device())?)
        } else {
            None
        };
        let dx = if x.track_op() {
            let mut dx = vec![0f32; b * t * ni];
            with_values(wib, "lstm", |wv| {
                gemm(
                    b * t,
                    ni,
                    g4,
                    &mut dx,
                    ni,
                    M::rows(&dgx, g4),
                    M::rows(wv, ni + 1),
                    false,
                    gemm_threads(2 * b * t * g4 * ni),
                )
            })?;
            Some(Tensor::from_vec(dx, (b, t, ni), x.device())?)
        } else {
            None
        };
        Ok((dx, dwib, dw))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transpose_matches_a_naive_one() {
        for (rows, cols) in [(1, 1), (16, 3), (40, 7), (1024, 256), (33, 17)] {
            let w: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
            let mut wt = vec![-1.0; rows * cols];
            transpose(&w, rows, cols, &mut wt);
            for j in 0..rows {
                for k in 0..cols {
                    assert_eq!(wt[k * rows + j], w[j * cols + k], "{rows}x{cols} at {j},{k}");
                }
            }
        }
    }
}

//! The LSTM recurrence over a whole sequence as one op, forward and backward (PyTorch's gate
//! order i, f, g, o).
//!
//! The op takes `x [B, T, I]`, `[W_ih | bias] [4H, I + 1]` (the input weights with the bias
//! as one more column) and `W_hh [4H, H]`. Its output is the hidden states `h [B, T, H]`; the
//! cell states are kept in a shared [`Cells`] handle (constants: no gradient flows back
//! through them).
//!
//! The hidden units are split into lanes, one per thread, that step through the sequence
//! together (`par::lockstep`: one barrier per step, one hand-off per op). A lane owns the
//! four gates of its units: each step it multiplies the whole previous hidden state by its
//! columns of `W_hh^T` (its slice of the weights stays in its core's cache), activates its
//! gates and writes its units of the new state. The backward mirrors it: a lane turns the
//! gradients of its units into the gradients of its gates, and after the barrier computes the
//! gradient of its units of the previous state from every lane's gate gradients. Every batch
//! row stays in each GEMM, so the GEMMs keep their full tiles however small the batch.
//!
//! Inside the op everything is time-major (`[T, B, ...]`), and the gates are ordered lane by
//! lane (`[i f g o]` of lane 0's units, then lane 1's...). The input projection
//! `x W_ih^T + bias` is one GEMM per lane before the first step, and the weight, bias and
//! input gradients are GEMMs over all steps after the backward: no tensor of pre-activations
//! goes through candle's autograd.
//!
//! `keep [B, T]` resets the state: after step `t` the state carried into step `t + 1` is
//! `keep[b, t] * (h_t, c_t)`, so a 0 ends an episode. The initial state and `keep` get no
//! gradient.

use crate::gemm::{M, gemm, gemm_cm};
use crate::ops::{column_sums, slice, with_values};
use crate::par::{Aligned, MIN_PARALLEL_FLOPS, Shared, gemm_threads, lockstep, ranges, run_all, threads, zeros};
use crate::simd::{dispatch, sigmoid, tanh};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, bail};
use std::ops::Range;
use std::sync::{Arc, Mutex};

/// What one lane of the forward keeps for the backward, time-major, for its `n` units.
#[derive(Default)]
struct LaneStash {
    /// `[T, B, 4n]` activated gates.
    gates: Vec<f32>,
    /// `[T, B, n]` the cell state each step starts from.
    prev_c: Vec<f32>,
    /// `[T, B, n]` `tanh(c_t)`.
    tanh_c: Vec<f32>,
}

/// What the forward keeps for the backward.
pub(crate) struct Stash {
    /// The hidden units of each lane.
    units: Vec<Range<usize>>,
    /// Per lane.
    lanes: Vec<LaneStash>,
    /// `[T, B, H]` the hidden state each step starts from.
    prev_h: Vec<f32>,
    /// `[B, T, H]` the cell states `c_t`, for the caller.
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
    /// Lanes to use instead of [`lanes`]'s choice (for tests).
    lanes: Option<usize>,
    stash: Cells,
}

impl LstmSeq {
    pub fn new(h0: Vec<f32>, c0: Vec<f32>, keep: Option<Vec<f32>>) -> Self {
        LstmSeq {
            h0,
            c0,
            keep,
            lanes: None,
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

    /// The state multiplier after step `s` of row `r`.
    fn keep(&self, r: usize, t: usize, s: usize) -> f32 {
        self.keep.as_ref().map_or(1.0, |k| k[r * t + s])
    }
}

/// Fewest hidden units a lane gets.
const MIN_LANE_UNITS: usize = 16;

/// How many lanes run a recurrence of `flops` over `h` hidden units: one per thread, unless
/// the op is small.
fn lanes(flops: usize, h: usize) -> usize {
    if flops < MIN_PARALLEL_FLOPS {
        1
    } else {
        threads().min(h / MIN_LANE_UNITS).max(1)
    }
}

/// The rows of a `[4H, cols]` gate-major matrix (PyTorch's order) in the op's order: for each
/// lane, the `i`, `f`, `g` and `o` rows of its units.
fn lane_rows(w: &[f32], cols: usize, h: usize, units: &[Range<usize>]) -> Vec<f32> {
    let mut out = Vec::with_capacity(w.len());
    for u in units {
        for q in 0..4 {
            out.extend_from_slice(&w[(q * h + u.start) * cols..(q * h + u.end) * cols]);
        }
    }
    out
}

/// `[B, T, n]` rows as `[T, B, n]`, or back (`b` and `t` swapped).
fn swap_major(v: &[f32], b: usize, t: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; v.len()];
    for r in 0..b {
        for s in 0..t {
            out[(s * b + r) * n..][..n].copy_from_slice(&v[(r * t + s) * n..][..n]);
        }
    }
    out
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
    /// `dst[r * cols + j] += src[j * rows + r]`: a column-major `[rows, cols]` block added
    /// into a row-major one.
    fn add_transposed(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
        let (src, dst) = (&src[..rows * cols], &mut dst[..rows * cols]);
        for (r, row) in dst.chunks_exact_mut(cols).enumerate() {
            for (j, d) in row.iter_mut().enumerate() {
                *d += src[j * rows + r];
            }
        }
    }
}

/// Runs `f` on every item, in parallel when the work (`flops`) is worth it.
fn each<T: Send>(flops: usize, items: Vec<T>, f: impl Fn(T) + Sync) {
    if gemm_threads(flops) > 1 {
        run_all(items, f);
    } else {
        items.into_iter().for_each(f);
    }
}

/// What a lane of the forward works on.
#[derive(Default)]
struct LaneFwd {
    stash: LaneStash,
    /// `[4n, H]` the lane's rows of `W_hh`, in the op's gate order.
    wl: Aligned,
    /// `[4n, B]` a step's `h_{t-1} W_hh^T` for the lane's gates, column-major.
    gt: Aligned,
}

/// What a lane of the backward works on, for its `n` units.
#[derive(Default)]
struct LaneBwd {
    /// `[B, n]` the gradient of the hidden state fed to the next step.
    dh: Vec<f32>,
    /// `[B, n]` the gradient of the cell state fed to the next step.
    dc: Vec<f32>,
    /// `[4H, n]` the lane's columns of `W_hh`, rows in the op's gate order.
    wp: Aligned,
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
        let n = self.lanes.unwrap_or_else(|| lanes(2 * b * t * g4 * (h + ni), h));
        let units = ranges(h, n);
        let xt = swap_major(x, b, t, ni);
        let wibp = lane_rows(wib, ni + 1, h, &units);
        let mut prev_h = zeros(t * b * h);
        prev_h[..b * h].copy_from_slice(&self.h0);
        // The same states unit-major (`[T, H, B]`), for the step's GEMM: with the batch on
        // the columns of a column-major product, its 16 rows fill the microkernel's tiles.
        let mut prev_ht = zeros(t * h * b);
        for (r, row) in self.h0.chunks_exact(h).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                prev_ht[j * b + r] = v;
            }
        }
        let mut y = zeros(b * t * h);
        let mut c = zeros(b * t * h);
        let work: Vec<Mutex<LaneFwd>> = units.iter().map(|_| Mutex::default()).collect();
        {
            let (ph, pht) = (Shared::new(&mut prev_h), Shared::new(&mut prev_ht));
            let (ys, cs) = (Shared::new(&mut y), Shared::new(&mut c));
            lockstep(units.len(), t, |l, s| {
                let u = &units[l];
                let (u0, nu) = (u.start, u.len());
                let g = 4 * nu;
                let mut guard = work[l].lock().expect("lane lock");
                let LaneFwd { stash, wl, gt } = &mut *guard;
                if s == 0 {
                    // The lane's rows of W_hh, its gates' start (bias + x W_ih^T) and its
                    // units of the initial cell state.
                    *wl = Aligned::zeros(g * h);
                    for q in 0..4 {
                        wl[q * nu * h..][..nu * h].copy_from_slice(&w[(q * h + u0) * h..][..nu * h]);
                    }
                    *gt = Aligned::zeros(g * b);
                    let wi = &wibp[4 * u0 * (ni + 1)..][..g * (ni + 1)];
                    let bias: Vec<f32> = wi.chunks_exact(ni + 1).map(|row| row[ni]).collect();
                    stash.gates = Vec::with_capacity(t * b * g);
                    for _ in 0..t * b {
                        stash.gates.extend_from_slice(&bias);
                    }
                    gemm(
                        t * b,
                        g,
                        ni,
                        &mut stash.gates,
                        g,
                        M::rows(&xt, ni),
                        M::t(wi, ni + 1),
                        true,
                        1,
                    );
                    stash.prev_c = vec![0f32; t * b * nu];
                    for r in 0..b {
                        stash.prev_c[r * nu..][..nu].copy_from_slice(&self.c0[r * h + u0..][..nu]);
                    }
                    stash.tanh_c = vec![0f32; t * b * nu];
                }
                // SAFETY (all four `Shared`s): step `s` reads block `s` of `prev_ht`, which
                // lanes write only in step `s - 1` (before the barrier), and each lane writes
                // only its own units of block `s + 1` of `prev_h` and `prev_ht` and of the
                // rows of `y` and `c`.
                let h_prev = unsafe { pht.read(s * h * b..(s + 1) * h * b) };
                gemm_cm(b, g, h, gt, b, M::t(h_prev, b), M::t(wl, h), false, 1);
                add_transposed(gt, b, g, &mut stash.gates[s * b * g..][..b * g]);
                let mut next_ht = (s + 1 < t).then(|| {
                    let at = (s + 1) * h * b + u0 * b;
                    unsafe { pht.write(at..at + nu * b) }
                });
                for r in 0..b {
                    let i = s * b + r;
                    let at = (r * t + s) * h + u0;
                    let (yh, yc) = unsafe { (ys.write(at..at + nu), cs.write(at..at + nu)) };
                    let (pc, tc) = stash.prev_c.split_at_mut((i + 1) * nu);
                    cell_fwd(
                        &mut stash.gates[i * g..][..g],
                        &pc[i * nu..],
                        yh,
                        yc,
                        &mut stash.tanh_c[i * nu..][..nu],
                    );
                    if let Some(next_ht) = next_ht.as_deref_mut() {
                        let k = self.keep(r, t, s);
                        let at = ((s + 1) * b + r) * h + u0;
                        let next_h = unsafe { ph.write(at..at + nu) };
                        let next_c = &mut tc[(b - 1) * nu..][..nu];
                        for j in 0..nu {
                            next_h[j] = k * yh[j];
                            next_c[j] = k * yc[j];
                            next_ht[j * b + r] = k * yh[j];
                        }
                    }
                }
            });
        }
        let lanes = work
            .into_iter()
            .map(|m| m.into_inner().expect("lane lock").stash)
            .collect();
        *self.stash.lock().expect("stash lock") = Some(Arc::new(Stash {
            units,
            lanes,
            prev_h,
            c,
        }));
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
        let units = &st.units;
        let g4 = 4 * h;
        // [T, B, 4H] the gradients of the pre-activations, gates in the op's order.
        let mut dgx = zeros(t * b * g4);
        with_values(w, "lstm", |w| {
            with_values(dy, "lstm", |dy| {
                let work: Vec<Mutex<LaneBwd>> = units.iter().map(|_| Mutex::default()).collect();
                let dd = Shared::new(&mut dgx);
                lockstep(units.len(), t, |l, k| {
                    let s = t - 1 - k;
                    let u = &units[l];
                    let (u0, nu) = (u.start, u.len());
                    let g = 4 * nu;
                    let ls = &st.lanes[l];
                    let mut guard = work[l].lock().expect("lane lock");
                    let LaneBwd { dh, dc, wp } = &mut *guard;
                    if k == 0 {
                        *dh = vec![0f32; b * nu];
                        *dc = vec![0f32; b * nu];
                        *wp = Aligned::zeros(g4 * nu);
                        let mut rows = wp.chunks_exact_mut(nu);
                        for v in units {
                            for q in 0..4 {
                                for j in v.clone() {
                                    let row = rows.next().expect("4H rows");
                                    row.copy_from_slice(&w[(q * h + j) * h + u0..][..nu]);
                                }
                            }
                        }
                    } else {
                        // SAFETY: block `s + 1` was written in the step before (before the
                        // barrier); this step's lanes write only their pieces of block `s`.
                        let da_next = unsafe { dd.read((s + 1) * b * g4..(s + 2) * b * g4) };
                        gemm(b, nu, g4, dh, nu, M::rows(da_next, g4), M::rows(wp, nu), false, 1);
                    }
                    for r in 0..b {
                        let i = s * b + r;
                        let at = i * g4 + 4 * u0;
                        // SAFETY: the lane's own gates of row `r` in block `s`.
                        let da = unsafe { dd.write(at..at + g) };
                        cell_bwd(
                            &dy[(r * t + s) * h + u0..][..nu],
                            &dh[r * nu..][..nu],
                            &mut dc[r * nu..][..nu],
                            self.keep(r, t, s),
                            &ls.gates[i * g..][..g],
                            &ls.prev_c[i * nu..][..nu],
                            &ls.tanh_c[i * nu..][..nu],
                            da,
                        );
                    }
                });
            })
        })??;
        // The weight gradients' rows in PyTorch's order: gate `q` of lane `l` is rows
        // `q H + units[l]`, columns `4 units[l].start + q n..` of `dgx`.
        let blocks = || (0..4).flat_map(|q| units.iter().map(move |u| (q, u.clone())));
        fn rows_of(
            blocks: impl Iterator<Item = (usize, Range<usize>)>,
            m: &mut [f32],
            cols: usize,
        ) -> Vec<(usize, Range<usize>, &mut [f32])> {
            let mut rest = m;
            let mut out = Vec::new();
            for (q, u) in blocks {
                let (head, tail) = rest.split_at_mut(u.len() * cols);
                out.push((q, u, head));
                rest = tail;
            }
            out
        }
        let dw = if w.track_op() {
            let mut dw = vec![0f32; g4 * h];
            each(2 * b * t * g4 * h, rows_of(blocks(), &mut dw, h), |(q, u, dst)| {
                let dg = &dgx[4 * u.start + q * u.len()..];
                gemm(
                    u.len(),
                    h,
                    t * b,
                    dst,
                    h,
                    M::t(dg, g4),
                    M::rows(&st.prev_h, h),
                    false,
                    1,
                );
            });
            Some(Tensor::from_vec(dw, (g4, h), w.device())?)
        } else {
            None
        };
        let dwib = if wib.track_op() {
            // [dW_ih | dbias]: dgx^T x in the first I columns, the sums of dgx in the last.
            let mut dwib = vec![0f32; g4 * (ni + 1)];
            with_values(x, "lstm", |xv| {
                let xt = swap_major(xv, b, t, ni);
                each(
                    2 * b * t * g4 * ni,
                    rows_of(blocks(), &mut dwib, ni + 1),
                    |(q, u, dst)| {
                        let dg = &dgx[4 * u.start + q * u.len()..];
                        gemm(
                            u.len(),
                            ni,
                            t * b,
                            dst,
                            ni + 1,
                            M::t(dg, g4),
                            M::rows(&xt, ni),
                            false,
                            1,
                        );
                    },
                );
            })?;
            let sums = column_sums(&dgx, g4);
            for (q, u) in blocks() {
                for (j, unit) in u.clone().enumerate() {
                    dwib[(q * h + unit) * (ni + 1) + ni] = sums[4 * u.start + q * u.len() + j] as f32;
                }
            }
            Some(Tensor::from_vec(dwib, (g4, ni + 1), wib.device())?)
        } else {
            None
        };
        let dx = if x.track_op() {
            let mut dxt = vec![0f32; t * b * ni];
            with_values(wib, "lstm", |wv| {
                let wibp = lane_rows(wv, ni + 1, h, units);
                gemm(
                    t * b,
                    ni,
                    g4,
                    &mut dxt,
                    ni,
                    M::rows(&dgx, g4),
                    M::rows(&wibp, ni + 1),
                    false,
                    gemm_threads(2 * b * t * g4 * ni),
                )
            })?;
            Some(Tensor::from_vec(swap_major(&dxt, t, b, ni), (b, t, ni), x.device())?)
        } else {
            None
        };
        Ok((dx, dwib, dw))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use candle_core::{Device, Var};

    /// Outputs and gradients `[h, c, dx, d[W_ih | bias], dW_hh]` of the op with `lanes` lanes
    /// on a pool of `threads` threads, for the loss `sum(h * r)`.
    fn run(lanes: usize, threads: usize, (b, t, ni, h): (usize, usize, usize, usize)) -> Vec<Vec<f32>> {
        let v = |n: usize, salt: f32| -> Vec<f32> { (0..n).map(|i| (i as f32 * 0.618 + salt).sin()).collect() };
        let dev = &Device::Cpu;
        let var = |n, salt, shape: &[usize]| Var::from_vec(v(n, salt), shape, dev).unwrap();
        let x = var(b * t * ni, 0.1, &[b, t, ni]);
        let wib = var(4 * h * (ni + 1), 0.2, &[4 * h, ni + 1]);
        let w =
            Var::from_tensor(&(Tensor::from_vec(v(4 * h * h, 0.3), (4 * h, h), dev).unwrap() * 0.3).unwrap()).unwrap();
        let keep: Vec<f32> = (0..b * t).map(|i| if i % 5 == 3 { 0.0 } else { 1.0 }).collect();
        let mut op = LstmSeq::new(v(b * h, 0.4), v(b * h, 0.5), Some(keep));
        op.lanes = Some(lanes);
        let cells = op.cells();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let y = x.apply_op3(&wib, &w, op).unwrap();
            let r = Tensor::from_vec(v(b * t * h, 0.6), (b, t, h), dev).unwrap();
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            vec![
                flat(&y),
                super::cells(&cells).unwrap(),
                flat(g.get(&x).unwrap()),
                flat(g.get(&wib).unwrap()),
                flat(g.get(&w).unwrap()),
            ]
        })
    }

    /// The values depend on the number of lanes only: not on how many threads run them, or
    /// on which thread runs which lane (one thread runs every lane of a pool of one).
    #[test]
    fn lanes_give_the_same_values_on_any_threads() {
        let dims = (5, 7, 3, 37);
        for lanes in [2, 3] {
            let one = run(lanes, 1, dims);
            for threads in [2, 3, 4] {
                assert!(run(lanes, threads, dims) == one, "{lanes} lanes on {threads} threads");
            }
        }
    }

    /// Any split of the hidden units computes the same recurrence (within rounding: the
    /// gradient of the hidden state sums the gates in another order).
    #[test]
    fn lanes_agree_with_one_lane() {
        for dims in [(5, 7, 3, 37), (16, 9, 35, 64), (1, 3, 1, 5)] {
            let one = run(1, 1, dims);
            for lanes in [2, 3, 5] {
                for (n, (got, want)) in run(lanes, 2, dims).iter().zip(&one).enumerate() {
                    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
                    for (i, (a, e)) in got.iter().zip(want).enumerate() {
                        assert!(
                            (a - e).abs() <= 1e-5 * scale,
                            "{dims:?} {lanes} lanes, output {n}[{i}]: {a} vs {e}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn add_transposed_matches_a_naive_one() {
        for (rows, cols) in [(1, 1), (16, 3), (5, 40), (16, 1024), (3, 17)] {
            let src: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
            let mut dst: Vec<f32> = (0..rows * cols).map(|i| 0.5 * i as f32).collect();
            add_transposed(&src, rows, cols, &mut dst);
            for r in 0..rows {
                for j in 0..cols {
                    let want = 0.5 * (r * cols + j) as f32 + src[j * rows + r];
                    assert_eq!(dst[r * cols + j], want, "{rows}x{cols} at {r},{j}");
                }
            }
        }
    }
}

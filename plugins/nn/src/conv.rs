//! 2-D convolution and transposed convolution (NCHW, square kernels, no dilation, one group)
//! as im2col / col2im around one GEMM per block of samples, forward and backward (the
//! convolution's forward runs the direct kernel of [`crate::direct`] instead where the CPU
//! has AVX2 and FMA but not AVX-512).
//!
//! Both ops share one geometry: a *big* image `[c, h, w]` and the *small* grid `[oh, ow]` a
//! stride-`s`, padding-`p`, kernel-`k` convolution of it produces. A convolution reads the big
//! image (im2col) and writes the small grid; a transposed convolution writes the big image
//! (col2im) from the small grid. The backward of each is the other's forward plus a weight
//! GEMM.

use crate::Act;
use crate::act::{act_in_place, activate};
use crate::gemm::{M, gemm};
use crate::geom::Geom;
use crate::par::{parts, ranges, run_all, run_pull, split_by_ranges, with_scratch, zeros};
use crate::simd::dispatch;
use std::mem::MaybeUninit;
use std::sync::Mutex;

/// Columns per GEMM: samples are batched until a block has at least this many.
const TARGET_COLS: usize = 512;

/// The outputs `o < len` whose input `o * s + kk - p` lies in `0..n`, as a range.
fn valid(len: usize, n: usize, kk: usize, s: usize, p: usize) -> (usize, usize) {
    let lo = if kk >= p { 0 } else { (p - kk).div_ceil(s) };
    let hi = if n + p > kk {
        ((n - 1 + p - kk) / s + 1).min(len)
    } else {
        0
    };
    (lo.min(hi), hi)
}

/// Where one kernel tap reads or writes (see [`taps`]).
#[derive(Clone, Copy, Debug)]
struct Tap {
    /// The output rows `ylo..yhi` and columns `xlo..xhi` whose input lies in the image.
    ylo: usize,
    yhi: usize,
    xlo: usize,
    xhi: usize,
    /// The offset, in a channel's phase planes (see [`split_phases`]), of the input that
    /// output `(ylo, xlo)` reads.
    src: usize,
}

impl Tap {
    /// Whether any output of the tap lies in the image.
    fn any(&self) -> bool {
        self.ylo < self.yhi && self.xlo < self.xhi
    }
}

/// The taps `(ki, kj)` of the kernel, `ki`-major: the same for every channel and sample, so
/// computed once per image rather than once per im2col row.
fn taps(g: &Geom) -> Vec<Tap> {
    let (k, s, p) = (g.k, g.s, g.p);
    let rw = if s == 1 { g.w } else { g.w.div_ceil(s) };
    let mut out = Vec::with_capacity(k * k);
    for ki in 0..k {
        let (ylo, yhi) = valid(g.oh, g.h, ki, s, p);
        for kj in 0..k {
            let (xlo, xhi) = valid(g.ow, g.w, kj, s, p);
            let mut t = Tap {
                ylo,
                yhi,
                xlo,
                xhi,
                src: 0,
            };
            if t.any() {
                let x0 = xlo * s + kj - p;
                let (q, m0) = (x0 % s, x0 / s);
                t.src = (q * g.h + ylo * s + ki - p) * rw + m0;
            }
            out.push(t);
        }
    }
    out
}

/// Writes the im2col columns of `img` (`[c, h, w]`) into `col`: row `r` of the block starts at
/// `col[r * ld]` and holds `oh * ow` values.
pub(crate) fn im2col(g: &Geom, img: &[f32], col: &mut [f32], ld: usize) {
    if g.s == 1 {
        im2col_phased(g, img, col, ld, &mut [])
    } else {
        with_scratch([phase_len(g)], |[phases]| im2col_phased(g, img, col, ld, phases))
    }
}

/// Values in one channel's phase planes (see [`split_phases`]).
fn phase_len(g: &Geom) -> usize {
    g.s * g.h * g.w.div_ceil(g.s)
}

/// Splits a `[h, w]` plane by column index modulo `s`: value `(y, m * s + q)` goes to
/// `phases[(q * h + y) * wq + m]`, `wq = ceil(w / s)`, so that a strided run of the plane is a
/// contiguous run of one phase.
#[inline(always)]
fn split_phases(plane: &[f32], h: usize, w: usize, s: usize, phases: &mut [f32]) {
    let wq = w.div_ceil(s);
    for (y, row) in plane.chunks_exact(w).enumerate() {
        if s == 2 {
            let (even, odd) = phases.split_at_mut(h * wq);
            let (even, odd) = (&mut even[y * wq..][..wq], &mut odd[y * wq..][..wq]);
            let pairs = row.chunks_exact(2);
            if let [last] = pairs.remainder() {
                even[wq - 1] = *last;
            }
            for ((e, o), p) in even.iter_mut().zip(odd.iter_mut()).zip(pairs) {
                *e = p[0];
                *o = p[1];
            }
        } else {
            for q in 0..s.min(w) {
                let dst = &mut phases[(q * h + y) * wq..][..wq];
                for (d, v) in dst.iter_mut().zip(row[q..].iter().step_by(s)) {
                    *d = *v;
                }
            }
        }
    }
}

/// Adds phase planes (laid out as [`split_phases`] writes them) into a `[h, w]` plane.
#[inline(always)]
fn merge_phases(phases: &[f32], h: usize, w: usize, s: usize, plane: &mut [f32]) {
    let wq = w.div_ceil(s);
    for (y, row) in plane.chunks_exact_mut(w).enumerate() {
        if s == 2 {
            let (even, odd) = phases.split_at(h * wq);
            let (even, odd) = (&even[y * wq..][..wq], &odd[y * wq..][..wq]);
            let mut pairs = row.chunks_exact_mut(2);
            for ((p, e), o) in (&mut pairs).zip(even).zip(odd) {
                p[0] += e;
                p[1] += o;
            }
            if let [last] = pairs.into_remainder() {
                *last += even[wq - 1];
            }
        } else {
            for q in 0..s.min(w) {
                let src = &phases[(q * h + y) * wq..][..wq];
                for (d, v) in row[q..].iter_mut().step_by(s).zip(src) {
                    *d += v;
                }
            }
        }
    }
}

/// Copies `runs` runs of `len` values: run `i` from `src[i * ss..]` to `dst[i * ds..]`. The
/// runs of im2col are a few to a few dozen values: each is copied with fixed-size moves
/// (the last one overlapping the one before when `len` is not a multiple), chosen once for
/// all the runs, with the bounds checked once.
#[inline(always)]
fn copy_runs(dst: &mut [f32], ds: usize, src: &[f32], ss: usize, runs: usize, len: usize) {
    if runs == 0 || len == 0 {
        return;
    }
    assert!(
        (runs - 1) * ds + len <= dst.len() && (runs - 1) * ss + len <= src.len(),
        "im2col runs out of bounds"
    );
    let (d, sp) = (dst.as_mut_ptr(), src.as_ptr());
    // SAFETY: run `i` reads `src[i * ss..i * ss + len]` and writes `dst[i * ds..i * ds + len]`,
    // in bounds by the assertion; `dst` is borrowed mutably, so the two do not overlap.
    unsafe {
        let mv =
            |w: usize, i: usize, at: usize| std::ptr::copy_nonoverlapping(sp.add(i * ss + at), d.add(i * ds + at), w);
        match len {
            1..=3 => {
                for i in 0..runs {
                    for j in 0..len {
                        *d.add(i * ds + j) = *sp.add(i * ss + j);
                    }
                }
            }
            4..=7 => {
                for i in 0..runs {
                    mv(4, i, 0);
                    mv(4, i, len - 4);
                }
            }
            8..=15 => {
                for i in 0..runs {
                    mv(8, i, 0);
                    mv(8, i, len - 8);
                }
            }
            16..=31 => {
                for i in 0..runs {
                    mv(16, i, 0);
                    mv(16, i, len - 16);
                }
            }
            _ => {
                for i in 0..runs {
                    let mut j = 0;
                    while j + 16 <= len {
                        mv(16, i, j);
                        j += 16;
                    }
                    if j < len {
                        mv(16, i, len - 16);
                    }
                }
            }
        }
    }
}

/// `dst[i * ds..][..len] += src[i * ss..][..len]` for each run `i < runs`: the runs of col2im,
/// in blocks of 8 and 4 and single values, with the bounds checked once.
#[inline(always)]
fn add_runs(dst: &mut [f32], ds: usize, src: &[f32], ss: usize, runs: usize, len: usize) {
    if runs == 0 || len == 0 {
        return;
    }
    assert!(
        (runs - 1) * ds + len <= dst.len() && (runs - 1) * ss + len <= src.len(),
        "col2im runs out of bounds"
    );
    let (d, sp) = (dst.as_mut_ptr(), src.as_ptr());
    let (n8, n4) = (len / 8 * 8, len / 4 * 4);
    for i in 0..runs {
        // SAFETY: run `i` reads `src[i * ss..i * ss + len]` and updates
        // `dst[i * ds..i * ds + len]`, in bounds by the assertion; `dst` is borrowed mutably,
        // so the two do not overlap.
        unsafe {
            let (d, sp) = (d.add(i * ds), sp.add(i * ss));
            let mut j = 0;
            while j < n8 {
                for t in 0..8 {
                    *d.add(j + t) += *sp.add(j + t);
                }
                j += 8;
            }
            if j < n4 {
                for t in 0..4 {
                    *d.add(j + t) += *sp.add(j + t);
                }
                j += 4;
            }
            while j < len {
                *d.add(j) += *sp.add(j);
                j += 1;
            }
        }
    }
}

dispatch! {
    /// [`im2col`], strided reads made contiguous: each channel is first split by column index
    /// modulo the stride ([`split_phases`], into `phases`, at least [`phase_len`] values; unused
    /// for stride 1), so that every run of outputs copies a contiguous run of inputs.
    fn im2col_phased(g: &Geom, img: &[f32], col: &mut [f32], ld: usize, phases: &mut [f32]) {
        let s = g.s;
        let (n, ow) = (g.cols(), g.ow);
        let rw = if s == 1 { g.w } else { g.w.div_ceil(s) };
        let taps = taps(g);
        for ci in 0..g.c {
            let plane = &img[ci * g.h * g.w..][..g.h * g.w];
            let src_plane: &[f32] = if s == 1 {
                plane
            } else {
                split_phases(plane, g.h, g.w, s, phases);
                phases
            };
            for (t, tap) in taps.iter().enumerate() {
                let row = &mut col[(ci * taps.len() + t) * ld..][..n];
                if !tap.any() {
                    row.fill(0.0);
                    continue;
                }
                let Tap { ylo, yhi, xlo, xhi, src } = *tap;
                // Zeros where the tap falls in the padding, then one strided copy: output row
                // `oy` reads input row `oy * s + ki - p`, `s` rows of its phase plane further
                // for each output row.
                if ylo > 0 || yhi < g.oh {
                    row[..ylo * ow].fill(0.0);
                    row[yhi * ow..].fill(0.0);
                }
                if xlo > 0 || xhi < ow {
                    for oy in ylo..yhi {
                        row[oy * ow..][..xlo].fill(0.0);
                        row[oy * ow + xhi..(oy + 1) * ow].fill(0.0);
                    }
                }
                copy_runs(&mut row[ylo * ow + xlo..], ow, &src_plane[src..], s * rw, yhi - ylo, xhi - xlo);
            }
        }
    }
}

/// Adds the im2col columns in `col` (laid out as [`im2col`] writes them) back into `img`.
pub(crate) fn col2im(g: &Geom, col: &[f32], ld: usize, img: &mut [f32]) {
    if g.s == 1 {
        col2im_phased(g, col, ld, img, &mut [])
    } else {
        with_scratch([phase_len(g)], |[phases]| col2im_phased(g, col, ld, img, phases))
    }
}

dispatch! {
    /// [`col2im`], strided writes made contiguous: the runs are added into phase planes (at
    /// least [`phase_len`] values; unused for stride 1), which are then merged into each
    /// channel ([`merge_phases`]).
    fn col2im_phased(g: &Geom, col: &[f32], ld: usize, img: &mut [f32], phases: &mut [f32]) {
        let s = g.s;
        let rw = if s == 1 { g.w } else { g.w.div_ceil(s) };
        let taps = taps(g);
        for ci in 0..g.c {
            let plane = &mut img[ci * g.h * g.w..][..g.h * g.w];
            let acc: &mut [f32] = if s == 1 {
                plane
            } else {
                phases.fill(0.0);
                phases
            };
            for (t, tap) in taps.iter().enumerate() {
                if !tap.any() {
                    continue;
                }
                let Tap { ylo, yhi, xlo, xhi, src } = *tap;
                let row = &col[(ci * taps.len() + t) * ld..][..g.cols()];
                add_runs(&mut acc[src..], s * rw, &row[ylo * g.ow + xlo..], g.ow, yhi - ylo, xhi - xlo);
            }
            if s != 1 {
                merge_phases(phases, g.h, g.w, s, &mut img[ci * g.h * g.w..][..g.h * g.w]);
            }
        }
    }
}

/// Copies `nb` samples of `[c, n]` (consecutive in `src`) into a `[c, nb * n]` block.
fn gather(src: &[f32], c: usize, n: usize, nb: usize, dst: &mut [f32]) {
    for j in 0..nb {
        for ci in 0..c {
            dst[ci * nb * n + j * n..][..n].copy_from_slice(&src[(j * c + ci) * n..][..n]);
        }
    }
}

/// `v`, every value of which has been written, as plain values.
pub(crate) fn written(v: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    // SAFETY: the callers write every value of `v` first (`MaybeUninit<f32>` has the layout
    // of `f32`).
    unsafe { &mut *(v as *mut [MaybeUninit<f32>] as *mut [f32]) }
}

/// `v` viewed as possibly uninitialised values, for a function that only writes them.
fn writable(v: &mut [f32]) -> &mut [MaybeUninit<f32>] {
    // SAFETY: same layout; the view is only written with initialised values.
    unsafe { &mut *(v as *mut [f32] as *mut [MaybeUninit<f32>]) }
}

dispatch! {
    /// The inverse of [`gather`], adding `bias[ci]` to every value when given and applying
    /// `act` to each plane while it is in cache.
    /// `dst` may start uninitialised: every value of it is written.
    fn scatter(block: &[f32], c: usize, n: usize, nb: usize, bias: Option<&[f32]>, act: Act, dst: &mut [MaybeUninit<f32>]) {
        for j in 0..nb {
            for ci in 0..c {
                let out = &mut dst[(j * c + ci) * n..][..n];
                let src = &block[ci * nb * n + j * n..][..n];
                match bias {
                    Some(b) => {
                        let bc = b[ci];
                        out.iter_mut().zip(src).for_each(|(o, v)| {
                            o.write(v + bc);
                        });
                    }
                    None => out.iter_mut().zip(src).for_each(|(o, &v)| {
                        o.write(v);
                    }),
                }
                act_in_place(act, written(out));
            }
        }
    }
}

/// Per-channel sums of `[batch, c, n]`: partial sums per part of the batch (in parallel when
/// large), added in part order.
fn channel_sums(dy: &[f32], c: usize, n: usize) -> Vec<f32> {
    let b = dy.len() / (c * n).max(1);
    let rs = ranges(b, parts(4 * dy.len(), b));
    let partial: Vec<Mutex<Vec<f64>>> = rs.iter().map(|_| Mutex::new(vec![0f64; c])).collect();
    run_pull(rs.iter().cloned().enumerate().collect(), |_, (part, r)| {
        let mut db = partial[part].lock().expect("partial lock");
        for (i, plane) in dy[r.start * c * n..r.end * c * n].chunks_exact(n).enumerate() {
            db[i % c] += crate::simd::sum(plane);
        }
    });
    let mut db = vec![0f64; c];
    for p in partial {
        db.iter_mut()
            .zip(p.into_inner().expect("partial lock"))
            .for_each(|(a, b)| *a += b);
    }
    db.into_iter().map(|v| v as f32).collect()
}

/// Samples per GEMM block.
fn block(cols: usize, avail: usize) -> usize {
    TARGET_COLS.div_ceil(cols.max(1)).clamp(1, avail.max(1))
}

/// Parts of a backward: as for any op, but fewer when the per-part weight-gradient buffers
/// (`wlen` values each) would add up to more than 1M values. Each part has its own buffer,
/// summed in part order, so the result does not depend on which thread ran which part.
fn bwd_parts(flops: usize, b: usize, wlen: usize) -> usize {
    let p = parts(flops, b);
    if wlen > 0 && wlen * p > 1 << 20 {
        p.min(crate::par::threads()).max(1)
    } else {
        p
    }
}

/// Sums `parts` consecutive buffers of `len` values into the first and returns it.
fn reduce(mut partials: Vec<f32>, len: usize) -> Vec<f32> {
    let (first, rest) = partials.split_at_mut(len);
    for other in rest.chunks_exact(len) {
        first.iter_mut().zip(other).for_each(|(a, b)| *a += b);
    }
    partials.truncate(len);
    partials
}

/// Convolution forward: `x [b, g.c, g.h, g.w]`, `w [cout, g.c, k, k]`, `bias [cout]` to
/// `y [b, cout, g.oh, g.ow]`, then `act`: the direct kernel ([`crate::direct`]) on a CPU with
/// AVX2 and FMA but not AVX-512, im2col and GEMM ([`conv2d_fwd_im2col`]) elsewhere.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv2d_fwd(x: &[f32], w: &[f32], bias: &[f32], b: usize, g: Geom, cout: usize, act: Act) -> Vec<f32> {
    if crate::direct::preferred() {
        crate::direct::conv2d_fwd(x, w, bias, b, g, cout, act)
    } else {
        conv2d_fwd_im2col(x, w, bias, b, g, cout, act)
    }
}

/// [`conv2d_fwd`] as im2col and GEMM, blocks of samples at a time.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv2d_fwd_im2col(
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    b: usize,
    g: Geom,
    cout: usize,
    act: Act,
) -> Vec<f32> {
    let (n, kk, img) = (g.cols(), g.rows(), g.img());
    // Every value of `y` is written below (bias then GEMM, or the scatter), so it is not
    // zeroed first: a pass over the layer's output saved.
    let mut y: Vec<MaybeUninit<f32>> = Vec::with_capacity(b * cout * n);
    // SAFETY: `MaybeUninit` values need no initialisation.
    unsafe { y.set_len(b * cout * n) };
    let rs = ranges(b, parts(2 * b * cout * n * kk, b));
    let items: Vec<_> = rs.iter().cloned().zip(split_by_ranges(&mut y, &rs, cout * n)).collect();
    run_all(items, |(range, ych)| {
        let nbm = block(n, range.len());
        with_scratch([kk * nbm * n, cout * nbm * n], |[col, tmp]| {
            let mut n0 = range.start;
            while n0 < range.end {
                let nb = nbm.min(range.end - n0);
                let ld = nb * n;
                for j in 0..nb {
                    im2col(&g, &x[(n0 + j) * img..][..img], &mut col[j * n..], ld);
                }
                let out = &mut ych[(n0 - range.start) * cout * n..][..nb * cout * n];
                if nb == 1 {
                    for (co, plane) in out.chunks_exact_mut(n).enumerate() {
                        plane.iter_mut().for_each(|v| {
                            v.write(bias[co]);
                        });
                    }
                    let out = written(out);
                    gemm(cout, n, kk, out, n, M::rows(w, kk), M::rows(col, ld), true, 1);
                    activate(act, out);
                } else {
                    gemm(cout, ld, kk, tmp, ld, M::rows(w, kk), M::rows(col, ld), false, 1);
                    scatter(tmp, cout, n, nb, Some(bias), act, out);
                }
                n0 += nb;
            }
        });
    });
    let mut y = std::mem::ManuallyDrop::new(y);
    // SAFETY: the parts cover every sample, and each writes every value of its samples; the
    // allocation is handed over whole (same layout, length and capacity).
    unsafe { Vec::from_raw_parts(y.as_mut_ptr().cast::<f32>(), y.len(), y.capacity()) }
}

/// Which gradients to compute.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Need {
    pub x: bool,
    pub w: bool,
    pub b: bool,
}

/// Convolution backward from `dy [b, cout, g.oh, g.ow]`: `(dx, dw, db)` as asked for.
#[allow(clippy::type_complexity)]
pub(crate) fn conv2d_bwd(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    b: usize,
    g: Geom,
    cout: usize,
    need: Need,
) -> (Option<Vec<f32>>, Option<Vec<f32>>, Option<Vec<f32>>) {
    let (n, kk, img) = (g.cols(), g.rows(), g.img());
    let db = need.b.then(|| channel_sums(dy, cout, n));
    if !need.x && !need.w {
        return (None, None, db);
    }
    let flops = 2 * b * cout * n * kk * (usize::from(need.x) + usize::from(need.w));
    let wlen = if need.w { cout * kk } else { 0 };
    let rs = ranges(b, bwd_parts(flops, b, wlen));
    let mut dx = zeros(if need.x { b * img } else { 0 });
    let mut dw = vec![0f32; wlen * rs.len()];
    let dxs = if need.x {
        split_by_ranges(&mut dx, &rs, img).into_iter().map(Some).collect()
    } else {
        rs.iter().map(|_| None).collect::<Vec<_>>()
    };
    let dws: Vec<Mutex<&mut [f32]>> = dw.chunks_mut(wlen.max(1)).map(Mutex::new).collect();
    let items: Vec<_> = rs.iter().cloned().zip(dxs).enumerate().collect();
    run_pull(items, |_, (part, (range, mut dxc))| {
        let mut dwg = if need.w {
            Some(dws[part].lock().expect("partial lock"))
        } else {
            None
        };
        let mut dwc: Option<&mut [f32]> = dwg.as_deref_mut().map(|d| &mut **d);
        let nbm = block(n, range.len());
        with_scratch([kk * nbm * n, cout * nbm * n], |[col, dyb]| {
            let mut n0 = range.start;
            while n0 < range.end {
                let nb = nbm.min(range.end - n0);
                let ld = nb * n;
                let dys = &dy[n0 * cout * n..][..nb * cout * n];
                let dyb: &[f32] = if nb == 1 {
                    dys
                } else {
                    gather(dys, cout, n, nb, dyb);
                    dyb
                };
                if let Some(dwc) = dwc.as_deref_mut().filter(|d| !d.is_empty()) {
                    for j in 0..nb {
                        im2col(&g, &x[(n0 + j) * img..][..img], &mut col[j * n..], ld);
                    }
                    gemm(cout, kk, ld, dwc, kk, M::rows(dyb, ld), M::t(col, ld), true, 1);
                }
                if let Some(dxc) = dxc.as_deref_mut() {
                    gemm(kk, ld, cout, col, ld, M::t(w, kk), M::rows(dyb, ld), false, 1);
                    for j in 0..nb {
                        col2im(&g, &col[j * n..], ld, &mut dxc[(n0 - range.start + j) * img..][..img]);
                    }
                }
                n0 += nb;
            }
        });
    });
    drop(dws);
    let dw = need.w.then(|| reduce(dw, wlen));
    (need.x.then_some(dx), dw, db)
}

/// Transposed convolution forward: `x [b, cin, g.oh, g.ow]`, `w [cin, g.c, k, k]`,
/// `bias [g.c]` to `y [b, g.c, g.h, g.w]`, then `act`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv_t_fwd(x: &[f32], w: &[f32], bias: &[f32], b: usize, g: Geom, cin: usize, act: Act) -> Vec<f32> {
    let (n, kk, img) = (g.cols(), g.rows(), g.img());
    let mut y = zeros(b * img);
    let plane = g.h * g.w;
    let rs = ranges(b, parts(2 * b * cin * n * kk, b));
    let items: Vec<_> = rs.iter().cloned().zip(split_by_ranges(&mut y, &rs, img)).collect();
    run_all(items, |(range, ych)| {
        let nbm = block(n, range.len());
        with_scratch([kk * nbm * n, cin * nbm * n], |[col, xb]| {
            let mut n0 = range.start;
            while n0 < range.end {
                let nb = nbm.min(range.end - n0);
                let ld = nb * n;
                let xs = &x[n0 * cin * n..][..nb * cin * n];
                let xb: &[f32] = if nb == 1 {
                    xs
                } else {
                    gather(xs, cin, n, nb, xb);
                    xb
                };
                gemm(kk, ld, cin, col, ld, M::t(w, kk), M::rows(xb, ld), false, 1);
                for j in 0..nb {
                    let out = &mut ych[(n0 - range.start + j) * img..][..img];
                    for (co, p) in out.chunks_exact_mut(plane).enumerate() {
                        p.fill(bias[co]);
                    }
                    col2im(&g, &col[j * n..], ld, out);
                    activate(act, out);
                }
                n0 += nb;
            }
        });
    });
    y
}

/// Transposed convolution backward from `dy [b, g.c, g.h, g.w]`: `(dx, dw, db)` as asked for.
#[allow(clippy::type_complexity)]
pub(crate) fn conv_t_bwd(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    b: usize,
    g: Geom,
    cin: usize,
    need: Need,
) -> (Option<Vec<f32>>, Option<Vec<f32>>, Option<Vec<f32>>) {
    let (n, kk, img) = (g.cols(), g.rows(), g.img());
    let db = need.b.then(|| channel_sums(dy, g.c, g.h * g.w));
    if !need.x && !need.w {
        return (None, None, db);
    }
    let flops = 2 * b * cin * n * kk * (usize::from(need.x) + usize::from(need.w));
    let wlen = if need.w { cin * kk } else { 0 };
    let rs = ranges(b, bwd_parts(flops, b, wlen));
    let mut dx = zeros(if need.x { b * cin * n } else { 0 });
    let mut dw = vec![0f32; wlen * rs.len()];
    let dxs = if need.x {
        split_by_ranges(&mut dx, &rs, cin * n).into_iter().map(Some).collect()
    } else {
        rs.iter().map(|_| None).collect::<Vec<_>>()
    };
    let dws: Vec<Mutex<&mut [f32]>> = dw.chunks_mut(wlen.max(1)).map(Mutex::new).collect();
    let items: Vec<_> = rs.iter().cloned().zip(dxs).enumerate().collect();
    run_pull(items, |_, (part, (range, mut dxc))| {
        let mut dwg = if need.w {
            Some(dws[part].lock().expect("partial lock"))
        } else {
            None
        };
        let mut dwc: Option<&mut [f32]> = dwg.as_deref_mut().map(|d| &mut **d);
        let nbm = block(n, range.len());
        with_scratch([kk * nbm * n, cin * nbm * n], |[col, blk]| {
            let mut n0 = range.start;
            while n0 < range.end {
                let nb = nbm.min(range.end - n0);
                let ld = nb * n;
                for j in 0..nb {
                    im2col(&g, &dy[(n0 + j) * img..][..img], &mut col[j * n..], ld);
                }
                if let Some(dxc) = dxc.as_deref_mut() {
                    let out = &mut dxc[(n0 - range.start) * cin * n..][..nb * cin * n];
                    if nb == 1 {
                        gemm(cin, n, kk, out, n, M::rows(w, kk), M::rows(col, ld), false, 1);
                    } else {
                        gemm(cin, ld, kk, blk, ld, M::rows(w, kk), M::rows(col, ld), false, 1);
                        scatter(blk, cin, n, nb, None, Act::Identity, writable(out));
                    }
                }
                if let Some(dwc) = dwc.as_deref_mut().filter(|d| !d.is_empty()) {
                    let xs = &x[n0 * cin * n..][..nb * cin * n];
                    let xb: &[f32] = if nb == 1 {
                        xs
                    } else {
                        gather(xs, cin, n, nb, blk);
                        blk
                    };
                    gemm(cin, kk, ld, dwc, kk, M::rows(xb, ld), M::t(col, ld), true, 1);
                }
                n0 += nb;
            }
        });
    });
    drop(dws);
    let dw = need.w.then(|| reduce(dw, wlen));
    (need.x.then_some(dx), dw, db)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strided_runs_copy_and_add_every_length() {
        for len in 0..70 {
            for runs in [1usize, 3] {
                let (ss, ds) = (len + 3, len + 2);
                let src: Vec<f32> = (0..runs * ss + 1).map(|i| i as f32 + 0.5).collect();
                let mut dst = vec![-1.0f32; runs * ds + 1];
                copy_runs(&mut dst[1..], ds, &src[2..], ss, runs, len);
                let in_run = |i: usize| i >= 1 && (i - 1) % ds < len && (i - 1) / ds < runs;
                for (i, &v) in dst.iter().enumerate() {
                    if in_run(i) {
                        let (r, j) = ((i - 1) / ds, (i - 1) % ds);
                        assert_eq!(v, src[2 + r * ss + j], "len {len} runs {runs}: copy at {i}");
                    } else {
                        assert_eq!(v, -1.0, "len {len} runs {runs}: wrote outside the runs at {i}");
                    }
                }
                let before = dst.clone();
                add_runs(&mut dst[1..], ds, &src, ss, runs, len);
                for (i, (&v, &b)) in dst.iter().zip(&before).enumerate() {
                    if in_run(i) {
                        let (r, j) = ((i - 1) / ds, (i - 1) % ds);
                        assert_eq!(v, b + src[r * ss + j], "len {len} runs {runs}: add at {i}");
                    } else {
                        assert_eq!(v, b, "len {len} runs {runs}: added outside the runs at {i}");
                    }
                }
            }
        }
    }

    #[test]
    fn phase_split_and_merge_invert_each_other() {
        for s in 1usize..4 {
            for (h, w) in [(1usize, 1usize), (3, 5), (4, 8), (7, 31), (2, 2)] {
                let plane: Vec<f32> = (0..h * w).map(|i| i as f32).collect();
                let mut phases = vec![f32::NAN; s * h * w.div_ceil(s)];
                split_phases(&plane, h, w, s, &mut phases);
                let wq = w.div_ceil(s);
                for y in 0..h {
                    for x in 0..w {
                        assert_eq!(
                            phases[((x % s) * h + y) * wq + x / s],
                            plane[y * w + x],
                            "s {s} {h}x{w} at {y},{x}"
                        );
                    }
                }
                let mut back = vec![1.0f32; h * w];
                merge_phases(&phases, h, w, s, &mut back);
                for (b, p) in back.iter().zip(&plane) {
                    assert_eq!(*b, p + 1.0, "s {s} {h}x{w}: merge adds every value once");
                }
            }
        }
    }

    #[test]
    fn valid_ranges_match_a_scan() {
        for n in 1usize..9 {
            for k in 1..5 {
                for s in 1..4 {
                    for p in 0..3 {
                        let len = (n + 2 * p).saturating_sub(k) / s + 2;
                        for kk in 0..k {
                            let (lo, hi) = valid(len, n, kk, s, p);
                            for o in 0..len {
                                let i = (o * s + kk) as isize - p as isize;
                                let inside = i >= 0 && (i as usize) < n;
                                assert_eq!(inside, o >= lo && o < hi, "n {n} k {k} s {s} p {p} kk {kk} o {o}");
                            }
                        }
                    }
                }
            }
        }
    }
}

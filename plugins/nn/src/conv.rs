//! 2-D convolution and transposed convolution (NCHW, square kernels, no dilation, one group)
//! as im2col / col2im around one GEMM per block of samples, forward and backward.
//!
//! Both ops share one geometry: a *big* image `[c, h, w]` and the *small* grid `[oh, ow]` a
//! stride-`s`, padding-`p`, kernel-`k` convolution of it produces. A convolution reads the big
//! image (im2col) and writes the small grid; a transposed convolution writes the big image
//! (col2im) from the small grid. The backward of each is the other's forward plus a weight
//! GEMM.

use crate::gemm::{M, gemm};
use crate::par::{parts, ranges, run_all, run_pull, split_by_ranges, with_scratch};
use crate::simd::dispatch;
use std::sync::Mutex;

/// Columns per GEMM: samples are batched until a block has at least this many.
const TARGET_COLS: usize = 512;

/// Geometry of a convolution of a `[c, h, w]` image to an `[oh, ow]` grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Geom {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub oh: usize,
    pub ow: usize,
    pub k: usize,
    pub s: usize,
    pub p: usize,
}

impl Geom {
    /// im2col rows: `c * k * k`.
    pub fn rows(&self) -> usize {
        self.c * self.k * self.k
    }

    /// im2col columns per sample: `oh * ow`.
    pub fn cols(&self) -> usize {
        self.oh * self.ow
    }

    /// Values in one big image.
    pub fn img(&self) -> usize {
        self.c * self.h * self.w
    }
}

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

/// Writes the im2col columns of `img` (`[c, h, w]`) into `col`: row `r` of the block starts at
/// `col[r * ld]` and holds `oh * ow` values.
pub(crate) fn im2col(g: &Geom, img: &[f32], col: &mut [f32], ld: usize) {
    if g.s == 1 {
        im2col_phased(g, img, col, ld, &mut [])
    } else {
        with_scratch([g.h * (g.w + g.s)], |[phases]| im2col_phased(g, img, col, ld, phases))
    }
}

dispatch! {
    /// [`im2col`], strided reads made contiguous: each channel's columns are first split by
    /// their index modulo the stride (`phases`, at least `h * (w + s)` values; unused for
    /// stride 1), so that every run of outputs copies a contiguous run of inputs.
    fn im2col_phased(g: &Geom, img: &[f32], col: &mut [f32], ld: usize, phases: &mut [f32]) {
        let (k, s, p) = (g.k, g.s, g.p);
        let n = g.cols();
        let wq = g.w.div_ceil(s);
        for ci in 0..g.c {
            let plane = &img[ci * g.h * g.w..][..g.h * g.w];
            let src_plane: &[f32] = if s == 1 {
                plane
            } else {
                for (y, row) in plane.chunks_exact(g.w).enumerate() {
                    for q in 0..s.min(g.w) {
                        let dst = &mut phases[(q * g.h + y) * wq..][..wq];
                        for (m, d) in dst.iter_mut().enumerate().take((g.w - q).div_ceil(s)) {
                            *d = row[m * s + q];
                        }
                    }
                }
                phases
            };
            let rw = if s == 1 { g.w } else { wq };
            for ki in 0..k {
                let (ylo, yhi) = valid(g.oh, g.h, ki, s, p);
                for kj in 0..k {
                    let (xlo, xhi) = valid(g.ow, g.w, kj, s, p);
                    let r = (ci * k + ki) * k + kj;
                    let row = &mut col[r * ld..][..n];
                    for oy in 0..g.oh {
                        let dst = &mut row[oy * g.ow..][..g.ow];
                        if oy < ylo || oy >= yhi || xlo >= xhi {
                            dst.fill(0.0);
                            continue;
                        }
                        let iy = oy * s + ki - p;
                        dst[..xlo].fill(0.0);
                        dst[xhi..].fill(0.0);
                        let x0 = xlo * s + kj - p;
                        let (q, m0) = (x0 % s, x0 / s);
                        let src = &src_plane[(q * g.h + iy) * rw + m0..][..xhi - xlo];
                        dst[xlo..xhi].copy_from_slice(src);
                    }
                }
            }
        }
    }
}

dispatch! {
    /// Adds the im2col columns in `col` (laid out as [`im2col`] writes them) back into `img`.
    pub(crate) fn col2im(g: &Geom, col: &[f32], ld: usize, img: &mut [f32]) {
        let (k, s, p) = (g.k, g.s, g.p);
        for ci in 0..g.c {
            let plane = &mut img[ci * g.h * g.w..][..g.h * g.w];
            for ki in 0..k {
                let (ylo, yhi) = valid(g.oh, g.h, ki, s, p);
                for kj in 0..k {
                    let (xlo, xhi) = valid(g.ow, g.w, kj, s, p);
                    if xlo >= xhi {
                        continue;
                    }
                    let r = (ci * k + ki) * k + kj;
                    let row = &col[r * ld..][..g.cols()];
                    for oy in ylo..yhi {
                        let iy = oy * s + ki - p;
                        let dst = &mut plane[iy * g.w..][..g.w];
                        let src = &row[oy * g.ow + xlo..oy * g.ow + xhi];
                        let x0 = xlo * s + kj - p;
                        match s {
                            1 => {
                                for (d, v) in dst[x0..x0 + src.len()].iter_mut().zip(src) {
                                    *d += v;
                                }
                            }
                            2 => {
                                let dst = &mut dst[x0..x0 + 2 * src.len() - 1];
                                for (j, v) in src.iter().enumerate() {
                                    dst[2 * j] += v;
                                }
                            }
                            _ => {
                                for (j, v) in src.iter().enumerate() {
                                    dst[x0 + j * s] += v;
                                }
                            }
                        }
                    }
                }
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

/// The inverse of [`gather`], adding `bias[ci]` to every value when given.
fn scatter(block: &[f32], c: usize, n: usize, nb: usize, bias: Option<&[f32]>, dst: &mut [f32]) {
    for j in 0..nb {
        for ci in 0..c {
            let out = &mut dst[(j * c + ci) * n..][..n];
            let src = &block[ci * nb * n + j * n..][..n];
            match bias {
                Some(b) => out.iter_mut().zip(src).for_each(|(o, v)| *o = v + b[ci]),
                None => out.copy_from_slice(src),
            }
        }
    }
}

/// Per-channel sums of `[batch, c, n]`.
fn channel_sums(dy: &[f32], c: usize, n: usize) -> Vec<f32> {
    let mut db = vec![0f64; c];
    for (i, plane) in dy.chunks_exact(n).enumerate() {
        db[i % c] += crate::simd::sum(plane);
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
/// `y [b, cout, g.oh, g.ow]`.
pub(crate) fn conv2d_fwd(x: &[f32], w: &[f32], bias: &[f32], b: usize, g: Geom, cout: usize) -> Vec<f32> {
    let (n, kk, img) = (g.cols(), g.rows(), g.img());
    let mut y = vec![0f32; b * cout * n];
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
                        plane.fill(bias[co]);
                    }
                    gemm(cout, n, kk, out, n, M::rows(w, kk), M::rows(col, ld), true, 1);
                } else {
                    gemm(cout, ld, kk, tmp, ld, M::rows(w, kk), M::rows(col, ld), false, 1);
                    scatter(tmp, cout, n, nb, Some(bias), out);
                }
                n0 += nb;
            }
        });
    });
    y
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
    let mut dx = vec![0f32; if need.x { b * img } else { 0 }];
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
/// `bias [g.c]` to `y [b, g.c, g.h, g.w]`.
pub(crate) fn conv_t_fwd(x: &[f32], w: &[f32], bias: &[f32], b: usize, g: Geom, cin: usize) -> Vec<f32> {
    let (n, kk, img) = (g.cols(), g.rows(), g.img());
    let mut y = vec![0f32; b * img];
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
    let mut dx = vec![0f32; if need.x { b * cin * n } else { 0 }];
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
                        scatter(blk, cin, n, nb, None, out);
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

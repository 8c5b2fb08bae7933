//! Direct convolution forward for AVX2+FMA CPUs: the GEMM's microkernel reading its right-hand
//! operand straight from the image through a table of offsets, instead of from an im2col
//! matrix that the GEMM then packs again.
//!
//! A tile is 16 output channels by 6 output positions, 12 accumulators of 8 lanes. For each of
//! the `K = c * k * k` kernel taps it loads the 16 channels' weights of the tap (packed
//! `[cout / 16][K][16]`) and broadcasts the input each of the 6 positions reads there, as the
//! `gemm` crate's own 16x6 AVX2 microkernel does with a packed panel. The 6 positions are
//! any 6 of the block (they run on across output rows and samples), so a small grid (the
//! encoder's last layer has 2x2 outputs) fills its tiles as well as a large one. The input of
//! position `q` at tap `t` is `x[pos[q] + tap[t]]`: with no padding every input a tap reads
//! lies in the image, so the loop has no bounds to check; a padded convolution first copies
//! its input into a zero-bordered image.
//!
//! Each output is one sum over the taps in a fixed order, whatever the threads: the same bits
//! on any number of threads.

use crate::Act;
use crate::act::activate;
use crate::geom::Geom;
use crate::par::{parts, ranges, run_all, with_scratch};
use std::mem::MaybeUninit;
use std::ops::Range;

/// Output channels per tile.
const MR: usize = 16;
/// Output positions per tile.
const NR: usize = 6;
/// Tiles of positions whose inputs are reused across all the channel blocks before the
/// next ones: 16 tiles of 6 positions read a few tens of KiB of the image (in L1/L2).
const CHUNK_TILES: usize = 16;

/// Whether this CPU can run the direct kernel (AVX2 and FMA).
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the convolution forward takes the direct kernel here: where it runs and the CPU
/// has no AVX-512. The kernel is AVX2; on an AVX-512 CPU the `gemm` crate's 512-bit kernels
/// behind im2col keep the forward, as measured there before this kernel existed (the direct
/// kernel has not been measured on such a CPU).
pub(crate) fn preferred() -> bool {
    available() && {
        #[cfg(target_arch = "x86_64")]
        {
            !std::is_x86_feature_detected!("avx512f")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }
}

/// `w [cout, K]` as `[cout.div_ceil(16)][K][16]`, the missing channels of the last block 0:
/// block `cb` of `out` (one of `out.chunks_exact_mut(kk * 16)`).
fn pack_block(w: &[f32], cout: usize, kk: usize, cb: usize, block: &mut [f32]) {
    assert!(block.len() == kk * MR && w.len() == cout * kk && cb * MR < cout);
    let c0 = cb * MR;
    let rows = MR.min(cout - c0);
    let mut t0 = 0;
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: the CPU has AVX2 (checked); the function reads rows `c0..c0 + rows` of
        // `w` and writes `block`, whose sizes were checked above.
        unsafe { pack_avx2(w, kk, c0, rows, block) };
        t0 = kk / 8 * 8;
    }
    for t in t0..kk {
        for r in 0..MR {
            block[t * MR + r] = if r < rows { w[(c0 + r) * kk + t] } else { 0.0 };
        }
    }
}

/// The taps `0..kk / 8 * 8` of [`pack_block`], 8 x 8 transposes at a time.
///
/// # Safety
/// The CPU has AVX2; `w` has rows `c0..c0 + rows` of `kk` values, `rows <= 16`, and `block`
/// `kk * 16` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn pack_avx2(w: &[f32], kk: usize, c0: usize, rows: usize, block: &mut [f32]) {
    use std::arch::x86_64::*;
    let (wp, bp) = (w.as_ptr(), block.as_mut_ptr());
    for t in (0..kk / 8 * 8).step_by(8) {
        for half in 0..2 {
            // SAFETY: rows `c0 + half * 8 + i < c0 + rows` and taps `t..t + 8 <= kk` lie in
            // `w`; the stores go to taps `t..t + 8` of `block`.
            unsafe {
                let v: [__m256; 8] = std::array::from_fn(|i| {
                    let r = half * 8 + i;
                    if r < rows {
                        _mm256_loadu_ps(wp.add((c0 + r) * kk + t))
                    } else {
                        _mm256_setzero_ps()
                    }
                });
                for (i, col) in transpose8(v).into_iter().enumerate() {
                    _mm256_storeu_ps(bp.add((t + i) * MR + half * 8), col);
                }
            }
        }
    }
}

/// Copies `x [b, c, h, w]` into a zero-bordered `[b, c, h + 2p, w + 2p]`.
fn pad(x: &[f32], b: usize, g: &Geom, out: &mut [f32]) {
    let (p, hp, wp) = (g.p, g.h + 2 * g.p, g.w + 2 * g.p);
    out.iter_mut().for_each(|v| *v = 0.0);
    for (i, plane) in x.chunks_exact(g.h * g.w).take(b * g.c).enumerate() {
        let dst = &mut out[i * hp * wp..][..hp * wp];
        for (y, row) in plane.chunks_exact(g.w).enumerate() {
            dst[(y + p) * wp + p..][..g.w].copy_from_slice(row);
        }
    }
}

/// Convolution forward as [`crate::conv::conv2d_fwd`], on a CPU where [`available`].
///
/// The work is split into items of a range of channel blocks by a range of samples. The
/// channel ranges are as large as fit [`PACKED_BYTES`] of packed weights, which each item
/// packs itself and keeps in cache while it sweeps its samples; the samples are split only as
/// far as needed to give the threads enough items, so each weight is packed about once.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv2d_fwd(x: &[f32], w: &[f32], bias: &[f32], b: usize, g: Geom, cout: usize, act: Act) -> Vec<f32> {
    assert!(available(), "the direct convolution needs AVX2 and FMA");
    let (n, kk) = (g.cols(), g.rows());
    assert_eq!(x.len(), b * g.img(), "conv input size");
    assert_eq!(w.len(), cout * kk, "conv weight size");
    assert_eq!(bias.len(), cout, "conv bias size");
    let mut y: Vec<MaybeUninit<f32>> = Vec::with_capacity(b * cout * n);
    // SAFETY: `MaybeUninit` values need no initialisation.
    unsafe { y.set_len(b * cout * n) };
    if b * cout * n > 0 {
        let (hp, wp) = (g.h + 2 * g.p, g.w + 2 * g.p);
        let img = g.c * hp * wp;
        let blocks = cout.div_ceil(MR);
        let per_range = (PACKED_BYTES / (kk * MR * 4)).clamp(1, blocks);
        let cranges = ranges(blocks, blocks.div_ceil(per_range));
        let wanted = parts(2 * b * cout * n * kk, b * cranges.len());
        let sranges = ranges(b, wanted.div_ceil(cranges.len()));
        let padded = g.p > 0;
        with_scratch([if padded { b * img } else { 0 }], |[xp]| {
            let x: &[f32] = if padded {
                pad(x, b, &g, xp);
                xp
            } else {
                x
            };
            let (k, s) = (g.k, g.s);
            let taps: Vec<u32> = (0..g.c)
                .flat_map(|ci| (0..k).flat_map(move |ki| (0..k).map(move |kj| (ci * hp * wp + ki * wp + kj) as u32)))
                .collect();
            let mut bias_pk = vec![0f32; blocks * MR];
            bias_pk[..cout].copy_from_slice(bias);
            let geo = Block {
                x,
                w,
                bias: &bias_pk,
                taps: &taps,
                n,
                kk,
                cout,
                img,
                wp,
                ow: g.ow,
                s,
                act,
                y: OutPtr(y.as_mut_ptr().cast(), y.len()),
            };
            let items: Vec<_> = cranges
                .iter()
                .flat_map(|c| sranges.iter().map(move |r| (c.clone(), r.clone())))
                .collect();
            run_all(items, |(cr, sr)| geo.run(cr, sr));
        });
    }
    let mut y = std::mem::ManuallyDrop::new(y);
    // SAFETY: the items cover every (channel block, sample) pair, and each writes every value
    // of its channels of its samples; the allocation is handed over whole (same layout, length
    // and capacity).
    unsafe { Vec::from_raw_parts(y.as_mut_ptr().cast::<f32>(), y.len(), y.capacity()) }
}

/// Packed weights an item keeps in cache (with the inputs it reads, within L2).
const PACKED_BYTES: usize = 256 << 10;

/// The output, written by several items at once, each its own values.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32, usize);
// SAFETY: the items write disjoint sets of values of the output (see `Block::run`).
unsafe impl Send for OutPtr {}
// SAFETY: as above.
unsafe impl Sync for OutPtr {}

/// What every item of one convolution shares.
struct Block<'a> {
    /// The (padded) input `[b, c, hp, wp]`.
    x: &'a [f32],
    /// The weights `[cout, kk]`.
    w: &'a [f32],
    /// The biases, zero-padded to whole blocks.
    bias: &'a [f32],
    /// The input offset of each tap.
    taps: &'a [u32],
    /// Output positions per sample.
    n: usize,
    /// Taps.
    kk: usize,
    cout: usize,
    /// Values per (padded) input sample.
    img: usize,
    /// (Padded) input row length.
    wp: usize,
    ow: usize,
    s: usize,
    act: Act,
    /// `y [b, cout, n]`.
    y: OutPtr,
}

impl Block<'_> {
    /// Writes every value of the channel blocks `cr` of the samples `sr` of the output.
    fn run(&self, cr: Range<usize>, sr: Range<usize>) {
        let (n, kk, cout, x, taps) = (self.n, self.kk, self.cout, self.x, self.taps);
        let total = sr.len() * n;
        // The input offset of every output position of the part (sample, row, column).
        let src_of = |q: usize| {
            let (j, pos) = (sr.start + q / n, q % n);
            let (oy, ox) = (pos / self.ow, pos % self.ow);
            j * self.img + oy * self.s * self.wp + ox * self.s
        };
        let last = taps.iter().copied().max().unwrap_or(0) as usize;
        assert!(
            total == 0 || src_of(total - 1) + last < x.len(),
            "conv: taps read past the input"
        );
        assert!(taps.len() == kk && self.bias.len() >= cr.end * MR && cr.start * MR < cout);
        assert!(sr.end * cout * n <= self.y.1, "conv output size");
        let relu = match self.act {
            Act::Identity => Some(false),
            Act::Relu => Some(true),
            Act::Sigmoid => None,
        };
        with_scratch([cr.len() * kk * MR], |[wpk]| {
            for (cb, block) in cr.clone().zip(wpk.chunks_exact_mut(kk * MR)) {
                pack_block(self.w, cout, kk, cb, block);
            }
            let tiles = total.div_ceil(NR);
            let mut acc = [[0f32; MR]; NR];
            let mut t0 = 0;
            while t0 < tiles {
                let t1 = (t0 + CHUNK_TILES).min(tiles);
                // Past the last position, repeat it: computed, not stored. `plane`: where the
                // tile's first output is when its 6 positions are consecutive in one sample.
                let srcs: Vec<([*const f32; NR], Option<usize>)> = (t0..t1)
                    .map(|t| {
                        let q0 = t * NR;
                        let valid = NR.min(total - q0);
                        let (j, pos) = (sr.start + q0 / n, q0 % n);
                        let plane = (valid == NR && pos + NR <= n).then_some(j * cout * n + pos);
                        (
                            std::array::from_fn(|i| x[src_of(q0 + i.min(valid - 1))..].as_ptr()),
                            plane,
                        )
                    })
                    .collect();
                for (cb, wb) in cr.clone().zip(wpk.chunks_exact(kk * MR)) {
                    let c0 = cb * MR;
                    let rows = MR.min(cout - c0);
                    for t in t0..t1 {
                        let (src, plane) = &srcs[t - t0];
                        let args = (kk, taps.as_ptr(), wb.as_ptr(), src, self.bias[c0..].as_ptr());
                        match (plane, relu) {
                            (Some(at), Some(relu)) if rows == MR => {
                                // SAFETY: `available()` was checked by the caller; `wb` holds
                                // `kk` taps of MR weights, `taps` has `kk` offsets, `bias` MR
                                // values from `c0`, and every `src[i] + taps[t]` lies in `x`
                                // (checked above for the last position; offsets grow with it).
                                // The tile's 16 channels and 6 positions lie in `y`
                                // (`c0 + 16 <= cout`, `pos + 6 <= n`, sample `j < sr.end`),
                                // and no other item writes them.
                                unsafe {
                                    let out = Out::Plane {
                                        at: self.y.0.add(at + c0 * n),
                                        stride: n,
                                        relu,
                                    };
                                    tile(args, out)
                                }
                            }
                            _ => {
                                // SAFETY: as above, writing `acc`.
                                unsafe { tile(args, Out::Tile(&mut acc)) };
                                activate(self.act, acc.as_flattened_mut());
                                let q0 = t * NR;
                                for (i, a) in acc.iter().enumerate().take(NR.min(total - q0)) {
                                    let (j, pos) = (sr.start + (q0 + i) / n, (q0 + i) % n);
                                    let base = (j * cout + c0) * n + pos;
                                    for (r, &v) in a.iter().enumerate().take(rows) {
                                        // SAFETY: channel `c0 + r < cout` of sample
                                        // `j < sr.end`: in `y` (checked above), this item's.
                                        unsafe { self.y.0.add(base + r * n).write(v) };
                                    }
                                }
                            }
                        }
                    }
                }
                t0 = t1;
            }
        });
    }
}

/// Where a tile's results go.
enum Out<'a> {
    /// `acc[position][channel]`.
    Tile(&'a mut [[f32; MR]; NR]),
    /// Straight into the output planes: channel `r`, position `i` at `at + r * stride + i`,
    /// after a ReLU if `relu`.
    Plane { at: *mut f32, stride: usize, relu: bool },
}

/// The operands of [`tile`]: taps, their offsets, the packed weights `[kk][16]`, the 6
/// positions' inputs, and the 16 channels' biases.
type Args<'a> = (usize, *const u32, *const f32, &'a [*const f32; NR], *const f32);

/// One tile: `out[q][r] = bias[r] + sum_t w[t][r] * src[q][taps[t]]`.
///
/// # Safety
/// The CPU has AVX2 and FMA; `w` has `kk * 16` values, `taps` `kk`, `bias` 16, every
/// `src[q].add(taps[t])` is readable, and an [`Out::Plane`] has its 16 x 6 outputs writable.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile((kk, taps, w, src, bias): Args<'_>, out: Out<'_>) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract.
    unsafe {
        // 6 positions x 2 halves of the 16 channels: 12 accumulators, kept in registers.
        let mut lo = [_mm256_loadu_ps(bias); NR];
        let mut hi = [_mm256_loadu_ps(bias.add(8)); NR];
        for t in 0..kk {
            let o = *taps.add(t) as usize;
            let w0 = _mm256_loadu_ps(w.add(t * MR));
            let w1 = _mm256_loadu_ps(w.add(t * MR + 8));
            for q in 0..NR {
                let v = _mm256_broadcast_ss(&*src[q].add(o));
                lo[q] = _mm256_fmadd_ps(w0, v, lo[q]);
                hi[q] = _mm256_fmadd_ps(w1, v, hi[q]);
            }
        }
        match out {
            Out::Tile(acc) => {
                for q in 0..NR {
                    let p = acc[q].as_mut_ptr();
                    _mm256_storeu_ps(p, lo[q]);
                    _mm256_storeu_ps(p.add(8), hi[q]);
                }
            }
            Out::Plane { at, stride, relu } => {
                let z = _mm256_setzero_ps();
                let mut l8 = [z; 8];
                let mut h8 = [z; 8];
                l8[..NR].copy_from_slice(&lo);
                h8[..NR].copy_from_slice(&hi);
                if relu {
                    // max(0, v) is v when v is NaN (the second operand), as the reference.
                    l8.iter_mut()
                        .chain(h8.iter_mut())
                        .for_each(|v| *v = _mm256_max_ps(z, *v));
                }
                for (half, rows) in [l8, h8].into_iter().enumerate() {
                    let cols = transpose8(rows);
                    for (r, v) in cols.into_iter().enumerate() {
                        let p = at.add((half * 8 + r) * stride);
                        _mm_storeu_ps(p, _mm256_castps256_ps128(v));
                        _mm_storel_epi64(p.add(4).cast(), _mm_castps_si128(_mm256_extractf128_ps::<1>(v)));
                    }
                }
            }
        }
    }
}

/// The transpose of 8 vectors of 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn transpose8(r: [std::arch::x86_64::__m256; 8]) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}

/// Never called: [`available`] is false off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn tile(_: Args<'_>, _: Out<'_>) {
    unreachable!("the direct convolution runs on x86-64 only")
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn randv(r: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| r.random_range(-1.0..1.0)).collect()
    }

    /// The direct kernel against im2col and GEMM on random shapes: any channel count (whole and
    /// partial blocks of 16), positions that do not fill the last tile, padding, strides and
    /// each activation.
    #[test]
    fn direct_matches_im2col() {
        if !available() {
            return;
        }
        let mut r = ChaCha8Rng::seed_from_u64(5);
        for case in 0..40 {
            let k = r.random_range(1..=5usize);
            let s = r.random_range(1..=3usize);
            let p = r.random_range(0..k);
            let lo = k.saturating_sub(2 * p).max(1);
            let (h, w) = (r.random_range(lo..=lo + 13), r.random_range(lo..=lo + 13));
            let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
            let g = Geom {
                c: r.random_range(1..=9),
                h,
                w,
                oh,
                ow,
                k,
                s,
                p,
            };
            let (b, cout) = (r.random_range(1..=5), r.random_range(1..=40));
            let act = [Act::Identity, Act::Relu, Act::Sigmoid][case % 3];
            let x = randv(&mut r, b * g.img());
            let wt = randv(&mut r, cout * g.rows());
            let bias = randv(&mut r, cout);
            let got = conv2d_fwd(&x, &wt, &bias, b, g, cout, act);
            let want = crate::conv::conv2d_fwd_im2col(&x, &wt, &bias, b, g, cout, act);
            assert_eq!(got.len(), want.len());
            for (i, (a, e)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (a - e).abs() <= 1e-4 * (1.0 + e.abs()),
                    "{g:?} b {b} cout {cout} {act:?}: y[{i}] {a} vs {e}"
                );
            }
        }
    }

    /// A NaN input stays NaN through the fused ReLU of a whole tile (16 channels, 6 positions
    /// in one sample), and -0.0 stays -0.0 as in the reference.
    #[test]
    fn direct_relu_keeps_nan() {
        if !available() {
            return;
        }
        let g = Geom {
            c: 2,
            h: 8,
            w: 8,
            oh: 6,
            ow: 6,
            k: 3,
            s: 1,
            p: 0,
        };
        let mut x = vec![0.5f32; 2 * g.img()];
        x[g.img() + 9] = f32::NAN;
        let w = vec![-1.0f32; 32 * g.rows()];
        let y = conv2d_fwd(&x, &w, &[0.0; 32], 2, g, 32, Act::Relu);
        let nan = y.iter().filter(|v| v.is_nan()).count();
        // The NaN at (row 1, column 1) of sample 1 reaches 4 outputs of each of the 32 channels.
        assert_eq!(nan, 4 * 32, "NaNs after the fused ReLU");
        assert!(y[..32 * 36].iter().all(|&v| v == 0.0), "negative sums clipped to 0");
        let y = conv2d_fwd(&vec![0.0; 2 * g.img()], &w, &[-0.0; 32], 2, g, 32, Act::Relu);
        assert!(y.iter().all(|v| v.to_bits() == (-0.0f32).to_bits()), "-0.0 kept");
    }
}

//! A bounds-checked wrapper over the `gemm` crate (the GEMM candle itself uses; it picks the
//! widest SIMD kernel of the CPU at run time: AVX-512 on these machines).

/// A strided read-only matrix: element `(i, j)` is `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub(crate) struct M<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> M<'a> {
    /// A row-major matrix with row stride `rs`.
    pub fn rows(data: &'a [f32], rs: usize) -> Self {
        M { data, rs, cs: 1 }
    }

    /// The transpose of a row-major matrix with row stride `rs`.
    pub fn t(data: &'a [f32], rs: usize) -> Self {
        M { data, rs: 1, cs: rs }
    }

    fn check(&self, rows: usize, cols: usize, what: &str) {
        if rows > 0 && cols > 0 {
            let last = (rows - 1) * self.rs + (cols - 1) * self.cs;
            assert!(
                last < self.data.len(),
                "gemm: {what} of {rows}x{cols} (strides {}, {}) needs {} values, has {}",
                self.rs,
                self.cs,
                last + 1,
                self.data.len()
            );
        }
    }
}

/// `dst[m x n] (row-major, row stride dst_rs) = (accumulate ? dst : 0) + a[m x k] b[k x n]`,
/// on `threads` threads (1: the calling thread only).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    a: M<'_>,
    b: M<'_>,
    accumulate: bool,
    threads: usize,
) {
    gemm_strided(m, n, k, dst, dst_rs, 1, a, b, accumulate, threads)
}

/// As [`gemm`], with `dst` column-major (column stride `dst_cs`): element `(i, j)` at
/// `dst[i + j * dst_cs]`. The `gemm` crate's AVX2 microkernel spans 16 rows and 6 columns
/// of the column-major destination, so a product with 16 rows and many columns (the LSTM's
/// step: batch 16, 1024 gates) fills every tile this way, and runs at 92 GFLOP/s instead of
/// 67 with the rows across its 6 columns (one thread, AMD EPYC).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_cm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_cs: usize,
    a: M<'_>,
    b: M<'_>,
    accumulate: bool,
    threads: usize,
) {
    gemm_strided(m, n, k, dst, 1, dst_cs, a, b, accumulate, threads)
}

/// `dst (i, j) at dst[i * rs + j * cs]`, one of `rs`, `cs` being 1 and the other at least
/// the extent of that dimension (so no two elements share a place).
#[allow(clippy::too_many_arguments)]
fn gemm_strided(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    rs: usize,
    cs: usize,
    a: M<'_>,
    b: M<'_>,
    accumulate: bool,
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        (cs == 1 && rs >= n) || (rs == 1 && cs >= m),
        "gemm: destination elements overlap (strides {rs}, {cs} for {m}x{n})"
    );
    assert!((m - 1) * rs + (n - 1) * cs < dst.len(), "gemm: destination too small");
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst[i * rs + j * cs] = 0.0;
                }
            }
        }
        return;
    }
    a.check(m, k, "lhs");
    b.check(k, n, "rhs");
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: every index the call touches was checked above to lie inside its slice
    // (`dst`'s elements do not overlap, `a` and `b` are read only, and `dst` is borrowed
    // mutably so it cannot alias them). `gemm` computes dst = alpha * dst + beta * a * b,
    // reading dst only when `read_dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            cs as isize,
            rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_a_naive_product_with_strides_and_accumulation() {
        let (m, n, k) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        // b stored transposed: b[l][j] = bt[j * k + l]
        let bt: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut dst = vec![1.0f32; m * (n + 2)];
        gemm(m, n, k, &mut dst, n + 2, M::rows(&a, k), M::t(&bt, k), true, 1);
        for i in 0..m {
            for j in 0..n {
                let want: f32 = 1.0 + (0..k).map(|l| a[i * k + l] * bt[j * k + l]).sum::<f32>();
                assert!((dst[i * (n + 2) + j] - want).abs() < 1e-5);
            }
            assert_eq!(dst[i * (n + 2) + n], 1.0, "padding untouched");
        }
    }

    #[test]
    fn column_major_destination_matches_row_major() {
        let (m, n, k) = (16, 37, 9);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut rm = vec![0.25f32; m * n];
        gemm(m, n, k, &mut rm, n, M::rows(&a, k), M::rows(&b, n), true, 1);
        let mut cm = vec![0.25f32; (m + 3) * n];
        gemm_cm(m, n, k, &mut cm, m + 3, M::rows(&a, k), M::rows(&b, n), true, 1);
        for i in 0..m {
            for j in 0..n {
                assert!((rm[i * n + j] - cm[i + j * (m + 3)]).abs() < 1e-5, "{i},{j}");
            }
        }
        for j in 0..n {
            assert!(
                cm[j * (m + 3) + m..(j + 1) * (m + 3)].iter().all(|&v| v == 0.25),
                "padding of column {j}"
            );
        }
    }

    #[test]
    fn threads_do_not_change_the_sums() {
        // The LSTM's one-off GEMMs run on all threads; the values must be those of one
        // thread (the `gemm` crate splits rows and columns, never the inner dimension).
        for (m, n, k) in [(256, 64, 2048), (48, 961, 128), (1024, 20, 300), (7, 3000, 65)] {
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
            let run = |threads| {
                let mut dst = vec![0.5f32; m * n];
                gemm(m, n, k, &mut dst, n, M::rows(&a, k), M::rows(&b, n), true, threads);
                dst.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            };
            let one = run(1);
            for t in [2, 3, 4] {
                assert!(run(t) == one, "{m}x{n}x{k} on {t} threads");
            }
        }
    }
}

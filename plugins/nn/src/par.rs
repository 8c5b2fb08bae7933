//! Threads and scratch buffers.
//!
//! Work is split into a few parts per rayon thread (`RAYON_NUM_THREADS`) that the calling
//! thread and `threads - 1` pool threads pull from a shared queue, so a thread the OS has
//! descheduled (these VMs are shared) holds up at most one part, not half of the op; small
//! work is not split at all: waking a pool thread costs tens of microseconds here. Scratch buffers (im2col columns,
//! gathered blocks) are kept per thread and reused, so the kernels allocate only their outputs.

use std::cell::RefCell;
use std::ops::Range;
use std::sync::Mutex;

/// Below this many floating-point operations a kernel runs on one thread.
pub(crate) const MIN_PARALLEL_FLOPS: usize = 4_000_000;

/// Threads of rayon's global pool (`RAYON_NUM_THREADS`, else the number of cores).
pub fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// Parts per thread when work is split.
const PARTS_PER_THREAD: usize = 3;

/// How many parts to split `work` (in flops) into, given `items` independent items.
pub(crate) fn parts(flops: usize, items: usize) -> usize {
    if flops < MIN_PARALLEL_FLOPS || threads() == 1 {
        1
    } else {
        (threads() * PARTS_PER_THREAD).min(items).max(1)
    }
}

/// Threads for a one-off GEMM of `flops` (all of them unless it is small).
pub(crate) fn gemm_threads(flops: usize) -> usize {
    if flops < MIN_PARALLEL_FLOPS { 1 } else { threads() }
}

/// How many threads work on `parts` parts.
pub(crate) fn workers(parts: usize) -> usize {
    threads().min(parts).max(1)
}

/// `0..n` split into `parts` contiguous, balanced, non-empty ranges (fewer when `n < parts`).
pub(crate) fn ranges(n: usize, parts: usize) -> Vec<Range<usize>> {
    let parts = parts.clamp(1, n.max(1));
    let (q, r) = (n / parts, n % parts);
    let mut out = Vec::with_capacity(parts);
    let mut start = 0;
    for i in 0..parts {
        let len = q + usize::from(i < r);
        out.push(start..start + len);
        start += len;
    }
    out
}

/// Splits `data` into consecutive pieces of `unit * range.len()` elements, one per range.
pub(crate) fn split_by_ranges<'a, T>(mut data: &'a mut [T], ranges: &[Range<usize>], unit: usize) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(ranges.len());
    for r in ranges {
        let (head, tail) = data.split_at_mut(r.len() * unit);
        out.push(head);
        data = tail;
    }
    out
}

/// Runs `f` on every item: [`workers`]`(items)` threads (the calling thread and pool threads)
/// pull items from a shared queue; `f` gets the index of the worker running it (below
/// `workers(items.len())`) and the item.
pub(crate) fn run_pull<T: Send>(items: Vec<T>, f: impl Fn(usize, T) + Sync) {
    let nw = workers(items.len());
    if nw <= 1 {
        items.into_iter().for_each(|it| f(0, it));
        return;
    }
    let queue = Mutex::new(items.into_iter());
    let work = |w: usize| {
        loop {
            let Some(item) = queue.lock().expect("queue lock").next() else {
                break;
            };
            f(w, item);
        }
    };
    let work = &work;
    rayon::in_place_scope(|s| {
        for w in 1..nw {
            s.spawn(move |_| work(w));
        }
        work(0);
    });
}

/// Runs `f` on every item, as [`run_pull`] does.
pub(crate) fn run_all<T: Send>(items: Vec<T>, f: impl Fn(T) + Sync) {
    run_pull(items, |_, item| f(item));
}

/// A pointer the pool's threads may share (each writes its own disjoint range).
struct SharedPtr(*mut f32);

// SAFETY: the pointer is only used by `zeros`, whose threads write disjoint ranges of one
// allocation that outlives them.
unsafe impl Send for SharedPtr {}
// SAFETY: as above.
unsafe impl Sync for SharedPtr {}

impl SharedPtr {
    fn get(&self) -> *mut f32 {
        self.0
    }
}

/// `n` zeros, written by all the threads at once when `n` is large. Outputs and gradients of
/// a layer are megabytes; glibc's `calloc` zeroes reused memory with one `memset` on the
/// calling thread, which was a tenth of that thread's time in a VAE step on two threads.
pub(crate) fn zeros(n: usize) -> Vec<f32> {
    const MIN: usize = 1 << 18;
    if n < MIN || threads() == 1 {
        return vec![0.0; n];
    }
    let mut v: Vec<f32> = Vec::with_capacity(n);
    let base = SharedPtr(v.as_mut_ptr());
    run_all(ranges(n, threads()), |r| {
        // SAFETY: `r` lies inside the allocation's capacity `n` and the ranges do not
        // overlap; all-zero bytes are the f32 value 0.0.
        unsafe { std::ptr::write_bytes(base.get().add(r.start), 0, r.len()) }
    });
    // SAFETY: all `n` values were initialised above (the ranges cover `0..n`).
    unsafe { v.set_len(n) };
    v
}

thread_local! {
    static POOL: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// Calls `f` with `N` scratch buffers of the given lengths, reused across calls on this
/// thread. Their contents are arbitrary: callers overwrite (or zero) what they read.
pub(crate) fn with_scratch<const N: usize, R>(lens: [usize; N], f: impl FnOnce([&mut [f32]; N]) -> R) -> R {
    let mut bufs: [Vec<f32>; N] = std::array::from_fn(|_| POOL.with(|p| p.borrow_mut().pop()).unwrap_or_default());
    for (b, &len) in bufs.iter_mut().zip(&lens) {
        if b.len() < len {
            b.resize(len, 0.0);
        }
    }
    let r = {
        let mut it = bufs.iter_mut().zip(&lens);
        let slices: [&mut [f32]; N] = std::array::from_fn(|_| {
            let (b, &len) = it.next().expect("N buffers");
            &mut b[..len]
        });
        f(slices)
    };
    POOL.with(|p| {
        let mut p = p.borrow_mut();
        for b in bufs {
            if p.len() < 8 {
                p.push(b);
            }
        }
    });
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeros_are_zero_at_every_size() {
        for n in [0, 1, 1000, (1 << 18) - 1, 1 << 18, 3 * (1 << 18) + 7] {
            let v = zeros(n);
            assert_eq!(v.len(), n);
            assert!(v.iter().all(|&x| x.to_bits() == 0), "n {n}");
        }
    }

    #[test]
    fn ranges_cover_everything_once() {
        for n in 0..20 {
            for parts in 1..6 {
                let r = ranges(n, parts);
                assert!(r.len() <= parts.max(1));
                let mut next = 0;
                for x in &r {
                    assert_eq!(x.start, next);
                    assert!(n == 0 || !x.is_empty());
                    next = x.end;
                }
                assert_eq!(next, n);
            }
        }
    }
}

//! Threads and scratch buffers.
//!
//! Work is split into a few parts per rayon thread (`RAYON_NUM_THREADS`) that the calling
//! thread and `threads - 1` pool threads pull from a shared queue, so a thread the OS has
//! descheduled (these VMs are shared) holds up at most one part, not half of the op; small
//! work is not split at all: waking a pool thread costs tens of microseconds here. Scratch buffers (im2col columns,
//! gathered blocks) are kept per thread and reused, so the kernels allocate only their outputs.

use std::cell::RefCell;
use std::marker::PhantomData;
use std::ops::Range;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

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

/// How long [`lockstep`] waits for a pool thread to take a share of the lanes before the
/// calling thread runs that share itself. Waking a sleeping pool thread takes tens of
/// microseconds here; a pool thread busy elsewhere (a lock-step op inside another parallel
/// op) may never come, and waiting for it would deadlock.
const CHECK_IN: Duration = Duration::from_millis(1);

/// Spins before a waiting thread starts yielding its core.
const SPINS: u32 = 1 << 12;

/// What the threads of one [`lockstep`] call share.
struct Team {
    /// Per share of the lanes (index 0: the calling thread's): open, taken by a pool thread,
    /// or taken back by the calling thread.
    shares: Vec<AtomicU8>,
    /// Threads in the team once the shares are settled (0 until then).
    parties: AtomicUsize,
    /// Threads that reached the barrier of the current step.
    arrived: AtomicUsize,
    /// Barriers passed.
    generation: AtomicUsize,
    /// A lane panicked: the others stop at their next barrier.
    failed: AtomicBool,
}

const OPEN: u8 = 0;
const TAKEN: u8 = 1;
const CALLER: u8 = 2;

impl Team {
    /// Waits until `done`; false if a lane panicked meanwhile.
    fn wait(&self, done: impl Fn() -> bool) -> bool {
        let mut spins = 0;
        while !done() {
            if self.failed.load(Ordering::Acquire) {
                return false;
            }
            if spins < SPINS {
                spins += 1;
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        true
    }

    /// Waits until every thread of the team reached this barrier; false if a lane panicked.
    /// What a thread wrote before it is visible to all after it.
    fn barrier(&self, parties: usize) -> bool {
        let generation = self.generation.load(Ordering::Acquire);
        if self.arrived.fetch_add(1, Ordering::AcqRel) + 1 == parties {
            self.arrived.store(0, Ordering::Relaxed);
            self.generation.store(generation + 1, Ordering::Release);
            return true;
        }
        self.wait(|| self.generation.load(Ordering::Acquire) != generation)
    }

    /// Runs the lanes of `shares` (share `w` has lanes `w, w + n, ...` of `n` shares) through
    /// every step, with a barrier between steps.
    fn run(&self, shares: &[usize], lanes: usize, steps: usize, f: &(impl Fn(usize, usize) + Sync)) {
        let n = self.shares.len();
        let parties = self.parties.load(Ordering::Acquire);
        let work = || {
            for s in 0..steps {
                for &w in shares {
                    for l in (w..lanes).step_by(n) {
                        f(l, s);
                    }
                }
                if s + 1 < steps && !self.barrier(parties) {
                    return;
                }
            }
        };
        if let Err(panic) = catch_unwind(AssertUnwindSafe(work)) {
            self.failed.store(true, Ordering::Release);
            resume_unwind(panic);
        }
    }
}

/// Runs `f(lane, step)` for every lane below `lanes` and step below `steps`: the lanes of a
/// step at once, on up to [`threads`] threads (the calling thread and pool threads), and
/// every lane of a step before any lane of the next (a barrier between steps). A thread keeps
/// its lanes through all the steps.
///
/// For a recurrence split across threads, with one hand-off per call instead of one per
/// step. `f` must give the same values whichever thread runs a lane: a pool thread that does
/// not come within [`CHECK_IN`] has its lanes run by the calling thread.
pub(crate) fn lockstep(lanes: usize, steps: usize, f: impl Fn(usize, usize) + Sync) {
    let n = workers(lanes);
    if n <= 1 {
        for s in 0..steps {
            for l in 0..lanes {
                f(l, s);
            }
        }
        return;
    }
    let team = Team {
        shares: (0..n)
            .map(|w| AtomicU8::new(if w == 0 { CALLER } else { OPEN }))
            .collect(),
        parties: AtomicUsize::new(0),
        arrived: AtomicUsize::new(0),
        generation: AtomicUsize::new(0),
        failed: AtomicBool::new(false),
    };
    let (team, f) = (&team, &f);
    rayon::in_place_scope(|scope| {
        for w in 1..n {
            scope.spawn(move |_| {
                let claimed = team.shares[w].compare_exchange(OPEN, TAKEN, Ordering::AcqRel, Ordering::Acquire);
                if claimed.is_ok() && team.wait(|| team.parties.load(Ordering::Acquire) != 0) {
                    team.run(&[w], lanes, steps, f);
                }
            });
        }
        let deadline = Instant::now() + CHECK_IN;
        team.wait(|| team.shares.iter().all(|s| s.load(Ordering::Acquire) != OPEN) || Instant::now() >= deadline);
        let mut mine = vec![0];
        for w in 1..n {
            if team.shares[w]
                .compare_exchange(OPEN, CALLER, Ordering::AcqRel, Ordering::Acquire)
                .is_ok()
            {
                mine.push(w);
            }
        }
        team.parties.store(n + 1 - mine.len(), Ordering::Release);
        team.run(&mine, lanes, steps, f);
    });
}

/// A slice the lanes of [`lockstep`] share: each writes its own pieces of it and reads what
/// the others wrote in earlier steps.
pub(crate) struct Shared<'a> {
    ptr: *mut f32,
    len: usize,
    _borrow: PhantomData<&'a mut [f32]>,
}

// SAFETY: a `Shared` is a `&mut [f32]` whose pieces the callers of `read` and `write` promise
// to use without data races.
unsafe impl Send for Shared<'_> {}
// SAFETY: as above.
unsafe impl Sync for Shared<'_> {}

impl<'a> Shared<'a> {
    /// Shares `data` for as long as the `Shared` lives.
    pub fn new(data: &'a mut [f32]) -> Self {
        Shared {
            ptr: data.as_mut_ptr(),
            len: data.len(),
            _borrow: PhantomData,
        }
    }

    fn check(&self, r: &Range<usize>) {
        assert!(
            r.start <= r.end && r.end <= self.len,
            "shared slice: {r:?} out of 0..{}",
            self.len
        );
    }

    /// The values in `r`.
    ///
    /// # Safety
    /// No thread may write any of `r` while the returned slice lives.
    pub unsafe fn read(&self, r: Range<usize>) -> &[f32] {
        self.check(&r);
        // SAFETY: in bounds (checked); no writer meanwhile (the caller's promise).
        unsafe { std::slice::from_raw_parts(self.ptr.add(r.start), r.len()) }
    }

    /// The values in `r`, to write.
    ///
    /// # Safety
    /// No other thread (or other live slice of this one) may read or write any of `r` while
    /// the returned slice lives.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn write(&self, r: Range<usize>) -> &mut [f32] {
        self.check(&r);
        // SAFETY: in bounds (checked); exclusive (the caller's promise).
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(r.start), r.len()) }
    }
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

/// Values to skip from the start of `v` for the rest to start on a 64-byte boundary (a cache
/// line; `v` must have at least 15 values to spare).
fn line_offset(v: &[f32]) -> usize {
    (v.as_ptr() as usize).wrapping_neg() % 64 / std::mem::size_of::<f32>()
}

/// A zeroed buffer whose values start on a cache line. The `gemm` crate reads an operand it
/// does not repack (a small GEMM's weights, as in the LSTM's steps) straight from memory, and
/// one that started 16 bytes into a line ran at 46 GFLOP/s instead of 65 (AMD EPYC, one
/// thread, `[16, 256] x [256, 1024]`); `malloc` gives 16-byte alignment.
#[derive(Default)]
pub(crate) struct Aligned {
    buf: Vec<f32>,
    off: usize,
    len: usize,
}

impl Aligned {
    /// `n` zeros.
    pub fn zeros(n: usize) -> Self {
        let buf = vec![0f32; n + 15];
        let off = line_offset(&buf);
        Aligned { buf, off, len: n }
    }
}

impl std::ops::Deref for Aligned {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.buf[self.off..self.off + self.len]
    }
}

impl std::ops::DerefMut for Aligned {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.buf[self.off..self.off + self.len]
    }
}

thread_local! {
    static POOL: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// Calls `f` with `N` scratch buffers of the given lengths, reused across calls on this
/// thread, each starting on a cache line (see [`Aligned`]). Their contents are arbitrary:
/// callers overwrite (or zero) what they read.
pub(crate) fn with_scratch<const N: usize, R>(lens: [usize; N], f: impl FnOnce([&mut [f32]; N]) -> R) -> R {
    let mut bufs: [Vec<f32>; N] = std::array::from_fn(|_| POOL.with(|p| p.borrow_mut().pop()).unwrap_or_default());
    for (b, &len) in bufs.iter_mut().zip(&lens) {
        if b.len() < len + 15 {
            b.resize(len + 15, 0.0);
        }
    }
    let r = {
        let mut it = bufs.iter_mut().zip(&lens);
        let slices: [&mut [f32]; N] = std::array::from_fn(|_| {
            let (b, &len) = it.next().expect("N buffers");
            let off = line_offset(b);
            &mut b[off..off + len]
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
    fn aligned_buffers_start_on_a_cache_line() {
        for n in [0, 1, 17, 1000, 1 << 20] {
            let mut a = Aligned::zeros(n);
            assert_eq!(a.len(), n);
            assert_eq!(a.as_ptr() as usize % 64, 0, "n {n}");
            assert!(a.iter().all(|&v| v == 0.0));
            a.iter_mut().for_each(|v| *v = 1.0);
            with_scratch([n, 3], |[x, y]| {
                assert_eq!((x.len(), y.len()), (n, 3));
                assert_eq!(x.as_ptr() as usize % 64, 0, "scratch n {n}");
                assert_eq!(y.as_ptr() as usize % 64, 0, "scratch 3");
            });
        }
    }

    #[test]
    fn zeros_are_zero_at_every_size() {
        for n in [0, 1, 1000, (1 << 18) - 1, 1 << 18, 3 * (1 << 18) + 7] {
            let v = zeros(n);
            assert_eq!(v.len(), n);
            assert!(v.iter().all(|&x| x.to_bits() == 0), "n {n}");
        }
    }

    /// Every lane of a step runs before any lane of the next, on any number of threads.
    #[test]
    fn lockstep_runs_every_step_after_the_last() {
        for lanes in [1, 2, 3, 5] {
            let steps = 200;
            let done: Vec<AtomicUsize> = (0..lanes).map(|_| AtomicUsize::new(0)).collect();
            lockstep(lanes, steps, |l, s| {
                for (m, d) in done.iter().enumerate() {
                    let seen = d.load(Ordering::Acquire);
                    assert!(
                        seen >= s && (seen <= s + 1 || m == l),
                        "lane {l} at step {s} saw lane {m} at {seen}"
                    );
                }
                assert_eq!(done[l].fetch_add(1, Ordering::AcqRel), s);
            });
            assert!(done.iter().all(|d| d.load(Ordering::Acquire) == steps), "lanes {lanes}");
        }
    }

    /// A panic in one lane reaches the caller instead of leaving the others at a barrier.
    #[test]
    fn lockstep_passes_a_lane_panic_on() {
        let r = std::panic::catch_unwind(|| {
            lockstep(2, 50, |l, s| {
                if l == 1 && s == 10 {
                    panic!("lane 1 fails");
                }
            })
        });
        assert!(r.is_err());
    }

    /// Inside a parallel op whose threads are all busy, the calling thread runs the lanes
    /// alone rather than waiting for a pool thread that never comes.
    #[test]
    fn lockstep_does_not_wait_for_a_busy_pool() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let total = AtomicUsize::new(0);
        pool.install(|| {
            rayon::scope(|s| {
                for _ in 0..2 {
                    s.spawn(|_| {
                        lockstep(2, 20, |_, _| {
                            total.fetch_add(1, Ordering::Relaxed);
                        })
                    });
                }
            })
        });
        assert_eq!(total.load(Ordering::Relaxed), 2 * 2 * 20);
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

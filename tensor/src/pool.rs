//! The buffer pool: large tensor buffers are recycled instead of returned to
//! the allocator, so a network's second and later passes of one size allocate
//! (and page-fault) nothing new per layer.
//!
//! # Why
//!
//! glibc serves every allocation above its mmap threshold (at most 32 MiB) with
//! a fresh `mmap` and unmaps it on free; a 84 MB activation therefore costs
//! ~20 k page faults (the kernel zeroes each page) every time a layer makes
//! one, which measured as much as the arithmetic of a BN + ReLU pass.
//!
//! # How
//!
//! When the last reference to a [`Tensor`](crate::Tensor) buffer of at least
//! [`MIN_POOLED_BYTES`] is dropped, its `Vec` goes onto a free list (one per
//! element type, behind a mutex). [`take`] hands out the smallest free `Vec`
//! whose capacity fits `n` (at most `n + n/16`, so reuse wastes little), else
//! allocates. A taken buffer holds stale values: callers that overwrite every
//! element use [`take`], callers that accumulate use [`zeroed`]; either way
//! the result does not depend on what the buffer held, so results stay
//! deterministic.
//!
//! Memory: the pool holds at most as many bytes as the highest *live* total
//! seen so far: whenever that is exceeded (a buffer returned, a fresh
//! allocation, a buffer not made by the pool becoming a tensor), the oldest
//! free buffers are released until it fits. (A tighter bound, live + pooled ≤ the live peak, evicted buffers a
//! later layer needed and kept a third of the allocations fresh on the
//! model's second pass.) [`trim`] releases everything (e.g. after a run).
//!
//! [`stats`] counts fresh allocations, reuses and adopted buffers (large
//! `Vec`s built elsewhere that became tensors), for tests and benchmarks.

use crate::element::Element;
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;

/// Buffers smaller than this are left to the allocator (its bins are fast
/// there and never page-fault in the steady state).
pub const MIN_POOLED_BYTES: usize = 64 << 10;

/// Counts since the start of the process (or [`reset_stats`]), over both
/// element types.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Stats {
    /// [`take`] / [`zeroed`] calls served by a new allocation.
    pub fresh: u64,
    /// Bytes of those new allocations.
    pub fresh_bytes: u64,
    /// Calls served from the free list.
    pub reused: u64,
    /// Large buffers that became tensors without coming from the pool
    /// (`Tensor::from_vec` of a `Vec` built by `collect`, `vec!`, …).
    pub adopted: u64,
    /// Bytes of those.
    pub adopted_bytes: u64,
    /// Free buffers released to keep live + pooled under the live peak.
    pub evicted: u64,
}

static FRESH: AtomicU64 = AtomicU64::new(0);
static FRESH_BYTES: AtomicU64 = AtomicU64::new(0);
static REUSED: AtomicU64 = AtomicU64::new(0);
static ADOPTED: AtomicU64 = AtomicU64::new(0);
static ADOPTED_BYTES: AtomicU64 = AtomicU64::new(0);
static EVICTED: AtomicU64 = AtomicU64::new(0);

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Turns the pool on (the default) or off for the whole process. Off, every
/// buffer comes from and goes back to the allocator, as without the pool (for
/// an embedder that wants the allocator's own behaviour, and for tests that
/// count the allocator's live bytes); turning it off releases the free lists.
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::SeqCst);
    if !on {
        trim();
    }
}

/// Whether the pool is on ([`set_enabled`]).
pub fn is_enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// The counters so far.
pub fn stats() -> Stats {
    Stats {
        fresh: FRESH.load(Ordering::Relaxed),
        fresh_bytes: FRESH_BYTES.load(Ordering::Relaxed),
        reused: REUSED.load(Ordering::Relaxed),
        adopted: ADOPTED.load(Ordering::Relaxed),
        adopted_bytes: ADOPTED_BYTES.load(Ordering::Relaxed),
        evicted: EVICTED.load(Ordering::Relaxed),
    }
}

/// Sets every counter of [`stats`] back to zero.
pub fn reset_stats() {
    for c in [
        &FRESH,
        &FRESH_BYTES,
        &REUSED,
        &ADOPTED,
        &ADOPTED_BYTES,
        &EVICTED,
    ] {
        c.store(0, Ordering::Relaxed);
    }
}

/// Bytes currently held on the free lists (both element types).
pub fn pooled_bytes() -> usize {
    f32::pool().lock().pooled + f64::pool().lock().pooled
}

/// Releases every free buffer to the allocator.
pub fn trim() {
    f32::pool().lock().trim_to(0);
    f64::pool().lock().trim_to(0);
}

/// A `Vec` of length `n` with unspecified (stale but initialised) contents,
/// from the free list when one fits. For outputs the caller overwrites
/// entirely.
pub fn take<T: Element>(n: usize) -> Vec<T> {
    if n * size_of::<T>() < MIN_POOLED_BYTES || !is_enabled() {
        return vec![T::zero(); n];
    }
    let mut v = T::pool().lock().take(n);
    // within the capacity (no reallocation); only growth writes zeros
    v.resize(n, T::zero());
    v
}

/// A `Vec` of `n` zeros, from the free list when one fits (zeroed here).
pub fn zeroed<T: Element>(n: usize) -> Vec<T> {
    let mut v = take(n);
    v.fill(T::zero());
    v
}

/// One element type's free list and byte counts.
pub struct Pool<T> {
    state: Mutex<State<T>>,
}

struct State<T> {
    /// Free buffers, oldest first.
    free: Vec<Vec<T>>,
    /// Bytes of `free`.
    pooled: usize,
    /// Bytes of large tensor buffers alive (handed out or adopted).
    live: usize,
    /// The highest `live` so far: the bound on `pooled`.
    peak_live: usize,
    /// Addresses handed out by `take` that have not become tensors yet.
    outstanding: BTreeSet<usize>,
}

impl<T> Pool<T> {
    /// An empty pool (for the per-type statics of [`Element::pool`]).
    pub const fn new() -> Self {
        Pool {
            state: Mutex::new(State {
                free: Vec::new(),
                pooled: 0,
                live: 0,
                peak_live: 0,
                outstanding: BTreeSet::new(),
            }),
        }
    }
}

impl<T> Default for Pool<T> {
    fn default() -> Self {
        Self::new()
    }
}

fn bytes_of<T>(v: &Vec<T>) -> usize {
    v.capacity() * size_of::<T>()
}

impl<T: Element> Pool<T> {
    fn lock(&self) -> std::sync::MutexGuard<'_, State<T>> {
        // a panic while holding the lock cannot leave the lists inconsistent
        // in a way that matters (they only hold spare buffers)
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A tensor buffer was made from `v` (`Tensor::from_vec` and friends).
    pub(crate) fn adopt(&self, v: &Vec<T>) {
        let bytes = bytes_of(v);
        if bytes < MIN_POOLED_BYTES || !is_enabled() {
            return;
        }
        let mut s = self.lock();
        if s.outstanding.remove(&(v.as_ptr() as usize)) {
            return; // counted in `live` by `take`
        }
        ADOPTED.fetch_add(1, Ordering::Relaxed);
        ADOPTED_BYTES.fetch_add(bytes as u64, Ordering::Relaxed);
        s.live += bytes;
        s.peak_live = s.peak_live.max(s.live);
        let bound = s.peak_live;
        s.trim_to(bound);
    }

    /// The last reference to a tensor buffer is gone: keep its `Vec`.
    pub(crate) fn give_back(&self, v: Vec<T>) {
        let bytes = bytes_of(&v);
        if bytes < MIN_POOLED_BYTES || !is_enabled() {
            return;
        }
        let mut s = self.lock();
        s.live = s.live.saturating_sub(bytes);
        s.pooled += bytes;
        s.free.push(v);
        let bound = s.peak_live;
        s.trim_to(bound);
    }

    /// A tensor buffer leaves the pool's accounting (`Tensor::into_data`).
    pub(crate) fn forget(&self, v: &Vec<T>) {
        let bytes = bytes_of(v);
        if bytes >= MIN_POOLED_BYTES {
            let mut s = self.lock();
            s.live = s.live.saturating_sub(bytes);
        }
    }
}

impl<T: Element> State<T> {
    fn take(&mut self, n: usize) -> Vec<T> {
        let fits = |v: &Vec<T>| v.capacity() >= n && v.capacity() <= n + n / 16;
        let best = (0..self.free.len())
            .filter(|&i| fits(&self.free[i]))
            .min_by_key(|&i| self.free[i].capacity());
        let v = match best {
            Some(i) => {
                let v = self.free.remove(i);
                self.pooled -= bytes_of(&v);
                REUSED.fetch_add(1, Ordering::Relaxed);
                v
            }
            None => {
                let bytes = n * size_of::<T>();
                let peak = self.peak_live.max(self.live + bytes);
                self.trim_to(peak);
                FRESH.fetch_add(1, Ordering::Relaxed);
                FRESH_BYTES.fetch_add(bytes as u64, Ordering::Relaxed);
                // zero pages from the OS: nothing is written here
                vec![T::zero(); n]
            }
        };
        self.live += bytes_of(&v).max(n * size_of::<T>());
        self.peak_live = self.peak_live.max(self.live);
        if v.capacity() > 0 {
            self.outstanding.insert(v.as_ptr() as usize);
        }
        // a `take` whose Vec never became a tensor leaves an entry; bound them
        if self.outstanding.len() > 4096 {
            self.outstanding.clear();
        }
        v
    }

    /// Releases the oldest free buffers until at most `bound` bytes are pooled.
    fn trim_to(&mut self, bound: usize) {
        let mut k = 0;
        let mut pooled = self.pooled;
        while pooled > bound && k < self.free.len() {
            pooled -= bytes_of(&self.free[k]);
            k += 1;
        }
        if k > 0 {
            EVICTED.fetch_add(k as u64, Ordering::Relaxed);
            self.free.drain(..k);
            self.pooled = pooled;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const N: usize = MIN_POOLED_BYTES / 8 * 4; // 4× the threshold in f64

    #[test]
    fn a_returned_buffer_is_reused_and_small_ones_are_not_pooled() {
        let pool = Pool::<f64>::new();
        let v = pool.lock().take(N);
        let ptr = v.as_ptr();
        pool.adopt(&v); // it becomes a tensor: already counted
        assert_eq!(pool.lock().live, N * 8);
        pool.give_back(v);
        let (live, pooled) = {
            let s = pool.lock();
            (s.live, s.pooled)
        };
        assert_eq!((live, pooled), (0, N * 8));
        // a slightly smaller request fits (within n/16), a much smaller one does not
        let again = pool.lock().take(N - N / 32);
        assert_eq!(again.as_ptr(), ptr);
        pool.give_back(again);
        // no fit: fresh, and the free one is released (live + pooled ≤ peak)
        let other = pool.lock().take(N / 2);
        assert_ne!(other.as_ptr(), ptr);
        assert_eq!(pool.lock().free.len(), 1);
        // returning it exceeds the live peak: the oldest free buffer goes
        pool.give_back(other);
        pool.give_back(vec![0.0; 16]);
        assert_eq!(
            pool.lock().free.len(),
            1,
            "small buffers go to the allocator"
        );
    }

    #[test]
    fn pooled_stays_under_the_live_peak() {
        let pool = Pool::<f64>::new();
        // peak live: two buffers of N
        let a = pool.lock().take(N);
        let b = pool.lock().take(N);
        pool.give_back(a);
        pool.give_back(b);
        assert_eq!(pool.lock().pooled, 2 * N * 8);
        // another size is fresh; returning it releases the oldest free buffers
        let c = pool.lock().take(2 * N);
        pool.give_back(c);
        let s = pool.lock();
        assert!(s.pooled <= s.peak_live, "{} > {}", s.pooled, s.peak_live);
        assert_eq!(s.free.len(), 1);
        drop(s);
        // a buffer built elsewhere that becomes a tensor is bounded the same way
        let pool = Pool::<f64>::new();
        let a = pool.lock().take(N);
        pool.give_back(a);
        pool.adopt(&vec![0.0; 2 * N]);
        let s = pool.lock();
        assert!(s.pooled <= s.peak_live);
    }

    #[test]
    fn zeroed_is_zero_even_from_a_dirty_buffer() {
        let n = 3 * MIN_POOLED_BYTES / 4;
        drop(crate::Tensor::<f32>::full(&[n], 5.0));
        assert!(zeroed::<f32>(n).iter().all(|&v| v == 0.0));
        assert_eq!(take::<f32>(n).len(), n);
    }
}

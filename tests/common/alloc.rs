//! The counting allocator of the allocation and memory tests: forwards every call to the system
//! allocator unchanged and counts allocations (alloc, alloc_zeroed, realloc) and live and peak
//! bytes. A test crate installs it with
//! `#[global_allocator] static GLOBAL: common::alloc::Counting = common::alloc::Counting;`.
//! The byte counters and [`allocations`] see every thread; [`allocations_here`] only the calling
//! one (the test harness's own thread allocates now and then while a test runs).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering::SeqCst};

pub struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Const-initialised, no destructor: reading it never allocates.
    static HERE: Cell<usize> = const { Cell::new(0) };
}

/// Allocations so far (a realloc counts as one).
pub fn allocations() -> usize {
    ALLOCATIONS.load(SeqCst)
}

/// Allocations so far on this thread.
pub fn allocations_here() -> usize {
    HERE.with(|c| c.get())
}

/// Bytes held now.
pub fn live_bytes() -> usize {
    LIVE.load(SeqCst)
}

/// Starts a new peak at what is held now; returns that.
pub fn reset_peak() -> usize {
    let now = LIVE.load(SeqCst);
    PEAK.store(now, SeqCst);
    now
}

/// The most bytes held since [`reset_peak`].
pub fn peak_bytes() -> usize {
    PEAK.load(SeqCst)
}

fn counted() {
    ALLOCATIONS.fetch_add(1, SeqCst);
    // Err only while this thread's locals are torn down: nothing to count there.
    let _ = HERE.try_with(|c| c.set(c.get() + 1));
}

fn grew(by: usize) {
    let now = LIVE.fetch_add(by, SeqCst) + by;
    PEAK.fetch_max(now, SeqCst);
}

// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        counted();
        grew(layout.size());
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        counted();
        grew(layout.size());
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), SeqCst);
        // SAFETY: ptr came from System.alloc with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    /// Bytes counted as growing in place: glibc moves blocks above its mmap threshold (at most
    /// 32 MiB) with mremap, without a copy; below it a copy briefly holds both.
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        counted();
        if new_size >= layout.size() {
            grew(new_size - layout.size());
        } else {
            LIVE.fetch_sub(layout.size() - new_size, SeqCst);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Every test of the allocation binary holds this: shared by those that count their own
/// thread's allocations, alone by one that measures the process-wide peak (which any other
/// thread's allocations would raise).
static PEAK_WATCH: std::sync::RwLock<()> = std::sync::RwLock::new(());

/// For a test that counts only its own thread's allocations.
pub fn sharing() -> std::sync::RwLockReadGuard<'static, ()> {
    PEAK_WATCH.read().unwrap_or_else(|e| e.into_inner())
}

/// For a test that measures [`peak_bytes`]: no other test of the binary runs meanwhile.
pub fn alone() -> std::sync::RwLockWriteGuard<'static, ()> {
    PEAK_WATCH.write().unwrap_or_else(|e| e.into_inner())
}

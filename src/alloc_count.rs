//! A global allocator that counts allocations, for `pfmarl bench` and the
//! allocation-free tests: install it with
//! `#[global_allocator] static A: CountingAllocator = CountingAllocator;`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
/// Bytes allocated and freed so far (their difference is what is live).
static BYTES_IN: AtomicUsize = AtomicUsize::new(0);
static BYTES_OUT: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Const-initialised and without a destructor, so the allocator may touch it at
    // any time, thread start-up and exit included.
    static ON_THIS_THREAD: Cell<usize> = const { Cell::new(0) };
}

/// The system allocator, counting every `alloc` and `realloc`.
pub struct CountingAllocator;

/// Allocations so far in this process (0 unless [`CountingAllocator`] is installed).
pub fn allocations() -> usize {
    ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations so far made by the calling thread (0 unless [`CountingAllocator`] is
/// installed): unlike [`allocations`], blind to other threads, such as the test
/// harness's own.
pub fn allocations_on_this_thread() -> usize {
    ON_THIS_THREAD.with(Cell::get)
}

/// Heap bytes live now (0 unless [`CountingAllocator`] is installed): what a run's
/// memory estimate is tested against.
pub fn live_bytes() -> usize {
    BYTES_IN
        .load(Ordering::Relaxed)
        .saturating_sub(BYTES_OUT.load(Ordering::Relaxed))
}

fn count() {
    ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    ON_THIS_THREAD.with(|c| c.set(c.get() + 1));
}

// SAFETY: every call is forwarded unchanged to the system allocator; the only
// additions are relaxed counter increments and a thread-local `Cell` increment
// (const-initialised, no destructor, so touching it never allocates or re-enters),
// which cannot affect memory safety.
// Exercised by tests/alloc_free.rs, which installs it.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        BYTES_IN.fetch_add(layout.size(), Ordering::Relaxed);
        // SAFETY: the caller upholds `alloc`'s contract, passed through as is.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        BYTES_OUT.fetch_add(layout.size(), Ordering::Relaxed);
        // SAFETY: `ptr` was returned by `System` for this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        BYTES_IN.fetch_add(new_size, Ordering::Relaxed);
        BYTES_OUT.fetch_add(layout.size(), Ordering::Relaxed);
        // SAFETY: as for `alloc` and `dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

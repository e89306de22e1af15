//! A counting global allocator, to prove (and report) that a code path does not touch the heap.
//!
//! Install it in a binary or test with
//! `#[global_allocator] static A: CountingAllocator = CountingAllocator;`, then read the calling
//! thread's counts with [`thread_counts`] before and after the code under test. Counts are kept per
//! thread, so other threads (a test harness, an I/O thread) do not disturb them. Without the
//! allocator installed the counts stay at zero, so callers should check [`is_installed`].

use core::cell::Cell;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, Ordering};

/// Allocation and free counts of one thread.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AllocCounts {
    /// Allocations (`alloc`, `alloc_zeroed`, and `realloc`, which allocates anew).
    pub allocs: u64,
    /// Frees (`dealloc`, and `realloc`, which frees the old block).
    pub frees: u64,
}

impl AllocCounts {
    /// Counts since an earlier reading.
    pub fn since(self, earlier: AllocCounts) -> AllocCounts {
        AllocCounts {
            allocs: self.allocs - earlier.allocs,
            frees: self.frees - earlier.frees,
        }
    }
}

thread_local! {
    // Const-initialised and without a destructor, so reading it never allocates.
    static COUNTS: Cell<AllocCounts> = const { Cell::new(AllocCounts { allocs: 0, frees: 0 }) };
}

static INSTALLED: AtomicBool = AtomicBool::new(false);

/// The system allocator, counting each call on the calling thread.
pub struct CountingAllocator;

fn bump(allocs: u64, frees: u64) {
    INSTALLED.store(true, Ordering::Relaxed);
    let _ = COUNTS.try_with(|c| {
        let mut v = c.get();
        v.allocs += allocs;
        v.frees += frees;
        c.set(v);
    });
}

// SAFETY: every method forwards to `System` with the same arguments; counting touches only a
// thread-local `Cell` that never allocates.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        bump(1, 0);
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract, which we pass on.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        bump(1, 0);
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        bump(0, 1);
        // SAFETY: `ptr` came from `System` through this allocator, with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        bump(1, 1);
        // SAFETY: as for `dealloc`; `new_size` obeys the caller's contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// The calling thread's counts so far.
pub fn thread_counts() -> AllocCounts {
    COUNTS.try_with(Cell::get).unwrap_or_default()
}

/// Whether a [`CountingAllocator`] is the global allocator (known once anything has allocated).
pub fn is_installed() -> bool {
    let _probe = Box::new(0u8);
    INSTALLED.load(Ordering::Relaxed)
}

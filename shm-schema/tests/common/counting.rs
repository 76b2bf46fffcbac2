//! A global allocator that counts this thread's heap allocations, for the `alloc_free`
//! tests of every crate (each includes this file with `#[path]`).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    // Const-initialised, no destructor: usable from inside the allocator.
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn bump() {
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: every call is forwarded to the system allocator unchanged; only a thread-local
// counter is bumped on the way.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        bump();
        // SAFETY: the caller's contract is passed on as it is.
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        bump();
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        bump();
        // SAFETY: as above.
        unsafe { System.realloc(p, l, n) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations this thread has made so far.
pub fn so_far() -> u64 {
    ALLOCS.with(|c| c.get())
}

/// Allocations this thread made while running `f`.
pub fn during(f: impl FnOnce()) -> u64 {
    let before = so_far();
    f();
    so_far() - before
}

/// The instrument itself works in this test binary: a one-element Vec is one allocation.
pub fn check() {
    let n = during(|| {
        std::hint::black_box(vec![1u8]);
    });
    assert_eq!(n, 1, "the counting allocator is not in effect");
}

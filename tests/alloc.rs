//! No heap allocation on the hot path: stepping a batch (with autoresets, faults,
//! accommodation and every role) allocates nothing. A counting global allocator
//! watches this test binary, and counts only on the thread that steps the batch: the
//! batch is serial (one participant), so every step runs there, while the test
//! harness's own threads (which allocate now and then while they wait on a loaded
//! machine) are not what is being tested.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use scara_fault::{Autoreset, BatchEnv, EnvConfig, ResetFaults, Role};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Whether allocations on this thread are counted (const-initialised, so reading
    /// it never allocates).
    static WATCHED: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if WATCHED.with(Cell::get) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        System.alloc(layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if WATCHED.with(Cell::get) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        System.realloc(ptr, layout, new_size)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn stepping_a_batch_does_not_allocate() {
    // The counter sees an allocation on the watched thread (the test is not vacuous).
    let before = ALLOCS.load(Ordering::Relaxed);
    WATCHED.with(|w| w.set(true));
    let v = std::hint::black_box(vec![1.0_f64; 8]);
    WATCHED.with(|w| w.set(false));
    assert_eq!(ALLOCS.load(Ordering::Relaxed) - before, 1, "the counter missed {v:?}");
    drop(v);

    for (role, mode) in [
        (Role::Supervisor, Autoreset::NextStep),
        (Role::Controller, Autoreset::SameStep),
        (Role::Isolator, Autoreset::NextStep),
    ] {
        let cfg = EnvConfig { role, ..Default::default() };
        let n = 16;
        let mut b = BatchEnv::new(cfg, n, 1, 30, mode).unwrap();
        assert_eq!(b.threads(), 1, "the watched thread must be the only participant");
        b.set_truth_every_step(true);
        let seeds: Vec<u64> = (0..n as u64).collect();
        b.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
        let actions: Vec<f64> = match role {
            Role::Supervisor => (0..n).map(|i| (i % 2) as f64).collect(),
            Role::Controller => vec![0.05; 3 * n],
            Role::Isolator => (0..3 * n).map(|i| f64::from(u8::from(i % 5 == 0))).collect(),
        };
        let before = ALLOCS.load(Ordering::Relaxed);
        WATCHED.with(|w| w.set(true));
        for _ in 0..200 {
            b.step(&actions).unwrap();
        }
        WATCHED.with(|w| w.set(false));
        let after = ALLOCS.load(Ordering::Relaxed);
        assert_eq!(after - before, 0, "{role:?}: {} allocations in 200 batch steps", after - before);
    }
}

//! No heap allocation on the hot path: stepping a batch (with autoresets, faults,
//! accommodation and both roles) allocates nothing. A counting global allocator
//! watches this test binary.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use scara_fault::{Actions, Autoreset, BatchEnv, EnvConfig, OwnedBuffers, ResetFaults, Role};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        System.alloc(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn stepping_a_batch_does_not_allocate() {
    for (role, mode) in [
        (Role::Supervisor, Autoreset::NextStep),
        (Role::Controller, Autoreset::SameStep),
        (Role::Isolator, Autoreset::NextStep),
    ] {
        let cfg = EnvConfig { role, ..Default::default() };
        let n = 16;
        let mut b = BatchEnv::new(cfg, n, 1, 30, mode).unwrap();
        let mut out = OwnedBuffers::for_env(&b, true);
        let seeds: Vec<u64> = (0..n as u64).collect();
        b.reset(Some(&seeds), None, ResetFaults::Sample, None, &mut out.obs).unwrap();
        let engage: Vec<i64> = (0..n as i64).map(|i| i % 2).collect();
        let correction = vec![0.05; 3 * n];
        let isolate: Vec<i64> = (0..3 * n as i64).map(|i| (i % 5 == 0) as i64).collect();
        let before = ALLOCS.load(Ordering::Relaxed);
        for _ in 0..200 {
            let actions = match role {
                Role::Supervisor => Actions::Engage(&engage),
                Role::Controller => Actions::Correction(&correction),
                Role::Isolator => Actions::Isolate(&isolate),
            };
            b.step(actions, out.buffers()).unwrap();
        }
        let after = ALLOCS.load(Ordering::Relaxed);
        assert_eq!(after - before, 0, "{role:?}: {} allocations in 200 batch steps", after - before);
    }
}

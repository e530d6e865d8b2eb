//! A small pool of persistent worker threads that run one job over a fixed number of
//! chunks and wait for all of them: no thread is spawned per step, and the calling
//! thread works on chunk 0 itself.

use std::panic::{catch_unwind, AssertUnwindSafe};

use crate::error::panic_message;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

type Job = dyn Fn(usize) + Sync;

struct State {
    generation: u64,
    job: Option<*const Job>,
    remaining: usize,
    panicked: Option<String>,
    shutdown: bool,
}

// SAFETY: the job pointer is only dereferenced while `run` blocks the owner of the
// job, which outlives every use (see `Pool::run`).
unsafe impl Send for State {}

struct Shared {
    state: Mutex<State>,
    work: Condvar,
    done: Condvar,
    /// Mirrors of `state.generation` / `state.remaining` for the spinning fast path.
    generation: AtomicU64,
    remaining: AtomicUsize,
}

/// Spin iterations before a thread parks on a condition variable. A batch step takes
/// about a millisecond; spinning this long (tens of microseconds) saves the wake-up
/// latency of a parked thread without burning a core between steps.
const SPIN: u32 = 20_000;

/// Persistent workers. `Pool::new(n)` has `n - 1` threads plus the caller.
pub struct Pool {
    shared: Arc<Shared>,
    handles: Vec<JoinHandle<()>>,
}

impl Pool {
    /// A pool of `threads` (>= 1) participants.
    pub fn new(threads: usize) -> Self {
        let shared = Arc::new(Shared {
            state: Mutex::new(State { generation: 0, job: None, remaining: 0, panicked: None, shutdown: false }),
            work: Condvar::new(),
            done: Condvar::new(),
            generation: AtomicU64::new(0),
            remaining: AtomicUsize::new(0),
        });
        let handles = (1..threads.max(1))
            .map(|index| {
                let shared = Arc::clone(&shared);
                std::thread::Builder::new()
                    .name(format!("scara-fault-{index}"))
                    .spawn(move || worker(&shared, index))
                    .expect("spawn worker thread")
            })
            .collect();
        Self { shared, handles }
    }

    /// Number of participants (workers + caller).
    pub fn threads(&self) -> usize {
        self.handles.len() + 1
    }

    /// Run `job(i)` for every participant `i` in `0..threads()`, `i = 0` on the
    /// calling thread, and return when all have finished. A panic in any of them is
    /// caught and returned as its message.
    pub fn run(&self, job: &(dyn Fn(usize) + Sync)) -> Result<(), String> {
        let workers = self.handles.len();
        if workers > 0 {
            // SAFETY: erase the lifetime; we wait below until no worker holds it.
            let ptr: *const Job = unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync), &'static Job>(job) };
            let mut st = self.shared.state.lock().unwrap_or_else(|e| e.into_inner());
            st.job = Some(ptr);
            st.remaining = workers;
            st.generation = st.generation.wrapping_add(1);
            self.shared.remaining.store(workers, Ordering::Release);
            self.shared.generation.store(st.generation, Ordering::Release);
            drop(st);
            self.shared.work.notify_all();
        }
        let mine = catch_unwind(AssertUnwindSafe(|| job(0))).map_err(panic_message);
        if workers > 0 {
            for _ in 0..SPIN {
                if self.shared.remaining.load(Ordering::Acquire) == 0 {
                    break;
                }
                std::hint::spin_loop();
            }
            let mut st = self.shared.state.lock().unwrap_or_else(|e| e.into_inner());
            while st.remaining > 0 {
                st = self.shared.done.wait(st).unwrap_or_else(|e| e.into_inner());
            }
            st.job = None;
            if let Some(msg) = st.panicked.take() {
                return Err(msg);
            }
        }
        mine
    }
}

fn worker(shared: &Shared, index: usize) {
    let mut seen = 0u64;
    loop {
        for _ in 0..SPIN {
            if shared.generation.load(Ordering::Acquire) != seen {
                break;
            }
            std::hint::spin_loop();
        }
        let job = {
            let mut st = shared.state.lock().unwrap_or_else(|e| e.into_inner());
            while st.generation == seen && !st.shutdown {
                st = shared.work.wait(st).unwrap_or_else(|e| e.into_inner());
            }
            if st.shutdown {
                return;
            }
            seen = st.generation;
            st.job
        };
        let result = match job {
            // SAFETY: `run` keeps the job alive until `remaining` reaches zero.
            Some(ptr) => catch_unwind(AssertUnwindSafe(|| unsafe { (*ptr)(index) })).map_err(panic_message),
            None => Ok(()),
        };
        let mut st = shared.state.lock().unwrap_or_else(|e| e.into_inner());
        if let Err(msg) = result {
            st.panicked.get_or_insert(msg);
        }
        st.remaining -= 1;
        shared.remaining.store(st.remaining, Ordering::Release);
        if st.remaining == 0 {
            shared.done.notify_one();
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner()).shutdown = true;
        self.shared.work.notify_all();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Pool;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn every_participant_runs_once_per_job() {
        let pool = Pool::new(3);
        let hits = [AtomicUsize::new(0), AtomicUsize::new(0), AtomicUsize::new(0)];
        for _ in 0..100 {
            pool.run(&|i| {
                hits[i].fetch_add(1, Ordering::Relaxed);
            })
            .unwrap();
        }
        assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 100));
    }

    #[test]
    fn a_worker_panic_is_reported_and_the_pool_survives() {
        let pool = Pool::new(2);
        let err = pool.run(&|i| assert!(i != 1, "boom in worker")).unwrap_err();
        assert!(err.contains("boom"));
        pool.run(&|_| {}).unwrap();
    }
}

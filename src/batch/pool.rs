//! A small pool of persistent worker threads that run one job over many small chunks
//! and wait for all of them: no thread is spawned per step, and the calling thread
//! works too.
//!
//! Each participant (the caller is participant 0) owns a contiguous range of the
//! job's chunks and claims them front to back from its own atomic word, so on an
//! idle machine every thread steps the same sub-envs every step and finds them in its
//! own cache. A participant whose range is done *steals* from the back of the others'
//! ranges, so the work still goes to whoever is running: on a busy machine a
//! descheduled worker simply claims nothing and the caller finishes its share. The
//! caller waits only for chunks that were claimed and are still running, never for a
//! worker that has not woken up. A waiting thread (a worker between jobs, the caller
//! for the chunks others still run) spins a few µs, then yields its core between
//! checks (so on a busy machine the thread it waits for, or anything else runnable
//! there, gets the core), then parks: workers after about 200 µs, the caller after an
//! adaptive budget of 10-200 µs that halves after each wait that ended parked (the
//! thread it waited for had lost its core: parking soon gives it this one) and
//! doubles after each that did not.
//!
//! Every range word packs the job's generation with the range's front and back, so a
//! worker that wakes up late for an old job can never claim a chunk of a newer one.

use std::panic::{catch_unwind, AssertUnwindSafe};

use crate::error::panic_message;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

type Job = dyn Fn(usize) + Sync;

struct State {
    generation: u32,
    job: Option<*const Job>,
    chunks: usize,
    panicked: Option<String>,
    shutdown: bool,
}

// SAFETY: the job pointer is only dereferenced by a thread that claimed a chunk of its
// generation, and `run` does not return (so the job stays alive) until every claimed
// chunk has completed (see `Pool::run`).
unsafe impl Send for State {}

struct Shared {
    state: Mutex<State>,
    work: Condvar,
    done: Condvar,
    /// Per participant, `generation << 32 | front << 16 | back`: the chunks
    /// `front..back` of its range not yet claimed. Claiming is one compare-and-swap.
    ranges: Box<[AtomicU64]>,
    /// Chunks of the current job that have completed.
    completed: AtomicUsize,
    /// Mirrors `state.generation` for the spinning fast path.
    generation: AtomicU64,
    /// The spin budget (µs) of the caller's wait for chunks others hold (adaptive:
    /// [`next_budget`]).
    caller_spin_us: AtomicU64,
}

/// The longest wait before a thread parks, µs (a worker's between jobs): long enough
/// to span the
/// Python side of a vector env's step (a worker parked there wakes tens of µs late on a
/// VM, while the caller does its chunks alone), short enough not to steal a busy
/// machine's core for long. Measured from Python (`threads_1_2` of
/// `benchmarks/bench.py`, 2 vs 1 threads at N = 64 / 1024): 20 µs gave 1.30x / 1.47x
/// idle and 0.91-1.00x / 1.00-1.05x next to a CPU-bound process, 200 µs 1.44-1.50x /
/// 1.72-1.81x and 0.99-1.07x / 1.01-1.12x, 1 ms 1.66x / 1.81x and 0.97-1.02x /
/// 0.88-1.01x (those with `PAUSE` only; yielding after the first few µs changed
/// nothing measurable idle, see [`spin_until`]).
const SPIN_MAX_US: u64 = 200;
/// The shortest spin budget of the caller's wait for the chunks other threads hold.
const SPIN_MIN_US: u64 = 10;
/// `PAUSE`s before a wait starts yielding (~5 µs at ~10 ns per `PAUSE`).
const SPIN_PAUSE: u32 = 500;
/// Chunks per participant: small chunks let a running thread take over the share of
/// a descheduled one, and keep the tail of a job (one thread finishing the last
/// chunk while the other waits) short. Claiming a chunk is one uncontended
/// compare-and-swap on the participant's own range, so many chunks cost little.
const CHUNKS_PER_THREAD: usize = 32;

/// Most chunks one job can have (a range's front and back are 16 bits).
pub const MAX_CHUNKS: usize = 0xFFFF;

/// Persistent workers. `Pool::new(n)` has `n - 1` threads plus the caller.
pub struct Pool {
    shared: Arc<Shared>,
    handles: Vec<JoinHandle<()>>,
}

impl Pool {
    /// A pool of `threads` (>= 1) participants.
    pub fn new(threads: usize) -> Self {
        let shared = Arc::new(Shared {
            state: Mutex::new(State { generation: 0, job: None, chunks: 0, panicked: None, shutdown: false }),
            work: Condvar::new(),
            done: Condvar::new(),
            ranges: (0..threads.max(1)).map(|_| AtomicU64::new(0)).collect(),
            completed: AtomicUsize::new(0),
            generation: AtomicU64::new(0),
            caller_spin_us: AtomicU64::new(SPIN_MAX_US),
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

    /// How many chunks a job over `items` independent items should be cut into.
    pub fn chunks_for(&self, items: usize, min_chunk: usize) -> usize {
        let by_size = items.div_ceil(min_chunk.max(1));
        (self.threads() * CHUNKS_PER_THREAD).min(by_size).clamp(1, MAX_CHUNKS)
    }

    /// Run `job(c)` for every chunk `c` in `0..chunks` on whichever participants are
    /// running (the calling thread included), and return when all have completed. A
    /// panic in any chunk is caught and returned as its message (the other chunks
    /// still run). At most [`MAX_CHUNKS`] chunks.
    pub fn run(&self, chunks: usize, job: &(dyn Fn(usize) + Sync)) -> Result<(), String> {
        if chunks == 0 {
            return Ok(());
        }
        assert!(chunks <= MAX_CHUNKS, "Pool::run: {chunks} chunks, at most {MAX_CHUNKS}");
        let sh = &*self.shared;
        // SAFETY: erase the lifetime; we wait below until no chunk of this job runs.
        let ptr: *const Job = unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync), &'static Job>(job) };
        let generation = {
            let mut st = sh.state.lock().unwrap_or_else(|e| e.into_inner());
            st.generation = st.generation.wrapping_add(1);
            st.job = Some(ptr);
            st.chunks = chunks;
            st.panicked = None;
            sh.completed.store(0, Ordering::Relaxed);
            let g = u64::from(st.generation) << 32;
            let parts = sh.ranges.len();
            for (p, range) in sh.ranges.iter().enumerate() {
                let (front, back) = (p * chunks / parts, (p + 1) * chunks / parts);
                range.store(g | (front as u64) << 16 | back as u64, Ordering::Release);
            }
            sh.generation.store(u64::from(st.generation), Ordering::Release);
            st.generation
        };
        sh.work.notify_all();
        // The caller claims chunks like any worker.
        let mut mine = Ok(());
        while let Some(c) = claim(sh, generation, 0) {
            if let Err(msg) = catch_unwind(AssertUnwindSafe(|| job(c))).map_err(panic_message) {
                mine = Err(msg);
            }
            sh.completed.fetch_add(1, Ordering::AcqRel);
        }
        // Wait for the chunks other threads claimed and are still running.
        let budget = sh.caller_spin_us.load(Ordering::Relaxed);
        let done =
            spin_until(std::time::Duration::from_micros(budget), || sh.completed.load(Ordering::Acquire) == chunks);
        sh.caller_spin_us.store(next_budget(budget, !done), Ordering::Relaxed);
        let mut st = sh.state.lock().unwrap_or_else(|e| e.into_inner());
        while sh.completed.load(Ordering::Acquire) < chunks {
            st = sh.done.wait(st).unwrap_or_else(|e| e.into_inner());
        }
        st.job = None;
        match st.panicked.take() {
            Some(msg) => Err(msg),
            None => mine,
        }
    }
}

/// Wait up to `budget` for `done()` without parking: first [`SPIN_PAUSE`] `PAUSE`s
/// (the wait of an idle machine, a few µs), then yielding the core between checks,
/// so that on a busy machine the thread being waited for (or whatever else is
/// runnable on this core) runs instead of a spinning thread. `true` if `done()`.
///
/// Measured (`examples/batch_scaling.rs` next to `yes > /dev/null`, the parallel
/// step forced, 3 alternated runs each): 2 vs 1 threads at N = 64 went from
/// 0.73-0.82x with a 200 µs `PAUSE` loop to 0.92-0.99x yielding and 0.97-1.11x with
/// the caller's adaptive budget on top; at N = 1024 0.97-1.01x, 1.00-1.03x,
/// 1.07-1.16x. With the serial/parallel choice on, 4 alternated runs: N = 1024
/// 0.97-1.03x -> 1.03-1.12x, N = 16384 1.14-1.23x -> 1.20-1.38x, N = 64 ~1.0x both
/// (the choice runs it serially); idle, no difference beyond the run-to-run spread.
#[inline]
fn spin_until(budget: std::time::Duration, done: impl Fn() -> bool) -> bool {
    for _ in 0..SPIN_PAUSE {
        if done() {
            return true;
        }
        std::hint::spin_loop();
    }
    let start = std::time::Instant::now();
    loop {
        if done() {
            return true;
        }
        std::thread::yield_now();
        if start.elapsed() > budget {
            return done();
        }
    }
}

/// The next spin budget of a wait, in µs, after a wait with budget `us` that ended
/// without (`parked`) or with the thing waited for: halved after a park (on a busy
/// machine the thread waited for has lost its core, and parking soon lets it have
/// this one), doubled after a success, within [`SPIN_MIN_US`, `SPIN_MAX_US`].
fn next_budget(us: u64, parked: bool) -> u64 {
    if parked {
        (us / 2).max(SPIN_MIN_US)
    } else {
        (us * 2).min(SPIN_MAX_US)
    }
}

/// Claim a chunk of job `generation` for participant `me`: the next of its own range,
/// else the last of another's (in order from `me + 1`), if any is left.
fn claim(sh: &Shared, generation: u32, me: usize) -> Option<usize> {
    let parts = sh.ranges.len();
    (0..parts).find_map(|k| take(&sh.ranges[(me + k) % parts], generation, k == 0))
}

/// Take the front (`own`) or the back chunk of one range word.
fn take(range: &AtomicU64, generation: u32, own: bool) -> Option<usize> {
    let mut v = range.load(Ordering::Acquire);
    loop {
        let (g, front, back) = ((v >> 32) as u32, (v >> 16) & 0xFFFF, v & 0xFFFF);
        if g != generation || front >= back {
            return None;
        }
        let (next, chunk) = if own { (v + (1 << 16), front) } else { (v - 1, back - 1) };
        match range.compare_exchange_weak(v, next, Ordering::AcqRel, Ordering::Acquire) {
            Ok(_) => return Some(chunk as usize),
            Err(now) => v = now,
        }
    }
}

fn worker(sh: &Shared, me: usize) {
    let mut seen = 0u32;
    loop {
        spin_until(std::time::Duration::from_micros(SPIN_MAX_US), || {
            sh.generation.load(Ordering::Acquire) != u64::from(seen)
        });
        let (generation, job, chunks) = {
            let mut st = sh.state.lock().unwrap_or_else(|e| e.into_inner());
            while st.generation == seen && !st.shutdown {
                st = sh.work.wait(st).unwrap_or_else(|e| e.into_inner());
            }
            if st.shutdown {
                return;
            }
            seen = st.generation;
            (st.generation, st.job, st.chunks)
        };
        let Some(ptr) = job else { continue };
        while let Some(c) = claim(sh, generation, me) {
            // SAFETY: a chunk of `generation` was claimed, so `run` for that job is
            // still waiting for it to complete and the job is alive.
            let result = catch_unwind(AssertUnwindSafe(|| unsafe { (*ptr)(c) })).map_err(panic_message);
            if let Err(msg) = result {
                sh.state.lock().unwrap_or_else(|e| e.into_inner()).panicked.get_or_insert(msg);
            }
            if sh.completed.fetch_add(1, Ordering::AcqRel) + 1 == chunks {
                // Under the lock, so that the caller cannot miss the wake-up between its
                // check and its wait.
                let _st = sh.state.lock().unwrap_or_else(|e| e.into_inner());
                sh.done.notify_one();
            }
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
    use super::{take, Pool};
    use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

    #[test]
    fn the_callers_spin_budget_halves_after_a_park_and_doubles_after_a_success() {
        use super::{next_budget, SPIN_MAX_US, SPIN_MIN_US};
        assert_eq!(next_budget(SPIN_MAX_US, true), SPIN_MAX_US / 2);
        assert_eq!(next_budget(SPIN_MAX_US / 2, false), SPIN_MAX_US);
        assert_eq!(next_budget(SPIN_MAX_US, false), SPIN_MAX_US, "never above the most");
        let mut us = SPIN_MAX_US;
        for _ in 0..20 {
            us = next_budget(us, true);
        }
        assert_eq!(us, SPIN_MIN_US, "never below the least");
    }

    #[test]
    fn a_wait_that_outlasts_its_budget_reports_it_and_one_that_ends_does_not() {
        use super::spin_until;
        use std::time::{Duration, Instant};
        let t = Instant::now();
        assert!(!spin_until(Duration::from_micros(50), || false));
        assert!(t.elapsed() >= Duration::from_micros(50));
        let calls = AtomicUsize::new(0);
        assert!(spin_until(Duration::from_secs(5), || calls.fetch_add(1, Ordering::Relaxed) >= 600));
        assert!(calls.load(Ordering::Relaxed) > 600, "past the PAUSE phase into the yielding one");
    }

    #[test]
    fn every_chunk_runs_exactly_once_per_job() {
        let pool = Pool::new(3);
        let hits: Vec<AtomicUsize> = (0..24).map(|_| AtomicUsize::new(0)).collect();
        for round in 0..2000 {
            let chunks = 1 + round % 24;
            pool.run(chunks, &|c| {
                hits[c].fetch_add(1, Ordering::Relaxed);
            })
            .unwrap();
        }
        let total: usize = hits.iter().map(|h| h.load(Ordering::Relaxed)).sum();
        assert_eq!(total, (0..2000).map(|r| 1 + r % 24).sum::<usize>());
        // Chunk c ran once in every job that had more than c chunks.
        for (c, h) in hits.iter().enumerate() {
            assert_eq!(h.load(Ordering::Relaxed), (0..2000).filter(|r| 1 + r % 24 > c).count(), "chunk {c}");
        }
    }

    #[test]
    fn an_owner_takes_the_front_a_thief_the_back_of_a_range() {
        let range = AtomicU64::new(7 << 32 | 2 << 16 | 5);
        assert_eq!(take(&range, 7, true), Some(2));
        assert_eq!(take(&range, 7, false), Some(4));
        assert_eq!(take(&range, 6, true), None, "a late worker of an older job claims nothing");
        assert_eq!(take(&range, 7, false), Some(3));
        assert_eq!(take(&range, 7, true), None, "the range is empty");
        assert_eq!(range.load(Ordering::Relaxed), 7 << 32 | 3 << 16 | 3);
    }

    #[test]
    fn the_caller_finishes_the_job_while_a_worker_is_stuck() {
        // A worker that is slow (descheduled, on a busy machine) holds back only the
        // chunk it claimed: the caller claims and runs all the others.
        let pool = Pool::new(2);
        let ran = AtomicUsize::new(0);
        let t = std::time::Instant::now();
        pool.run(16, &|c| {
            if c == 0 {
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            ran.fetch_add(1, Ordering::Relaxed);
        })
        .unwrap();
        assert_eq!(ran.load(Ordering::Relaxed), 16);
        assert!(t.elapsed() < std::time::Duration::from_millis(2000));
    }

    #[test]
    fn a_chunk_panic_is_reported_and_the_pool_survives() {
        let pool = Pool::new(2);
        let ran = AtomicUsize::new(0);
        let err = pool
            .run(8, &|c| {
                ran.fetch_add(1, Ordering::Relaxed);
                assert!(c != 5, "boom in chunk");
            })
            .unwrap_err();
        assert!(err.contains("boom"));
        assert_eq!(ran.load(Ordering::Relaxed), 8, "the other chunks still ran");
        pool.run(4, &|_| {}).unwrap();
    }
}

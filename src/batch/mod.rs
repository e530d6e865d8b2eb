//! Many environments stepped in one call into caller-owned buffers, on persistent
//! worker threads (EnvPool-style). Sub-env `i` is exactly the single [`Env`] with the
//! same seed and actions, whatever the thread count.

mod outputs;
mod pool;
mod rollout;

use serde::{Deserialize, Serialize};

pub use outputs::{Buffer, Outputs};
pub(crate) use pool::Pool;
pub use rollout::{EpisodeSums, NativePolicy, RolloutOut, Trace, MAX_POLICIES};

use crate::env::{Env, EnvConfig, StepOutcome};
use crate::error::{Error, Result};
use crate::faults::FaultSet;
use crate::info::{write_truth, TRUTH_DIM};
use crate::role::{Action, Role};
use outputs::Row;

/// What happens to a sub-env whose episode ended (Gymnasium's `AutoresetMode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Autoreset {
    /// The step after the end resets the sub-env (reward 0, not done).
    NextStep,
    /// The ending step resets the sub-env and returns the first observation of the
    /// next episode; the final observation goes to `final_obs`.
    SameStep,
    /// No automatic reset: call [`BatchEnv::reset`] with a mask.
    Disabled,
}

impl Autoreset {
    /// Parse `"next_step"`, `"same_step"` or `"disabled"`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "next_step" => Ok(Self::NextStep),
            "same_step" => Ok(Self::SameStep),
            "disabled" => Ok(Self::Disabled),
            _ => Err(Error::Unknown {
                what: "autoreset mode",
                given: name.into(),
                expected: "next_step, same_step, disabled".into(),
            }),
        }
    }
}

/// Number of reward-term columns (`RewardTerms::NAMES`).
pub const TERMS_DIM: usize = crate::env::RewardTerms::NAMES.len();
/// The fewest sub-envs one chunk of a parallel step holds (a chunk costs tens of
/// microseconds, well above the cost of claiming it).
const MIN_CHUNK: usize = 8;
/// The most sub-envs one batch holds (a bigger count is refused before anything is
/// allocated, instead of aborting the process when the allocation fails).
pub const MAX_ENVS: usize = 1 << 20;

/// Which faults the reset sub-envs get.
#[derive(Clone, Copy, Debug)]
pub enum ResetFaults<'a> {
    /// Sampled from each sub-env's scenario distribution.
    Sample,
    /// The same faults for every reset sub-env (an empty set: healthy).
    Same(&'a FaultSet),
    /// Per sub-env (`None`: sampled), one entry per sub-env.
    PerEnv(&'a [Option<FaultSet>]),
}

struct Slot {
    env: Env,
    needs_reset: bool,
}

/// What [`BatchEnv::to_bytes`] saves.
#[derive(Serialize, Deserialize)]
struct BatchState {
    max_steps: u64,
    autoreset: Autoreset,
    truth_every_step: bool,
    lanes: bool,
    slots: Vec<(Vec<u8>, bool)>,
}

/// The batched environment.
pub struct BatchEnv {
    slots: Vec<Slot>,
    role: Role,
    /// The agent's observation fields (`EnvConfig::obs_fields`).
    obs_fields: &'static [crate::obs::ObsField],
    obs_dim: usize,
    max_steps: u64,
    autoreset: Autoreset,
    pool: Option<Pool>,
    serial_below: usize,
    /// Which of the serial and the parallel step is faster right now (a busy machine
    /// can make the parallel one slower): measured, not assumed.
    mode: ModeChooser,
    /// Why the batch refuses to step until a full reset: a panic, or a reset that failed part-way.
    poisoned: Option<Error>,
    panic_at: Option<usize>,
    /// The output buffers (allocated once; [`BatchEnv::outputs`]).
    out: Outputs,
    /// The validated actions of the current step (allocated once).
    actions: Vec<Action>,
    /// Write the ground truth every step (otherwise [`BatchEnv::refresh_truth`]).
    truth_every_step: bool,
    /// Step four sub-envs' plants together in SIMD lanes where possible.
    lanes: bool,
}

/// Chooses between the serial and the parallel step from their measured cost, so that
/// two threads never lose to one on a busy machine. Per mode: a running mean of the
/// wall time per step, each sample clipped to [`ModeChooser::CLIP`] times the mean (a
/// single spike of a noisy or virtualised machine moves it little), plus a slow
/// running mean of what the clip cut off (weight `ALPHA_TAIL` per sample of that mode:
/// a mode whose steps often take many times its mean pays for them in full, a lone
/// spike adds 1/512 of itself). The cheaper mode is used, the other re-measured in a
/// burst of [`ModeChooser::BURST`] steps every `EXPLORE` steps at first; each burst
/// that confirms the choice doubles that interval (up to `EXPLORE_MAX`: an idle
/// machine pays for the slower mode 2 steps in 256, not in 16), a flip resets it. A
/// burst's price is capped too: after a confirming burst the interval is at least what
/// keeps the burst's measured extra time (unclipped, against the used mode's estimate)
/// within [`ModeChooser::BUDGET`] of the time until the next burst (at most
/// `EXPLORE_CAP` steps). Both modes give the same bits.
///
/// Why the tail and the price: next to a CPU-bound process, a parallel step at N = 64
/// is about as fast as a serial one in most steps (median 238-245 µs against 243 µs,
/// this 2-core VM), but 1-3 % of them strand a chunk with a worker that lost its core
/// and last a scheduler slice (~4 ms): its mean is 10-40 % above the serial step's.
/// Clipped at 3x, those steps counted ~0.6 ms and the chooser ran the parallel step
/// most of the time; one exploration burst in 256 steps that strands costs ~6 % of
/// the run. Not clipped at all, one spike of an idle VM flips the choice to the slower
/// mode. `on_simulated_machines_the_chooser_is_within_two_percent_of_the_better_mode`
/// measures both.
///
/// Means, not minima: on a busy machine the parallel step's cost is noisy (a worker
/// that loses its core strands its chunk), and a minimum (the previous estimator)
/// compared the parallel step's best case with the serial step's typical one. With
/// the unused mode's minimum stale and the used one's drifting up, the choice flipped
/// back and forth: next to a CPU-bound process at N = 64 and 1024 it ran the parallel
/// step on 35 % and 45 % of the steps although its own estimates put it 23 % and 29 %
/// above the serial one.
#[derive(Clone, Copy, Debug)]
struct ModeChooser {
    cost: [f64; 2],
    steps: u64,
    interval: u64,
    next: u64,
    /// Steps left in the current exploration burst (0: none running).
    burst: u32,
    /// The mode the current burst explores, and whether parallel was the cheaper one
    /// when it started.
    explored: bool,
    before: bool,
    /// Wall time of the current burst's steps so far (unclipped).
    burst_seconds: f64,
    /// Per mode, the running mean of what the clip cut off a sample.
    tail: [f64; 2],
}

impl ModeChooser {
    const EXPLORE: u64 = 16;
    const EXPLORE_MAX: u64 = 256;
    /// The longest interval the price of a burst can ask for.
    const EXPLORE_CAP: u64 = 8192;
    /// The share of the run a burst's extra time may take.
    const BUDGET: f64 = 0.01;
    /// Steps of the other mode per exploration.
    const BURST: u32 = 2;
    /// Weight of a new sample in the used mode's mean, and in an explored one's.
    const ALPHA: f64 = 0.125;
    const ALPHA_BURST: f64 = 0.5;
    /// A sample counts as at most this many times the mode's mean in `cost`...
    const CLIP: f64 = 1.5;
    /// ...and the rest in `tail`, with this weight.
    const ALPHA_TAIL: f64 = 1.0 / 512.0;

    fn new() -> Self {
        Self {
            cost: [f64::NAN; 2],
            steps: 0,
            interval: Self::EXPLORE,
            next: Self::EXPLORE,
            burst: 0,
            explored: false,
            before: false,
            burst_seconds: 0.0,
            tail: [0.0; 2],
        }
    }

    /// `true` for the parallel step.
    fn parallel(&mut self) -> bool {
        self.steps += 1;
        let [serial, parallel] = self.estimates();
        if parallel.is_nan() {
            return true;
        }
        if serial.is_nan() {
            return false;
        }
        let best = parallel <= serial;
        if self.burst == 0 && self.steps >= self.next {
            (self.burst, self.explored, self.before, self.burst_seconds) = (Self::BURST, !best, best, 0.0);
        }
        if self.burst > 0 {
            self.explored
        } else {
            best
        }
    }

    /// Per mode (serial, parallel) the expected seconds per step: the clipped mean and
    /// the tail.
    fn estimates(&self) -> [f64; 2] {
        [self.cost[0] + self.tail[0], self.cost[1] + self.tail[1]]
    }

    fn record(&mut self, parallel: bool, seconds: f64) {
        let exploring = self.burst > 0;
        let mode = usize::from(parallel);
        let c = &mut self.cost[mode];
        if c.is_nan() {
            *c = seconds;
        } else {
            let alpha = if exploring { Self::ALPHA_BURST } else { Self::ALPHA };
            let clipped = seconds.min(Self::CLIP * *c);
            self.tail[mode] += Self::ALPHA_TAIL * (seconds - clipped - self.tail[mode]);
            *c += alpha * (clipped - *c);
        }
        if exploring {
            self.burst -= 1;
            self.burst_seconds += seconds;
            if self.burst == 0 {
                // A burst that confirms the choice is explored less often, and a costly
                // one at most BUDGET of the time.
                let [serial, parallel] = self.estimates();
                let after = parallel <= serial;
                self.interval = if after == self.before {
                    let used = if after { parallel } else { serial };
                    let extra = self.burst_seconds - f64::from(Self::BURST) * used;
                    let priced = (extra / (Self::BUDGET * used)).ceil();
                    let priced = if priced.is_finite() { (priced as u64).min(Self::EXPLORE_CAP) } else { 0 };
                    (self.interval * 2).min(Self::EXPLORE_MAX).max(priced)
                } else {
                    Self::EXPLORE
                };
                self.next = self.steps + self.interval;
            }
        }
    }
}

impl BatchEnv {
    /// `num_envs` sub-envs of `cfg` on `num_threads` participants (1 = serial),
    /// truncating at `max_steps` steps (0 = never).
    pub fn new(
        cfg: EnvConfig,
        num_envs: usize,
        num_threads: usize,
        max_steps: u64,
        autoreset: Autoreset,
    ) -> Result<Self> {
        if num_envs == 0 {
            return Err(Error::OutOfRange { name: "num_envs".into(), value: 0.0, allowed: ">= 1".into() });
        }
        if num_threads == 0 || num_threads > 1024 {
            return Err(Error::OutOfRange {
                name: "num_threads".into(),
                value: num_threads as f64,
                allowed: "an integer in [1, 1024]".into(),
            });
        }
        if num_envs > MAX_ENVS {
            return Err(Error::OutOfRange {
                name: "num_envs".into(),
                value: num_envs as f64,
                allowed: format!("an integer in [1, {MAX_ENVS}]"),
            });
        }
        let proto = Env::new(cfg)?;
        let out = Outputs::new(num_envs, cfg.obs_dim())?;
        let mut actions = Vec::new();
        actions.try_reserve_exact(num_envs).map_err(|_| Error::OutOfRange {
            name: "num_envs".into(),
            value: num_envs as f64,
            allowed: "small enough for the actions to fit in memory".into(),
        })?;
        actions.resize(num_envs, Action::Engage(false));
        let mut slots = Vec::new();
        slots.try_reserve_exact(num_envs).map_err(|_| Error::OutOfRange {
            name: "num_envs".into(),
            value: num_envs as f64,
            allowed: format!("small enough to fit in memory ({} bytes per sub-env)", std::mem::size_of::<Slot>()),
        })?;
        for _ in 0..num_envs {
            slots.push(Slot { env: proto.clone(), needs_reset: false });
        }
        let threads = num_threads.min(num_envs);
        Ok(Self {
            slots,
            role: cfg.role,
            obs_fields: cfg.obs_fields(),
            obs_dim: cfg.obs_dim(),
            max_steps,
            autoreset,
            pool: (threads > 1).then(|| Pool::new(threads)),
            serial_below: 32,
            mode: ModeChooser::new(),
            poisoned: None,
            panic_at: None,
            out,
            actions,
            truth_every_step: false,
            lanes: true,
        })
    }

    /// The output buffers: what the last [`BatchEnv::step`] / [`BatchEnv::reset`] wrote.
    pub fn outputs(&self) -> &Outputs {
        &self.out
    }

    /// Write the ground truth into [`Outputs::truth`] on every step (off by default;
    /// [`BatchEnv::refresh_truth`] writes it on demand).
    pub fn set_truth_every_step(&mut self, on: bool) {
        self.truth_every_step = on;
    }

    /// Step groups of four sub-envs with their plants in SIMD lanes (`lanes`;
    /// on by default). The bits are the same either way; off is for measuring the gain.
    pub fn set_lanes(&mut self, on: bool) {
        self.lanes = on;
    }

    /// Number of sub-envs.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Always false (a batch has at least one sub-env).
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// The agent role of every sub-env.
    pub fn role(&self) -> Role {
        self.role
    }

    /// Observation length per sub-env.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// What the agents observe (one layout for every sub-env).
    pub fn observation(&self) -> crate::obs::Observation {
        self.slots[0].env.config().observation
    }

    /// Threads used (1 = serial).
    pub fn threads(&self) -> usize {
        self.pool.as_ref().map_or(1, Pool::threads)
    }

    /// Sub-env `i`.
    pub fn env(&self, i: usize) -> Option<&Env> {
        self.slots.get(i).map(|s| &s.env)
    }

    /// Give sub-env `i` its own configuration (same role), used from its next reset.
    pub fn reconfigure(&mut self, i: usize, cfg: EnvConfig) -> Result<()> {
        let n = self.len();
        let slot = self.slots.get_mut(i).ok_or_else(|| Error::OutOfRange {
            name: "index".into(),
            value: i as f64,
            allowed: format!("in [0, {n})"),
        })?;
        let now = slot.env.config();
        if (cfg.role, cfg.observation) != (now.role, now.observation) {
            return Err(Error::Invalid(format!(
                "cannot change the role or observation ({} / {}) to {} / {} by reconfiguring: every sub-env has one observation layout",
                now.role.name(),
                now.observation.name(),
                cfg.role.name(),
                cfg.observation.name()
            )));
        }
        slot.env.reconfigure(cfg)
    }

    /// Testing aid: make the worker that steps sub-env `i` panic on the next step.
    pub fn debug_panic_next_step(&mut self, i: usize) {
        self.panic_at = Some(i);
    }

    /// Reset the sub-envs selected by `mask` (all when `None`), seeding sub-env `i`
    /// with `seeds[i]` when given; their observations go to [`Outputs::obs`].
    pub fn reset(
        &mut self,
        seeds: Option<&[u64]>,
        mask: Option<&[bool]>,
        faults: ResetFaults<'_>,
        healthy: Option<bool>,
    ) -> Result<()> {
        let n = self.len();
        check_len("seeds", seeds.map(<[u64]>::len), n)?;
        if let ResetFaults::PerEnv(f) = faults {
            check_len("faults", Some(f.len()), n)?;
        }
        check_len("reset_mask", mask.map(<[bool]>::len), n)?;
        for (i, slot) in self.slots.iter_mut().enumerate() {
            if mask.is_some_and(|m| !m[i]) {
                continue;
            }
            let f = match faults {
                ResetFaults::Sample => None,
                ResetFaults::Same(f) => Some(*f),
                ResetFaults::PerEnv(f) => f[i],
            };
            // A sub-env whose reset fails (or panics) leaves the batch with some
            // sub-envs in new episodes and some in old ones: it refuses to step until
            // a reset of all of them succeeds.
            let reset = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                slot.env.reset(seeds.map(|s| s[i]), f, healthy)
            }));
            let err = match reset {
                Ok(Ok(())) => None,
                Ok(Err(e)) => Some(e),
                Err(p) => Some(Error::Panicked(crate::error::panic_message(p))),
            };
            if let Some(e) = err {
                self.poisoned = Some(match &e {
                    Error::Panicked(_) => e.clone(),
                    _ => Error::Invalid(format!(
                        "the last reset failed at sub-env {i} ({e}); reset every sub-env before stepping again"
                    )),
                });
                return Err(e);
            }
            slot.needs_reset = false;
            slot.env.write_obs(self.out.row(i).obs);
        }
        if mask.is_none() {
            self.poisoned = None;
        }
        Ok(())
    }

    /// The batch's state: every sub-env's ([`Env::to_bytes`], its configuration
    /// included) and whether it resets at its next step, the step limit, the
    /// autoreset mode and whether the truth is written every step; sealed like a single
    /// env's state. The thread count is not part of it (a restored batch takes its
    /// own). A poisoned batch (a panic, or a reset that failed part-way) is refused:
    /// reset it first.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        if let Some(e) = &self.poisoned {
            return Err(Error::Invalid(format!("cannot save a batch that refuses to step ({e})")));
        }
        let state = BatchState {
            max_steps: self.max_steps,
            autoreset: self.autoreset,
            truth_every_step: self.truth_every_step,
            lanes: self.lanes,
            slots: self.slots.iter().map(|s| Ok((s.env.to_bytes()?, s.needs_reset))).collect::<Result<_>>()?,
        };
        crate::codec::encode(&state)
    }

    /// Restore a batch saved with [`BatchEnv::to_bytes`] on `num_threads` threads:
    /// every sub-env as [`Env::from_bytes`] restores it (checked the same way), their
    /// observations written to [`Outputs::obs`] as the last step left them. A state
    /// whose sub-envs disagree on the role is refused with [`Error::State`].
    pub fn from_bytes(bytes: &[u8], num_threads: usize) -> Result<Self> {
        let state: BatchState = crate::codec::decode(bytes)?;
        let envs = state.slots.iter().map(|(b, _)| Env::from_bytes(b)).collect::<Result<Vec<Env>>>()?;
        let first = envs.first().ok_or_else(|| Error::State("a saved batch with no sub-envs".into()))?;
        let view = |e: &Env| (e.config().role, e.config().observation);
        if let Some(i) = envs.iter().position(|e| view(e) != view(first)) {
            return Err(Error::State(format!(
                "sub-env {i} of the saved batch has another role or observation than sub-env 0"
            )));
        }
        let mut batch = Self::new(*first.config(), envs.len(), num_threads, state.max_steps, state.autoreset)?;
        batch.truth_every_step = state.truth_every_step;
        batch.lanes = state.lanes;
        for (i, (env, (_, needs_reset))) in envs.into_iter().zip(&state.slots).enumerate() {
            batch.slots[i] = Slot { env, needs_reset: *needs_reset };
            batch.slots[i].env.write_obs(batch.out.row(i).obs);
        }
        batch.refresh_truth();
        Ok(batch)
    }

    /// Write every info value of every sub-env (the single env's info table,
    /// [`crate::info::INFO_LEN`] floats per sub-env, row after row) into `out`: what the
    /// vector env's `ground_truth="all"` reports. `out` must hold `len() * INFO_LEN`
    /// floats.
    pub fn write_info(&self, out: &mut [f64]) -> Result<()> {
        let w = crate::info::INFO_LEN;
        check_len("info buffer", Some(out.len()), self.len() * w)?;
        for (slot, row) in self.slots.iter().zip(out.chunks_exact_mut(w)) {
            crate::info::write_info(&slot.env, row, false);
        }
        Ok(())
    }

    /// Write the ground truth of every sub-env into [`Outputs::truth`] now.
    pub fn refresh_truth(&mut self) {
        for (i, slot) in self.slots.iter().enumerate() {
            write_truth(&slot.env, self.out.row(i).truth);
        }
    }

    /// Step every sub-env once: `actions` holds `N` flat actions of
    /// `role.action_space().width()` entries each (0/1 for the supervisor and the
    /// isolator), validated before any sub-env moves. The results go to
    /// [`BatchEnv::outputs`].
    pub fn step(&mut self, actions: &[f64]) -> Result<()> {
        if let Some(e) = &self.poisoned {
            return Err(e.clone());
        }
        let n = self.len();
        let role = self.role;
        role.check_actions(actions, n)?;
        let w = role.action_space().width();
        for (a, v) in self.actions.iter_mut().zip(actions.chunks_exact(w)) {
            *a = role.action_unchecked(v);
        }

        let (max_steps, autoreset, panic_at) = (self.max_steps, self.autoreset, self.panic_at.take());
        let (truth, lanes) = (self.truth_every_step, self.lanes);
        let parallel = self.pool.is_some() && n >= self.serial_below && self.mode.parallel();
        let chunks = match &self.pool {
            Some(p) if parallel => p.chunks_for(n, MIN_CHUNK),
            _ => 1,
        };
        let started = std::time::Instant::now();
        let slots = outputs::Ptr::new(self.slots.as_mut_ptr());
        let acts = &self.actions;
        let base = self.out.base();
        // Chunks of whole groups of four (the SIMD lanes of `step_range`).
        let size = n.div_ceil(chunks).next_multiple_of(4);
        let job = move |c: usize| {
            let (start, stop) = ((c * size).min(n), ((c + 1) * size).min(n));
            // SAFETY: chunk `c` alone owns sub-envs and rows `start..stop`, all below `n`;
            // `Pool::run` joins every chunk before returning (and the serial step runs the
            // one chunk on this thread).
            unsafe { step_range(slots, base, acts, start, stop, panic_at, max_steps, autoreset, truth, lanes) };
        };
        let result = if chunks > 1 {
            match &self.pool {
                Some(p) => p.run(n.div_ceil(size), &job),
                None => Ok(()),
            }
        } else {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job(0))).map_err(crate::error::panic_message)
        };
        if self.pool.is_some() && n >= self.serial_below {
            self.mode.record(chunks > 1, started.elapsed().as_secs_f64());
        }
        result.map_err(|msg| {
            self.poisoned = Some(Error::Panicked(msg.clone()));
            Error::Panicked(msg)
        })
    }
}

impl std::fmt::Debug for BatchEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BatchEnv")
            .field("num_envs", &self.len())
            .field("role", &self.role)
            .field("threads", &self.threads())
            .field("max_steps", &self.max_steps)
            .field("autoreset", &self.autoreset)
            .finish()
    }
}

fn check_len(name: &str, got: Option<usize>, expected: usize) -> Result<()> {
    match got {
        Some(g) if g != expected => Err(Error::Shape { name: name.into(), got: g, expected }),
        _ => Ok(()),
    }
}

/// Step sub-envs `start..stop`: four at a time with their plants in SIMD lanes
/// ([`Env::step4_unchecked`]) where four consecutive ones can be, one by one otherwise.
/// Each sub-env's bits are the same either way.
///
/// # Safety
/// `start..stop` must be in bounds and owned by the caller alone (no other live
/// reference to those slots or rows).
#[allow(clippy::too_many_arguments)]
unsafe fn step_range(
    slots: outputs::Ptr<Slot>,
    base: outputs::Base,
    acts: &[Action],
    start: usize,
    stop: usize,
    panic_at: Option<usize>,
    max_steps: u64,
    autoreset: Autoreset,
    truth: bool,
    lanes: bool,
) {
    let mut i = start;
    while i < stop {
        // SAFETY: `i..i + 4` within `start..stop` (checked), owned by the caller.
        let group = (lanes && i + 4 <= stop).then(|| unsafe { [0, 1, 2, 3].map(|k| &mut *slots.at(i + k)) });
        if let Some(group) = group.filter(|g| groupable(g, autoreset) && panic_at.is_none_or(|p| p < i || p >= i + 4)) {
            let [a, b, c, d] = group;
            let outs = Env::step4_unchecked(
                [&mut a.env, &mut b.env, &mut c.env, &mut d.env],
                [0, 1, 2, 3].map(|k| acts[i + k]),
            );
            for (k, (slot, out)) in [a, b, c, d].into_iter().zip(outs).enumerate() {
                // SAFETY: row `i + k` is owned by the caller.
                let mut row = unsafe { base.row(i + k) };
                let _ = finish_slot(slot, out, max_steps, autoreset, &mut row);
                if truth {
                    write_truth(&slot.env, row.truth);
                }
            }
            i += 4;
        } else {
            // SAFETY: `i < stop`, owned by the caller.
            let (slot, row) = unsafe { (&mut *slots.at(i), base.row(i)) };
            step_one(slot, acts[i], i, panic_at, max_steps, autoreset, truth, row);
            i += 1;
        }
    }
}

/// Whether four slots can be stepped together: none resets this step, all share the
/// physics step and frame skip.
fn groupable(g: &[&mut Slot; 4], autoreset: Autoreset) -> bool {
    g.iter().all(|s| !(s.needs_reset && autoreset == Autoreset::NextStep) && s.env.lane_compatible(&g[0].env))
}

/// Step sub-env `i` alone.
#[allow(clippy::too_many_arguments)]
#[inline]
fn step_one(
    slot: &mut Slot,
    action: Action,
    i: usize,
    panic_at: Option<usize>,
    max_steps: u64,
    autoreset: Autoreset,
    truth: bool,
    mut row: Row<'_>,
) {
    if panic_at == Some(i) {
        panic!("debug panic requested for sub-env {i}");
    }
    step_slot(slot, action, max_steps, autoreset, &mut row);
    if truth {
        write_truth(&slot.env, row.truth);
    }
}

#[inline]
fn step_slot(slot: &mut Slot, action: Action, max_steps: u64, autoreset: Autoreset, row: &mut Row<'_>) {
    if slot.needs_reset && autoreset == Autoreset::NextStep {
        // Sampling a fresh scenario cannot fail: the config was validated at construction.
        let _ = slot.env.reset(None, None, None);
        slot.needs_reset = false;
        slot.env.write_obs(row.obs);
        row.reward[0] = 0.0;
        row.terminated[0] = false;
        row.truncated[0] = false;
        row.terms.fill(0.0);
        row.false_alarm[0] = false;
        row.reset[0] = true;
        return;
    }
    let out = slot.env.step_unchecked(action);
    let _ = finish_slot(slot, out, max_steps, autoreset, row);
}

/// Whether the step that gave `out` ended `env`'s episode: `(terminated, truncated)`,
/// truncated at `max_steps` steps (0 = never) unless terminated.
#[inline]
fn episode_end(env: &Env, out: &StepOutcome, max_steps: u64) -> (bool, bool) {
    let terminated = out.termination.is_some();
    (terminated, !terminated && max_steps > 0 && env.episode_steps() >= max_steps)
}

/// Write a stepped sub-env's outputs and handle its end of episode; `true` if it ended.
#[inline]
fn finish_slot(slot: &mut Slot, out: StepOutcome, max_steps: u64, autoreset: Autoreset, row: &mut Row<'_>) -> bool {
    let (terminated, truncated) = episode_end(&slot.env, &out, max_steps);
    slot.env.write_obs(row.obs);
    row.reward[0] = out.reward.total();
    row.terminated[0] = terminated;
    row.truncated[0] = truncated;
    row.terms.copy_from_slice(&out.reward.to_array());
    row.false_alarm[0] = out.false_alarm;
    row.reset[0] = false;
    if terminated || truncated {
        match autoreset {
            Autoreset::SameStep => {
                row.final_obs.copy_from_slice(row.obs);
                let _ = slot.env.reset(None, None, None);
                slot.env.write_obs(row.obs);
                row.reset[0] = true;
            }
            Autoreset::NextStep | Autoreset::Disabled => slot.needs_reset = true,
        }
    }
    terminated || truncated
}

#[cfg(test)]
mod tests {
    use super::ModeChooser;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn the_chooser_follows_the_cheaper_mode_and_keeps_measuring_the_other() {
        let mut m = ModeChooser::new();
        assert!(m.parallel(), "first the parallel step is measured");
        m.record(true, 2e-3);
        assert!(!m.parallel(), "then the serial one");
        m.record(false, 1e-3);
        // A busy machine: parallel (2 ms) costs more than serial (1 ms).
        let mut parallel_steps = 0;
        for _ in 0..160 {
            let p = m.parallel();
            parallel_steps += usize::from(p);
            m.record(p, if p { 2e-3 } else { 1e-3 });
        }
        // One exploration burst of 2 at step 16; it cost 2 ms more than serial steps, so
        // the next waits 200 steps (1 % of the time).
        assert_eq!(parallel_steps, ModeChooser::BURST as usize, "only the explorations run in parallel");
        assert_eq!(m.interval, 200);
        // The machine becomes idle: parallel drops to 0.5 ms and takes over at its next
        // exploration; after that serial runs only when explored.
        let mut serial_steps = 0;
        let mut switched = None;
        for i in 0..800 {
            let p = m.parallel();
            serial_steps += usize::from(!p);
            if p && switched.is_none() {
                switched = Some(i);
            }
            m.record(p, if p { 0.5e-3 } else { 1e-3 });
        }
        let switched = switched.expect("parallel takes over");
        assert!(switched <= 200, "{switched}");
        // Bursts after the flip at intervals 16, 32, 64, 128, 256, 256: six.
        assert!(serial_steps <= switched + 6 * ModeChooser::BURST as usize, "{serial_steps}");
        // A single slow spike does not flip the choice.
        m.record(true, 50e-3);
        let [serial, parallel] = m.estimates();
        assert!(parallel < serial, "{:?}", m.estimates());
    }

    #[test]
    fn a_noisy_mode_is_judged_by_its_mean_not_its_best_case() {
        // Parallel alternates 0.5 ms and 3 ms (mean 1.75 ms, the stranded chunks of a
        // busy machine), serial is a steady 1 ms: serial wins, and parallel runs only
        // in exploration bursts (a minimum would have chosen parallel).
        let mut m = ModeChooser::new();
        let mut parallel_steps = 0;
        for i in 0..4000 {
            let p = m.parallel();
            parallel_steps += usize::from(p);
            m.record(
                p,
                if !p {
                    1e-3
                } else if i % 2 == 0 {
                    0.5e-3
                } else {
                    3e-3
                },
            );
        }
        assert!(parallel_steps <= 4000 / 16, "{parallel_steps} parallel steps of 4000");
        let [serial, parallel] = m.estimates();
        assert!(serial < parallel, "{:?}", m.estimates());
    }

    /// A mode's step time: `base`, or with probability `rate` a `slow` one.
    #[derive(Clone, Copy)]
    struct Cost {
        base: f64,
        rate: f64,
        slow: f64,
    }

    impl Cost {
        fn mean(self) -> f64 {
            (1.0 - self.rate) * self.base + self.rate * self.slow
        }
    }

    /// Seconds the chooser (or, with `fixed`, always one mode) spends on `steps` steps of
    /// a machine whose two modes cost `serial` and `parallel`, and how many steps ran in
    /// parallel. One draw per step, so that a fixed mode sees the same slow steps.
    fn simulate(
        m: &mut ModeChooser,
        fixed: Option<bool>,
        serial: Cost,
        parallel: Cost,
        steps: usize,
        seed: u64,
    ) -> (f64, usize) {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let (mut total, mut parallel_steps) = (0.0, 0);
        for _ in 0..steps {
            let p = fixed.unwrap_or_else(|| m.parallel());
            let c = if p { parallel } else { serial };
            let t = if rng.random::<f64>() < c.rate { c.slow } else { c.base };
            total += t;
            parallel_steps += usize::from(p);
            m.record(p, t);
        }
        (total, parallel_steps)
    }

    /// The better fixed mode's seconds over the chooser's on the same draws.
    fn efficiency(phases: &[(Cost, Cost)], steps: usize, seed: u64) -> f64 {
        let run = |fixed| {
            let mut m = ModeChooser::new();
            let t: f64 = phases
                .iter()
                .enumerate()
                .map(|(i, &(serial, parallel))| simulate(&mut m, fixed, serial, parallel, steps, seed + i as u64).0)
                .sum();
            t
        };
        run(Some(false)).min(run(Some(true))) / run(None)
    }

    #[test]
    fn on_simulated_machines_the_chooser_is_within_two_percent_of_the_better_mode() {
        // N = 64 next to a CPU-bound process (measured: serial ~0.24 ms; parallel about
        // as fast in most steps, 1-3 % of them stranding a chunk for a ~4 ms scheduler
        // slice), an idle machine with VM spikes on both modes, and N = 16384.
        let c = |base: f64, rate, slow: f64| Cost { base: base * 1e-3, rate, slow: slow * 1e-3 };
        let cases = [
            ("loaded, parallel strands 2 %", c(0.24, 0.01, 1.0), c(0.19, 0.02, 4.0)),
            ("loaded, parallel strands 5 %", c(0.24, 0.01, 1.0), c(0.19, 0.05, 4.0)),
            ("loaded, parallel as fast, strands 2 %", c(0.24, 0.01, 1.0), c(0.235, 0.02, 4.0)),
            ("loaded, parallel strands 0.5 % (parallel wins)", c(0.24, 0.01, 1.0), c(0.19, 0.005, 4.0)),
            ("idle, 10 ms spikes 0.1 %", c(0.25, 0.001, 10.0), c(0.13, 0.001, 10.0)),
            ("idle, 2 ms spikes 1 %", c(0.25, 0.01, 2.0), c(0.13, 0.01, 2.0)),
            ("N = 16384 idle", c(60.0, 0.001, 100.0), c(32.0, 0.001, 100.0)),
        ];
        for (name, serial, parallel) in cases {
            assert!(parallel.mean() < serial.mean() || name.starts_with("loaded, parallel"), "{name}");
            for seed in 0..10 {
                let e = efficiency(&[(serial, parallel)], 50_000, seed);
                assert!(e >= 0.98, "{name}, seed {seed}: {e:.4} of the better mode");
            }
        }
        // The machine changes under it: idle, then loaded, then idle again.
        let (idle, loaded) = ((c(0.25, 0.001, 10.0), c(0.13, 0.001, 10.0)), (c(0.24, 0.01, 1.0), c(0.19, 0.03, 4.0)));
        for seed in 0..10 {
            let e = efficiency(&[idle, loaded, idle], 50_000, seed);
            // The better fixed mode is wrong in some phase: the chooser beats it.
            assert!(e >= 1.0, "idle, loaded, idle, seed {seed}: {e:.4} of the better fixed mode");
        }
    }
}

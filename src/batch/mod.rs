//! Many environments stepped in one call into caller-owned buffers, on persistent
//! worker threads (EnvPool-style). Sub-env `i` is exactly the single [`Env`] with the
//! same seed and actions, whatever the thread count.

mod pool;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

pub use pool::Pool;

use crate::env::{Action, Env, EnvConfig, Role};
use crate::error::{Error, Result};
use crate::faults::FaultSet;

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

/// Columns of the optional ground-truth buffer, in order. Event times are `+inf` until
/// the event happens; `isolated_joint` is -1 and `isolated_category` 0 while undecided.
pub const TRUTH_COLUMNS: &[&str] = &[
    "fault_active",
    "fault_onset",
    "alarm_time",
    "engage_time",
    "engaged",
    "time",
    "true_fault_torque_0",
    "true_fault_torque_1",
    "true_fault_torque_2",
    "estimated_fault_torque_0",
    "estimated_fault_torque_1",
    "estimated_fault_torque_2",
    "diverged",
    "tracking_sq_0",
    "tracking_sq_1",
    "tracking_sq_2",
    "engaged_joint_0",
    "engaged_joint_1",
    "engaged_joint_2",
    "fault_joint_0",
    "fault_joint_1",
    "fault_joint_2",
    "isolated_joint",
    "isolated_category",
    "isolation_time",
    "alarm_time_velocity",
    "alarm_time_torque",
    "alarm_time_kinematic",
];
/// Number of ground-truth columns.
pub const TRUTH_DIM: usize = TRUTH_COLUMNS.len();
/// Number of reward-term columns (tracking, false alarm, delay, control).
pub const TERMS_DIM: usize = 4;
/// The fewest sub-envs one chunk of a parallel step holds (a chunk costs tens of
/// microseconds, well above the cost of claiming it).
const MIN_CHUNK: usize = 8;
/// The most sub-envs one batch holds (a bigger count is refused before anything is
/// allocated, instead of aborting the process when the allocation fails).
pub const MAX_ENVS: usize = 1 << 20;

/// Actions for all sub-envs.
#[derive(Clone, Copy, Debug)]
pub enum Actions<'a> {
    /// Supervisor role: one 0/1 per sub-env.
    Engage(&'a [i64]),
    /// Controller role: three normalised entries per sub-env, row-major.
    Correction(&'a [f64]),
    /// Isolator role: three 0/1 entries per sub-env, row-major.
    Isolate(&'a [i64]),
}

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

/// Caller-owned output buffers (row-major, one row per sub-env).
pub struct Buffers<'a> {
    /// `N x obs_dim` observations.
    pub obs: &'a mut [f64],
    /// `N` rewards.
    pub reward: &'a mut [f64],
    /// `N` terminated flags.
    pub terminated: &'a mut [bool],
    /// `N` truncated flags.
    pub truncated: &'a mut [bool],
    /// `N x 4` reward terms.
    pub terms: &'a mut [f64],
    /// `N` flags: the sub-env was reset during this call (NEXT_STEP) or its episode
    /// ended and it was reset (SAME_STEP).
    pub reset: &'a mut [bool],
    /// `N x obs_dim` final observations (written for SAME_STEP ends only).
    pub final_obs: &'a mut [f64],
    /// Optional `N x TRUTH_DIM` ground truth.
    pub truth: Option<&'a mut [f64]>,
}

/// Owned output buffers for Rust callers of [`BatchEnv::step`] (the Python env
/// passes NumPy arrays instead).
#[derive(Clone, Debug, Default)]
pub struct OwnedBuffers {
    /// `N x obs_dim` observations.
    pub obs: Vec<f64>,
    /// `N` rewards.
    pub reward: Vec<f64>,
    /// `N` terminated flags.
    pub terminated: Vec<bool>,
    /// `N` truncated flags.
    pub truncated: Vec<bool>,
    /// `N x TERMS_DIM` reward terms.
    pub terms: Vec<f64>,
    /// `N` reset flags.
    pub reset: Vec<bool>,
    /// `N x obs_dim` final observations.
    pub final_obs: Vec<f64>,
    /// `N x TRUTH_DIM` ground truth (empty when not requested).
    pub truth: Vec<f64>,
}

impl OwnedBuffers {
    /// Zeroed buffers for `env`, with a ground-truth buffer when `truth` is set.
    pub fn for_env(env: &BatchEnv, truth: bool) -> Self {
        let (n, d) = (env.len(), env.obs_dim());
        Self {
            obs: vec![0.0; n * d],
            reward: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            terms: vec![0.0; n * TERMS_DIM],
            reset: vec![false; n],
            final_obs: vec![0.0; n * d],
            truth: if truth { vec![0.0; n * TRUTH_DIM] } else { Vec::new() },
        }
    }

    /// Borrow as the [`Buffers`] that [`BatchEnv::step`] writes into.
    pub fn buffers(&mut self) -> Buffers<'_> {
        Buffers {
            obs: &mut self.obs,
            reward: &mut self.reward,
            terminated: &mut self.terminated,
            truncated: &mut self.truncated,
            terms: &mut self.terms,
            reset: &mut self.reset,
            final_obs: &mut self.final_obs,
            truth: if self.truth.is_empty() { None } else { Some(&mut self.truth) },
        }
    }
}

struct Slot {
    env: Env,
    needs_reset: bool,
}

/// The batched environment.
pub struct BatchEnv {
    slots: Vec<Slot>,
    role: Role,
    obs_dim: usize,
    max_steps: u64,
    autoreset: Autoreset,
    pool: Option<Pool>,
    serial_below: usize,
    /// Which of the serial and the parallel step is faster right now (a busy machine
    /// can make the parallel one slower): measured, not assumed.
    mode: ModeChooser,
    poisoned: Option<String>,
    panic_at: Option<usize>,
}

/// Chooses between the serial and the parallel step from their measured cost, so that
/// two threads never lose to one on a busy machine: per mode a decaying minimum of the
/// wall time per step (robust to the spikes of a noisy or virtualised machine, and
/// rising by `DRIFT` per sample when the cost really grows), the cheaper mode used,
/// the other re-measured every `EXPLORE` steps. Both modes give the same bits.
#[derive(Clone, Copy, Debug)]
struct ModeChooser {
    cost: [f64; 2],
    steps: u64,
}

impl ModeChooser {
    const EXPLORE: u64 = 16;
    const DRIFT: f64 = 1.05;

    fn new() -> Self {
        Self { cost: [f64::NAN; 2], steps: 0 }
    }

    /// `true` for the parallel step.
    fn parallel(&mut self) -> bool {
        self.steps += 1;
        let [serial, parallel] = self.cost;
        if parallel.is_nan() {
            return true;
        }
        if serial.is_nan() {
            return false;
        }
        let best = parallel <= serial;
        if self.steps % Self::EXPLORE == 0 {
            !best
        } else {
            best
        }
    }

    fn record(&mut self, parallel: bool, seconds: f64) {
        let c = &mut self.cost[usize::from(parallel)];
        *c = if c.is_nan() { seconds } else { seconds.min(*c * Self::DRIFT) };
    }
}

struct Ptr<T>(*mut T);
impl<T> Clone for Ptr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Ptr<T> {}
// SAFETY: each chunk touches a disjoint range; `Pool::run` joins before returning.
unsafe impl<T> Send for Ptr<T> {}
unsafe impl<T> Sync for Ptr<T> {}

impl<T> Ptr<T> {
    /// # Safety
    /// `start..start + len` must be in bounds and not aliased by another chunk.
    unsafe fn slice<'a>(self, start: usize, len: usize) -> &'a mut [T] {
        std::slice::from_raw_parts_mut(self.0.add(start), len)
    }
}

/// The time of an event, `+inf` while it has not happened (as in the single env's info).
fn when(t: Option<f64>) -> f64 {
    t.unwrap_or(f64::INFINITY)
}

fn write_truth(env: &Env, row: &mut [f64]) {
    let s = env.sim();
    let onset = s.scenario().faults.first_onset();
    let (engaged, engage_time) = s.engaged();
    row[0] = if onset.is_some_and(|t0| s.time() >= t0) { 1.0 } else { 0.0 };
    row[1] = when(onset);
    row[2] = when(s.alarm().time);
    row[3] = when(engage_time);
    row[4] = if engaged { 1.0 } else { 0.0 };
    row[5] = s.time();
    row[6..9].copy_from_slice(s.true_fault_torque().as_slice());
    row[9..12].copy_from_slice(s.estimated_fault_torque().as_slice());
    row[12] = if s.termination().is_some() { 1.0 } else { 0.0 };
    row[13..16].copy_from_slice(env.last_report().track_sq.as_slice());
    let engaged = s.engaged_joints();
    let faulty = s.scenario().faults.onset_mask(f64::INFINITY);
    for j in 0..3 {
        row[16 + j] = if engaged[j] { 1.0 } else { 0.0 };
        row[19 + j] = if faulty[j] { 1.0 } else { 0.0 };
    }
    let d = s.decision();
    row[22] = d.joint.map_or(-1.0, |j| j as f64);
    row[23] = if d.joint.is_some() { f64::from(d.category_code()) } else { 0.0 };
    row[24] = when(d.joint_time);
    row[25] = when(s.alarm_adaptive().time);
    row[26] = when(s.alarm_torque().time);
    row[27] = when(s.alarm_kinematic().time);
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
            obs_dim: cfg.role.obs_dim(),
            max_steps,
            autoreset,
            pool: (threads > 1).then(|| Pool::new(threads)),
            serial_below: 32,
            mode: ModeChooser::new(),
            poisoned: None,
            panic_at: None,
        })
    }

    /// Number of sub-envs.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Always false (a batch has at least one sub-env).
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Observation length per sub-env.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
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
        slot.env.reconfigure(cfg)
    }

    /// Testing aid: make the worker that steps sub-env `i` panic on the next step.
    pub fn debug_panic_next_step(&mut self, i: usize) {
        self.panic_at = Some(i);
    }

    /// Reset the sub-envs selected by `mask` (all when `None`), seeding sub-env `i`
    /// with `seeds[i]` when given, and write their observations into `obs`.
    pub fn reset(
        &mut self,
        seeds: Option<&[u64]>,
        mask: Option<&[bool]>,
        faults: ResetFaults<'_>,
        healthy: Option<bool>,
        obs: &mut [f64],
    ) -> Result<()> {
        let n = self.len();
        check_len("seeds", seeds.map(<[u64]>::len), n)?;
        if let ResetFaults::PerEnv(f) = faults {
            check_len("faults", Some(f.len()), n)?;
        }
        check_len("reset_mask", mask.map(<[bool]>::len), n)?;
        check_len("obs", Some(obs.len()), n * self.obs_dim)?;
        let d = self.obs_dim;
        for (i, slot) in self.slots.iter_mut().enumerate() {
            if mask.is_some_and(|m| !m[i]) {
                continue;
            }
            let f = match faults {
                ResetFaults::Sample => None,
                ResetFaults::Same(f) => Some(*f),
                ResetFaults::PerEnv(f) => f[i],
            };
            slot.env.reset(seeds.map(|s| s[i]), f, healthy)?;
            slot.needs_reset = false;
            slot.env.write_obs(&mut obs[i * d..(i + 1) * d]);
        }
        if mask.is_none() {
            self.poisoned = None;
        }
        Ok(())
    }

    /// Write the ground truth of every sub-env into `truth` (`N x TRUTH_DIM`).
    pub fn truth(&self, truth: &mut [f64]) -> Result<()> {
        check_len("truth", Some(truth.len()), self.len() * TRUTH_DIM)?;
        for (slot, row) in self.slots.iter().zip(truth.chunks_exact_mut(TRUTH_DIM)) {
            write_truth(&slot.env, row);
        }
        Ok(())
    }

    /// Step every sub-env once.
    pub fn step(&mut self, actions: Actions<'_>, out: Buffers<'_>) -> Result<()> {
        if let Some(msg) = &self.poisoned {
            return Err(Error::Panicked(msg.clone()));
        }
        let n = self.len();
        let d = self.obs_dim;
        self.validate(actions)?;
        check_len("obs", Some(out.obs.len()), n * d)?;
        check_len("rewards", Some(out.reward.len()), n)?;
        check_len("terminations", Some(out.terminated.len()), n)?;
        check_len("truncations", Some(out.truncated.len()), n)?;
        check_len("reward_terms", Some(out.terms.len()), n * TERMS_DIM)?;
        check_len("reset_flags", Some(out.reset.len()), n)?;
        check_len("final_obs", Some(out.final_obs.len()), n * d)?;
        check_len("truth", out.truth.as_ref().map(|t| t.len()), n * TRUTH_DIM)?;

        let has_truth = out.truth.is_some();
        let ptrs = (
            Ptr(self.slots.as_mut_ptr()),
            Ptr(out.obs.as_mut_ptr()),
            Ptr(out.reward.as_mut_ptr()),
            Ptr(out.terminated.as_mut_ptr()),
            Ptr(out.truncated.as_mut_ptr()),
            Ptr(out.terms.as_mut_ptr()),
            Ptr(out.reset.as_mut_ptr()),
            Ptr(out.final_obs.as_mut_ptr()),
            Ptr(out.truth.map_or(std::ptr::null_mut(), |t| t.as_mut_ptr())),
        );
        let (max_steps, autoreset, panic_at) = (self.max_steps, self.autoreset, self.panic_at.take());
        let parallel = self.pool.is_some() && n >= self.serial_below && self.mode.parallel();
        let chunks = match &self.pool {
            Some(p) if parallel => p.chunks_for(n, MIN_CHUNK),
            _ => 1,
        };
        let started = std::time::Instant::now();
        let size = n.div_ceil(chunks);
        let chunks = n.div_ceil(size);
        let job = move |c: usize| {
            let start = (c * size).min(n);
            let len = (n - start).min(size);
            if len == 0 {
                return;
            }
            // SAFETY: chunk `c` owns rows `start..start + len` of every buffer.
            let (slots, obs, rew, term, trunc, terms, reset, fin, mut truth) = unsafe {
                (
                    ptrs.0.slice(start, len),
                    ptrs.1.slice(start * d, len * d),
                    ptrs.2.slice(start, len),
                    ptrs.3.slice(start, len),
                    ptrs.4.slice(start, len),
                    ptrs.5.slice(start * TERMS_DIM, len * TERMS_DIM),
                    ptrs.6.slice(start, len),
                    ptrs.7.slice(start * d, len * d),
                    if has_truth { Some(ptrs.8.slice(start * TRUTH_DIM, len * TRUTH_DIM)) } else { None },
                )
            };
            for k in 0..len {
                let i = start + k;
                if panic_at == Some(i) {
                    panic!("debug panic requested for sub-env {i}");
                }
                let action = match actions {
                    Actions::Engage(a) => Action::Engage(a[i] != 0),
                    Actions::Correction(a) => Action::Correction(Vector3::new(a[3 * i], a[3 * i + 1], a[3 * i + 2])),
                    Actions::Isolate(a) => Action::Isolate([a[3 * i] != 0, a[3 * i + 1] != 0, a[3 * i + 2] != 0]),
                };
                step_slot(
                    &mut slots[k],
                    action,
                    max_steps,
                    autoreset,
                    Row {
                        obs: &mut obs[k * d..(k + 1) * d],
                        reward: &mut rew[k],
                        terminated: &mut term[k],
                        truncated: &mut trunc[k],
                        terms: &mut terms[k * TERMS_DIM..(k + 1) * TERMS_DIM],
                        reset: &mut reset[k],
                        final_obs: &mut fin[k * d..(k + 1) * d],
                    },
                );
                if let Some(t) = truth.as_deref_mut() {
                    write_truth(&slots[k].env, &mut t[k * TRUTH_DIM..(k + 1) * TRUTH_DIM]);
                }
            }
        };
        let result = match &self.pool {
            Some(p) if chunks > 1 => p.run(chunks, &job),
            _ => std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job(0))).map_err(crate::error::panic_message),
        };
        if self.pool.is_some() && n >= self.serial_below {
            self.mode.record(chunks > 1, started.elapsed().as_secs_f64());
        }
        result.map_err(|msg| {
            self.poisoned = Some(msg.clone());
            Error::Panicked(msg)
        })
    }

    fn validate(&self, actions: Actions<'_>) -> Result<()> {
        let n = self.len();
        match (self.role, actions) {
            (Role::Supervisor, Actions::Engage(a)) => {
                check_len("actions", Some(a.len()), n)?;
                if let Some(i) = a.iter().position(|&x| x != 0 && x != 1) {
                    return Err(Error::OutOfRange {
                        name: format!("actions[{i}]"),
                        value: a[i] as f64,
                        allowed: "0 or 1 (Discrete(2))".into(),
                    });
                }
            }
            (Role::Controller, Actions::Correction(a)) => {
                check_len("actions", Some(a.len()), 3 * n)?;
                if let Some(k) = a.iter().position(|x| !x.is_finite() || x.abs() > 1.0) {
                    return Err(Error::OutOfRange {
                        name: format!("actions[{}, {}]", k / 3, k % 3),
                        value: a[k],
                        allowed: "finite and in [-1, 1]".into(),
                    });
                }
            }
            (Role::Isolator, Actions::Isolate(a)) => {
                check_len("actions", Some(a.len()), 3 * n)?;
                if let Some(k) = a.iter().position(|&x| x != 0 && x != 1) {
                    return Err(Error::OutOfRange {
                        name: format!("actions[{}, {}]", k / 3, k % 3),
                        value: a[k] as f64,
                        allowed: "0 or 1 (MultiBinary(3))".into(),
                    });
                }
            }
            (Role::Isolator, _) => {
                return Err(Error::Invalid("isolator-role actions must be 0/1 integers of shape (num_envs, 3)".into()))
            }
            (Role::Supervisor, _) => return Err(Error::Invalid("supervisor-role actions must be integers".into())),
            (Role::Controller, _) => return Err(Error::Invalid("controller-role actions must be floats".into())),
        }
        Ok(())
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

struct Row<'a> {
    obs: &'a mut [f64],
    reward: &'a mut f64,
    terminated: &'a mut bool,
    truncated: &'a mut bool,
    terms: &'a mut [f64],
    reset: &'a mut bool,
    final_obs: &'a mut [f64],
}

#[inline]
fn step_slot(slot: &mut Slot, action: Action, max_steps: u64, autoreset: Autoreset, row: Row<'_>) {
    if slot.needs_reset && autoreset == Autoreset::NextStep {
        // Sampling a fresh scenario cannot fail: the config was validated at construction.
        let _ = slot.env.reset(None, None, None);
        slot.needs_reset = false;
        slot.env.write_obs(row.obs);
        *row.reward = 0.0;
        *row.terminated = false;
        *row.truncated = false;
        row.terms.fill(0.0);
        *row.reset = true;
        return;
    }
    let out = slot.env.step(action);
    let terminated = out.termination.is_some();
    let truncated = !terminated && max_steps > 0 && slot.env.episode_steps() >= max_steps;
    slot.env.write_obs(row.obs);
    *row.reward = out.reward.total();
    *row.terminated = terminated;
    *row.truncated = truncated;
    row.terms.copy_from_slice(&[out.reward.tracking, out.reward.false_alarm, out.reward.delay, out.reward.control]);
    *row.reset = false;
    if terminated || truncated {
        match autoreset {
            Autoreset::SameStep => {
                row.final_obs.copy_from_slice(row.obs);
                let _ = slot.env.reset(None, None, None);
                slot.env.write_obs(row.obs);
                *row.reset = true;
            }
            Autoreset::NextStep | Autoreset::Disabled => slot.needs_reset = true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::ModeChooser;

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
        assert_eq!(parallel_steps, 10, "only the exploration steps (1 in 16) run in parallel");
        // The machine becomes idle: parallel drops to 0.5 ms and takes over at its next
        // exploration (within 16 steps); after that serial runs only when explored.
        let mut serial_steps = 0;
        for _ in 0..160 {
            let p = m.parallel();
            serial_steps += usize::from(!p);
            m.record(p, if p { 0.5e-3 } else { 1e-3 });
        }
        assert!(serial_steps <= 16 + 160 / 16, "{serial_steps}");
        // A single slow spike does not flip the choice.
        m.record(true, 50e-3);
        assert!(m.parallel() || m.steps % ModeChooser::EXPLORE == 0);
    }
}

//! Whole episodes in one call: the kernel runs a baseline policy itself, so that a
//! batch of episodes goes from its reset to its end without returning to the caller
//! between steps (what `scara_fault.rollout.rollout_batch` does for the analytic FTC and
//! NoFTC, used by the studies and the benchmark).
//!
//! Each sub-env is exactly the sub-env [`BatchEnv::step`] would give for the same
//! actions: the policy decides from the observation row the step writes, and the
//! sums are taken in the order the Python loop takes them. The workers share the
//! sub-envs in groups of four (the SIMD lanes) through the pool's atomic counters and
//! meet once per call, not once per step.

use crate::batch::{outputs, BatchEnv, Slot};
use crate::env::{Env, StepOutcome};
use crate::error::{Error, Result};
use crate::info::write_truth;
use crate::obs::ObsField;
use crate::role::{Action, Role};

/// A baseline policy the kernel runs itself. Each mirrors a policy of
/// `scara_fault.policies` exactly (a Python test compares both on the same episodes).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NativePolicy {
    /// `NoFTC`: never engage (supervisor), name no joint (isolator), no correction
    /// (controller).
    Never,
    /// `AnalyticFTC(threshold="adaptive")`, supervisor and isolator roles. Its alarm:
    /// one of the velocity, torque and kinematic residuals crossed its adaptive
    /// threshold during the last step (a peak ratio over 1). Supervisor: engage at
    /// the alarm and stay engaged. Isolator: after the first alarm, name the joint the
    /// isolation bank decided on, until then the joints it has not excluded (every
    /// joint once all are excluded).
    AnalyticAdaptive,
    /// `AnalyticFTC(threshold="fixed")`: as [`NativePolicy::AnalyticAdaptive`] with
    /// the alarm `|e0_j| > threshold[j]` during the last step.
    AnalyticFixed {
        /// The fixed threshold per joint (finite, > 0).
        threshold: [f64; 3],
    },
}

impl NativePolicy {
    /// The names [`NativePolicy::from_name`] takes.
    pub const NAMES: [&'static str; 3] = ["never", "analytic_adaptive", "analytic_fixed"];

    /// Parse a name of [`NativePolicy::NAMES`]; `analytic_fixed` takes the per-joint
    /// threshold `fixed` (the others refuse one).
    pub fn from_name(name: &str, fixed: Option<[f64; 3]>) -> Result<Self> {
        let policy = match (name, fixed) {
            ("never", None) => NativePolicy::Never,
            ("analytic_adaptive", None) => NativePolicy::AnalyticAdaptive,
            ("analytic_fixed", Some(threshold)) => NativePolicy::AnalyticFixed { threshold },
            ("analytic_fixed", None) => {
                return Err(Error::Invalid("native policy 'analytic_fixed' needs fixed_threshold".into()))
            }
            ("never" | "analytic_adaptive", Some(_)) => {
                return Err(Error::Invalid(format!("native policy {name:?} takes no fixed_threshold")))
            }
            _ => {
                return Err(Error::Unknown {
                    what: "native policy",
                    given: name.into(),
                    expected: Self::NAMES.join(", "),
                })
            }
        };
        Ok(policy)
    }
}

/// Where the fields a [`NativePolicy`] reads sit in its role's observation row (the
/// supervisor's and the isolator's; the controller's has none of them).
#[derive(Clone, Copy, Debug)]
struct Layout {
    peak_residual: usize,
    ratios: [usize; 3],
    /// Supervisor: `engaged`.
    engaged: Option<usize>,
    /// Isolator: `engaged_joints`, `isolated_joint`, `excluded_joints`.
    isolator: Option<[usize; 3]>,
}

impl Layout {
    fn of(role: Role) -> Option<Self> {
        let at = |field: ObsField| {
            let mut offset = 0;
            for &f in role.obs_fields() {
                if f == field {
                    return Some(offset);
                }
                offset += f.width();
            }
            None
        };
        let isolator = match (at(ObsField::EngagedJoints), at(ObsField::IsolatedJoint), at(ObsField::ExcludedJoints)) {
            (Some(a), Some(b), Some(c)) => Some([a, b, c]),
            _ => None,
        };
        Some(Self {
            peak_residual: at(ObsField::PeakResidual)?,
            ratios: [at(ObsField::PeakRatio)?, at(ObsField::PeakTorqueRatio)?, at(ObsField::PeakKinematicRatio)?],
            engaged: at(ObsField::Engaged),
            isolator,
        })
    }
}

impl NativePolicy {
    /// The action for observation row `obs` of `role` (`layout` from [`Layout::of`],
    /// `None` for the controller, which only [`NativePolicy::Never`] runs).
    #[inline]
    fn act(self, role: Role, layout: Option<&Layout>, obs: &[f64]) -> Action {
        let never = match role {
            Role::Supervisor => Action::Engage(false),
            Role::Isolator => Action::Isolate([false; 3]),
            Role::Controller => Action::Correction(nalgebra::Vector3::zeros()),
        };
        let Some(l) = layout else { return never };
        // A threshold crossing during the last step, on any joint.
        let crossed = match self {
            NativePolicy::Never => return never,
            NativePolicy::AnalyticAdaptive => (0..3).any(|j| l.ratios.iter().any(|&r| obs[r + j] > 1.0)),
            NativePolicy::AnalyticFixed { threshold } => (0..3).any(|j| obs[l.peak_residual + j] > threshold[j]),
        };
        if let Some(e) = l.engaged {
            return Action::Engage(obs[e] > 0.5 || crossed);
        }
        let Some([engaged, isolated, excluded]) = l.isolator else { return never };
        // After the first alarm, the bank's joint once it has decided, until then every
        // joint it has not excluded (all of them once all are excluded).
        let flags = |at: usize, f: fn(f64) -> bool| [0, 1, 2].map(|j| f(obs[at + j]));
        let alarmed = crossed || flags(engaged, |x| x > 0.5).iter().any(|&b| b);
        let decided = flags(isolated, |x| x > 0.5);
        let mut named = flags(excluded, |x| x < 0.5);
        if !named.iter().any(|&b| b) {
            named = [true; 3];
        }
        if decided.iter().any(|&b| b) {
            named = decided;
        }
        Action::Isolate(named.map(|b| b && alarmed))
    }
}

/// What a rollout sums per sub-env over its episode.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeSums {
    /// Sum of the rewards.
    pub episode_return: f64,
    /// Sum of the per-step mean squared tracking error (`info["tracking_sq"]`) over the
    /// steps that end after the sub-env's `post_after` time.
    pub track_sq: [f64; 3],
    /// Number of those steps.
    pub post_steps: u64,
    /// Steps taken.
    pub steps: u64,
}

/// A per-step record of a rollout (optional): for sub-env `i` and its step `k`,
/// entry `i * max_steps + k` of each slice (entries past the sub-env's
/// [`EpisodeSums::steps`] are left as they were).
pub struct Trace<'a> {
    /// Simulation time of the observation the policy acted on (s).
    pub time: &'a mut [f64],
    /// The largest `peak_residual` entry of that observation.
    pub peak: &'a mut [f64],
}

impl BatchEnv {
    /// Run every sub-env from its current state (a fresh reset) to the end of its
    /// episode (termination, truncation at the batch's `max_steps`, or `max_steps`
    /// steps of this call) with `policy` choosing each action from the observation.
    /// Per sub-env `i`: `sums[i]` (tracking errors summed over the steps ending after
    /// `post_after[i]`), and `trace` if given (`N * max_steps` entries each). The
    /// output buffers end as the last step of each episode left them (the ground
    /// truth written at its end). The batch must not autoreset (`Autoreset::Disabled`).
    pub fn rollout(
        &mut self,
        policy: NativePolicy,
        max_steps: u64,
        post_after: &[f64],
        sums: &mut [EpisodeSums],
        mut trace: Option<Trace<'_>>,
    ) -> Result<()> {
        if let Some(msg) = &self.poisoned {
            return Err(Error::Panicked(msg.clone()));
        }
        let n = self.len();
        let role = self.role;
        if self.autoreset != super::Autoreset::Disabled {
            return Err(Error::Invalid(format!(
                "rollout runs each episode to its end and needs autoreset_mode = 'disabled', not {:?}",
                self.autoreset
            )));
        }
        let layout = Layout::of(role);
        if policy != NativePolicy::Never && layout.is_none() {
            return Err(Error::Invalid(format!(
                "native policy {policy:?} runs in the supervisor and isolator roles, not the {} role",
                role.name()
            )));
        }
        if let NativePolicy::AnalyticFixed { threshold } = policy {
            for (j, &t) in threshold.iter().enumerate() {
                if !(t.is_finite() && t > 0.0) {
                    return Err(Error::OutOfRange {
                        name: format!("fixed_threshold[{j}]"),
                        value: t,
                        allowed: "finite and > 0".into(),
                    });
                }
            }
        }
        super::check_len("post_after", Some(post_after.len()), n)?;
        super::check_len("sums", Some(sums.len()), n)?;
        let steps = usize::try_from(max_steps).unwrap_or(usize::MAX);
        if let Some(t) = &trace {
            let want = n.checked_mul(steps).ok_or_else(|| Error::OutOfRange {
                name: "max_steps".into(),
                value: max_steps as f64,
                allowed: "small enough for a trace of num_envs x max_steps entries".into(),
            })?;
            super::check_len("trace.time", Some(t.time.len()), want)?;
            super::check_len("trace.peak", Some(t.peak.len()), want)?;
        }
        sums.fill(EpisodeSums::default());

        let (episode_max, lanes) = (self.max_steps, self.lanes);
        let slots = outputs::Ptr::new(self.slots.as_mut_ptr());
        let base = self.out.base();
        let sums_at = outputs::Ptr::new(sums.as_mut_ptr());
        let trace_at =
            trace.as_mut().map(|t| (outputs::Ptr::new(t.time.as_mut_ptr()), outputs::Ptr::new(t.peak.as_mut_ptr())));
        // Groups of four sub-envs per chunk (more per chunk only past the pool's limit).
        let size = n.div_ceil(super::pool::MAX_CHUNKS).next_multiple_of(4);
        let chunks = n.div_ceil(size);
        let ctx = Ctx { policy, role, layout, max_steps, episode_max, lanes, post_after };
        let job = move |c: usize| {
            let (start, stop) = (c * size, ((c + 1) * size).min(n));
            let mut i = start;
            while i < stop {
                let k = (stop - i).min(4);
                // SAFETY: chunk `c` alone owns sub-envs, rows, sums and trace entries
                // `start..stop`, all below `n` (the trace has `n * max_steps` entries);
                // `Pool::run` joins every chunk before returning, and the serial call
                // runs the chunks one after another on this thread.
                unsafe { ctx.run_group(slots, base, sums_at, trace_at, i, k) };
                i += k;
            }
        };
        let result = match &self.pool {
            Some(p) if chunks > 1 => p.run(chunks, &job),
            _ => std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (0..chunks).for_each(&job)))
                .map_err(crate::error::panic_message),
        };
        result.map_err(|msg| {
            self.poisoned = Some(msg.clone());
            Error::Panicked(msg)
        })
    }
}

/// What every group of a rollout shares.
#[derive(Clone, Copy)]
struct Ctx<'a> {
    policy: NativePolicy,
    role: Role,
    layout: Option<Layout>,
    max_steps: u64,
    episode_max: u64,
    lanes: bool,
    post_after: &'a [f64],
}

impl Ctx<'_> {
    /// Run sub-envs `i..i + k` (`k <= 4`) to their episodes' ends, four together in
    /// SIMD lanes while all four run.
    ///
    /// # Safety
    /// `i..i + k` must be below the batch size and owned by the caller alone (slots,
    /// rows, sums, and trace entries `(i..i + k) * max_steps ..`).
    unsafe fn run_group(
        &self,
        slots: outputs::Ptr<Slot>,
        base: outputs::Base,
        sums: outputs::Ptr<EpisodeSums>,
        trace: Option<(outputs::Ptr<f64>, outputs::Ptr<f64>)>,
        i: usize,
        k: usize,
    ) {
        let mut alive = [false; 4];
        alive[..k].fill(true);
        // SAFETY: the caller owns `i..i + k`.
        let mut envs: [Option<&mut Slot>; 4] = [0, 1, 2, 3].map(|m| (m < k).then(|| unsafe { &mut *slots.at(i + m) }));
        for step in 0..self.max_steps {
            if !alive.iter().any(|&a| a) {
                break;
            }
            let mut acts = [Action::Engage(false); 4];
            for m in 0..k {
                if !alive[m] {
                    continue;
                }
                // SAFETY: row `i + m` is owned by the caller.
                let row = unsafe { base.row(i + m) };
                acts[m] = self.policy.act(self.role, self.layout.as_ref(), row.obs);
                if let (Some((time, peak)), Some(slot)) = (trace, envs[m].as_deref()) {
                    let at = (i + m) * self.max_steps as usize + step as usize;
                    let p = self.layout.map_or(f64::NAN, |l| {
                        row.obs[l.peak_residual..l.peak_residual + 3].iter().copied().fold(f64::NEG_INFINITY, f64::max)
                    });
                    // SAFETY: entry `at` belongs to sub-env `i + m` (owned), below `n * max_steps`.
                    unsafe {
                        *time.at(at) = slot.env.sim().time();
                        *peak.at(at) = p;
                    }
                }
            }
            let outs: [Option<StepOutcome>; 4] = if k == 4 && alive == [true; 4] && self.lanes && self.groupable(&envs)
            {
                let [a, b, c, d] = &mut envs;
                let (a, b, c, d) = (a.as_deref_mut(), b.as_deref_mut(), c.as_deref_mut(), d.as_deref_mut());
                let (Some(a), Some(b), Some(c), Some(d)) = (a, b, c, d) else { unreachable!("four live slots") };
                Env::step4_unchecked([&mut a.env, &mut b.env, &mut c.env, &mut d.env], acts).map(Some)
            } else {
                let mut outs = [None; 4];
                for m in 0..k {
                    if let (true, Some(slot)) = (alive[m], envs[m].as_deref_mut()) {
                        outs[m] = Some(slot.env.step_unchecked(acts[m]));
                    }
                }
                outs
            };
            for m in 0..k {
                let (Some(out), Some(slot)) = (outs[m], envs[m].as_deref_mut()) else { continue };
                // SAFETY: row and sums `i + m` are owned by the caller.
                let (mut row, s) = unsafe { (base.row(i + m), &mut *sums.at(i + m)) };
                let ended = super::finish_slot(slot, out, self.episode_max, super::Autoreset::Disabled, &mut row);
                // The sums of `scara_fault.rollout.rollout_batch`, in its order.
                s.steps += 1;
                s.episode_return += row.reward[0];
                if slot.env.sim().time() > self.post_after[i + m] {
                    let sq = slot.env.last_report().track_sq;
                    for j in 0..3 {
                        s.track_sq[j] += sq[j];
                    }
                    s.post_steps += 1;
                }
                if ended || step + 1 == self.max_steps {
                    write_truth(&slot.env, row.truth);
                }
                alive[m] &= !ended;
            }
        }
    }

    fn groupable(&self, envs: &[Option<&mut Slot>; 4]) -> bool {
        let Some(first) = envs[0].as_deref() else { return false };
        envs.iter().all(|s| s.as_deref().is_some_and(|s| s.env.lane_compatible(&first.env)))
    }
}

//! Whole episodes in one call: the kernel runs the baseline policies itself, so that a
//! batch of episodes goes from its reset to its end without returning to the caller
//! between steps (what `scara_fault.rollout.rollout_batch` and `rollout_policies` do
//! for the analytic FTC and NoFTC, used by the studies and the benchmark).
//!
//! Each sub-env is exactly the sub-env [`BatchEnv::step`] would give for the same
//! actions: the policy decides from the observation row the step writes, and the
//! sums are taken in the order the Python loop takes them. Several policies share an
//! episode while their actions agree and fork it (a copy of the env, RNG included)
//! where they first differ. The workers share the sub-envs in groups of four (the SIMD
//! lanes) through the pool's atomic counters and meet once per call, not once per step.

use crate::batch::{outputs, BatchEnv, Slot};
use crate::env::{Env, StepOutcome};
use crate::error::{Error, Result};
use crate::info::{write_truth, TRUTH_DIM};
use crate::obs::ObsField;
use crate::role::{Action, Role, MAX_OBS};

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
    /// `AnalyticFTC(threshold="calibrated")`: as [`NativePolicy::AnalyticAdaptive`] with
    /// the alarm "peak ratio of family `f` on joint `j` over `scales[f][j]`" (families
    /// velocity, torque, kinematic; `scara_fault.calibration`).
    AnalyticCalibrated {
        /// The calibrated constants, rows the families, columns the joints (finite, > 0).
        scales: [[f64; 3]; 3],
    },
}

impl NativePolicy {
    /// The names [`NativePolicy::from_name`] takes.
    pub const NAMES: [&'static str; 4] = ["never", "analytic_adaptive", "analytic_fixed", "analytic_calibrated"];

    /// Parse a name of [`NativePolicy::NAMES`]; `analytic_fixed` takes the per-joint
    /// threshold (3 values), `analytic_calibrated` the constants row by row (9 values;
    /// both finite and > 0, checked when the rollout starts), the others no parameters.
    pub fn from_name(name: &str, params: Option<&[f64]>) -> Result<Self> {
        // Lengths here; the values are checked where a rollout starts (one place for
        // policies built in Rust and from Python).
        let len = |p: &[f64], n: usize| -> Result<()> {
            if p.len() != n {
                return Err(Error::Shape { name: format!("{name} parameters"), got: p.len(), expected: n });
            }
            Ok(())
        };
        let policy = match (name, params) {
            ("never", None) => NativePolicy::Never,
            ("analytic_adaptive", None) => NativePolicy::AnalyticAdaptive,
            ("analytic_fixed", Some(p)) => {
                len(p, 3)?;
                NativePolicy::AnalyticFixed { threshold: [p[0], p[1], p[2]] }
            }
            ("analytic_calibrated", Some(p)) => {
                len(p, 9)?;
                NativePolicy::AnalyticCalibrated { scales: [0, 1, 2].map(|f| [p[3 * f], p[3 * f + 1], p[3 * f + 2]]) }
            }
            ("analytic_fixed" | "analytic_calibrated", None) => {
                return Err(Error::Invalid(format!("native policy {name:?} needs its parameters")))
            }
            ("never" | "analytic_adaptive", Some(_)) => {
                return Err(Error::Invalid(format!("native policy {name:?} takes no parameters")))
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
    fn of(fields: &[ObsField]) -> Option<Self> {
        let at = |field: ObsField| {
            let mut offset = 0;
            for &f in fields {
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
            NativePolicy::AnalyticCalibrated { scales } => {
                (0..3).any(|j| (0..3).any(|f| obs[l.ratios[f] + j] > scales[f][j]))
            }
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

/// Most policies one rollout runs side by side.
pub const MAX_POLICIES: usize = 8;

/// A rollout's per-policy outputs, for `k` policies and `N` sub-envs: entry
/// `p * N + i` is policy `p`'s episode of sub-env `i`.
pub struct RolloutOut<'a> {
    /// `k * N` sums.
    pub sums: &'a mut [EpisodeSums],
    /// `k * N * TRUTH_DIM`: the ground truth at each episode's end.
    pub truth: &'a mut [f64],
    /// Optional per-step record: `k * N * max_steps` entries each, entry
    /// `(p * N + i) * max_steps + s` for step `s` (entries past the episode's
    /// [`EpisodeSums::steps`] are left as they were).
    pub trace: Option<Trace<'a>>,
}

/// A rollout's per-step record ([`RolloutOut::trace`]).
pub struct Trace<'a> {
    /// Simulation time of the observation the policy acted on (s).
    pub time: &'a mut [f64],
    /// The largest `peak_residual` entry of that observation.
    pub peak: &'a mut [f64],
}

impl BatchEnv {
    /// Run every sub-env from its current state (a fresh reset) to the end of its
    /// episode (termination, truncation at the batch's `max_steps`, or `max_steps`
    /// steps of this call) once per policy of `policies` (1 to [`MAX_POLICIES`]), each
    /// choosing its actions from the observation. Per policy `p` and sub-env `i`:
    /// the sums (tracking errors summed over the steps ending after `post_after[i]`),
    /// the ground truth at the end, the trace if asked for ([`RolloutOut`]).
    ///
    /// The policies share each episode while they agree: a sub-env is stepped once
    /// for all of them until their actions first differ, and then forked (a copy of
    /// the sub-env per group of policies that agree), which gives every policy the
    /// bits of a rollout of its own. The sub-envs themselves end as policy 0's
    /// episodes left them (output buffers included). The batch must not autoreset
    /// (`Autoreset::Disabled`).
    pub fn rollout(
        &mut self,
        policies: &[NativePolicy],
        max_steps: u64,
        post_after: &[f64],
        out: RolloutOut<'_>,
    ) -> Result<()> {
        if let Some(e) = &self.poisoned {
            return Err(e.clone());
        }
        let n = self.len();
        let role = self.role;
        if self.autoreset != super::Autoreset::Disabled {
            return Err(Error::Invalid(format!(
                "rollout runs each episode to its end and needs autoreset_mode = 'disabled', not {:?}",
                self.autoreset
            )));
        }
        let k = policies.len();
        if !(1..=MAX_POLICIES).contains(&k) {
            return Err(Error::OutOfRange {
                name: "policies".into(),
                value: k as f64,
                allowed: format!("from 1 to {MAX_POLICIES} policies"),
            });
        }
        let layout = Layout::of(self.obs_fields);
        for &policy in policies {
            if policy != NativePolicy::Never && layout.is_none() {
                return Err(Error::Invalid(format!(
                    "native policy {policy:?} reads the diagnostic observation of the supervisor and isolator roles, not the {} role's {:?} one",
                    role.name(),
                    self.observation().name()
                )));
            }
            let values: &[f64] = match &policy {
                NativePolicy::AnalyticFixed { threshold } => threshold,
                NativePolicy::AnalyticCalibrated { scales } => scales.as_flattened(),
                NativePolicy::Never | NativePolicy::AnalyticAdaptive => &[],
            };
            let what = if matches!(policy, NativePolicy::AnalyticFixed { .. }) { "fixed_threshold" } else { "scales" };
            for (j, &t) in values.iter().enumerate() {
                if !(t.is_finite() && t > 0.0) {
                    return Err(Error::OutOfRange {
                        name: format!("{what}[{j}]"),
                        value: t,
                        allowed: "finite and > 0".into(),
                    });
                }
            }
        }
        let RolloutOut { sums, truth, mut trace } = out;
        super::check_len("post_after", Some(post_after.len()), n)?;
        super::check_len("sums", Some(sums.len()), k * n)?;
        super::check_len("truth", Some(truth.len()), k * n * TRUTH_DIM)?;
        let steps = usize::try_from(max_steps).unwrap_or(usize::MAX);
        if let Some(t) = &trace {
            let want = (k * n).checked_mul(steps).ok_or_else(|| Error::OutOfRange {
                name: "max_steps".into(),
                value: max_steps as f64,
                allowed: "small enough for a trace of policies x num_envs x max_steps entries".into(),
            })?;
            super::check_len("trace.time", Some(t.time.len()), want)?;
            super::check_len("trace.peak", Some(t.peak.len()), want)?;
        }
        sums.fill(EpisodeSums::default());

        let (episode_max, lanes) = (self.max_steps, self.lanes);
        let slots = outputs::Ptr::new(self.slots.as_mut_ptr());
        let base = self.out.base();
        let sums_at = outputs::Ptr::new(sums.as_mut_ptr());
        let truth_at = outputs::Ptr::new(truth.as_mut_ptr());
        let trace_at =
            trace.as_mut().map(|t| (outputs::Ptr::new(t.time.as_mut_ptr()), outputs::Ptr::new(t.peak.as_mut_ptr())));
        // Groups of four sub-envs per chunk (more per chunk only past the pool's limit).
        let size = n.div_ceil(super::pool::MAX_CHUNKS).next_multiple_of(4);
        let chunks = n.div_ceil(size);
        let obs_dim = self.obs_dim;
        let ctx = Ctx { policies, role, layout, obs_dim, n, max_steps, episode_max, lanes, post_after };
        let job = move |c: usize| {
            let (start, stop) = (c * size, ((c + 1) * size).min(n));
            // Room for every fork of the chunk's groups, allocated once per chunk.
            let mut forks: Vec<Env> = Vec::with_capacity(4 * (ctx.policies.len() - 1));
            let mut i = start;
            while i < stop {
                let m = (stop - i).min(4);
                forks.clear();
                // SAFETY: chunk `c` alone owns sub-envs, rows and every policy's sums,
                // truth and trace entries of `start..stop`, all below `n`;
                // `Pool::run` joins every chunk before returning, and the serial call
                // runs the chunks one after another on this thread.
                unsafe { ctx.run_group(slots, base, sums_at, truth_at, trace_at, i, m, &mut forks) };
                i += m;
            }
        };
        let result = match &self.pool {
            Some(p) if chunks > 1 => p.run(chunks, &job),
            _ => std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (0..chunks).for_each(&job)))
                .map_err(crate::error::panic_message),
        };
        result.map_err(|msg| {
            self.poisoned = Some(Error::Panicked(msg.clone()));
            Error::Panicked(msg)
        })
    }
}

/// What every group of a rollout shares.
#[derive(Clone, Copy)]
struct Ctx<'a> {
    policies: &'a [NativePolicy],
    role: Role,
    layout: Option<Layout>,
    obs_dim: usize,
    n: usize,
    max_steps: u64,
    episode_max: u64,
    lanes: bool,
    post_after: &'a [f64],
}

/// One episode being run for a set of policies that have agreed so far.
struct Branch {
    /// The sub-env's own env (policy 0's branch) or a fork.
    env: *mut Env,
    /// The sub-env.
    sub: usize,
    /// The policies on this branch (bit `p`).
    members: u16,
    /// Its observation (a fork's; policy 0's branch reads its row of the outputs).
    obs: [f64; MAX_OBS],
    sums: EpisodeSums,
    alive: bool,
    /// Policy 0's branch: the sub-env's slot (outputs and end of episode as in a step).
    own: bool,
}

/// Most branches of a group: four sub-envs, one per policy at most.
const MAX_BRANCHES: usize = 4 * MAX_POLICIES;

impl Ctx<'_> {
    /// Run sub-envs `i..i + m` (`m <= 4`) to their episodes' ends for every policy,
    /// four branches together in SIMD lanes where possible. `forks` has room for
    /// every fork (`4 * (policies - 1)`) and is empty.
    ///
    /// # Safety
    /// `i..i + m` must be below the batch size and owned by the caller alone (slots,
    /// rows, and every policy's sums, truth and trace entries of those sub-envs).
    #[allow(clippy::too_many_arguments)]
    unsafe fn run_group(
        &self,
        slots: outputs::Ptr<Slot>,
        base: outputs::Base,
        sums: outputs::Ptr<EpisodeSums>,
        truth: outputs::Ptr<f64>,
        trace: Option<(outputs::Ptr<f64>, outputs::Ptr<f64>)>,
        i: usize,
        m: usize,
        forks: &mut Vec<Env>,
    ) {
        let k = self.policies.len();
        let d = self.obs_dim;
        let all: u16 = (1u16 << k) - 1;
        let mut branches: [Option<Branch>; MAX_BRANCHES] = [const { None }; MAX_BRANCHES];
        let mut count = 0;
        for (g, slot_i) in (i..i + m).enumerate() {
            // SAFETY: the caller owns sub-env `slot_i`.
            let slot = unsafe { &mut *slots.at(slot_i) };
            branches[g] = Some(Branch {
                env: &mut slot.env,
                sub: slot_i,
                members: all,
                obs: [0.0; MAX_OBS],
                sums: EpisodeSums::default(),
                alive: true,
                own: true,
            });
            count += 1;
        }
        let mut acts: [Action; MAX_BRANCHES] = [Action::Engage(false); MAX_BRANCHES];
        for step in 0..self.max_steps {
            // Decide, forking a branch whose policies disagree.
            let live = count;
            let mut any = false;
            for b in 0..live {
                let Some(br) = branches[b].as_mut() else { continue };
                if !br.alive {
                    continue;
                }
                any = true;
                // SAFETY: row `br.sub` is owned by the caller (read only here).
                let row = unsafe { base.row(br.sub) };
                let obs: &[f64] = if br.own { row.obs } else { &br.obs[..d] };
                let mut split: [(Action, u16); MAX_POLICIES] = [(Action::Engage(false), 0); MAX_POLICIES];
                let mut groups = 0;
                for p in 0..k {
                    if br.members & (1 << p) == 0 {
                        continue;
                    }
                    let a = self.policies[p].act(self.role, self.layout.as_ref(), obs);
                    match split[..groups].iter_mut().find(|(x, _)| *x == a) {
                        Some((_, set)) => *set |= 1 << p,
                        None => {
                            split[groups] = (a, 1 << p);
                            groups += 1;
                        }
                    }
                    if let Some((time, peak)) = trace {
                        let at = ((p * self.n + br.sub) * self.max_steps as usize) + step as usize;
                        let pk = self.layout.map_or(f64::NAN, |l| {
                            obs[l.peak_residual..l.peak_residual + 3].iter().copied().fold(f64::NEG_INFINITY, f64::max)
                        });
                        // SAFETY: entry `at` belongs to policy `p`'s episode of sub-env
                        // `br.sub` (owned), below `k * n * max_steps`.
                        unsafe {
                            *time.at(at) = (*br.env).sim().time();
                            *peak.at(at) = pk;
                        }
                    }
                }
                // The first group (policy 0's, on its own branch) stays; the others fork.
                acts[b] = split[0].0;
                br.members = split[0].1;
                if groups == 1 {
                    continue;
                }
                let mut obs_copy = [0.0; MAX_OBS];
                obs_copy[..d].copy_from_slice(obs);
                let (sums_copy, sub) = (br.sums, br.sub);
                // SAFETY: the branch's env is live (a slot owned by the caller or a fork).
                let env = unsafe { &*br.env };
                for &(a, set) in &split[1..groups] {
                    // Room for every fork was reserved (a sub-env's policies split into
                    // at most `k` branches): the push never reallocates, so earlier
                    // forks' pointers stay valid. Checked, not assumed.
                    assert!(forks.len() < forks.capacity(), "rollout: more forks than policies");
                    forks.push(env.clone());
                    let fork: *mut Env = forks.last_mut().map_or(std::ptr::null_mut(), |e| e as *mut Env);
                    acts[count] = a;
                    branches[count] = Some(Branch {
                        env: fork,
                        sub,
                        members: set,
                        obs: obs_copy,
                        sums: sums_copy,
                        alive: true,
                        own: false,
                    });
                    count += 1;
                }
            }
            if !any {
                break;
            }
            // Step every live branch: four at a time in lanes where possible.
            let mut live: [usize; MAX_BRANCHES] = [0; MAX_BRANCHES];
            let mut nl = 0;
            for (b, br) in branches.iter().enumerate().take(count) {
                if br.as_ref().is_some_and(|br| br.alive) {
                    live[nl] = b;
                    nl += 1;
                }
            }
            let mut outs: [Option<StepOutcome>; MAX_BRANCHES] = [None; MAX_BRANCHES];
            let mut at = 0;
            while at < nl {
                let quad = self.lanes && at + 4 <= nl && {
                    // SAFETY: the envs of live branches are live and distinct.
                    let e = |x: usize| unsafe { &*branches[live[at + x]].as_ref().map_or(std::ptr::null(), |b| b.env) };
                    (1..4).all(|x| e(x).lane_compatible(e(0)))
                };
                if quad {
                    let ptr = |x: usize| branches[live[at + x]].as_ref().map_or(std::ptr::null_mut(), |b| b.env);
                    // SAFETY: four distinct live envs (different sub-envs or forks).
                    let envs = unsafe { [&mut *ptr(0), &mut *ptr(1), &mut *ptr(2), &mut *ptr(3)] };
                    let res = Env::step4_unchecked(envs, [0, 1, 2, 3].map(|x| acts[live[at + x]]));
                    for (x, r) in res.into_iter().enumerate() {
                        outs[live[at + x]] = Some(r);
                    }
                    at += 4;
                } else {
                    let b = live[at];
                    let ptr = branches[b].as_ref().map_or(std::ptr::null_mut(), |br| br.env);
                    // SAFETY: a live env, not borrowed elsewhere now.
                    outs[b] = Some(unsafe { &mut *ptr }.step_unchecked(acts[b]));
                    at += 1;
                }
            }
            // Outputs, sums, ends.
            for &b in &live[..nl] {
                let (Some(out), Some(br)) = (outs[b], branches[b].as_mut()) else { continue };
                let ended = if br.own {
                    // SAFETY: the caller owns sub-env `br.sub`: its slot and rows.
                    let (slot, mut row) = unsafe { (&mut *slots.at(br.sub), base.row(br.sub)) };
                    let ended = super::finish_slot(slot, out, self.episode_max, super::Autoreset::Disabled, &mut row);
                    br.sums.episode_return += row.reward[0];
                    ended
                } else {
                    // SAFETY: a live fork.
                    let env = unsafe { &*br.env };
                    env.write_obs(&mut br.obs[..d]);
                    br.sums.episode_return += out.reward.total();
                    let (terminated, truncated) = super::episode_end(env, &out, self.episode_max);
                    terminated || truncated
                };
                // SAFETY: as above.
                let env = unsafe { &*br.env };
                // The sums of `scara_fault.rollout.rollout_batch`, in its order.
                br.sums.steps += 1;
                if env.sim().time() > self.post_after[br.sub] {
                    let sq = env.last_report().track_sq;
                    for j in 0..3 {
                        br.sums.track_sq[j] += sq[j];
                    }
                    br.sums.post_steps += 1;
                }
                if ended || step + 1 == self.max_steps {
                    br.alive = false;
                    if br.own {
                        // SAFETY: the caller owns row `br.sub`.
                        write_truth(env, unsafe { base.row(br.sub) }.truth);
                    }
                    for p in (0..k).filter(|p| br.members & (1 << p) != 0) {
                        let e = p * self.n + br.sub;
                        // SAFETY: policy `p`'s entries of sub-env `br.sub` are owned by
                        // the caller, below `k * n` (sums) and `k * n * TRUTH_DIM`.
                        unsafe {
                            *sums.at(e) = br.sums;
                            write_truth(env, std::slice::from_raw_parts_mut(truth.at(e * TRUTH_DIM), TRUTH_DIM));
                        }
                    }
                }
            }
        }
    }
}

//! Throughput workloads for `make bench` and the examples, timed inside Rust so that
//! no FFI call sits in the measured loop: physics steps per second of each
//! `BenchKind`, and where a step's time goes (`stage_profile`).

use std::time::Instant;

use nalgebra::Vector3;
use rand::SeedableRng;

use crate::env::{Env, EnvConfig, EnvRng};
use crate::error::{Error, Result};
use crate::faults::{Fault, FaultKind, FaultSet};
use crate::plant::{apply_stops, rk4_step, ArmParams, State};
use crate::profile::{Lap, StageProfile, StageTime};
use crate::role::Action;
use crate::scenario::{SamplerConfig, Scenario};
use crate::sim::{Command, Sim, SimConfig};
use crate::sim::{Laps, NoLaps};

/// What a physics step includes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BenchKind {
    /// RK4 of the rigid-body dynamics with a held torque and the end stops.
    Plant,
    /// Plant + uncertainty + faults + observer + thresholds + computed torque, healthy
    /// randomised scenarios (detection stage).
    Detecting,
    /// As `Detecting` with a fault and accommodation engaged (adaptive laws + eq. 17).
    Accommodating,
    /// A single `Env` stepped in Rust with the default configuration (the vector env's
    /// workload: sampled scenarios, faults included, never engaging, a reset every 500
    /// steps) — what one sub-env of the vector env costs without the batch around it.
    Env,
}

impl BenchKind {
    /// Parse `"plant"`, `"detecting"` or `"accommodating"`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "plant" => Ok(Self::Plant),
            "detecting" => Ok(Self::Detecting),
            "accommodating" => Ok(Self::Accommodating),
            "env" => Ok(Self::Env),
            _ => Err(Error::Unknown {
                what: "bench kind",
                given: name.into(),
                expected: "plant, detecting, accommodating, env".into(),
            }),
        }
    }
}

/// Physics steps per second on the calling thread over `steps` steps (1 ms each);
/// simulations restart every 5 s of simulated time, as episodes would.
pub fn physics_steps_per_second(kind: BenchKind, steps: u64) -> f64 {
    let mut rng = EnvRng::seed_from_u64(12345);
    let start;
    match kind {
        BenchKind::Plant => {
            let arm = ArmParams::default();
            // The per-episode constants computed once, as a simulation does.
            let dynamics = arm.dynamics();
            let mut s = State { q: Vector3::new(0.1, 0.5, 0.3), qd: Vector3::new(0.5, -0.3, 0.0) };
            let tau = Vector3::new(0.5, -0.2, -4.9);
            start = Instant::now();
            for _ in 0..steps {
                s = rk4_step(&s, 1e-3, |_, q, qd| dynamics.forward_dynamics(q, qd, &tau));
                apply_stops(&mut s, arm.l3);
            }
            std::hint::black_box(s);
        }
        BenchKind::Detecting | BenchKind::Accommodating => {
            let (mut new_sim, cmd) = sim_workload(kind);
            let mut sim = new_sim(&mut rng);
            start = Instant::now();
            for k in 0..steps {
                if k % 5000 == 4999 {
                    sim = new_sim(&mut rng);
                }
                if let Some(s) = sim.as_mut() {
                    s.physics_step(&cmd, &mut rng);
                }
            }
            std::hint::black_box(&sim);
        }
        BenchKind::Env => {
            let Ok(mut env) = Env::new(EnvConfig::default()) else { return 0.0 };
            let frame_skip = env.config().sim.frame_skip as u64;
            let mut seed = 0;
            if env.reset(Some(seed), None, None).is_err() {
                return 0.0;
            }
            start = Instant::now();
            for k in 0..steps.div_ceil(frame_skip) {
                if k % 500 == 499 {
                    seed += 1;
                    let _ = env.reset(Some(seed), None, None);
                }
                let _ = std::hint::black_box(env.step(Action::Engage(false)));
            }
            std::hint::black_box(&env);
            return (steps.div_ceil(frame_skip) * frame_skip) as f64 / start.elapsed().as_secs_f64();
        }
    }
    steps as f64 / start.elapsed().as_secs_f64()
}

/// The simulations of the `Detecting` and `Accommodating` workloads (healthy randomised
/// scenarios; for `Accommodating` an abrupt viscous fault on joint 1 from t = 0 and
/// accommodation engaged), made one after the other from `rng`, and the command they
/// are stepped with.
fn sim_workload(kind: BenchKind) -> (impl FnMut(&mut EnvRng) -> Option<Sim>, Command) {
    let sampler = SamplerConfig::randomized();
    let engage = kind == BenchKind::Accommodating;
    let new_sim = move |rng: &mut EnvRng| {
        let mut sc = sampler.sample(rng, Some(true));
        if engage {
            let f = FaultSet::new(&[Fault::abrupt(FaultKind::Viscous, 0, 4.0, 0.0)]).unwrap_or_default();
            sc = Scenario { faults: f, ..sc };
        }
        Sim::new(SimConfig::default(), sc, rng).ok()
    };
    (new_sim, Command { engage, ..Default::default() })
}

/// [`stage_profile`]'s answer.
#[derive(Clone, Debug, PartialEq)]
pub struct StageReport {
    /// Per stage ([`crate::profile::STAGES`]) the mean nanoseconds per physics step, the
    /// counter's cost taken off: the profiled run's extra time per physics step over
    /// the unprofiled one, shared equally by the stages (one counter read each); a
    /// stage is at least 0.
    pub stages: Vec<StageTime>,
    /// Nanoseconds per physics step of the same workload without the counter.
    pub unprofiled_ns: f64,
    /// Nanoseconds per physics step with it.
    pub profiled_ns: f64,
}

/// Where the time of `steps` physics steps of the `Detecting` or `Accommodating`
/// workload goes ([`crate::profile::STAGES`]), stepped by control periods as an env
/// steps (the period's report included), a new simulation every 5000 physics steps:
/// one `Sim` at a time, or with `lanes` four at a time as the vector env steps them
/// (`Sim::step_period4`: their plants, bounds, model side and bank filters in SIMD
/// lanes; nanoseconds then per sub-env physics step). One run without the counter,
/// then one with it. The other kinds have no stages: [`Error::Invalid`].
pub fn stage_profile(kind: BenchKind, steps: u64, lanes: bool) -> Result<StageReport> {
    if !matches!(kind, BenchKind::Detecting | BenchKind::Accommodating) {
        return Err(Error::Invalid(format!(
            "kind = {kind:?} has no stages to profile: must be detecting or accommodating"
        )));
    }
    let frame_skip = SimConfig::default().frame_skip as u64;
    let width = if lanes { 4 } else { 1 };
    let periods = steps.div_ceil(frame_skip * width).max(1);
    let unprofiled_ns = profile_run(kind, periods, lanes, &mut NoLaps);
    let mut prof = StageProfile::new();
    let profiled_ns = profile_run(kind, periods, lanes, &mut Lap::new(&mut prof));
    let per_read = (profiled_ns - unprofiled_ns).max(0.0) / crate::profile::STAGES.len() as f64;
    let stages = prof
        .finish()
        .into_iter()
        .map(|s| StageTime { ns_per_step: (s.ns_per_step - per_read).max(0.0), ..s })
        .collect();
    Ok(StageReport { stages, unprofiled_ns, profiled_ns })
}

/// `periods` control periods of the [`stage_profile`] workload, of one sim or four in
/// lanes, marked in `laps`: nanoseconds per (sub-env) physics step.
fn profile_run<L: Laps>(kind: BenchKind, periods: u64, lanes: bool, laps: &mut L) -> f64 {
    let frame_skip = SimConfig::default().frame_skip as u64;
    let (mut new_sim, cmd) = sim_workload(kind);
    let mut rngs = [0, 1, 2, 3].map(|i| EnvRng::seed_from_u64(12345 + i));
    let mut sims = [0, 1, 2, 3].map(|i| new_sim(&mut rngs[i]));
    let start = Instant::now();
    for k in 0..periods {
        if k % 500 == 499 {
            sims = [0, 1, 2, 3].map(|i| new_sim(&mut rngs[i]));
        }
        let [a, b, c, d] = &mut sims;
        let [ra, rb, rc, rd] = &mut rngs;
        match (lanes, a, b, c, d) {
            (true, Some(a), Some(b), Some(c), Some(d)) => {
                Sim::step_period4_laps([a, b, c, d], [&cmd; 4], [ra, rb, rc, rd], laps);
            }
            (false, Some(a), ..) => {
                a.step_period_laps(&cmd, ra, laps);
            }
            _ => {}
        }
    }
    std::hint::black_box(&sims);
    start.elapsed().as_nanos() as f64 / (periods * frame_skip * if lanes { 4 } else { 1 }) as f64
}

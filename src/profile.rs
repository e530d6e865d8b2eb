//! Where a physics step's time goes: [`Sim::step_period_profiled`] runs the same
//! stages as [`Sim::step_period`] (and gives the same bits) with a cycle counter read
//! between them, into a [`StageProfile`].
//!
//! The counter is the time-stamp counter on x86-64 (`rdtsc`: cheap, and not
//! serialising, so the edges of a stage blur by a few tens of cycles of out-of-order
//! overlap; a stage of a few instructions, like the report, shows as almost nothing)
//! and a monotonic clock elsewhere. Ticks are converted to nanoseconds against the
//! wall clock over the run. The reads themselves add to every stage; the bench
//! ([`crate::bench::stage_profile`]) measures what they add against an unprofiled run of
//! the same workload and takes it off.
//!
//! ```
//! use rand::SeedableRng;
//! use scara_fault::{Command, EnvRng, SamplerConfig, Sim, SimConfig, StageProfile};
//! let mut rng = EnvRng::seed_from_u64(1);
//! let scenario = SamplerConfig::randomized().sample(&mut rng, Some(true));
//! let mut sim = Sim::new(SimConfig::default(), scenario, &mut rng).unwrap();
//! let mut prof = StageProfile::new();
//! for _ in 0..100 {
//!     sim.step_period_profiled(&Command::default(), &mut rng, &mut prof);
//! }
//! let stages = prof.finish();
//! assert_eq!(stages.len(), scara_fault::profile::STAGES.len());
//! assert!(stages.iter().all(|s| s.ns_per_step.is_finite()));
//! ```

use std::time::Instant;

use rand::Rng;

use crate::sim::{Command, PeriodReport, PlantStep, Sim};

/// The stages of a physics step, in the order they run, with what each holds.
pub const STAGES: [(&str, &str); 8] = [
    ("control", "engagement, computed-torque controller, saturation, actuator faults, disturbance"),
    ("start bounds", "torque- and acceleration-error bounds at the measured state and the held torque"),
    ("plant", "RK4 of the true arm with friction and component faults"),
    ("sensors", "end stops, reference, divergence check, measurement noise, sensor faults"),
    ("model side", "nominal dynamics at the measured state, its bounds and the coupling bound"),
    ("detection", "observer (and adaptive laws), kinematic residual, thresholds, alarms"),
    ("isolation", "isolation bank: filters, exclusion tests, fits, torque alarm"),
    ("report", "the period's tracking error and residual peaks"),
];

/// One stage's share of a profiled run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stage {
    /// The stage's name ([`STAGES`]).
    pub name: &'static str,
    /// Mean nanoseconds per physics step.
    pub ns_per_step: f64,
}

/// Cycle counts per stage over a run of [`Sim::step_period_profiled`].
#[derive(Clone, Debug)]
pub struct StageProfile {
    ticks: [u64; STAGES.len()],
    steps: u64,
    start_ticks: u64,
    start: Instant,
}

impl Default for StageProfile {
    fn default() -> Self {
        Self::new()
    }
}

/// The counter: the time-stamp counter on x86-64, nanoseconds of a monotonic clock
/// elsewhere.
#[inline(always)]
fn ticks() -> u64 {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: `rdtsc` exists on every x86-64 CPU and has no preconditions.
        unsafe { core::arch::x86_64::_rdtsc() }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        static ORIGIN: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
        ORIGIN.get_or_init(Instant::now).elapsed().as_nanos() as u64
    }
}

/// Laps of one physics step: each [`Lap::lap`] charges the ticks since the previous
/// one to a stage.
struct Lap<'a> {
    prof: &'a mut StageProfile,
    last: u64,
}

impl Lap<'_> {
    #[inline(always)]
    fn lap(&mut self, stage: usize) {
        let now = ticks();
        self.prof.ticks[stage] += now.wrapping_sub(self.last);
        self.last = now;
    }
}

impl StageProfile {
    /// An empty profile; the wall clock starts now.
    pub fn new() -> Self {
        Self { ticks: [0; STAGES.len()], steps: 0, start_ticks: ticks(), start: Instant::now() }
    }

    /// Physics steps profiled so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The stages' mean nanoseconds per physics step, the counter's reads included:
    /// ticks converted at the rate of the counter against the wall clock since
    /// [`StageProfile::new`].
    pub fn finish(&self) -> Vec<Stage> {
        let ns_per_tick = self.start.elapsed().as_nanos() as f64 / ticks().wrapping_sub(self.start_ticks).max(1) as f64;
        let steps = self.steps.max(1) as f64;
        STAGES
            .iter()
            .zip(self.ticks)
            .map(|(&(name, _), t)| Stage { name, ns_per_step: t as f64 / steps * ns_per_tick })
            .collect()
    }
}

impl Sim {
    /// [`Sim::step_period`] with the time of each stage of each physics step added to
    /// `prof` ([`STAGES`]); the same operations in the same order, so the same bits.
    pub fn step_period_profiled<R: Rng + ?Sized>(
        &mut self,
        cmd: &Command,
        rng: &mut R,
        prof: &mut StageProfile,
    ) -> PeriodReport {
        let mut rep = PeriodReport::default();
        let mut done = 0usize;
        for _ in 0..self.config().frame_skip {
            let mut lap = Lap { last: ticks(), prof: &mut *prof };
            // Sim::physics_step, stage by stage.
            let mut p = PlantStep::default();
            if self.physics_begin_control(cmd, &mut p) {
                lap.lap(0);
                self.start_bounds(&mut p);
                lap.lap(1);
                let next = self.plant_step(&p);
                lap.lap(2);
                if let Some(qd_prev) = self.physics_end_measure(&p, next, rng) {
                    lap.lap(3);
                    let m = self.measured(&p.tau);
                    lap.lap(4);
                    let kin_now = self.observe_detect(&p, &m, &qd_prev);
                    lap.lap(5);
                    if let Some(kin_now) = kin_now {
                        self.observe_isolate(cmd, &p, &m, kin_now, true);
                    }
                    lap.lap(6);
                }
            }
            if self.termination().is_some() {
                rep.termination = self.termination();
                break;
            }
            done += 1;
            self.accumulate(&mut rep);
            lap.lap(7);
            prof.steps += 1;
        }
        self.finish_period(&mut rep, done);
        rep
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{EnvRng, Fault, FaultKind, FaultSet, SamplerConfig, Scenario, SimConfig};
    use rand::SeedableRng;

    #[test]
    fn a_profiled_period_gives_the_bits_of_an_unprofiled_one() {
        for engage in [false, true] {
            let mut rng = EnvRng::seed_from_u64(3);
            let mut sc = SamplerConfig::randomized().sample(&mut rng, Some(false));
            sc = Scenario { faults: FaultSet::new(&[Fault::abrupt(FaultKind::Viscous, 1, 3.0, 0.2)]).unwrap(), ..sc };
            let mut a = Sim::new(SimConfig::default(), sc, &mut rng.clone()).unwrap();
            let mut b = Sim::new(SimConfig::default(), sc, &mut rng.clone()).unwrap();
            let (mut ra, mut rb) = (rng.clone(), rng);
            let cmd = Command { engage, ..Default::default() };
            let mut prof = StageProfile::new();
            for _ in 0..200 {
                let x = a.step_period(&cmd, &mut ra);
                let y = b.step_period_profiled(&cmd, &mut rb, &mut prof);
                assert_eq!(x, y);
            }
            assert_eq!(a.to_bytes(), b.to_bytes(), "engage {engage}");
            assert_eq!(prof.steps(), 200 * SimConfig::default().frame_skip as u64);
            let stages = prof.finish();
            assert!(stages.iter().all(|s| s.ns_per_step.is_finite() && s.ns_per_step >= 0.0), "{stages:?}");
            assert!(stages.iter().map(|s| s.ns_per_step).sum::<f64>() > 0.0);
        }
    }
}

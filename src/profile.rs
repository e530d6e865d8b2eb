//! Where a physics step's time goes: [`Sim::step_period_profiled`] is
//! [`Sim::step_period`] (the same code, so the same bits) with a cycle counter read
//! between its stages, into a [`StageProfile`]; the stepping functions mark their
//! stages in a `Laps` (nothing on the normal path: the same instructions, callgrind
//! counts checked), and the four-sim lane step marks the same stages.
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

use crate::sim::{Command, Laps, PeriodReport, Sim};

pub use crate::sim::{Stage, STAGES};

/// One stage's share of a profiled run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageTime {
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

/// [`Laps`] into a [`StageProfile`], the counter read at each mark.
pub(crate) struct Lap<'a> {
    prof: &'a mut StageProfile,
    last: u64,
}

impl<'a> Lap<'a> {
    /// Laps into `prof` from now.
    pub(crate) fn new(prof: &'a mut StageProfile) -> Self {
        Self { prof, last: ticks() }
    }
}

impl Laps for Lap<'_> {
    #[inline(always)]
    fn lap(&mut self, stage: Stage) {
        let now = ticks();
        self.prof.ticks[stage as usize] += now.wrapping_sub(self.last);
        self.last = now;
    }
    #[inline(always)]
    fn steps(&mut self, n: u64) {
        self.prof.steps += n;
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
    pub fn finish(&self) -> Vec<StageTime> {
        let ns_per_tick = self.start.elapsed().as_nanos() as f64 / ticks().wrapping_sub(self.start_ticks).max(1) as f64;
        let steps = self.steps.max(1) as f64;
        STAGES
            .iter()
            .zip(self.ticks)
            .map(|(&(name, _), t)| StageTime { name, ns_per_step: t as f64 / steps * ns_per_tick })
            .collect()
    }
}

impl Sim {
    /// [`Sim::step_period`] with the time of each stage of each physics step added to
    /// `prof` ([`STAGES`]): the same code with the counter read between the stages, so
    /// the same bits.
    pub fn step_period_profiled<R: Rng + ?Sized>(
        &mut self,
        cmd: &Command,
        rng: &mut R,
        prof: &mut StageProfile,
    ) -> PeriodReport {
        self.step_period_laps(cmd, rng, &mut Lap::new(prof))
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
            assert_eq!(a.to_bytes().unwrap(), b.to_bytes().unwrap(), "engage {engage}");
            assert_eq!(prof.steps(), 200 * SimConfig::default().frame_skip as u64);
            let stages = prof.finish();
            assert!(stages.iter().all(|s| s.ns_per_step.is_finite() && s.ns_per_step >= 0.0), "{stages:?}");
            assert!(stages.iter().map(|s| s.ns_per_step).sum::<f64>() > 0.0);
        }
    }

    #[test]
    fn four_sims_profiled_in_lanes_give_the_bits_of_four_unprofiled() {
        let make = |seed: u64| {
            let mut rng = EnvRng::seed_from_u64(seed);
            let sc = SamplerConfig::randomized().sample(&mut rng, None);
            (Sim::new(SimConfig::default(), sc, &mut rng).unwrap(), rng)
        };
        let (mut a, mut b): (Vec<_>, Vec<_>) = ((0..4).map(make).collect(), (0..4).map(make).collect());
        let cmd = Command { adapt_on_alarm: true, ..Default::default() };
        let mut prof = StageProfile::new();
        for _ in 0..300 {
            let [(s0, r0), (s1, r1), (s2, r2), (s3, r3)] = &mut a[..] else { unreachable!() };
            let x = Sim::step_period4([s0, s1, s2, s3], [&cmd; 4], [r0, r1, r2, r3]);
            let [(s0, r0), (s1, r1), (s2, r2), (s3, r3)] = &mut b[..] else { unreachable!() };
            let y = Sim::step_period4_laps([s0, s1, s2, s3], [&cmd; 4], [r0, r1, r2, r3], &mut Lap::new(&mut prof));
            assert_eq!(x, y);
        }
        for ((sa, _), (sb, _)) in a.iter().zip(&b) {
            assert_eq!(sa.to_bytes().unwrap(), sb.to_bytes().unwrap());
        }
        assert_eq!(prof.steps(), 4 * 300 * SimConfig::default().frame_skip as u64);
    }
}

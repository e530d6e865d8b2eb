//! The detection part of four sub-envs' physics step in lanes while none of their
//! observers adapts: the observer's trapezoidal step (`Observer::model_accel` with the
//! held estimates, `Observer::integrate`), the kinematic observer
//! (`KinematicObserver::update`, every sensor trusted), both adaptive thresholds
//! (`AdaptiveThreshold::update` and `value`, `KinematicObserver::threshold`), the
//! three residual tests of the alarms, and the period's residual peaks
//! (`Sim::accumulate`), each lane bit-identical to the scalar code (the same
//! operations in the same order). [`DetectX4`] holds the four states in lanes over the
//! steps of a control period that run this way (gathered once, written back before any
//! scalar step reads them and at the period's end); the alarms themselves, the bank's
//! tests and the adaptive laws stay scalar.

#![allow(clippy::needless_range_loop)] // small fixed-size lane loops read best indexed

use nalgebra::Vector3;

use super::{gather3, ld, load3, st, store3, sup, BankSideX4, F64x4, FiltersX4, Lane};
use crate::math::V3;
use crate::observer::{model_force, observer_step};
use crate::threshold::{
    kinematic_step, kinematic_threshold, ratio, threshold_filter_step, threshold_value, KinematicJoint,
};

/// What a detecting physics step changes of one sub-env's observer, kinematic
/// observer and thresholds (the fields [`DetectX4`] holds in lanes: `S = F64x4`).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct DetectState<S = f64> {
    /// Observer velocity estimate `v̂`.
    pub v_hat: V3<S>,
    /// Velocity residual `e0 = v̂ - q'_m`.
    pub e0: V3<S>,
    /// The adaptive threshold's filter state.
    pub filt: V3<S>,
    /// The kinematic observer's estimate `q̂`, residual `r`, filter and initial term.
    pub q_hat: V3<S>,
    pub r: V3<S>,
    pub kfilt: V3<S>,
    pub init: V3<S>,
    /// The adaptive threshold's value and the kinematic threshold.
    pub thr: V3<S>,
    pub kin_thr: V3<S>,
}

/// One sub-env's constants of a detecting step (fixed while its observer does not
/// adapt: its fault estimates `H` and `f̂` are held).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct DetectConsts<S = f64> {
    /// Observer gains `γ`.
    pub gamma: V3<S>,
    /// The held actuator-fault estimate `H` and network output `f̂`.
    pub h: V3<S>,
    pub f_hat: V3<S>,
    /// The adaptive threshold's step, decay, safety factor and offset.
    pub thr_dt: S,
    pub decay: V3<S>,
    pub safety: S,
    pub offset: V3<S>,
    /// The kinematic observer's `L dt`, safety factor and offset.
    pub ldt: S,
    pub kin_safety: S,
    pub kin_offset: V3<S>,
    /// The fixed threshold.
    pub fixed: V3<S>,
}

/// The period's residual peaks (`Sim::accumulate`'s maxima, kept in its period report).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Peaks<S = f64> {
    pub residual: V3<S>,
    pub ratio: V3<S>,
    pub kinematic: V3<S>,
    pub torque: V3<S>,
}

/// Which joints' residuals are above their thresholds after one step of one sub-env.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct Crossed {
    /// `|e0| > e0_bar` (the adaptive threshold).
    pub adaptive: [bool; 3],
    /// `|e0| >` the fixed threshold.
    pub fixed: [bool; 3],
    /// `|r| > r_bar` (the kinematic threshold).
    pub kinematic: [bool; 3],
}

/// [`Crossed`] of four sub-envs: per test and joint, bit `i` for sub-env `i`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct CrossedX4 {
    adaptive: [u8; 3],
    fixed: [u8; 3],
    kinematic: [u8; 3],
}

impl CrossedX4 {
    /// Sub-env `i`'s tests.
    #[inline]
    pub(crate) fn env(&self, i: usize) -> Crossed {
        let bit = |m: &[u8; 3]| [m[0] >> i & 1 != 0, m[1] >> i & 1 != 0, m[2] >> i & 1 != 0];
        Crossed { adaptive: bit(&self.adaptive), fixed: bit(&self.fixed), kinematic: bit(&self.kinematic) }
    }
}

/// What one detecting step of four sub-envs reads besides their held state: the model
/// side in lanes, and per sub-env the model acceleration at the start of the step, the
/// velocity measured at its start and the raw measured position at its end.
#[derive(Clone, Copy, Debug)]
pub(crate) struct DetectStep<'a> {
    pub side: &'a BankSideX4,
    pub g0: [&'a Vector3<f64>; 4],
    pub qd_prev: [&'a Vector3<f64>; 4],
    pub q_raw: [&'a Vector3<f64>; 4],
}

/// Four sub-envs' detection states and constants and their period's residual peaks,
/// held in lanes.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct DetectX4 {
    /// The physics step (the same in every lane).
    dt: f64,
    c: DetectConsts<F64x4>,
    s: DetectState<F64x4>,
    p: Peaks<F64x4>,
}

impl DetectX4 {
    /// Four sub-envs' states, constants (all four with physics step `dt`) and their
    /// period's peaks so far.
    pub(crate) fn gather(dt: f64, s: [DetectState; 4], c: [DetectConsts; 4], p: [Peaks; 4]) -> Self {
        Self {
            dt,
            c: DetectConsts::gather(c.each_ref()),
            s: DetectState::gather(s.each_ref()),
            p: Peaks::gather(p.each_ref()),
        }
    }

    /// The four states and their period's peaks.
    pub(crate) fn scatter(&self) -> ([DetectState; 4], [Peaks; 4]) {
        (self.s.scatter(), self.p.scatter())
    }

    /// One detecting step of the four sub-envs in lanes `L`: what each one's residuals
    /// crossed, or `None` (and the state untouched) if a residual came out non-finite
    /// (the scalar step then runs, and ends that sub-env).
    #[inline(always)]
    pub(crate) fn step<L: Lane>(&mut self, s: DetectStep<'_>) -> Option<CrossedX4> {
        detect_step::<L>(self, s)
    }

    /// The period's residual peaks after a step (`Sim::accumulate`'s maxima), with the
    /// torque residuals and bounds of the four banks' filters, in lanes `L`.
    #[inline(always)]
    pub(crate) fn peaks<L: Lane>(&mut self, filters: &FiltersX4) {
        let (zeta, bound) = filters.torque();
        for j in 0..3 {
            let r = ld::<L>(&self.s.e0[j]).abs();
            self.p.residual[j] = st(ld::<L>(&self.p.residual[j]).max(r));
            self.p.ratio[j] = st(ld::<L>(&self.p.ratio[j]).max(ratio(r, ld(&self.s.thr[j]))));
            let k = ratio(ld::<L>(&self.s.r[j]).abs(), ld(&self.s.kin_thr[j]));
            self.p.kinematic[j] = st(ld::<L>(&self.p.kinematic[j]).max(k));
            let z = ratio(ld::<L>(&zeta[j]).abs(), ld(&bound[j]));
            self.p.torque[j] = st(ld::<L>(&self.p.torque[j]).max(z));
        }
    }
}

#[inline(always)]
fn detect_step<L: Lane>(x: &mut DetectX4, s: DetectStep<'_>) -> Option<CrossedX4> {
    let side = s.side;
    let dt = x.dt;
    // Observer::model_accel at the measured state with the held estimates.
    let tau = load3::<L>(&side.tau);
    let (h, f_hat, bias) = (load3::<L>(&x.c.h), load3::<L>(&x.c.f_hat), load3::<L>(&side.bias));
    let mut y = [L::splat(0.0); 3];
    for j in 0..3 {
        y[j] = model_force(tau[j], h[j], bias[j], f_hat[j]);
    }
    let (m11, m12, m22) = (ld::<L>(&side.m[0]), ld::<L>(&side.m[1]), ld::<L>(&side.m[2]));
    let (inv_det, inv_m33) = (ld::<L>(&side.inv_det), ld::<L>(&side.inv_m33));
    let g1 = [(m22 * y[0] - m12 * y[1]) * inv_det, (m11 * y[1] - m12 * y[0]) * inv_det, y[2] * inv_m33];
    // Observer::integrate, then the residual.
    let g0 = gather3::<L>(s.g0);
    let qd = load3::<L>(&side.qd);
    let e_prev = load3::<L>(&x.s.e0);
    let mut v_hat = [L::splat(0.0); 3];
    let mut e0 = [L::splat(0.0); 3];
    for j in 0..3 {
        v_hat[j] = observer_step(ld::<L>(&x.s.v_hat[j]), ld::<L>(&x.c.gamma[j]), e_prev[j], g0[j], g1[j], dt);
        e0[j] = v_hat[j] - qd[j];
    }
    if !(e0[0].all_finite() && e0[1].all_finite() && e0[2].all_finite()) {
        return None;
    }
    // KinematicObserver::update with every sensor trusted.
    let v0 = gather3::<L>(s.qd_prev);
    let q_m = gather3::<L>(s.q_raw);
    let (a0, a1) = (load3::<L>(&side.a0), load3::<L>(&side.a1));
    let ldt = ld::<L>(&x.c.ldt);
    let mut r = [L::splat(0.0); 3];
    let mut kfilt = [L::splat(0.0); 3];
    let mut init = [L::splat(0.0); 3];
    for j in 0..3 {
        let k = KinematicJoint {
            q_hat: ld::<L>(&x.s.q_hat[j]),
            r: ld::<L>(&x.s.r[j]),
            filt: ld::<L>(&x.s.kfilt[j]),
            init: ld::<L>(&x.s.init[j]),
        };
        let k = kinematic_step(k, ldt, true, dt, v0[j], qd[j], a0[j], a1[j], q_m[j]);
        (r[j], kfilt[j], init[j]) = (k.r, k.filt, k.init);
        x.s.q_hat[j] = st(k.q_hat);
    }
    // AdaptiveThreshold::update and value, KinematicObserver::threshold.
    let (eta0, eta1) = (load3::<L>(&side.eta0), load3::<L>(&side.eta1));
    let (thr_dt, safety, kin_safety) = (ld::<L>(&x.c.thr_dt), ld::<L>(&x.c.safety), ld::<L>(&x.c.kin_safety));
    let mut thr = [L::splat(0.0); 3];
    let mut kin_thr = [L::splat(0.0); 3];
    for j in 0..3 {
        let filt = threshold_filter_step(ld::<L>(&x.s.filt[j]), ld::<L>(&x.c.decay[j]), sup(eta0[j], eta1[j]), thr_dt);
        x.s.filt[j] = st(filt);
        thr[j] = threshold_value(filt, safety, ld::<L>(&x.c.offset[j]));
        kin_thr[j] = kinematic_threshold(kfilt[j], kin_safety, init[j], ld::<L>(&x.c.kin_offset[j]));
    }
    let mut c = CrossedX4::default();
    for j in 0..3 {
        let a = e0[j].abs();
        c.adaptive[j] = a.gt(thr[j]);
        c.fixed[j] = a.gt(ld::<L>(&x.c.fixed[j]));
        c.kinematic[j] = r[j].abs().gt(kin_thr[j]);
    }
    (x.s.v_hat, x.s.e0, x.s.r, x.s.kfilt, x.s.init) =
        (store3(&v_hat), store3(&e0), store3(&r), store3(&kfilt), store3(&init));
    (x.s.thr, x.s.kin_thr) = (store3(&thr), store3(&kin_thr));
    Some(c)
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use crate::scenario::SamplerConfig;
    use crate::sim::{Command, Sim, SimConfig};
    use crate::EnvRng;

    /// Four sims stepped together ([`Sim::step_period4`], their detection in lanes while
    /// no observer adapts) keep the bits of four sims stepped alone, report by report
    /// and state by state, through alarms, adaptation starting inside a period (on the
    /// alarm) or at its start (engagement) and faulty sensors.
    #[test]
    fn four_sims_detecting_in_lanes_keep_the_bits_of_the_scalar_step() {
        let sampler = SamplerConfig { healthy_prob: 0.1, onset: (0.05, 0.6), ..SamplerConfig::randomized() };
        let (mut alarms, mut mid_period, mut engaged, mut lane_periods, mut substepped) = (0, 0, 0, 0, 0);
        for group in 0..40u64 {
            let mut draw = EnvRng::seed_from_u64(1000 + group);
            let mk = |i: u64, draw: &mut EnvRng| {
                let mut rng = EnvRng::seed_from_u64(group * 4 + i);
                let sim = Sim::new(SimConfig::default(), sampler.sample(draw, None), &mut rng).unwrap();
                (sim, rng)
            };
            let mut lanes: Vec<(Sim, EnvRng)> = (0..4).map(|i| mk(i, &mut draw)).collect();
            let mut alone = lanes.clone();
            let fs = SimConfig::default().frame_skip as u64;
            for period in 0..120 {
                // Half the groups adapt on the alarm; the others engage two of their sims
                // at a period's start.
                let cmds: [Command; 4] = [0, 1, 2, 3].map(|i| Command {
                    adapt_on_alarm: group % 2 == 0,
                    engage: group % 2 == 1 && i < 2 && period >= 60 + 10 * i,
                    ..Default::default()
                });
                lane_periods += usize::from(lanes.iter().all(|(s, _)| !s.observer().adapting));
                let [a, b, c, d] = &mut lanes[..] else { unreachable!() };
                let reps = Sim::step_period4(
                    [&mut a.0, &mut b.0, &mut c.0, &mut d.0],
                    [0, 1, 2, 3].map(|i| &cmds[i]),
                    [&mut a.1, &mut b.1, &mut c.1, &mut d.1],
                );
                for (i, (sim, rng)) in alone.iter_mut().enumerate() {
                    let rep = sim.step_period(&cmds[i], rng);
                    assert!(rep == reps[i], "group {group} period {period} sim {i}: the reports differ");
                    assert!(
                        sim.to_bytes().unwrap() == lanes[i].0.to_bytes().unwrap(),
                        "group {group} period {period} sim {i}: the states differ"
                    );
                }
            }
            for (sim, _) in &alone {
                alarms += usize::from(sim.alarm().time.is_some());
                engaged += usize::from(sim.engaged().0);
                substepped += usize::from(sim.plant_substeps() > 1);
                if let Some(t) = sim.adapt_time() {
                    let step = (t / sim.config().dt).round() as u64;
                    mid_period += usize::from(step % fs != 0);
                }
            }
        }
        // The premises: the lanes ran, alarms were raised, adaptation started inside
        // periods, engagement at their start, some plants took RK4 sub-steps (stiff
        // friction after a fault: the group's plant went scalar).
        assert!(lane_periods > 1000, "{lane_periods} periods with every observer detecting");
        assert!(substepped > 5, "{substepped} sims with sub-steps");
        assert!(
            alarms > 60 && mid_period > 20 && engaged > 20,
            "{alarms} alarms, {mid_period} mid-period starts, {engaged} engaged"
        );
    }
}

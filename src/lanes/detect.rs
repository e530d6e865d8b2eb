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
use crate::isolation::BOUND_CAP;
use crate::sim::PeriodReport;

#[cfg(target_arch = "x86_64")]
use super::avx2::Avx;

/// What a detecting physics step changes of one sub-env's observer, kinematic
/// observer and thresholds (the fields [`DetectX4`] holds in lanes).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct DetectState {
    /// Observer velocity estimate `v̂`.
    pub v_hat: Vector3<f64>,
    /// Velocity residual `e0 = v̂ - q'_m`.
    pub e0: Vector3<f64>,
    /// The adaptive threshold's filter state.
    pub filt: Vector3<f64>,
    /// The kinematic observer's estimate `q̂`, residual `r`, filter and initial term.
    pub q_hat: Vector3<f64>,
    pub r: Vector3<f64>,
    pub kfilt: Vector3<f64>,
    pub init: Vector3<f64>,
    /// The adaptive threshold's value and the kinematic threshold.
    pub thr: Vector3<f64>,
    pub kin_thr: Vector3<f64>,
}

/// One sub-env's constants of a detecting step (fixed while its observer does not
/// adapt: its fault estimates `H` and `f̂` are held).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct DetectConsts {
    /// The physics step (the observer's and the kinematic observer's).
    pub dt: f64,
    /// Observer gains `γ`.
    pub gamma: Vector3<f64>,
    /// The held actuator-fault estimate `H` and network output `f̂`.
    pub h: Vector3<f64>,
    pub f_hat: Vector3<f64>,
    /// The adaptive threshold's step, decay, safety factor and offset.
    pub thr_dt: f64,
    pub decay: Vector3<f64>,
    pub safety: f64,
    pub offset: Vector3<f64>,
    /// The kinematic observer's `L dt`, safety factor and offset.
    pub ldt: f64,
    pub kin_safety: f64,
    pub kin_offset: Vector3<f64>,
    /// The fixed threshold.
    pub fixed: Vector3<f64>,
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
    dt: f64,
    gamma: [F64x4; 3],
    h: [F64x4; 3],
    f_hat: [F64x4; 3],
    thr_dt: F64x4,
    decay: [F64x4; 3],
    safety: F64x4,
    offset: [F64x4; 3],
    ldt: F64x4,
    kin_safety: F64x4,
    kin_offset: [F64x4; 3],
    fixed: [F64x4; 3],
    v_hat: [F64x4; 3],
    e0: [F64x4; 3],
    filt: [F64x4; 3],
    q_hat: [F64x4; 3],
    r: [F64x4; 3],
    kfilt: [F64x4; 3],
    init: [F64x4; 3],
    thr: [F64x4; 3],
    kin_thr: [F64x4; 3],
    peak_residual: [F64x4; 3],
    peak_ratio: [F64x4; 3],
    peak_kinematic: [F64x4; 3],
    peak_torque: [F64x4; 3],
}

/// Joint `j` of four vectors as one memory lane value.
#[inline(always)]
fn lane3(v: [&Vector3<f64>; 4]) -> [F64x4; 3] {
    [0, 1, 2].map(|j| F64x4([v[0][j], v[1][j], v[2][j], v[3][j]]))
}

#[inline(always)]
fn lane1(v: [f64; 4]) -> F64x4 {
    F64x4(v)
}

/// Lane `i` of three joint lanes.
#[inline(always)]
fn get3(v: &[F64x4; 3], i: usize) -> Vector3<f64> {
    Vector3::new(v[0].0[i], v[1].0[i], v[2].0[i])
}

impl DetectX4 {
    /// Four sub-envs' states, constants (all four with the same `dt`) and period
    /// reports so far.
    pub(crate) fn gather(s: [DetectState; 4], c: [DetectConsts; 4], rep: [&PeriodReport; 4]) -> Self {
        Self {
            dt: c[0].dt,
            gamma: lane3(c.each_ref().map(|c| &c.gamma)),
            h: lane3(c.each_ref().map(|c| &c.h)),
            f_hat: lane3(c.each_ref().map(|c| &c.f_hat)),
            thr_dt: lane1(c.map(|c| c.thr_dt)),
            decay: lane3(c.each_ref().map(|c| &c.decay)),
            safety: lane1(c.map(|c| c.safety)),
            offset: lane3(c.each_ref().map(|c| &c.offset)),
            ldt: lane1(c.map(|c| c.ldt)),
            kin_safety: lane1(c.map(|c| c.kin_safety)),
            kin_offset: lane3(c.each_ref().map(|c| &c.kin_offset)),
            fixed: lane3(c.each_ref().map(|c| &c.fixed)),
            v_hat: lane3(s.each_ref().map(|s| &s.v_hat)),
            e0: lane3(s.each_ref().map(|s| &s.e0)),
            filt: lane3(s.each_ref().map(|s| &s.filt)),
            q_hat: lane3(s.each_ref().map(|s| &s.q_hat)),
            r: lane3(s.each_ref().map(|s| &s.r)),
            kfilt: lane3(s.each_ref().map(|s| &s.kfilt)),
            init: lane3(s.each_ref().map(|s| &s.init)),
            thr: lane3(s.each_ref().map(|s| &s.thr)),
            kin_thr: lane3(s.each_ref().map(|s| &s.kin_thr)),
            peak_residual: lane3(rep.map(|r| &r.peak_residual)),
            peak_ratio: lane3(rep.map(|r| &r.peak_ratio)),
            peak_kinematic: lane3(rep.map(|r| &r.peak_kinematic_ratio)),
            peak_torque: lane3(rep.map(|r| &r.peak_torque_ratio)),
        }
    }

    /// The four states, and the peaks into the four period reports.
    pub(crate) fn scatter(&self, rep: [&mut PeriodReport; 4]) -> [DetectState; 4] {
        for (i, r) in rep.into_iter().enumerate() {
            r.peak_residual = get3(&self.peak_residual, i);
            r.peak_ratio = get3(&self.peak_ratio, i);
            r.peak_kinematic_ratio = get3(&self.peak_kinematic, i);
            r.peak_torque_ratio = get3(&self.peak_torque, i);
        }
        [0, 1, 2, 3].map(|i| DetectState {
            v_hat: get3(&self.v_hat, i),
            e0: get3(&self.e0, i),
            filt: get3(&self.filt, i),
            q_hat: get3(&self.q_hat, i),
            r: get3(&self.r, i),
            kfilt: get3(&self.kfilt, i),
            init: get3(&self.init, i),
            thr: get3(&self.thr, i),
            kin_thr: get3(&self.kin_thr, i),
        })
    }

    /// One detecting step of the four sub-envs: what each one's residuals crossed, or
    /// `None` (and the state untouched) if a residual came out non-finite (the
    /// scalar step then runs, and ends that sub-env).
    pub(crate) fn step(&mut self, s: DetectStep<'_>) -> Option<CrossedX4> {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 (checked just above).
                return unsafe { step_avx2(self, s) };
            }
        }
        step_generic::<F64x4>(self, s)
    }

    /// The period's residual peaks after a step (`Sim::accumulate`'s maxima), with the
    /// torque residuals and bounds of the four banks' filters.
    pub(crate) fn peaks(&mut self, filters: &FiltersX4) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 (checked just above).
                return unsafe { peaks_avx2(self, filters) };
            }
        }
        peaks_generic::<F64x4>(self, filters)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn step_avx2(x: &mut DetectX4, s: DetectStep<'_>) -> Option<CrossedX4> {
    step_generic::<Avx>(x, s)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn peaks_avx2(x: &mut DetectX4, filters: &FiltersX4) {
    peaks_generic::<Avx>(x, filters)
}

/// `Sim`'s `ratio(x, thr)`: `x / thr`, `inf` for a positive `x` over a zero (or NaN)
/// threshold, else 0.
#[inline(always)]
fn ratio<L: Lane>(x: L, thr: L) -> L {
    let zero = L::splat(0.0);
    thr.select_gt(zero, x.div(thr), x.select_gt(zero, L::splat(f64::INFINITY), zero))
}

#[inline(always)]
fn step_generic<L: Lane>(x: &mut DetectX4, s: DetectStep<'_>) -> Option<CrossedX4> {
    let side = s.side;
    let dt = x.dt;
    // Observer::model_accel at the measured state with the held estimates.
    let tau = load3::<L>(&side.tau);
    let (h, f_hat, bias) = (load3::<L>(&x.h), load3::<L>(&x.f_hat), load3::<L>(&side.bias));
    let mut y = [L::splat(0.0); 3];
    for j in 0..3 {
        y[j] = (tau[j] - h[j] * tau[j] - bias[j]) - f_hat[j];
    }
    let (m11, m12, m22) = (ld::<L>(&side.m[0]), ld::<L>(&side.m[1]), ld::<L>(&side.m[2]));
    let (inv_det, inv_m33) = (ld::<L>(&side.inv_det), ld::<L>(&side.inv_m33));
    let g1 = [(m22 * y[0] - m12 * y[1]) * inv_det, (m11 * y[1] - m12 * y[0]) * inv_det, y[2] * inv_m33];
    // Observer::integrate, then the residual.
    let g0 = gather3::<L>(s.g0);
    let qd = load3::<L>(&side.qd);
    let e_prev = load3::<L>(&x.e0);
    let mut v_hat = [L::splat(0.0); 3];
    let mut e0 = [L::splat(0.0); 3];
    for j in 0..3 {
        let inj = ld::<L>(&x.gamma[j]) * e_prev[j];
        v_hat[j] = ld::<L>(&x.v_hat[j]) + ((g0[j] + g1[j]) * 0.5 - inj) * dt;
        e0[j] = v_hat[j] - qd[j];
    }
    if !(e0[0].all_finite() && e0[1].all_finite() && e0[2].all_finite()) {
        return None;
    }
    // KinematicObserver::update with every sensor trusted.
    let k = dt * dt / 12.0;
    let half = 0.5 * dt;
    let v0 = gather3::<L>(s.qd_prev);
    let q_m = gather3::<L>(s.q_raw);
    let (a0, a1) = (load3::<L>(&side.a0), load3::<L>(&side.a1));
    let ldt = ld::<L>(&x.ldt);
    let keep = L::splat(1.0) - ldt;
    let cap = L::splat(BOUND_CAP);
    let mut r = [L::splat(0.0); 3];
    let mut kfilt = [L::splat(0.0); 3];
    let mut init = [L::splat(0.0); 3];
    for j in 0..3 {
        let corr = ldt * ld::<L>(&x.r[j]);
        let q_hat = ld::<L>(&x.q_hat[j]) + (((qd[j] + v0[j]) * half - (a1[j] - a0[j]) * k) + corr);
        // `v0 + v1` as the scalar code adds them (addition commutes bit for bit).
        let miss = ((qd[j] - v0[j]) - (a0[j] + a1[j]) * half).abs();
        kfilt[j] = cap.min(keep * ld::<L>(&x.kfilt[j]) + miss * half);
        init[j] = ld::<L>(&x.init[j]) * keep;
        r[j] = q_m[j] - q_hat;
        x.q_hat[j] = st(q_hat);
    }
    // AdaptiveThreshold::update and value, KinematicObserver::threshold.
    let (eta0, eta1) = (load3::<L>(&side.eta0), load3::<L>(&side.eta1));
    let (thr_dt, safety, kin_safety) = (ld::<L>(&x.thr_dt), ld::<L>(&x.safety), ld::<L>(&x.kin_safety));
    let mut thr = [L::splat(0.0); 3];
    let mut kin_thr = [L::splat(0.0); 3];
    for j in 0..3 {
        let e = cap.min(sup(eta0[j], eta1[j]));
        let filt = cap.min(ld::<L>(&x.decay[j]) * ld::<L>(&x.filt[j]) + e * thr_dt);
        x.filt[j] = st(filt);
        thr[j] = filt * safety + ld::<L>(&x.offset[j]);
        kin_thr[j] = kfilt[j] * kin_safety + init[j] + ld::<L>(&x.kin_offset[j]);
    }
    let mut c = CrossedX4::default();
    for j in 0..3 {
        let a = e0[j].abs();
        c.adaptive[j] = a.gt(thr[j]);
        c.fixed[j] = a.gt(ld::<L>(&x.fixed[j]));
        c.kinematic[j] = r[j].abs().gt(kin_thr[j]);
    }
    (x.v_hat, x.e0, x.r, x.kfilt, x.init) = (store3(&v_hat), store3(&e0), store3(&r), store3(&kfilt), store3(&init));
    (x.thr, x.kin_thr) = (store3(&thr), store3(&kin_thr));
    Some(c)
}

#[inline(always)]
fn peaks_generic<L: Lane>(x: &mut DetectX4, filters: &FiltersX4) {
    let (zeta, bound) = filters.torque();
    for j in 0..3 {
        let r = ld::<L>(&x.e0[j]).abs();
        x.peak_residual[j] = st(ld::<L>(&x.peak_residual[j]).max(r));
        x.peak_ratio[j] = st(ld::<L>(&x.peak_ratio[j]).max(ratio(r, ld(&x.thr[j]))));
        let k = ratio(ld::<L>(&x.r[j]).abs(), ld(&x.kin_thr[j]));
        x.peak_kinematic[j] = st(ld::<L>(&x.peak_kinematic[j]).max(k));
        let z = ratio(ld::<L>(&zeta[j]).abs(), ld(&bound[j]));
        x.peak_torque[j] = st(ld::<L>(&x.peak_torque[j]).max(z));
    }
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
        let (mut alarms, mut mid_period, mut engaged, mut lane_periods) = (0, 0, 0, 0);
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
                if let Some(t) = sim.adapt_time() {
                    let step = (t / sim.config().dt).round() as u64;
                    mid_period += usize::from(step % fs != 0);
                }
            }
        }
        // The premises: the lanes ran, alarms were raised, adaptation started inside
        // periods, engagement at their start.
        assert!(lane_periods > 1000, "{lane_periods} periods with every observer detecting");
        assert!(
            alarms > 60 && mid_period > 20 && engaged > 20,
            "{alarms} alarms, {mid_period} mid-period starts, {engaged} engaged"
        );
    }
}

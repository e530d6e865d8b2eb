//! The fault-isolation bank (after Zhang, Parisini & Polycarpou, IEEE TAC 2002),
//! started at the kernel's first alarm.
//!
//! Fault classes are a joint `j` times a category: actuator `A_j` (the applied torque
//! differs from the command), component `C_j` (an extra state-dependent joint force)
//! or sensor `S_j` (the measured state differs from the true one). The joint is found
//! by exclusion: a test refutes the joints whose structure cannot explain what the
//! residuals show, a joint is never re-admitted, and the decision is the one joint left
//! (or *undecided*). The category on it is a model comparison.
//!
//! 1. **Which joint** (dynamic classes). A non-adapting nominal velocity observer gives
//!    the torque-space residual `ζ = γ ∘ (M_n ε)`, a filtered estimate of
//!    `(I + E) (w + F)` with `w` the uncertainty torque (bounded by `W`,
//!    [`ModelBound::torque_bound`](crate::threshold::ModelBound::torque_bound)), `E = (M_n - M_t) M_t⁻¹` (bounded over the
//!    uncertainty box) and `F` the fault torque. A fault on joint `j` alone has
//!    `F = F_j e_j`, so every other row `k` obeys `|ζ_k| <= W̄_k + Σ_l |E_kl| W̄_l +
//!    |E_kj| F̄_j`; the hypothesis "joint `j`" is excluded when a row breaks its bound.
//!    When every joint hypothesis is refuted (also one isolated earlier, once a second
//!    joint shows a fault) no single class explains the data: undecided, for good.
//! 2. **Which category** on the joint left. Recursive least-squares fits of `ζ_j`
//!    (memory [`FIT_MEMORY`], from [`FIT_DELAY`] after the first alarm) on filtered
//!    regressors of each category's fault structure: actuator `[τ_j, 1]` (gain, bias,
//!    lock) on the held torque and again on the nominal torque `τ0_j`, component
//!    `[q'_j, sgn(q'_j), cos q_j]` (viscous, Coulomb/Stribeck, misbalance). After
//!    [`SETTLE_TIME`] a category is named when its fit's residual is below
//!    [`COMPARE_RATIO`] times the other's (the actuator fit on the held torque *and* on
//!    `τ0`: under accommodation the held torque carries the fault estimate, so it fits
//!    a component fault's torque too); neither clearly better, undecided. This is a
//!    statistical choice, not a guarantee: the worst-case exclusion of a category by
//!    the uncertainty bound that it replaces rarely fired for faults near the
//!    detectable size, and when it did, it refuted the true category of time-varying
//!    profiles as often as the wrong one. Its rates are measured on the suites
//!    (docs/theory.md, scripts/isolation_limits.py for what the data allow at best).
//! 3. **Sensors.** A kinematic-residual crossing on joint `j` can only come from a
//!    sensor fault on `j` ([`crate::threshold::KinematicObserver`]): it decides `S_j`,
//!    and the decision stands (a later crossing on another single joint moves it
//!    there). So does a *rough* velocity residual on one joint (its second
//!    difference above the noise limit at most steps of a 50 ms window, which
//!    velocity-sensor noise produces), unless the category fits name a dynamic class
//!    on that joint: under accommodation a fault of the dynamics can make the velocity
//!    chatter too, but a noisy reading leaves neither fit clearly better.

#![allow(clippy::needless_range_loop)] // small fixed-size numeric loops read best indexed

use nalgebra::{SMatrix, SVector, Vector3};
use serde::{Deserialize, Serialize};

use crate::faults::{smooth_sign, FaultClass};
use crate::math::{self, hypot, Real, Store, V3};
use crate::plant::Terms;

/// Largest value any bound takes (absurd configurations give infinite bounds; the cap
/// keeps the filters finite, and such a bound never raises an alarm).
pub const BOUND_CAP: f64 = 1e12;
/// Time after the first alarm before the category fits take data (s): three time
/// constants of the residual filters, so that the fault-free past is forgotten.
pub const FIT_DELAY: f64 = 0.15;
/// Time after the fits start before their comparison may name a category (s).
pub const SETTLE_TIME: f64 = 0.3;
/// Memory of the category fits (s): the forgetting factor is `1 - dt / FIT_MEMORY`.
pub const FIT_MEMORY: f64 = 3.0;
/// Time constant (s) of the fraction of steps at which the velocity residual's second
/// difference exceeds its healthy limit.
pub const ROUGHNESS_WINDOW: f64 = 0.05;
/// Floor (rad/s) of that limit: above the discretisation's step-to-step changes and
/// the chatter a fault of the dynamics can cause under accommodation (0.01 named a
/// velocity sensor in 13 of 230 detected non-sensor faults of standard-v3's validation
/// split; the sensor-noise faults' second differences, sqrt 6 times at least 0.05
/// rad/s, stay far above it).
pub const ROUGHNESS_FLOOR: f64 = 0.03;
/// Fraction of rough steps that marks a velocity-sensor fault.
pub const ROUGHNESS_FRACTION: f64 = 0.5;
/// A category is named when its fit's residual (the root of the weighted residual sum
/// of squares) is below this fraction of the other category's. Chosen on the
/// validation splits only: the largest of 0.2, 0.3, 0.35, 0.4 and 0.5 whose share of
/// wrong categories among detected non-sensor faults stays at most 0.05 on both
/// `standard-v3` and `hard-v3` (0.048 and 0.033 at 0.4; 0.057 and 0.052 at 0.5).
pub const COMPARE_RATIO: f64 = 0.4;

/// The bank's answer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// The isolated joint, once decided.
    pub joint: Option<usize>,
    /// The isolated category on that joint, once decided.
    pub category: Option<FaultClass>,
    /// When the joint was decided (s).
    pub joint_time: Option<f64>,
    /// When the category was decided (s).
    pub category_time: Option<f64>,
    /// For a sensor decision: the position reading is faulty (a kinematic crossing),
    /// rather than the velocity reading alone (a rough velocity residual).
    pub position_sensor: bool,
}

/// The category codes' names: index = [`Decision::category_code`].
pub const CATEGORY_NAMES: [&str; 4] = ["undecided", "actuator", "component", "sensor"];

impl Decision {
    /// Integer code of the category: 0 undecided, 1 actuator, 2 component, 3 sensor
    /// ([`CATEGORY_NAMES`]).
    pub fn category_code(&self) -> u8 {
        match self.category {
            None => 0,
            Some(FaultClass::Actuator) => 1,
            Some(FaultClass::Component) => 2,
            Some(FaultClass::Sensor) => 3,
        }
    }
}

/// Exponentially weighted least squares, `N` parameters (no allocation): the weighted
/// normal equations `R θ = r` and `Σ w y²` are accumulated each step and solved only
/// when the fit is read ([`Rls::ssr`]), by nalgebra's Cholesky with a small ridge for
/// directions the data have not excited yet.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
struct Rls<const N: usize> {
    p: SMatrix<f64, N, N>,
    r: SVector<f64, N>,
    /// The weighted sum of `y²`.
    yy: f64,
}

impl<const N: usize> Rls<N> {
    fn new() -> Self {
        Self { p: SMatrix::zeros(), r: SVector::zeros(), yy: 0.0 }
    }

    fn update(&mut self, phi: &SVector<f64, N>, y: f64, forget: f64) {
        self.p = self.p * forget + phi * phi.transpose();
        self.r = self.r * forget + phi * y;
        self.yy = forget * self.yy + y * y;
    }

    /// The parameters: `(R + ridge I) θ = r` (`R` is a sum of outer products, positive
    /// semi-definite, so with the ridge it is positive definite); `None` when the
    /// solve fails or gives a non-finite value (no data, an absurd scale).
    fn solve(&self) -> Option<SVector<f64, N>> {
        let ridge = 1e-9 * self.p.trace() + 1e-12;
        let a = self.p + SMatrix::<f64, N, N>::identity() * ridge;
        let theta = a.cholesky()?.solve(&self.r);
        theta.iter().all(|v| v.is_finite()).then_some(theta)
    }

    /// The weighted residual sum of squares at the fitted parameters,
    /// `Σ w (y - θᵀφ)² = Σ w y² - 2 θᵀr + θᵀRθ` (never negative); a fit that cannot be
    /// solved explains nothing (`Σ w y²`).
    fn ssr(&self) -> f64 {
        match self.solve() {
            Some(t) => (self.yy - 2.0 * t.dot(&self.r) + t.dot(&(self.p * t))).max(0.0),
            None => self.yy,
        }
    }
}

/// What the bank needs from one physics step.
#[derive(Clone, Copy, Debug)]
pub struct BankInput<'a> {
    /// Time at the end of the step (s).
    pub t: f64,
    /// Physics step (s).
    pub dt: f64,
    /// Observer gains `γ`.
    pub gamma: &'a Vector3<f64>,
    /// Nominal terms at the end of the step (measured state).
    pub terms: &'a Terms,
    /// Nominal accelerations at the start and the end of the step (held torque).
    pub a0: &'a Vector3<f64>,
    /// See `a0`.
    pub a1: &'a Vector3<f64>,
    /// Torque-error bound `W` (larger of both ends of the step).
    pub w: &'a Vector3<f64>,
    /// Velocity-noise std per joint (from the uncertainty bounds).
    pub noise_qd: &'a Vector3<f64>,
    /// Noise factor `k` of the thresholds.
    pub noise_sigmas: f64,
    /// Rate `β` (1/s) of the torque residual's second filter stage.
    pub torque_filter: f64,
    /// Floor of the torque threshold (N m, N m, N).
    pub torque_floor: f64,
    /// The noise term's gain per joint, `k γ_j (sqrt(β dt / 2) + sqrt(γ_j dt / 2))`
    /// ([`noise_gain`]; a per-episode constant the caller computes once).
    pub noise_gain: &'a Vector3<f64>,
    /// Held torque of the step.
    pub tau: &'a Vector3<f64>,
    /// The nominal computed torque `τ0` in it (before accommodation and any
    /// correction): the actuator fit's regressor as if no fault were compensated.
    pub tau0: &'a Vector3<f64>,
    /// Measured position and velocity at the end of the step.
    pub q: &'a Vector3<f64>,
    /// See `q`.
    pub qd: &'a Vector3<f64>,
}

/// The gain of the torque threshold's noise term per joint (see [`BankInput::noise_gain`]):
/// `k γ_j (sqrt(β dt / 2) + sqrt(γ_j dt / 2))` for noise factor `k`, observer gains `γ`,
/// second-stage rate `β` and step `dt`.
pub fn noise_gain(noise_sigmas: f64, gamma: &Vector3<f64>, torque_filter: f64, dt: f64) -> Vector3<f64> {
    let b = torque_filter * dt;
    gamma.map(|g| noise_sigmas * g * ((0.5 * b).sqrt() + (0.5 * g * dt).sqrt()))
}

/// The bank's filters: its nominal velocity observer, the torque-space residual and
/// its healthy bound, the roughness statistic and the category fits' regressors. They
/// run from the first step on, whether the bank is started or not
/// ([`Filters::update`]). Generic over its storage (`f64`: one bank; `F64x4`: four
/// banks in lanes, [`crate::lanes`]), stepped by the one kernel [`Filters::step3`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(crate) struct Filters<S = f64> {
    pub(crate) v_hat: V3<S>,
    pub(crate) eps: V3<S>,
    pub(crate) y: V3<S>,
    pub(crate) eps_prev2: V3<S>,
    pub(crate) rough: V3<S>,
    pub(crate) zeta: V3<S>,
    pub(crate) u_bar: V3<S>,
    pub(crate) u_bar2: V3<S>,
    pub(crate) init: V3<S>,
    pub(crate) bound: V3<S>,
    /// Filtered `[τ_j, 1, τ0_j]` per joint (first stage, then second).
    pub(crate) phi_a1: [[S; 3]; 3],
    /// Filtered `[q'_j, sgn q'_j, cos q_j]` per joint (first stage, then second).
    pub(crate) phi_c1: [[S; 3]; 3],
    /// See `phi_a1`.
    pub(crate) phi_a: [[S; 3]; 3],
    /// See `phi_c1`.
    pub(crate) phi_c: [[S; 3]; 3],
}

/// One episode's constants of the bank's filters as they are configured:
/// [`Sim`](crate::Sim) builds them in one place and keeps the [`FilterConsts`] formed
/// from them, for its scalar bank and for the lanes.
#[derive(Clone, Copy, Debug)]
pub(crate) struct BankConsts {
    /// Physics step (s).
    pub dt: f64,
    /// Observer gains `γ`.
    pub gamma: Vector3<f64>,
    /// Velocity-noise std per joint.
    pub noise_qd: Vector3<f64>,
    /// Noise factor `k`.
    pub noise_sigmas: f64,
    /// Rate `β` of the second filter stage (1/s).
    pub torque_filter: f64,
    /// Floor of the torque threshold.
    pub torque_floor: f64,
    /// The noise term's gain per joint.
    pub noise_gain: Vector3<f64>,
}

/// The filters' per-episode constants as the kernel takes them (products formed once:
/// the same bits as forming them every step).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct FilterConsts<S = f64> {
    pub(crate) gamma: V3<S>,
    /// `γ_j dt`.
    pub(crate) gamma_dt: V3<S>,
    /// `k γ_j` (noise factor times gain).
    pub(crate) sigmas_gamma: V3<S>,
    /// The roughness limit `k sqrt 6 σ_j + floor`.
    pub(crate) limit: V3<S>,
    pub(crate) noise_qd: V3<S>,
    pub(crate) noise_gain: V3<S>,
    /// `β dt`.
    pub(crate) b: S,
    pub(crate) floor: S,
}

impl FilterConsts {
    /// One episode's constants.
    pub(crate) fn new(c: &BankConsts) -> Self {
        let joint = |f: &dyn Fn(usize) -> f64| [f(0), f(1), f(2)];
        Self {
            gamma: c.gamma.into(),
            gamma_dt: joint(&|j| c.gamma[j] * c.dt),
            sigmas_gamma: joint(&|j| c.noise_sigmas * c.gamma[j]),
            limit: joint(&|j| c.noise_sigmas * 6f64.sqrt() * c.noise_qd[j] + ROUGHNESS_FLOOR),
            noise_qd: c.noise_qd.into(),
            noise_gain: c.noise_gain.into(),
            b: c.torque_filter * c.dt,
            floor: c.torque_floor,
        }
    }
}

/// What the filters read of one physics step (in the kernel's arithmetic `R`).
#[derive(Clone, Copy, Debug)]
pub(crate) struct FilterInput<R> {
    /// `M11`, `M12`, `M22`, `M33` of the nominal terms at the measured state.
    pub(crate) m: [R; 4],
    /// Their `θb`, `sin q2` and `cos q2`.
    pub(crate) k: R,
    pub(crate) s2: R,
    pub(crate) c2: R,
    /// Nominal accelerations at the start and the end of the step (held torque).
    pub(crate) a0: V3<R>,
    pub(crate) a1: V3<R>,
    /// Torque-error bound `W` (larger of both ends of the step).
    pub(crate) w: V3<R>,
    /// The coupling bound's entries `[0][0]`, `[0][1]`, `[1][0]`, `[1][1]`, `[2][2]`.
    pub(crate) e: [R; 5],
    /// Held torque and the nominal computed torque in it.
    pub(crate) tau: V3<R>,
    pub(crate) tau0: V3<R>,
    /// `cos q1` and the velocity, measured at the end of the step.
    pub(crate) cos_q1: R,
    pub(crate) qd: V3<R>,
}

/// The isolation bank's state (the filters first: the serialised layout is that of
/// the flat struct it was).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct IsolationBank {
    pub(crate) filters: Filters,
    fit_a: [Rls<2>; 3],
    fit_c: [Rls<3>; 3],
    fit_n: [Rls<2>; 3],
    start: Option<f64>,
    joint_out: [bool; 3],
    decision: Decision,
}

impl IsolationBank {
    /// A bank at rest, its observer at the measured velocity `qd`, its torque
    /// threshold at `floor` until the first step.
    pub fn new(qd: &Vector3<f64>, floor: f64) -> Self {
        Self {
            filters: Filters {
                v_hat: (*qd).into(),
                eps: [0.0; 3],
                y: [0.0; 3],
                eps_prev2: [0.0; 3],
                rough: [0.0; 3],
                zeta: [0.0; 3],
                u_bar: [0.0; 3],
                u_bar2: [0.0; 3],
                init: [1.0; 3],
                bound: [floor; 3],
                phi_a1: [[0.0; 3]; 3],
                phi_c1: [[0.0; 3]; 3],
                phi_a: [[0.0; 3]; 3],
                phi_c: [[0.0; 3]; 3],
            },
            fit_a: [Rls::new(); 3],
            fit_c: [Rls::new(); 3],
            fit_n: [Rls::new(); 3],
            start: None,
            joint_out: [false; 3],
            decision: Decision::default(),
        }
    }

    /// The decision so far.
    pub fn decision(&self) -> &Decision {
        &self.decision
    }

    /// Whether the bank runs (after the first alarm).
    pub fn active(&self) -> bool {
        self.start.is_some()
    }

    /// The torque-space residual `ζ` (N m, N m, N).
    pub fn torque_residual(&self) -> Vector3<f64> {
        self.filters.zeta.into()
    }

    /// The healthy bound of each row of `ζ` (N m, N m, N): while the plant is inside
    /// the uncertainty box and fault-free, `|ζ_j|` stays below it (the torque-space
    /// detection threshold).
    pub fn torque_threshold(&self) -> Vector3<f64> {
        self.filters.bound.into()
    }

    /// Joints whose single-joint hypothesis has been excluded.
    pub fn excluded_joints(&self) -> [bool; 3] {
        self.joint_out
    }

    /// Start isolating (at the first alarm, time `t`).
    pub fn start(&mut self, t: f64) {
        if self.start.is_none() {
            self.start = Some(t);
        }
    }

    /// One physics step. `e`: the coupling bound `|E|` at the step's terms
    /// ([`ModelBound::coupling_bound`](crate::threshold::ModelBound::coupling_bound) of `inp.terms`); `kinematic_alarm[j]`: the
    /// kinematic residual of joint `j` is above its threshold now.
    pub fn update(&mut self, inp: &BankInput<'_>, e: &[[f64; 3]; 3], kinematic_alarm: [bool; 3]) {
        self.filters.update(inp, e);
        self.update_tests(inp, e, kinematic_alarm);
    }

    /// The part of [`IsolationBank::update`] after the filters: the joint exclusion
    /// tests, the category fits and the decision, once started.
    pub(crate) fn update_tests(&mut self, inp: &BankInput<'_>, e: &[[f64; 3]; 3], kinematic_alarm: [bool; 3]) {
        let dt = inp.dt;
        let Some(t0) = self.start else { return };
        let forget = 1.0 - dt / FIT_MEMORY;
        let (z, hb) = (self.filters.zeta, self.filters.bound);
        // What uncertainty alone can put into row k.
        let base = |k: usize| hb[k];
        // Largest fault torque on joint j consistent with row j.
        let fault_on = |j: usize| {
            let g = 1.0 - e[j][j];
            if g <= 0.0 {
                f64::INFINITY
            } else {
                (z[j].abs() + base(j)) / g
            }
        };
        for j in 0..3 {
            if self.joint_out[j] {
                continue;
            }
            let fj = fault_on(j);
            if (0..3).any(|k| k != j && z[k].abs() > base(k) + e[k][j] * fj) {
                self.joint_out[j] = true;
            }
        }

        // Category fits on every joint still in play, fed once the filters have
        // forgotten the fault-free past (the regressors do not know the onset).
        let since = inp.t - t0;
        let settled = since >= FIT_DELAY + SETTLE_TIME;
        for j in 0..3 {
            if self.joint_out[j] || since < FIT_DELAY {
                continue;
            }
            let y = z[j];
            let [tau, one, tau0] = self.filters.phi_a[j];
            self.fit_a[j].update(&SVector::from([tau, one]), y, forget);
            self.fit_c[j].update(&SVector::from(self.filters.phi_c[j]), y, forget);
            self.fit_n[j].update(&SVector::from([tau0, one]), y, forget);
        }
        let rough = [0, 1, 2].map(|j| self.filters.rough[j] > ROUGHNESS_FRACTION);
        self.decide(inp.t, settled, kinematic_alarm, rough);
    }

    /// The model comparison on joint `j` (see [`COMPARE_RATIO`]): the category whose fit
    /// explains `ζ_j` clearly better than the other's, if one does. The actuator fit
    /// regresses on the held torque, which under accommodation carries the fault
    /// estimate (and so a component fault's torque too); it is named only if the fit on
    /// the nominal torque `τ0` (no compensation in it) also beats the component fit.
    /// The component fit must beat that nominal fit.
    fn compare(&self, j: usize) -> Option<FaultClass> {
        let (sa, sc, sn) = (self.fit_a[j].ssr(), self.fit_c[j].ssr(), self.fit_n[j].ssr());
        let r2 = COMPARE_RATIO * COMPARE_RATIO;
        let actuator = sa < r2 * sc && sn < sc;
        let component = sc < r2 * sn;
        match (actuator, component) {
            (true, false) => Some(FaultClass::Actuator),
            (false, true) => Some(FaultClass::Component),
            _ => None,
        }
    }

    fn decide(&mut self, t: f64, settled: bool, kinematic_alarm: [bool; 3], rough: [bool; 3]) {
        // Sensor evidence: a kinematic crossing (position sensor) on exactly one joint
        // settles it (a later crossing on another single joint moves it). A rough velocity residual (velocity sensor) on one joint
        // decides it too, unless the torque fits name a dynamic class on that joint: a
        // fault of the dynamics under accommodation can make the velocity chatter, while
        // a noisy velocity reading leaves neither fit clearly better.
        let kin: Vec3Mask = kinematic_alarm.into();
        let rough: Vec3Mask = rough.into();
        let d = self.decision;
        let dynamic_on = |j: usize| settled && !self.joint_out[j] && self.compare(j).is_some();
        let sensor = if let Some(j) = kin.single() {
            Some((j, true))
        } else if d.category == Some(FaultClass::Sensor) && d.position_sensor {
            return;
        } else {
            let velocity = if kin.count() == 0 { rough.single() } else { None };
            velocity
                .or(if d.category == Some(FaultClass::Sensor) { d.joint } else { None })
                .filter(|&j| !dynamic_on(j))
                .map(|j| (j, false))
        };
        let d = &mut self.decision;
        if let Some((j, position)) = sensor {
            if d.category != Some(FaultClass::Sensor) || d.joint != Some(j) {
                if d.joint != Some(j) {
                    d.joint_time = Some(t);
                }
                d.joint = Some(j);
                d.category = Some(FaultClass::Sensor);
                d.category_time = Some(t);
            }
            d.position_sensor |= position;
            return;
        }
        let left: Vec3Mask = [!self.joint_out[0], !self.joint_out[1], !self.joint_out[2]].into();
        if left.count() == 0 {
            // Every single-joint hypothesis is refuted (also one isolated earlier, when a
            // second joint's row later shows a torque it cannot explain): several faults.
            // Undecided, for good.
            *d = Decision::default();
            return;
        }
        if d.joint.is_none() {
            if let Some(j) = left.single() {
                d.joint = Some(j);
                d.joint_time = Some(t);
            }
        }
        let Some(j) = d.joint else { return };
        // The category is the one the model comparison picks; while neither fit is
        // clearly better (a time-varying profile, several faults, a fault structure both
        // fit alike) the answer is undecided, and it goes back to undecided rather than
        // keep a class the data stop supporting.
        let now = if settled { self.compare(j) } else { None };
        let d = &mut self.decision;
        if now != d.category {
            d.category = now;
            d.category_time = now.map(|_| t);
        }
    }
}

impl Filters {
    /// One physics step of the filters (`e`: as [`IsolationBank::update`]), their
    /// constants formed from `inp`.
    pub(crate) fn update(&mut self, inp: &BankInput<'_>, e: &[[f64; 3]; 3]) {
        let c = FilterConsts::new(&BankConsts {
            dt: inp.dt,
            gamma: *inp.gamma,
            noise_qd: *inp.noise_qd,
            noise_sigmas: inp.noise_sigmas,
            torque_filter: inp.torque_filter,
            torque_floor: inp.torque_floor,
            noise_gain: *inp.noise_gain,
        });
        self.update_with(&c, inp, e);
    }

    /// [`Filters::update`] with the episode's constants `c` formed once by the caller
    /// (they must be those of `inp`: [`Sim`](crate::Sim) keeps them).
    #[inline]
    pub(crate) fn update_with(&mut self, c: &FilterConsts, inp: &BankInput<'_>, e: &[[f64; 3]; 3]) {
        let t = inp.terms;
        let input = FilterInput {
            m: [t.m11, t.m12, t.m22, t.m33],
            k: t.k,
            s2: t.s2,
            // cos q2 at the measured state is in the terms already (the same bits).
            c2: t.c2,
            a0: (*inp.a0).into(),
            a1: (*inp.a1).into(),
            w: (*inp.w).into(),
            e: [e[0][0], e[0][1], e[1][0], e[1][1], e[2][2]],
            tau: (*inp.tau).into(),
            tau0: (*inp.tau0).into(),
            cos_q1: math::cos(inp.q[0]),
            qd: (*inp.qd).into(),
        };
        self.step3(inp.dt, c, &input);
    }
}

impl<S: Copy> Filters<S> {
    /// One physics step of the filters: the one source for one bank (`S = R = f64`) and
    /// for four in lanes (`S = F64x4` in memory, `R` a lane type; each field loaded once
    /// and stored once: sixty lane values do not fit in registers).
    #[inline(always)]
    pub(crate) fn step3<R: Real>(&mut self, dt: f64, c: &FilterConsts<S>, s: &FilterInput<R>)
    where
        S: Store<R>,
    {
        let [m11, m12, m22, m33] = s.m;
        let qd = s.qd;
        let (zero, one) = (R::splat(0.0), R::splat(1.0));
        let eps_prev = [self.eps[0].get(), self.eps[1].get(), self.eps[2].get()];
        // Nominal, never-adapting velocity observer (trapezoid, as the detector).
        // ζ = γ M ε + y with y' = -γ y - γ Ṁ ε is the unit-gain first-order filter of
        // M (a_n - a_t), exactly, also while M changes with q2. Ṁ ε (Terms::mdot_mul):
        let r = -s.k * s.s2 * qd[1];
        let mdot_eps = [r * (eps_prev[0] * 2.0 + eps_prev[1]), r * eps_prev[0], zero];
        let mut y = [zero; 3];
        for j in 0..3 {
            let y0 = self.y[j].get();
            y[j] = y0 - c.gamma_dt[j].get() * (y0 + mdot_eps[j]);
            self.y[j].set(y[j]);
        }
        let mut eps = [zero; 3];
        for j in 0..3 {
            let v_hat = self.v_hat[j].get() + ((s.a0[j] + s.a1[j]) * 0.5 - c.gamma[j].get() * eps_prev[j]) * dt;
            self.v_hat[j].set(v_hat);
            eps[j] = v_hat - qd[j];
            self.eps[j].set(eps[j]);
        }
        // Roughness of the velocity residual: its second difference is dt times the
        // change of the acceleration error (small but at switching instants) plus the
        // second difference of the velocity noise. A velocity-sensor noise fault makes
        // it large at most steps; no fault of the dynamics can.
        let kr = dt / ROUGHNESS_WINDOW;
        for j in 0..3 {
            let d2 = (eps[j] - eps_prev[j] * 2.0 + self.eps_prev2[j].get()).abs();
            let hit = d2.select_gt(c.limit[j].get(), one, zero);
            let rough = self.rough[j].get();
            self.rough[j].set(rough + (hit - rough) * kr);
            self.eps_prev2[j].set(eps_prev[j]);
        }
        // γ ∘ (M ε) + y, and the noise std of each row of M ε.
        let me = [m11 * eps[0] + m12 * eps[1], m12 * eps[0] + m22 * eps[1], m33 * eps[2]];
        // The second filter stage (rate β) passes slow fault torques and cuts the white
        // velocity noise that ζ carries as -γ M n; its noise term is k times the std of
        // what remains, plus a small floor for the discretisation.
        let b = c.b.get();
        let sv = [c.noise_qd[0].get(), c.noise_qd[1].get(), c.noise_qd[2].get()];
        let rows = [hypot(m11 * sv[0], m12 * sv[1]), hypot(m12 * sv[0], m22 * sv[1]), m33 * sv[2]];
        let cos_q = [s.cos_q1, s.c2, one];
        let e = s.e;
        let coupling = [[e[0], e[1], zero], [e[2], e[3], zero], [zero, zero, e[4]]];
        let (w, floor) = (s.w, c.floor.get());
        for j in 0..3 {
            let k = c.gamma_dt[j].get();
            let zeta_raw = me[j] * c.gamma[j].get() + y[j];
            let zeta = self.zeta[j].get();
            self.zeta[j].set(zeta + b * (zeta_raw - zeta));
            // Healthy bound of row j: |(I + E) w|_j <= W_j + Σ_l |E_jl| W_l, filtered like ζ.
            // `min` with the cap first also maps a NaN (0 * inf for an absurd plant) to
            // the cap (`math::min` keeps its first operand unless the second is smaller).
            let sum = coupling[j][0] * w[0] + coupling[j][1] * w[1] + coupling[j][2] * w[2];
            let u = R::splat(BOUND_CAP).min(w[j] + sum);
            let u_bar = self.u_bar[j].get();
            let u_bar = u_bar + k * (u - u_bar);
            self.u_bar[j].set(u_bar);
            let u_bar2 = self.u_bar2[j].get();
            let u_bar2 = u_bar2 + b * (u_bar - u_bar2);
            self.u_bar2[j].set(u_bar2);
            let noise = c.noise_gain[j].get() * rows[j];
            // The observer starts at the first (noisy) velocity measurement: that
            // initial error decays at rate γ (the `rho` term of the torque residual).
            let init_state = self.init[j].get() * (one - k);
            self.init[j].set(init_state);
            let init = c.sigmas_gamma[j].get() * rows[j] * init_state;
            self.bound[j].set(u_bar2 + noise + init + floor);
            let pa = [s.tau[j], one, s.tau0[j]];
            let pc = [qd[j], smooth_sign(qd[j]), cos_q[j]];
            for i in 0..3 {
                let p1 = self.phi_a1[j][i].get();
                let p1 = p1 + k * (pa[i] - p1);
                self.phi_a1[j][i].set(p1);
                let p = self.phi_a[j][i].get();
                self.phi_a[j][i].set(p + b * (p1 - p));
                let p1 = self.phi_c1[j][i].get();
                let p1 = p1 + k * (pc[i] - p1);
                self.phi_c1[j][i].set(p1);
                let p = self.phi_c[j][i].get();
                self.phi_c[j][i].set(p + b * (p1 - p));
            }
        }
    }
}

/// A per-joint boolean mask with the two questions the bank asks of it.
struct Vec3Mask([bool; 3]);

impl From<[bool; 3]> for Vec3Mask {
    fn from(m: [bool; 3]) -> Self {
        Self(m)
    }
}

impl Vec3Mask {
    fn count(&self) -> usize {
        self.0.iter().filter(|&&b| b).count()
    }
    fn single(&self) -> Option<usize> {
        if self.count() == 1 {
            self.0.iter().position(|&b| b)
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Rls;
    use nalgebra::SVector;

    /// The fit recovers exact parameters from noise-free data, also from correlated
    /// regressors (the component fit's `q'` and `sgn q'` while the speed keeps its sign).
    #[test]
    fn rls_recovers_parameters() {
        let truth = [0.7, -1.3, 0.25];
        let mut fit = Rls::<3>::new();
        for i in 0..5000 {
            let t = i as f64 * 1e-3;
            let v = 0.5 + 0.3 * (2.0 * t).sin();
            let phi = [v, super::smooth_sign(v), (0.8 * t).cos()];
            let y: f64 = truth.iter().zip(&phi).map(|(a, b)| a * b).sum();
            fit.update(&SVector::from(phi), y, 1.0 - 1e-3 / 3.0);
        }
        let theta = fit.solve().unwrap();
        for (a, b) in theta.iter().zip(&truth) {
            assert!((a - b).abs() < 1e-4, "{theta:?} vs {truth:?}");
        }
        let mut two = Rls::<2>::new();
        for i in 0..3000 {
            let phi = [(i as f64 * 0.01).sin() * 10.0, 1.0];
            two.update(&SVector::from(phi), 2.0 * phi[0] - 0.5, 1.0 - 1e-3 / 3.0);
        }
        let theta = two.solve().unwrap();
        assert!((theta[0] - 2.0).abs() < 1e-6 && (theta[1] + 0.5).abs() < 1e-6, "{theta:?}");
    }

    /// The residual sum of squares from the normal equations is the weighted sum of the
    /// squared residuals at the fitted parameters, computed directly.
    #[test]
    fn rls_residual_sum_of_squares_matches_the_direct_sum() {
        let forget = 1.0 - 1e-3 / 3.0;
        let mut fit = Rls::<2>::new();
        let data: Vec<([f64; 2], f64)> = (0..4000)
            .map(|i| {
                let t = i as f64 * 1e-3;
                let phi = [(3.0 * t).sin() * 5.0, 1.0];
                (phi, 1.5 * phi[0] + 0.3 + 0.2 * (17.0 * t).cos())
            })
            .collect();
        for (phi, y) in &data {
            fit.update(&SVector::from(*phi), *y, forget);
        }
        let theta = fit.solve().unwrap();
        let n = data.len();
        let direct: f64 = data
            .iter()
            .enumerate()
            .map(|(i, (phi, y))| {
                let r = y - theta[0] * phi[0] - theta[1] * phi[1];
                forget.powi((n - 1 - i) as i32) * r * r
            })
            .sum();
        assert!(direct > 1.0, "the data leave a residual: {direct}");
        assert!((fit.ssr() - direct).abs() < 1e-6 * direct, "{} vs {direct}", fit.ssr());
    }
}

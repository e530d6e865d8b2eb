//! Detection thresholds: the fixed one, the adaptive one of Zhang, Parisini &
//! Polycarpou (IEEE TAC 2002) built on a bound `eta_bar` that is valid over the whole
//! uncertainty box, and the kinematic (position/velocity) residual that sees sensor
//! faults. The derivation is in `docs/theory.md`; the short version:
//!
//! * **Velocity residual.** With the nominal acceleration `a_n = M_n⁻¹ (tau - V_n - G_n)`
//!   and the true one `a_t`, the dynamics being linear in the base parameters
//!   `θ = [θa, θb, θc, θd]` give `M_t (a_n - a_t) = Y(q, q', a_n) (θ_t - θ_n) + f + d`
//!   (unmodelled friction `f`, disturbance `d`). So
//!   `|eta_j| <= Σ_k max_box |M_t⁻¹|_jk (Σ_i |Y_ki| Δθ_i + f̄_k + d̄_k)`, where every
//!   `θ_i` and `det M_t = l1² l2² P(m) + θb² sin² q2` are monotone in the physical
//!   parameters, so their extremes over the box sit at its corners.
//! * **Kinematic residual.** The position estimate integrates the measured velocity,
//!   `q̂ ← q̂ + dt (q'_k + q'_{k+1}) / 2 - dt² (a_{k+1} - a_k) / 12 + L dt (q_m - q̂)`
//!   (trapezoid with its Euler-Maclaurin end correction from the model acceleration),
//!   residual `r = q_m - q̂`. Healthy sensors keep `|r|` below a
//!   filtered bound on the integration error plus a noise term; a position bias, drift
//!   or stuck reading breaks the position/velocity consistency and crosses it.
//! * **Noise.** Measurement noise makes both promises probabilistic: each threshold adds
//!   `k σ` with `σ` the stationary standard deviation of the residual under white
//!   noise; the design false-alarm probability per test is `erfc(k / √2)`
//!   (2.0e-9 for the default `k = 6`: over the 45 000 tests of a 5 s episode, three
//!   residual families on three joints at 1 ms, a union bound of 9e-5 per episode).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{in_range, positive_at_most, Error, Result, MAX_SETTING};
use crate::math::{max, min, Real, V3};
use crate::plant::{ArmParams, Terms};
use crate::scenario::UncertaintyBounds;

/// Which threshold raises the kernel's alarm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ThresholdKind {
    /// A constant per-joint threshold on `|e0_j|` (the kinematic residual still uses
    /// its own adaptive threshold).
    Fixed,
    /// The adaptive threshold (docs/theory.md section 2).
    Adaptive,
}

impl ThresholdKind {
    /// Parse `"fixed"` or `"adaptive"`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "fixed" => Ok(Self::Fixed),
            "adaptive" => Ok(Self::Adaptive),
            _ => Err(Error::Unknown { what: "threshold", given: name.into(), expected: "adaptive, fixed".into() }),
        }
    }
}

/// Detection thresholds. `Default`: fixed 0.02 rad/s; adaptive with rho = 0.05,
/// safety factor 1 (the bound as derived), noise factor 6, floor 0.005 rad/s;
/// kinematic observer gain 5 /s and floor 2e-5 rad;
/// torque residual second stage 50 /s, floor 0.05 N m.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ThresholdConfig {
    /// Which threshold raises the kernel's alarm on the velocity residual.
    pub kind: ThresholdKind,
    /// Fixed threshold per joint (rad/s, rad/s, m/s).
    pub fixed: Vector3<f64>,
    /// Initial value `rho` of the adaptive threshold (bound on the initial residual).
    pub rho: f64,
    /// Factor on the modelling-uncertainty part of the adaptive thresholds. Default 1;
    /// below 1 the no-false-alarm guarantee is given up.
    pub safety: f64,
    /// Multiple `k` of the residuals' noise standard deviation added to the thresholds
    /// (design false-alarm probability per test `erfc(k / √2)`). Default 6: a union
    /// bound of 9e-5 per 5 s episode over its 45 000 tests (k = 5 would give 2.6 %).
    pub noise_sigmas: f64,
    /// Constant floor of the velocity threshold (rad/s): covers the observer's
    /// trapezoidal integration error. Default 0.005.
    pub floor: f64,
    /// Gain `L` (1/s) of the kinematic observer. Default 5.
    pub kinematic_gain: f64,
    /// Constant floor of the kinematic threshold (rad, m). Default 2e-5.
    pub kinematic_floor: f64,
    /// Rate `β` (1/s) of the second low-pass stage of the torque residual. Default 50.
    pub torque_filter: f64,
    /// Constant floor of the torque threshold (N m, N m, N). Default 0.05.
    pub torque_floor: f64,
}

impl Default for ThresholdConfig {
    fn default() -> Self {
        Self {
            kind: ThresholdKind::Adaptive,
            fixed: Vector3::repeat(0.02),
            rho: 0.05,
            safety: 1.0,
            noise_sigmas: 6.0,
            floor: 0.005,
            kinematic_gain: 5.0,
            kinematic_floor: 2e-5,
            torque_filter: 50.0,
            torque_floor: 0.05,
        }
    }
}

impl ThresholdConfig {
    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        for j in 0..3 {
            positive_at_most(&format!("fixed_threshold[{j}]"), self.fixed[j], MAX_SETTING)?;
        }
        in_range("threshold_rho", self.rho, 0.0, MAX_SETTING)?;
        in_range("threshold_safety", self.safety, 0.0, MAX_SETTING)?;
        in_range("threshold_noise_sigmas", self.noise_sigmas, 0.0, MAX_SETTING)?;
        in_range("threshold_floor", self.floor, 0.0, MAX_SETTING)?;
        // A rate below MIN_RATE makes the stationary noise terms 0/0 (the filter's
        // pole rounds to 1) and the threshold NaN: the residual would never alarm.
        in_range("kinematic_gain", self.kinematic_gain, MIN_RATE, MAX_SETTING)?;
        in_range("kinematic_floor", self.kinematic_floor, 0.0, MAX_SETTING)?;
        in_range("torque_filter", self.torque_filter, MIN_RATE, MAX_SETTING)?;
        in_range("torque_floor", self.torque_floor, 0.0, MAX_SETTING)
    }
}

/// The smallest accepted rate (1/s) of the kinematic observer and the torque filter: a
/// time constant of 100 s, far slower than any useful residual; much smaller rates
/// make the filters' stationary noise variance `1 - a^2` round to 0.
pub const MIN_RATE: f64 = 0.01;

/// The base (regressor) parameters `θ = [θa, θb, θc, θd]` of an arm:
/// `θa = l1² (m1/3 + m2 + m3)`, `θb = l1 l2 (m2/2 + m3)`, `θc = l2² (m2/3 + m3)`,
/// `θd = m3`, so that `M11 = θa + 2 θb cos q2 + θc`, `M12 = θc + θb cos q2`,
/// `M22 = θc`, `M33 = θd`, `h = θb sin q2`, `G3 = -θd g`.
pub fn base_params(p: &ArmParams) -> [f64; 4] {
    [
        p.l1 * p.l1 * (p.m1 / 3.0 + p.m2 + p.m3),
        p.l1 * p.l2 * (p.m2 / 2.0 + p.m3),
        p.l2 * p.l2 * (p.m2 / 3.0 + p.m3),
        p.m3,
    ]
}

/// `det` of the revolute block at `cos q2 = ±1` divided by nothing: `θa θc - θb² =
/// l1² l2² (m1 m2/9 + m1 m3/3 + m2²/12 + m2 m3/3)`, increasing in every parameter.
fn det_floor(p: &ArmParams) -> f64 {
    let (m1, m2, m3) = (p.m1, p.m2, p.m3);
    p.l1 * p.l1 * p.l2 * p.l2 * (m1 * m2 / 9.0 + m1 * m3 / 3.0 + m2 * m2 / 12.0 + m2 * m3 / 3.0)
}

/// The corners of the parameter box `[lo, hi]` of the true plant around a nominal
/// model, as described by `bounds`.
pub fn plant_box(model: &ArmParams, b: &UncertaintyBounds) -> (ArmParams, ArmParams) {
    let (mr, lr) = (b.mass_rel, b.length_rel);
    let mut lo = *model;
    let mut hi = *model;
    lo.m1 *= 1.0 - mr;
    hi.m1 *= 1.0 + mr;
    lo.m2 *= 1.0 - mr;
    hi.m2 *= 1.0 + mr;
    lo.m3 = model.m3 * (1.0 - mr) + b.payload[0];
    hi.m3 = model.m3 * (1.0 + mr) + b.payload[1];
    lo.l1 *= 1.0 - lr;
    hi.l1 *= 1.0 + lr;
    lo.l2 *= 1.0 - lr;
    hi.l2 *= 1.0 + lr;
    (lo, hi)
}

/// A bound on the acceleration error `eta = a_n - a_t` (and on the torque error
/// behind it) that holds for every true plant in the uncertainty box. Its per-episode
/// constants are generic over the arithmetic ([`Real`]: `f64` for one sub-env,
/// `ModelBound<F64x4>` for four in lanes), and so is every bound computed from them: one
/// source for the scalar step and the lanes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ModelBound<R = f64> {
    pub(crate) dtheta: [R; 4],
    pub(crate) grad: [[R; 5]; 4],
    pub(crate) dp_lo: [R; 5],
    pub(crate) dp_hi: [R; 5],
    pub(crate) rem: [R; 4],
    pub(crate) theta_lo: [R; 4],
    pub(crate) theta_hi: [R; 4],
    pub(crate) det0_lo: R,
    pub(crate) viscous: V3<R>,
    pub(crate) coulomb: V3<R>,
    pub(crate) disturbance: V3<R>,
    pub(crate) g: R,
}

impl<R: Real> ModelBound<R> {
    /// [`ModelBound::linear_bound`] for `y = (y0, y1, y2, 0)` (every call of the
    /// kernel: `θd = m3` enters through the prismatic joint only), using the zeros of
    /// `∂θ/∂p`: `θa` does not depend on `l2`, `θb` and `θc` not on `m1`, `θc` not on `l1`.
    #[inline(always)]
    pub(crate) fn linear_bound3(&self, y0: R, y1: R, y2: R) -> R {
        let g = &self.grad;
        let c = [
            y0 * g[0][0],
            y0 * g[0][1] + y1 * g[1][1] + y2 * g[2][1],
            y0 * g[0][2] + y1 * g[1][2] + y2 * g[2][2],
            y0 * g[0][3] + y1 * g[1][3],
            y1 * g[1][4] + y2 * g[2][4],
        ];
        let mut hi = R::splat(0.0);
        let mut lo = R::splat(0.0);
        for ((&ck, &dl), &dh) in c.iter().zip(&self.dp_lo).zip(&self.dp_hi) {
            let (a, b) = (ck * dl, ck * dh);
            hi = hi + a.max(b);
            lo = lo + a.min(b);
        }
        let (a0, a1, a2) = (y0.abs(), y1.abs(), y2.abs());
        let rem = a0 * self.rem[0] + a1 * self.rem[1] + a2 * self.rem[2];
        let elem = a0 * self.dtheta[0] + a1 * self.dtheta[1] + a2 * self.dtheta[2];
        // `elem` first: where the linearised bound is NaN (`inf * 0` of an overflowed
        // state) the element-wise one comes out, as with `f64::min` ([`min`]).
        elem.min(hi.max(-lo) + rem)
    }

    /// [`ModelBound::torque_bound`]: `(W, a_n)`.
    #[inline(always)]
    pub(crate) fn torque_bound3(&self, t: &Terms<R>, tau: &V3<R>, qd: &V3<R>) -> (V3<R>, V3<R>) {
        let bias = t.bias3();
        let a = t.solve3(&[tau[0] - bias[0], tau[1] - bias[1], tau[2] - bias[2]]);
        let (s, c) = (t.s2, t.c2);
        let yb1 = c * 2.0 * a[0] + c * a[1] - s * (qd[0] * 2.0 * qd[1] + qd[1] * qd[1]);
        let yb2 = c * a[0] + s * qd[0] * qd[0];
        let (u0, u1, u2) = (self.unmodelled(qd, 0), self.unmodelled(qd, 1), self.unmodelled(qd, 2));
        let sum = a[0] + a[1];
        let w = [
            self.linear_bound3(a[0], yb1, sum) + u0,
            self.linear_bound3(R::splat(0.0), yb2, sum) + u1,
            (a[2] - self.g).abs() * self.dtheta[3] + u2,
        ];
        (w, a)
    }

    /// The friction and disturbance bound of joint `j` at speed `qd[j]`.
    #[inline(always)]
    fn unmodelled(&self, qd: &V3<R>, j: usize) -> R {
        self.viscous[j] * qd[j].abs() + self.coulomb[j] + self.disturbance[j]
    }

    /// `1 / (det0_lo + θb,lo² sin² q2)`: the floor of `1 / det M_t` over the box at `q2`
    /// (given by its sine), which [`ModelBound::inverse_bound`] and
    /// [`ModelBound::coupling_bound`] both take.
    #[inline(always)]
    pub(crate) fn inv_det_floor(&self, s: R) -> R {
        let tl1 = self.theta_lo[1];
        R::splat(1.0).div(self.det0_lo + tl1 * tl1 * s * s)
    }

    /// [`ModelBound::inverse_bound`] given [`ModelBound::inv_det_floor`] at `q2` and `cos q2`.
    #[inline(always)]
    pub(crate) fn inverse_bound3(&self, inv_det: R, c: R) -> [R; 4] {
        let (tl, th) = (&self.theta_lo, &self.theta_hi);
        let (bl, bh) = (tl[1] * c, th[1] * c);
        let (bc_lo, bc_hi) = (bl.min(bh), bl.max(bh));
        let n11 = th[2] * inv_det;
        let n12 = (th[2] + bc_hi).abs().max((tl[2] + bc_lo).abs()) * inv_det;
        let n22 = (th[0] + th[2] + bc_hi * 2.0) * inv_det;
        [n11, n12, n22, R::splat(1.0).div(tl[3])]
    }

    /// [`ModelBound::eta_from_torque`] given [`ModelBound::inv_det_floor`] at `q2` and `cos q2`.
    #[inline(always)]
    pub(crate) fn eta_from_torque3(&self, inv_det: R, c: R, w: &V3<R>) -> V3<R> {
        let [n11, n12, n22, n33] = self.inverse_bound3(inv_det, c);
        [n11 * w[0] + n12 * w[1], n12 * w[0] + n22 * w[1], n33 * w[2]]
    }

    /// [`ModelBound::coupling_bound`] given [`ModelBound::inv_det_floor`] at the terms'
    /// `q2`: entries `[0][0]`, `[0][1]`, `[1][0]`, `[1][1]` and `[2][2]` (the others are
    /// zero).
    #[inline(always)]
    pub(crate) fn coupling_bound3(&self, inv_det: R, t: &Terms<R>) -> [R; 5] {
        let d = &self.dtheta;
        let c = t.c2;
        let (m11, m12, m22) = (t.m11, t.m12, t.m22);
        let d11 = d[0] + c.abs() * 2.0 * d[1] + d[2];
        let d12 = c.abs() * d[1] + d[2];
        let second = d11 * d[2] + d12 * d12;
        let e00 = self.linear_bound3(-m22, c * (m12 - m22 * 2.0), m12 - m22) + second;
        let e01 = self.linear_bound3(m12, c * (m12 * 2.0 - m11), m12 - m11);
        let e10 = self.linear_bound3(R::splat(0.0), -c * m22, m12 - m22);
        let e11 = self.linear_bound3(R::splat(0.0), c * m12, m12 - m11) + second;
        [e00 * inv_det, e01 * inv_det, e10 * inv_det, e11 * inv_det, d[3].div(self.theta_lo[3])]
    }
}

impl ModelBound {
    /// The bound for the nominal `model` and the uncertainty `bounds`.
    pub fn new(model: &ArmParams, bounds: &UncertaintyBounds) -> Self {
        let (lo, hi) = plant_box(model, bounds);
        let (tn, tlo, thi) = (base_params(model), base_params(&lo), base_params(&hi));
        let mut dtheta = [0.0; 4];
        for i in 0..4 {
            dtheta[i] = (thi[i] - tn[i]).max(tn[i] - tlo[i]).max(0.0);
        }
        // Linearisation in the physical parameters p = (m1, m2, m3, l1, l2): each θ_i is
        // a polynomial with non-negative coefficients, so its Taylor remainder beyond the
        // linear term is bounded by its value at the largest |Δp| (docs/theory.md).
        let n = model;
        let grad = [
            [n.l1 * n.l1 / 3.0, n.l1 * n.l1, n.l1 * n.l1, 2.0 * n.l1 * (n.m1 / 3.0 + n.m2 + n.m3), 0.0],
            [0.0, n.l1 * n.l2 / 2.0, n.l1 * n.l2, n.l2 * (n.m2 / 2.0 + n.m3), n.l1 * (n.m2 / 2.0 + n.m3)],
            [0.0, n.l2 * n.l2 / 3.0, n.l2 * n.l2, 0.0, 2.0 * n.l2 * (n.m2 / 3.0 + n.m3)],
            [0.0, 0.0, 1.0, 0.0, 0.0],
        ];
        let pv = |a: &ArmParams| [a.m1, a.m2, a.m3, a.l1, a.l2];
        let (pn, pl, ph) = (pv(n), pv(&lo), pv(&hi));
        let dp_lo = [0, 1, 2, 3, 4].map(|k| pl[k] - pn[k]);
        let dp_hi = [0, 1, 2, 3, 4].map(|k| ph[k] - pn[k]);
        let mut far = *n;
        far.m1 += dp_lo[0].abs().max(dp_hi[0].abs());
        far.m2 += dp_lo[1].abs().max(dp_hi[1].abs());
        far.m3 += dp_lo[2].abs().max(dp_hi[2].abs());
        far.l1 += dp_lo[3].abs().max(dp_hi[3].abs());
        far.l2 += dp_lo[4].abs().max(dp_hi[4].abs());
        let (pf, tf) = (pv(&far), base_params(&far));
        let mut rem = [0.0; 4];
        #[allow(clippy::needless_range_loop)]
        for i in 0..4 {
            let lin: f64 = (0..5).map(|k| grad[i][k] * (pf[k] - pn[k])).sum();
            rem[i] = (tf[i] - tn[i] - lin).max(0.0);
        }
        Self {
            dtheta,
            grad,
            dp_lo,
            dp_hi,
            rem,
            theta_lo: tlo,
            theta_hi: thi,
            det0_lo: det_floor(&lo),
            viscous: bounds.viscous.into(),
            coulomb: bounds.coulomb.into(),
            disturbance: bounds.disturbance.into(),
            g: model.g,
        }
    }

    /// `max |y · Δθ|` over the box: the smaller of the element-wise bound
    /// `Σ |y_i| Δθ_i` and the linearised one `max_Δp |Σ_k (Σ_i y_i ∂θ_i/∂p_k) Δp_k| +
    /// Σ |y_i| R_i`, which keeps the cancellations between parameters shared by several
    /// `θ_i` (every `θ_i` grows with `m3`, three with the lengths).
    #[inline]
    #[allow(clippy::needless_range_loop)]
    pub fn linear_bound(&self, y: &[f64; 4]) -> f64 {
        let mut hi = 0.0;
        let mut lo = 0.0;
        for k in 0..5 {
            let c = y[0] * self.grad[0][k] + y[1] * self.grad[1][k] + y[2] * self.grad[2][k] + y[3] * self.grad[3][k];
            let (a, b) = (c * self.dp_lo[k], c * self.dp_hi[k]);
            hi += max(a, b);
            lo += min(a, b);
        }
        let mut rem = 0.0;
        let mut elem = 0.0;
        for i in 0..4 {
            rem += y[i].abs() * self.rem[i];
            elem += y[i].abs() * self.dtheta[i];
        }
        min(elem, max(hi, -lo) + rem)
    }

    /// Bound `W` on the torque error `|Y(q, q', a_n) Δθ + f + d|` per joint, and the
    /// nominal acceleration `a_n`, at the (measured) state of `terms` with torque `tau`.
    #[inline]
    pub fn torque_bound(&self, t: &Terms, tau: &Vector3<f64>, qd: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let (w, a) = self.torque_bound3(t, &(*tau).into(), &(*qd).into());
        (w.into(), a.into())
    }

    /// Element-wise bounds `(n11, n12, n22, n33)` of `|M_t⁻¹|` over the box at `q2`
    /// (given by its sine and cosine).
    #[inline]
    pub fn inverse_bound(&self, s: f64, c: f64) -> [f64; 4] {
        self.inverse_bound3(self.inv_det_floor(s), c)
    }

    /// Element-wise bounds of `|E|`, `E = (M_n - M_t) M_t⁻¹`, over the box at the
    /// nominal terms `t`. Written as `E det M_t = (M_n - M_t) adj M_t`, each entry is
    /// linear in `Δθ = θ_t - θ_n` with nominal coefficients (plus, on the diagonal, a
    /// second-order remainder), which keeps the cancellations an element-wise
    /// `|ΔM| |M_t⁻¹|` bound loses.
    #[inline]
    pub fn coupling_bound(&self, t: &Terms) -> [[f64; 3]; 3] {
        coupling_matrix(self.coupling_bound3(self.inv_det_floor(t.s2), t))
    }

    /// The bound `eta_bar` on `|a_n - a_t|` per joint at the state of `terms`.
    #[inline]
    pub fn eta_bar(&self, t: &Terms, tau: &Vector3<f64>, qd: &Vector3<f64>) -> Vector3<f64> {
        let (w, _) = self.torque_bound(t, tau, qd);
        self.eta_from_torque(&w, t)
    }

    /// `eta_bar` from a torque-error bound `w` ([`ModelBound::torque_bound`]) at `q2` of `terms`.
    #[inline]
    pub fn eta_from_torque(&self, w: &Vector3<f64>, t: &Terms) -> Vector3<f64> {
        self.eta_from_torque3(self.inv_det_floor(t.s2), t.c2, &(*w).into()).into()
    }

    /// [`ModelBound::eta_from_torque`] and [`ModelBound::coupling_bound`] at the same
    /// terms, the floor of `1 / det M_t` they share taken once (as the lanes do).
    #[inline]
    pub(crate) fn eta_and_coupling(&self, w: &Vector3<f64>, t: &Terms) -> (Vector3<f64>, [[f64; 3]; 3]) {
        let inv_det = self.inv_det_floor(t.s2);
        let eta = self.eta_from_torque3(inv_det, t.c2, &(*w).into()).into();
        (eta, coupling_matrix(self.coupling_bound3(inv_det, t)))
    }
}

/// The coupling bound's matrix from its five nonzero entries ([`ModelBound::coupling_bound3`]).
#[inline(always)]
fn coupling_matrix([e00, e01, e10, e11, e22]: [f64; 5]) -> [[f64; 3]; 3] {
    [[e00, e01, 0.0], [e10, e11, 0.0], [0.0, 0.0, e22]]
}

/// Stationary standard deviation of the velocity residual `e0` under white velocity
/// noise of std `sigma` for the discrete observer `v̂ ← v̂ + dt (a - gamma e0)`:
/// `sigma sqrt(2 / (2 - gamma dt))`.
pub fn velocity_noise_std(sigma: f64, gamma: f64, dt: f64) -> f64 {
    sigma * (2.0 / (2.0 - gamma * dt)).sqrt()
}

/// Stationary standard deviation of the kinematic residual under white position noise
/// `sq` and velocity noise `sv` (see `docs/theory.md`).
pub fn kinematic_noise_std(sq: f64, sv: f64, gain: f64, dt: f64) -> f64 {
    let a = 1.0 - gain * dt;
    let x = ((gain * dt).powi(2) * sq * sq + dt * dt * sv * sv * (1.0 + a) / 2.0) / (1.0 - a * a);
    (sq * sq + x).sqrt()
}

/// The adaptive threshold `e0_bar_j`: the discrete observer's error recursion
/// `e_{k+1} = (1 - gamma dt) e_k + dt eta_k` driven by `eta_bar` (the larger of its
/// values at the two ends of the step), started at `rho`, times the safety factor,
/// plus the noise term and the floor.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdaptiveThreshold {
    pub(crate) filt: Vector3<f64>,
    pub(crate) decay: Vector3<f64>,
    pub(crate) dt: f64,
    pub(crate) safety: f64,
    pub(crate) offset: Vector3<f64>,
    bound: ModelBound,
}

impl AdaptiveThreshold {
    /// Start at `rho` for observer gains `gamma` (with `gamma dt < 1`), step `dt`, the
    /// config, the nominal model and the uncertainty bounds.
    pub fn new(cfg: &ThresholdConfig, model: &ArmParams, b: &UncertaintyBounds, gamma: &Vector3<f64>, dt: f64) -> Self {
        let mut decay = Vector3::zeros();
        let mut offset = Vector3::zeros();
        for j in 0..3 {
            decay[j] = 1.0 - gamma[j] * dt;
            offset[j] = cfg.noise_sigmas * velocity_noise_std(b.noise_qd[j], gamma[j], dt) + cfg.floor;
        }
        Self { filt: Vector3::repeat(cfg.rho), decay, dt, safety: cfg.safety, offset, bound: ModelBound::new(model, b) }
    }

    /// The model bound this threshold is built on.
    pub fn bound(&self) -> &ModelBound {
        &self.bound
    }

    /// Advance one step with input `eta`.
    #[inline]
    pub fn update(&mut self, eta: &Vector3<f64>) {
        for j in 0..3 {
            self.filt[j] = threshold_filter_step(self.filt[j], self.decay[j], eta[j], self.dt);
        }
    }

    /// The threshold value.
    #[inline]
    pub fn value(&self) -> Vector3<f64> {
        Vector3::from([0, 1, 2].map(|j| threshold_value(self.filt[j], self.safety, self.offset[j])))
    }
}

/// One step of joint `j`'s adaptive-threshold filter `e_{k+1} = (1 - γ dt) e_k + dt η_k`
/// (`decay = 1 - γ dt`, `eta` the larger of `η̄` at both ends of the step), capped: the
/// one source for [`AdaptiveThreshold::update`] and the lanes.
#[inline(always)]
pub(crate) fn threshold_filter_step<R: Real>(filt: R, decay: R, eta: R, dt: R) -> R {
    // The cap first: `math::min` then also maps a NaN to the cap.
    let cap = R::splat(crate::isolation::BOUND_CAP);
    let e = cap.min(eta);
    cap.min(decay * filt + e * dt)
}

/// The adaptive threshold's value from its filter state: `filt safety + offset`
/// ([`AdaptiveThreshold::value`], and the lanes).
#[inline(always)]
pub(crate) fn threshold_value<R: Real>(filt: R, safety: R, offset: R) -> R {
    filt * safety + offset
}

/// `x / thr`, `inf` for a positive `x` over a zero (or NaN) threshold, else 0 (a zero
/// threshold with a zero residual has not been crossed; never NaN for `x >= 0`): a
/// residual's ratio to its threshold (the period's peak ratios, scalar and in lanes).
#[inline(always)]
pub(crate) fn ratio<R: Real>(x: R, thr: R) -> R {
    let zero = R::splat(0.0);
    thr.select_gt(zero, x.div(thr), x.select_gt(zero, R::splat(f64::INFINITY), zero))
}

/// One joint of the kinematic observer: estimate, residual, integration-error filter
/// and initial term.
#[derive(Clone, Copy, Debug)]
pub(crate) struct KinematicJoint<R> {
    pub(crate) q_hat: R,
    pub(crate) r: R,
    pub(crate) filt: R,
    pub(crate) init: R,
}

/// One step of one joint of the kinematic observer ([`KinematicObserver::update`], and
/// the lanes with every sensor trusted): velocities measured before (`v0`) and after
/// (`v1`), model accelerations `a0`, `a1` at both ends, the new measured position
/// `q_m`, the correction gain `ldt = L dt`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn kinematic_step<R: Real>(
    x: KinematicJoint<R>,
    ldt: R,
    trust: bool,
    dt: f64,
    v0: R,
    v1: R,
    a0: R,
    a1: R,
    q_m: R,
) -> KinematicJoint<R> {
    let (k, half) = (dt * dt / 12.0, 0.5 * dt);
    let keep = R::splat(1.0) - ldt;
    let corr = if trust { ldt * x.r } else { R::splat(0.0) };
    let q_hat = x.q_hat + (((v0 + v1) * half - (a1 - a0) * k) + corr);
    // Integration error of the part of the velocity the model does not predict: at
    // most half a step times its change when it is monotone.
    let miss = ((v1 - v0) - (a0 + a1) * half).abs();
    let filt = R::splat(crate::isolation::BOUND_CAP).min(keep * x.filt + miss * half);
    KinematicJoint { q_hat, r: q_m - q_hat, filt, init: x.init * keep }
}

/// The kinematic threshold of one joint from its state: `filt safety + init + offset`.
#[inline(always)]
pub(crate) fn kinematic_threshold<R: Real>(filt: R, safety: R, init: R, offset: R) -> R {
    filt * safety + init + offset
}

/// The kinematic observer `q̂` of the measured position from the measured velocity,
/// its residual `r = q_m - q̂` and its adaptive threshold `r_bar`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KinematicObserver {
    pub(crate) q_hat: Vector3<f64>,
    pub(crate) r: Vector3<f64>,
    pub(crate) filt: Vector3<f64>,
    pub(crate) init: Vector3<f64>,
    pub(crate) ldt: f64,
    pub(crate) safety: f64,
    pub(crate) offset: Vector3<f64>,
}

impl KinematicObserver {
    /// A fresh observer at the measured position `q_m` (zero residual).
    pub fn new(cfg: &ThresholdConfig, b: &UncertaintyBounds, dt: f64, q_m: &Vector3<f64>) -> Self {
        let mut offset = Vector3::zeros();
        for j in 0..3 {
            offset[j] = cfg.noise_sigmas * kinematic_noise_std(b.noise_q[j], b.noise_qd[j], cfg.kinematic_gain, dt)
                + cfg.kinematic_floor;
        }
        // The estimate starts at the first measurement, whose own noise (at most k σ_q)
        // the correction forgets only at rate L: the Zhang et al. `rho` term.
        let init = b.noise_q * cfg.noise_sigmas;
        Self {
            q_hat: *q_m,
            r: Vector3::zeros(),
            filt: Vector3::zeros(),
            init,
            ldt: cfg.kinematic_gain * dt,
            safety: cfg.safety,
            offset,
        }
    }

    /// One step: measured velocities before (`v0`) and after (`v1`) the step, model
    /// accelerations `a0`, `a1` at both ends, and the new measured position `q_m`.
    /// `trust[j] = false` stops the correction of joint `j` (dead reckoning from the
    /// velocity once its position sensor is diagnosed faulty).
    #[inline]
    #[allow(clippy::too_many_arguments)]
    pub fn update(
        &mut self,
        dt: f64,
        v0: &Vector3<f64>,
        v1: &Vector3<f64>,
        a0: &Vector3<f64>,
        a1: &Vector3<f64>,
        q_m: &Vector3<f64>,
        trust: [bool; 3],
    ) {
        for j in 0..3 {
            let x = KinematicJoint { q_hat: self.q_hat[j], r: self.r[j], filt: self.filt[j], init: self.init[j] };
            let x = kinematic_step(x, self.ldt, trust[j], dt, v0[j], v1[j], a0[j], a1[j], q_m[j]);
            (self.q_hat[j], self.r[j], self.filt[j], self.init[j]) = (x.q_hat, x.r, x.filt, x.init);
        }
    }

    /// The residual `r = q_m - q̂`.
    #[inline]
    pub fn residual(&self) -> &Vector3<f64> {
        &self.r
    }

    /// The position estimate `q̂`.
    #[inline]
    pub fn estimate(&self) -> &Vector3<f64> {
        &self.q_hat
    }

    /// The threshold `r_bar`.
    #[inline]
    pub fn threshold(&self) -> Vector3<f64> {
        Vector3::from([0, 1, 2].map(|j| kinematic_threshold(self.filt[j], self.safety, self.init[j], self.offset[j])))
    }
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};

    use super::*;
    use crate::scenario::SamplerConfig;

    /// The kernel's three-term form is the general bound with `y3 = 0`, bit for bit.
    #[test]
    fn linear_bound3_is_linear_bound_with_y3_zero() {
        let mut rng = crate::EnvRng::seed_from_u64(5);
        for _ in 0..200 {
            let sc = SamplerConfig::randomized().sample(&mut rng, None);
            let b = ModelBound::new(&sc.model, &sc.bounds);
            for _ in 0..100 {
                let y: [f64; 3] = [0, 1, 2].map(|_| rng.random_range(-50.0..50.0));
                let general = b.linear_bound(&[y[0], y[1], y[2], 0.0]);
                assert_eq!(b.linear_bound3(y[0], y[1], y[2]), general, "y = {y:?}");
            }
        }
    }
}

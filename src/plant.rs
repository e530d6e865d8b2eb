//! The RRP SCARA arm: parameters, rigid-body dynamics and the RK4 integrator.
//!
//! Conventions (fixed; outside checks rely on them): `q1` is the absolute angle of
//! link 1 about the vertical base axis, `q2` the angle of link 2 relative to link 1
//! (same axis sense), `q3` the stroke of the prismatic joint, **positive downward**.
//! The mass matrix is the Lagrangian one of docs/theory.md section 0; it differs from the
//! paper's printed `D12`, which lacks the factor `l2²` and carries a sign that belongs
//! to a joint-2 axis pointing the other way.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{in_range, Error, Result};
use crate::math::{add3, scale3, Real, V3};

/// Physical parameters of the arm. `Default` gives the paper's values.
///
/// ```
/// use scara_fault::ArmParams;
/// use nalgebra::Vector3;
/// let arm = ArmParams::default();
/// let m = arm.mass_matrix(&Vector3::new(0.0, 0.3, 0.1));
/// assert!((m[(2, 2)] - 0.5).abs() < 1e-12); // M33 = m3
/// assert_eq!(m, m.transpose());
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmParams {
    /// Length of link 1 (m). Default 1.0.
    pub l1: f64,
    /// Length of link 2 (m). Default 0.8.
    pub l2: f64,
    /// Stroke of the prismatic joint 3 (m): `0 <= q3 <= l3`. Default 0.6.
    pub l3: f64,
    /// Mass of link 1, a uniform rod (kg). Default 1.0.
    pub m1: f64,
    /// Mass of link 2, a uniform rod (kg). Default 0.8.
    pub m2: f64,
    /// Mass of link 3 (plus payload), a point mass at the tip of link 2 (kg). Default 0.5.
    pub m3: f64,
    /// Gravitational acceleration (m/s²), acting along +q3. Default 9.8.
    pub g: f64,
}

impl Default for ArmParams {
    fn default() -> Self {
        Self { l1: 1.0, l2: 0.8, l3: 0.6, m1: 1.0, m2: 0.8, m3: 0.5, g: 9.8 }
    }
}

/// The dynamics evaluated at one state: the 2x2 + 1x1 block-diagonal mass matrix,
/// the Coriolis/centripetal vector `V` and gravity `G`. Solving with it costs a handful
/// of flops because `M` is inverted in closed form. Generic over the arithmetic
/// ([`Real`]: `f64` for one arm, the lane types of `lanes` for four at once).
#[derive(Clone, Copy, Debug, Default)]
pub struct Terms<R = f64> {
    /// `M11`.
    pub m11: R,
    /// `M12 = M21`.
    pub m12: R,
    /// `M22`.
    pub m22: R,
    /// `M33 = m3`.
    pub m33: R,
    /// `V(q, q')`.
    pub v: V3<R>,
    /// `G(q)`.
    pub g: V3<R>,
    /// `sin q2` at the state the terms were evaluated at.
    pub s2: R,
    /// `cos q2` at the state the terms were evaluated at.
    pub c2: R,
    /// `θb = l1 l2 (m2/2 + m3)`: `dM11/dq2 = -2 θb sin q2`, `dM12/dq2 = -θb sin q2`.
    pub k: R,
    pub(crate) inv_det: R,
    pub(crate) inv_m33: R,
}

impl<R: Real> Terms<R> {
    /// `M⁻¹ x`.
    #[inline(always)]
    pub fn solve3(&self, x: &V3<R>) -> V3<R> {
        [
            (self.m22 * x[0] - self.m12 * x[1]) * self.inv_det,
            (self.m11 * x[1] - self.m12 * x[0]) * self.inv_det,
            x[2] * self.inv_m33,
        ]
    }

    /// `M x`.
    #[inline(always)]
    pub fn mul3(&self, x: &V3<R>) -> V3<R> {
        [self.m11 * x[0] + self.m12 * x[1], self.m12 * x[0] + self.m22 * x[1], self.m33 * x[2]]
    }

    /// `V + G`.
    #[inline(always)]
    pub fn bias3(&self) -> V3<R> {
        add3(&self.v, &self.g)
    }
}

impl Terms {
    /// `M⁻¹ x`.
    #[inline]
    pub fn solve(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.solve3(&(*x).into()).into()
    }

    /// `M x`.
    #[inline]
    pub fn mul(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.mul3(&(*x).into()).into()
    }

    /// `(dM/dt) x` for joint-2 speed `qd2`.
    #[inline]
    pub fn mdot_mul(&self, qd2: f64, x: &Vector3<f64>) -> Vector3<f64> {
        let r = -self.k * self.s2 * qd2;
        Vector3::new(r * (2.0 * x[0] + x[1]), r * x[0], 0.0)
    }

    /// `V + G`.
    #[inline]
    pub fn bias(&self) -> Vector3<f64> {
        self.bias3().into()
    }

    /// The full mass matrix.
    pub fn mass_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.m11, self.m12, 0.0, self.m12, self.m22, 0.0, 0.0, 0.0, self.m33)
    }
}

/// The largest link length accepted (m).
pub const MAX_LENGTH: f64 = 100.0;
/// The largest link mass accepted (kg).
pub const MAX_MASS: f64 = 1e6;
/// The smallest link length accepted (m): a millimetre.
pub const MIN_LENGTH: f64 = 1e-3;
/// The smallest link mass accepted (kg): a gram (`1 / m3` and the inverse mass matrix
/// overflow for masses near the smallest floats).
pub const MIN_MASS: f64 = 1e-3;

impl ArmParams {
    /// Check every parameter: lengths in `[1e-3, 100]` m, masses in `[1e-3, 1e6]` kg, `g` in `[0, 100]`.
    pub fn validate(&self) -> Result<()> {
        // Physical ranges, generous for any arm (and far from where M's closed forms
        // overflow: m l^2 stays below 1e10).
        let within = |name: &str, v: f64, lo: f64, hi: f64, unit: &str| {
            if v >= lo && v <= hi {
                Ok(())
            } else {
                Err(Error::OutOfRange {
                    name: name.into(),
                    value: v,
                    allowed: format!("in [{}, {}] {unit}", crate::error::Num(lo), crate::error::Num(hi)),
                })
            }
        };
        for (name, l) in [("l1", self.l1), ("l2", self.l2), ("l3", self.l3)] {
            within(name, l, MIN_LENGTH, MAX_LENGTH, "m")?;
        }
        for (name, m) in [("m1", self.m1), ("m2", self.m2), ("m3", self.m3)] {
            within(name, m, MIN_MASS, MAX_MASS, "kg")?;
        }
        in_range("g", self.g, 0.0, 100.0)
    }

    /// `M`, `V` and `G` at `(q, q')`.
    #[inline]
    pub fn terms(&self, q: &Vector3<f64>, qd: &Vector3<f64>) -> Terms {
        self.dynamics().terms(q, qd)
    }

    /// The state-independent constants of the dynamics, computed once (a simulation
    /// keeps them for its plant and its model instead of recomputing them per call).
    pub fn dynamics(&self) -> Dynamics {
        let a = self.l1 * self.l1 * (self.m1 / 3.0 + self.m2 + self.m3);
        let b = self.l1 * self.l2 * (self.m2 + 2.0 * self.m3);
        let c = self.l2 * self.l2 * (self.m2 / 3.0 + self.m3);
        let k = self.l1 * self.l2 * (self.m2 / 2.0 + self.m3);
        Dynamics { ac: a + c, b, c, k, m3: self.m3, inv_m3: 1.0 / self.m3, g3: -self.m3 * self.g }
    }

    /// The mass matrix `M(q)` (symmetric positive definite for all `q`).
    pub fn mass_matrix(&self, q: &Vector3<f64>) -> Matrix3<f64> {
        self.terms(q, &Vector3::zeros()).mass_matrix()
    }

    /// The Coriolis/centripetal vector `V(q, q')`.
    pub fn coriolis(&self, q: &Vector3<f64>, qd: &Vector3<f64>) -> Vector3<f64> {
        self.terms(q, qd).v.into()
    }

    /// The gravity vector `G(q) = [0, 0, -m3 g]`.
    pub fn gravity(&self) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, -self.m3 * self.g)
    }

    /// `q'' = M⁻¹ (tau - V - G)` for a net generalised force `tau`.
    #[inline]
    pub fn forward_dynamics(&self, q: &Vector3<f64>, qd: &Vector3<f64>, tau: &Vector3<f64>) -> Vector3<f64> {
        self.dynamics().forward_dynamics(q, qd, tau)
    }

    /// Total energy `½ q'ᵀ M q' - m3 g q3` (the potential of gravity along +q3).
    pub fn energy(&self, q: &Vector3<f64>, qd: &Vector3<f64>) -> f64 {
        let t = self.terms(q, qd);
        0.5 * qd.dot(&t.mul(qd)) - self.m3 * self.g * q[2]
    }

    /// Cartesian positions (x, y) of the elbow and of the tip of link 2, top view.
    pub fn forward_kinematics(&self, q: &Vector3<f64>) -> [[f64; 2]; 2] {
        let (s1, c1) = crate::math::sin_cos(q[0]);
        let (s12, c12) = crate::math::sin_cos(q[0] + q[1]);
        let elbow = [self.l1 * c1, self.l1 * s1];
        [elbow, [elbow[0] + self.l2 * c12, elbow[1] + self.l2 * s12]]
    }
}

/// The state-independent constants of an arm's dynamics ([`ArmParams::dynamics`]):
/// `M11 = (θa + θc) + 2 θb cos q2`, `M12 = θc + θb cos q2`, `M22 = θc`, `M33 = m3`,
/// `h = θb sin q2`, `G3 = -m3 g`. Generic over the arithmetic as [`Terms`] (four arms'
/// constants in lanes: `Dynamics<F64x4>`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Dynamics<R = f64> {
    pub(crate) ac: R,
    pub(crate) b: R,
    pub(crate) c: R,
    pub(crate) k: R,
    pub(crate) m3: R,
    pub(crate) inv_m3: R,
    pub(crate) g3: R,
}

impl<R: Real> Dynamics<R> {
    /// `M`, `V` and `G` at `(q, q')`: the one source of the terms, for one arm and for
    /// four in lanes.
    #[inline(always)]
    pub fn terms3(&self, q: &V3<R>, qd: &V3<R>) -> Terms<R> {
        let (s2, c2) = q[1].sin_cos();
        let (b, c, k) = (self.b, self.c, self.k);
        let m11 = self.ac + b * c2;
        let m12 = c + k * c2;
        let m22 = c;
        let h = k * s2;
        let zero = R::splat(0.0);
        let v = [-h * (qd[0] * 2.0 * qd[1] + qd[1] * qd[1]), h * qd[0] * qd[0], zero];
        let g = [zero, zero, self.g3];
        let inv_det = R::splat(1.0).div(m11 * m22 - m12 * m12);
        Terms { m11, m12, m22, m33: self.m3, v, g, s2, c2, k, inv_det, inv_m33: self.inv_m3 }
    }

    /// `q'' = M⁻¹ (tau - V - G)` for a net generalised force `tau`.
    #[inline(always)]
    pub fn forward_dynamics3(&self, q: &V3<R>, qd: &V3<R>, tau: &V3<R>) -> V3<R> {
        let t = self.terms3(q, qd);
        let bias = t.bias3();
        t.solve3(&[tau[0] - bias[0], tau[1] - bias[1], tau[2] - bias[2]])
    }
}

impl Dynamics {
    /// `M`, `V` and `G` at `(q, q')`.
    #[inline]
    pub fn terms(&self, q: &Vector3<f64>, qd: &Vector3<f64>) -> Terms {
        self.terms3(&(*q).into(), &(*qd).into())
    }

    /// `q'' = M⁻¹ (tau - V - G)` for a net generalised force `tau`.
    #[inline]
    pub fn forward_dynamics(&self, q: &Vector3<f64>, qd: &Vector3<f64>, tau: &Vector3<f64>) -> Vector3<f64> {
        self.forward_dynamics3(&(*q).into(), &(*qd).into(), &(*tau).into()).into()
    }
}

/// Joint positions and velocities of the true plant.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Joint positions `[q1, q2, q3]` (rad, rad, m).
    pub q: Vector3<f64>,
    /// Joint velocities (rad/s, rad/s, m/s).
    pub qd: Vector3<f64>,
}

impl State {
    /// True when every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.q.iter().chain(self.qd.iter()).all(|x| x.is_finite())
    }
}

/// The acceleration an RK4 step integrates: `q''` at stage offset `s` (0, dt/2 or dt)
/// and stage state `(q, q')`. A trait rather than a closure, so that the lane step's
/// implementation is inlined into its AVX2 function.
pub trait Accel<R> {
    /// `q''` at stage offset `s` and state `(q, q')`.
    fn accel(&mut self, s: f64, q: &V3<R>, qd: &V3<R>) -> V3<R>;
}

/// One classical RK4 step of `q'' = a.accel(s, q, q')` over `dt` from `(q, q')`: the one
/// source of the integrator, for one arm ([`rk4_step`]) and four in lanes.
#[inline(always)]
pub fn rk4<R: Real, A: Accel<R>>(q: &V3<R>, qd: &V3<R>, dt: f64, a: &mut A) -> (V3<R>, V3<R>) {
    let h2 = 0.5 * dt;
    let k1v = a.accel(0.0, q, qd);
    let k1q = *qd;
    let q2 = add3(q, &scale3(&k1q, h2));
    let v2 = add3(qd, &scale3(&k1v, h2));
    let k2v = a.accel(h2, &q2, &v2);
    let q3 = add3(q, &scale3(&v2, h2));
    let v3 = add3(qd, &scale3(&k2v, h2));
    let k3v = a.accel(h2, &q3, &v3);
    let q4 = add3(q, &scale3(&v3, dt));
    let v4 = add3(qd, &scale3(&k3v, dt));
    let k4v = a.accel(dt, &q4, &v4);
    let w = dt / 6.0;
    let dq = scale3(&add3(&add3(&add3(&k1q, &scale3(&v2, 2.0)), &scale3(&v3, 2.0)), &v4), w);
    let dv = scale3(&add3(&add3(&add3(&k1v, &scale3(&k2v, 2.0)), &scale3(&k3v, 2.0)), &k4v), w);
    (add3(q, &dq), add3(qd, &dv))
}

/// A closure over `Vector3`s as an [`Accel`] of `f64`.
struct ClosureAccel<F>(F);

impl<F: FnMut(f64, &Vector3<f64>, &Vector3<f64>) -> Vector3<f64>> Accel<f64> for ClosureAccel<F> {
    #[inline(always)]
    fn accel(&mut self, s: f64, q: &V3<f64>, qd: &V3<f64>) -> V3<f64> {
        (self.0)(s, &(*q).into(), &(*qd).into()).into()
    }
}

/// One classical RK4 step of `q'' = accel(t, q, q')` over `dt` ([`rk4`]).
///
/// `accel` receives the stage time offset in `[0, dt]` and the stage state; the
/// caller closes over a zero-order-hold torque and any state-dependent forces.
#[inline]
pub fn rk4_step<F>(s: &State, dt: f64, accel: F) -> State
where
    F: FnMut(f64, &Vector3<f64>, &Vector3<f64>) -> Vector3<f64>,
{
    let (q, qd) = rk4(&s.q.into(), &s.qd.into(), dt, &mut ClosureAccel(accel));
    State { q: q.into(), qd: qd.into() }
}

/// The largest `|lambda| dt` one RK4 step of the plant is given, `lambda` a bound of
/// the friction's stiffness ([`substeps`]). Past about 2.5, RK4 decays a stiff mode far
/// too slowly (its factor is 0.65 at 2.5 against `exp(-2.5)` = 0.08) and is unstable
/// past 2.785: a smoothed Coulomb or Stribeck friction then makes the velocity chatter
/// about zero while the position creeps, so the two disagree. With the conservative
/// bound of [`substeps`], position and velocity start to disagree between 3 and 5
/// (tests/physics.rs, `stiff_friction_keeps_position_and_velocity_consistent`); 2.0
/// keeps a factor of 1.5 to 2.5 from there.
pub const RK4_MAX_STIFFNESS: f64 = 2.0;

/// The most RK4 sub-steps one physics step is split into ([`substeps`]): a scenario whose
/// friction needs more at its `dt` is refused ([`substeps`]' error).
pub const MAX_SUBSTEPS: u32 = 256;

/// How many equal RK4 sub-steps a physics step of `dt` needs so that the friction's
/// stiffness times the sub-step stays at most [`RK4_MAX_STIFFNESS`] (1 when it already
/// does). `damping[j]` bounds the slope `d f_j / d q'_j` of joint `j`'s friction force,
/// `inertia` the inertia's smallest eigenvalues ([`Dynamics::min_inertia`]); the
/// linearised friction's eigenvalues `M^{-1} D` are then at most
/// `max(d1, d2) / inertia[0]` (revolute joints) and `d3 / inertia[1]` (the decoupled
/// prismatic joint). More than [`MAX_SUBSTEPS`] is an error naming the joint and what
/// to lower.
///
/// ```
/// use scara_fault::plant::{substeps, ArmParams};
/// use nalgebra::Vector3;
/// let inertia = ArmParams::default().dynamics().min_inertia();
/// assert_eq!(substeps(&Vector3::zeros(), inertia, 1e-3).unwrap(), 1);
/// assert!(substeps(&Vector3::new(0.0, 400.0, 0.0), inertia, 1e-3).unwrap() > 1);
/// assert!(substeps(&Vector3::new(0.0, 1e9, 0.0), inertia, 1e-3).is_err());
/// ```
pub fn substeps(damping: &Vector3<f64>, inertia: [f64; 2], dt: f64) -> Result<u32> {
    let per_joint = [damping[0] / inertia[0], damping[1] / inertia[0], damping[2] / inertia[1]];
    let lambda = per_joint[0].max(per_joint[1]).max(per_joint[2]);
    let n = (lambda * dt / RK4_MAX_STIFFNESS).ceil();
    if n.is_nan() || n <= 1.0 {
        return Ok(1);
    }
    if n > f64::from(MAX_SUBSTEPS) {
        let j = (0..3).max_by(|&a, &b| per_joint[a].total_cmp(&per_joint[b])).unwrap_or(0);
        return Err(Error::Invalid(format!(
            "the friction on joint {} is too stiff to integrate: its slope {:.4} over the \
             inertia gives {:.4} /s, which needs {n} RK4 sub-steps of dt = {dt} s (at most \
             {MAX_SUBSTEPS}); lower the Coulomb, Stribeck or viscous fault's magnitude on that \
             joint, friction_coulomb / friction_viscous, or dt",
            j + 1,
            damping[j],
            per_joint[j],
        )));
    }
    Ok(n as u32)
}

impl Dynamics<f64> {
    /// Lower bounds of the inertia's smallest eigenvalue over every configuration:
    /// `[revolute block, prismatic joint]`. The revolute block's determinant is a concave
    /// quadratic in `cos q2` (smallest at `cos q2 = +-1`) and its trace at most
    /// `a + c + |b|`, so `lambda_min >= det_min / trace_max`; the prismatic joint's
    /// inertia is `m3`.
    pub fn min_inertia(&self) -> [f64; 2] {
        let det = |c2: f64| (self.ac + self.b * c2) * self.c - (self.c + self.k * c2).powi(2);
        let det_min = det(1.0).min(det(-1.0));
        [det_min / (self.ac + self.c + self.b.abs()), self.m3]
    }
}

/// Enforce the prismatic joint's end stops `0 <= q3 <= l3` (perfectly inelastic).
/// Returns true if a stop was hit.
#[inline]
pub fn apply_stops(s: &mut State, l3: f64) -> bool {
    if s.q[2] < 0.0 {
        s.q[2] = 0.0;
        s.qd[2] = s.qd[2].max(0.0);
        true
    } else if s.q[2] > l3 {
        s.q[2] = l3;
        s.qd[2] = s.qd[2].min(0.0);
        true
    } else {
        false
    }
}

//! The velocity-level RBF detection/approximation observer (paper eqs. 7-15 in the
//! consistent form of Vemuri & Polycarpou; docs/theory.md section 0).
//!
//! ```text
//! v̂' = M⁻¹ (tau - V - G - diag(H) tau - f̂) - gamma (v̂ - q')        residual e0 = v̂ - q'
//! f̂  = Σ_i diag(L_i) Q_i(q) + diag(S_i) Z_i(q')
//! H'  = Γ diag(tau) M⁻¹ e0,  L_i' = Ψ diag(Q_i) M⁻¹ e0,  S_i' = Y diag(Z_i) M⁻¹ e0
//! ```
//! with projection of `H` into `[h_min, h_max]` (so `I - diag H` stays invertible) and
//! of the weights into `[-w_max, w_max]`, and an optional dead zone on `e0`.
//! The observer integrates with the trapezoidal rule over each physics step (the
//! torque is held constant over the step), which keeps the healthy residual of an
//! exact model at the 1e-6 rad/s level.

use crate::math::Real;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{in_range, positive_at_most, Error, Result, MAX_SETTING};
use crate::math::{clamp, exp};
use crate::plant::Terms;

/// Largest number of RBF centres per joint and network.
pub const MAX_CENTRES: usize = 12;

/// Observer configuration. `Default` gives the values of docs/theory.md section 0.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObserverConfig {
    /// Centres per joint for each of the position and velocity networks (1..=12). Default 7.
    pub centres: usize,
    /// Span `[lo, hi]` of the position centres per joint. Default `[-pi, pi]`, `[-pi, pi]`, `[0, 0.6]`.
    pub q_span: [[f64; 2]; 3],
    /// Span of the velocity centres per joint. Default `[-3, 3]`, `[-3, 3]`, `[-1, 1]`.
    pub qd_span: [[f64; 2]; 3],
    /// Width factor: each width is `span / centres * width`. Default 1.0 (giving 2pi/7 and 6/7).
    pub width: f64,
    /// Observer gain `gamma` per joint (1/s). Default 20.
    pub gamma: Vector3<f64>,
    /// Adaptation gain `Γ` of `H`. Default 50 (a first prototype used 2; with the networks adapting too, 2 leaves H far from the fault after 20 s).
    pub gain_h: f64,
    /// Adaptation gain `Ψ` of the position-network weights `L`. Default 60 (a first prototype used
    /// 20; with only the networks adapting on a diagnosed component fault,
    /// 20 leaves the prismatic joint's faults under-compensated).
    pub gain_l: f64,
    /// Adaptation gain `Y` of the velocity-network weights `S`. Default 60.
    pub gain_s: f64,
    /// Projection interval of `H`. Default `[-0.95, 0.9]` (so `1 - H >= 0.1`).
    pub h_bounds: [f64; 2],
    /// Projection bound on each network weight. Default 50.
    pub w_max: f64,
    /// Dead zone on `|e0_j|` below which adaptation pauses (rad/s). Default 0.
    pub dead_zone: f64,
}

impl Default for ObserverConfig {
    fn default() -> Self {
        let pi = std::f64::consts::PI;
        Self {
            centres: 7,
            q_span: [[-pi, pi], [-pi, pi], [0.0, 0.6]],
            qd_span: [[-3.0, 3.0], [-3.0, 3.0], [-1.0, 1.0]],
            width: 1.0,
            gamma: Vector3::repeat(20.0),
            gain_h: 50.0,
            gain_l: 60.0,
            gain_s: 60.0,
            h_bounds: [-0.95, 0.9],
            w_max: 50.0,
            dead_zone: 0.0,
        }
    }
}

impl ObserverConfig {
    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        if self.centres == 0 || self.centres > MAX_CENTRES {
            return Err(Error::OutOfRange {
                name: "observer_centres".into(),
                value: self.centres as f64,
                allowed: format!("an integer in [1, {MAX_CENTRES}]"),
            });
        }
        for j in 0..3 {
            for (name, span) in [("q_span", self.q_span[j]), ("qd_span", self.qd_span[j])] {
                crate::error::ordered(&format!("{name}[{j}]"), span[0], span[1])?;
                in_range(&format!("{name}[{j}][0]"), span[0], -MAX_SETTING, MAX_SETTING)?;
                in_range(&format!("{name}[{j}][1]"), span[1], -MAX_SETTING, MAX_SETTING)?;
            }
            positive_at_most(&format!("observer_gamma[{j}]"), self.gamma[j], MAX_SETTING)?;
        }
        if self.gamma[0] != self.gamma[1] {
            // The torque-space residual filters M_n e0 (docs/theory.md, section 3): its
            // identity needs gamma to commute with the nominal M, which couples q1 and q2.
            return Err(Error::Invalid(format!(
                "observer_gamma = [{}, {}, {}]: the first two gains must be equal (the torque-space \
                 residual's bound needs gamma to commute with the nominal mass matrix, which couples q1 \
                 and q2); the third may differ",
                self.gamma[0], self.gamma[1], self.gamma[2]
            )));
        }
        positive_at_most("observer_width", self.width, MAX_SETTING)?;
        in_range("gain_h", self.gain_h, 0.0, MAX_SETTING)?;
        in_range("gain_l", self.gain_l, 0.0, MAX_SETTING)?;
        in_range("gain_s", self.gain_s, 0.0, MAX_SETTING)?;
        if !(self.h_bounds[0] > -1.0 && self.h_bounds[0] <= 0.0 && self.h_bounds[1] >= 0.0 && self.h_bounds[1] < 1.0) {
            return Err(Error::Invalid(format!(
                "h_bounds = {:?} must satisfy -1 < h_min <= 0 <= h_max < 1",
                self.h_bounds
            )));
        }
        positive_at_most("w_max", self.w_max, MAX_SETTING)?;
        in_range("dead_zone", self.dead_zone, 0.0, MAX_SETTING)
    }
}

/// RBF activations of both networks at one state.
#[derive(Clone, Copy, Debug)]
pub struct Basis {
    /// `Q_ij(q_j)`, index `[j][i]`.
    pub q: [[f64; MAX_CENTRES]; 3],
    /// `Z_ij(q'_j)`, index `[j][i]`.
    pub z: [[f64; MAX_CENTRES]; 3],
}

/// Observer state: velocity estimate, fault-parameter estimates and network weights.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observer {
    cfg: ObserverConfig,
    /// Velocity estimate `v̂`.
    pub v_hat: Vector3<f64>,
    /// Actuator-fault estimate `H`.
    pub h: Vector3<f64>,
    l: [[f64; MAX_CENTRES]; 3],
    s: [[f64; MAX_CENTRES]; 3],
    rbf_q: [Grid; 3],
    rbf_z: [Grid; 3],
    /// Whether the adaptive laws run (approximation stage).
    pub adapting: bool,
    /// Joints whose actuator-fault estimate `H_j` adapts (all by default; the
    /// diagnosis narrows it to the isolated class).
    pub mask_h: [bool; 3],
    /// Joints whose network weights (component-fault estimate) adapt.
    pub mask_w: [bool; 3],
}

impl Observer {
    /// A fresh observer (zero weights, detection stage).
    pub fn new(cfg: ObserverConfig) -> Self {
        let k = cfg.centres;
        let rbf_q = [0, 1, 2].map(|j| Grid::new(cfg.q_span[j], k, cfg.width));
        let rbf_z = [0, 1, 2].map(|j| Grid::new(cfg.qd_span[j], k, cfg.width));
        Self {
            cfg,
            v_hat: Vector3::zeros(),
            h: Vector3::zeros(),
            l: [[0.0; MAX_CENTRES]; 3],
            s: [[0.0; MAX_CENTRES]; 3],
            rbf_q,
            rbf_z,
            adapting: false,
            mask_h: [true; 3],
            mask_w: [true; 3],
        }
    }

    /// The configuration.
    pub fn config(&self) -> &ObserverConfig {
        &self.cfg
    }

    /// Restart at velocity `v0` with zero estimates, in the detection stage.
    pub fn reset(&mut self, v0: Vector3<f64>) {
        *self = Self::new(self.cfg);
        self.v_hat = v0;
    }

    /// RBF activations at `(q, q')` (unused entries are left at zero). The six grids'
    /// twelve exponentials are taken together, in SIMD lanes (`lanes::exp`:
    /// the bits of [`crate::math::exp`]).
    #[inline]
    pub fn basis(&self, q: &Vector3<f64>, qd: &Vector3<f64>) -> Basis {
        let mut out = Basis { q: [[0.0; MAX_CENTRES]; 3], z: [[0.0; MAX_CENTRES]; 3] };
        let k = self.cfg.centres;
        let mut args = [0.0; 12];
        for j in 0..3 {
            [args[4 * j], args[4 * j + 1]] = self.rbf_q[j].exp_args(q[j]);
            [args[4 * j + 2], args[4 * j + 3]] = self.rbf_z[j].exp_args(qd[j]);
        }
        let e = crate::lanes::exp12(args);
        for j in 0..3 {
            self.rbf_q[j].eval_with(q[j], [e[4 * j], e[4 * j + 1]], k, &mut out.q[j]);
            self.rbf_z[j].eval_with(qd[j], [e[4 * j + 2], e[4 * j + 3]], k, &mut out.z[j]);
        }
        out
    }

    /// `f̂_theta` for given activations.
    #[inline]
    pub fn f_hat(&self, basis: &Basis) -> Vector3<f64> {
        let k = self.cfg.centres;
        let mut f = Vector3::zeros();
        for j in 0..3 {
            let mut acc = 0.0;
            for i in 0..k {
                acc += self.l[j][i] * basis.q[j][i] + self.s[j][i] * basis.z[j][i];
            }
            f[j] = acc;
        }
        f
    }

    /// The model acceleration `M⁻¹ (tau - diag(H) tau - V - G - f̂)`.
    #[inline]
    pub fn model_accel(&self, terms: &Terms, tau: &Vector3<f64>, f_hat: &Vector3<f64>) -> Vector3<f64> {
        let bias = terms.bias3();
        terms.solve3(&[0, 1, 2].map(|j| model_force(tau[j], self.h[j], bias[j], f_hat[j]))).into()
    }

    /// Advance `v̂` over one step of `dt` given the model accelerations at the start
    /// (`g0`) and at the end (`g1`, same held torque) of the step and the residual at
    /// the start. Returns nothing; read [`Observer::v_hat`].
    #[inline]
    pub fn integrate(&mut self, dt: f64, g0: &Vector3<f64>, g1: &Vector3<f64>, e0: &Vector3<f64>) {
        for j in 0..3 {
            self.v_hat[j] = observer_step(self.v_hat[j], self.cfg.gamma[j], e0[j], g0[j], g1[j], dt);
        }
    }

    /// One step of the adaptive laws with projection, given the residual `e0`, the
    /// nominal terms and the activations at the same instant and the held torque.
    /// Returns `f̂_theta` at the new weights and the same activations (what
    /// [`Observer::f_hat`] of `basis` gives now, bit for bit, summed while the weights
    /// are written).
    #[inline]
    pub fn adapt(
        &mut self,
        dt: f64,
        e0: &Vector3<f64>,
        terms: &Terms,
        basis: &Basis,
        tau: &Vector3<f64>,
    ) -> Vector3<f64> {
        let mut e = *e0;
        if self.cfg.dead_zone > 0.0 {
            for j in 0..3 {
                if e[j].abs() < self.cfg.dead_zone {
                    e[j] = 0.0;
                }
            }
        }
        let me = terms.solve(&e);
        let [hmin, hmax] = self.cfg.h_bounds;
        let w = self.cfg.w_max;
        let k = self.cfg.centres;
        let mut f = Vector3::zeros();
        for j in 0..3 {
            if self.mask_h[j] {
                self.h[j] = clamp(self.h[j] + dt * self.cfg.gain_h * tau[j] * me[j], hmin, hmax);
            }
            let (l, s, bq, bz) = (&mut self.l[j], &mut self.s[j], &basis.q[j], &basis.z[j]);
            let (adapt, gl, gs) = (self.mask_w[j], dt * self.cfg.gain_l * me[j], dt * self.cfg.gain_s * me[j]);
            let mut acc = 0.0;
            for i in 0..k {
                if adapt {
                    l[i] = clamp(l[i] + gl * bq[i], -w, w);
                    s[i] = clamp(s[i] + gs * bz[i], -w, w);
                }
                acc += l[i] * bq[i] + s[i] * bz[i];
            }
            f[j] = acc;
        }
        f
    }
}

impl Observer {
    /// Stop adapting `H_j` and forget it (the diagnosis says joint `j` has no
    /// actuator fault).
    pub fn drop_h(&mut self, j: usize) {
        self.mask_h[j] = false;
        self.h[j] = 0.0;
    }

    /// Stop adapting joint `j`'s network weights and forget them.
    pub fn drop_weights(&mut self, j: usize) {
        self.mask_w[j] = false;
        self.l[j] = [0.0; MAX_CENTRES];
        self.s[j] = [0.0; MAX_CENTRES];
    }
}

/// Equally spaced Gaussian centres `c_i = c0 + i delta` of common width, evaluated
/// with two exponentials and a recurrence instead of one exponential per centre:
/// `g_i = g_{i-1} r s_i` with `r = exp(2 u delta w)`, `s_i = exp(-(2i - 1) delta² w)`,
/// `u = x - c0`, `w = 1 / width²`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
struct Grid {
    c0: f64,
    delta: f64,
    w: f64,
    s1: f64,
    rho: f64,
}

impl Grid {
    fn new(span: [f64; 2], k: usize, width: f64) -> Self {
        let (c0, delta) =
            if k == 1 { (0.5 * (span[0] + span[1]), 0.0) } else { (span[0], (span[1] - span[0]) / (k - 1) as f64) };
        let sigma = ((span[1] - span[0]) / k as f64 * width).max(1e-9);
        let w = 1.0 / (sigma * sigma);
        Self { c0, delta, w, s1: exp(-delta * delta * w), rho: exp(-2.0 * delta * delta * w) }
    }

    /// The arguments of the two exponentials at `x`: `g0 = exp(-u² w)` and
    /// `r = exp(2 u delta w)`.
    #[inline]
    fn exp_args(&self, x: f64) -> [f64; 2] {
        let u = x - self.c0;
        [-u * u * self.w, 2.0 * u * self.delta * self.w]
    }

    /// The activations at `x` into `out`, given `[g0, r]`, the exponentials of
    /// [`Grid::exp_args`].
    #[inline]
    fn eval_with(&self, x: f64, [g0, r]: [f64; 2], k: usize, out: &mut [f64; MAX_CENTRES]) {
        let u = x - self.c0;
        if g0 > 1e-250 && r < 1e250 {
            let mut g = g0;
            let mut s = self.s1;
            out[0] = g;
            for o in out.iter_mut().take(k).skip(1) {
                g *= r * s;
                s *= self.rho;
                *o = g;
            }
        } else {
            // Far outside the span: evaluate each centre directly (no underflow trap).
            for (i, o) in out.iter_mut().take(k).enumerate() {
                let d = u - i as f64 * self.delta;
                *o = exp(-d * d * self.w);
            }
        }
    }
}

/// The net force of one joint the observer's model sees: the applied torque
/// `τ - H τ` (actuator-fault estimate `H`) minus `V + G` and the network's `f̂`
/// ([`Observer::model_accel`] solves it with `M`; the one source, also for the lanes).
#[inline(always)]
pub(crate) fn model_force<R: Real>(tau: R, h: R, bias: R, f_hat: R) -> R {
    (tau - h * tau - bias) - f_hat
}

/// One trapezoidal step of one joint of the observer: `v̂ + ((g0 + g1)/2 - γ e0) dt`
/// ([`Observer::integrate`], and the lanes).
#[inline(always)]
pub(crate) fn observer_step<R: Real>(v_hat: R, gamma: R, e_prev: R, g0: R, g1: R, dt: f64) -> R {
    v_hat + ((g0 + g1) * 0.5 - gamma * e_prev) * dt
}

//! Reference trajectories `q_d(t)` with their first two derivatives.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{positive, Error, Result};
use crate::math::Phasor3;

/// Number of waypoints of a point-to-point reference.
pub const WAYPOINTS: usize = 4;

/// A reference trajectory for the three joints.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Reference {
    /// `q_d = center + amp ∘ sin(omega t + phase)`, per joint.
    Sinusoid {
        /// Centre (rad, rad, m).
        center: Vector3<f64>,
        /// Amplitude.
        amp: Vector3<f64>,
        /// Angular frequency (rad/s).
        omega: Vector3<f64>,
        /// Phase (rad).
        phase: Vector3<f64>,
    },
    /// Smooth point-to-point motion: minimum-jerk (quintic) segments of equal length
    /// `segment` seconds, cycling through the waypoints.
    PointToPoint {
        /// Waypoints visited in order, then again from the first.
        waypoints: [Vector3<f64>; WAYPOINTS],
        /// Duration of one segment (s).
        segment: f64,
    },
}

impl Default for Reference {
    /// The sinusoid used by the `paper` preset: centre (0, 0.5, 0.3), amplitude
    /// (0.8, 0.6, 0.1), frequencies (1.0, 1.4, 2.0) rad/s, zero phase.
    fn default() -> Self {
        Reference::Sinusoid {
            center: Vector3::new(0.0, 0.5, 0.3),
            amp: Vector3::new(0.8, 0.6, 0.1),
            omega: Vector3::new(1.0, 1.4, 2.0),
            phase: Vector3::zeros(),
        }
    }
}

impl Reference {
    /// Names of the reference kinds.
    pub const NAMES: &'static [&'static str] = &["sinusoid", "point_to_point"];

    /// Check the parameters (finite; positive segment; the stroke stays in `[0, l3]`).
    pub fn validate(&self, l3: f64) -> Result<()> {
        let (lo, hi) = match self {
            Reference::Sinusoid { center, amp, omega, phase } => {
                for v in [center, amp, omega, phase] {
                    if !v.iter().all(|x| x.is_finite()) {
                        return Err(Error::Invalid("reference parameters must be finite".into()));
                    }
                }
                (center[2] - amp[2].abs(), center[2] + amp[2].abs())
            }
            Reference::PointToPoint { waypoints, segment } => {
                positive("reference.segment", *segment)?;
                if !waypoints.iter().all(|w| w.iter().all(|x| x.is_finite())) {
                    return Err(Error::Invalid("reference waypoints must be finite".into()));
                }
                let z = waypoints.iter().map(|w| w[2]);
                (z.clone().fold(f64::INFINITY, f64::min), z.fold(f64::NEG_INFINITY, f64::max))
            }
        };
        if lo < 0.0 || hi > l3 {
            return Err(Error::Invalid(format!(
                "reference for q3 spans [{lo}, {hi}] m, outside the stroke [0, l3 = {l3}] m"
            )));
        }
        Ok(())
    }

    /// The angular frequencies of a reference that [`Reference::at_step`] advances by
    /// rotation (a sinusoid's), `None` for one it evaluates directly: the one place
    /// that knows which kinds carry a [`Phasor3`].
    pub(crate) fn omega(&self) -> Option<&Vector3<f64>> {
        match self {
            Reference::Sinusoid { omega, .. } => Some(omega),
            Reference::PointToPoint { .. } => None,
        }
    }

    /// A [`Phasor3`] for [`Reference::at_step`] with physics step `dt`.
    pub(crate) fn phasor(&self, dt: f64) -> Phasor3 {
        self.omega().map_or_else(Phasor3::default, |omega| Phasor3::new(omega, dt))
    }

    /// [`Reference::eval`] at physics step `step`, whose time is `t`, for a simulation
    /// that steps through consecutive steps: a sinusoid's `sin`/`cos` from `phasor`
    /// (rotated per step, exact every [`Phasor3::ANCHOR`] steps; within 1e-14 plus a few
    /// ulp of the phase of `eval`), anything else `eval(t)`.
    #[inline]
    pub(crate) fn at_step(
        &self,
        phasor: &mut Phasor3,
        step: u64,
        t: f64,
    ) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        match self {
            Reference::Sinusoid { center, amp, omega, phase } => {
                let (s, c) = phasor.at(step, t, omega, phase);
                sinusoid(center, amp, omega, &s, &c)
            }
            Reference::PointToPoint { .. } => self.eval(t),
        }
    }

    /// `(q_d, q_d', q_d'')` at time `t`.
    #[inline]
    pub fn eval(&self, t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        match self {
            Reference::Sinusoid { center, amp, omega, phase } => {
                let mut s = Vector3::zeros();
                let mut c = Vector3::zeros();
                for j in 0..3 {
                    (s[j], c[j]) = crate::math::sin_cos(omega[j] * t + phase[j]);
                }
                sinusoid(center, amp, omega, &s, &c)
            }
            Reference::PointToPoint { waypoints, segment } => {
                let k = (t / segment).floor();
                let tau = t / segment - k;
                let i = (k as i64).rem_euclid(WAYPOINTS as i64) as usize;
                let p0 = waypoints[i];
                let p1 = waypoints[(i + 1) % WAYPOINTS];
                // Minimum-jerk blend s(tau) = 10 tau³ - 15 tau⁴ + 6 tau⁵.
                let t2 = tau * tau;
                let t3 = t2 * tau;
                let s = t3 * (10.0 - 15.0 * tau + 6.0 * t2);
                let ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2) / segment;
                let dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2) / (segment * segment);
                let d = p1 - p0;
                (p0 + d * s, d * ds, d * dds)
            }
        }
    }
}

/// A sinusoidal reference's `(q_d, q_d', q_d'')` from the `sin` and `cos` of its phases.
#[inline(always)]
fn sinusoid(
    center: &Vector3<f64>,
    amp: &Vector3<f64>,
    omega: &Vector3<f64>,
    s: &Vector3<f64>,
    c: &Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let mut q = Vector3::zeros();
    let mut v = Vector3::zeros();
    let mut a = Vector3::zeros();
    for j in 0..3 {
        q[j] = center[j] + amp[j] * s[j];
        v[j] = amp[j] * omega[j] * c[j];
        a[j] = -amp[j] * omega[j] * omega[j] * s[j];
    }
    (q, v, a)
}

//! `sin` and `cos` of three phases that advance by a fixed step, by rotation.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::sin_cos;

/// `sin` and `cos` of `omega_j t_k + phase_j` at the times `t_k` of consecutive steps
/// `k`: exact ([`sin_cos`]) at step 0, every [`Phasor3::ANCHOR`]-th step and after any
/// jump, in between by one rotation per step (`s' = s cos(omega dt) + c sin(omega dt)`,
/// `c' = c cos(omega dt) - s sin(omega dt)`: four multiplications and two additions
/// instead of a `sin_cos`). Between anchors the values differ from the exact ones by
/// the rounding of the rotations (under 1e-14) and by that of the exact evaluation's
/// own argument `omega t + phase` (a few ulp of it, which the rotation does not
/// have): under 1e-14 + 4 eps |omega t + phase| (tested over 200000 steps); at an
/// anchor the values are the exact ones again, so the error does not grow with the
/// length of an episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(crate) struct Phasor3 {
    /// The step the values are for (`None`: none yet).
    step: Option<u64>,
    sin: Vector3<f64>,
    cos: Vector3<f64>,
    /// `sin(omega_j dt)`, `cos(omega_j dt)`: constants of the episode, rebuilt
    /// ([`Phasor3::new`]) rather than saved.
    #[serde(skip)]
    rot_sin: Vector3<f64>,
    #[serde(skip)]
    rot_cos: Vector3<f64>,
}

impl Phasor3 {
    /// Steps between two exact evaluations.
    pub(crate) const ANCHOR: u64 = 64;

    /// A phasor for angular frequencies `omega` and step `dt`, with no values yet.
    pub(crate) fn new(omega: &Vector3<f64>, dt: f64) -> Self {
        let mut p = Self::default();
        p.set_step(omega, dt);
        p
    }

    /// Rebuild the rotation constants (after a saved state is decoded), keeping the values.
    pub(crate) fn set_step(&mut self, omega: &Vector3<f64>, dt: f64) {
        for j in 0..3 {
            (self.rot_sin[j], self.rot_cos[j]) = sin_cos(omega[j] * dt);
        }
    }

    /// Whether the saved values are ones a phasor can hold: finite, and within
    /// rounding of `[-1, 1]` (a decoded state is checked with it).
    pub(crate) fn is_plausible(&self) -> bool {
        self.sin.iter().chain(self.cos.iter()).all(|x| x.abs() <= 1.0 + 1e-9)
    }

    /// `(sin, cos)` of `omega t + phase` at step `step`, whose time is `t`: the values
    /// held if they are for `step`, one rotation on if they are for `step - 1` (and
    /// `step` is no anchor), else exact.
    #[inline]
    pub(crate) fn at(
        &mut self,
        step: u64,
        t: f64,
        omega: &Vector3<f64>,
        phase: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        if self.step != Some(step) {
            if step % Self::ANCHOR != 0 && self.step.is_some_and(|k| k.wrapping_add(1) == step) {
                let (s, c) = (self.sin, self.cos);
                self.sin = s.component_mul(&self.rot_cos) + c.component_mul(&self.rot_sin);
                self.cos = c.component_mul(&self.rot_cos) - s.component_mul(&self.rot_sin);
            } else {
                for j in 0..3 {
                    (self.sin[j], self.cos[j]) = sin_cos(omega[j] * t + phase[j]);
                }
            }
            self.step = Some(step);
        }
        (self.sin, self.cos)
    }
}

#[cfg(test)]
mod tests {
    use super::Phasor3;
    use crate::math::sin_cos;
    use nalgebra::Vector3;

    #[test]
    fn rotated_values_stay_within_rounding_of_the_exact_ones_and_anchors_are_exact() {
        let dt = 1e-3;
        let omega = Vector3::new(1.0, 1.4, 37.3);
        let phase = Vector3::new(0.0, 2.5, -1.1);
        let mut p = Phasor3::new(&omega, dt);
        let mut worst = 0.0f64;
        for k in 0..200_000u64 {
            let t = k as f64 * dt;
            let (s, c) = p.at(k, t, &omega, &phase);
            for j in 0..3 {
                let arg = omega[j] * t + phase[j];
                let (es, ec) = sin_cos(arg);
                let err = (s[j] - es).abs().max((c[j] - ec).abs());
                assert!(err < 1e-14 + 4.0 * f64::EPSILON * arg.abs(), "step {k}, joint {j}: {err}");
                worst = worst.max(err);
                if k % Phasor3::ANCHOR == 0 {
                    assert_eq!((s[j].to_bits(), c[j].to_bits()), (es.to_bits(), ec.to_bits()), "anchor {k}");
                }
            }
        }
        assert!(worst > 0.0, "the rotations do round (the test would not see a broken anchor)");
    }

    #[test]
    fn a_repeated_or_skipped_step_is_not_rotated_blindly() {
        let (dt, omega, phase) = (1e-3, Vector3::new(3.0, 0.5, 2.0), Vector3::new(0.1, 0.2, 0.3));
        let mut p = Phasor3::new(&omega, dt);
        let first = p.at(5, 5.0 * dt, &omega, &phase);
        assert_eq!(p.at(5, 5.0 * dt, &omega, &phase), first, "the same step twice: the same values");
        let (s, _) = p.at(9, 9.0 * dt, &omega, &phase);
        assert_eq!(s[0], sin_cos(omega[0] * 9.0 * dt + phase[0]).0, "a jump is evaluated exactly");
        assert!(p.is_plausible());
        p.sin[1] = 1.5;
        assert!(!p.is_plausible(), "no rotation reaches |sin| = 1.5");
        p.cos[2] = f64::NAN;
        p.sin[1] = 0.0;
        assert!(!p.is_plausible(), "nor NaN");
    }
}

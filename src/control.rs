//! Computed-torque control with the nominal model (paper eq. 16) and fault
//! accommodation (paper eq. 17).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{positive_at_most, Result, MAX_SETTING};

/// The largest actuator torque limit accepted (N m, N).
pub const MAX_TORQUE: f64 = 1e9;
use crate::math::clamp;
use crate::plant::Terms;

/// Controller gains and actuator limits. `Default`: `kp = 100`, `kd = 20` per joint,
/// torque limits (60 N m, 40 N m, 40 N).
///
/// The gains are given as positive magnitudes; the paper's negative-definite
/// `Kp = -kp`, `Kd = -kd` act on the error `q - q_d`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControlConfig {
    /// Position gain magnitude per joint (1/s²), `> 0`.
    pub kp: Vector3<f64>,
    /// Velocity gain magnitude per joint (1/s), `> 0`.
    pub kd: Vector3<f64>,
    /// Actuator torque/force limit per joint, `> 0`.
    pub tau_max: Vector3<f64>,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self { kp: Vector3::repeat(100.0), kd: Vector3::repeat(20.0), tau_max: Vector3::new(60.0, 40.0, 40.0) }
    }
}

impl ControlConfig {
    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        for j in 0..3 {
            positive_at_most(&format!("kp[{j}]"), self.kp[j], MAX_SETTING)?;
            positive_at_most(&format!("kd[{j}]"), self.kd[j], MAX_SETTING)?;
            positive_at_most(&format!("tau_max[{j}]"), self.tau_max[j], MAX_TORQUE)?;
        }
        Ok(())
    }

    /// Eq. 16: `tau0 = M (Kp (q - q_d) + Kd (q' - q_d') + q_d'') + V + G` with the
    /// nominal terms evaluated at the measured state.
    #[inline]
    pub fn computed_torque(
        &self,
        terms: &Terms,
        pos_err: &Vector3<f64>,
        vel_err: &Vector3<f64>,
        qdd_d: &Vector3<f64>,
    ) -> Vector3<f64> {
        let u = qdd_d - self.kp.component_mul(pos_err) - self.kd.component_mul(vel_err);
        terms.mul(&u) + terms.bias()
    }
}

/// Eq. 17: `tau = (I - diag H)⁻¹ (tau0 + f̂_theta)`.
#[inline]
pub fn accommodate(tau0: &Vector3<f64>, h: &Vector3<f64>, f_hat: &Vector3<f64>) -> Vector3<f64> {
    (tau0 + f_hat).component_div(&(Vector3::repeat(1.0) - h))
}

/// Clamp a torque to `±tau_max`.
#[inline]
pub fn saturate(tau: &Vector3<f64>, tau_max: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(
        clamp(tau[0], -tau_max[0], tau_max[0]),
        clamp(tau[1], -tau_max[1], tau_max[1]),
        clamp(tau[2], -tau_max[2], tau_max[2]),
    )
}

//! What an environment reports besides its observation (ground truth and diagnostics),
//! declared once. The single env's `info` dict is every row of the `info_fields!`
//! table; the batched env's ground-truth buffer is the rows marked `batch`, in table
//! order ([`truth_fields`], [`TRUTH_DIM`]). Python reads both through `_core`.
//!
//! A new info key is one row here. Event times are `+inf` until the event happens.

use nalgebra::Vector3;

use crate::env::Env;
use crate::faults::{Profile, MAX_FAULTS};

/// How an info value is typed for Python.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InfoKind {
    /// Floats (`np.float64`).
    Float,
    /// Flags (`np.bool_`; 0/1 in the float truth buffer).
    Flag,
    /// Integers (`np.int64`).
    Int,
}

impl InfoKind {
    /// `"float"`, `"flag"` or `"int"`.
    pub fn name(self) -> &'static str {
        match self {
            InfoKind::Float => "float",
            InfoKind::Flag => "flag",
            InfoKind::Int => "int",
        }
    }
}

/// One info key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InfoField {
    /// Key in `info`.
    pub name: &'static str,
    /// Value type.
    pub kind: InfoKind,
    /// Shape of the value (`&[]` for a scalar).
    pub shape: &'static [usize],
    /// Part of the batched env's ground-truth buffer.
    pub batch: bool,
    /// One-line description.
    pub doc: &'static str,
}

impl InfoField {
    /// Number of entries.
    pub const fn len(&self) -> usize {
        let mut n = 1;
        let mut i = 0;
        while i < self.shape.len() {
            n *= self.shape[i];
            i += 1;
        }
        n
    }

    /// False (every field has at least one entry).
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A value written into a row of floats.
trait Put {
    fn put(self, out: &mut [f64]);
}
impl Put for f64 {
    fn put(self, out: &mut [f64]) {
        out[0] = self;
    }
}
impl Put for bool {
    fn put(self, out: &mut [f64]) {
        out[0] = if self { 1.0 } else { 0.0 };
    }
}
impl Put for Vector3<f64> {
    fn put(self, out: &mut [f64]) {
        out.copy_from_slice(self.as_slice());
    }
}
impl Put for [bool; 3] {
    fn put(self, out: &mut [f64]) {
        for (o, b) in out.iter_mut().zip(self) {
            *o = if b { 1.0 } else { 0.0 };
        }
    }
}
impl Put for [f64; MAX_FAULTS] {
    fn put(self, out: &mut [f64]) {
        out.copy_from_slice(&self);
    }
}
impl Put for [[f64; 5]; MAX_FAULTS] {
    fn put(self, out: &mut [f64]) {
        for (o, row) in out.chunks_exact_mut(5).zip(self) {
            o.copy_from_slice(&row);
        }
    }
}

/// The time of an event, `+inf` while it has not happened.
fn when(t: Option<f64>) -> f64 {
    t.unwrap_or(f64::INFINITY)
}

/// The episode's faults, one row per slot `[kind, joint, magnitude, onset, profile]`
/// (codes index `FaultKind::ALL` and `Profile::NAMES`), unused slots `[-1, -1, 0, inf, -1]`.
fn fault_rows(env: &Env) -> [[f64; 5]; MAX_FAULTS] {
    let mut rows = [[-1.0, -1.0, 0.0, f64::INFINITY, -1.0]; MAX_FAULTS];
    for (row, f) in rows.iter_mut().zip(env.sim().scenario().faults.iter()) {
        let profile = Profile::NAMES.iter().position(|n| *n == f.profile.name()).unwrap_or(0);
        *row = [f.kind.index() as f64, f.joint as f64, f.magnitude, f.onset, profile as f64];
    }
    rows
}

macro_rules! info_fields {
    (($env:ident, $s:ident); $($name:literal: $kind:ident $shape:tt $(batch $batch:tt)? = $value:expr, $doc:literal;)*) => {
        /// Every info key, in table order.
        pub const INFO_FIELDS: &[InfoField] = &[
            $(InfoField { name: $name, kind: InfoKind::$kind, shape: &$shape, batch: info_fields!(@batch $($batch)?), doc: $doc },)*
        ];

        /// Write every info value of `env` into `out` (the fields' entries back to back,
        /// [`INFO_LEN`] floats), or only the batch rows when `batch_only`.
        pub(crate) fn write_info($env: &Env, out: &mut [f64], batch_only: bool) {
            let $s = $env.sim();
            let mut at = 0;
            let mut k = 0;
            $(
                let f = &INFO_FIELDS[k];
                k += 1;
                if !batch_only || f.batch {
                    let n = f.len();
                    Put::put($value, &mut out[at..at + n]);
                    at += n;
                }
            )*
            let _ = (at, k);
        }
    };
    (@batch) => { false };
    (@batch $b:tt) => { $b };
}

info_fields! { (env, s);
    "time": Float [] batch true = s.time(), "simulation time (s)";
    "healthy": Flag [] = s.scenario().faults.is_empty(), "the episode has no fault";
    "fault_active": Flag [] batch true = s.scenario().faults.first_onset().is_some_and(|t0| s.time() >= t0), "a fault has begun";
    "fault_onset": Float [] batch true = when(s.scenario().faults.first_onset()), "earliest fault onset (s)";
    "fault_activation": Float [MAX_FAULTS] batch true = s.scenario().faults.activation().map(when),
        "when each fault slot first acted: its torque or its sensor error first nonzero (s); inf while it has not, or for an unused slot";
    "fault_joints": Flag [3] batch true = s.scenario().faults.onset_mask(f64::INFINITY), "joints with a fault (at any time of the episode)";
    "faults": Float [MAX_FAULTS, 5] = fault_rows(env), "the faults: rows [kind, joint, magnitude, onset, profile], unused rows kind -1 (scara_fault.decode_faults)";
    "true_fault_torque": Float [3] batch true = s.true_fault_torque(), "the fault's effect as a joint torque now (N m, N m, N)";
    "alarm_time": Float [] batch true = when(s.alarm().time), "first crossing of any residual's threshold (s)";
    "alarm_joints": Flag [3] = s.alarm().joints, "joints whose residual raised the alarm";
    "alarm_time_velocity": Float [] batch true = when(s.alarm_adaptive().time), "first crossing of the velocity residual's adaptive threshold (s)";
    "alarm_time_fixed": Float [] = when(s.alarm_fixed().time), "first crossing of the fixed velocity threshold (s)";
    "alarm_time_torque": Float [] batch true = when(s.alarm_torque().time), "first crossing of the torque residual's bound (s)";
    "alarm_time_kinematic": Float [] batch true = when(s.alarm_kinematic().time), "first crossing of the kinematic residual's threshold (s)";
    "detection_delay": Float [] = match (s.scenario().faults.first_onset(), s.alarm().time) {
        (Some(t0), Some(ta)) if ta >= t0 => ta - t0,
        _ => f64::INFINITY,
    }, "alarm_time - fault_onset (inf without a timely alarm)";
    "isolated_joint": Int [] batch true = s.decision().joint.map_or(-1.0, |j| j as f64), "isolation bank: the isolated joint, -1 while undecided";
    "isolated_category": Int [] batch true = if s.decision().joint.is_some() { f64::from(s.decision().category_code()) } else { 0.0 },
        "isolation bank: the category code (scara_fault.ISOLATED_CATEGORIES), 0 while undecided";
    "isolation_time": Float [] batch true = when(s.decision().joint_time), "when the bank isolated a joint (s)";
    "excluded_joints": Flag [3] = s.bank().excluded_joints(), "isolation bank: excluded single-joint hypotheses";
    "engaged": Flag [] batch true = s.engaged().0, "accommodation engaged";
    "engage_time": Float [] batch true = when(s.engaged().1), "when accommodation engaged (s)";
    "engaged_joints": Flag [3] batch true = s.engaged_joints(), "joints accommodation is engaged on";
    "adapt_time": Float [] = when(s.adapt_time()), "when the adaptive laws started (s)";
    "h_estimate": Float [3] = s.observer().h, "actuator-fault estimate H";
    "estimated_fault_torque": Float [3] batch true = s.estimated_fault_torque(), "the observer's estimate of the fault torque (N m, N m, N)";
    "residual": Float [3] = *s.residual(), "velocity residual e0";
    "threshold": Float [3] = *s.adaptive_threshold(), "adaptive threshold of e0";
    "kinematic_residual": Float [3] = *s.kinematic_residual(), "kinematic residual";
    "kinematic_threshold": Float [3] = *s.kinematic_threshold(), "kinematic threshold";
    "torque_residual": Float [3] = s.bank().torque_residual(), "torque-space residual";
    "torque_threshold": Float [3] = s.bank().torque_threshold(), "torque residual's healthy bound";
    "torque": Float [3] = *s.commanded_torque(), "commanded torque";
    "nominal_torque": Float [3] = *s.nominal_torque_now(), "nominal computed torque tau0";
    "q": Float [3] = s.state().q, "true joint positions";
    "qd": Float [3] = s.state().qd, "true joint velocities";
    "q_ref": Float [3] = s.reference_now().0, "reference positions";
    "qd_ref": Float [3] = s.reference_now().1, "reference velocities";
    "position_error": Float [3] = s.state().q - s.reference_now().0, "true position minus reference";
    "velocity_error": Float [3] = s.state().qd - s.reference_now().1, "true velocity minus reference";
    "tracking_sq": Float [3] batch true = env.last_report().track_sq, "mean squared tracking error over the last step";
    "diverged": Flag [] batch true = s.termination().is_some(), "the simulation diverged (the episode terminated)";
    "plant_l": Float [3] batch true = { let p = s.scenario().plant; Vector3::new(p.l1, p.l2, p.l3) }, "the true plant drawn for this episode: lengths l1, l2, l3 (m)";
    "plant_m": Float [3] batch true = { let p = s.scenario().plant; Vector3::new(p.m1, p.m2, p.m3) }, "the true plant: masses m1, m2, m3 incl. payload (kg)";
    "plant_viscous": Float [3] batch true = s.scenario().uncertainty.viscous, "the true plant: unmodelled viscous friction per joint";
    "plant_coulomb": Float [3] batch true = s.scenario().uncertainty.coulomb, "the true plant: unmodelled Coulomb friction per joint";
    "plant_disturbance": Float [3] batch true = s.scenario().uncertainty.disturbance, "the true plant: disturbance amplitude per joint";
}

/// Total entries of every info field.
pub const INFO_LEN: usize = {
    let mut n = 0;
    let mut i = 0;
    while i < INFO_FIELDS.len() {
        n += INFO_FIELDS[i].len();
        i += 1;
    }
    n
};

/// The fields of the batched env's ground-truth buffer, in column order.
pub fn truth_fields() -> impl Iterator<Item = &'static InfoField> {
    INFO_FIELDS.iter().filter(|f| f.batch)
}

/// Number of ground-truth columns (the `batch` fields' entries).
pub const TRUTH_DIM: usize = {
    let mut n = 0;
    let mut i = 0;
    while i < INFO_FIELDS.len() {
        if INFO_FIELDS[i].batch {
            n += INFO_FIELDS[i].len();
        }
        i += 1;
    }
    n
};

/// Write the ground truth of `env` (the batch fields, [`TRUTH_DIM`] floats) into `row`.
pub(crate) fn write_truth(env: &Env, row: &mut [f64]) {
    write_info(env, row, true);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_lengths_add_up() {
        let mut names: Vec<_> = INFO_FIELDS.iter().map(|f| f.name).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), INFO_FIELDS.len());
        assert_eq!(truth_fields().map(InfoField::len).sum::<usize>(), TRUTH_DIM);
        let env = Env::new(crate::EnvConfig::default()).unwrap();
        let mut all = [f64::NAN; INFO_LEN];
        write_info(&env, &mut all, false);
        assert!(all.iter().all(|x| !x.is_nan()));
        let mut truth = [f64::NAN; TRUTH_DIM];
        write_truth(&env, &mut truth);
        assert!(truth.iter().all(|x| !x.is_nan()));
    }
}

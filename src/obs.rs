//! The observation fields, declared once, and each role's layout of them (the role
//! table in `crate::role` points here). The Python package reads them through
//! `_core.ROLES` (names, slices, units, descriptions), so the spaces, the docs and the
//! policies' field lookups all derive from this table.
//!
//! A new field is one row of `obs_fields!` (and its value in `Env::write_obs`); adding
//! it to a role is one entry in that role's list below.

macro_rules! obs_fields {
    ($($variant:ident => $name:literal, $len:literal, $unit:literal, $doc:literal;)*) => {
        /// One named block of observation entries.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum ObsField { $(#[doc = $doc] $variant,)* }

        impl ObsField {
            /// Every field, in declaration order.
            pub const ALL: &'static [ObsField] = &[$(ObsField::$variant,)*];
            /// The snake_case name.
            pub fn name(self) -> &'static str { match self { $(ObsField::$variant => $name,)* } }
            /// Number of entries (3 = one per joint).
            pub const fn width(self) -> usize { match self { $(ObsField::$variant => $len,)* } }
            /// Unit of the entries (per joint: revolute / revolute / prismatic).
            pub fn unit(self) -> &'static str { match self { $(ObsField::$variant => $unit,)* } }
            /// One-line description.
            pub fn doc(self) -> &'static str { match self { $(ObsField::$variant => $doc,)* } }
        }
    };
}

obs_fields! {
    Residual => "residual", 3, "rad/s, rad/s, m/s", "velocity residual e0 = v_hat - q'_measured";
    Threshold => "threshold", 3, "rad/s, rad/s, m/s", "adaptive threshold e0_bar of the velocity residual";
    PositionError => "position_error", 3, "rad, rad, m", "measured position minus reference";
    VelocityError => "velocity_error", 3, "rad/s, rad/s, m/s", "measured velocity minus reference";
    KinematicResidual => "kinematic_residual", 3, "rad, rad, m", "kinematic residual r = q_measured - q_hat (position vs integrated velocity)";
    KinematicThreshold => "kinematic_threshold", 3, "rad, rad, m", "threshold r_bar of the kinematic residual";
    TorqueResidual => "torque_residual", 3, "N m, N m, N", "torque-space residual zeta (filtered unexplained joint torque)";
    TorqueThreshold => "torque_threshold", 3, "N m, N m, N", "healthy bound of the torque residual";
    PeakResidual => "peak_residual", 3, "rad/s, rad/s, m/s", "largest abs(e0) during the last step";
    PeakRatio => "peak_ratio", 3, "1", "largest abs(e0) / e0_bar during the last step";
    PeakTorqueRatio => "peak_torque_ratio", 3, "1", "largest abs(zeta) / zeta_bound during the last step";
    PeakKinematicRatio => "peak_kinematic_ratio", 3, "1", "largest abs(r) / r_bar during the last step";
    ExcludedJoints => "excluded_joints", 3, "0/1", "isolation bank: joints whose single-joint fault hypothesis is excluded";
    IsolatedJoint => "isolated_joint", 3, "0/1", "isolation bank: one-hot of the isolated joint (all 0 while undecided)";
    IsolatedCategory => "isolated_category", 3, "0/1", "isolation bank: one-hot actuator / component / sensor (all 0 while undecided)";
    Engaged => "engaged", 1, "0/1", "accommodation engaged";
    EngagedJoints => "engaged_joints", 3, "0/1", "accommodation engaged per joint";
    HEstimate => "h_estimate", 3, "1", "actuator-fault estimate H";
    FHat => "f_hat", 3, "N m, N m, N", "component-fault estimate f_hat of the RBF networks";
    NominalTorque => "nominal_torque", 3, "N m, N m, N", "nominal computed torque tau0 (eq. 16)";
    Adapting => "adapting", 1, "0/1", "the adaptive laws run";
    MeasuredPosition => "measured_position", 3, "rad, rad, m", "measured joint position q_measured (with the sensor faults and noise)";
    MeasuredVelocity => "measured_velocity", 3, "rad/s, rad/s, m/s", "measured joint velocity q'_measured";
    ReferencePosition => "reference_position", 3, "rad, rad, m", "reference position q_d";
    ReferenceVelocity => "reference_velocity", 3, "rad/s, rad/s, m/s", "reference velocity q_d'";
    ReferenceAcceleration => "reference_acceleration", 3, "rad/s^2, rad/s^2, m/s^2", "reference acceleration q_d''";
    CommandedTorque => "commanded_torque", 3, "N m, N m, N", "torque the controller commanded in the last physics step (within tau_max; before any actuator fault acts on it)";
}

/// Which observation an env gives its agent (config key `observation`). The episodes,
/// rewards and infos do not depend on it: only what the agent reads does.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Observation {
    /// The observer's residuals and thresholds, the last step's peaks and the isolation
    /// bank's diagnosis (the controller: the adaptive laws' estimates): what the analytic
    /// FTC reads.
    #[default]
    Diagnostic,
    /// Only the measurements, the reference and the commanded torque (and the agent's
    /// own engagement): no observer, threshold or isolation output, so an agent detects
    /// by itself ("RL alone"); the analytic FTC cannot run on it.
    Measurements,
    /// [`Observation::Measurements`] plus the tracking errors `q - q_d` and
    /// `q' - q_d'` (their differences, computed so that a network need not learn to
    /// subtract two large inputs): still no model, observer or threshold.
    MeasurementsAndErrors,
}

impl Observation {
    /// Every variant, in declaration order.
    pub const ALL: &'static [Observation] =
        &[Observation::Diagnostic, Observation::Measurements, Observation::MeasurementsAndErrors];

    /// The name the config key takes.
    pub fn name(self) -> &'static str {
        match self {
            Observation::Diagnostic => "diagnostic",
            Observation::Measurements => "measurements",
            Observation::MeasurementsAndErrors => "measurements_and_errors",
        }
    }

    /// Parse a name.
    pub fn from_name(name: &str) -> Result<Self> {
        Self::ALL.iter().copied().find(|o| o.name() == name).ok_or_else(|| Error::Unknown {
            what: "observation",
            given: name.into(),
            expected: Self::ALL.iter().map(|o| o.name()).collect::<Vec<_>>().join(", "),
        })
    }
}

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use ObsField::*;

/// `&[...]` of the residuals and thresholds every role observes, then `$rest`.
macro_rules! with_residuals {
    ($($rest:ident),*) => {
        &[
            Residual,
            Threshold,
            PositionError,
            VelocityError,
            KinematicResidual,
            KinematicThreshold,
            TorqueResidual,
            TorqueThreshold,
            $($rest),*
        ]
    };
}

/// The residuals, then what a supervising role sees of the last step and of the
/// isolation bank, then `$rest`.
macro_rules! with_diagnosis {
    ($($rest:ident),*) => {
        with_residuals!(
            PeakResidual,
            PeakRatio,
            PeakTorqueRatio,
            PeakKinematicRatio,
            ExcludedJoints,
            IsolatedJoint,
            IsolatedCategory,
            $($rest),*
        )
    };
}

/// The supervisor's observation.
pub(crate) const SUPERVISOR_FIELDS: &[ObsField] = with_diagnosis!(Engaged);
/// The isolator's observation.
pub(crate) const ISOLATOR_FIELDS: &[ObsField] = with_diagnosis!(EngagedJoints);
/// The controller's observation.
pub(crate) const CONTROLLER_FIELDS: &[ObsField] = with_residuals!(HEstimate, FHat, NominalTorque, Adapting);

/// `&[...]` of what the arm's sensors and the trajectory generator give, then `$rest`
/// (`observation = "measurements"`).
macro_rules! measurements {
    ($($rest:ident),*) => {
        &[
            MeasuredPosition,
            MeasuredVelocity,
            ReferencePosition,
            ReferenceVelocity,
            ReferenceAcceleration,
            CommandedTorque,
            $($rest),*
        ]
    };
}

/// The supervisor's observation without the observer (`observation = "measurements"`).
pub(crate) const SUPERVISOR_MEASUREMENTS: &[ObsField] = measurements!(Engaged);
/// The isolator's observation without the observer.
pub(crate) const ISOLATOR_MEASUREMENTS: &[ObsField] = measurements!(EngagedJoints);
/// The controller's observation without the observer.
pub(crate) const CONTROLLER_MEASUREMENTS: &[ObsField] = measurements!();
/// The supervisor's observation without the observer, with the tracking errors.
pub(crate) const SUPERVISOR_WITH_ERRORS: &[ObsField] = measurements!(PositionError, VelocityError, Engaged);
/// The isolator's observation without the observer, with the tracking errors.
pub(crate) const ISOLATOR_WITH_ERRORS: &[ObsField] = measurements!(PositionError, VelocityError, EngagedJoints);
/// The controller's observation without the observer, with the tracking errors.
pub(crate) const CONTROLLER_WITH_ERRORS: &[ObsField] = measurements!(PositionError, VelocityError);

/// Number of entries of a list of fields.
pub(crate) const fn obs_len(fields: &[ObsField]) -> usize {
    let mut n = 0;
    let mut i = 0;
    while i < fields.len() {
        n += fields[i].width();
        i += 1;
    }
    n
}

//! The stages of a physics step ([`Stage`]) and where a stepping function marks their
//! ends (`Laps`): the one list the single step, the lanes driver and the profiler
//! ([`crate::profile`]) share.

/// The stages of a physics step, in the order they run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stage {
    /// Engagement, computed-torque controller, saturation, actuator faults, disturbance.
    Control,
    /// Torque- and acceleration-error bounds at the measured state and the held torque.
    StartBounds,
    /// RK4 of the true arm with friction and component faults.
    Plant,
    /// End stops, reference, divergence check, measurement noise, sensor faults.
    Sensors,
    /// Nominal dynamics at the measured state, its bounds and the coupling bound.
    ModelSide,
    /// Observer (and adaptive laws), kinematic residual, thresholds, alarms.
    Detection,
    /// Isolation bank: filters, exclusion tests, fits, torque alarm.
    Isolation,
    /// The period's tracking error and residual peaks.
    Report,
}

impl Stage {
    /// Every stage, in the order they run.
    pub const ALL: [Stage; 8] = [
        Stage::Control,
        Stage::StartBounds,
        Stage::Plant,
        Stage::Sensors,
        Stage::ModelSide,
        Stage::Detection,
        Stage::Isolation,
        Stage::Report,
    ];

    /// The stage's short name (`"start bounds"`).
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Control => "control",
            Stage::StartBounds => "start bounds",
            Stage::Plant => "plant",
            Stage::Sensors => "sensors",
            Stage::ModelSide => "model side",
            Stage::Detection => "detection",
            Stage::Isolation => "isolation",
            Stage::Report => "report",
        }
    }

    /// What the stage holds.
    pub const fn what(self) -> &'static str {
        match self {
            Stage::Control => "engagement, computed-torque controller, saturation, actuator faults, disturbance",
            Stage::StartBounds => "torque- and acceleration-error bounds at the measured state and the held torque",
            Stage::Plant => "RK4 of the true arm with friction and component faults",
            Stage::Sensors => "end stops, reference, divergence check, measurement noise, sensor faults",
            Stage::ModelSide => "nominal dynamics at the measured state, its bounds and the coupling bound",
            Stage::Detection => "observer (and adaptive laws), kinematic residual, thresholds, alarms",
            Stage::Isolation => "isolation bank: filters, exclusion tests, fits, torque alarm",
            Stage::Report => "the period's tracking error and residual peaks",
        }
    }
}

/// `(name, what)` of every stage, in [`Stage::ALL`]'s order.
pub const STAGES: [(&str, &str); 8] = {
    let mut out = [("", ""); 8];
    let mut i = 0;
    while i < Stage::ALL.len() {
        out[i] = (Stage::ALL[i].name(), Stage::ALL[i].what());
        i += 1;
    }
    out
};

/// Where a stepping function marks the end of each [`Stage`]: [`NoLaps`] (the normal
/// path: nothing, inlined away) or the profiler's lap counter
/// ([`crate::profile`]), which charges the ticks since the previous mark to the stage.
pub(crate) trait Laps {
    /// The stage `stage` ends now.
    fn lap(&mut self, stage: Stage);
    /// `n` physics steps (of as many sims) ended.
    fn steps(&mut self, n: u64);
}

/// [`Laps`] that does nothing.
pub(crate) struct NoLaps;

impl Laps for NoLaps {
    #[inline(always)]
    fn lap(&mut self, _stage: Stage) {}
    #[inline(always)]
    fn steps(&mut self, _n: u64) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_are_listed_once_in_order() {
        for (i, s) in Stage::ALL.iter().enumerate() {
            assert_eq!(*s as usize, i, "{s:?}");
            assert_eq!(STAGES[i], (s.name(), s.what()));
        }
    }
}

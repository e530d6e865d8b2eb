//! Fault models: what goes wrong, on which joint, when, and how strongly.
//!
//! The paper's fault term (eqs. 2-6) is `beta(P - p) [f_theta(q, q') + f_tau(tau)]`,
//! entering the plant as `M q'' + V + G + mu + F = tau`. Here a fault is one
//! [`Fault`]: a [`FaultKind`] acting on one joint with a magnitude, switched on by a
//! time/state [`Profile`] (`beta` in `[0, 1]`). Up to [`MAX_FAULTS`] act at once.
//!
//! | class | kinds | effect on joint `j` (`b` = profile, `a` = magnitude) |
//! |---|---|---|
//! | component | `viscous` | force `b a q'_j` |
//! | component | `coulomb` | force `b a sgn_s(q'_j)` (smoothed sign, see [`smooth_sign`]) |
//! | component | `stribeck` | force `b (a + 0.5 a exp(-(q'_j/v_s)²)) sgn_s(q'_j)`, `v_s` = [`STRIBECK_VELOCITY`] = 0.1 |
//! | component | `misbalance` | force `b a cos(q_j)` (revolute), `b a` (prismatic) |
//! | actuator | `actuator_gain` | applied torque `(1 - b a) tau_j`, `-1 < a < 1` (the paper's `f = a tau`) |
//! | actuator | `actuator_bias` | applied torque `tau_j + b a` |
//! | actuator | `actuator_lock` | applied torque blends to the value held at onset |
//! | actuator | `actuator_saturation` | applied torque clipped to `a` times the torque limit |
//! | sensor | `sensor_bias` | measured `q_j + b a` |
//! | sensor | `sensor_drift` | measured `q_j + b a (t - onset)` |
//! | sensor | `sensor_stuck` | measured `q_j`, `q'_j` frozen at onset |
//! | sensor | `sensor_noise` | measured `q'_j` + Gaussian noise of std `b a` |

use std::cell::Cell;

use nalgebra::Vector3;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{in_range, non_negative, positive, Error, Result};
use crate::math;

/// Maximum number of simultaneous faults in one scenario.
pub const MAX_FAULTS: usize = 4;

/// Velocity (rad/s or m/s) below which Coulomb-type friction is smoothed.
pub const COULOMB_SMOOTHING: f64 = 0.01;

/// The Stribeck velocity `v_s` (rad/s or m/s): the width of a Stribeck fault's bump
/// `0.5 a exp(-(q'/v_s)²)` above its Coulomb level.
pub const STRIBECK_VELOCITY: f64 = 0.1;

/// The smoothed sign `v / sqrt(v² + eps²)` with `eps = COULOMB_SMOOTHING`: odd,
/// monotone, `±1` far from zero, slope `1/eps` at zero (no chattering).
#[inline(always)]
pub fn smooth_sign<R: crate::math::Real>(v: R) -> R {
    v.div((v * v + R::splat(COULOMB_SMOOTHING * COULOMB_SMOOTHING)).sqrt())
}

/// Which part of the system a fault affects.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum FaultClass {
    /// Extra joint force depending on the state (friction, misbalance).
    Component,
    /// A change between the commanded and the applied torque.
    Actuator,
    /// A change between the true and the measured state.
    Sensor,
}

/// The snake_case name of a fault class (`"component"`, `"actuator"`, `"sensor"`).
pub fn class_name(c: FaultClass) -> &'static str {
    match c {
        FaultClass::Component => "component",
        FaultClass::Actuator => "actuator",
        FaultClass::Sensor => "sensor",
    }
}

macro_rules! fault_kinds {
    ($($variant:ident => $name:literal, $class:ident, sample [$lo:expr, $hi:expr], valid [$vmin:expr, $vmax:expr],
        $($flag:ident)|*, $unit:literal;)*) => {
        /// The kind of a fault. Names (for Python and for scenarios) are snake_case.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
        pub enum FaultKind { $(#[doc = $name] $variant,)* }

        impl FaultKind {
            /// Every kind, in a fixed order (the order of the bit mask in
            /// [`crate::SamplerConfig`] and of the codes in `info["faults"]`).
            pub const ALL: &'static [FaultKind] = &[$(FaultKind::$variant,)*];

            /// The snake_case name.
            pub fn name(self) -> &'static str {
                match self { $(FaultKind::$variant => $name,)* }
            }

            /// The class this kind belongs to.
            pub fn class(self) -> FaultClass {
                match self { $(FaultKind::$variant => FaultClass::$class,)* }
            }

            /// The magnitude range sampled by the randomised scenario sampler (units of
            /// the table in the module docs), for revolute joints; prismatic joint 3 uses
            /// the same numbers in N and m.
            pub fn default_magnitude(self) -> (f64, f64) {
                match self { $(FaultKind::$variant => ($lo, $hi),)* }
            }

            /// The magnitudes a fault of this kind may have (both ends included).
            pub fn valid_magnitude(self) -> (f64, f64) {
                match self { $(FaultKind::$variant => ($vmin, $vmax),)* }
            }

            /// True for the kinds whose sign is meaningful and is randomised by the samplers.
            pub fn signed(self) -> bool {
                match self { $(FaultKind::$variant => false $(|| fault_kinds!(@is signed $flag))*,)* }
            }

            /// False for the kinds whose magnitude is a fixed 1 (a lock, a stuck sensor):
            /// a magnitude scale does not apply to them.
            pub fn scaled(self) -> bool {
                match self { $(FaultKind::$variant => !(false $(|| fault_kinds!(@is fixed $flag))*),)* }
            }

            /// Unit of the magnitude, revolute joints | prismatic joint.
            pub fn unit(self) -> &'static str {
                match self { $(FaultKind::$variant => $unit,)* }
            }
        }
    };
    (@is signed signed) => { true };
    (@is fixed fixed) => { true };
    (@is $want:ident $other:ident) => { false };
}

// One row per kind: class, the sampled magnitude range, the valid range, flags
// (`signed`: either sign, flipped at random by the samplers; `fixed`: magnitude 1,
// never scaled; `plain`: neither) and the magnitude's unit. A new kind is one row here
// plus its effect in `Fault::force`, `FaultSet::actuate` or `FaultSet::sense`.
fault_kinds! {
    Viscous => "viscous", Component, sample [2.0, 6.0], valid [0.0, f64::INFINITY], plain, "N m s/rad | N s/m";
    Coulomb => "coulomb", Component, sample [1.0, 4.0], valid [0.0, f64::INFINITY], plain, "N m | N";
    Stribeck => "stribeck", Component, sample [1.0, 3.0], valid [0.0, f64::INFINITY], plain, "N m | N";
    Misbalance => "misbalance", Component, sample [1.0, 4.0], valid [f64::NEG_INFINITY, f64::INFINITY], signed, "N m | N";
    ActuatorGain => "actuator_gain", Actuator, sample [0.2, 0.6], valid [-0.99, 0.95], plain, "1";
    ActuatorBias => "actuator_bias", Actuator, sample [1.0, 4.0], valid [f64::NEG_INFINITY, f64::INFINITY], signed, "N m | N";
    ActuatorLock => "actuator_lock", Actuator, sample [1.0, 1.0], valid [f64::NEG_INFINITY, f64::INFINITY], fixed, "1";
    ActuatorSaturation => "actuator_saturation", Actuator, sample [0.05, 0.2], valid [0.0, 1.0], plain, "1 (fraction of tau_max)";
    SensorBias => "sensor_bias", Sensor, sample [0.01, 0.05], valid [f64::NEG_INFINITY, f64::INFINITY], signed, "rad | m";
    SensorDrift => "sensor_drift", Sensor, sample [0.02, 0.1], valid [f64::NEG_INFINITY, f64::INFINITY], signed, "rad/s | m/s";
    SensorStuck => "sensor_stuck", Sensor, sample [1.0, 1.0], valid [f64::NEG_INFINITY, f64::INFINITY], fixed, "1";
    SensorNoise => "sensor_noise", Sensor, sample [0.05, 0.2], valid [0.0, f64::INFINITY], plain, "rad/s | m/s (std)";
}

impl FaultKind {
    /// Parse a snake_case name.
    pub fn from_name(name: &str) -> Result<Self> {
        Self::ALL.iter().copied().find(|k| k.name() == name).ok_or_else(|| Error::Unknown {
            what: "fault kind",
            given: name.into(),
            expected: Self::ALL.iter().map(|k| k.name()).collect::<Vec<_>>().join(", "),
        })
    }

    /// Index of this kind in [`FaultKind::ALL`].
    pub fn index(self) -> usize {
        Self::ALL.iter().position(|&k| k == self).unwrap_or(0)
    }

    /// The magnitude rule every sampler uses: `base` (a value in
    /// [`FaultKind::default_magnitude`]) times `scale` for a scaled kind (1 for a fixed
    /// one), negated when `negative` and the kind is signed, clamped to
    /// [`FaultKind::valid_magnitude`].
    pub fn magnitude(self, base: f64, scale: f64, negative: bool) -> f64 {
        let mut m = if self.scaled() { base * scale } else { self.default_magnitude().0 };
        if negative && self.signed() {
            m = -m;
        }
        let (lo, hi) = self.valid_magnitude();
        m.clamp(lo, hi)
    }
}

/// Which state variable a region-activated fault watches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RegionVar {
    /// The joint position `q_j`.
    Position,
    /// The joint speed `|q'_j|`.
    Speed,
}

/// The time/state profile `beta(t, q, q')` of a fault, zero before `onset`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Profile {
    /// `beta = 1` from onset on.
    Abrupt,
    /// `beta = 1 - exp(-kappa (t - onset))` (kappa in 1/s, `> 0`).
    Incipient {
        /// Growth rate (1/s).
        kappa: f64,
    },
    /// On for the first `duty` fraction of every `period` seconds after onset.
    Intermittent {
        /// Window length (s), `> 0`.
        period: f64,
        /// Fraction of the window the fault is on, in `(0, 1]`.
        duty: f64,
    },
    /// The paper's general `beta(P - p)`: on while the watched variable lies in `[lo, hi]`.
    Region {
        /// Watched variable.
        var: RegionVar,
        /// Lower bound of the region.
        lo: f64,
        /// Upper bound of the region.
        hi: f64,
    },
}

impl Profile {
    /// Names accepted by [`Profile::from_name`].
    pub const NAMES: &'static [&'static str] = &["abrupt", "incipient", "intermittent", "region"];

    /// A profile of the given name with default shape parameters
    /// (incipient kappa = 2/s; intermittent 0.5 s at 50 %; region |q'| in [0.2, 10]).
    pub fn from_name(name: &str) -> Result<Self> {
        Ok(match name {
            "abrupt" => Profile::Abrupt,
            "incipient" => Profile::Incipient { kappa: 2.0 },
            "intermittent" => Profile::Intermittent { period: 0.5, duty: 0.5 },
            "region" => Profile::Region { var: RegionVar::Speed, lo: 0.2, hi: 10.0 },
            _ => {
                return Err(Error::Unknown {
                    what: "fault profile",
                    given: name.into(),
                    expected: Self::NAMES.join(", "),
                })
            }
        })
    }

    /// The snake_case name.
    pub fn name(&self) -> &'static str {
        match self {
            Profile::Abrupt => "abrupt",
            Profile::Incipient { .. } => "incipient",
            Profile::Intermittent { .. } => "intermittent",
            Profile::Region { .. } => "region",
        }
    }

    fn validate(&self) -> Result<()> {
        match *self {
            Profile::Abrupt => Ok(()),
            Profile::Incipient { kappa } => positive("kappa", kappa),
            Profile::Intermittent { period, duty } => {
                positive("period", period)?;
                in_range("duty", duty, f64::MIN_POSITIVE, 1.0)
            }
            Profile::Region { lo, hi, .. } => crate::error::ordered("region", lo, hi),
        }
    }
}

/// One fault: a kind on a joint with a magnitude, an onset time and a profile.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Fault {
    /// What goes wrong.
    pub kind: FaultKind,
    /// Joint index 0, 1 or 2.
    pub joint: usize,
    /// Magnitude `a` (see the module table for units).
    pub magnitude: f64,
    /// Onset time (s), `>= 0`.
    pub onset: f64,
    /// Time/state profile.
    pub profile: Profile,
}

impl Fault {
    /// An abrupt fault.
    pub fn abrupt(kind: FaultKind, joint: usize, magnitude: f64, onset: f64) -> Self {
        Self { kind, joint, magnitude, onset, profile: Profile::Abrupt }
    }

    /// Check joint, onset, magnitude and profile.
    pub fn validate(&self) -> Result<()> {
        if self.joint > 2 {
            return Err(Error::OutOfRange {
                name: "joint".into(),
                value: self.joint as f64,
                allowed: "0, 1 or 2".into(),
            });
        }
        non_negative("onset", self.onset)?;
        let (lo, hi) = self.kind.valid_magnitude();
        if !(self.magnitude.is_finite() && self.magnitude >= lo && self.magnitude <= hi) {
            let allowed = match (lo.is_finite(), hi.is_finite()) {
                (true, true) => format!("in [{lo}, {hi}] for {}", self.kind.name()),
                (true, false) => format!(">= {lo} for {}", self.kind.name()),
                _ => "finite".into(),
            };
            return Err(Error::OutOfRange { name: "magnitude".into(), value: self.magnitude, allowed });
        }
        self.profile.validate()
    }

    /// The profile value `beta` in `[0, 1]` at time `t` and state `(q, q')`.
    #[inline(always)]
    pub fn beta(&self, t: f64, q: &Vector3<f64>, qd: &Vector3<f64>) -> f64 {
        if t < self.onset {
            return 0.0;
        }
        match self.profile {
            Profile::Abrupt => 1.0,
            Profile::Incipient { kappa } => 1.0 - math::exp(-kappa * (t - self.onset)),
            Profile::Intermittent { period, duty } => {
                let phase = ((t - self.onset) / period).fract();
                if phase < duty {
                    1.0
                } else {
                    0.0
                }
            }
            Profile::Region { var, lo, hi } => {
                let p = match var {
                    RegionVar::Position => q[self.joint],
                    RegionVar::Speed => qd[self.joint].abs(),
                };
                if p >= lo && p <= hi {
                    1.0
                } else {
                    0.0
                }
            }
        }
    }

    /// A bound of `|d force / d q'_j|` of this fault's force on its joint over every
    /// speed, with `beta <= 1` (what [`crate::plant::substeps`] needs): `|a|` viscous,
    /// `|a| / eps` Coulomb (the smoothed sign's slope at zero), `1.5 |a| / eps +
    /// 0.5 |a| / v_s` Stribeck (the bump's own slope, `0.5 |a| (2 / v_s) max s e^{-s²}`,
    /// is below `0.429 |a| / v_s`), zero for a misbalance (no speed in it) and for every
    /// class that adds no force (named, as in `Fault::force`).
    pub fn damping_bound(&self) -> f64 {
        let a = self.magnitude.abs();
        match self.kind {
            FaultKind::Viscous => a,
            FaultKind::Coulomb => a / COULOMB_SMOOTHING,
            FaultKind::Stribeck => 1.5 * a / COULOMB_SMOOTHING + (0.5 / STRIBECK_VELOCITY) * a,
            FaultKind::Misbalance
            | FaultKind::ActuatorGain
            | FaultKind::ActuatorBias
            | FaultKind::ActuatorLock
            | FaultKind::ActuatorSaturation
            | FaultKind::SensorBias
            | FaultKind::SensorDrift
            | FaultKind::SensorStuck
            | FaultKind::SensorNoise => 0.0,
        }
    }

    /// The component force this fault adds on its joint (zero for other classes).
    #[inline]
    fn force(&self, q: f64, qd: f64) -> f64 {
        let a = self.magnitude;
        match self.kind {
            FaultKind::Viscous => a * qd,
            FaultKind::Coulomb => a * smooth_sign(qd),
            FaultKind::Stribeck => {
                let s = qd / STRIBECK_VELOCITY;
                (a + 0.5 * a * math::exp(-s * s)) * smooth_sign(qd)
            }
            FaultKind::Misbalance => {
                if self.joint == 2 {
                    a
                } else {
                    a * math::cos(q)
                }
            }
            // Every other class by name (no wildcard: a new kind must say what it does).
            FaultKind::ActuatorGain
            | FaultKind::ActuatorBias
            | FaultKind::ActuatorLock
            | FaultKind::ActuatorSaturation
            | FaultKind::SensorBias
            | FaultKind::SensorDrift
            | FaultKind::SensorStuck
            | FaultKind::SensorNoise => 0.0,
        }
    }
}

/// Values a fault captured at its onset (the held torque of a lock, the frozen reading
/// of a stuck sensor) and when it first acted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
struct Latch {
    captured: bool,
    a: f64,
    b: f64,
    /// The first time the fault's effect was nonzero: the start of the physics step
    /// whose applied torque it changed (actuator), whose RK4 stages saw its force (at
    /// the latest of the step's start and the onset; component), the measurement it
    /// changed (sensor).
    acted: Option<f64>,
}

/// Up to [`MAX_FAULTS`] faults, with the little state some of them keep.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FaultSet {
    faults: [Option<Fault>; MAX_FAULTS],
    latches: [Latch; MAX_FAULTS],
}

impl FaultSet {
    /// No faults: a healthy plant.
    pub fn healthy() -> Self {
        Self::default()
    }

    /// Build from a list of faults, validating each.
    pub fn new(faults: &[Fault]) -> Result<Self> {
        if faults.len() > MAX_FAULTS {
            return Err(Error::Shape { name: "faults".into(), got: faults.len(), expected: MAX_FAULTS });
        }
        let mut set = Self::default();
        for (slot, f) in set.faults.iter_mut().zip(faults) {
            f.validate()?;
            *slot = Some(*f);
        }
        Ok(set)
    }

    /// Build from slots sampled by the crate (each already valid).
    pub(crate) fn from_slots(faults: [Option<Fault>; MAX_FAULTS]) -> Self {
        Self { faults, latches: Default::default() }
    }

    /// The faults in this set.
    pub fn iter(&self) -> impl Iterator<Item = &Fault> {
        self.faults.iter().flatten()
    }

    /// Number of faults.
    pub fn len(&self) -> usize {
        self.iter().count()
    }

    /// True for a healthy scenario.
    pub fn is_empty(&self) -> bool {
        self.faults[0].is_none()
    }

    /// Forget latched onset values (at the start of an episode).
    pub fn clear_latches(&mut self) {
        self.latches = Default::default();
    }

    /// When each fault slot first acted (its torque or its sensor error first
    /// nonzero), `None` while it has not (or for an unused slot). A fault may never act:
    /// an actuator saturation whose limit is never reached, a region the state never
    /// enters.
    pub fn activation(&self) -> [Option<f64>; MAX_FAULTS] {
        self.latches.map(|l| l.acted)
    }

    /// The joints of the faults that have acted so far.
    pub fn acted_joints(&self) -> [bool; 3] {
        let mut out = [false; 3];
        for (latch, fault) in self.latches.iter().zip(&self.faults) {
            if let (Some(_), Some(f)) = (latch.acted, fault) {
                out[f.joint] = true;
            }
        }
        out
    }

    /// The earliest time any fault acted, or `None` while none has.
    pub fn first_activation(&self) -> Option<f64> {
        self.latches.iter().filter_map(|l| l.acted).reduce(f64::min)
    }

    /// Record that the faults in `bits` (bit `i`: slot `i`) acted during the physics
    /// step that started at `t` ([`FaultSet::component_force_noting`]): at `t`, or at
    /// the fault's onset when that lies inside the step (an RK4 stage after it saw the
    /// force).
    #[inline]
    pub(crate) fn mark_acted(&mut self, bits: u8, t: f64) {
        if bits == 0 {
            return;
        }
        for (i, (latch, fault)) in self.latches.iter_mut().zip(&self.faults).enumerate() {
            if let (true, None, Some(f)) = (bits & (1 << i) != 0, latch.acted, fault) {
                latch.acted = Some(t.max(f.onset));
            }
        }
    }

    /// Earliest onset time, or `None` when healthy.
    pub fn first_onset(&self) -> Option<f64> {
        self.iter().map(|f| f.onset).reduce(f64::min)
    }

    /// Per-joint mask of faults whose onset has been reached at time `t`.
    pub fn onset_mask(&self, t: f64) -> [bool; 3] {
        let mut m = [false; 3];
        for f in self.iter() {
            if t >= f.onset {
                m[f.joint] = true;
            }
        }
        m
    }

    /// Per joint, the sum of the faults' [`Fault::damping_bound`]s (onset or not).
    pub fn damping_bound(&self) -> Vector3<f64> {
        let mut d = Vector3::zeros();
        for f in self.iter() {
            d[f.joint] += f.damping_bound();
        }
        d
    }

    /// Sum of component forces at `(t, q, q')`.
    #[inline(always)]
    pub fn component_force(&self, t: f64, q: &Vector3<f64>, qd: &Vector3<f64>) -> Vector3<f64> {
        self.component_force_with(t, q, qd, |_| {})
    }

    /// [`FaultSet::component_force`], setting bit `i` of `acted` for every slot `i`
    /// whose force is nonzero (the plant's RK4 stages call this; the step's bits go to
    /// [`FaultSet::mark_acted`]).
    #[inline(always)]
    pub(crate) fn component_force_noting(
        &self,
        t: f64,
        q: &Vector3<f64>,
        qd: &Vector3<f64>,
        acted: &Cell<u8>,
    ) -> Vector3<f64> {
        self.component_force_with(t, q, qd, |i| acted.set(acted.get() | (1 << i)))
    }

    #[inline(always)]
    fn component_force_with(
        &self,
        t: f64,
        q: &Vector3<f64>,
        qd: &Vector3<f64>,
        mut acting: impl FnMut(usize),
    ) -> Vector3<f64> {
        let mut f = Vector3::zeros();
        for (i, fault) in self.faults.iter().enumerate() {
            let Some(fault) = fault else { continue };
            if fault.kind.class() == FaultClass::Component {
                let b = fault.beta(t, q, qd);
                if b > 0.0 {
                    let j = fault.joint;
                    let v = b * fault.force(q[j], qd[j]);
                    if v != 0.0 {
                        acting(i);
                    }
                    f[j] += v;
                }
            }
        }
        f
    }

    /// The torque the actuators apply for the (already limited) command `tau`.
    #[inline]
    pub fn actuate(
        &mut self,
        t: f64,
        q: &Vector3<f64>,
        qd: &Vector3<f64>,
        tau: &Vector3<f64>,
        tau_max: &Vector3<f64>,
    ) -> Vector3<f64> {
        let mut out = *tau;
        for (fault, latch) in self.faults.iter().zip(self.latches.iter_mut()) {
            let Some(fault) = fault else { break };
            if fault.kind.class() != FaultClass::Actuator {
                continue;
            }
            let b = fault.beta(t, q, qd);
            if b <= 0.0 {
                continue;
            }
            let j = fault.joint;
            let a = fault.magnitude;
            let v = match fault.kind {
                FaultKind::ActuatorGain => (1.0 - b * a) * out[j],
                FaultKind::ActuatorBias => out[j] + b * a,
                FaultKind::ActuatorLock => {
                    if !latch.captured {
                        *latch = Latch { captured: true, a: out[j], b: 0.0, ..*latch };
                    }
                    (1.0 - b) * out[j] + b * latch.a
                }
                FaultKind::ActuatorSaturation => {
                    let lim = a * tau_max[j];
                    (1.0 - b) * out[j] + b * crate::math::clamp(out[j], -lim, lim)
                }
                FaultKind::Viscous
                | FaultKind::Coulomb
                | FaultKind::Stribeck
                | FaultKind::Misbalance
                | FaultKind::SensorBias
                | FaultKind::SensorDrift
                | FaultKind::SensorStuck
                | FaultKind::SensorNoise => out[j],
            };
            if v != out[j] && latch.acted.is_none() {
                latch.acted = Some(t);
            }
            out[j] = v;
        }
        out
    }

    /// Apply sensor faults to a measurement `(q, q')` taken at time `t`.
    #[inline]
    pub fn sense<R: Rng + ?Sized>(&mut self, t: f64, q: &mut Vector3<f64>, qd: &mut Vector3<f64>, rng: &mut R) {
        let (q_true, qd_true) = (*q, *qd);
        for (fault, latch) in self.faults.iter().zip(self.latches.iter_mut()) {
            let Some(fault) = fault else { break };
            if fault.kind.class() != FaultClass::Sensor {
                continue;
            }
            let b = fault.beta(t, &q_true, &qd_true);
            if b <= 0.0 {
                continue;
            }
            let j = fault.joint;
            let a = fault.magnitude;
            let before = (q[j], qd[j]);
            match fault.kind {
                FaultKind::SensorBias => q[j] += b * a,
                FaultKind::SensorDrift => q[j] += b * a * (t - fault.onset),
                FaultKind::SensorStuck => {
                    if !latch.captured {
                        *latch = Latch { captured: true, a: q[j], b: qd[j], ..*latch };
                    }
                    q[j] = (1.0 - b) * q[j] + b * latch.a;
                    qd[j] = (1.0 - b) * qd[j] + b * latch.b;
                }
                FaultKind::SensorNoise => {
                    let n = math::standard_normal(rng);
                    qd[j] += b * a * n;
                }
                FaultKind::Viscous
                | FaultKind::Coulomb
                | FaultKind::Stribeck
                | FaultKind::Misbalance
                | FaultKind::ActuatorGain
                | FaultKind::ActuatorBias
                | FaultKind::ActuatorLock
                | FaultKind::ActuatorSaturation => {}
            }
            if (q[j], qd[j]) != before && latch.acted.is_none() {
                latch.acted = Some(t);
            }
        }
    }
}

//! Scenarios (true plant, nominal model, modelling uncertainty, faults, reference)
//! and the seeded sampler that draws them.

use nalgebra::Vector3;
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::error::{in_range, ordered, Error, Result};
use crate::faults::{smooth_sign, Fault, FaultKind, FaultSet, Profile, RegionVar, MAX_FAULTS};
use crate::math;
use crate::plant::ArmParams;
use crate::reference::{Reference, WAYPOINTS};

/// Fraction of the prismatic stroke kept clear of the end stops by sampled references
/// and initial offsets (healthy episodes never touch a stop).
pub const STOP_MARGIN: f64 = 0.05;

/// The latest fault onset a sampler accepts (s).
pub const MAX_ONSET: f64 = 1e6;
/// The largest factor on the kinds' sampled magnitudes.
pub const MAX_MAGNITUDE_SCALE: f64 = 100.0;
/// The largest unmodelled friction (N m s/rad, N m) and disturbance amplitude (N m).
pub const MAX_UNCERTAINTY: f64 = 1e3;
/// The largest position noise std (rad, m).
pub const MAX_NOISE_Q: f64 = 1.0;
/// The largest velocity noise std (rad/s, m/s).
pub const MAX_NOISE_QD: f64 = 100.0;
/// The largest initial offset from the reference per joint (rad, m; joint 3's is
/// clipped to its stroke).
pub const MAX_INITIAL_OFFSET: f64 = 1.0;

/// The modelling uncertainty `mu` of the true plant: what the nominal model leaves out.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Uncertainty {
    /// Always-present viscous friction per joint (N m s/rad, N s/m).
    pub viscous: Vector3<f64>,
    /// Always-present Coulomb friction per joint (N m, N).
    pub coulomb: Vector3<f64>,
    /// Amplitude of the bounded disturbance torque `amp sin(omega t + phase)`.
    pub disturbance: Vector3<f64>,
    /// Disturbance angular frequency (rad/s).
    pub disturbance_omega: Vector3<f64>,
    /// Disturbance phase (rad).
    pub disturbance_phase: Vector3<f64>,
    /// Standard deviation of the position measurement noise (rad, m).
    pub noise_q: Vector3<f64>,
    /// Standard deviation of the velocity measurement noise (rad/s, m/s).
    pub noise_qd: Vector3<f64>,
    /// Resolution of the position encoders (rad, m): measured positions are rounded to
    /// a multiple of it after the noise (0: continuous). No threshold assumes it.
    pub quantization: f64,
}

impl Uncertainty {
    /// The friction force of `mu` at speed `q'`.
    #[inline]
    pub fn friction(&self, qd: &Vector3<f64>) -> Vector3<f64> {
        let mut f = Vector3::zeros();
        for j in 0..3 {
            f[j] = self.viscous[j] * qd[j] + self.coulomb[j] * smooth_sign(qd[j]);
        }
        f
    }

    /// [`Uncertainty::disturbance_at`] the middle of physics step `step`, whose time
    /// is `t_mid`, for a simulation that steps through consecutive steps: the `sin`
    /// from `phasor` (rotated per step, exact every [`math::Phasor3::ANCHOR`] steps;
    /// within 1e-14 plus a few ulp of the phase, times the amplitude, of
    /// `disturbance_at`); zero (no phasor work) without a disturbance.
    #[inline]
    pub(crate) fn disturbance_at_step(&self, phasor: &mut math::Phasor3, step: u64, t_mid: f64) -> Vector3<f64> {
        if self.disturbance == Vector3::zeros() {
            return Vector3::zeros();
        }
        let (s, _) = phasor.at(step, t_mid, &self.disturbance_omega, &self.disturbance_phase);
        self.disturbance_from(|j| s[j])
    }

    /// The disturbance torque `amp sin(omega t + phase)` at time `t`.
    #[inline]
    pub fn disturbance_at(&self, t: f64) -> Vector3<f64> {
        self.disturbance_from(|j| math::sin(self.disturbance_omega[j] * t + self.disturbance_phase[j]))
    }

    /// `amp_j sin_j` per joint, given the `sin` of joint `j`'s phase (asked only for
    /// joints with a disturbance; the others are exactly zero).
    #[inline(always)]
    fn disturbance_from(&self, sin: impl Fn(usize) -> f64) -> Vector3<f64> {
        let mut f = Vector3::zeros();
        for j in 0..3 {
            if self.disturbance[j] != 0.0 {
                f[j] = self.disturbance[j] * sin(j);
            }
        }
        f
    }

    /// A bound of the slope `d f_j / d q'_j` of the unmodelled friction per joint
    /// (`viscous + coulomb / COULOMB_SMOOTHING`, the smoothed sign's steepest slope).
    pub fn damping_bound(&self) -> Vector3<f64> {
        self.viscous.abs() + self.coulomb.abs() / crate::faults::COULOMB_SMOOTHING
    }

    /// True when the plant has unmodelled friction.
    pub fn has_friction(&self) -> bool {
        self.viscous.iter().chain(self.coulomb.iter()).any(|&c| c != 0.0)
    }

    /// Add measurement noise to `(q, q')`.
    #[inline]
    pub fn add_noise<R: Rng + ?Sized>(&self, q: &mut Vector3<f64>, qd: &mut Vector3<f64>, rng: &mut R) {
        for j in 0..3 {
            if self.noise_q[j] > 0.0 {
                let n = math::standard_normal(rng);
                q[j] += self.noise_q[j] * n;
            }
            if self.noise_qd[j] > 0.0 {
                let n = math::standard_normal(rng);
                qd[j] += self.noise_qd[j] * n;
            }
            if self.quantization > 0.0 {
                q[j] = (q[j] / self.quantization).round() * self.quantization;
            }
        }
    }
}

/// Known bounds on the modelling uncertainty, as used by the adaptive threshold
/// (Zhang, Parisini & Polycarpou 2002): the designer knows *how large* `mu` can be,
/// not what it is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UncertaintyBounds {
    /// Relative bound on each true mass `m1`, `m2`, `m3` around the nominal one.
    pub mass_rel: f64,
    /// Relative bound on each true length `l1`, `l2` around the nominal one.
    pub length_rel: f64,
    /// Range `[lo, hi]` of the unmodelled payload added to `m3` (kg).
    pub payload: [f64; 2],
    /// Bound on the unmodelled viscous friction coefficient per joint.
    pub viscous: Vector3<f64>,
    /// Bound on the unmodelled Coulomb friction per joint.
    pub coulomb: Vector3<f64>,
    /// Bound on the disturbance torque per joint.
    pub disturbance: Vector3<f64>,
    /// Standard deviation of the velocity measurement noise per joint.
    pub noise_qd: Vector3<f64>,
    /// Standard deviation of the position measurement noise per joint.
    pub noise_q: Vector3<f64>,
}

/// Everything that defines one episode's world.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    /// The true plant.
    pub plant: ArmParams,
    /// The nominal model used by the controller and the observer.
    pub model: ArmParams,
    /// Modelling uncertainty of the true plant.
    pub uncertainty: Uncertainty,
    /// The bounds the adaptive threshold assumes.
    pub bounds: UncertaintyBounds,
    /// Faults (empty for a healthy episode).
    pub faults: FaultSet,
    /// Reference trajectory.
    pub reference: Reference,
    /// Initial offset of the true state from the reference, `q(0) = q_d(0) + offset`.
    pub initial_offset: Vector3<f64>,
}

impl Scenario {
    /// A scenario with the paper's arm, an exact nominal model, no uncertainty, the
    /// default reference and the given faults.
    pub fn exact(faults: FaultSet) -> Self {
        Self {
            plant: ArmParams::default(),
            model: ArmParams::default(),
            uncertainty: Uncertainty::default(),
            bounds: UncertaintyBounds::default(),
            faults,
            reference: Reference::default(),
            initial_offset: Vector3::zeros(),
        }
    }

    /// Validate every part.
    pub fn validate(&self) -> Result<()> {
        self.plant.validate()?;
        self.model.validate()?;
        self.reference.validate(self.plant.l3)?;
        for f in self.faults.iter() {
            f.validate()?;
        }
        in_range("quantization", self.uncertainty.quantization, 0.0, 0.1)
    }
}

/// The named presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Preset {
    /// The paper's set-up: exact nominal model, no uncertainty, one abrupt viscous,
    /// Coulomb or actuator-gain fault per episode.
    Paper,
    /// Domain-randomised plant, modelling uncertainty, the whole fault library,
    /// healthy episodes: false alarms are a real concern.
    Randomized,
}

impl Preset {
    /// Names accepted by [`Preset::from_name`].
    pub const NAMES: &'static [&'static str] = &["randomized", "paper"];

    /// Parse a preset name.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(Preset::Paper),
            "randomized" => Ok(Preset::Randomized),
            _ => Err(Error::Unknown { what: "preset", given: name.into(), expected: Self::NAMES.join(", ") }),
        }
    }

    /// The preset's name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Randomized => "randomized",
        }
    }
}

/// Distribution of scenarios. `Copy`; see [`SamplerConfig::paper`] and
/// [`SamplerConfig::randomized`] for the two presets' values.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplerConfig {
    /// Nominal arm (the model the controller knows); the true plant is drawn around it.
    pub nominal: ArmParams,
    /// Probability of a healthy (fault-free) episode, in `[0, 1]`.
    pub healthy_prob: f64,
    /// Bit mask over [`FaultKind::ALL`] of the kinds to draw.
    pub kinds: u32,
    /// Bit mask over [`Profile::NAMES`] of the profiles to draw.
    pub profiles: u32,
    /// Maximum number of simultaneous faults (1..=4).
    pub max_faults: usize,
    /// Probability of each additional fault after the first, in `[0, 1]`.
    pub extra_fault_prob: f64,
    /// Onset time range (s).
    pub onset: (f64, f64),
    /// Scale applied to each kind's default magnitude range.
    pub magnitude_scale: (f64, f64),
    /// Relative mass mismatch of the true plant, uniform in `±mass_mismatch`.
    pub mass_mismatch: f64,
    /// Relative length mismatch of the true plant, uniform in `±length_mismatch`.
    pub length_mismatch: f64,
    /// Unmodelled payload added to `m3` (kg), uniform in this range.
    pub payload: (f64, f64),
    /// Maximum unmodelled viscous friction per joint.
    pub viscous: f64,
    /// Maximum unmodelled Coulomb friction per joint.
    pub coulomb: f64,
    /// Maximum disturbance amplitude per joint.
    pub disturbance: f64,
    /// Position measurement noise std (rad, m).
    pub noise_q: f64,
    /// Velocity measurement noise std (rad/s, m/s).
    pub noise_qd: f64,
    /// Draw random references (otherwise the default sinusoid).
    pub random_reference: bool,
    /// Maximum initial offset from the reference per joint (rad, rad, m).
    pub initial_offset: f64,
    /// How many times wider than the box the thresholds assume the true plant's box
    /// is: masses, lengths, payload, friction and disturbance are drawn from it (1: the
    /// true plant inside the assumed box, the thresholds' premise; above 1 the
    /// guarantee is given up and robustness is measured, as in the `mismatch` suite).
    pub plant_excess: f64,
    /// Position encoder resolution (rad, m), 0 for continuous readings
    /// ([`Uncertainty::quantization`]; outside the thresholds' premise).
    pub quantization: f64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self::randomized()
    }
}

impl SamplerConfig {
    /// Bit mask of every fault kind.
    pub const ALL_KINDS: u32 = {
        assert!(FaultKind::ALL.len() < 32, "the kind mask is a u32");
        (1 << FaultKind::ALL.len()) - 1
    };

    /// The `paper` preset: exact model, no uncertainty, one abrupt fault per episode
    /// among viscous, Coulomb and actuator gain, onset in [1, 2] s, default reference.
    pub fn paper() -> Self {
        let mask = |k: FaultKind| 1u32 << k.index();
        Self {
            nominal: ArmParams::default(),
            healthy_prob: 0.0,
            kinds: mask(FaultKind::Viscous) | mask(FaultKind::Coulomb) | mask(FaultKind::ActuatorGain),
            profiles: 1,
            max_faults: 1,
            extra_fault_prob: 0.0,
            onset: (1.0, 2.0),
            magnitude_scale: (1.0, 1.0),
            mass_mismatch: 0.0,
            length_mismatch: 0.0,
            payload: (0.0, 0.0),
            viscous: 0.0,
            coulomb: 0.0,
            disturbance: 0.0,
            noise_q: 0.0,
            noise_qd: 0.0,
            random_reference: false,
            initial_offset: 0.01,
            plant_excess: 1.0,
            quantization: 0.0,
        }
    }

    /// The `randomized` preset: ±5 % masses, ±2 % lengths, payload up to 50 g, small
    /// friction and disturbance, measurement noise, 25 % healthy episodes, every kind
    /// and profile, up to two faults, onset in [0.5, 4] s, random references.
    pub fn randomized() -> Self {
        Self {
            nominal: ArmParams::default(),
            healthy_prob: 0.25,
            kinds: Self::ALL_KINDS,
            profiles: 0b1111,
            max_faults: 2,
            extra_fault_prob: 0.2,
            onset: (0.5, 4.0),
            magnitude_scale: (1.0, 1.0),
            mass_mismatch: 0.05,
            length_mismatch: 0.02,
            payload: (0.0, 0.05),
            viscous: 0.1,
            coulomb: 0.1,
            disturbance: 0.2,
            noise_q: 1e-4,
            noise_qd: 1e-3,
            random_reference: true,
            initial_offset: 0.02,
            plant_excess: 1.0,
            quantization: 0.0,
        }
    }

    /// The configuration of a preset.
    pub fn preset(p: Preset) -> Self {
        match p {
            Preset::Paper => Self::paper(),
            Preset::Randomized => Self::randomized(),
        }
    }

    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        self.nominal.validate()?;
        in_range("healthy_prob", self.healthy_prob, 0.0, 1.0)?;
        if self.kinds == 0 || self.kinds & !Self::ALL_KINDS != 0 {
            return Err(Error::Invalid("fault_kinds must name at least one known fault kind".into()));
        }
        if self.profiles == 0 || self.profiles > 0b1111 {
            return Err(Error::Invalid("fault_profiles must name at least one known profile".into()));
        }
        if self.max_faults == 0 || self.max_faults > MAX_FAULTS {
            return Err(Error::OutOfRange {
                name: "max_faults".into(),
                value: self.max_faults as f64,
                allowed: format!("an integer in [1, {MAX_FAULTS}]"),
            });
        }
        in_range("extra_fault_prob", self.extra_fault_prob, 0.0, 1.0)?;
        in_range("onset[0]", self.onset.0, 0.0, MAX_ONSET)?;
        in_range("onset[1]", self.onset.1, 0.0, MAX_ONSET)?;
        ordered("onset", self.onset.0, self.onset.1)?;
        in_range("magnitude_scale[0]", self.magnitude_scale.0, 0.0, MAX_MAGNITUDE_SCALE)?;
        in_range("magnitude_scale[1]", self.magnitude_scale.1, 0.0, MAX_MAGNITUDE_SCALE)?;
        ordered("magnitude_scale", self.magnitude_scale.0, self.magnitude_scale.1)?;
        in_range("mass_mismatch", self.mass_mismatch, 0.0, 0.5)?;
        in_range("length_mismatch", self.length_mismatch, 0.0, 0.5)?;
        in_range("payload[0]", self.payload.0, 0.0, crate::plant::MAX_MASS)?;
        in_range("payload[1]", self.payload.1, 0.0, crate::plant::MAX_MASS)?;
        ordered("payload", self.payload.0, self.payload.1)?;
        // The largest true plant the draws can make must be one the kernel accepts, or
        // a reset would fail at some seeds only, long after this config was accepted.
        in_range("plant_excess", self.plant_excess, 1.0, 10.0)?;
        in_range("quantization", self.quantization, 0.0, 0.1)?;
        let (dm, dl, x) = (self.mass_mismatch, self.length_mismatch, self.plant_excess);
        let far = self.true_plant([dm * x; 3], self.payload.1 * x, [dl * x; 2]);
        let near = self.true_plant([-dm * x; 3], self.payload.0, [-dl * x; 2]);
        far.validate().and_then(|_| near.validate()).map_err(|e| {
            Error::Invalid(format!(
                "with mass_mismatch = {}, length_mismatch = {}, payload up to {} kg and plant_excess = {x} the \
                 sampled true plant can leave the accepted range ({e}): lower the nominal value, the mismatch, \
                 the payload or the excess",
                self.mass_mismatch, self.length_mismatch, self.payload.1
            ))
        })?;
        for (n, v, hi) in [
            ("friction_viscous", self.viscous, MAX_UNCERTAINTY),
            ("friction_coulomb", self.coulomb, MAX_UNCERTAINTY),
            ("disturbance", self.disturbance, MAX_UNCERTAINTY),
            ("noise_q", self.noise_q, MAX_NOISE_Q),
            ("noise_qd", self.noise_qd, MAX_NOISE_QD),
            ("initial_offset", self.initial_offset, MAX_INITIAL_OFFSET),
        ] {
            in_range(n, v, 0.0, hi)?;
        }
        Ok(())
    }

    /// The uncertainty bounds implied by this distribution (what the adaptive threshold
    /// may assume).
    pub fn bounds(&self) -> UncertaintyBounds {
        UncertaintyBounds {
            mass_rel: self.mass_mismatch,
            length_rel: self.length_mismatch,
            payload: [self.payload.0, self.payload.1],
            viscous: Vector3::repeat(self.viscous),
            coulomb: Vector3::repeat(self.coulomb),
            disturbance: Vector3::repeat(self.disturbance),
            noise_qd: Vector3::repeat(self.noise_qd),
            noise_q: Vector3::repeat(self.noise_q),
        }
    }

    /// The true plant for relative deviations `dm` of the masses and `dl` of the
    /// lengths from the nominal ones and a `payload` on the third link: the one place
    /// that says how [`SamplerConfig::sample`] perturbs the plant, and what
    /// [`SamplerConfig::validate`] checks at the largest deviations.
    fn true_plant(&self, dm: [f64; 3], payload: f64, dl: [f64; 2]) -> ArmParams {
        let mut p = self.nominal;
        p.m1 *= 1.0 + dm[0];
        p.m2 *= 1.0 + dm[1];
        p.m3 = p.m3 * (1.0 + dm[2]) + payload;
        p.l1 *= 1.0 + dl[0];
        p.l2 *= 1.0 + dl[1];
        p
    }

    /// Draw a scenario. With `healthy = Some(true)` the episode is fault-free, with
    /// `Some(false)` it has at least one fault, with `None` the config decides.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R, healthy: Option<bool>) -> Scenario {
        let nominal = self.nominal;
        let u = |rng: &mut R, a: f64, b: f64| if b > a { rng.random_range(a..b) } else { a };
        let pm = |rng: &mut R, w: f64| if w > 0.0 { rng.random_range(-w..w) } else { 0.0 };

        // The true plant's box: `plant_excess` times the assumed one (x 1.0 is exact, so
        // the default draws are the same bits as without the factor).
        let x = self.plant_excess;
        let dm = [(); 3].map(|_| pm(rng, self.mass_mismatch * x));
        let payload = u(rng, self.payload.0, self.payload.1 * x);
        let dl = [(); 2].map(|_| pm(rng, self.length_mismatch * x));
        let plant = self.true_plant(dm, payload, dl);

        let mut unc = Uncertainty { quantization: self.quantization, ..Uncertainty::default() };
        for j in 0..3 {
            unc.viscous[j] = u(rng, 0.0, self.viscous * x);
            unc.coulomb[j] = u(rng, 0.0, self.coulomb * x);
            unc.disturbance[j] = u(rng, 0.0, self.disturbance * x);
            unc.disturbance_omega[j] = u(rng, 0.5, 5.0);
            unc.disturbance_phase[j] = u(rng, 0.0, std::f64::consts::TAU);
        }
        unc.noise_q = Vector3::repeat(self.noise_q);
        unc.noise_qd = Vector3::repeat(self.noise_qd);

        let reference = if self.random_reference { self.sample_reference(rng) } else { Reference::default() };
        let mut initial_offset = Vector3::zeros();
        for j in 0..3 {
            initial_offset[j] = pm(rng, self.initial_offset);
        }

        let healthy = healthy.unwrap_or_else(|| rng.random::<f64>() < self.healthy_prob);
        let mut faults = [None; MAX_FAULTS];
        if !healthy {
            faults[0] = Some(self.sample_fault(rng, &faults));
            let mut n = 1;
            while n < self.max_faults && rng.random::<f64>() < self.extra_fault_prob {
                faults[n] = Some(self.sample_fault(rng, &faults));
                n += 1;
            }
        }
        let faults = FaultSet::from_slots(faults);
        let mut s = Scenario {
            plant,
            model: nominal,
            uncertainty: unc,
            bounds: self.bounds(),
            faults,
            reference,
            initial_offset,
        };
        // Keep the start inside the stroke.
        let (q0, _, _) = s.reference.eval(0.0);
        // Keep the start inside the stroke with a margin: an end-stop contact is a force
        // no model here knows, outside the premise of the detection thresholds.
        let margin = STOP_MARGIN * plant.l3;
        s.initial_offset[2] = s.initial_offset[2].clamp(margin - q0[2], plant.l3 - margin - q0[2]);
        s
    }

    fn sample_reference<R: Rng + ?Sized>(&self, rng: &mut R) -> Reference {
        let l3 = self.nominal.l3;
        if rng.random::<bool>() {
            let amp3 = rng.random_range(0.02..0.15 * l3 / 0.6);
            Reference::Sinusoid {
                center: Vector3::new(
                    rng.random_range(-0.5..0.5),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(amp3 + STOP_MARGIN * l3..l3 - amp3 - STOP_MARGIN * l3),
                ),
                amp: Vector3::new(rng.random_range(0.2..1.0), rng.random_range(0.2..0.8), amp3),
                omega: Vector3::new(rng.random_range(0.5..2.0), rng.random_range(0.5..2.0), rng.random_range(0.5..3.0)),
                phase: Vector3::new(
                    rng.random_range(0.0..std::f64::consts::TAU),
                    rng.random_range(0.0..std::f64::consts::TAU),
                    rng.random_range(0.0..std::f64::consts::TAU),
                ),
            }
        } else {
            let mut waypoints = [Vector3::zeros(); WAYPOINTS];
            for w in waypoints.iter_mut() {
                *w = Vector3::new(
                    rng.random_range(-1.2..1.2),
                    rng.random_range(-1.5..1.5),
                    rng.random_range(0.05 * l3..0.95 * l3),
                );
            }
            Reference::PointToPoint { waypoints, segment: rng.random_range(1.0..2.5) }
        }
    }

    fn sample_fault<R: Rng + ?Sized>(&self, rng: &mut R, taken: &[Option<Fault>; MAX_FAULTS]) -> Fault {
        // Uniform over the kinds in the mask, without allocating.
        let in_mask = |k: &FaultKind| self.kinds & (1 << k.index()) != 0;
        let pick = rng.random_range(0..FaultKind::ALL.iter().filter(|k| in_mask(k)).count().max(1));
        let kind = FaultKind::ALL.iter().copied().filter(in_mask).nth(pick).unwrap_or(FaultKind::Viscous);
        // Prefer a joint no other fault sits on.
        let free = |j: &usize| !taken.iter().flatten().any(|f| f.joint == *j);
        let n_free = (0..3).filter(free).count();
        let joint = if n_free == 0 {
            rng.random_range(0..3)
        } else {
            let pick = rng.random_range(0..n_free);
            (0..3).filter(free).nth(pick).unwrap_or(0)
        };
        let (lo, hi) = kind.default_magnitude();
        let scale = if self.magnitude_scale.1 > self.magnitude_scale.0 {
            rng.random_range(self.magnitude_scale.0..self.magnitude_scale.1)
        } else {
            self.magnitude_scale.0
        };
        let base = if hi > lo { rng.random_range(lo..hi) } else { lo };
        let negative = kind.signed() && rng.random::<bool>();
        let magnitude = kind.magnitude(base, scale, negative);
        let in_set = |i: &usize| self.profiles & (1 << i) != 0;
        let pick = rng.random_range(0..(0..Profile::NAMES.len()).filter(in_set).count().max(1));
        let which = (0..Profile::NAMES.len()).filter(in_set).nth(pick).unwrap_or(0);
        let profile = match Profile::NAMES[which] {
            "incipient" => Profile::Incipient { kappa: rng.random_range(0.5..5.0) },
            "intermittent" => {
                Profile::Intermittent { period: rng.random_range(0.2..1.0), duty: rng.random_range(0.3..0.7) }
            }
            "region" => Profile::Region { var: RegionVar::Speed, lo: rng.random_range(0.05..0.3), hi: 100.0 },
            _ => Profile::Abrupt,
        };
        let onset =
            if self.onset.1 > self.onset.0 { rng.random_range(self.onset.0..self.onset.1) } else { self.onset.0 };
        Fault { kind, joint, magnitude, onset, profile }
    }
}

#[cfg(test)]
mod tests {
    use super::SamplerConfig;
    use crate::plant::{MAX_LENGTH, MAX_MASS};
    use rand::SeedableRng;

    /// The promise of `validate`: a sampler it accepts draws only plants the kernel
    /// accepts, tested at the edge it allows (nominal values just inside, the largest
    /// mismatch and payload); one step past the edge is refused, naming the parameter.
    #[test]
    fn an_accepted_sampler_draws_only_accepted_plants_and_the_edge_is_refused() {
        let mut edge = SamplerConfig {
            mass_mismatch: 0.5,
            length_mismatch: 0.5,
            payload: (0.0, 1e5),
            ..SamplerConfig::randomized()
        };
        edge.nominal.l1 = MAX_LENGTH / 1.5;
        edge.nominal.l2 = MAX_LENGTH / 1.5;
        edge.nominal.m1 = MAX_MASS / 1.5;
        edge.nominal.m2 = MAX_MASS / 1.5;
        edge.nominal.m3 = (MAX_MASS - 1e5) / 1.5;
        edge.validate().unwrap();
        let mut rng = crate::EnvRng::seed_from_u64(7);
        for _ in 0..5000 {
            edge.sample(&mut rng, None).plant.validate().unwrap();
        }
        let (mut l2, mut m1, mut m3) = (edge, edge, edge);
        l2.nominal.l2 *= 1.0 + 1e-9;
        m1.nominal.m1 *= 1.0 + 1e-9;
        m3.payload.1 += 1.0;
        for (name, past) in [("l2", l2), ("m1", m1), ("m3", m3)] {
            let err = past.validate().map(|_| ()).unwrap_err().to_string();
            assert!(err.contains("sampled true plant") && err.contains(&format!("{name} = ")), "{name}: {err}");
        }
    }
}

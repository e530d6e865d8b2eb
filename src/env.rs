//! The reinforcement-learning environment logic shared by the single and the batched
//! Python environments: agent roles, observations, rewards, seeding and resets.

use std::sync::Arc;

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::error::{in_range, positive_at_most, Error, Result, MAX_SETTING};
use crate::faults::{FaultClass, FaultSet};
use crate::obs::{ObsField, Observation};
use crate::role::{Action, Role};
use crate::scenario::{SamplerConfig, Scenario, STOP_MARGIN};
use crate::sim::{Command, PeriodReport, Sim, SimConfig, Termination};
use crate::threshold::ratio;

/// The per-environment random number generator (PCG, 128-bit state; serialisable).
pub type EnvRng = Pcg64Mcg;

/// Bound on the magnitude of every observation entry.
pub const OBS_BOUND: f64 = 1e6;

/// An observation entry in `[-OBS_BOUND, OBS_BOUND]`: `f64::clamp` bit for bit, but a
/// NaN becomes `OBS_BOUND` (`math::min(B, NaN)` is `B`), one compare-select each way.
#[inline(always)]
fn clip_obs(x: f64) -> f64 {
    crate::math::max(-OBS_BOUND, crate::math::min(OBS_BOUND, x))
}

/// What the reward pays for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RewardMode {
    /// Tracking, false-alarm, delay and control terms (the default; the controller
    /// role's objective).
    Tracking,
    /// The benchmark's episode score (v3) as the return (supervising roles), paid as the
    /// change of the score so far `S(t)` over each step, so the return is `S` at the
    /// end: while accommodation has not engaged and no fault has acted, `S = 100 t /
    /// horizon` (a healthy episode, or a faulty one whose fault never acts, returns 100
    /// unless it engages); engaging before any fault acted (a false alarm or a premature
    /// alarm) makes it 0, and so does a fault acting while not engaged, until the
    /// engagement, after which `S = 100 exp(-(t_engage - t_act) / score_delay_scale)`
    /// with `t_act` the first time a fault acted (its torque or its sensor error
    /// nonzero). The reward before the first activation is the same in healthy and
    /// faulty episodes, so it does not tell the agent which one it is in. With healthy
    /// and faulty episodes drawn 50/50 the expected return is the composite score.
    Score,
    /// The benchmark's isolation-aware score as the return (isolator role): the
    /// `Score` mode's `S(t)` times 1 while the named joints are exactly the joints of
    /// the faults that have acted so far (always, before any acted) and 0 otherwise,
    /// paid as its change over each step; the return is the episode's `iso_score`, so
    /// a detection pays only with the right joints named at the end.
    IsolationScore,
}

impl RewardMode {
    /// Parse `"tracking"`, `"score"` or `"isolation_score"`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "tracking" => Ok(Self::Tracking),
            "score" => Ok(Self::Score),
            "isolation_score" => Ok(Self::IsolationScore),
            _ => Err(Error::Unknown {
                what: "reward mode",
                given: name.into(),
                expected: "tracking, score, isolation_score".into(),
            }),
        }
    }

    /// The mode's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Tracking => "tracking",
            Self::Score => "score",
            Self::IsolationScore => "isolation_score",
        }
    }
}

/// Reward weights. `Default`: tracking 1, tolerance (0.05 rad, 0.05 rad, 0.025 m),
/// clip 10, false alarm 100, delay 10 per second, control 0.01; mode `Tracking`; score
/// horizon 5 s (500 steps of 10 ms), delay scale 0.25 s.
///
/// The false-alarm cost is set so that engaging at the start of a healthy episode
/// (which, under modelling uncertainty, improves tracking because the networks learn
/// the mismatch) costs more than it gains: detection, not always-on adaptation, pays.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardConfig {
    /// Weight of the tracking cost `min(Σ_j mean((q_j - q_dj)²) / tol_j², clip)`.
    pub tracking: f64,
    /// Tracking tolerance per joint.
    pub tracking_tol: Vector3<f64>,
    /// Upper bound of the per-step tracking cost before weighting.
    pub tracking_clip: f64,
    /// One-off cost of engaging accommodation before any fault has begun.
    pub false_alarm: f64,
    /// Cost per second of a begun fault not yet accommodated.
    pub delay: f64,
    /// Weight of the mean squared normalised action (controller role).
    pub control: f64,
    /// What the reward pays for.
    pub mode: RewardMode,
    /// Episode length (s) the `Score` mode spreads a healthy episode's 100 over.
    pub score_horizon: f64,
    /// Delay (s) at which a detection's score has fallen to 100/e (`Score` mode and
    /// the benchmark).
    pub score_delay_scale: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            tracking: 1.0,
            tracking_tol: Vector3::new(0.05, 0.05, 0.025),
            tracking_clip: 10.0,
            false_alarm: 100.0,
            delay: 10.0,
            control: 0.01,
            mode: RewardMode::Tracking,
            score_horizon: 5.0,
            score_delay_scale: 0.25,
        }
    }
}

impl RewardConfig {
    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        in_range("reward_tracking", self.tracking, 0.0, MAX_SETTING)?;
        for j in 0..3 {
            // A tolerance far below any measurement resolution makes the scaled error
            // overflow; 1e-9 is a nanometre.
            in_range(&format!("tracking_tol[{j}]"), self.tracking_tol[j], 1e-9, MAX_SETTING)?;
        }
        positive_at_most("tracking_clip", self.tracking_clip, MAX_SETTING)?;
        in_range("reward_false_alarm", self.false_alarm, 0.0, MAX_SETTING)?;
        in_range("reward_delay", self.delay, 0.0, MAX_SETTING)?;
        in_range("reward_control", self.control, 0.0, MAX_SETTING)?;
        positive_at_most("score_horizon", self.score_horizon, 1e9)?;
        in_range("score_delay_scale", self.score_delay_scale, 1e-6, 1e9)
    }
}

/// Everything that configures an environment.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvConfig {
    /// Agent role.
    pub role: Role,
    /// What the agent observes (default [`Observation::Diagnostic`]); the episodes do
    /// not depend on it.
    pub observation: Observation,
    /// Simulation loop.
    pub sim: SimConfig,
    /// Scenario distribution.
    pub sampler: SamplerConfig,
    /// Reward weights.
    pub reward: RewardConfig,
    /// Torque per unit of normalised action (controller role). Default (20, 20, 10).
    pub action_scale: Vector3<f64>,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            role: Role::Supervisor,
            observation: Observation::Diagnostic,
            sim: SimConfig::default(),
            sampler: SamplerConfig::default(),
            reward: RewardConfig::default(),
            action_scale: Vector3::new(20.0, 20.0, 10.0),
        }
    }
}

impl EnvConfig {
    /// The fields of the agent's observation, in order.
    pub fn obs_fields(&self) -> &'static [ObsField] {
        self.role.obs_fields_in(self.observation)
    }

    /// Length of the agent's observation vector.
    pub fn obs_dim(&self) -> usize {
        self.role.obs_dim_in(self.observation)
    }

    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        self.sim.validate()?;
        self.sampler.validate()?;
        self.reward.validate()?;
        if !self.role.supervising() && self.reward.mode == RewardMode::Score {
            return Err(Error::Invalid(
                "reward_mode = \"score\" scores supervising roles (supervisor, isolator); the controller role's objective is the tracking reward".into(),
            ));
        }
        if self.role != Role::Isolator && self.reward.mode == RewardMode::IsolationScore {
            return Err(Error::Invalid(format!(
                "reward_mode = \"isolation_score\" scores the joints an isolator names; the {} role names none (use \"score\" or \"tracking\")",
                self.role.name()
            )));
        }
        for j in 0..3 {
            positive_at_most(&format!("action_scale[{j}]"), self.action_scale[j], MAX_SETTING)?;
        }
        self.check_stop_clearance()
    }

    /// The static gravity sag of the prismatic joint, the largest for the true masses
    /// the sampler draws: under computed torque with the nominal `m3` the steady error
    /// is `|m3_true - m3| g / (m3 kp3)`. Healthy episodes must stay clear of the end
    /// stops (a contact is a force no threshold assumes), and the sampled references
    /// keep [`STOP_MARGIN`] of the stroke from each stop, so gains whose sag exceeds it
    /// are refused. A necessary condition, not a guarantee: the reference's
    /// acceleration, friction and disturbance add dynamic excursions on top (measured:
    /// docs/theory.md, section 9).
    pub fn stop_sag(&self) -> f64 {
        let s = &self.sampler;
        let m3 = s.nominal.m3;
        let x = s.plant_excess;
        let heavier = m3 * s.mass_mismatch * x + s.payload.1 * x;
        let lighter = m3 * s.mass_mismatch * x - s.payload.0;
        heavier.max(lighter) * s.nominal.g / (m3 * self.sim.control.kp[2])
    }

    fn check_stop_clearance(&self) -> Result<()> {
        let margin = STOP_MARGIN * self.sampler.nominal.l3;
        let sag = self.stop_sag();
        if sag > margin {
            let need = self.sim.control.kp[2] * sag / margin;
            return Err(Error::Invalid(format!(
                "kp[2] = {}: with the true third-link mass up to {:.3} kg off the model (mass_mismatch, payload, \
                 plant_excess) the static gravity sag of q3 reaches {sag:.4} m, more than the {margin:.4} m the \
                 references keep from the end stops (a stop contact is outside the thresholds' premise); use \
                 kp[2] >= {need:.1} or a smaller mass mismatch or payload",
                self.sim.control.kp[2],
                sag * self.sampler.nominal.m3 * self.sim.control.kp[2] / self.sampler.nominal.g.max(f64::MIN_POSITIVE),
            )));
        }
        Ok(())
    }
}

/// The reward of one step, term by term (each already weighted and signed).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RewardTerms {
    /// Tracking term (<= 0).
    pub tracking: f64,
    /// False-alarm term (<= 0).
    pub false_alarm: f64,
    /// Detection-delay term (<= 0).
    pub delay: f64,
    /// Control-effort term (<= 0).
    pub control: f64,
    /// Score term (`Score` mode; 0 otherwise).
    pub score: f64,
}

impl RewardTerms {
    /// The terms' names in `info` (`reward_` + field), in [`RewardTerms::to_array`] order.
    pub const NAMES: [&'static str; 5] =
        ["reward_tracking", "reward_false_alarm", "reward_delay", "reward_control", "reward_score"];

    /// Sum of the terms.
    pub fn total(&self) -> f64 {
        self.tracking + self.false_alarm + self.delay + self.control + self.score
    }

    /// The terms in [`RewardTerms::NAMES`] order.
    pub fn to_array(&self) -> [f64; 5] {
        [self.tracking, self.false_alarm, self.delay, self.control, self.score]
    }
}

/// The outcome of one step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOutcome {
    /// Reward terms.
    pub reward: RewardTerms,
    /// The period's report.
    pub report: PeriodReport,
    /// Set when the episode ended (divergence).
    pub termination: Option<Termination>,
    /// True when this step engaged accommodation before any fault had begun.
    pub false_alarm: bool,
}

/// What a step carries from before its period to after ([`Env::step_unchecked`]).
#[derive(Clone, Copy, Debug)]
struct StepStart {
    cmd: Command,
    effort: f64,
    was_engaged: bool,
    t_start: f64,
    onset: Option<f64>,
    /// The first fault activation before the period.
    acted: Option<f64>,
    /// Whether the named joints were the acted faults' joints before the period
    /// ([`RewardMode::IsolationScore`]).
    named_right: bool,
}

/// The episode score so far (v3, [`RewardMode::Score`]) at time `t`: `engaged_at` the
/// engagement time, `acted` the first fault activation, both as far as known at `t`.
fn score_so_far(t: f64, engaged_at: Option<f64>, acted: Option<f64>, rw: &RewardConfig) -> f64 {
    match (engaged_at, acted) {
        (None, None) => 100.0 * t / rw.score_horizon,
        (Some(te), Some(ta)) if te >= ta => 100.0 * crate::math::exp(-(te - ta) / rw.score_delay_scale),
        _ => 0.0,
    }
}

/// One environment: a simulation, its RNG and its configuration.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Env {
    cfg: Arc<EnvConfig>,
    sim_cfg: Arc<SimConfig>,
    sim: Sim,
    /// The last period's report (after a reset: the initial residuals); the peak
    /// entries of the observation come from it.
    last: PeriodReport,
    rng: EnvRng,
    episode_steps: u64,
}

impl Env {
    /// A new environment, reset with seed 0 (call [`Env::reset`] before use).
    pub fn new(cfg: EnvConfig) -> Result<Self> {
        cfg.validate()?;
        let mut rng = EnvRng::seed_from_u64(0);
        let scenario = cfg.sampler.sample(&mut rng, None);
        let sim_cfg = Arc::new(cfg.sim);
        let sim = Sim::with_config(Arc::clone(&sim_cfg), scenario, &mut rng)?;
        let mut env = Self { cfg: Arc::new(cfg), sim_cfg, sim, last: PeriodReport::default(), rng, episode_steps: 0 };
        env.last = env.initial_report();
        Ok(env)
    }

    /// Start a new episode. `seed` reseeds the RNG (otherwise its stream continues).
    /// The scenario is sampled from the config; `faults` replaces its faults (an empty
    /// set gives a healthy episode), `healthy` forces a healthy (`Some(true)`) or a
    /// faulty (`Some(false)`) draw instead of the config's `healthy_prob`.
    pub fn reset(&mut self, seed: Option<u64>, faults: Option<FaultSet>, healthy: Option<bool>) -> Result<()> {
        if let Some(s) = seed {
            self.rng = EnvRng::seed_from_u64(s);
        }
        let healthy = if faults.is_some() { Some(true) } else { healthy };
        let mut scenario = self.cfg.sampler.sample(&mut self.rng, healthy);
        if let Some(f) = faults {
            scenario.faults = f;
        }
        self.reset_to(scenario)
    }

    /// Replace the configuration (validated; the role must stay the same). It takes
    /// effect at the next reset.
    pub fn reconfigure(&mut self, cfg: EnvConfig) -> Result<()> {
        cfg.validate()?;
        if cfg.role != self.cfg.role {
            return Err(Error::Invalid(format!(
                "cannot change the role from {} to {} by reconfiguring",
                self.cfg.role.name(),
                cfg.role.name()
            )));
        }
        self.sim_cfg = Arc::new(cfg.sim);
        self.cfg = Arc::new(cfg);
        Ok(())
    }

    /// Start a new episode of an explicit scenario (the RNG stream continues; it
    /// drives the measurement noise).
    pub fn reset_to(&mut self, scenario: Scenario) -> Result<()> {
        self.sim = Sim::with_config(Arc::clone(&self.sim_cfg), scenario, &mut self.rng)?;
        self.last = self.initial_report();
        self.episode_steps = 0;
        Ok(())
    }

    /// Apply an action for one control period. An action of another role's kind is
    /// refused (build actions with [`Role::action`] to get them validated).
    pub fn step(&mut self, action: Action) -> Result<StepOutcome> {
        let role = self.cfg.role;
        if !role.accepts(&action) {
            return Err(Error::Invalid(format!("{action:?} is not an action of the {} role", role.name())));
        }
        let (v, n) = action.to_values();
        let action = role.action(&v[..n], "action")?;
        Ok(self.step_unchecked(action))
    }

    /// Validate a flat action (`role.action_space().width()` entries, named `action` in
    /// errors) and apply it.
    pub fn step_values(&mut self, values: &[f64]) -> Result<StepOutcome> {
        let action = self.cfg.role.action(values, "action")?;
        Ok(self.step_unchecked(action))
    }

    /// [`Env::step`] for an action known to be of this env's role.
    pub(crate) fn step_unchecked(&mut self, action: Action) -> StepOutcome {
        let start = self.begin_step(action);
        let report = self.sim.step_period(&start.cmd, &mut self.rng);
        self.finish_step(&start, report)
    }

    /// [`Env::step_unchecked`] of four envs of the same physics step and frame skip at
    /// once, their plants in SIMD lanes (`Sim::step_period4`); each env's bits are
    /// those of its own `step_unchecked`.
    pub(crate) fn step4_unchecked(envs: [&mut Env; 4], actions: [Action; 4]) -> [StepOutcome; 4] {
        let starts = [0, 1, 2, 3].map(|i| envs[i].begin_step(actions[i]));
        let [a, b, c, d] = envs;
        let reports = Sim::step_period4(
            [&mut a.sim, &mut b.sim, &mut c.sim, &mut d.sim],
            [&starts[0].cmd, &starts[1].cmd, &starts[2].cmd, &starts[3].cmd],
            [&mut a.rng, &mut b.rng, &mut c.rng, &mut d.rng],
        );
        let mut envs = [a, b, c, d];
        [0, 1, 2, 3].map(|i| envs[i].finish_step(&starts[i], reports[i]))
    }

    /// Whether `step4_unchecked` may step this env with `other`.
    pub(crate) fn lane_compatible(&self, other: &Env) -> bool {
        let (a, b) = (self.sim.config(), other.sim.config());
        a.frame_skip == b.frame_skip && a.dt == b.dt
    }

    /// The command of `action` and what the reward needs from before the period.
    fn begin_step(&self, action: Action) -> StepStart {
        let mut cmd = Command::default();
        let mut effort = 0.0;
        match action {
            Action::Engage(e) => cmd.engage = e,
            Action::Isolate(j) => cmd.engage_joints = j,
            Action::Correction(a) => {
                cmd.adapt_on_alarm = true;
                cmd.correction = a.component_mul(&self.cfg.action_scale);
                effort = a.norm_squared() / 3.0;
            }
        }
        StepStart {
            cmd,
            effort,
            was_engaged: self.sim.engaged().0,
            t_start: self.sim.time(),
            onset: self.sim.scenario().faults.first_onset(),
            acted: self.sim.scenario().faults.first_activation(),
            named_right: self.named_right(),
        }
    }

    /// True while the joints accommodation is engaged on are exactly the joints of the
    /// faults that have acted so far (none named and none acted included).
    fn named_right(&self) -> bool {
        self.sim.engaged_joints() == self.sim.scenario().faults.acted_joints()
    }

    /// The reward and the outcome of a period that ran from `start`.
    fn finish_step(&mut self, start: &StepStart, report: PeriodReport) -> StepOutcome {
        let StepStart { effort, was_engaged, t_start, onset, acted, named_right, .. } = *start;
        self.last = report;
        self.episode_steps += 1;
        let rw = &self.cfg.reward;
        let cost: f64 = (0..3).map(|j| report.track_sq[j] / (rw.tracking_tol[j] * rw.tracking_tol[j])).sum();
        let (engaged, engage_time) = self.sim.engaged();
        let false_alarm = !was_engaged && engaged && onset.is_none_or(|t0| engage_time.unwrap_or(t_start) < t0);
        let elapsed = self.sim.time() - t_start;
        let pending = match onset {
            Some(t0) if !engaged && self.sim.time() > t0 => (self.sim.time() - t0.max(t_start)).min(elapsed),
            _ => 0.0,
        };
        let reward = match rw.mode {
            RewardMode::Tracking => RewardTerms {
                tracking: -rw.tracking * cost.min(rw.tracking_clip),
                false_alarm: if false_alarm { -rw.false_alarm } else { 0.0 },
                delay: -rw.delay * pending,
                control: -rw.control * effort,
                score: 0.0,
            },
            RewardMode::Score | RewardMode::IsolationScore => {
                let te = engaged.then(|| engage_time.unwrap_or(t_start));
                let mut before = score_so_far(t_start, te.filter(|_| was_engaged), acted, rw);
                let now = self.sim.time();
                let mut after = score_so_far(now, te, self.sim.scenario().faults.first_activation(), rw);
                if rw.mode == RewardMode::IsolationScore {
                    // S(t) x [named == acted joints]: multiplying by 0 or 1 keeps the
                    // Score mode's bits when the joints are right.
                    before = if named_right { before } else { 0.0 };
                    after = if self.named_right() { after } else { 0.0 };
                }
                RewardTerms { score: after - before, ..RewardTerms::default() }
            }
        };
        StepOutcome { reward, report, termination: report.termination, false_alarm }
    }

    /// Write the observation (length [`EnvConfig::obs_dim`]) into `out`. Entries are
    /// clipped to `±OBS_BOUND` so that they always lie in the observation space.
    pub fn write_obs(&self, out: &mut [f64]) {
        self.write_obs_raw(out, &self.last);
        for x in out.iter_mut() {
            // `f64::clamp` lets NaN through; the kernel's bounds are capped, so a NaN here
            // would be a bug: it becomes the upper bound rather than reach a network
            // (`math::min(B, NaN)` is `B`; otherwise this is `clamp` bit for bit, one
            // compare-select each way).
            *x = clip_obs(*x);
        }
    }

    fn write_obs_raw(&self, out: &mut [f64], last: &PeriodReport) {
        let s = &self.sim;
        let (qr, vr, ar) = s.reference_now();
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let mask = |m: [bool; 3]| nalgebra::Vector3::new(flag(m[0]), flag(m[1]), flag(m[2]));
        let d = s.decision();
        let mut at = 0;
        for &field in self.cfg.obs_fields() {
            let v: Vector3<f64> = match field {
                ObsField::Residual => *s.residual(),
                ObsField::Threshold => *s.adaptive_threshold(),
                ObsField::PositionError => s.q_measured() - qr,
                ObsField::VelocityError => s.qd_measured() - vr,
                ObsField::KinematicResidual => *s.kinematic_residual(),
                ObsField::KinematicThreshold => *s.kinematic_threshold(),
                ObsField::TorqueResidual => s.bank().torque_residual(),
                ObsField::TorqueThreshold => s.bank().torque_threshold(),
                ObsField::PeakResidual => last.peak_residual,
                ObsField::PeakRatio => last.peak_ratio,
                ObsField::PeakTorqueRatio => last.peak_torque_ratio,
                ObsField::PeakKinematicRatio => last.peak_kinematic_ratio,
                ObsField::ExcludedJoints => mask(s.bank().excluded_joints()),
                ObsField::IsolatedJoint => mask([0, 1, 2].map(|j| d.joint == Some(j))),
                ObsField::IsolatedCategory => mask(
                    [FaultClass::Actuator, FaultClass::Component, FaultClass::Sensor]
                        .map(|c| d.joint.is_some() && d.category == Some(c)),
                ),
                ObsField::EngagedJoints => mask(s.engaged_joints()),
                ObsField::HEstimate => s.observer().h,
                ObsField::FHat => *s.f_hat(),
                ObsField::NominalTorque => *s.nominal_torque_now(),
                ObsField::MeasuredPosition => *s.q_measured(),
                ObsField::MeasuredVelocity => *s.qd_measured(),
                ObsField::ReferencePosition => qr,
                ObsField::ReferenceVelocity => vr,
                ObsField::ReferenceAcceleration => ar,
                ObsField::CommandedTorque => *s.commanded_torque(),
                ObsField::Engaged => {
                    out[at] = flag(s.engaged().0);
                    at += 1;
                    continue;
                }
                ObsField::Adapting => {
                    out[at] = flag(s.observer().adapting);
                    at += 1;
                    continue;
                }
            };
            out[at..at + 3].copy_from_slice(v.as_slice());
            at += 3;
        }
    }

    /// The report of the last period (after a reset: the initial residuals).
    pub fn last_report(&self) -> &PeriodReport {
        &self.last
    }

    /// The report standing for the period before the first step of an episode.
    fn initial_report(&self) -> PeriodReport {
        let s = &self.sim;
        let mut r = PeriodReport::default();
        for j in 0..3 {
            r.peak_residual[j] = s.residual()[j].abs();
            r.peak_ratio[j] = ratio(r.peak_residual[j], s.adaptive_threshold()[j]);
            r.peak_torque_ratio[j] = ratio(s.bank().torque_residual()[j].abs(), s.bank().torque_threshold()[j]);
            r.peak_kinematic_ratio[j] = ratio(s.kinematic_residual()[j].abs(), s.kinematic_threshold()[j]);
        }
        r
    }

    /// Configuration.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The simulation.
    pub fn sim(&self) -> &Sim {
        &self.sim
    }

    /// Steps taken in this episode.
    pub fn episode_steps(&self) -> u64 {
        self.episode_steps
    }

    /// Serialise the whole environment (bit-exact, including the RNG), sealed with a
    /// format tag and a checksum ([`crate::codec::seal`]).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        crate::codec::encode(self)
    }

    /// Restore an environment saved with [`Env::to_bytes`]. A state whose checksum
    /// does not match, or that decodes to one the kernel cannot reach (an even RNG
    /// state among them: the generator's state is odd, and 0 would make the normal
    /// sampler draw the same number forever), is refused with [`Error::State`].
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let mut env: Env = crate::codec::decode(bytes)?;
        if env.rng.state() & 1 == 0 {
            return Err(Error::State(format!(
                "the RNG state {:#x} is even; the generator's state is always odd (a damaged or hand-made state)",
                env.rng.state()
            )));
        }
        env.cfg.validate()?;
        no_nan(&env)?;
        // One configuration: the copies the env and its simulation saved are replaced by
        // the validated one, whatever the bytes held for them.
        env.sim_cfg = Arc::new(env.cfg.sim);
        env.sim.restore(Arc::clone(&env.sim_cfg))?;
        Ok(env)
    }
}

/// Refuse a decoded state with a NaN anywhere in it (the kernel never holds one: a
/// non-finite state ends the episode as diverged before it is saved).
fn no_nan(env: &Env) -> Result<()> {
    use ciborium::value::Value;
    fn walk(v: &Value, depth: usize) -> bool {
        match v {
            Value::Float(x) => !x.is_nan(),
            Value::Array(items) => depth < 64 && items.iter().all(|x| walk(x, depth + 1)),
            Value::Map(kv) => depth < 64 && kv.iter().all(|(k, x)| walk(k, depth + 1) && walk(x, depth + 1)),
            Value::Tag(_, x) => depth < 64 && walk(x, depth + 1),
            _ => true,
        }
    }
    let tree = Value::serialized(env).map_err(|e| Error::State(e.to_string()))?;
    if walk(&tree, 0) {
        Ok(())
    } else {
        Err(Error::State("the state holds a NaN (a damaged or hand-made state)".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::{clip_obs, OBS_BOUND};

    /// `clip_obs` is `f64::clamp` bit for bit (signed zeros, infinities, the bounds
    /// themselves) except that a NaN becomes the upper bound.
    #[test]
    fn clip_obs_is_clamp_with_nan_at_the_upper_bound() {
        let xs = [0.0, -0.0, 1.5, -2.5e6, 3e6, OBS_BOUND, -OBS_BOUND, f64::INFINITY, f64::NEG_INFINITY, 1e-300];
        for x in xs {
            assert_eq!(clip_obs(x).to_bits(), x.clamp(-OBS_BOUND, OBS_BOUND).to_bits(), "x = {x}");
        }
        assert_eq!(clip_obs(f64::NAN), OBS_BOUND);
        assert_eq!(clip_obs(-f64::NAN), OBS_BOUND);
    }
}

//! One simulation: plant + faults + uncertainty + observer + thresholds + controller,
//! advanced one physics step at a time, or one control period (`frame_skip` physics
//! steps) at a time with a held supervisor/agent command.

use std::sync::Arc;

use nalgebra::Vector3;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::cell::Cell;

use crate::control::{accommodate, saturate, ControlConfig};
use crate::error::{positive, Error, Result};
use crate::faults::FaultClass;
use crate::isolation::{BankConsts, BankInput, Decision, FilterConsts, IsolationBank};
use crate::lanes::{Crossed, DetectConsts, DetectState, Measured};
use crate::math::{max, Phasor3};
use crate::observer::{Observer, ObserverConfig};
use crate::plant::{self, apply_stops, rk4_step, Dynamics, State, Terms};
use crate::scenario::Scenario;
use crate::threshold::ratio;
use crate::threshold::{AdaptiveThreshold, KinematicObserver, ThresholdConfig, ThresholdKind};

mod lanes;
mod stage;

pub(crate) use stage::{Laps, NoLaps};
pub use stage::{Stage, STAGES};

/// Settings of the simulation loop. `Default`: 1 ms physics steps, 10 per control
/// period, and the defaults of the parts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// Physics (and inner control/observer) step (s), in `[1e-6, 0.01]`. Default 0.001.
    pub dt: f64,
    /// Physics steps per control period (agent step), `>= 1`. Default 10.
    pub frame_skip: usize,
    /// Controller gains and torque limits.
    pub control: ControlConfig,
    /// Observer.
    pub observer: ObserverConfig,
    /// Detection thresholds.
    pub threshold: ThresholdConfig,
    /// Any joint speed above this ends the episode as diverged (rad/s, m/s). Default 50.
    pub max_speed: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            dt: 1e-3,
            frame_skip: 10,
            control: ControlConfig::default(),
            observer: ObserverConfig::default(),
            threshold: ThresholdConfig::default(),
            max_speed: 50.0,
        }
    }
}

impl SimConfig {
    /// Check every field.
    pub fn validate(&self) -> Result<()> {
        // A lower bound too: a subnormal dt makes the period (and the render rate) overflow.
        if !(self.dt >= 1e-6 && self.dt <= 0.01) {
            return Err(Error::OutOfRange { name: "dt".into(), value: self.dt, allowed: "in [1e-6, 0.01] s".into() });
        }
        if self.frame_skip == 0 || self.frame_skip > 10_000 {
            return Err(Error::OutOfRange {
                name: "frame_skip".into(),
                value: self.frame_skip as f64,
                allowed: "an integer in [1, 10000]".into(),
            });
        }
        for j in 0..3 {
            if self.observer.gamma[j] * self.dt >= 1.0 {
                return Err(Error::Invalid(format!(
                    "observer_gamma[{j}] * dt = {} must be < 1 for a stable discrete observer",
                    self.observer.gamma[j] * self.dt
                )));
            }
        }
        for (name, rate) in
            [("kinematic_gain", self.threshold.kinematic_gain), ("torque_filter", self.threshold.torque_filter)]
        {
            if rate * self.dt >= 1.0 {
                return Err(Error::Invalid(format!(
                    "{name} * dt = {} must be < 1 for a stable discrete filter",
                    rate * self.dt
                )));
            }
        }
        positive("max_speed", self.max_speed)?;
        self.control.validate()?;
        self.observer.validate()?;
        self.threshold.validate()
    }
}

/// What the supervisor/agent asks for over one control period.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Command {
    /// Engage accommodation on every joint: start the adaptive laws and apply eq. 17.
    /// Latching: once engaged, a simulation stays engaged until reset.
    pub engage: bool,
    /// Engage accommodation on the named joints only (an isolating supervisor): the
    /// named set replaces the previous one (it may shrink as the diagnosis narrows);
    /// the first non-empty set marks the engagement time. Ignored when `engage` is set.
    pub engage_joints: [bool; 3],
    /// Start the adaptive laws (without eq. 17) when the kernel's alarm fires.
    pub adapt_on_alarm: bool,
    /// Torque added to the controller's output before saturation.
    pub correction: Vector3<f64>,
}

/// Why a simulation stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Termination {
    /// The state became non-finite or a speed exceeded `max_speed`.
    Diverged,
}

impl Termination {
    /// A short name for `info["termination_reason"]`.
    pub fn name(self) -> &'static str {
        match self {
            Termination::Diverged => "diverged",
        }
    }
}

/// What happened during one control period.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PeriodReport {
    /// Mean over the period of the squared true position error per joint.
    pub track_sq: Vector3<f64>,
    /// Largest `|e0_j|` during the period.
    pub peak_residual: Vector3<f64>,
    /// Largest `|e0_j| / e0_bar_j` (adaptive threshold) during the period.
    pub peak_ratio: Vector3<f64>,
    /// Largest `|ζ_j| / ζ_bound_j` (torque residual over its healthy bound) during the period.
    pub peak_torque_ratio: Vector3<f64>,
    /// Largest `|r_j| / r_bar_j` (kinematic residual over its threshold) during the period.
    pub peak_kinematic_ratio: Vector3<f64>,
    /// Set when the simulation diverged during the period.
    pub termination: Option<Termination>,
}

/// Time and joints of the first threshold crossing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Alarm {
    /// Time of the first crossing (s).
    pub time: Option<f64>,
    /// Joints whose residual crossed at that instant.
    pub joints: [bool; 3],
}

/// The whole simulation state. `Clone` gives an independent copy that continues
/// bit-identically; [`Sim::to_bytes`]/[`Sim::from_bytes`] do the same across processes.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Sim {
    cfg: Arc<SimConfig>,
    scenario: Scenario,
    t: f64,
    steps: u64,
    state: State,
    q_m: Vector3<f64>,
    q_raw: Vector3<f64>,
    qd_m: Vector3<f64>,
    observer: Observer,
    threshold: AdaptiveThreshold,
    kinematic: KinematicObserver,
    bank: IsolationBank,
    kin_thr: Vector3<f64>,
    sensor_fix: [bool; 3],
    engage_all: bool,
    reference: (Vector3<f64>, Vector3<f64>, Vector3<f64>),
    /// The sinusoidal reference's phases at the current step (rotated per step).
    ref_phase: Phasor3,
    /// The disturbance's phases at the middle of the coming step (rotated per step).
    dist_phase: Phasor3,
    #[serde(skip, default = "placeholder_terms")]
    terms: Terms,
    /// The constants of the true plant's and the model's dynamics (rebuilt, not saved).
    #[serde(skip)]
    plant_dyn: Dynamics,
    #[serde(skip)]
    model_dyn: Dynamics,
    /// The constants of the bank's filters (a function of the configuration and the
    /// scenario's noise bounds; rebuilt, not saved).
    #[serde(skip)]
    filter_consts: FilterConsts,
    /// RK4 sub-steps per physics step before and after the first component fault's
    /// onset ([`plant::substeps`] of the friction's stiffness; a function of the
    /// scenario, rebuilt).
    #[serde(skip)]
    substeps: [u32; 2],
    f_hat: Vector3<f64>,
    e0: Vector3<f64>,
    thr: Vector3<f64>,
    tau0: Vector3<f64>,
    tau: Vector3<f64>,
    actuator_delta: Vector3<f64>,
    engaged: bool,
    engaged_joints: [bool; 3],
    engage_time: Option<f64>,
    adapt_time: Option<f64>,
    alarm_fixed: Alarm,
    alarm_adaptive: Alarm,
    alarm_kinematic: Alarm,
    alarm_torque: Alarm,
    termination: Option<Termination>,
}

/// What one physics step carries from before the plant moves to after
/// ([`Sim::physics_step`]).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct PlantStep {
    pub(crate) tau: Vector3<f64>,
    tau_app: Vector3<f64>,
    /// The held drive of the plant: applied torque minus disturbance.
    pub(crate) drive: Vector3<f64>,
    /// The fault slots whose component force was nonzero during the plant's step (bit `i`).
    pub(crate) acted: u8,
    g0: Vector3<f64>,
    w0: Vector3<f64>,
    a0: Vector3<f64>,
    eta0: Vector3<f64>,
}

/// The constants of the bank's filters of a simulation of `scenario` under `cfg`: where
/// each comes from is known here only (the scalar bank and [`crate::lanes`] take them).
fn bank_consts(cfg: &SimConfig, scenario: &Scenario) -> BankConsts {
    let t = &cfg.threshold;
    BankConsts {
        dt: cfg.dt,
        gamma: cfg.observer.gamma,
        noise_qd: scenario.bounds.noise_qd,
        noise_sigmas: t.noise_sigmas,
        torque_filter: t.torque_filter,
        torque_floor: t.torque_floor,
        noise_gain: crate::isolation::noise_gain(t.noise_sigmas, &cfg.observer.gamma, t.torque_filter, cfg.dt),
    }
}

fn placeholder_terms() -> Terms {
    crate::plant::ArmParams::default().terms(&Vector3::zeros(), &Vector3::zeros())
}

impl Sim {
    /// Start a simulation of `scenario` at time 0 on the reference (plus the
    /// scenario's initial offset), observer in the detection stage.
    pub fn new<R: Rng + ?Sized>(cfg: SimConfig, scenario: Scenario, rng: &mut R) -> Result<Self> {
        cfg.validate()?;
        Self::with_config(Arc::new(cfg), scenario, rng)
    }

    /// As [`Sim::new`] with a shared configuration that was already validated (no
    /// allocation: environments reset through this).
    pub(crate) fn with_config<R: Rng + ?Sized>(cfg: Arc<SimConfig>, scenario: Scenario, rng: &mut R) -> Result<Self> {
        scenario.validate()?;
        let (q0, v0, _) = scenario.reference.eval(0.0);
        let mut state = State { q: q0 + scenario.initial_offset, qd: v0 };
        apply_stops(&mut state, scenario.plant.l3);
        let observer = Observer::new(cfg.observer);
        let threshold =
            AdaptiveThreshold::new(&cfg.threshold, &scenario.model, &scenario.bounds, &cfg.observer.gamma, cfg.dt);
        let kinematic = KinematicObserver::new(&cfg.threshold, &scenario.bounds, cfg.dt, &state.q);
        let filter_consts = FilterConsts::new(&bank_consts(&cfg, &scenario));
        let substeps = plant_substeps(&scenario, cfg.dt)?;
        let ref_phase = scenario.reference.phasor(cfg.dt);
        let dist_phase = Phasor3::new(&scenario.uncertainty.disturbance_omega, cfg.dt);
        let mut sim = Self {
            cfg,
            scenario,
            t: 0.0,
            steps: 0,
            state,
            q_m: state.q,
            q_raw: state.q,
            qd_m: state.qd,
            observer,
            threshold,
            kinematic,
            bank: IsolationBank::new(&state.qd, 0.0),
            kin_thr: Vector3::zeros(),
            sensor_fix: [false; 3],
            engage_all: false,
            reference: scenario.reference.eval(0.0),
            ref_phase,
            dist_phase,
            terms: placeholder_terms(),
            plant_dyn: scenario.plant.dynamics(),
            model_dyn: scenario.model.dynamics(),
            filter_consts,
            substeps,
            f_hat: Vector3::zeros(),
            e0: Vector3::zeros(),
            thr: Vector3::zeros(),
            tau0: Vector3::zeros(),
            tau: Vector3::zeros(),
            actuator_delta: Vector3::zeros(),
            engaged: false,
            engaged_joints: [false; 3],
            engage_time: None,
            adapt_time: None,
            alarm_fixed: Alarm::default(),
            alarm_adaptive: Alarm::default(),
            alarm_kinematic: Alarm::default(),
            alarm_torque: Alarm::default(),
            termination: None,
        };
        sim.scenario.faults.clear_latches();
        sim.measure(rng);
        sim.observer.reset(sim.qd_m);
        sim.kinematic = KinematicObserver::new(&sim.cfg.threshold, &sim.scenario.bounds, sim.cfg.dt, &sim.q_m);
        sim.bank = IsolationBank::new(&sim.qd_m, sim.cfg.threshold.torque_floor);
        sim.terms = sim.model_dyn.terms(&sim.q_m, &sim.qd_m);
        sim.thr = sim.threshold.value();
        sim.kin_thr = sim.kinematic.threshold();
        sim.tau0 = sim.nominal_torque();
        Ok(sim)
    }

    fn measure<R: Rng + ?Sized>(&mut self, rng: &mut R) {
        let mut q = self.state.q;
        let mut qd = self.state.qd;
        self.scenario.uncertainty.add_noise(&mut q, &mut qd, rng);
        self.scenario.faults.sense(self.t, &mut q, &mut qd, rng);
        self.q_raw = q;
        self.q_m = q;
        self.qd_m = qd;
    }

    /// Replace the positions of distrusted sensors by the kinematic observer's dead
    /// reckoning over the step that just ended (velocities `v0` -> current).
    fn correct_sensors(&mut self, v0: &Vector3<f64>) {
        for j in 0..3 {
            if self.sensor_fix[j] {
                self.q_m[j] = self.kinematic.estimate()[j] + 0.5 * self.cfg.dt * (v0[j] + self.qd_m[j]);
            }
        }
    }

    /// Narrow the adaptive laws to the diagnosed class: `H` for an actuator fault, the
    /// networks for a component fault, neither (and dead reckoning of the position)
    /// for a sensor fault; undecided classes keep both laws. Estimates of a law that
    /// is switched off are forgotten (they absorbed a fault they do not describe).
    fn apply_diagnosis(&mut self) {
        let d = *self.bank.decision();
        for j in 0..3 {
            let on = if self.engage_all || !self.engaged {
                d.joint.is_none_or(|dj| dj == j)
            } else {
                self.engaged_joints[j]
            };
            let cat = if d.joint == Some(j) { d.category } else { None };
            let h_ok = on && matches!(cat, None | Some(FaultClass::Actuator));
            let w_ok = on && matches!(cat, None | Some(FaultClass::Component));
            if !h_ok && self.observer.mask_h[j] {
                self.observer.drop_h(j);
            }
            if !w_ok && self.observer.mask_w[j] {
                self.observer.drop_weights(j);
            }
            self.observer.mask_h[j] = h_ok;
            self.observer.mask_w[j] = w_ok;
            // A faulty position reading is replaced by dead reckoning from the velocity; a
            // noisy velocity reading leaves nothing better to integrate (no adaptation).
            if on && cat == Some(FaultClass::Sensor) && d.position_sensor && self.engaged {
                self.sensor_fix[j] = true;
            }
        }
    }

    fn nominal_torque(&self) -> Vector3<f64> {
        let (qr, vr, ar) = &self.reference;
        self.cfg.control.computed_torque(&self.terms, &(self.q_m - qr), &(self.qd_m - vr), ar)
    }

    /// Advance one physics step with the command held.
    #[inline]
    pub fn physics_step<R: Rng + ?Sized>(&mut self, cmd: &Command, rng: &mut R) {
        self.physics_step_laps(cmd, rng, &mut NoLaps);
    }

    /// [`Sim::physics_step`], marking the end of each of its stages but the period's
    /// report ([`Stage`]) in `laps`: the one place that says what a
    /// physics step runs, in which order ([`Sim::step_period4`] runs the same for four).
    #[inline(always)]
    fn physics_step_laps<R: Rng + ?Sized, L: Laps>(&mut self, cmd: &Command, rng: &mut R, laps: &mut L) {
        // The part before the true plant moves: the command, the controller, the
        // actuators, the model's quantities at the start of the step.
        let mut p = PlantStep::default();
        if !self.physics_begin_control(cmd, &mut p) {
            return;
        }
        laps.lap(Stage::Control);
        self.start_bounds(&mut p);
        laps.lap(Stage::StartBounds);
        let next;
        (next, p.acted) = self.plant_step(&p);
        laps.lap(Stage::Plant);
        // The rest, given the plant's state at the step's end (before the end stops).
        let Some(qd_prev) = self.physics_end_measure(&p, next, rng) else { return };
        laps.lap(Stage::Sensors);
        let m = self.measured(&p.tau);
        laps.lap(Stage::ModelSide);
        let kin_now = self.observe_detect(&p, &m, &qd_prev);
        laps.lap(Stage::Detection);
        if let Some(kin_now) = kin_now {
            self.observe_isolate(cmd, &p, &m, kin_now, true);
        }
        laps.lap(Stage::Isolation);
    }

    /// The torque-error and acceleration-error bounds at the start of the step (at the
    /// measured state and the torque now held), into `p`.
    #[inline]
    pub(crate) fn start_bounds(&self, p: &mut PlantStep) {
        let bound = self.threshold.bound();
        (p.w0, p.a0) = bound.torque_bound(&self.terms, &p.tau, &self.qd_m);
        p.eta0 = bound.eta_from_torque(&p.w0, &self.terms);
    }

    /// The part of a physics step before the true plant moves (the command, the
    /// controller, the actuators, the model's quantities at the start of the step) into
    /// `p`, but the bounds ([`Sim::start_bounds`]: `w0`, `a0`, `eta0` left as they
    /// were); `false` (and `p` untouched) once the simulation has ended. An
    /// out-parameter: four of these per step of [`Sim::step_period4`] would otherwise
    /// each copy the step out through `memcpy`.
    #[inline]
    pub(crate) fn physics_begin_control(&mut self, cmd: &Command, p: &mut PlantStep) -> bool {
        if self.termination.is_some() {
            return false;
        }
        if cmd.engage {
            if !self.engage_all {
                self.engage_all = true;
                self.engaged_joints = [true; 3];
                self.engage_now();
            }
        } else if !self.engage_all && cmd.engage_joints != self.engaged_joints {
            self.engaged_joints = cmd.engage_joints;
            if cmd.engage_joints.iter().any(|&w| w) {
                self.engage_now();
            }
        }
        if self.observer.adapting {
            self.apply_diagnosis();
        }
        // Controller at the measured state.
        let tau0 = self.nominal_torque();
        let mut tau = if self.engaged { accommodate(&tau0, &self.observer.h, &self.f_hat) } else { tau0 };
        tau += cmd.correction;
        let tau = saturate(&tau, &self.cfg.control.tau_max);
        self.tau0 = tau0;
        self.tau = tau;
        let g0 = self.observer.model_accel(&self.terms, &tau, &self.f_hat);
        // True plant over [t, t + dt] with the torque held.
        let t0 = self.t;
        let tau_app = self.scenario.faults.actuate(t0, &self.state.q, &self.state.qd, &tau, &self.cfg.control.tau_max);
        // The disturbance is held over the step like the torque (evaluated at its midpoint).
        let disturbance =
            self.scenario.uncertainty.disturbance_at_step(&mut self.dist_phase, self.steps, t0 + 0.5 * self.cfg.dt);
        let drive = tau_app - disturbance;
        (p.tau, p.tau_app, p.drive, p.g0) = (tau, tau_app, drive, g0);
        true
    }

    /// The true plant over the step (RK4 with the drive held, end stops not applied)
    /// and the fault slots whose component force acted in it (bit `i`: slot `i`). A
    /// step whose friction is stiff for RK4 at `dt` is split into
    /// [`Sim::plant_substeps`] equal RK4 steps (one step: the classical RK4 over `dt`).
    #[inline]
    pub(crate) fn plant_step(&self, p: &PlantStep) -> (State, u8) {
        let (t0, dt) = (self.t, self.cfg.dt);
        let plant = &self.plant_dyn;
        let unc = &self.scenario.uncertainty;
        let faults = &self.scenario.faults;
        let friction = unc.has_friction();
        let drive = p.drive;
        let acted = Cell::new(0u8);
        let n = self.plant_substeps();
        let h = dt / f64::from(n);
        let mut next = self.state;
        for k in 0..n {
            let tk = t0 + f64::from(k) * h;
            next = rk4_step(&next, h, |s, q, qd| {
                let mut f = faults.component_force_noting(tk + s, q, qd, &acted);
                if friction {
                    f += unc.friction(qd);
                }
                plant.forward_dynamics(q, qd, &(drive - f))
            });
        }
        (next, acted.get())
    }

    /// The RK4 sub-steps of the coming physics step: the scenario's count before any
    /// component fault's onset, the count with every component fault after.
    #[inline]
    pub(crate) fn plant_substeps(&self) -> u32 {
        if self.substeps[1] > self.substeps[0] && self.component_forces_possible() {
            self.substeps[1]
        } else {
            self.substeps[0]
        }
    }

    /// Whether a component fault has its onset before the coming step's end (its forces
    /// may then be non-zero: [`crate::lanes`] takes them from the scalar code).
    #[inline]
    fn component_forces_possible(&self) -> bool {
        let end = self.t + self.cfg.dt;
        self.scenario.faults.iter().any(|f| f.kind.class() == FaultClass::Component && end >= f.onset)
    }

    /// The first part of a physics step after the plant moved: end stops, time,
    /// divergence, the sensors.
    /// Returns the velocity measured at the start of the step, or `None` if the
    /// simulation ended (diverged) here.
    #[inline(always)]
    pub(crate) fn physics_end_measure<R: Rng + ?Sized>(
        &mut self,
        p: &PlantStep,
        mut next: State,
        rng: &mut R,
    ) -> Option<Vector3<f64>> {
        let dt = self.cfg.dt;
        let prev = self.state;
        self.scenario.faults.mark_acted(p.acted, self.t);
        apply_stops(&mut next, self.scenario.plant.l3);
        self.steps += 1;
        self.t = self.steps as f64 * dt;
        self.reference = self.scenario.reference.at_step(&mut self.ref_phase, self.steps, self.t);
        if !next.is_finite() || next.qd.amax() > self.cfg.max_speed {
            self.state = prev;
            self.termination = Some(Termination::Diverged);
            return None;
        }
        self.state = next;
        self.actuator_delta = p.tau - p.tau_app;
        let qd_prev = self.qd_m;
        self.measure(rng);
        self.correct_sensors(&qd_prev);
        Some(qd_prev)
    }

    /// The model side at the measured state with the held torque `tau`
    /// ([`crate::lanes::measured_lanes`] computes the same for four sims).
    #[inline(always)]
    pub(crate) fn measured(&self, tau: &Vector3<f64>) -> Measured {
        let bound = self.threshold.bound();
        let terms = self.model_dyn.terms(&self.q_m, &self.qd_m);
        let (w, a) = bound.torque_bound(&terms, tau, &self.qd_m);
        let (eta, coupling) = bound.eta_and_coupling(&w, &terms);
        Measured { terms, w, a, eta, coupling }
    }

    /// The last part of a physics step, given the model side `m` at the measured
    /// state and the velocity `qd_prev` measured at the start of the step: the
    /// observer, the thresholds and alarms, the isolation bank.
    #[inline]
    pub(crate) fn physics_end_observe(&mut self, cmd: &Command, p: &PlantStep, m: &Measured, qd_prev: &Vector3<f64>) {
        if let Some(kin_now) = self.observe_detect(p, m, qd_prev) {
            self.observe_isolate(cmd, p, m, kin_now, true);
        }
    }

    /// The detection part of [`Sim::physics_end_observe`]: the observer, the
    /// thresholds and alarms. Returns the joints whose kinematic residual is above its
    /// threshold now, or `None` if the simulation diverged here (the bank then skips
    /// the step).
    #[inline]
    pub(crate) fn observe_detect(&mut self, p: &PlantStep, m: &Measured, qd_prev: &Vector3<f64>) -> Option<[bool; 3]> {
        let dt = self.cfg.dt;
        let PlantStep { tau, g0, a0, eta0, .. } = *p;
        let qd_prev = *qd_prev;
        // Update the observer (trapezoidal rule, torque held).
        let e_prev = self.e0;
        let terms1 = m.terms;
        if self.observer.adapting {
            let basis = self.observer.basis(&self.q_m, &self.qd_m);
            let f_old = self.observer.f_hat(&basis);
            let g1 = self.observer.model_accel(&terms1, &tau, &f_old);
            self.observer.integrate(dt, &g0, &g1, &e_prev);
            self.e0 = self.observer.v_hat - self.qd_m;
            self.f_hat = self.observer.adapt(dt, &self.e0, &terms1, &basis, &tau);
        } else {
            let g1 = self.observer.model_accel(&terms1, &tau, &self.f_hat);
            self.observer.integrate(dt, &g0, &g1, &e_prev);
            self.e0 = self.observer.v_hat - self.qd_m;
        }
        let (a1, eta1) = (m.a, m.eta);
        self.terms = terms1;
        if !self.e0.iter().all(|x| x.is_finite()) {
            self.termination = Some(Termination::Diverged);
            self.e0 = e_prev;
            return None;
        }
        let trust = [!self.sensor_fix[0], !self.sensor_fix[1], !self.sensor_fix[2]];
        self.kinematic.update(dt, &qd_prev, &self.qd_m, &a0, &a1, &self.q_raw, trust);

        // Thresholds and alarms.
        self.threshold.update(&eta0.sup(&eta1));
        self.thr = self.threshold.value();
        self.kin_thr = self.kinematic.threshold();
        let fixed = self.cfg.threshold.fixed;
        let (e0, thr) = (self.e0, self.thr);
        let (r, rthr) = (*self.kinematic.residual(), self.kin_thr);
        let crossed = Crossed {
            adaptive: [0, 1, 2].map(|j| e0[j].abs() > thr[j]),
            fixed: [0, 1, 2].map(|j| e0[j].abs() > fixed[j]),
            kinematic: [0, 1, 2].map(|j| r[j].abs() > rthr[j]),
        };
        self.raise_alarms(&crossed);
        Some(crossed.kinematic)
    }

    /// The alarms of a detecting step whose residuals crossed `c` (the first crossing
    /// of each residual), and the bank's start on the first alarm.
    #[inline]
    fn raise_alarms(&mut self, c: &Crossed) {
        let t = self.t;
        raise(&mut self.alarm_adaptive, t, |j| c.adaptive[j]);
        raise(&mut self.alarm_fixed, t, |j| c.fixed[j]);
        raise(&mut self.alarm_kinematic, t, |j| c.kinematic[j]);
        if let Some(ta) = self.alarm_time() {
            self.bank.start(ta);
        }
    }

    /// Whether this simulation's detection can run in lanes ([`DetectX4`]): its
    /// observer does not adapt (the fault estimates are held) and it trusts every
    /// position sensor (no dead reckoning reads the kinematic observer).
    #[inline]
    fn detects_in_lanes(&self) -> bool {
        !self.observer.adapting && self.sensor_fix == [false; 3]
    }

    /// What [`DetectX4`] holds of this simulation.
    #[inline]
    fn detect_state(&self) -> DetectState {
        let (th, k) = (&self.threshold, &self.kinematic);
        DetectState {
            v_hat: self.observer.v_hat.into(),
            e0: self.e0.into(),
            filt: th.filt.into(),
            q_hat: k.q_hat.into(),
            r: k.r.into(),
            kfilt: k.filt.into(),
            init: k.init.into(),
            thr: self.thr.into(),
            kin_thr: self.kin_thr.into(),
        }
    }

    /// Take back what [`DetectX4`] held.
    #[inline]
    fn set_detect_state(&mut self, s: &DetectState) {
        self.observer.v_hat = s.v_hat.into();
        self.e0 = s.e0.into();
        self.threshold.filt = s.filt.into();
        let k = &mut self.kinematic;
        (k.q_hat, k.r, k.filt, k.init) = (s.q_hat.into(), s.r.into(), s.kfilt.into(), s.init.into());
        (self.thr, self.kin_thr) = (s.thr.into(), s.kin_thr.into());
    }

    /// The constants of this simulation's detecting steps (while it
    /// [`Sim::detects_in_lanes`]).
    #[inline]
    fn detect_consts(&self) -> DetectConsts {
        let (th, k) = (&self.threshold, &self.kinematic);
        DetectConsts {
            gamma: self.observer.config().gamma.into(),
            h: self.observer.h.into(),
            f_hat: self.f_hat.into(),
            thr_dt: th.dt,
            decay: th.decay.into(),
            safety: th.safety,
            offset: th.offset.into(),
            ldt: k.ldt,
            kin_safety: k.safety,
            kin_offset: k.offset.into(),
            fixed: self.cfg.threshold.fixed.into(),
        }
    }

    /// The isolation part of [`Sim::physics_end_observe`] after
    /// [`Sim::observe_detect`] gave `kin_now`: the bank (its filters too unless
    /// `filters` is false: [`Sim::step_period4`] has run them in lanes), the
    /// torque-space alarm, adaptation on the alarm.
    #[inline]
    pub(crate) fn observe_isolate(
        &mut self,
        cmd: &Command,
        p: &PlantStep,
        m: &Measured,
        kin_now: [bool; 3],
        filters: bool,
    ) {
        let t = self.t;
        // The bank's input, for its filters (unless they ran in lanes) and its tests
        // (once started: `m`'s bounds are read only then).
        if filters || self.bank.active() {
            let (tau, tau0, th) = (p.tau, self.tau0, &self.cfg.threshold);
            let noise_gain: Vector3<f64> = self.filter_consts.noise_gain.into();
            let input = BankInput {
                t,
                dt: self.cfg.dt,
                gamma: &self.cfg.observer.gamma,
                terms: &self.terms,
                a0: &p.a0,
                a1: &m.a,
                w: &p.w0.sup(&m.w),
                noise_qd: &self.scenario.bounds.noise_qd,
                noise_sigmas: th.noise_sigmas,
                torque_filter: th.torque_filter,
                torque_floor: th.torque_floor,
                noise_gain: &noise_gain,
                tau: &tau,
                tau0: &tau0,
                q: &self.q_m,
                qd: &self.qd_m,
            };
            if filters {
                self.bank.filters.update_with(&self.filter_consts, &input, &m.coupling);
            }
            self.bank.update_tests(&input, &m.coupling, kin_now);
        }
        let (z, zb) = (self.bank.torque_residual(), self.bank.torque_threshold());
        raise(&mut self.alarm_torque, t, |j| z[j].abs() > zb[j]);
        if self.alarm_torque.time == Some(t) {
            // The bank starts on the torque alarm too; give it this step's data.
            self.bank.start(t);
        }
        if cmd.adapt_on_alarm && !self.observer.adapting && self.alarm_time().is_some() {
            self.start_adaptation();
        }
    }

    fn engage_now(&mut self) {
        if !self.engaged {
            self.engaged = true;
            self.engage_time = Some(self.t);
        }
        self.start_adaptation();
    }

    fn start_adaptation(&mut self) {
        if !self.observer.adapting {
            self.observer.adapting = true;
            self.adapt_time = Some(self.t);
        }
    }

    /// Advance one control period (`frame_skip` physics steps) with the command held.
    pub fn step_period<R: Rng + ?Sized>(&mut self, cmd: &Command, rng: &mut R) -> PeriodReport {
        self.step_period_laps(cmd, rng, &mut NoLaps)
    }

    /// [`Sim::step_period`], marking the end of each stage of its physics steps
    /// ([`Stage`]) in `laps`.
    #[inline]
    pub(crate) fn step_period_laps<R: Rng + ?Sized, L: Laps>(
        &mut self,
        cmd: &Command,
        rng: &mut R,
        laps: &mut L,
    ) -> PeriodReport {
        let mut rep = PeriodReport::default();
        let mut done = 0usize;
        for _ in 0..self.cfg.frame_skip {
            self.physics_step_laps(cmd, rng, laps);
            if self.termination.is_some() {
                rep.termination = self.termination;
                break;
            }
            done += 1;
            self.accumulate(&mut rep);
            laps.lap(Stage::Report);
            laps.steps(1);
        }
        self.finish_period(&mut rep, done);
        rep
    }

    /// Add the physics step that just ended to the period's report.
    #[inline]
    pub(crate) fn accumulate(&self, rep: &mut PeriodReport) {
        self.accumulate_track(rep);
        for j in 0..3 {
            let r = self.e0[j].abs();
            rep.peak_residual[j] = max(rep.peak_residual[j], r);
            rep.peak_ratio[j] = max(rep.peak_ratio[j], ratio(r, self.thr[j]));
            let k = ratio(self.kinematic.residual()[j].abs(), self.kin_thr[j]);
            rep.peak_kinematic_ratio[j] = max(rep.peak_kinematic_ratio[j], k);
            let z = ratio(self.bank.torque_residual()[j].abs(), self.bank.torque_threshold()[j]);
            rep.peak_torque_ratio[j] = max(rep.peak_torque_ratio[j], z);
        }
    }

    /// The tracking part of [`Sim::accumulate`] (the peaks' part is
    /// [`DetectX4::peaks`] in lanes).
    #[inline]
    fn accumulate_track(&self, rep: &mut PeriodReport) {
        let err = self.state.q - self.reference.0;
        rep.track_sq += err.component_mul(&err);
    }

    /// Close a period of `done` completed physics steps.
    #[inline]
    pub(crate) fn finish_period(&mut self, rep: &mut PeriodReport, done: usize) {
        if done > 0 {
            rep.track_sq /= done as f64;
        }
        self.tau0 = self.nominal_torque();
    }

    /// The kernel's alarm: the first crossing of any of its residuals: the velocity
    /// residual over the configured threshold kind, and (adaptive kind only) the
    /// torque-space residual over its bound and the kinematic residual over its
    /// threshold. Joints of every residual crossing at that instant.
    pub fn alarm(&self) -> Alarm {
        match self.cfg.threshold.kind {
            ThresholdKind::Fixed => self.alarm_fixed,
            ThresholdKind::Adaptive => first_alarm(&[self.alarm_adaptive, self.alarm_torque, self.alarm_kinematic]),
        }
    }

    /// `self.alarm().time` without building the joints (twice per physics step).
    #[inline]
    fn alarm_time(&self) -> Option<f64> {
        match self.cfg.threshold.kind {
            ThresholdKind::Fixed => self.alarm_fixed.time,
            ThresholdKind::Adaptive => {
                earliest([self.alarm_adaptive.time, self.alarm_torque.time, self.alarm_kinematic.time])
            }
        }
    }

    /// Serialise the whole state (bit-exact), sealed with a format tag and a checksum
    /// ([`crate::codec::seal`]).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        crate::codec::encode(self)
    }

    /// Restore a state saved with [`Sim::to_bytes`] (refused when its checksum does
    /// not match).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let mut sim: Sim = crate::codec::decode(bytes)?;
        sim.cfg.validate()?;
        let cfg = Arc::clone(&sim.cfg);
        sim.restore(cfg)?;
        Ok(sim)
    }

    /// After decoding a saved state: adopt the (validated) configuration `cfg`, check
    /// that the state is one the kernel could have reached with it, and rebuild the
    /// caches that are not saved. A state that fails is refused, never stepped.
    pub(crate) fn restore(&mut self, cfg: Arc<SimConfig>) -> Result<()> {
        let bad = |what: &str| Err(Error::State(format!("{what} (a damaged or hand-made state)")));
        self.cfg = cfg;
        self.scenario.validate()?;
        if *self.observer.config() != self.cfg.observer {
            return bad("the observer's configuration differs from the env's");
        }
        if !(self.t.is_finite() && self.t >= 0.0 && self.t <= 1e9) {
            return bad(&format!("time = {} is not in [0, 1e9] s", self.t));
        }
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        let vectors = [
            ("q", &self.state.q),
            ("qd", &self.state.qd),
            ("measured q", &self.q_m),
            ("raw q", &self.q_raw),
            ("measured qd", &self.qd_m),
            ("reference", &self.reference.0),
            ("reference velocity", &self.reference.1),
            ("reference acceleration", &self.reference.2),
        ];
        for (name, v) in vectors {
            if !finite(v) {
                return bad(&format!("{name} = {:?} is not finite", v.as_slice()));
            }
        }
        if !(self.ref_phase.is_plausible() && self.dist_phase.is_plausible()) {
            return bad("a sin or cos of the reference's or the disturbance's phases is not a finite value in [-1, 1]");
        }
        if self.bank.decision().joint.is_some_and(|j| j >= 3) {
            return bad("the isolated joint is not 0, 1 or 2");
        }
        let times = [self.engage_time, self.adapt_time, self.alarm_fixed.time, self.alarm_adaptive.time];
        let acted = self.scenario.faults.activation();
        if times.iter().chain(acted.iter()).flatten().any(|t| !t.is_finite() || *t < 0.0) {
            return bad("an event time is not finite and >= 0");
        }
        self.plant_dyn = self.scenario.plant.dynamics();
        self.model_dyn = self.scenario.model.dynamics();
        if let Some(omega) = self.scenario.reference.omega() {
            self.ref_phase.set_step(omega, self.cfg.dt);
        }
        self.dist_phase.set_step(&self.scenario.uncertainty.disturbance_omega, self.cfg.dt);
        self.filter_consts = FilterConsts::new(&bank_consts(&self.cfg, &self.scenario));
        self.substeps = plant_substeps(&self.scenario, self.cfg.dt)?;
        self.terms = self.model_dyn.terms(&self.q_m, &self.qd_m);
        Ok(())
    }
}

/// [`Sim`]'s RK4 sub-steps per physics step for `scenario` at `dt`: `[before, after]`
/// the first component fault's onset ([`plant::substeps`] of the unmodelled friction's
/// stiffness, plus the component faults' after).
fn plant_substeps(scenario: &Scenario, dt: f64) -> Result<[u32; 2]> {
    let inertia = scenario.plant.dynamics().min_inertia();
    let before = scenario.uncertainty.damping_bound();
    let after = before + scenario.faults.damping_bound();
    Ok([plant::substeps(&before, inertia, dt)?, plant::substeps(&after, inertia, dt)?])
}

/// The earliest of the times that are set.
#[inline]
fn earliest<const N: usize>(times: [Option<f64>; N]) -> Option<f64> {
    times.into_iter().flatten().reduce(f64::min)
}

fn first_alarm<const N: usize>(alarms: &[Alarm; N]) -> Alarm {
    let t = earliest(alarms.map(|a| a.time));
    let mut out = Alarm { time: t, joints: [false; 3] };
    for a in alarms {
        if a.time.is_some() && a.time == t {
            for j in 0..3 {
                out.joints[j] |= a.joints[j];
            }
        }
    }
    out
}

fn raise(alarm: &mut Alarm, t: f64, crossed: impl Fn(usize) -> bool) {
    if alarm.time.is_none() {
        let joints = [crossed(0), crossed(1), crossed(2)];
        if joints.iter().any(|&b| b) {
            *alarm = Alarm { time: Some(t), joints };
        }
    }
}

/// Read access to the simulation state.
impl Sim {
    /// Configuration.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }
    /// The scenario being simulated.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }
    /// Simulated time (s).
    pub fn time(&self) -> f64 {
        self.t
    }
    /// Physics steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }
    /// True state of the plant.
    pub fn state(&self) -> &State {
        &self.state
    }
    /// Measured positions.
    pub fn q_measured(&self) -> &Vector3<f64> {
        &self.q_m
    }
    /// Measured velocities.
    pub fn qd_measured(&self) -> &Vector3<f64> {
        &self.qd_m
    }
    /// The observer.
    pub fn observer(&self) -> &Observer {
        &self.observer
    }
    /// Residual `e0 = v̂ - q'_measured`.
    pub fn residual(&self) -> &Vector3<f64> {
        &self.e0
    }
    /// The residual mapped to torque space, `gamma ∘ (M e0)` with the nominal `M` at the
    /// measured state: in quasi-steady state this estimates the unexplained joint
    /// torque, which localises a fault that `e0` spreads over coupled joints.
    pub fn torque_residual(&self) -> Vector3<f64> {
        self.terms.mul(&self.e0).component_mul(&self.cfg.observer.gamma)
    }
    /// Current adaptive threshold `e0_bar`.
    pub fn adaptive_threshold(&self) -> &Vector3<f64> {
        &self.thr
    }
    /// Current estimate `f̂_theta`.
    pub fn f_hat(&self) -> &Vector3<f64> {
        &self.f_hat
    }
    /// The observer's estimate of the total fault torque, `diag(H) tau + f̂`.
    pub fn estimated_fault_torque(&self) -> Vector3<f64> {
        self.observer.h.component_mul(&self.tau) + self.f_hat
    }
    /// The true fault torque now: `(tau - tau_applied)` of the last step plus the
    /// component force at the current state (computed on demand, off the hot path).
    pub fn true_fault_torque(&self) -> Vector3<f64> {
        self.actuator_delta + self.scenario.faults.component_force(self.t, &self.state.q, &self.state.qd)
    }
    /// Nominal computed torque `tau0` at the current measured state.
    pub fn nominal_torque_now(&self) -> &Vector3<f64> {
        &self.tau0
    }
    /// Torque commanded in the last step (after accommodation, correction, saturation).
    pub fn commanded_torque(&self) -> &Vector3<f64> {
        &self.tau
    }
    /// Reference `(q_d, q_d', q_d'')` now.
    pub fn reference_now(&self) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        self.reference
    }
    /// Whether accommodation is engaged, and since when.
    pub fn engaged(&self) -> (bool, Option<f64>) {
        (self.engaged, self.engage_time)
    }
    /// The joints accommodation is engaged on.
    pub fn engaged_joints(&self) -> [bool; 3] {
        self.engaged_joints
    }
    /// When the adaptive laws started.
    pub fn adapt_time(&self) -> Option<f64> {
        self.adapt_time
    }
    /// Fixed-threshold alarm.
    pub fn alarm_fixed(&self) -> &Alarm {
        &self.alarm_fixed
    }
    /// Adaptive-threshold alarm (velocity residual).
    pub fn alarm_adaptive(&self) -> &Alarm {
        &self.alarm_adaptive
    }
    /// Torque-residual alarm (the isolation bank's `ζ` over its healthy bound).
    pub fn alarm_torque(&self) -> &Alarm {
        &self.alarm_torque
    }
    /// Kinematic-residual alarm.
    pub fn alarm_kinematic(&self) -> &Alarm {
        &self.alarm_kinematic
    }
    /// Kinematic residual `r = q_m - q̂` (raw measured position minus its estimate).
    pub fn kinematic_residual(&self) -> &Vector3<f64> {
        self.kinematic.residual()
    }
    /// Kinematic threshold `r_bar`.
    pub fn kinematic_threshold(&self) -> &Vector3<f64> {
        &self.kin_thr
    }
    /// The bound on the modelling uncertainty the adaptive thresholds are built on.
    pub fn model_bound(&self) -> &crate::threshold::ModelBound {
        self.threshold.bound()
    }
    /// The isolation bank.
    pub fn bank(&self) -> &IsolationBank {
        &self.bank
    }
    /// The isolation bank's decision.
    pub fn decision(&self) -> &Decision {
        self.bank.decision()
    }
    /// Joints whose position sensor is replaced by dead reckoning.
    pub fn sensor_fix(&self) -> [bool; 3] {
        self.sensor_fix
    }
    /// Why the simulation stopped, if it did.
    pub fn termination(&self) -> Option<Termination> {
        self.termination
    }
}

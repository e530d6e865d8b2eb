//! `CoreEnv`: one environment of the kernel, driven by the Python `ScaraFaultEnv`.

use numpy::{PyArray1, PyArray2};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use super::convert::{action_values, boolean, count, float, pair, parse_faults, scalar_or_vec3, string};
use super::{guarded, to_py_err};
use crate::env::RewardMode;
use crate::info::{InfoKind, INFO_FIELDS, INFO_LEN};
use crate::threshold::ThresholdKind;
use crate::{Env, EnvConfig, FaultKind, Observation, Preset, Profile, Role, SamplerConfig, StepOutcome};

/// A config value as the docs show it (`0.02`, `(100, 100, 100)` shown as `100`).
trait Show {
    fn show(&self) -> String;
}
impl Show for f64 {
    fn show(&self) -> String {
        crate::error::Num(*self).to_string()
    }
}
impl Show for usize {
    fn show(&self) -> String {
        self.to_string()
    }
}
impl Show for bool {
    fn show(&self) -> String {
        if *self { "True" } else { "False" }.into()
    }
}
impl Show for nalgebra::Vector3<f64> {
    fn show(&self) -> String {
        if self[0] == self[1] && self[1] == self[2] {
            self[0].show()
        } else {
            format!("({}, {}, {})", self[0].show(), self[1].show(), self[2].show())
        }
    }
}
impl Show for (f64, f64) {
    fn show(&self) -> String {
        format!("({}, {})", self.0.show(), self.1.show())
    }
}
impl Show for ThresholdKind {
    fn show(&self) -> String {
        match self {
            ThresholdKind::Adaptive => "\"adaptive\"".into(),
            ThresholdKind::Fixed => "\"fixed\"".into(),
        }
    }
}

/// The fault kinds of a mask as the docs show them.
struct KindMask(u32);
impl Show for KindMask {
    fn show(&self) -> String {
        if self.0 == crate::SamplerConfig::ALL_KINDS {
            return "all of FAULT_KINDS".into();
        }
        let names: Vec<_> = FaultKind::ALL
            .iter()
            .filter(|k| self.0 & (1 << k.index()) != 0)
            .map(|k| format!("{:?}", k.name()))
            .collect();
        format!("[{}]", names.join(", "))
    }
}
/// The profiles of a mask as the docs show them.
struct ProfileMask(u32);
impl Show for ProfileMask {
    fn show(&self) -> String {
        let names: Vec<_> = Profile::NAMES
            .iter()
            .enumerate()
            .filter(|(i, _)| self.0 & (1 << i) != 0)
            .map(|(_, n)| format!("{n:?}"))
            .collect();
        format!("[{}]", names.join(", "))
    }
}

fn reward_mode(v: &Bound<'_, PyAny>, key: &str) -> PyResult<RewardMode> {
    RewardMode::from_name(&string(v, key)?).map_err(to_py_err)
}

impl Show for RewardMode {
    fn show(&self) -> String {
        format!("\"{}\"", self.name())
    }
}

fn observation(v: &Bound<'_, PyAny>, key: &str) -> PyResult<Observation> {
    Observation::from_name(&string(v, key)?).map_err(to_py_err)
}

impl Show for Observation {
    fn show(&self) -> String {
        format!("\"{}\"", self.name())
    }
}

fn threshold_kind(v: &Bound<'_, PyAny>, key: &str) -> PyResult<ThresholdKind> {
    ThresholdKind::from_name(&string(v, key)?).map_err(to_py_err)
}

fn kind_mask(v: &Bound<'_, PyAny>, key: &str) -> PyResult<u32> {
    let mut mask = 0u32;
    for item in v.try_iter().map_err(|_| PyTypeError::new_err(format!("{key} must be a sequence of str")))? {
        let name = string(&item?, &format!("{key}[]"))?;
        mask |= 1 << FaultKind::from_name(&name).map_err(to_py_err)?.index();
    }
    Ok(mask)
}

fn profile_mask(v: &Bound<'_, PyAny>, key: &str) -> PyResult<u32> {
    let mut mask = 0u32;
    for item in v.try_iter().map_err(|_| PyTypeError::new_err(format!("{key} must be a sequence of str")))? {
        let name = string(&item?, &format!("{key}[]"))?;
        let p = Profile::from_name(&name).map_err(to_py_err)?;
        mask |= 1 << Profile::NAMES.iter().position(|n| *n == p.name()).unwrap_or(0);
    }
    Ok(mask)
}

/// One documented configuration key.
pub struct ConfigKey {
    /// Keyword name.
    pub key: &'static str,
    /// One-line description (with its unit and range).
    pub doc: &'static str,
    /// True when the default comes from the preset (the scenario sampler's keys).
    pub from_preset: bool,
    /// The default in the `randomized` preset, as the docs show it.
    pub default: fn(&EnvConfig) -> String,
    /// The value's type, from the converter that reads it: `float`, `int`, `bool`,
    /// `str`, `vec3` (a float or 3 floats), `pair` (low, high), `kinds` or `profiles`
    /// (lists of names). Study specs type-check their `[env]` keys with it.
    pub kind: &'static str,
}

macro_rules! config_keys {
    ($($key:literal: $conv:ident $(as $wrap:ident)? => $($field:ident).+, $doc:literal;)*) => {
        /// Every keyword argument of `CoreEnv(**config)` after `role` and `preset`: the
        /// binding's setters, `_core.CONFIG_KEYS` and the docs' kernel-option table are
        /// all generated from this one table.
        pub const CONFIG_TABLE: &[ConfigKey] = &[
            ConfigKey { key: "role", doc: "agent role: one of scara_fault.ROLES", from_preset: false, default: |c| format!("{:?}", c.role.name()), kind: "str" },
            ConfigKey { key: "preset", doc: "scenario distribution: \"randomized\" or \"paper\"", from_preset: false, default: |_| "\"randomized\"".into(), kind: "str" },
            $(ConfigKey {
                key: $key,
                doc: $doc,
                from_preset: config_keys!(@preset $($field).+),
                default: |c| { let v = &c.$($field).+; config_keys!(@show v $($wrap)?) },
                kind: config_keys!(@kind $conv),
            },)*
        ];

        /// Apply every key of `get` after the preset.
        fn apply_keys<'py>(cfg: &mut EnvConfig, get: impl Fn(&str) -> PyResult<Option<Bound<'py, PyAny>>>) -> PyResult<()> {
            $(if let Some(v) = get($key)? {
                cfg.$($field).+ = $conv(&v, $key)?;
            })*
            Ok(())
        }
    };
    (@preset sampler . $($rest:ident).+) => { true };
    (@preset $($rest:ident).+) => { false };
    (@kind float) => { "float" };
    (@kind count) => { "int" };
    (@kind boolean) => { "bool" };
    (@kind scalar_or_vec3) => { "vec3" };
    (@kind pair) => { "pair" };
    (@kind kind_mask) => { "kinds" };
    (@kind profile_mask) => { "profiles" };
    (@kind threshold_kind) => { "str" };
    (@kind reward_mode) => { "str" };
    (@kind observation) => { "str" };
    (@show $v:ident) => { Show::show($v) };
    (@show $v:ident $wrap:ident) => { Show::show(&$wrap(*$v)) };
}

config_keys! {
    "observation": observation => observation, "what the agent observes: \"diagnostic\" (the observer's residuals, thresholds and diagnosis), \"measurements\" (measured q and q', the reference and the commanded torque only: RL alone; no analytic baseline runs on it) or \"measurements_and_errors\" (the same plus q - q_d and q' - q_d')";
    "dt": float => sim.dt, "physics step (s), in [1e-6, 0.01]";
    "frame_skip": count => sim.frame_skip, "physics steps per env step, >= 1";
    "kp": scalar_or_vec3 => sim.control.kp, "computed-torque position gain magnitude (the paper's Kp = -kp), float or 3 floats, in (0, 1e6]";
    "kd": scalar_or_vec3 => sim.control.kd, "computed-torque velocity gain magnitude, float or 3 floats, in (0, 1e6]";
    "tau_max": scalar_or_vec3 => sim.control.tau_max, "actuator torque limit (N m, N m, N), in (0, 1e9]";
    "max_speed": float => sim.max_speed, "joint speed (rad/s, m/s) above which the episode ends as diverged";
    "l1": float => sampler.nominal.l1, "nominal link 1 length (m), in [1e-3, 100]";
    "l2": float => sampler.nominal.l2, "nominal link 2 length (m), in [1e-3, 100]";
    "l3": float => sampler.nominal.l3, "nominal stroke of the prismatic joint (m), >= 0.4 for the default reference";
    "m1": float => sampler.nominal.m1, "nominal link 1 mass (kg), in [1e-3, 1e6]";
    "m2": float => sampler.nominal.m2, "nominal link 2 mass (kg), in [1e-3, 1e6]";
    "m3": float => sampler.nominal.m3, "nominal link 3 mass (kg), in [1e-3, 1e6]";
    "g": float => sampler.nominal.g, "gravity (m/s^2), in [0, 100]";
    "observer_centres": count => sim.observer.centres, "RBF centres per joint for each of the position and velocity networks, in [1, 12]";
    "observer_width": float => sim.observer.width, "RBF width factor (each width is span / centres x width)";
    "observer_gamma": scalar_or_vec3 => sim.observer.gamma, "observer gain (1/s), float or 3 floats, in (0, 1e6] with gamma x dt < 1; the first two equal";
    "gain_h": float => sim.observer.gain_h, "adaptation gain of the actuator-fault estimate H, in [0, 1e6]";
    "gain_l": float => sim.observer.gain_l, "adaptation gain of the position-network weights L, in [0, 1e6]";
    "gain_s": float => sim.observer.gain_s, "adaptation gain of the velocity-network weights S, in [0, 1e6]";
    "dead_zone": float => sim.observer.dead_zone, "dead zone on abs(e0) below which adaptation pauses (rad/s)";
    "threshold": threshold_kind => sim.threshold.kind, "which velocity threshold raises the alarm: \"adaptive\" or \"fixed\"";
    "fixed_threshold": scalar_or_vec3 => sim.threshold.fixed, "fixed threshold (rad/s, rad/s, m/s), float or 3 floats";
    "threshold_rho": float => sim.threshold.rho, "initial value rho of the adaptive threshold, a bound on the initial residual (rad/s)";
    "threshold_safety": float => sim.threshold.safety, "safety factor of the bounds (below 1 the no-false-alarm guarantee is given up)";
    "threshold_noise_sigmas": float => sim.threshold.noise_sigmas, "noise allowance in stationary standard deviations (6: design false-alarm probability 2e-9 per test)";
    "threshold_floor": float => sim.threshold.floor, "floor of the velocity threshold (rad/s)";
    "kinematic_gain": float => sim.threshold.kinematic_gain, "kinematic residual's observer gain (1/s), in [0.01, 1e6] with gain x dt < 1";
    "kinematic_floor": float => sim.threshold.kinematic_floor, "floor of the kinematic threshold (rad)";
    "torque_filter": float => sim.threshold.torque_filter, "torque residual's filter rate (1/s), in [0.01, 1e6] with rate x dt < 1";
    "torque_floor": float => sim.threshold.torque_floor, "floor of the torque threshold (N m)";
    "healthy_prob": float => sampler.healthy_prob, "probability of a fault-free episode, in [0, 1]";
    "fault_kinds": kind_mask as KindMask => sampler.kinds, "kinds to sample, from scara_fault.FAULT_KINDS";
    "fault_profiles": profile_mask as ProfileMask => sampler.profiles, "profiles to sample, from scara_fault.FAULT_PROFILES";
    "max_faults": count => sampler.max_faults, "most simultaneous faults, in [1, 4]";
    "extra_fault_prob": float => sampler.extra_fault_prob, "probability of each further fault";
    "onset": pair => sampler.onset, "fault onset range (s), (low, high), each in [0, 1e6]";
    "magnitude_scale": pair => sampler.magnitude_scale, "range of the factor on the kinds' sampled magnitudes, each in [0, 100]";
    "mass_mismatch": float => sampler.mass_mismatch, "relative half-width of the true masses around the nominal";
    "length_mismatch": float => sampler.length_mismatch, "relative half-width of the true lengths";
    "payload": pair => sampler.payload, "payload mass range (kg) added to link 3";
    "friction_viscous": float => sampler.viscous, "largest unmodelled viscous friction (N m s/rad), in [0, 1000]";
    "friction_coulomb": float => sampler.coulomb, "largest unmodelled Coulomb friction (N m), in [0, 1000]";
    "disturbance": float => sampler.disturbance, "amplitude of the sinusoidal disturbance torque (N m), in [0, 1000]";
    "noise_q": float => sampler.noise_q, "position measurement noise std (rad, m), in [0, 1]";
    "noise_qd": float => sampler.noise_qd, "velocity measurement noise std (rad/s, m/s), in [0, 100]";
    "random_reference": boolean => sampler.random_reference, "draw a random reference per episode";
    "initial_offset": float => sampler.initial_offset, "largest initial offset from the reference per joint (rad, m), in [0, 1]";
    "plant_excess": float => sampler.plant_excess, "the true plant's box (masses, lengths, payload, friction, disturbance) relative to the box the thresholds assume, in [1, 10] (above 1: outside the guarantee)";
    "quantization": float => sampler.quantization, "position encoder resolution (rad, m), in [0, 0.1]; 0 continuous (outside the thresholds' premise)";
    "reward_tracking": float => reward.tracking, "weight of the tracking term";
    "reward_false_alarm": float => reward.false_alarm, "cost of engaging before any fault began";
    "reward_delay": float => reward.delay, "cost per second of a begun fault not yet accommodated";
    "reward_control": float => reward.control, "weight of the control-effort term (controller role)";
    "tracking_tol": scalar_or_vec3 => reward.tracking_tol, "tracking tolerance (rad, rad, m), in [1e-9, 1e6]";
    "reward_mode": reward_mode => reward.mode, "\"tracking\" (the terms above), \"score\" (the return is the benchmark's episode score; supervising roles) or \"isolation_score\" (its isolation-aware score: a detection pays only with exactly the faulty joints named; isolator role)";
    "score_horizon": float => reward.score_horizon, "episode length (s) over which the score mode pays a healthy episode's 100 (max_episode_steps x period)";
    "score_delay_scale": float => reward.score_delay_scale, "delay (s) at which a detection's score falls to 100/e";
    "action_scale": scalar_or_vec3 => action_scale, "torque per unit of normalised action (controller role)";
}

/// Keyword arguments accepted by `CoreEnv(**config)`.
pub fn config_keys() -> impl Iterator<Item = &'static str> {
    CONFIG_TABLE.iter().map(|k| k.key)
}

/// Build and validate an [`EnvConfig`] from keyword arguments.
pub(crate) fn build_config<'py>(kw: Option<&Bound<'py, PyDict>>) -> PyResult<EnvConfig> {
    let get = |k: &str| -> PyResult<Option<Bound<'py, PyAny>>> {
        match kw {
            Some(d) => Ok(d.get_item(k)?.filter(|v| !v.is_none())),
            None => Ok(None),
        }
    };
    if let Some(d) = kw {
        for (k, _) in d.iter() {
            let k = string(&k, "config key")?;
            if !config_keys().any(|c| c == k) {
                // Worded like CPython's own (clients such as TorchRL retry without a
                // keyword only when the message reads so).
                return Err(PyTypeError::new_err(format!("__init__() got an unexpected keyword argument '{k}'")));
            }
        }
    }
    let mut cfg = EnvConfig::default();
    if let Some(v) = get("role")? {
        cfg.role = Role::from_name(&string(&v, "role")?).map_err(to_py_err)?;
    }
    let preset = match get("preset")? {
        Some(v) => Preset::from_name(&string(&v, "preset")?).map_err(to_py_err)?,
        None => Preset::Randomized,
    };
    cfg.sampler = SamplerConfig::preset(preset);
    apply_keys(&mut cfg, get)?;
    cfg.validate().map_err(to_py_err)?;
    // The reference must fit the nominal stroke.
    crate::reference::Reference::default().validate(cfg.sampler.nominal.l3).map_err(|_| {
        PyValueError::new_err(format!(
            "l3 = {} m is too short for the default reference (needs >= 0.4 m)",
            cfg.sampler.nominal.l3
        ))
    })?;
    Ok(cfg)
}

/// One kernel environment. Private: use `scara_fault.ScaraFaultEnv`.
#[pyclass(module = "scara_fault._core")]
pub struct CoreEnv {
    env: Env,
    outcome: StepOutcome,
    /// Set when a step or reset panicked: the env refuses to step until reset.
    poisoned: Option<String>,
}

fn obs_array<'py>(py: Python<'py>, env: &Env) -> Bound<'py, PyArray1<f64>> {
    let n = env.config().obs_dim();
    let mut buf = [0.0f64; crate::role::MAX_OBS];
    env.write_obs(&mut buf[..n]);
    PyArray1::from_slice(py, &buf[..n])
}

#[pymethods]
impl CoreEnv {
    #[new]
    #[pyo3(signature = (**config))]
    fn new(config: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let cfg = build_config(config)?;
        let env = guarded(|| Env::new(cfg).map_err(to_py_err))?;
        Ok(Self { env, outcome: StepOutcome::default(), poisoned: None })
    }

    /// Observation length.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.env.config().obs_dim()
    }

    /// What the agent observes: `"diagnostic"` or `"measurements"`.
    #[getter]
    fn observation(&self) -> &'static str {
        self.env.config().observation.name()
    }

    /// The role's name, one of `scara_fault.ROLES`.
    #[getter]
    fn role(&self) -> &'static str {
        self.env.config().role.name()
    }

    /// Control period (s).
    #[getter]
    fn period(&self) -> f64 {
        let s = &self.env.config().sim;
        s.dt * s.frame_skip as f64
    }

    /// Fixed threshold per joint.
    #[getter]
    fn fixed_threshold(&self) -> Vec<f64> {
        self.env.config().sim.threshold.fixed.as_slice().to_vec()
    }

    /// Action scale per joint (controller role).
    #[getter]
    fn action_scale(&self) -> Vec<f64> {
        self.env.config().action_scale.as_slice().to_vec()
    }

    /// Start an episode; returns the first observation.
    ///
    /// `faults`: a list of fault dicts replacing the sampled faults (`[]` = healthy);
    /// `healthy`: force a healthy or a faulty draw.
    #[pyo3(signature = (seed=None, faults=None, healthy=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
        faults: Option<&Bound<'py, PyAny>>,
        healthy: Option<bool>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let set = faults.map(parse_faults).transpose()?;
        let env = &mut self.env;
        let done = guarded(|| env.reset(seed, set, healthy).map_err(to_py_err));
        if let Err(e) = &done {
            if e.is_instance_of::<pyo3::exceptions::PyRuntimeError>(py) {
                self.poisoned = Some(e.to_string());
            }
            return Err(done.unwrap_err());
        }
        self.poisoned = None;
        self.outcome = StepOutcome::default();
        Ok(obs_array(py, &self.env))
    }

    /// One step with an action of the env's role (the types its Gymnasium space
    /// accepts; values validated by the kernel): returns `(obs, reward, terminated)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool)> {
        if let Some(msg) = &self.poisoned {
            return Err(pyo3::exceptions::PyRuntimeError::new_err(msg.clone()));
        }
        let (values, n) = action_values(action, self.env.config().role.action_space())?;
        let env = &mut self.env;
        let out = match guarded(|| env.step_values(&values[..n]).map_err(to_py_err)) {
            Ok(out) => out,
            Err(e) => {
                if e.is_instance_of::<pyo3::exceptions::PyRuntimeError>(py) {
                    self.poisoned = Some(e.to_string());
                }
                return Err(e);
            }
        };
        self.outcome = out;
        Ok((obs_array(py, &self.env), out.reward.total(), out.termination.is_some()))
    }

    /// The last step's reward terms (`reward_tracking`, ...: `RewardTerms::NAMES`) as
    /// NumPy scalars, the env's default `info` (the vector env's too).
    fn reward_info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        self.put_reward_terms(py, &d)?;
        Ok(d)
    }

    /// Ground truth and diagnostics of the last step (the kernel's info table,
    /// `_core.INFO_FIELDS`, plus the reward terms and `false_alarm`): NumPy scalars and
    /// fixed-shape arrays only (stackable by vector wrappers, TorchRL and tree
    /// utilities), the time of an event that has not happened `+inf`.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        self.put_reward_terms(py, &d)?;
        let keys = info_keys(py);
        let (false_alarm_key, field_keys) = keys[crate::env::RewardTerms::NAMES.len()..].split_at(1);
        d.set_item(false_alarm_key[0].bind(py), np_scalar(py, self.outcome.false_alarm)?)?;
        let mut values = [0.0; INFO_LEN];
        crate::info::write_info(&self.env, &mut values, false);
        let mut at = 0;
        for (f, key) in INFO_FIELDS.iter().zip(field_keys) {
            let v = &values[at..at + f.len()];
            at += f.len();
            let item: Bound<'py, PyAny> = match (f.kind, f.shape) {
                (InfoKind::Float, []) => np_scalar(py, v[0])?,
                (InfoKind::Flag, []) => np_scalar(py, v[0] != 0.0)?,
                (InfoKind::Int, []) => np_scalar(py, v[0] as i64)?,
                (InfoKind::Float, [_]) => PyArray1::from_slice(py, v).into_any(),
                (InfoKind::Flag, [n]) => PyArray1::from_iter(py, v.iter().take(*n).map(|x| *x != 0.0)).into_any(),
                (InfoKind::Int, [n]) => PyArray1::from_iter(py, v.iter().take(*n).map(|x| *x as i64)).into_any(),
                (_, [rows, cols]) => PyArray2::from_owned_array(
                    py,
                    numpy::ndarray::Array2::from_shape_fn((*rows, *cols), |(i, j)| v[i * cols + j]),
                )
                .into_any(),
                _ => {
                    return Err(pyo3::exceptions::PyRuntimeError::new_err(format!(
                        "info field {} has an unsupported shape",
                        f.name
                    )))
                }
            };
            d.set_item(key.bind(py), item)?;
        }
        Ok(d)
    }

    /// The bound `Ē >= |(M_n - M_t) M_t⁻¹|` over the uncertainty box at the current
    /// measured state (3x3 nested lists; docs/theory.md section 3). Off the hot path.
    fn coupling_bound(&self) -> Vec<Vec<f64>> {
        let s = self.env.sim();
        let terms = s.scenario().model.terms(s.q_measured(), s.qd_measured());
        s.model_bound().coupling_bound(&terms).iter().map(|r| r.to_vec()).collect()
    }

    /// The nominal arm parameters (what the controller knows), for rendering.
    fn arm_lengths(&self) -> (f64, f64, f64) {
        let p = self.env.sim().scenario().model;
        (p.l1, p.l2, p.l3)
    }

    fn __reduce__<'py>(
        slf: &Bound<'py, Self>,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, (Bound<'py, PyBytes>,))> {
        let ctor = slf.get_type().getattr("_from_state")?;
        let blob = slf.borrow().env.to_bytes().map_err(to_py_err)?;
        Ok((ctor, (PyBytes::new(py, &blob),)))
    }

    /// Rebuild from `__reduce__`'s bytes.
    #[staticmethod]
    fn _from_state(state: &[u8]) -> PyResult<Self> {
        let env = guarded(|| Env::from_bytes(state).map_err(to_py_err))?;
        Ok(Self { env, outcome: StepOutcome::default(), poisoned: None })
    }
}

impl CoreEnv {
    /// The last step's reward terms into `d` under their interned keys (the first
    /// [`RewardTerms::NAMES`](crate::env::RewardTerms::NAMES) of [`info_keys`]): the
    /// default info's whole content and the start of the full one.
    fn put_reward_terms(&self, py: Python<'_>, d: &Bound<'_, PyDict>) -> PyResult<()> {
        for (k, v) in info_keys(py).iter().zip(self.outcome.reward.to_array()) {
            d.set_item(k.bind(py), np_scalar(py, v)?)?;
        }
        Ok(())
    }
}

/// The keys of [`CoreEnv::info`] in its order (the reward terms, `false_alarm`, then
/// [`INFO_FIELDS`]), made once as interned Python strings: a `&str` key is a new
/// `str` (and its hash) on every insert, 51 per step.
fn info_keys(py: Python<'_>) -> &[Py<pyo3::types::PyString>] {
    static KEYS: pyo3::sync::PyOnceLock<Vec<Py<pyo3::types::PyString>>> = pyo3::sync::PyOnceLock::new();
    KEYS.get_or_init(py, || {
        let names = crate::env::RewardTerms::NAMES.into_iter().chain(["false_alarm"]);
        names.chain(INFO_FIELDS.iter().map(|f| f.name)).map(|n| pyo3::types::PyString::intern(py, n).unbind()).collect()
    })
}

/// A NumPy scalar (`np.float64`, `np.bool_`, `np.int64`) made directly through NumPy's C
/// API (`PyArray_Scalar` copies the value and does not steal the descriptor).
pub(crate) fn np_scalar<'py, T: numpy::Element + Copy>(py: Python<'py>, value: T) -> PyResult<Bound<'py, PyAny>> {
    use numpy::PyArrayDescrMethods;
    let descr = T::get_dtype(py);
    let mut value = value;
    // SAFETY: `value` is a live `T` for the call and `descr` is `T`'s dtype.
    unsafe {
        let ptr = numpy::npyffi::PY_ARRAY_API.PyArray_Scalar(
            py,
            (&mut value as *mut T).cast::<std::ffi::c_void>(),
            descr.as_dtype_ptr(),
            std::ptr::null_mut(),
        );
        Bound::from_owned_ptr_or_err(py, ptr)
    }
}

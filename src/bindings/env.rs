//! `CoreEnv`: one environment of the kernel, driven by the Python `ScaraFaultEnv`.

use numpy::{PyArray1, PyArray2, PyReadonlyArray1};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use super::convert::{boolean, count, float, pair, parse_faults, scalar_or_vec3, string, vec3};
use super::{guarded, to_py_err};
use crate::{Action, Env, EnvConfig, FaultKind, Preset, Profile, Role, SamplerConfig, StepOutcome, ThresholdKind};

/// Keyword arguments accepted by `CoreEnv(**config)`.
pub const CONFIG_KEYS: &[&str] = &[
    "role",
    "preset",
    "dt",
    "frame_skip",
    "kp",
    "kd",
    "tau_max",
    "max_speed",
    "l1",
    "l2",
    "l3",
    "m1",
    "m2",
    "m3",
    "g",
    "observer_centres",
    "observer_width",
    "observer_gamma",
    "gain_h",
    "gain_l",
    "gain_s",
    "dead_zone",
    "threshold",
    "fixed_threshold",
    "threshold_rho",
    "threshold_safety",
    "threshold_noise_sigmas",
    "threshold_floor",
    "kinematic_gain",
    "kinematic_floor",
    "torque_filter",
    "torque_floor",
    "healthy_prob",
    "fault_kinds",
    "fault_profiles",
    "max_faults",
    "extra_fault_prob",
    "onset",
    "magnitude_scale",
    "mass_mismatch",
    "length_mismatch",
    "payload",
    "friction_viscous",
    "friction_coulomb",
    "disturbance",
    "noise_q",
    "noise_qd",
    "random_reference",
    "initial_offset",
    "reward_tracking",
    "reward_false_alarm",
    "reward_delay",
    "reward_control",
    "tracking_tol",
    "action_scale",
];

/// Build and validate an [`EnvConfig`] from keyword arguments.
pub(crate) fn build_config(kw: Option<&Bound<'_, PyDict>>) -> PyResult<EnvConfig> {
    let get = |k: &str| -> PyResult<Option<Bound<'_, PyAny>>> {
        match kw {
            Some(d) => Ok(d.get_item(k)?.filter(|v| !v.is_none())),
            None => Ok(None),
        }
    };
    if let Some(d) = kw {
        for (k, _) in d.iter() {
            let k = string(&k, "config key")?;
            if !CONFIG_KEYS.contains(&k.as_str()) {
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
    macro_rules! set {
        ($key:literal, $conv:ident, $($field:tt)+) => {
            if let Some(v) = get($key)? {
                cfg.$($field)+ = $conv(&v, $key)?;
            }
        };
    }
    set!("dt", float, sim.dt);
    set!("frame_skip", count, sim.frame_skip);
    set!("kp", scalar_or_vec3, sim.control.kp);
    set!("kd", scalar_or_vec3, sim.control.kd);
    set!("tau_max", scalar_or_vec3, sim.control.tau_max);
    set!("max_speed", float, sim.max_speed);
    set!("l1", float, sampler.nominal.l1);
    set!("l2", float, sampler.nominal.l2);
    set!("l3", float, sampler.nominal.l3);
    set!("m1", float, sampler.nominal.m1);
    set!("m2", float, sampler.nominal.m2);
    set!("m3", float, sampler.nominal.m3);
    set!("g", float, sampler.nominal.g);
    set!("observer_centres", count, sim.observer.centres);
    set!("observer_width", float, sim.observer.width);
    set!("observer_gamma", scalar_or_vec3, sim.observer.gamma);
    set!("gain_h", float, sim.observer.gain_h);
    set!("gain_l", float, sim.observer.gain_l);
    set!("gain_s", float, sim.observer.gain_s);
    set!("dead_zone", float, sim.observer.dead_zone);
    if let Some(v) = get("threshold")? {
        cfg.sim.threshold.kind = ThresholdKind::from_name(&string(&v, "threshold")?).map_err(to_py_err)?;
    }
    set!("fixed_threshold", scalar_or_vec3, sim.threshold.fixed);
    set!("threshold_rho", float, sim.threshold.rho);
    set!("threshold_safety", float, sim.threshold.safety);
    set!("threshold_noise_sigmas", float, sim.threshold.noise_sigmas);
    set!("threshold_floor", float, sim.threshold.floor);
    set!("kinematic_gain", float, sim.threshold.kinematic_gain);
    set!("kinematic_floor", float, sim.threshold.kinematic_floor);
    set!("torque_filter", float, sim.threshold.torque_filter);
    set!("torque_floor", float, sim.threshold.torque_floor);
    set!("healthy_prob", float, sampler.healthy_prob);
    if let Some(v) = get("fault_kinds")? {
        let mut mask = 0u32;
        for item in v.try_iter().map_err(|_| PyTypeError::new_err("fault_kinds must be a sequence of str"))? {
            let name = string(&item?, "fault_kinds[]")?;
            mask |= 1 << FaultKind::from_name(&name).map_err(to_py_err)?.index();
        }
        cfg.sampler.kinds = mask;
    }
    if let Some(v) = get("fault_profiles")? {
        let mut mask = 0u32;
        for item in v.try_iter().map_err(|_| PyTypeError::new_err("fault_profiles must be a sequence of str"))? {
            let name = string(&item?, "fault_profiles[]")?;
            let p = Profile::from_name(&name).map_err(to_py_err)?;
            mask |= 1 << Profile::NAMES.iter().position(|n| *n == p.name()).unwrap_or(0);
        }
        cfg.sampler.profiles = mask;
    }
    set!("max_faults", count, sampler.max_faults);
    set!("extra_fault_prob", float, sampler.extra_fault_prob);
    set!("onset", pair, sampler.onset);
    set!("magnitude_scale", pair, sampler.magnitude_scale);
    set!("mass_mismatch", float, sampler.mass_mismatch);
    set!("length_mismatch", float, sampler.length_mismatch);
    set!("payload", pair, sampler.payload);
    set!("friction_viscous", float, sampler.viscous);
    set!("friction_coulomb", float, sampler.coulomb);
    set!("disturbance", float, sampler.disturbance);
    set!("noise_q", float, sampler.noise_q);
    set!("noise_qd", float, sampler.noise_qd);
    set!("random_reference", boolean, sampler.random_reference);
    set!("initial_offset", float, sampler.initial_offset);
    set!("reward_tracking", float, reward.tracking);
    set!("reward_false_alarm", float, reward.false_alarm);
    set!("reward_delay", float, reward.delay);
    set!("reward_control", float, reward.control);
    set!("tracking_tol", scalar_or_vec3, reward.tracking_tol);
    set!("action_scale", scalar_or_vec3, action_scale);
    cfg.validate().map_err(to_py_err)?;
    // The reference must fit the nominal stroke.
    crate::Reference::default().validate(cfg.sampler.nominal.l3).map_err(|_| {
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
    let n = env.config().role.obs_dim();
    let mut buf = [0.0f64; crate::MAX_OBS];
    env.write_obs(&mut buf[..n]);
    PyArray1::from_slice(py, &buf[..n])
}

#[pymethods]
impl CoreEnv {
    #[new]
    #[pyo3(signature = (**config))]
    fn new(config: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let cfg = build_config(config)?;
        let env = Env::new(cfg).map_err(to_py_err)?;
        Ok(Self { env, outcome: StepOutcome::default(), poisoned: None })
    }

    /// Observation length.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.env.config().role.obs_dim()
    }

    /// `"supervisor"` or `"controller"`.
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

    /// Supervisor step: returns `(obs, reward, terminated)`.
    fn step_supervisor<'py>(
        &mut self,
        py: Python<'py>,
        engage: bool,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool)> {
        if self.env.config().role != Role::Supervisor {
            return Err(PyValueError::new_err("step_supervisor called on an env whose role is not 'supervisor'"));
        }
        self.apply(py, Action::Engage(engage))
    }

    /// Isolator step: `joints` are three 0/1 flags naming the faulty joints; returns
    /// `(obs, reward, terminated)`.
    fn step_isolator<'py>(
        &mut self,
        py: Python<'py>,
        joints: [bool; 3],
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool)> {
        if self.env.config().role != Role::Isolator {
            return Err(PyValueError::new_err("step_isolator called on an env whose role is not 'isolator'"));
        }
        self.apply(py, Action::Isolate(joints))
    }

    /// Controller step with a normalised action in `[-1, 1]³`: returns `(obs, reward, terminated)`.
    fn step_controller<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool)> {
        if self.env.config().role != Role::Controller {
            return Err(PyValueError::new_err("step_controller called on an env whose role is not 'controller'"));
        }
        let a = vec3(action.as_any(), "action")?;
        if a.iter().any(|x| x.abs() > 1.0) {
            return Err(PyValueError::new_err(format!(
                "action = {:?} is out of range: each entry must be in [-1, 1]",
                a.as_slice()
            )));
        }
        self.apply(py, Action::Correction(a))
    }

    /// Ground truth and diagnostics of the last step: NumPy scalars and fixed-shape
    /// arrays only (stackable by vector wrappers, TorchRL and tree utilities), the time
    /// of an event that has not happened `+inf`, plus the variable-length `faults` list.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let s = self.env.sim();
        let r = &self.outcome.reward;
        let arr = |v: &nalgebra::Vector3<f64>| PyArray1::from_slice(py, v.as_slice());
        let flags = |m: [bool; 3]| PyArray1::from_slice(py, &m);
        let when = |t: Option<f64>| t.unwrap_or(f64::INFINITY);
        let faults = s.scenario().faults;
        let onset = faults.first_onset();
        let (engaged, engage_time) = s.engaged();
        let dec = s.decision();
        let detection_delay = match (onset, s.alarm().time) {
            (Some(t0), Some(ta)) if ta >= t0 => ta - t0,
            _ => f64::INFINITY,
        };
        let floats: [(&str, f64); 14] = [
            ("reward_tracking", r.tracking),
            ("reward_false_alarm", r.false_alarm),
            ("reward_delay", r.delay),
            ("reward_control", r.control),
            ("time", s.time()),
            ("fault_onset", when(onset)),
            ("engage_time", when(engage_time)),
            ("adapt_time", when(s.adapt_time())),
            ("alarm_time", when(s.alarm().time)),
            ("alarm_time_velocity", when(s.alarm_adaptive().time)),
            ("alarm_time_fixed", when(s.alarm_fixed().time)),
            ("alarm_time_torque", when(s.alarm_torque().time)),
            ("alarm_time_kinematic", when(s.alarm_kinematic().time)),
            ("isolation_time", when(dec.joint_time)),
        ];
        for (k, v) in floats {
            d.set_item(k, np_scalar(py, v)?)?;
        }
        d.set_item("detection_delay", np_scalar(py, detection_delay)?)?;
        let bools: [(&str, bool); 5] = [
            ("healthy", faults.is_empty()),
            ("fault_active", onset.is_some_and(|t0| s.time() >= t0)),
            ("engaged", engaged),
            ("false_alarm", self.outcome.false_alarm),
            ("diverged", s.termination().is_some()),
        ];
        for (k, v) in bools {
            d.set_item(k, np_scalar(py, v)?)?;
        }
        // -1 / 0 while undecided; the category codes are scara_fault.ISOLATED_CATEGORIES.
        let category = if dec.joint.is_some() { i64::from(dec.category_code()) } else { 0 };
        d.set_item("isolated_joint", np_scalar(py, dec.joint.map_or(-1, |j| j as i64))?)?;
        d.set_item("isolated_category", np_scalar(py, category)?)?;
        d.set_item("fault_joints", flags(faults.onset_mask(f64::INFINITY)))?;
        d.set_item("engaged_joints", flags(s.engaged_joints()))?;
        d.set_item("alarm_joints", flags(s.alarm().joints))?;
        d.set_item("excluded_joints", flags(s.bank().excluded_joints()))?;
        d.set_item("kinematic_residual", arr(s.kinematic_residual()))?;
        d.set_item("kinematic_threshold", arr(s.kinematic_threshold()))?;
        d.set_item("torque_residual", arr(s.bank().torque_residual()))?;
        d.set_item("torque_threshold", arr(s.bank().torque_threshold()))?;
        d.set_item("residual", arr(s.residual()))?;
        d.set_item("threshold", arr(s.adaptive_threshold()))?;
        d.set_item("true_fault_torque", arr(&s.true_fault_torque()))?;
        d.set_item("estimated_fault_torque", arr(&s.estimated_fault_torque()))?;
        d.set_item("h_estimate", arr(&s.observer().h))?;
        d.set_item("torque", arr(s.commanded_torque()))?;
        d.set_item("nominal_torque", arr(s.nominal_torque_now()))?;
        let (qr, vr, _) = s.reference_now();
        d.set_item("q", arr(&s.state().q))?;
        d.set_item("qd", arr(&s.state().qd))?;
        d.set_item("q_ref", arr(&qr))?;
        d.set_item("qd_ref", arr(&vr))?;
        d.set_item("position_error", arr(&(s.state().q - qr)))?;
        d.set_item("velocity_error", arr(&(s.state().qd - vr)))?;
        d.set_item("tracking_sq", arr(&self.env.last_report().track_sq))?;
        // The episode's faults, fixed-shape so that every client can stack the info:
        // one row per fault slot `[kind, joint, magnitude, onset, profile]` (codes index
        // FAULT_KINDS and FAULT_PROFILES), unused slots `[-1, -1, 0, inf, -1]`;
        // scara_fault.decode_faults turns it into dicts.
        let mut rows = [[-1.0, -1.0, 0.0, f64::INFINITY, -1.0]; crate::MAX_FAULTS];
        for (row, f) in rows.iter_mut().zip(faults.iter()) {
            let profile = Profile::NAMES.iter().position(|n| *n == f.profile.name()).unwrap_or(0);
            *row = [f.kind.index() as f64, f.joint as f64, f.magnitude, f.onset, profile as f64];
        }
        d.set_item("faults", PyArray2::from_owned_array(py, ndarray_rows(&rows)))?;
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
        let blob = slf.borrow().env.to_bytes();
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
    fn apply<'py>(&mut self, py: Python<'py>, action: Action) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool)> {
        if let Some(msg) = &self.poisoned {
            return Err(pyo3::exceptions::PyRuntimeError::new_err(msg.clone()));
        }
        let env = &mut self.env;
        let out = match guarded(|| Ok(env.step(action))) {
            Ok(out) => out,
            Err(e) => {
                self.poisoned = Some(e.to_string());
                return Err(e);
            }
        };
        self.outcome = out;
        Ok((obs_array(py, &self.env), out.reward.total(), out.termination.is_some()))
    }
}

fn ndarray_rows<const N: usize>(rows: &[[f64; N]]) -> numpy::ndarray::Array2<f64> {
    numpy::ndarray::Array2::from_shape_fn((rows.len(), N), |(i, j)| rows[i][j])
}

/// A NumPy scalar (`np.float64`, `np.bool_`, `np.int64`) made directly through NumPy's C
/// API (`PyArray_Scalar` copies the value and does not steal the descriptor).
fn np_scalar<'py, T: numpy::Element + Copy>(py: Python<'py>, value: T) -> PyResult<Bound<'py, PyAny>> {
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

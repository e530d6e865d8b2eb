//! `CoreEnv`: one environment of the kernel, driven by the Python `ScaraFaultEnv`.

use numpy::{PyArray1, PyArray2};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use super::convert::{action_values, boolean, count, float, pair, parse_faults, scalar_or_vec3, string};
use super::{guarded, to_py_err};
use crate::{Env, EnvConfig, FaultKind, InfoKind, Preset, Profile, Role, SamplerConfig, StepOutcome, ThresholdKind};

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

    /// Ground truth and diagnostics of the last step (the kernel's info table,
    /// `_core.INFO_FIELDS`, plus the reward terms and `false_alarm`): NumPy scalars and
    /// fixed-shape arrays only (stackable by vector wrappers, TorchRL and tree
    /// utilities), the time of an event that has not happened `+inf`.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let r = &self.outcome.reward;
        for (k, v) in [
            ("reward_tracking", r.tracking),
            ("reward_false_alarm", r.false_alarm),
            ("reward_delay", r.delay),
            ("reward_control", r.control),
        ] {
            d.set_item(k, np_scalar(py, v)?)?;
        }
        d.set_item("false_alarm", np_scalar(py, self.outcome.false_alarm)?)?;
        let mut values = [0.0; crate::INFO_LEN];
        crate::info::write_info(&self.env, &mut values, false);
        let mut at = 0;
        for f in crate::INFO_FIELDS {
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
            d.set_item(f.name, item)?;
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

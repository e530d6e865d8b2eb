//! `CoreBatch`: the batched kernel behind `scara_fault.ScaraFaultVectorEnv`.

use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadwriteArray2};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use super::convert::{batch_action_values, parse_faults};
use super::env::build_config;
use super::{guarded, to_py_err};
use crate::batch::Buffer;
use crate::{Autoreset, BatchEnv, ResetFaults};

/// Many kernel environments stepped in one call (private; use the vector env).
#[pyclass(module = "scara_fault._core")]
pub struct CoreBatch {
    inner: BatchEnv,
}

/// A read-only NumPy view of one output buffer (`n` rows of `width`; 1-D when the
/// width is 1 and the buffer is not an observation), kept alive by the `CoreBatch`.
fn borrow_view<'py, T: numpy::Element>(
    owner: &Bound<'py, CoreBatch>,
    data: &[T],
    n: usize,
    width: usize,
    always_2d: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let arr = if width == 1 && !always_2d {
        let v = numpy::ndarray::ArrayView1::from_shape(n, data).map_err(|e| PyValueError::new_err(e.to_string()))?;
        // SAFETY: the buffers are allocated with the batch and never reallocated (their
        // lengths are fixed), and `owner` (the base object) keeps the batch alive.
        unsafe { PyArray1::borrow_from_array(&v, owner.clone().into_any()) }.into_any()
    } else {
        let v = numpy::ndarray::ArrayView2::from_shape((n, width), data)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        // SAFETY: as above.
        unsafe { PyArray2::borrow_from_array(&v, owner.clone().into_any()) }.into_any()
    };
    arr.call_method1("setflags", (false,))?;
    Ok(arr)
}

#[pymethods]
impl CoreBatch {
    #[new]
    #[pyo3(signature = (num_envs, num_threads, max_episode_steps, autoreset, **config))]
    fn new(
        num_envs: i64,
        num_threads: i64,
        max_episode_steps: i64,
        autoreset: &str,
        config: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        if num_envs < 1 || num_envs as u64 > crate::MAX_ENVS as u64 {
            return Err(PyValueError::new_err(format!(
                "num_envs = {num_envs} is out of range: must be an integer in [1, {}]",
                crate::MAX_ENVS
            )));
        }
        if !(1..=1024).contains(&num_threads) {
            return Err(PyValueError::new_err(format!(
                "num_threads = {num_threads} is out of range: must be in [1, 1024]"
            )));
        }
        if max_episode_steps < 0 {
            return Err(PyValueError::new_err(format!(
                "max_episode_steps = {max_episode_steps} is out of range: must be >= 1 (or None for no limit)"
            )));
        }
        let cfg = build_config(config)?;
        let mode = Autoreset::from_name(autoreset).map_err(to_py_err)?;
        let inner = guarded(|| {
            BatchEnv::new(cfg, num_envs as usize, num_threads as usize, max_episode_steps as u64, mode)
                .map_err(to_py_err)
        })?;
        Ok(Self { inner })
    }

    /// The batch's state as sealed bytes ([`BatchEnv::to_bytes`]): every sub-env,
    /// its configuration and its pending autoreset.
    fn _state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let blob = guarded(|| self.inner.to_bytes().map_err(to_py_err))?;
        Ok(PyBytes::new(py, &blob))
    }

    /// Rebuild from [`CoreBatch::_state`]'s bytes on `num_threads` threads.
    #[staticmethod]
    fn _from_state(state: &[u8], num_threads: i64) -> PyResult<Self> {
        if !(1..=1024).contains(&num_threads) {
            return Err(PyValueError::new_err(format!(
                "num_threads = {num_threads} is out of range: must be in [1, 1024]"
            )));
        }
        let inner = guarded(|| BatchEnv::from_bytes(state, num_threads as usize).map_err(to_py_err))?;
        Ok(Self { inner })
    }

    /// Observation length per sub-env.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
    }

    /// What the agents observe: `"diagnostic"` or `"measurements"`.
    #[getter]
    fn observation(&self) -> &'static str {
        self.inner.observation().name()
    }

    /// Control period of sub-env 0 (s); [`CoreBatch::configure`] may give others theirs.
    #[getter]
    fn period(&self) -> f64 {
        self.inner.env(0).map_or(f64::NAN, |e| {
            let s = &e.config().sim;
            s.dt * s.frame_skip as f64
        })
    }

    /// The agent role of every sub-env.
    #[getter]
    fn role(&self) -> &'static str {
        self.inner.env(0).map_or("supervisor", |e| e.config().role.name())
    }

    /// Fixed threshold per joint.
    #[getter]
    fn fixed_threshold(&self) -> Vec<f64> {
        self.inner.env(0).map_or(vec![0.02; 3], |e| e.config().sim.threshold.fixed.as_slice().to_vec())
    }

    /// Action scale per joint (controller role).
    #[getter]
    fn action_scale(&self) -> Vec<f64> {
        self.inner.env(0).map_or(vec![1.0; 3], |e| e.config().action_scale.as_slice().to_vec())
    }

    /// Threads in use.
    #[getter]
    fn threads(&self) -> usize {
        self.inner.threads()
    }

    /// Reset the masked sub-envs (all when `mask` is None); the observations go to
    /// the `obs` output buffer.
    ///
    /// `faults` (a list of fault dicts) applies to every reset sub-env;
    /// `faults_per_env` (a list of `num_envs` entries, each None or a list of fault
    /// dicts) gives each its own.
    #[pyo3(signature = (seeds=None, mask=None, faults=None, healthy=None, faults_per_env=None))]
    fn reset(
        &mut self,
        py: Python<'_>,
        seeds: Option<PyReadonlyArray1<'_, u64>>,
        mask: Option<PyReadonlyArray1<'_, bool>>,
        faults: Option<&Bound<'_, PyAny>>,
        healthy: Option<bool>,
        faults_per_env: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        let per_env: Option<Vec<Option<crate::FaultSet>>> = match faults_per_env {
            None => None,
            Some(obj) => {
                let items: Vec<Bound<'_, PyAny>> = obj
                    .try_iter()
                    .map_err(|_| PyTypeError::new_err("faults_per_env must be a list of num_envs entries"))?
                    .collect::<PyResult<_>>()?;
                Some(
                    items
                        .iter()
                        .map(|f| if f.is_none() { Ok(None) } else { parse_faults(f).map(Some) })
                        .collect::<PyResult<_>>()?,
                )
            }
        };
        if faults.is_some() && per_env.is_some() {
            return Err(PyValueError::new_err("give either faults or faults_per_env, not both"));
        }
        let set = faults.map(parse_faults).transpose()?;
        let rf = match (&per_env, &set) {
            (Some(p), _) => ResetFaults::PerEnv(p),
            (None, Some(s)) => ResetFaults::Same(s),
            (None, None) => ResetFaults::Sample,
        };
        let seeds_v = seeds.as_ref().map(|s| s.as_array().to_vec());
        let mask_v = mask.as_ref().map(|m| m.as_array().to_vec());
        let inner = &mut self.inner;
        py.detach(|| inner.reset(seeds_v.as_deref(), mask_v.as_deref(), rf, healthy)).map_err(to_py_err)
    }

    /// Step all sub-envs with `actions` (`num_envs` actions of the role's space; the
    /// kernel validates them all before any sub-env moves), writing into the output
    /// buffers. The GIL is released.
    fn step(&mut self, py: Python<'_>, actions: &Bound<'_, PyAny>) -> PyResult<()> {
        let space = self.inner.role().action_space();
        let a = batch_action_values(actions, space, self.inner.len())?;
        let a = a.readonly();
        let a = a.as_slice().map_err(|_| PyValueError::new_err("actions must be C-contiguous"))?;
        let inner = &mut self.inner;
        py.detach(|| inner.step(a)).map_err(to_py_err)
    }

    /// The output buffers as read-only NumPy views, by name (`obs`, `reward`,
    /// `terminated`, `truncated`, `terms`, `reset`, `final_obs`, `truth`): bound once,
    /// overwritten in place by every `step` and `reset`.
    fn outputs<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyDict>> {
        let py = slf.py();
        let d = PyDict::new(py);
        let this = slf.borrow();
        let n = this.inner.len();
        let mut err = None;
        this.inner.outputs().visit(|name, width, buf| {
            let view = match buf {
                Buffer::F64(v) => borrow_view(slf, v, n, width, name == "obs" || name == "final_obs"),
                Buffer::Bool(v) => borrow_view(slf, v, n, width, false),
            };
            if let Err(e) = view.and_then(|v| d.set_item(name, v)) {
                err.get_or_insert(e);
            }
        });
        err.map_or(Ok(d), Err)
    }

    /// Write every info value of every sub-env into `out`, a C-contiguous float64
    /// array of `num_envs x INFO_LEN` (the single env's info table row by row,
    /// `INFO_FIELDS` order): the vector env's `ground_truth="all"`.
    fn write_info(&self, mut out: PyReadwriteArray2<'_, f64>) -> PyResult<()> {
        let buf = out
            .as_slice_mut()
            .map_err(|_| PyValueError::new_err("the info buffer must be a C-contiguous float64 array"))?;
        self.inner.write_info(buf).map_err(to_py_err)
    }

    /// Write the ground truth of every sub-env into the `truth` buffer now.
    fn refresh_truth(&mut self) {
        self.inner.refresh_truth();
    }

    /// Write the ground truth into the `truth` buffer on every step.
    fn set_truth_every_step(&mut self, on: bool) {
        self.inner.set_truth_every_step(on);
    }

    /// Give each sub-env its own configuration: a list of `num_envs` entries, each
    /// None (keep) or a dict of `ScaraFault-v0` keyword arguments. Used from the next reset.
    fn configure(&mut self, configs: &Bound<'_, PyAny>) -> PyResult<()> {
        let items: Vec<Bound<'_, PyAny>> = configs
            .try_iter()
            .map_err(|_| PyTypeError::new_err("configs must be a list of num_envs entries"))?
            .collect::<PyResult<_>>()?;
        if items.len() != self.inner.len() {
            return Err(PyValueError::new_err(format!(
                "configs has {} entries, expected num_envs = {}",
                items.len(),
                self.inner.len()
            )));
        }
        // Every entry is built and checked before any sub-env changes: a refused entry
        // leaves the whole batch as it was.
        let mut cfgs = Vec::with_capacity(items.len());
        for (i, item) in items.iter().enumerate() {
            if item.is_none() {
                continue;
            }
            let d = item
                .cast::<PyDict>()
                .map_err(|_| PyTypeError::new_err(format!("configs[{i}] must be a dict or None")))?;
            let py = configs.py();
            let cfg = build_config(Some(d)).map_err(|e| {
                // The message without its type's name, under the same type.
                let msg = format!("configs[{i}]: {}", e.value(py));
                if e.is_instance_of::<PyTypeError>(py) {
                    PyTypeError::new_err(msg)
                } else {
                    PyValueError::new_err(msg)
                }
            })?;
            if cfg.role != self.inner.role() {
                return Err(PyValueError::new_err(format!(
                    "configs[{i}]: cannot change the role from {} to {} by reconfiguring",
                    self.inner.role().name(),
                    cfg.role.name()
                )));
            }
            if cfg.observation != self.inner.observation() {
                return Err(PyValueError::new_err(format!(
                    "configs[{i}]: cannot change the observation from {:?} to {:?} by reconfiguring",
                    self.inner.observation().name(),
                    cfg.observation.name()
                )));
            }
            cfgs.push((i, cfg));
        }
        for (i, cfg) in cfgs {
            self.inner.reconfigure(i, cfg).map_err(to_py_err)?;
        }
        Ok(())
    }

    /// Run every sub-env from its reset to the end of its episode once per native
    /// baseline policy of `policies` (each `(name, parameters or None)`, name `never`,
    /// `analytic_adaptive`, `analytic_fixed` with its 3 thresholds or
    /// `analytic_calibrated` with its 9 constants), at most `max_steps` steps;
    /// the policies share an episode until their actions differ. The GIL is released
    /// throughout. Returns, shaped `(policies, num_envs, ...)`: `episode_return`,
    /// `track_sq` (summed over the steps ending after `post_after[i]`), `post_steps`,
    /// `steps`, `truth` (at each episode's end), and with `trace` the `trace_time` /
    /// `trace_peak` of every step (`max_steps` entries, NaN past `steps`). The output
    /// buffers end as policy 0's episodes left them.
    #[pyo3(signature = (policies, max_steps, post_after, trace=false))]
    fn rollout<'py>(
        &mut self,
        py: Python<'py>,
        policies: Vec<(String, Option<Vec<f64>>)>,
        max_steps: i64,
        post_after: PyReadonlyArray1<'_, f64>,
        trace: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let policies: Vec<crate::NativePolicy> = policies
            .iter()
            .map(|(name, params)| crate::NativePolicy::from_name(name, params.as_deref()))
            .collect::<crate::Result<_>>()
            .map_err(to_py_err)?;
        if !(1..=1_000_000_000).contains(&max_steps) {
            return Err(PyValueError::new_err(format!(
                "max_steps = {max_steps} is out of range: must be an integer in [1, 1e9]"
            )));
        }
        let (n, k) = (self.inner.len(), policies.len());
        if !(1..=crate::MAX_POLICIES).contains(&k) {
            return Err(PyValueError::new_err(format!(
                "policies has {k} entries: must have 1 to {} entries",
                crate::MAX_POLICIES
            )));
        }
        let steps = max_steps as usize;
        let post = post_after.as_slice().map_err(|_| PyValueError::new_err("post_after must be C-contiguous"))?;
        let mut sums = vec![crate::EpisodeSums::default(); k * n];
        let mut truth = vec![0.0; k * n * crate::info::TRUTH_DIM];
        let cells = if trace {
            (k * n).checked_mul(steps).filter(|c| *c <= 1 << 28).ok_or_else(|| {
                PyValueError::new_err(format!(
                    "a trace of policies x num_envs x max_steps = {k} x {n} x {max_steps} entries is too large (at most 2**28)"
                ))
            })?
        } else {
            0
        };
        let (mut time, mut peak) = (vec![f64::NAN; cells], vec![f64::NAN; cells]);
        let inner = &mut self.inner;
        py.detach(|| {
            let trace = trace.then_some(crate::Trace { time: &mut time, peak: &mut peak });
            inner.rollout(
                &policies,
                max_steps as u64,
                post,
                crate::RolloutOut { sums: &mut sums, truth: &mut truth, trace },
            )
        })
        .map_err(to_py_err)?;
        let d = PyDict::new(py);
        let per = |f: fn(&crate::EpisodeSums) -> f64| {
            numpy::ndarray::Array2::from_shape_fn((k, n), |(p, i)| f(&sums[p * n + i]))
        };
        d.set_item("episode_return", PyArray2::from_owned_array(py, per(|s| s.episode_return)))?;
        let sq = numpy::ndarray::Array3::from_shape_fn((k, n, 3), |(p, i, j)| sums[p * n + i].track_sq[j]);
        d.set_item("track_sq", numpy::PyArray3::from_owned_array(py, sq))?;
        let count = |f: fn(&crate::EpisodeSums) -> u64| {
            numpy::ndarray::Array2::from_shape_fn((k, n), |(p, i)| f(&sums[p * n + i]) as i64)
        };
        d.set_item("post_steps", PyArray2::from_owned_array(py, count(|s| s.post_steps)))?;
        d.set_item("steps", PyArray2::from_owned_array(py, count(|s| s.steps)))?;
        let shape3 = |v: Vec<f64>, w: usize| {
            numpy::ndarray::Array3::from_shape_vec((k, n, w), v).map_err(|e| PyValueError::new_err(e.to_string()))
        };
        d.set_item("truth", numpy::PyArray3::from_owned_array(py, shape3(truth, crate::info::TRUTH_DIM)?))?;
        if trace {
            d.set_item("trace_time", numpy::PyArray3::from_owned_array(py, shape3(time, steps)?))?;
            d.set_item("trace_peak", numpy::PyArray3::from_owned_array(py, shape3(peak, steps)?))?;
        }
        Ok(d)
    }

    /// Testing aid: make the worker stepping sub-env `i` panic on the next step.
    fn _debug_panic_next_step(&mut self, i: usize) {
        self.inner.debug_panic_next_step(i);
    }
}

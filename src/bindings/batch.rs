//! `CoreBatch`: the batched kernel behind `scara_fault.ScaraFaultVectorEnv`.

use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray1, PyReadwriteArray2};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::convert::parse_faults;
use super::env::build_config;
use super::to_py_err;
use crate::{Actions, Autoreset, BatchEnv, Buffers, ResetFaults, Role};

/// Many kernel environments stepped in one call (private; use the vector env).
#[pyclass(module = "scara_fault._core")]
pub struct CoreBatch {
    inner: BatchEnv,
}

fn slice_mut<'a, T: numpy::Element>(a: &'a mut PyReadwriteArray1<'_, T>, name: &str) -> PyResult<&'a mut [T]> {
    a.as_slice_mut().map_err(|_| PyValueError::new_err(format!("{name} must be C-contiguous")))
}

fn slice2_mut<'a, T: numpy::Element>(a: &'a mut PyReadwriteArray2<'_, T>, name: &str) -> PyResult<&'a mut [T]> {
    a.as_slice_mut().map_err(|_| PyValueError::new_err(format!("{name} must be C-contiguous")))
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
        let inner = BatchEnv::new(cfg, num_envs as usize, num_threads as usize, max_episode_steps as u64, mode)
            .map_err(to_py_err)?;
        Ok(Self { inner })
    }

    /// Observation length per sub-env.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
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

    /// Reset the masked sub-envs (all when `mask` is None) into `obs`.
    ///
    /// `faults` (a list of fault dicts) applies to every reset sub-env;
    /// `faults_per_env` (a list of `num_envs` entries, each None or a list of fault
    /// dicts) gives each its own.
    #[pyo3(signature = (obs, seeds=None, mask=None, faults=None, healthy=None, faults_per_env=None))]
    #[allow(clippy::too_many_arguments)]
    fn reset(
        &mut self,
        py: Python<'_>,
        mut obs: PyReadwriteArray2<'_, f64>,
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
        let obs = slice2_mut(&mut obs, "obs")?;
        let inner = &mut self.inner;
        py.detach(|| inner.reset(seeds_v.as_deref(), mask_v.as_deref(), rf, healthy, obs)).map_err(to_py_err)
    }

    /// Step all sub-envs, writing into the given buffers. The GIL is released.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (actions, obs, reward, terminated, truncated, terms, reset, final_obs, truth=None))]
    fn step(
        &mut self,
        py: Python<'_>,
        actions: &Bound<'_, PyAny>,
        mut obs: PyReadwriteArray2<'_, f64>,
        mut reward: PyReadwriteArray1<'_, f64>,
        mut terminated: PyReadwriteArray1<'_, bool>,
        mut truncated: PyReadwriteArray1<'_, bool>,
        mut terms: PyReadwriteArray2<'_, f64>,
        mut reset: PyReadwriteArray1<'_, bool>,
        mut final_obs: PyReadwriteArray2<'_, f64>,
        truth: Option<PyReadwriteArray2<'_, f64>>,
    ) -> PyResult<()> {
        let mut truth = truth;
        let bufs = Buffers {
            obs: slice2_mut(&mut obs, "obs")?,
            reward: slice_mut(&mut reward, "reward")?,
            terminated: slice_mut(&mut terminated, "terminated")?,
            truncated: slice_mut(&mut truncated, "truncated")?,
            terms: slice2_mut(&mut terms, "terms")?,
            reset: slice_mut(&mut reset, "reset")?,
            final_obs: slice2_mut(&mut final_obs, "final_obs")?,
            truth: match truth.as_mut() {
                Some(t) => Some(slice2_mut(t, "truth")?),
                None => None,
            },
        };
        let inner = &mut self.inner;
        let result = match inner.env(0).map(|e| e.config().role) {
            Some(Role::Controller) => {
                let a: PyReadonlyArray2<'_, f64> = actions.extract().map_err(|_| {
                    PyTypeError::new_err("controller actions must be a float64 array of shape (num_envs, 3)")
                })?;
                let a = a.as_slice().map_err(|_| PyValueError::new_err("actions must be C-contiguous"))?;
                py.detach(|| inner.step(Actions::Correction(a), bufs))
            }
            Some(Role::Isolator) => {
                let a: PyReadonlyArray2<'_, i64> = actions.extract().map_err(|_| {
                    PyTypeError::new_err("isolator actions must be an int64 array of shape (num_envs, 3)")
                })?;
                let a = a.as_slice().map_err(|_| PyValueError::new_err("actions must be C-contiguous"))?;
                py.detach(|| inner.step(Actions::Isolate(a), bufs))
            }
            _ => {
                let a: PyReadonlyArray1<'_, i64> = actions.extract().map_err(|_| {
                    PyTypeError::new_err("supervisor actions must be an int64 array of shape (num_envs,)")
                })?;
                let a = a.as_slice().map_err(|_| PyValueError::new_err("actions must be C-contiguous"))?;
                py.detach(|| inner.step(Actions::Engage(a), bufs))
            }
        };
        result.map_err(to_py_err)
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
        for (i, item) in items.iter().enumerate() {
            if item.is_none() {
                continue;
            }
            let d = item
                .cast::<PyDict>()
                .map_err(|_| PyTypeError::new_err(format!("configs[{i}] must be a dict or None")))?;
            let cfg = build_config(Some(d)).map_err(|e| PyValueError::new_err(format!("configs[{i}]: {e}")))?;
            self.inner.reconfigure(i, cfg).map_err(to_py_err)?;
        }
        Ok(())
    }

    /// Write the ground truth (`num_envs x TRUTH_DIM`).
    fn truth(&self, mut out: PyReadwriteArray2<'_, f64>) -> PyResult<()> {
        self.inner.truth(slice2_mut(&mut out, "truth")?).map_err(to_py_err)
    }

    /// Testing aid: make the worker stepping sub-env `i` panic on the next step.
    fn _debug_panic_next_step(&mut self, i: usize) {
        self.inner.debug_panic_next_step(i);
    }
}

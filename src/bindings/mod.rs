//! PyO3 bindings: the private native module `scara_fault._core`.
//!
//! A thin layer: `#[pyclass]` wrappers hold core types, [`convert`] turns Python
//! values into core values (with `TypeError`/`ValueError` that name the parameter),
//! and [`to_py_err`] is the one place core errors become Python exceptions.

mod arm;
mod batch;
mod convert;
mod env;

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

/// Map a core error to a Python exception: `ValueError` for every error about a value
/// the caller gave, `RuntimeError` for a kernel panic.
pub(crate) fn to_py_err(e: crate::Error) -> PyErr {
    match e {
        crate::Error::Panicked(_) => PyRuntimeError::new_err(e.to_string()),
        other => PyValueError::new_err(other.to_string()),
    }
}

/// Run `f`, turning a kernel panic into [`crate::Error::Panicked`] (a RuntimeError in
/// Python) instead of letting pyo3 raise `PanicException`, a BaseException that
/// `except Exception` does not catch.
pub(crate) fn guarded<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => Err(to_py_err(crate::Error::Panicked(crate::error::panic_message(payload)))),
    }
}

/// Physics steps per second of the kernel on this thread (`"plant"`, `"detecting"` or
/// `"accommodating"`), timed in Rust with the GIL released.
#[pyfunction]
fn bench_physics(py: Python<'_>, kind: &str, steps: u64) -> PyResult<f64> {
    let kind = crate::BenchKind::from_name(kind).map_err(to_py_err)?;
    Ok(py.detach(|| crate::physics_steps_per_second(kind, steps)))
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<arm::ScaraArm>()?;
    m.add_function(wrap_pyfunction!(bench_physics, m)?)?;
    m.add_class::<env::CoreEnv>()?;
    m.add_class::<batch::CoreBatch>()?;
    m.add("TRUTH_COLUMNS", crate::TRUTH_COLUMNS.to_vec())?;
    m.add("ENV_SIZE_BYTES", std::mem::size_of::<crate::Env>())?;
    m.add("MAX_ENVS", crate::MAX_ENVS)?;
    m.add("CONFIG_KEYS", env::CONFIG_KEYS.to_vec())?;
    // Index = `Decision::category_code` (info["isolated_category"]).
    m.add("ISOLATED_CATEGORIES", vec!["undecided", "actuator", "component", "sensor"])?;
    m.add("SUPERVISOR_OBS", crate::SUPERVISOR_OBS)?;
    m.add("CONTROLLER_OBS", crate::CONTROLLER_OBS)?;
    m.add("ISOLATOR_OBS", crate::ISOLATOR_OBS)?;
    m.add("FAULT_KINDS", crate::FaultKind::ALL.iter().map(|k| k.name()).collect::<Vec<_>>())?;
    m.add("FAULT_PROFILES", crate::Profile::NAMES.to_vec())?;
    m.add(
        "FAULT_CLASSES",
        crate::FaultKind::ALL
            .iter()
            .map(|k| (k.name(), crate::class_name(k.class())))
            .collect::<std::collections::BTreeMap<_, _>>(),
    )?;
    let fields = pyo3::types::PyDict::new(m.py());
    for role in [crate::Role::Supervisor, crate::Role::Isolator, crate::Role::Controller] {
        let mut at = 0;
        let mut rows = Vec::new();
        for f in crate::obs_fields(role) {
            rows.push((f.name(), at, at + f.width(), f.unit(), f.doc()));
            at += f.width();
        }
        fields.set_item(role.name(), rows)?;
    }
    m.add("OBS_FIELDS", fields)?;
    m.add(
        "FAULT_MAGNITUDES",
        crate::FaultKind::ALL
            .iter()
            .map(|k| (k.name(), k.default_magnitude()))
            .collect::<std::collections::BTreeMap<_, _>>(),
    )?;
    m.add("FAULT_SIGNED", crate::FaultKind::ALL.iter().filter(|k| k.signed()).map(|k| k.name()).collect::<Vec<_>>())?;
    m.add("PRESETS", crate::Preset::NAMES.to_vec())?;
    m.add("MAX_FAULTS", crate::MAX_FAULTS)?;
    m.add("OBS_BOUND", crate::OBS_BOUND)?;
    m.add("MAX_OBS", crate::MAX_OBS)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}

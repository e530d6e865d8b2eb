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
use pyo3::types::PyDict;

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

/// Physics steps per second of the kernel on this thread (`"plant"`, `"detecting"`,
/// `"accommodating"` or `"env"`), timed in Rust with the GIL released.
#[pyfunction]
fn bench_physics(py: Python<'_>, kind: &str, steps: u64) -> PyResult<f64> {
    let kind = crate::bench::BenchKind::from_name(kind).map_err(to_py_err)?;
    Ok(py.detach(|| crate::bench::physics_steps_per_second(kind, steps)))
}

/// Where the time of `steps` physics steps goes (`"detecting"` or `"accommodating"`;
/// with `lanes` four sims at a time as the vector env steps them):
/// `(stages, unprofiled_ns, profiled_ns)`, stages as `(stage, what it holds, ns per
/// physics step)` in the order they run; timed in Rust with the GIL released.
#[pyfunction]
#[pyo3(signature = (kind, steps, lanes = false))]
fn bench_stages(py: Python<'_>, kind: &str, steps: u64, lanes: bool) -> PyResult<StagesOut> {
    let kind = crate::bench::BenchKind::from_name(kind).map_err(to_py_err)?;
    let r = py.detach(|| crate::bench::stage_profile(kind, steps, lanes)).map_err(to_py_err)?;
    let stages = r.stages.iter().zip(crate::profile::STAGES).map(|(s, (name, what))| (name, what, s.ns_per_step));
    Ok((stages.collect(), r.unprofiled_ns, r.profiled_ns))
}

/// `bench_stages`'s answer.
type StagesOut = (Vec<(&'static str, &'static str, f64)>, f64, f64);

/// `ROLES`: for each role its description, observation fields
/// `(name, start, stop, unit, doc)` (the default observation's, and per observation
/// kind under `observations`) and action space (Gymnasium class name and its
/// arguments).
fn roles(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let out = PyDict::new(py);
    for &role in crate::Role::ALL {
        let d = PyDict::new(py);
        let views = PyDict::new(py);
        for &o in crate::Observation::ALL {
            let mut at = 0;
            let mut rows = Vec::new();
            for f in role.obs_fields_in(o) {
                rows.push((f.name(), at, at + f.width(), f.unit(), f.doc()));
                at += f.width();
            }
            views.set_item(o.name(), rows)?;
        }
        d.set_item("doc", role.doc())?;
        d.set_item("obs_fields", views.get_item(crate::Observation::default().name())?)?;
        d.set_item("obs_dim", role.obs_dim())?;
        d.set_item("observations", views)?;
        d.set_item("supervising", role.supervising())?;
        let space = role.action_space();
        let a = PyDict::new(py);
        a.set_item("kind", space.kind())?;
        match space {
            crate::ActionSpace::Discrete { n } => a.set_item("n", n)?,
            crate::ActionSpace::MultiBinary { n } => a.set_item("n", n)?,
            crate::ActionSpace::Box { low, high, dim } => {
                a.set_item("low", low)?;
                a.set_item("high", high)?;
                a.set_item("shape", (dim,))?;
            }
        }
        a.set_item("width", space.width())?;
        a.set_item("allowed", space.allowed())?;
        d.set_item("action_space", a)?;
        out.set_item(role.name(), d)?;
    }
    Ok(out)
}

/// `FAULT_KIND_TABLE`: per kind (in code order) its class, sampled and valid magnitude
/// ranges, flags and unit: the kernel's `fault_kinds!` table.
fn fault_kind_table(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let out = PyDict::new(py);
    for &k in crate::FaultKind::ALL {
        let d = PyDict::new(py);
        d.set_item("code", k.index())?;
        d.set_item("class", crate::faults::class_name(k.class()))?;
        d.set_item("sample", k.default_magnitude())?;
        d.set_item("valid", k.valid_magnitude())?;
        d.set_item("signed", k.signed())?;
        d.set_item("scaled", k.scaled())?;
        d.set_item("unit", k.unit())?;
        out.set_item(k.name(), d)?;
    }
    Ok(out)
}

/// The samplers' magnitude rule for a fault of `kind` (`FaultKind::magnitude`): `base`
/// times `scale` (1 for a fixed kind), negated when `negative` and the kind is signed,
/// clamped to the kind's valid range.
#[pyfunction]
fn fault_magnitude(kind: &str, base: f64, scale: f64, negative: bool) -> PyResult<f64> {
    Ok(crate::FaultKind::from_name(kind).map_err(to_py_err)?.magnitude(base, scale, negative))
}

/// `INFO_FIELDS`: `(name, kind, shape, batch, doc)` per info key, in table order.
fn info_fields(py: Python<'_>) -> PyResult<Bound<'_, pyo3::types::PyList>> {
    let rows = crate::info::INFO_FIELDS
        .iter()
        .map(|f| (f.name, f.kind.name(), pyo3::types::PyTuple::new(py, f.shape).map(Bound::unbind), f.batch, f.doc))
        .map(|(a, b, c, d, e)| c.map(|c| (a, b, c, d, e)))
        .collect::<PyResult<Vec<_>>>()?;
    pyo3::types::PyList::new(py, rows)
}

/// `TRUTH_FIELDS`: `(name, start, stop, kind)` per ground-truth key, in column order.
fn truth_fields() -> Vec<(&'static str, usize, usize, &'static str)> {
    let mut at = 0;
    crate::info::truth_fields()
        .map(|f| {
            let row = (f.name, at, at + f.len(), f.kind.name());
            at += f.len();
            row
        })
        .collect()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<arm::ScaraArm>()?;
    m.add_function(wrap_pyfunction!(bench_physics, m)?)?;
    m.add_function(wrap_pyfunction!(bench_stages, m)?)?;
    m.add_class::<env::CoreEnv>()?;
    m.add_class::<batch::CoreBatch>()?;
    m.add("ENV_SIZE_BYTES", std::mem::size_of::<crate::Env>())?;
    m.add("MAX_ENVS", crate::MAX_ENVS)?;
    m.add("MAX_POLICIES", crate::MAX_POLICIES)?;
    m.add("CONFIG_KEYS", env::config_keys().collect::<Vec<_>>())?;
    let defaults = crate::EnvConfig::default();
    let table =
        env::CONFIG_TABLE.iter().map(|k| (k.key, (k.default)(&defaults), k.from_preset, k.doc)).collect::<Vec<_>>();
    m.add("CONFIG_TABLE", table)?;
    m.add(
        "CONFIG_KINDS",
        env::CONFIG_TABLE.iter().map(|k| (k.key, k.kind)).collect::<std::collections::BTreeMap<_, _>>(),
    )?;
    // Index = `Decision::category_code` (info["isolated_category"]).
    m.add("ISOLATED_CATEGORIES", crate::isolation::CATEGORY_NAMES.to_vec())?;
    m.add("ROLES", roles(m.py())?)?;
    m.add("INFO_FIELDS", info_fields(m.py())?)?;
    m.add("TRUTH_FIELDS", truth_fields())?;
    m.add("OUTPUTS", crate::Outputs::NAMES.to_vec())?;
    m.add("REWARD_TERMS", crate::env::RewardTerms::NAMES.to_vec())?;
    m.add("FAULT_KINDS", crate::FaultKind::ALL.iter().map(|k| k.name()).collect::<Vec<_>>())?;
    m.add("FAULT_PROFILES", crate::Profile::NAMES.to_vec())?;
    m.add("FAULT_KIND_TABLE", fault_kind_table(m.py())?)?;
    m.add_function(wrap_pyfunction!(fault_magnitude, m)?)?;
    m.add("PRESETS", crate::Preset::NAMES.to_vec())?;
    m.add("MAX_FAULTS", crate::faults::MAX_FAULTS)?;
    m.add("OBS_BOUND", crate::env::OBS_BOUND)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("BUILD", env!("SCARA_FAULT_BUILD"))?;
    Ok(())
}

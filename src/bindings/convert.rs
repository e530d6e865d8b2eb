//! Conversions from Python values to core values, with errors that name the parameter.

use nalgebra::Vector3;
use numpy::{PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyReadonlyArray1, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyInt, PyList, PyString, PyTuple};

use crate::faults::{RegionVar, MAX_FAULTS};
use crate::role::MAX_ACTION;
use crate::{ActionSpace, Fault, FaultKind, FaultSet, Profile};

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "?".into())
}

/// A finite float (ints accepted, bools and strings rejected).
pub fn float(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<f64> {
    if obj.is_instance_of::<PyBool>() || obj.is_instance_of::<PyString>() {
        return Err(PyTypeError::new_err(format!("{name} must be a float, got {}", type_name(obj))));
    }
    let v: f64 = obj.extract().map_err(|_| {
        if obj.is_instance_of::<PyInt>() {
            PyValueError::new_err(format!("{name} = {obj} is out of range: must be a finite float"))
        } else {
            PyTypeError::new_err(format!("{name} must be a float, got {}", type_name(obj)))
        }
    })?;
    if !v.is_finite() {
        return Err(PyValueError::new_err(format!("{name} = {v} must be finite")));
    }
    Ok(v)
}

/// A non-negative integer.
pub fn count(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<usize> {
    if obj.is_instance_of::<PyBool>() {
        return Err(PyTypeError::new_err(format!("{name} must be an int, got bool")));
    }
    let v: i64 = obj.extract().map_err(|_| {
        if obj.is_instance_of::<PyInt>() {
            PyValueError::new_err(format!("{name} = {obj} is out of range: must be an integer in [0, 2**63)"))
        } else {
            PyTypeError::new_err(format!("{name} must be an int, got {}", type_name(obj)))
        }
    })?;
    usize::try_from(v).map_err(|_| PyValueError::new_err(format!("{name} = {v} is out of range: must be >= 0")))
}

/// A bool.
pub fn boolean(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<bool> {
    obj.extract::<bool>().map_err(|_| PyTypeError::new_err(format!("{name} must be a bool, got {}", type_name(obj))))
}

/// A string.
pub fn string(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<String> {
    obj.extract::<String>().map_err(|_| PyTypeError::new_err(format!("{name} must be a str, got {}", type_name(obj))))
}

/// A list of floats of any length.
pub fn floats(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<f64>> {
    if let Ok(arr) = obj.extract::<PyReadonlyArray1<'_, f64>>() {
        let v = arr.as_slice().map(|s| s.to_vec()).unwrap_or_else(|_| arr.as_array().to_vec());
        return check_finite(v, name);
    }
    // str and bytes iterate too (bytes as integers): neither is a vector.
    if obj.is_instance_of::<PyString>() || obj.is_instance_of::<pyo3::types::PyBytes>() {
        return Err(PyTypeError::new_err(format!("{name} must be a sequence of floats, got {}", type_name(obj))));
    }
    let items: Vec<Bound<'_, PyAny>> = obj
        .try_iter()
        .map_err(|_| PyTypeError::new_err(format!("{name} must be a sequence of floats, got {}", type_name(obj))))?
        .collect::<PyResult<_>>()?;
    let v = items.iter().enumerate().map(|(i, x)| float(x, &format!("{name}[{i}]"))).collect::<PyResult<Vec<_>>>()?;
    Ok(v)
}

fn check_finite(v: Vec<f64>, name: &str) -> PyResult<Vec<f64>> {
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(PyValueError::new_err(format!("{name}[{i}] = {} must be finite", v[i])));
    }
    Ok(v)
}

/// Exactly three finite floats (a joint-space vector).
pub fn vec3(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vector3<f64>> {
    if let Ok(arr) = obj.extract::<PyReadonlyArray1<'_, f64>>() {
        let a = arr.as_array();
        if a.len() != 3 {
            return Err(PyValueError::new_err(format!("{name} must have shape (3,), got ({},)", a.len())));
        }
        let v = Vector3::new(a[0], a[1], a[2]);
        check_finite(v.as_slice().to_vec(), name)?;
        return Ok(v);
    }
    if let Ok(shape) = obj.getattr("shape") {
        if let Ok(shape) = shape.extract::<Vec<usize>>() {
            if shape != [3] {
                return Err(PyValueError::new_err(format!("{name} must have shape (3,), got {shape:?}")));
            }
        }
    }
    let v = floats(obj, name)?;
    if v.len() != 3 {
        return Err(PyValueError::new_err(format!("{name} must have 3 entries, got {}", v.len())));
    }
    Ok(Vector3::new(v[0], v[1], v[2]))
}

/// A scalar (broadcast to all joints) or three floats.
pub fn scalar_or_vec3(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vector3<f64>> {
    match float(obj, name) {
        Ok(v) => Ok(Vector3::repeat(v)),
        Err(_) if obj.is_instance_of::<PyBool>() || obj.is_instance_of::<PyString>() => Err(PyTypeError::new_err(
            format!("{name} must be a float or a sequence of 3 floats, got {}", type_name(obj)),
        )),
        // A number that is no valid float (NaN, inf, an int beyond f64) gets the
        // scalar's error, not "must be a sequence" from the vector's reading.
        Err(e) if obj.is_instance_of::<PyInt>() || obj.extract::<f64>().is_ok() => Err(e),
        Err(_) => vec3(obj, name),
    }
}

/// A `(lo, hi)` pair.
pub fn pair(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<(f64, f64)> {
    let v = floats(obj, name)?;
    if v.len() != 2 {
        return Err(PyValueError::new_err(format!("{name} must be a pair (low, high), got {} entries", v.len())));
    }
    Ok((v[0], v[1]))
}

/// Parse one fault from a dict:
/// `{"kind": str, "joint": int, "magnitude": float, "onset": float, "profile": str,
///   "kappa": float, "period": float, "duty": float, "region_var": "speed"|"position",
///   "region": (lo, hi)}` (only `kind` and `joint` are required).
pub fn fault(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Fault> {
    let d = obj
        .cast::<PyDict>()
        .map_err(|_| PyTypeError::new_err(format!("{name} must be a dict, got {}", type_name(obj))))?;
    const KEYS: &[&str] =
        &["kind", "joint", "magnitude", "onset", "profile", "kappa", "period", "duty", "region_var", "region"];
    for (k, _) in d.iter() {
        let k = string(&k, &format!("{name} key"))?;
        if !KEYS.contains(&k.as_str()) {
            return Err(PyValueError::new_err(format!(
                "{name} has unknown key {k:?}; allowed keys: {}",
                KEYS.join(", ")
            )));
        }
    }
    let get = |k: &str| d.get_item(k);
    let kind_obj = get("kind")?.ok_or_else(|| PyValueError::new_err(format!("{name} needs a 'kind'")))?;
    let kind = FaultKind::from_name(&string(&kind_obj, &format!("{name}.kind"))?).map_err(super::to_py_err)?;
    let joint_obj =
        get("joint")?.ok_or_else(|| PyValueError::new_err(format!("{name} needs a 'joint' (0, 1 or 2)")))?;
    let joint = count(&joint_obj, &format!("{name}.joint"))?;
    let magnitude = match get("magnitude")? {
        Some(m) => float(&m, &format!("{name}.magnitude"))?,
        None => {
            let (lo, hi) = kind.default_magnitude();
            0.5 * (lo + hi)
        }
    };
    let onset = match get("onset")? {
        Some(o) => float(&o, &format!("{name}.onset"))?,
        None => 1.0,
    };
    let pname = match get("profile")? {
        Some(p) => string(&p, &format!("{name}.profile"))?,
        None => "abrupt".into(),
    };
    let mut profile = Profile::from_name(&pname).map_err(super::to_py_err)?;
    match &mut profile {
        Profile::Incipient { kappa } => {
            if let Some(k) = get("kappa")? {
                *kappa = float(&k, &format!("{name}.kappa"))?;
            }
        }
        Profile::Intermittent { period, duty } => {
            if let Some(p) = get("period")? {
                *period = float(&p, &format!("{name}.period"))?;
            }
            if let Some(x) = get("duty")? {
                *duty = float(&x, &format!("{name}.duty"))?;
            }
        }
        Profile::Region { var, lo, hi } => {
            if let Some(v) = get("region_var")? {
                *var = match string(&v, &format!("{name}.region_var"))?.as_str() {
                    "speed" => RegionVar::Speed,
                    "position" => RegionVar::Position,
                    other => {
                        return Err(PyValueError::new_err(format!(
                            "{name}.region_var = {other:?}: expected 'speed' or 'position'"
                        )))
                    }
                };
            }
            if let Some(r) = get("region")? {
                (*lo, *hi) = pair(&r, &format!("{name}.region"))?;
            }
        }
        Profile::Abrupt => {}
    }
    let f = Fault { kind, joint, magnitude, onset, profile };
    f.validate().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))?;
    Ok(f)
}

/// Parse `options["faults"]`: a list (or tuple) of at most `MAX_FAULTS` fault dicts.
pub fn parse_faults(obj: &Bound<'_, PyAny>) -> PyResult<FaultSet> {
    let list = obj
        .cast::<PyList>()
        .map(|l| l.iter().collect::<Vec<_>>())
        .or_else(|_| obj.cast::<PyTuple>().map(|t| t.iter().collect::<Vec<_>>()))
        .map_err(|_| PyTypeError::new_err("options['faults'] must be a list of fault dicts"))?;
    if list.len() > MAX_FAULTS {
        return Err(PyValueError::new_err(format!(
            "options['faults'] has {} faults, at most {} are allowed",
            list.len(),
            MAX_FAULTS
        )));
    }
    let parsed = list
        .iter()
        .enumerate()
        .map(|(i, f)| fault(f, &format!("options['faults'][{i}]")))
        .collect::<PyResult<Vec<_>>>()?;
    FaultSet::new(&parsed).map_err(super::to_py_err)
}

/// The NumPy module (imported once).
fn numpy_module(py: Python<'_>) -> PyResult<&Bound<'_, PyModule>> {
    static NP: pyo3::sync::PyOnceLock<Py<PyModule>> = pyo3::sync::PyOnceLock::new();
    NP.get_or_try_init(py, || py.import("numpy").map(Bound::unbind)).map(|m| m.bind(py))
}

/// `obj` as a NumPy array: arrays as they are, anything else through `np.asarray`
/// (str, bytes and None refused: none of them is an action).
fn as_array<'py>(obj: &Bound<'py, PyAny>, name: &str, what: &str) -> PyResult<Bound<'py, PyUntypedArray>> {
    if let Ok(a) = obj.cast::<PyUntypedArray>() {
        return Ok(a.clone());
    }
    if obj.is_none() || obj.is_instance_of::<PyString>() || obj.is_instance_of::<pyo3::types::PyBytes>() {
        return Err(PyTypeError::new_err(format!("{name} must be {what}, got {}", type_name(obj))));
    }
    let a = numpy_module(obj.py())?
        .call_method1("asarray", (obj,))
        .map_err(|_| PyTypeError::new_err(format!("{name} must be {what}, got {}", type_name(obj))))?;
    Ok(a.cast_into::<PyUntypedArray>()?)
}

/// Check the dtype kind of an action array against what the role's space accepts.
fn check_dtype(a: &Bound<'_, PyUntypedArray>, kinds: &str, name: &str, what: &str) -> PyResult<()> {
    let kind = a.dtype().kind() as char;
    if !kinds.contains(kind) {
        return Err(PyTypeError::new_err(format!("{name} must be {what}, got an array of dtype {}", a.dtype())));
    }
    Ok(())
}

/// Copy a numeric array's values into `out` as f64 (no temporary for the usual dtypes).
fn read_values(a: &Bound<'_, PyUntypedArray>, out: &mut [f64]) -> PyResult<()> {
    macro_rules! try_dtype {
        ($($t:ty),*) => {
            $(if let Ok(x) = a.cast::<PyArrayDyn<$t>>() {
                for (o, v) in out.iter_mut().zip(x.readonly().as_array().iter()) {
                    *o = *v as f64;
                }
                return Ok(());
            })*
        };
    }
    try_dtype!(f64, f32, i64, i32, i16, i8, u64, u32, u16, u8);
    if let Ok(x) = a.cast::<PyArrayDyn<bool>>() {
        for (o, v) in out.iter_mut().zip(x.readonly().as_array().iter()) {
            *o = if *v { 1.0 } else { 0.0 };
        }
        return Ok(());
    }
    let f = a.call_method1("astype", ("float64",))?;
    let x = f.cast::<PyArrayDyn<f64>>()?;
    for (o, v) in out.iter_mut().zip(x.readonly().as_array().iter()) {
        *o = *v;
    }
    Ok(())
}

fn space_words(space: ActionSpace) -> String {
    match space {
        ActionSpace::Discrete { n } => format!("an integer {} (Discrete({n}))", space.allowed_values()),
        ActionSpace::MultiBinary { n } => format!("{n} 0/1 flags (MultiBinary({n}))"),
        ActionSpace::Box { dim, .. } => format!("an array of {dim} floats"),
    }
}

/// One action as the flat values [`crate::Role::action`] validates, accepting the
/// Python types the role's Gymnasium space accepts (`Discrete(2).contains`: a Python
/// int or a NumPy integer scalar / 0-d array; `MultiBinary` and `Box`: any numeric
/// array or sequence of the right shape).
pub fn action_values(obj: &Bound<'_, PyAny>, space: ActionSpace) -> PyResult<([f64; MAX_ACTION], usize)> {
    let mut out = [0.0; MAX_ACTION];
    let w = space.width();
    let what = space_words(space);
    if let ActionSpace::Discrete { .. } = space {
        if obj.is_instance_of::<PyInt>() {
            let v: i64 = obj.extract().map_err(|_| {
                PyValueError::new_err(format!("action = {obj} is out of range: must be {}", space.allowed()))
            })?;
            out[0] = v as f64;
            return Ok((out, 1));
        }
        let generic = numpy_module(obj.py())?.getattr("generic")?;
        if !(obj.is_instance_of::<PyUntypedArray>() || obj.is_instance(&generic)?) {
            return Err(PyTypeError::new_err(format!("action must be {what}, got {}", type_name(obj))));
        }
        // A 0-d integer array or NumPy integer scalar, nothing else (Discrete.contains).
        let a = as_array(obj, "action", &what)?;
        if !a.shape().is_empty() || !space.dtype_kinds(false).contains(a.dtype().kind() as char) {
            return Err(PyTypeError::new_err(format!(
                "action must be {what}, got {} of dtype {} and shape {}",
                type_name(obj),
                a.dtype(),
                shape_str(a.shape())
            )));
        }
        read_values(&a, &mut out[..1])?;
        return Ok((out, 1));
    }
    let a = as_array(obj, "action", &what)?;
    let expected_shape = if w == 1 { vec![] } else { vec![w] };
    if a.shape() != expected_shape.as_slice() {
        return Err(PyValueError::new_err(format!(
            "action must have shape {} ({what}), got {}",
            shape_str(&expected_shape),
            shape_str(a.shape())
        )));
    }
    check_dtype(&a, space.dtype_kinds(false), "action", &what)?;
    read_values(&a, &mut out[..w])?;
    Ok((out, w))
}

/// A batch of `n` actions as a C-contiguous float64 array of `n x width` values for
/// [`crate::BatchEnv::step`] (no copy when the caller's array already is one).
pub fn batch_action_values<'py>(
    obj: &Bound<'py, PyAny>,
    space: ActionSpace,
    n: usize,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let w = space.width();
    let what = format!("an array of {n} actions, each {}", space_words(space));
    let a = as_array(obj, "actions", &what)?;
    let expected = if w == 1 { vec![n] } else { vec![n, w] };
    if a.shape() != expected.as_slice() {
        return Err(PyValueError::new_err(format!(
            "actions must have shape {}, got {}",
            shape_str(&expected),
            shape_str(a.shape())
        )));
    }
    check_dtype(&a, space.dtype_kinds(true), "actions", &what)?;
    if let Ok(x) = a.cast::<PyArrayDyn<f64>>() {
        if x.is_c_contiguous() {
            return Ok(x.clone());
        }
    }
    let f = numpy_module(a.py())?.call_method1("ascontiguousarray", (&a, "float64"))?;
    Ok(f.cast_into::<PyArrayDyn<f64>>()?)
}

fn shape_str(shape: &[usize]) -> String {
    match shape {
        [] => "()".into(),
        [a] => format!("({a},)"),
        _ => format!("({})", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

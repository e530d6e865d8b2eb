//! `ScaraArm`: the low-level dynamics API.

use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;

use pyo3::exceptions::PyValueError;

use super::convert::{float, vec3};
use crate::ArmParams;

/// Largest |q| and |q'| entry `ScaraArm` evaluates (rad or m, rad/s or m/s): the terms
/// square the speeds, so much larger finite inputs would overflow to inf or NaN.
const MAX_STATE: f64 = 1e6;
/// Largest |tau| entry (N m or N).
const MAX_TORQUE: f64 = 1e12;

/// `vec3` with every entry's magnitude at most `bound`.
fn bounded3(obj: &Bound<'_, PyAny>, name: &str, bound: f64) -> PyResult<nalgebra::Vector3<f64>> {
    let v = vec3(obj, name)?;
    for j in 0..3 {
        if v[j].abs() > bound {
            return Err(PyValueError::new_err(format!(
                "{name}[{j}] = {} is out of range: must be in [-{bound:e}, {bound:e}]",
                crate::error::Num(v[j])
            )));
        }
    }
    Ok(v)
}

/// Rigid-body dynamics of the RRP SCARA arm (the conventions of docs/theory.md section 0).
#[pyclass(module = "scara_fault._core", frozen)]
pub struct ScaraArm {
    params: ArmParams,
}

#[pymethods]
impl ScaraArm {
    #[new]
    #[pyo3(signature = (*, l1=None, l2=None, l3=None, m1=None, m2=None, m3=None, g=None))]
    fn new(
        l1: Option<&Bound<'_, PyAny>>,
        l2: Option<&Bound<'_, PyAny>>,
        l3: Option<&Bound<'_, PyAny>>,
        m1: Option<&Bound<'_, PyAny>>,
        m2: Option<&Bound<'_, PyAny>>,
        m3: Option<&Bound<'_, PyAny>>,
        g: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        // The paper's arm for every parameter not given (ArmParams::default()).
        let d = ArmParams::default();
        let arg = |v: Option<&Bound<'_, PyAny>>, name: &str, default: f64| v.map_or(Ok(default), |v| float(v, name));
        let params = ArmParams {
            l1: arg(l1, "l1", d.l1)?,
            l2: arg(l2, "l2", d.l2)?,
            l3: arg(l3, "l3", d.l3)?,
            m1: arg(m1, "m1", d.m1)?,
            m2: arg(m2, "m2", d.m2)?,
            m3: arg(m3, "m3", d.m3)?,
            g: arg(g, "g", d.g)?,
        };
        params.validate().map_err(super::to_py_err)?;
        Ok(Self { params })
    }

    /// The mass matrix `M(q)`, shape (3, 3).
    fn mass_matrix<'py>(&self, py: Python<'py>, q: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let m = self.params.mass_matrix(&bounded3(q, "q", MAX_STATE)?);
        let rows: Vec<Vec<f64>> = (0..3).map(|i| (0..3).map(|j| m[(i, j)]).collect()).collect();
        Ok(PyArray2::from_vec2(py, &rows)?)
    }

    /// The Coriolis/centripetal vector `V(q, q')`, shape (3,).
    fn coriolis<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
        qd: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let v = self.params.coriolis(&bounded3(q, "q", MAX_STATE)?, &bounded3(qd, "qd", MAX_STATE)?);
        Ok(PyArray1::from_slice(py, v.as_slice()))
    }

    /// The gravity vector `G(q)`, shape (3,).
    fn gravity<'py>(&self, py: Python<'py>, q: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        bounded3(q, "q", MAX_STATE)?;
        Ok(PyArray1::from_slice(py, self.params.gravity().as_slice()))
    }

    /// `q'' = M⁻¹ (tau - V - G)`, shape (3,).
    fn forward_dynamics<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
        qd: &Bound<'py, PyAny>,
        tau: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let a = self.params.forward_dynamics(
            &bounded3(q, "q", MAX_STATE)?,
            &bounded3(qd, "qd", MAX_STATE)?,
            &bounded3(tau, "tau", MAX_TORQUE)?,
        );
        Ok(PyArray1::from_slice(py, a.as_slice()))
    }

    /// Total energy `½ q'ᵀ M q' - m3 g q3`.
    fn energy(&self, q: &Bound<'_, PyAny>, qd: &Bound<'_, PyAny>) -> PyResult<f64> {
        Ok(self.params.energy(&bounded3(q, "q", MAX_STATE)?, &bounded3(qd, "qd", MAX_STATE)?))
    }

    /// The parameters as a dict.
    fn params(&self) -> std::collections::BTreeMap<&'static str, f64> {
        let p = self.params;
        [("l1", p.l1), ("l2", p.l2), ("l3", p.l3), ("m1", p.m1), ("m2", p.m2), ("m3", p.m3), ("g", p.g)]
            .into_iter()
            .collect()
    }

    fn __repr__(&self) -> String {
        let p = self.params;
        format!("ScaraArm(l1={}, l2={}, l3={}, m1={}, m2={}, m3={}, g={})", p.l1, p.l2, p.l3, p.m1, p.m2, p.m3, p.g)
    }
}

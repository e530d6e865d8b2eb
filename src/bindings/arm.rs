//! `ScaraArm`: the low-level dynamics API.

use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;

use super::convert::vec3;
use crate::ArmParams;

/// Rigid-body dynamics of the RRP SCARA arm (`DESIGN.md` section 1 conventions).
#[pyclass(module = "scara_fault._core", frozen)]
pub struct ScaraArm {
    params: ArmParams,
}

#[pymethods]
impl ScaraArm {
    #[new]
    #[pyo3(signature = (*, l1=1.0, l2=0.8, l3=0.6, m1=1.0, m2=0.8, m3=0.5, g=9.8))]
    fn new(l1: f64, l2: f64, l3: f64, m1: f64, m2: f64, m3: f64, g: f64) -> PyResult<Self> {
        let params = ArmParams { l1, l2, l3, m1, m2, m3, g };
        params.validate().map_err(super::to_py_err)?;
        Ok(Self { params })
    }

    /// The mass matrix `M(q)`, shape (3, 3).
    fn mass_matrix<'py>(&self, py: Python<'py>, q: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let m = self.params.mass_matrix(&vec3(q, "q")?);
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
        let v = self.params.coriolis(&vec3(q, "q")?, &vec3(qd, "qd")?);
        Ok(PyArray1::from_slice(py, v.as_slice()))
    }

    /// The gravity vector `G(q)`, shape (3,).
    fn gravity<'py>(&self, py: Python<'py>, q: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        vec3(q, "q")?;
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
        let a = self.params.forward_dynamics(&vec3(q, "q")?, &vec3(qd, "qd")?, &vec3(tau, "tau")?);
        Ok(PyArray1::from_slice(py, a.as_slice()))
    }

    /// Total energy `½ q'ᵀ M q' - m3 g q3`.
    fn energy(&self, q: &Bound<'_, PyAny>, qd: &Bound<'_, PyAny>) -> PyResult<f64> {
        Ok(self.params.energy(&vec3(q, "q")?, &vec3(qd, "qd")?))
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

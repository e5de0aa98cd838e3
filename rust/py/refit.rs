//! Bindings for the jets after orientation (`dipole_rs.reconstruct` validates).

use numpy::{PyArray2, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{rows, rows_to_py, run_detached};
use crate::refit::{self, JetOutput, JetParams};

/// (n, 3) float64: each point's jet over its `k` nearest neighbours whose unit `normals`
/// agree with its own (cosine >= `agreement`, weighted by the angle's Gaussian of
/// `angle_scale` degrees when given), its normal (`feet` false) or its foot (`feet` true).
#[pyfunction]
#[pyo3(signature = (points, normals, k, *, agreement, degree, angle_scale, feet, plane_test=None))]
#[allow(clippy::too_many_arguments)]
fn agreeing_jets<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    k: usize,
    agreement: f64,
    degree: usize,
    angle_scale: Option<f64>,
    feet: bool,
    plane_test: Option<f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let params = JetParams { k, agreement, degree, angle_scale, plane_test };
    let output = if feet { JetOutput::Feet } else { JetOutput::Normals };
    let fitted = run_detached(py, |_| refit::agreeing_jets(points, normals, &params, output))?;
    Ok(rows_to_py(py, fitted))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(agreeing_jets, m)?)?;
    Ok(())
}

//! Bindings for field evaluation: winding numbers and dipole fields at arbitrary queries.

use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{rows, rows_to_py, run_detached, vector};
use crate::error::DipoleError;
use crate::field::{Dipoles, DirectEvaluator, FieldEvaluator, DipoleTree, TreeParams};

fn evaluate<T: Send>(
    py: Python<'_>,
    queries: &[[f64; 3]],
    points: &[[f64; 3]],
    normals: &[[f64; 3]],
    weights: &[f64],
    theta: f64,
    softening: f64,
    run: impl Fn(&dyn FieldEvaluator, &[[f64; 3]]) -> T + Send + Sync,
) -> PyResult<T> {
    if !(0.0..1.0).contains(&theta) {
        return Err(super::to_pyerr(DipoleError::InvalidArgument(format!(
            "theta (the opening angle) must be in [0, 1), got {theta}"
        ))));
    }
    if !(softening >= 0.0 && softening.is_finite()) {
        return Err(super::to_pyerr(DipoleError::InvalidArgument(format!(
            "softening must be finite and >= 0, got {softening}"
        ))));
    }
    run_detached(py, |_| {
        crate::normalize::check_finite(queries)?;
        let normals = crate::pipeline::unit_normals(normals)?;
        let sources = Dipoles::new(points, &normals, weights);
        if theta == 0.0 {
            Ok(run(&DirectEvaluator::new(sources, softening), queries))
        } else {
            let tree = DipoleTree::new(sources, TreeParams { theta, softening, ..TreeParams::default() });
            Ok(run(&tree, queries))
        }
    })
}

/// Potential (generalised winding number with area weights) at each query: (m,) float64.
#[pyfunction]
#[pyo3(signature = (queries, points, normals, weights, *, theta, softening))]
#[allow(clippy::too_many_arguments)]
fn winding_number<'py>(
    py: Python<'py>,
    queries: PyReadonlyArray2<'py, f64>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    weights: PyReadonlyArray1<'py, f64>,
    theta: f64,
    softening: f64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (q, p, n) = (rows(&queries, "queries")?, rows(&points, "points")?, rows(&normals, "normals")?);
    let w = vector(&weights, "weights", p.len())?;
    check_same(p, n)?;
    Ok(evaluate(py, q, p, n, w, theta, softening, |e, q| e.potential(q))?.into_pyarray(py))
}

/// Field `E = -grad(winding number)` at each query: (m, 3) float64.
#[pyfunction]
#[pyo3(signature = (queries, points, normals, weights, *, theta, softening))]
#[allow(clippy::too_many_arguments)]
fn dipole_field<'py>(
    py: Python<'py>,
    queries: PyReadonlyArray2<'py, f64>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    weights: PyReadonlyArray1<'py, f64>,
    theta: f64,
    softening: f64,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (q, p, n) = (rows(&queries, "queries")?, rows(&points, "points")?, rows(&normals, "normals")?);
    let w = vector(&weights, "weights", p.len())?;
    check_same(p, n)?;
    let e = evaluate(py, q, p, n, w, theta, softening, |e, q| e.field(q))?;
    Ok(rows_to_py(py, e))
}

fn check_same(points: &[[f64; 3]], normals: &[[f64; 3]]) -> PyResult<()> {
    if points.len() != normals.len() {
        return Err(super::to_pyerr(DipoleError::InvalidArgument(format!(
            "normals has {} rows but points has {}",
            normals.len(),
            points.len()
        ))));
    }
    crate::normalize::check_finite(points).map_err(super::to_pyerr)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(winding_number, m)?)?;
    m.add_function(wrap_pyfunction!(dipole_field, m)?)?;
    Ok(())
}

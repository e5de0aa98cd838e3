//! Bindings for large clouds: representative subsets and orientation transfer.

use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{rows, rows_to_py, run_detached, vector};
use crate::error::DipoleError;
use crate::normalize::UnitCube;
use crate::subsample;

/// Indices (sorted, int64) of about `target` well-spread representatives.
#[pyfunction]
#[pyo3(signature = (points, target))]
fn representatives<'py>(py: Python<'py>, points: PyReadonlyArray2<'py, f64>, target: usize) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let points = rows(&points, "points")?;
    let reps = run_detached(py, |_| {
        let unit = UnitCube::fit(points)?.apply(points);
        Ok(subsample::representatives(&unit, target.max(1)))
    })?;
    Ok(reps.into_iter().map(i64::from).collect::<Vec<_>>().into_pyarray(py))
}

/// Orients `normals` (n, 3) by a vote of the `k` nearest oriented representatives.
#[pyfunction]
#[pyo3(signature = (points, normals, rep_index, rep_normals, *, k=4))]
fn transfer_orientation<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    rep_index: PyReadonlyArray1<'py, i64>,
    rep_normals: PyReadonlyArray2<'py, f64>,
    k: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let rep_normals = rows(&rep_normals, "rep_normals")?;
    let rep_index = vector(&rep_index, "rep_index", rep_normals.len())?;
    let out = run_detached(py, |_| {
        if normals.len() != points.len() {
            return Err(DipoleError::InvalidArgument("normals and points differ in length".into()));
        }
        if let Some(bad) = rep_index.iter().find(|&&i| i < 0 || i as usize >= points.len()) {
            return Err(DipoleError::InvalidArgument(format!("representative index {bad} is out of range")));
        }
        let unit = UnitCube::fit(points)?.apply(points);
        let rep_points: Vec<[f64; 3]> = rep_index.iter().map(|&i| unit[i as usize]).collect();
        Ok(subsample::transfer(&unit, normals, &rep_points, rep_normals, k))
    })?;
    Ok(rows_to_py(py, out))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(representatives, m)?)?;
    m.add_function(wrap_pyfunction!(transfer_orientation, m)?)?;
    Ok(())
}

//! Bindings for large clouds: representative subsets and orientation transfer.

use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use super::{rows, rows_to_py, run_detached, vector};
use crate::error::DipoleError;
use crate::normalize::{check_finite, UnitCube};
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

/// `(first, inverse)` (int64) of the distinct rows of `table` (n, m), as
/// `subsample::distinct_rows`: `table[first][inverse]` is `table`.
#[pyfunction]
#[pyo3(signature = (table))]
fn distinct_rows<'py>(py: Python<'py>, table: PyReadonlyArray2<'py, f64>) -> PyResult<(Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>)> {
    let n = table.shape()[0];
    let (values, width) = super::table(&table, "table", n)?;
    let (first, inverse) = run_detached(py, |_| Ok(subsample::distinct_rows(values, width)))?;
    let as_i64 = |v: Vec<u32>| v.into_iter().map(i64::from).collect::<Vec<_>>().into_pyarray(py);
    Ok((as_i64(first), as_i64(inverse)))
}

/// Orients `normals` (n, 3) by a vote of the `k` nearest oriented representatives; with
/// `rep_confidence`, also returns each point's confidence (see `subsample::transfer_with_confidence`).
#[pyfunction]
#[pyo3(signature = (points, normals, rep_index, rep_normals, rep_confidence=None, *, k=4))]
#[allow(clippy::type_complexity)]
fn transfer_orientation<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    rep_index: PyReadonlyArray1<'py, i64>,
    rep_normals: PyReadonlyArray2<'py, f64>,
    rep_confidence: Option<PyReadonlyArray1<'py, f64>>,
    k: usize,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>)> {
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let rep_normals = rows(&rep_normals, "rep_normals")?;
    let rep_index = vector(&rep_index, "rep_index", rep_normals.len())?;
    let rep_confidence = rep_confidence.as_ref().map(|c| vector(c, "rep_confidence", rep_normals.len())).transpose()?;
    let (out, confidence) = run_detached(py, |_| {
        if normals.len() != points.len() {
            return Err(DipoleError::InvalidArgument("normals and points differ in length".into()));
        }
        if let Some(bad) = rep_index.iter().find(|&&i| i < 0 || i as usize >= points.len()) {
            return Err(DipoleError::InvalidArgument(format!("representative index {bad} is out of range")));
        }
        // In the input's coordinates: a unit-cube copy of a large cloud would cost as much
        // memory as the cloud, and nearest neighbours do not need one.
        check_finite(points)?;
        let rep_points: Vec<[f64; 3]> = rep_index.iter().map(|&i| points[i as usize]).collect();
        Ok(subsample::transfer_with_confidence(points, normals, &rep_points, rep_normals, rep_confidence, k))
    })?;
    Ok((rows_to_py(py, out), confidence.into_pyarray(py)))
}

/// Evidence in [-1, 1] per point about the sign of its `normals` row from an oriented
/// reference cloud (`subsample::reference_evidence`); coordinates as given (not normalised).
#[pyfunction]
#[pyo3(signature = (points, normals, reference_points, reference_normals, *, k, max_distance))]
fn reference_evidence<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    reference_points: PyReadonlyArray2<'py, f64>,
    reference_normals: PyReadonlyArray2<'py, f64>,
    k: usize,
    max_distance: f64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let ref_points = rows(&reference_points, "reference_points")?;
    let ref_normals = rows(&reference_normals, "reference_normals")?;
    let out = run_detached(py, |_| {
        if normals.len() != points.len() || ref_normals.len() != ref_points.len() {
            return Err(DipoleError::InvalidArgument("normals and points differ in length".into()));
        }
        if ref_points.is_empty() {
            return Err(DipoleError::InvalidArgument("the reference cloud is empty".into()));
        }
        if !(max_distance.is_finite() && max_distance > 0.0) {
            return Err(DipoleError::InvalidArgument(format!("max_distance must be finite and > 0, got {max_distance}")));
        }
        Ok(subsample::reference_evidence(points, normals, ref_points, ref_normals, k, max_distance))
    })?;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(representatives, m)?)?;
    m.add_function(wrap_pyfunction!(distinct_rows, m)?)?;
    m.add_function(wrap_pyfunction!(transfer_orientation, m)?)?;
    m.add_function(wrap_pyfunction!(reference_evidence, m)?)?;
    Ok(())
}

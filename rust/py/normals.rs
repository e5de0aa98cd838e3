//! Bindings for the local stages: kNN and unoriented normals.

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{rows, rows_to_py, run_detached};
use crate::error::DipoleError;
use crate::jet::{self, NormalMethod};
use crate::knn::{knn_graph, PointIndex};
use crate::normalize::UnitCube;

/// Unoriented unit normals by jet fitting or PCA over k nearest neighbours.
#[pyfunction]
#[pyo3(signature = (points, k, method))]
fn estimate_normals<'py>(py: Python<'py>, points: PyReadonlyArray2<'py, f64>, k: usize, method: &str) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let points = rows(&points, "points")?;
    let method: NormalMethod = method.parse().map_err(super::to_pyerr)?;
    let normals = run_detached(py, |cancel| {
        let cube = UnitCube::fit(points)?;
        let index = PointIndex::new(&cube.apply(points));
        cancel.check()?;
        let at = |i: usize| cube.point(points[i]);
        Ok(jet::estimate_normals_at(points, &at, &index, k.min(points.len()).max(3), method)?.normals)
    })?;
    Ok(rows_to_py(py, normals))
}

/// Unoriented normals and the k used: `k = 0` picks it with `jet::auto_k` on the same kd-tree
/// (one tree for both, which matters on clouds of millions of points).
#[pyfunction]
#[pyo3(signature = (points, k, method))]
fn estimate_normals_auto<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    k: usize,
    method: &str,
) -> PyResult<(Bound<'py, PyArray2<f64>>, usize)> {
    let points = rows(&points, "points")?;
    let method: NormalMethod = method.parse().map_err(super::to_pyerr)?;
    let (normals, k) = run_detached(py, |cancel| {
        let cube = UnitCube::fit(points)?;
        // The kd-tree keeps its own copy of the unit-cube points; the jets take theirs from
        // the input point by point, so a large cloud is not held a third time.
        let index = PointIndex::new(&cube.apply(points));
        cancel.check()?;
        let at = |i: usize| cube.point(points[i]);
        let k = if k == 0 { jet::auto_k_at(points.len(), &at, &index) } else { k.min(points.len()).max(3) };
        Ok((jet::estimate_normals_at(points, &at, &index, k, method)?.normals, k))
    })?;
    Ok((rows_to_py(py, normals), k))
}

/// Neighbours for normal estimation that suit the cloud's noise (`jet::auto_k`): 20 on clean
/// and mildly noisy clouds, up to 60 under heavy noise.
#[pyfunction]
#[pyo3(signature = (points,))]
fn auto_k(py: Python<'_>, points: PyReadonlyArray2<'_, f64>) -> PyResult<usize> {
    let points = rows(&points, "points")?;
    run_detached(py, |_| {
        let unit = UnitCube::fit(points)?.apply(points);
        let index = PointIndex::new(&unit);
        Ok(jet::auto_k(&unit, &index))
    })
}

/// Indices of the k nearest points of every point, itself first: (n, k) int64.
#[pyfunction]
#[pyo3(signature = (points, k))]
fn knn<'py>(py: Python<'py>, points: PyReadonlyArray2<'py, f64>, k: usize) -> PyResult<Bound<'py, PyArray2<i64>>> {
    let points = rows(&points, "points")?;
    if k == 0 {
        return Err(super::to_pyerr(DipoleError::InvalidArgument("k must be at least 1".into())));
    }
    let (k, graph) = run_detached(py, |_| {
        let unit = UnitCube::fit(points)?.apply(points);
        let index = PointIndex::new(&unit);
        Ok(knn_graph(&unit, &index, k))
    })?;
    let n = graph.len() / k;
    let graph: Vec<i64> = graph.into_iter().map(i64::from).collect();
    Ok(Array2::from_shape_vec((n, k), graph).expect("n * k").into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(estimate_normals, m)?)?;
    m.add_function(wrap_pyfunction!(estimate_normals_auto, m)?)?;
    m.add_function(wrap_pyfunction!(knn, m)?)?;
    m.add_function(wrap_pyfunction!(auto_k, m)?)?;
    Ok(())
}

//! Bindings for the thin-wall side evidence (`dipole_rs.thin.side_evidence` validates and
//! scales; this runs the per-point fits and votes).

use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{rows, run_detached, table, vector};
use crate::side::{self, FitParams, SideParams};

/// (n,) float64 side evidence before `reliability` (see `side::side_evidence`): `unit` unit
/// normals, `valid` (n,) bool, `knn` (n, m) uint32 with m >= k, the point itself first.
#[pyfunction]
#[pyo3(signature = (points, unit, valid, knn, *, k, min_separation, min_gap, min_share, max_lateral, full_margin, min_voters, full_voters, loose_separation, max_kurtosis, min_support))]
#[allow(clippy::too_many_arguments)]
fn side_evidence<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    unit: PyReadonlyArray2<'py, f64>,
    valid: PyReadonlyArray1<'py, bool>,
    knn: PyReadonlyArray2<'py, u32>,
    k: usize,
    min_separation: f64,
    min_gap: f64,
    min_share: f64,
    max_lateral: f64,
    full_margin: f64,
    min_voters: usize,
    full_voters: usize,
    loose_separation: Option<f64>,
    max_kurtosis: f64,
    min_support: f64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let points = rows(&points, "points")?;
    let unit = rows(&unit, "unit")?;
    let valid = vector(&valid, "valid", points.len())?;
    let (knn, m) = table(&knn, "knn", points.len())?;
    let params = SideParams {
        fit: FitParams { k, min_separation, min_gap, min_share, max_lateral },
        full_margin,
        min_voters,
        full_voters,
        loose_separation,
        max_kurtosis,
        min_support,
    };
    let out = run_detached(py, |_| side::side_evidence(points, unit, valid, knn, m, &params))?;
    Ok(out.into_pyarray(py))
}

/// Share of two-sheet neighbourhoods among every `every`-th point (see
/// `side::two_sheet_share`): `unit` (n, 3) unit normals.
#[pyfunction]
#[pyo3(signature = (points, unit, *, every, k, min_separation, min_gap, min_share, max_lateral))]
#[allow(clippy::too_many_arguments)]
fn two_sheet_share(
    py: Python<'_>,
    points: PyReadonlyArray2<'_, f64>,
    unit: PyReadonlyArray2<'_, f64>,
    every: usize,
    k: usize,
    min_separation: f64,
    min_gap: f64,
    min_share: f64,
    max_lateral: f64,
) -> PyResult<f64> {
    let points = rows(&points, "points")?;
    let unit = rows(&unit, "unit")?;
    let params = FitParams { k, min_separation, min_gap, min_share, max_lateral };
    run_detached(py, |_| side::two_sheet_share(points, unit, every, &params))
}

/// (n,) bool: the points the growth step of `thin.wall_faces` turns, or None where it does not
/// apply (see `side::grow_signs`): `trusted` and `open` (n,) bool, `neighbours` (n, m) int64.
#[pyfunction]
#[pyo3(signature = (points, normals, trusted, open, neighbours, *, min_region, passes, share, parallel))]
#[allow(clippy::too_many_arguments)]
fn grow_signs<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    trusted: PyReadonlyArray1<'py, bool>,
    open: PyReadonlyArray1<'py, bool>,
    neighbours: PyReadonlyArray2<'py, i64>,
    min_region: usize,
    passes: usize,
    share: f64,
    parallel: f64,
) -> PyResult<Option<Bound<'py, PyArray1<bool>>>> {
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let trusted = vector(&trusted, "trusted", points.len())?;
    let open = vector(&open, "open", points.len())?;
    let (neighbours, m) = table(&neighbours, "neighbours", points.len())?;
    let params = side::GrowParams { min_region, passes, share, parallel };
    let out = run_detached(py, |_| side::grow_signs(points, normals, trusted, open, neighbours, m, &params))?;
    Ok(out.map(|turned| turned.into_pyarray(py)))
}

/// (n,) int64 piece labels of the `mask` points connected through near-parallel neighbour
/// edges (`signed`: agreeing ones; with `points` (n, 3) only the edges within
/// `max_normal_share` of each row's tangent plane; see `side::parallel_components`):
/// `neighbours` (n, m) int64, `unit` (n, 3).
#[pyfunction]
#[pyo3(signature = (mask, neighbours, unit, *, parallel, minimum, signed = false, points = None, max_normal_share = 1.0))]
#[allow(clippy::too_many_arguments)]
fn parallel_components<'py>(
    py: Python<'py>,
    mask: PyReadonlyArray1<'py, bool>,
    neighbours: PyReadonlyArray2<'py, i64>,
    unit: PyReadonlyArray2<'py, f64>,
    parallel: f64,
    minimum: usize,
    signed: bool,
    points: Option<PyReadonlyArray2<'py, f64>>,
    max_normal_share: f64,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let unit = rows(&unit, "unit")?;
    let mask = vector(&mask, "mask", unit.len())?;
    let (neighbours, m) = table(&neighbours, "neighbours", unit.len())?;
    let points = points.as_ref().map(|p| rows(p, "points")).transpose()?;
    let tangent = points.map(|points| side::TangentEdges { points, max_normal_share });
    let out = run_detached(py, |_| side::parallel_components(mask, neighbours, m, unit, parallel, minimum, signed, tangent))?;
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(side_evidence, m)?)?;
    m.add_function(wrap_pyfunction!(two_sheet_share, m)?)?;
    m.add_function(wrap_pyfunction!(parallel_components, m)?)?;
    m.add_function(wrap_pyfunction!(grow_signs, m)?)?;
    Ok(())
}

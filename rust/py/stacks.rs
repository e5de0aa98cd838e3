//! Bindings for the stacked-sheet pass (`dipole_rs.stacks.stack_consistency` validates, measures
//! the noise and turns the cloud outward; this builds the relations and runs the flip rounds).

use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{rows, rows_to_py, run_detached, table};
use crate::stacks::{
    across_share as across_share_core, own_sheet_smoothing as smooth_own_sheets, sheet_normals as fit_sheet_normals,
    stack_flips as stack_flips_core, wide_normals as wide_normals_core, RelationParams, RoundParams,
};
use crate::normalize::UnitCube;

/// `((n, 3) float64 normals, (n,) agreement, (n,) relation weight, (n,) or (0,) int64 tree
/// labels)`: `unit` (n, 3) unit normals, `knn` (n, m) int64 with the point itself first.
/// The rounds and (`clean`, see `stacks::RoundParams`) the tree signs run only when the broken
/// across relations number at least `min_broken` and at least `min_across` points have a face
/// across (no tree labels otherwise); the agreement (see `stacks::agreement`) is of the
/// returned normals.
type StackFlips<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<i64>>,
);

#[pyfunction]
#[pyo3(signature = (points, unit, knn, *, spacing, parallel, same_sheet, gap, reach, lateral, across_weight, broken_share, min_gain, per_round, max_rounds, min_broken, min_across, clean))]
#[allow(clippy::too_many_arguments)]
fn stack_flips<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    unit: PyReadonlyArray2<'py, f64>,
    knn: PyReadonlyArray2<'py, i64>,
    spacing: f64,
    parallel: f64,
    same_sheet: f64,
    gap: f64,
    reach: f64,
    lateral: f64,
    across_weight: f64,
    broken_share: f64,
    min_gain: f64,
    per_round: usize,
    max_rounds: usize,
    min_broken: usize,
    min_across: usize,
    clean: bool,
) -> PyResult<StackFlips<'py>> {
    let points = rows(&points, "points")?;
    let unit = rows(&unit, "unit")?;
    let (knn, m) = table(&knn, "knn", points.len())?;
    let rp = RelationParams { spacing, parallel, same_sheet, gap, reach, lateral };
    let params = RoundParams { across_weight, broken_share, min_gain, per_round, max_rounds, clean };
    let (out, share, weight, trees) =
        run_detached(py, |_| stack_flips_core(points, unit, knn, m, &rp, &params, min_broken, min_across))?;
    Ok((rows_to_py(py, out), share.into_pyarray(py), weight.into_pyarray(py), trees.into_pyarray(py)))
}

/// `((n, 3) float64 own-sheet normals, (n,) share of neighbours on the sheet, (n,) share on
/// the planes of `reference`)` (see `stacks::sheet_normals`): `knn` (n, m) int64 with the point
/// itself first, `reference` (n, 3) unit normals or None, `passes` consistency passes; without
/// `refit` the first fit's planes are not refitted by PCA (the shares are the same).
#[pyfunction]
#[pyo3(signature = (points, knn, *, band, reference=None, passes=0, refit=true))]
fn sheet_normals<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    knn: PyReadonlyArray2<'py, i64>,
    band: f64,
    reference: Option<PyReadonlyArray2<'py, f64>>,
    passes: usize,
    refit: bool,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>)> {
    let points = rows(&points, "points")?;
    let reference = match &reference {
        Some(r) => Some(rows(r, "reference")?),
        None => None,
    };
    let (knn, m) = table(&knn, "knn", points.len())?;
    let (normals, share, reference_share) = run_detached(py, |_| fit_sheet_normals(points, knn, m, band, reference, passes, refit))?;
    Ok((rows_to_py(py, normals), share.into_pyarray(py), reference_share.into_pyarray(py)))
}

/// (n, 3) float64 unit normals after `passes` of own-sheet smoothing (see
/// `stacks::own_sheet_smoothing`): `normals` (n, 3) unit, `knn` (n, m) int64 with the point
/// itself first.
#[pyfunction]
#[pyo3(signature = (points, normals, knn, *, band, parallel, passes))]
fn own_sheet_smoothing<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    knn: PyReadonlyArray2<'py, i64>,
    band: f64,
    parallel: f64,
    passes: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let (knn, m) = table(&knn, "knn", points.len())?;
    let out = run_detached(py, |_| smooth_own_sheets(points, normals, knn, m, band, parallel, passes))?;
    Ok(rows_to_py(py, out))
}

/// (n, 3) float64 unit PCA normals over each point's `k` nearest points, searched by radius
/// from the rows of `guide` (n, m) int64, the point itself first; with `every > 1` fitted at
/// the points whose index is a multiple of it and taken from the first in each row (see
/// `stacks::wide_normals`).
#[pyfunction]
#[pyo3(signature = (points, guide, *, k, every = 1))]
fn wide_normals<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    guide: PyReadonlyArray2<'py, i64>,
    k: usize,
    every: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let points = rows(&points, "points")?;
    let (guide, m) = table(&guide, "guide", points.len())?;
    let out = run_detached(py, |_| {
        // In the unit cube, as the kNN searches (a similarity: the guide's distances scale with it).
        let unit = UnitCube::fit(points)?.apply(points);
        wide_normals_core(&unit, guide, m, k, every)
    })?;
    Ok(rows_to_py(py, out))
}

/// Share of the points with an across relation under the directions of `unit` (see
/// `stacks::across_share`); the relation options as for `stack_flips`.
#[pyfunction]
#[pyo3(signature = (points, unit, knn, *, spacing, parallel, same_sheet, gap, reach, lateral))]
#[allow(clippy::too_many_arguments)]
fn across_share<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    unit: PyReadonlyArray2<'py, f64>,
    knn: PyReadonlyArray2<'py, i64>,
    spacing: f64,
    parallel: f64,
    same_sheet: f64,
    gap: f64,
    reach: f64,
    lateral: f64,
) -> PyResult<f64> {
    let points = rows(&points, "points")?;
    let unit = rows(&unit, "unit")?;
    let (knn, m) = table(&knn, "knn", points.len())?;
    let rp = RelationParams { spacing, parallel, same_sheet, gap, reach, lateral };
    run_detached(py, |_| across_share_core(points, unit, knn, m, &rp))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(stack_flips, m)?)?;
    m.add_function(wrap_pyfunction!(across_share, m)?)?;
    m.add_function(wrap_pyfunction!(sheet_normals, m)?)?;
    m.add_function(wrap_pyfunction!(own_sheet_smoothing, m)?)?;
    m.add_function(wrap_pyfunction!(wide_normals, m)?)?;
    Ok(())
}

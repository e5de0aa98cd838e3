//! Bindings for the winding-number stages' neighbour tests (`dipole_rs.refine` validates).

use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{rows, run_detached, table};
use crate::slope::{self, SlopeParams};

/// ((n,) bool rough, (n,) float64 nearest other sheet in spacings) (see `slope::slope_rows`):
/// `unit` (n, 3) unit normals, `neighbours` (n, m) int64, the point itself first.
#[pyfunction]
#[pyo3(signature = (points, unit, neighbours, *, spacing, smooth, parallel, sheet_gap))]
#[allow(clippy::too_many_arguments)]
#[allow(clippy::type_complexity)]
fn slope_rows<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    unit: PyReadonlyArray2<'py, f64>,
    neighbours: PyReadonlyArray2<'py, i64>,
    spacing: f64,
    smooth: f64,
    parallel: f64,
    sheet_gap: f64,
) -> PyResult<(Bound<'py, PyArray1<bool>>, Bound<'py, PyArray1<f64>>)> {
    let points = rows(&points, "points")?;
    let unit = rows(&unit, "unit")?;
    let (neighbours, m) = table(&neighbours, "neighbours", points.len())?;
    let params = SlopeParams { smooth, parallel, sheet_gap };
    let (rough, nearest) = run_detached(py, |_| slope::slope_rows(points, unit, neighbours, m, spacing, &params))?;
    Ok((rough.into_pyarray(py), nearest.into_pyarray(py)))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(slope_rows, m)?)?;
    Ok(())
}

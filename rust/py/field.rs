//! Bindings for field evaluation: winding numbers and dipole fields at arbitrary queries.

use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::{rows, rows_to_py, run_detached, vector};
use crate::error::DipoleError;
use crate::field::{DipoleTree, Dipoles, DirectEvaluator, FieldEvaluator, TreeParams};
use crate::knn::{knn_graph, PointIndex};
use crate::normalize::UnitCube;
use crate::pipeline::point_areas;

/// Which quantity, and how the unit-cube result scales back to the caller's units.
#[derive(Clone, Copy)]
enum Quantity {
    /// Potential with caller weights: scales as 1 / length^2.
    Potential,
    /// Potential with areas estimated here in unit-cube coordinates: a pure winding number.
    Winding,
    /// Field: scales as 1 / length^3.
    Field,
}

/// Evaluates in unit-cube coordinates (so that neither tiny nor huge clouds under- or
/// overflow the kernel) and scales the result back.
#[allow(clippy::too_many_arguments)]
fn evaluate(
    py: Python<'_>,
    queries: &[[f64; 3]],
    points: &[[f64; 3]],
    normals: &[[f64; 3]],
    weights: Option<&[f64]>,
    theta: f64,
    softening: f64,
    quantity: Quantity,
) -> PyResult<Vec<[f64; 3]>> {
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
        if points.is_empty() {
            return Ok(vec![[0.0; 3]; queries.len()]);
        }
        // A single source (or coincident ones) has no extent: keep the caller's scale.
        let cube = UnitCube::fit(points).unwrap_or(UnitCube { centre: points[0], extent: 1.0 });
        // A softening longer than the cloud sets the scale instead (keeps eps <= 1 there).
        let cube = UnitCube { extent: cube.extent.max(softening), ..cube };
        let (unit_points, unit_queries) = (cube.apply(points), cube.apply(queries));
        let areas;
        let weights = match weights {
            Some(w) => w,
            None => {
                let index = PointIndex::new(&unit_points);
                let k = AREA_NEIGHBOURS.min(unit_points.len());
                let (k, knn) = knn_graph(&unit_points, &index, k);
                areas = point_areas(&unit_points, k, &knn);
                &areas[..]
            }
        };
        let sources = Dipoles::new(&unit_points, &normals, weights);
        let eps = softening / cube.extent;
        let evaluator: Box<dyn FieldEvaluator> = if theta == 0.0 {
            Box::new(DirectEvaluator::new(sources, eps))
        } else {
            Box::new(DipoleTree::new(sources, TreeParams { theta, softening: eps, ..TreeParams::default() }))
        };
        let l = cube.extent;
        Ok(match quantity {
            // Divide step by step: l^3 alone can underflow.
            Quantity::Field => evaluator.field(&unit_queries).into_iter().map(|e| e.map(|v| v / l / l / l)).collect(),
            Quantity::Potential => evaluator.potential(&unit_queries).into_iter().map(|u| [u / l / l, 0.0, 0.0]).collect(),
            Quantity::Winding => evaluator.potential(&unit_queries).into_iter().map(|u| [u, 0.0, 0.0]).collect(),
        })
    })
}

/// Neighbours behind the estimated areas of `winding_number(..., areas=None)`.
const AREA_NEIGHBOURS: usize = 20;

/// Potential (generalised winding number with area weights) at each query: (m,) float64.
/// `areas=None` estimates them from 20 neighbours (in unit-cube coordinates).
#[pyfunction]
#[pyo3(signature = (queries, points, normals, areas=None, *, theta, softening))]
#[allow(clippy::too_many_arguments)]
fn winding_number<'py>(
    py: Python<'py>,
    queries: PyReadonlyArray2<'py, f64>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    areas: Option<PyReadonlyArray1<'py, f64>>,
    theta: f64,
    softening: f64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (q, p, n) = (rows(&queries, "queries")?, rows(&points, "points")?, rows(&normals, "normals")?);
    check_same(p, n)?;
    let w = areas.as_ref().map(|a| vector(a, "areas", p.len())).transpose()?;
    let quantity = if w.is_some() { Quantity::Potential } else { Quantity::Winding };
    let u = evaluate(py, q, p, n, w, theta, softening, quantity)?;
    Ok(u.into_iter().map(|u| u[0]).collect::<Vec<_>>().into_pyarray(py))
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
    let e = evaluate(py, q, p, n, Some(w), theta, softening, Quantity::Field)?;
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

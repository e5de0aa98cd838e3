//! Bindings for the pipeline stages (see `crate::pipeline`).

use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::{rows, rows_to_py, run_detached, vector};
use crate::coherence;
use crate::error::DipoleError;
use crate::jet::NormalMethod;
use crate::knn::{knn_graph, PointIndex};
use crate::patches::{PatchParams, Patches};
use crate::pipeline::{self, Options};
use crate::propagate::{MakeEvaluator, PropagationParams};

#[allow(clippy::too_many_arguments)]
fn options(k: usize, method: &str, grid: usize, min_patch_size: usize, patch_size: usize, softening: f64, diffusion_passes: usize) -> PyResult<Options> {
    let method: NormalMethod = method.parse().map_err(super::to_pyerr)?;
    let opts = Options {
        k,
        method,
        patch: PatchParams { grid, min_size: min_patch_size, target_size: patch_size },
        softening,
        diffusion_passes,
        ..Options::default()
    };
    opts.validate().map_err(super::to_pyerr)?;
    Ok(opts)
}

/// Normalise, kNN, normals, voxel patches and the reference orientation.
#[pyfunction]
#[pyo3(signature = (points, normals=None, *, k=20, method="jet", grid=0, min_patch_size=100, patch_size=200))]
#[allow(clippy::too_many_arguments)]
fn prepare<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: Option<PyReadonlyArray2<'py, f64>>,
    k: usize,
    method: &str,
    grid: usize,
    min_patch_size: usize,
    patch_size: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let opts = options(k, method, grid, min_patch_size, patch_size, 1.0, 1)?;
    let points = rows(&points, "points")?;
    let normals = normals.as_ref().map(|n| rows(n, "normals")).transpose()?;
    let prep = run_detached(py, |cancel| pipeline::prepare(points, normals, &opts, cancel))?;
    let out = PyDict::new(py);
    let labels: Vec<i64> = prep.patches.labels.iter().map(|&l| l as i64).collect();
    out.set_item("points", rows_to_py(py, prep.points))?;
    out.set_item("normals", rows_to_py(py, prep.normals))?;
    out.set_item("labels", labels.into_pyarray(py))?;
    out.set_item("planar", prep.patches.planar.clone().into_pyarray(py))?;
    out.set_item("areas", prep.areas.into_pyarray(py))?;
    out.set_item("spacing", prep.spacing)?;
    out.set_item("centre", prep.cube.centre.to_vec().into_pyarray(py))?;
    out.set_item("extent", prep.cube.extent)?;
    out.set_item("k", prep.k)?;
    Ok(out)
}

/// The network-free coherent start: MST propagation inside each non-planar patch.
#[pyfunction]
#[pyo3(signature = (points, normals, labels, *, k=20))]
fn coherent_patches<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    labels: PyReadonlyArray1<'py, i64>,
    k: usize,
) -> PyResult<Bound<'py, numpy::PyArray2<f64>>> {
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let labels = vector(&labels, "labels", points.len())?;
    let out = run_detached(py, |_| {
        let patches = Patches::from_labels(points, normals, labels)?;
        let index = PointIndex::new(points);
        let (k, knn) = knn_graph(points, &index, k);
        Ok(coherence::coherent_by_mst(points, normals, &patches, k, &knn))
    })?;
    Ok(rows_to_py(py, out))
}

/// Dipole propagation, diffusion and the global sign over coherent patches.
#[pyfunction]
#[pyo3(signature = (points, normals, labels, areas, confidence=None, prior=None, *, softening, k=20, near_factor=2.0, diffusion_passes=1, nesting_band=crate::propagate::WINDING_BAND, measure_agreement=false))]
#[allow(clippy::too_many_arguments)]
fn propagate<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    labels: PyReadonlyArray1<'py, i64>,
    areas: PyReadonlyArray1<'py, f64>,
    confidence: Option<PyReadonlyArray1<'py, f64>>,
    prior: Option<PyReadonlyArray1<'py, f64>>,
    softening: f64,
    k: usize,
    near_factor: f64,
    diffusion_passes: usize,
    nesting_band: (f64, f64),
    measure_agreement: bool,
) -> PyResult<Bound<'py, PyDict>> {
    if !(nesting_band.0.is_finite() && nesting_band.1.is_finite() && nesting_band.0 < nesting_band.1) {
        return Err(super::to_pyerr(DipoleError::InvalidArgument(format!(
            "nesting_band must be finite (low, high) with low < high, got {nesting_band:?}"
        ))));
    }
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let n = points.len();
    let labels = vector(&labels, "labels", n)?;
    let areas = vector(&areas, "areas", n)?;
    let confidence = confidence.as_ref().map(|c| vector(c, "confidence", n)).transpose()?;
    let prior = prior.as_ref().map(|c| vector(c, "prior", n)).transpose()?;
    if let Some(bad) = prior.and_then(|p| p.iter().position(|v| !(-1.0..=1.0).contains(v))) {
        return Err(super::to_pyerr(DipoleError::InvalidArgument(format!("prior {bad} is outside [-1, 1] (or NaN)"))));
    }
    let params = PropagationParams { softening, near_factor, diffusion_passes, nesting_band, measure_agreement };
    let result = run_detached(py, |cancel| {
        let patches = Patches::from_labels(points, normals, labels)?;
        let index = PointIndex::new(points);
        let (k, knn) = knn_graph(points, &index, k.max(1));
        drop(index);
        let make = pipeline::default_evaluator(softening);
        let make: &MakeEvaluator<'_> = &make;
        crate::propagate::propagate(points, normals, areas, confidence, prior, &patches, (k, &knn), params, make, cancel)
    })?;
    let out = PyDict::new(py);
    let signs: Vec<i8> = result.patch_sign;
    let signs_len = signs.len();
    let order: Vec<i64> = result.order.iter().map(|&p| p as i64).collect();
    out.set_item("normals", rows_to_py(py, result.normals))?;
    out.set_item("patch_sign", PyArray1::from_vec(py, signs))?;
    out.set_item("order", order.into_pyarray(py))?;
    out.set_item("diffusion_flips", result.diffusion_flips)?;
    out.set_item("nesting_flips", result.nesting_flips)?;
    out.set_item("global_flip", result.global_flip)?;
    out.set_item("mean_winding", result.mean_winding)?;
    out.set_item("anchored_patches", result.anchored_patches)?;
    out.set_item("patches", signs_len)?;
    out.set_item("winding", result.winding.into_pyarray(py))?;
    if measure_agreement {
        out.set_item("field_cos", result.field_cos.into_pyarray(py))?;
        out.set_item("field_strength", result.field_strength.into_pyarray(py))?;
        out.set_item("neighbour_agreement", result.neighbour_agreement.into_pyarray(py))?;
    }
    Ok(out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(prepare, m)?)?;
    m.add_function(wrap_pyfunction!(coherent_patches, m)?)?;
    m.add_function(wrap_pyfunction!(propagate, m)?)?;
    Ok(())
}

//! Bindings for the pipeline stages (see `crate::pipeline`).

use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::cloud::{check_range, params, propagated_to_py, PreparedCloud};
use super::{rows, rows_to_py, run_detached, vector};
use crate::coherence;
use crate::error::DipoleError;
use crate::jet::NormalMethod;
use crate::knn::{knn_graph, PointIndex};
use crate::patches::{PatchParams, Patches};
use crate::pipeline::{self, Options};
use crate::propagate::MakeEvaluator;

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

/// Normalise, kNN, normals, voxel patches and the reference orientation: a `PreparedCloud`
/// that the later stages run on.
#[pyfunction]
#[pyo3(signature = (points, normals=None, *, k=20, method="jet", grid=0, min_patch_size=100, patch_size=200, search_k=0, noisy_k=0, noisy_search_k=0))]
#[allow(clippy::too_many_arguments)]
fn prepare(
    py: Python<'_>,
    points: PyReadonlyArray2<'_, f64>,
    normals: Option<PyReadonlyArray2<'_, f64>>,
    k: usize,
    method: &str,
    grid: usize,
    min_patch_size: usize,
    patch_size: usize,
    search_k: usize,
    noisy_k: usize,
    noisy_search_k: usize,
) -> PyResult<PreparedCloud> {
    let opts = Options { search_k, noisy_k, noisy_search_k, ..options(k, method, grid, min_patch_size, patch_size, 1.0, 1)? };
    let points = rows(&points, "points")?;
    let normals = normals.as_ref().map(|n| rows(n, "normals")).transpose()?;
    let prep = run_detached(py, |cancel| pipeline::prepare(points, normals, &opts, cancel))?;
    Ok(PreparedCloud::new(prep))
}

/// The network-free coherent start: MST propagation inside each non-planar patch.
#[pyfunction]
#[pyo3(signature = (points, normals, labels, *, k=20, knn=None))]
fn coherent_patches<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    normals: PyReadonlyArray2<'py, f64>,
    labels: PyReadonlyArray1<'py, i64>,
    k: usize,
    knn: Option<PyReadonlyArray2<'py, u32>>,
) -> PyResult<Bound<'py, numpy::PyArray2<f64>>> {
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let labels = vector(&labels, "labels", points.len())?;
    let given = knn.as_ref().map(|g| graph(g, points.len())).transpose()?;
    let out = run_detached(py, |_| {
        let patches = Patches::from_labels(points, normals, labels)?;
        let (k, knn) = graph_or_build(points, k, given);
        Ok(coherence::coherent_by_mst(points, normals, &patches, k, &knn))
    })?;
    Ok(rows_to_py(py, out))
}

/// Dipole propagation, diffusion and the global sign over coherent patches.
#[pyfunction]
#[pyo3(signature = (points, normals, labels, areas, confidence=None, prior=None, *, softening, k=20, near_factor=2.0, diffusion_passes=crate::propagate::DIFFUSION_PASSES, nesting_band=crate::propagate::WINDING_BAND, measure_agreement=false, knn=None))]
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
    knn: Option<PyReadonlyArray2<'py, u32>>,
) -> PyResult<Bound<'py, PyDict>> {
    let params = params(softening, near_factor, diffusion_passes, nesting_band, measure_agreement)?;
    let points = rows(&points, "points")?;
    let normals = rows(&normals, "normals")?;
    let n = points.len();
    let labels = vector(&labels, "labels", n)?;
    let areas = vector(&areas, "areas", n)?;
    let confidence = confidence.as_ref().map(|c| vector(c, "confidence", n)).transpose()?;
    let prior = prior.as_ref().map(|c| vector(c, "prior", n)).transpose()?;
    let given = knn.as_ref().map(|g| graph(g, n)).transpose()?;
    check_range(prior, "prior", -1.0, 1.0)?;
    let result = run_detached(py, |cancel| {
        let patches = Patches::from_labels(points, normals, labels)?;
        let (k, knn) = graph_or_build(points, k.max(1), given);
        let make = pipeline::default_evaluator(softening);
        let make: &MakeEvaluator<'_> = &make;
        crate::propagate::propagate(points, normals, areas, confidence, prior, &patches, (k, &knn), params, make, cancel)
    })?;
    propagated_to_py(py, result, measure_agreement)
}

/// A kNN graph from `prepare` ((n, k) uint32, each row the point itself first), checked.
fn graph<'a>(array: &'a PyReadonlyArray2<'_, u32>, n: usize) -> PyResult<(usize, &'a [u32])> {
    let shape = array.shape();
    let flat = array.as_slice().map_err(|_| super::to_pyerr(DipoleError::InvalidArgument("knn must be C-contiguous".into())))?;
    let bad = |m: String| Err(super::to_pyerr(DipoleError::InvalidArgument(m)));
    if shape[0] != n || shape[1] == 0 {
        return bad(format!("knn must have shape ({n}, k) with k >= 1, got {shape:?}"));
    }
    let k = shape[1];
    if let Some(i) = (0..n).find(|&i| flat[i * k] as usize != i || flat[i * k..(i + 1) * k].iter().any(|&j| j as usize >= n)) {
        return bad(format!("knn row {i} is not a neighbour list of point {i} (itself first, indices below {n})"));
    }
    Ok((k, flat))
}

/// The given graph (its k), or a new one over `points` with `k` neighbours.
fn graph_or_build(points: &[[f64; 3]], k: usize, given: Option<(usize, &[u32])>) -> (usize, Vec<u32>) {
    match given {
        Some((k, flat)) => (k, flat.to_vec()),
        None => knn_graph(points, &PointIndex::new(points), k),
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PreparedCloud>()?;
    m.add_function(wrap_pyfunction!(prepare, m)?)?;
    m.add_function(wrap_pyfunction!(coherent_patches, m)?)?;
    m.add_function(wrap_pyfunction!(propagate, m)?)?;
    Ok(())
}

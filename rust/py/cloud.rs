//! `PreparedCloud`: the prepared cloud (unit-cube points, kNN graph, normals, patches, areas)
//! kept on the Rust side, so that the coherence and propagation stages share it without
//! passing the graph through Python, and repeated propagations share their interactions.

use std::sync::{Arc, Mutex};

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::{rows, rows_to_py, run_detached, to_pyerr, vector};
use crate::coherence;
use crate::error::DipoleError;
use crate::linalg::Vec3;
use crate::patches::PatchParams;
use crate::pipeline::{self, Prepared};
use crate::propagate::{self, Interactions, MakeEvaluator, PropagationParams, Propagated};

/// Interactions built for one set of coherent normals and confidences.
struct Cached {
    normals: Vec<Vec3>,
    confidence: Option<Vec<f64>>,
    softening: f64,
    near_factor: f64,
    interactions: Arc<Interactions>,
}

/// A cloud after `prepare`: read its arrays as attributes (each read is a fresh numpy copy),
/// run the stages as methods.
#[pyclass(module = "dipole_rs._core", name = "PreparedCloud", frozen)]
pub struct PreparedCloud {
    prep: Prepared,
    cached: Mutex<Option<Cached>>,
    /// `prep.searched`, moved here so that `take_searched` can hand it over without a copy.
    searched: Mutex<Option<(usize, Vec<u32>)>>,
}

impl PreparedCloud {
    pub fn new(mut prep: Prepared) -> Self {
        let searched = Mutex::new(prep.searched.take());
        Self { prep, cached: Mutex::new(None), searched }
    }

    /// Interactions for `normals`/`confidence`, built once per distinct input (and kept when
    /// they serve a run with the prior's anchors: a probe's, built without any, serve all).
    fn interactions(
        &self,
        normals: &[Vec3],
        confidence: Option<&[f64]>,
        prior: Option<&[f64]>,
        params: &PropagationParams,
        cancel: &dyn crate::error::Cancel,
    ) -> crate::error::Result<Arc<Interactions>> {
        let prep = &self.prep;
        let anchors = propagate::anchored(&prep.areas, prior, &prep.patches);
        let mut cached = self.cached.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(c) = cached.as_ref() {
            let same_input = c.normals == normals && c.confidence.as_deref() == confidence;
            if same_input && c.softening == params.softening && c.near_factor == params.near_factor && c.interactions.serves(&anchors) {
                return Ok(Arc::clone(&c.interactions));
            }
        }
        let fixed = prior.map(|_| &anchors[..]);
        let interactions = Arc::new(Interactions::new(&prep.points, normals, &prep.areas, confidence, &prep.patches, params, fixed, cancel)?);
        *cached = Some(Cached {
            normals: normals.to_vec(),
            confidence: confidence.map(<[f64]>::to_vec),
            softening: params.softening,
            near_factor: params.near_factor,
            interactions: Arc::clone(&interactions),
        });
        Ok(interactions)
    }

    /// Checks per-point inputs of a stage: (n, 3) normals, optional (n,) confidence in [0, 1]
    /// and prior in [-1, 1].
    fn stage_inputs<'a>(
        &self,
        normals: &'a PyReadonlyArray2<'_, f64>,
        confidence: Option<&'a PyReadonlyArray1<'_, f64>>,
        prior: Option<&'a PyReadonlyArray1<'_, f64>>,
    ) -> PyResult<(&'a [Vec3], Option<&'a [f64]>, Option<&'a [f64]>)> {
        let n = self.prep.points.len();
        let normals = rows(normals, "normals")?;
        if normals.len() != n {
            return Err(bad(format!("normals has {} rows, the cloud {n} points", normals.len())));
        }
        let confidence = confidence.map(|c| vector(c, "confidence", n)).transpose()?;
        check_range(confidence, "confidence", 0.0, 1.0)?;
        let prior = prior.map(|p| vector(p, "prior", n)).transpose()?;
        check_range(prior, "prior", -1.0, 1.0)?;
        Ok((normals, confidence, prior))
    }
}

fn bad(message: String) -> PyErr {
    to_pyerr(DipoleError::InvalidArgument(message))
}

/// An error naming the first entry of `values` outside `[low, high]` (or NaN).
pub fn check_range(values: Option<&[f64]>, name: &str, low: f64, high: f64) -> PyResult<()> {
    match values.and_then(|v| v.iter().position(|x| !(low..=high).contains(x))) {
        Some(i) => Err(bad(format!("{name} {i} is outside [{low}, {high}] (or NaN)"))),
        None => Ok(()),
    }
}

/// Propagation parameters from the bindings' arguments, checked.
pub fn params(softening: f64, near_factor: f64, diffusion_passes: usize, nesting_band: (f64, f64), measure_agreement: bool) -> PyResult<PropagationParams> {
    if !(softening >= 0.0 && softening.is_finite()) {
        return Err(bad(format!("softening must be a finite number >= 0, got {softening}")));
    }
    if !(near_factor >= 0.0 && near_factor.is_finite()) {
        return Err(bad(format!("near_factor must be a finite number >= 0, got {near_factor}")));
    }
    if !(nesting_band.0.is_finite() && nesting_band.1.is_finite() && nesting_band.0 < nesting_band.1) {
        return Err(bad(format!("nesting_band must be finite (low, high) with low < high, got {nesting_band:?}")));
    }
    Ok(PropagationParams { softening, near_factor, diffusion_passes, nesting_band, measure_agreement })
}

/// The result of a propagation as the dict `propagate` returns.
pub fn propagated_to_py<'py>(py: Python<'py>, result: Propagated, measure_agreement: bool) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    let signs_len = result.patch_sign.len();
    let order: Vec<i64> = result.order.iter().map(|&p| p as i64).collect();
    out.set_item("normals", rows_to_py(py, result.normals))?;
    out.set_item("patch_sign", PyArray1::from_vec(py, result.patch_sign))?;
    out.set_item("order", order.into_pyarray(py))?;
    out.set_item("diffusion_flips", result.diffusion_flips)?;
    out.set_item("nesting_flips", result.nesting_flips)?;
    out.set_item("global_flip", result.global_flip)?;
    out.set_item("mean_winding", result.mean_winding)?;
    out.set_item("anchored_patches", result.anchored_patches)?;
    out.set_item("patches", signs_len)?;
    if measure_agreement {
        out.set_item("field_cos", result.field_cos.into_pyarray(py))?;
        out.set_item("field_strength", result.field_strength.into_pyarray(py))?;
        out.set_item("neighbour_agreement", result.neighbour_agreement.into_pyarray(py))?;
    }
    Ok(out)
}

#[pymethods]
impl PreparedCloud {
    fn __len__(&self) -> usize {
        self.prep.points.len()
    }

    fn __repr__(&self) -> String {
        format!("PreparedCloud(points={}, k={}, patches={})", self.prep.points.len(), self.prep.k, self.prep.patches.len())
    }

    /// (n, 3) float64: the points in the unit cube.
    #[getter]
    fn points<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        rows_to_py(py, self.prep.points.clone())
    }

    /// (n, 3) float64: unit normals, each patch oriented away from its centroid.
    #[getter]
    fn normals<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        rows_to_py(py, self.prep.normals.clone())
    }

    /// (n,) int64: patch id of every point, 0 .. P-1.
    #[getter]
    fn labels<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        self.prep.patches.labels.iter().map(|&l| l as i64).collect::<Vec<_>>().into_pyarray(py)
    }

    /// (P,) bool: planar patches.
    #[getter]
    fn planar<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        self.prep.patches.planar.clone().into_pyarray(py)
    }

    /// (n,) float64: per-point areas in the unit cube.
    #[getter]
    fn areas<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.prep.areas.clone().into_pyarray(py)
    }

    /// Mean point spacing in the unit cube.
    #[getter]
    fn spacing(&self) -> f64 {
        self.prep.spacing
    }

    /// (3,) float64: the bounding box centre the unit cube is centred on.
    #[getter]
    fn centre<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.prep.cube.centre.to_vec().into_pyarray(py)
    }

    /// The bounding box's longest side (the unit cube's scale).
    #[getter]
    fn extent(&self) -> f64 {
        self.prep.cube.extent
    }

    /// Neighbours per point in the graph.
    #[getter]
    fn k(&self) -> usize {
        self.prep.k
    }

    /// (n, k) uint32: the kNN graph, each row the point itself first.
    #[getter]
    fn knn<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<u32>> {
        let k = self.prep.k.max(1);
        let n = self.prep.knn.len() / k;
        Array2::from_shape_vec((n, k), self.prep.knn.clone()).expect("n * k").into_pyarray(py)
    }

    /// The same cloud with other unoriented normals, (n, 3) float64 in input coordinates: the
    /// kNN graph, areas and spacing are kept, the voxel patches and reference orientation
    /// redone (as `prepare(points, normals, k=self.k, ...)` would, without its search).
    #[pyo3(signature = (normals, *, grid=0, min_patch_size=100, patch_size=200))]
    fn with_normals(&self, py: Python<'_>, normals: PyReadonlyArray2<'_, f64>, grid: usize, min_patch_size: usize, patch_size: usize) -> PyResult<Self> {
        let normals = rows(&normals, "normals")?;
        let patch = PatchParams { grid, min_size: min_patch_size, target_size: patch_size };
        let prep = run_detached(py, |_| pipeline::with_normals(&self.prep, normals, patch))?;
        Ok(Self::new(prep))
    }

    /// (n, m) uint32 or None: the rows of the wider search `prepare(search_k=m)` made, each the
    /// point itself first (the graph `knn` is their first `k` columns), handed over without a
    /// copy: the first call returns them, later ones None (as when `m <= k`). On a large
    /// cloud they are tens of MiB, which the cloud then no longer holds.
    fn take_searched<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<u32>>> {
        let taken = self.searched.lock().unwrap_or_else(|poisoned| poisoned.into_inner()).take();
        taken.map(|(width, rows)| {
            Array2::from_shape_vec((rows.len() / width, width), rows).expect("n * width").into_pyarray(py)
        })
    }

    /// The network-free coherent start: MST propagation inside each non-planar patch, on the
    /// shared graph. Returns (n, 3) float64.
    fn coherent_patches<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let prep = &self.prep;
        let out = run_detached(py, |_| Ok(coherence::coherent_by_mst(&prep.points, &prep.normals, &prep.patches, prep.k, &prep.knn)))?;
        Ok(rows_to_py(py, out))
    }

    /// Mean of min(|winding number|, 1) after the greedy loop alone, without a prior (no
    /// diffusion, nesting or global sign), over an even sample of at most 20,000 points: about
    /// 1/2 when the cloud encloses volumes, near 0 when it is open. Its interactions are kept for a
    /// `propagate` with the same `normals` and `confidence`.
    #[pyo3(signature = (normals, confidence=None, *, softening, near_factor=2.0))]
    fn probe_enclosure(&self, py: Python<'_>, normals: PyReadonlyArray2<'_, f64>, confidence: Option<PyReadonlyArray1<'_, f64>>, softening: f64, near_factor: f64) -> PyResult<f64> {
        let (normals, confidence, _) = self.stage_inputs(&normals, confidence.as_ref(), None)?;
        let params = params(softening, near_factor, 0, propagate::WINDING_BAND, false)?;
        let prep = &self.prep;
        run_detached(py, |cancel| {
            let interactions = self.interactions(normals, confidence, None, &params, cancel)?;
            let make = pipeline::default_evaluator(softening);
            let make: &MakeEvaluator<'_> = &make;
            propagate::probe_enclosure(&interactions, &prep.points, normals, &prep.areas, &prep.patches, make, cancel)
        })
    }

    /// Dipole propagation, diffusion, the global sign and nesting over coherent patches, on the
    /// shared graph and patches; see the module function `propagate` for the arguments and the
    /// keys of the returned dict. `softening` is in unit-cube coordinates.
    #[pyo3(signature = (normals, confidence=None, prior=None, *, softening, near_factor=2.0, diffusion_passes=propagate::DIFFUSION_PASSES, nesting_band=propagate::WINDING_BAND, measure_agreement=false))]
    #[allow(clippy::too_many_arguments)]
    fn propagate<'py>(
        &self,
        py: Python<'py>,
        normals: PyReadonlyArray2<'py, f64>,
        confidence: Option<PyReadonlyArray1<'py, f64>>,
        prior: Option<PyReadonlyArray1<'py, f64>>,
        softening: f64,
        near_factor: f64,
        diffusion_passes: usize,
        nesting_band: (f64, f64),
        measure_agreement: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (normals, confidence, prior) = self.stage_inputs(&normals, confidence.as_ref(), prior.as_ref())?;
        let params = params(softening, near_factor, diffusion_passes, nesting_band, measure_agreement)?;
        let prep = &self.prep;
        let result = run_detached(py, |cancel| {
            let interactions = self.interactions(normals, confidence, prior, &params, cancel)?;
            let make = pipeline::default_evaluator(softening);
            let make: &MakeEvaluator<'_> = &make;
            propagate::propagate_with(&interactions, &prep.points, normals, &prep.areas, prior, &prep.patches, (prep.k, &prep.knn), params, make, cancel)
        })?;
        propagated_to_py(py, result, measure_agreement)
    }
}

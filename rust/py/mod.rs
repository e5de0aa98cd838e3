//! PyO3 bindings: thin wrappers that convert arrays, release the GIL and map errors.
//! Validation of Python-side types and shapes happens in `python/dipole_rs`; these functions
//! accept only C-contiguous float64 arrays and re-check what the core relies on.

use std::panic::{catch_unwind, AssertUnwindSafe};

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyKeyboardInterrupt, PyValueError};
use pyo3::prelude::*;

use crate::error::{Cancel, DipoleError, Result};

mod cloud;
mod field;
mod normals;
mod pipeline;
mod refit;
mod scale;
mod side;
mod slope;
mod stacks;

pyo3::create_exception!(_core, DipoleRsError, PyValueError, "A point cloud that cannot be oriented as given.");

fn to_pyerr(err: DipoleError) -> PyErr {
    match err {
        DipoleError::Interrupted => PyKeyboardInterrupt::new_err("interrupted"),
        DipoleError::Degenerate(_) => DipoleRsError::new_err(err.to_string()),
        DipoleError::InvalidArgument(_) | DipoleError::NonFinite { .. } => PyValueError::new_err(err.to_string()),
    }
}

/// Checks for Ctrl-C by briefly taking the GIL; only the main thread sees signals, and the
/// core calls `check` from the calling thread only.
struct PythonSignals;

impl Cancel for PythonSignals {
    fn check(&self) -> Result<()> {
        Python::attach(|py| py.check_signals()).map_err(|_| DipoleError::Interrupted)
    }
}

/// Runs `work` without the GIL; a panic becomes a `DipoleRsError` instead of crossing into
/// Python as `PanicException`.
fn run_detached<T: Send>(py: Python<'_>, work: impl FnOnce(&dyn Cancel) -> Result<T> + Send) -> PyResult<T> {
    let outcome = py.detach(|| catch_unwind(AssertUnwindSafe(|| work(&PythonSignals))));
    match outcome {
        Ok(result) => result.map_err(to_pyerr),
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown".into());
            Err(DipoleRsError::new_err(format!("internal error in dipole_rs (please report): {what}")))
        }
    }
}

/// Borrows an (n, 3) float64 C-contiguous array as rows.
fn rows<'a>(array: &'a PyReadonlyArray2<'_, f64>, name: &str) -> PyResult<&'a [[f64; 3]]> {
    let shape = array.shape();
    if shape[1] != 3 {
        return Err(PyValueError::new_err(format!("{name} must have shape (n, 3), got {shape:?}")));
    }
    let flat = array
        .as_slice()
        .map_err(|_| PyValueError::new_err(format!("{name} must be a C-contiguous float64 array")))?;
    Ok(flat.as_chunks::<3>().0)
}

/// An (n, m) array of `n` rows as a row-major slice and its width `m` (neighbour lists).
fn table<'a, T: numpy::Element>(array: &'a PyReadonlyArray2<'_, T>, name: &str, n: usize) -> PyResult<(&'a [T], usize)> {
    let shape = array.shape();
    if shape[0] != n {
        return Err(PyValueError::new_err(format!("{name} must have {n} rows, got shape {shape:?}")));
    }
    let flat = array.as_slice().map_err(|_| PyValueError::new_err(format!("{name} must be C-contiguous")))?;
    Ok((flat, shape[1]))
}

fn vector<'a, T: numpy::Element>(array: &'a PyReadonlyArray1<'_, T>, name: &str, len: usize) -> PyResult<&'a [T]> {
    let slice = array.as_slice().map_err(|_| PyValueError::new_err(format!("{name} must be contiguous")))?;
    if slice.len() != len {
        return Err(PyValueError::new_err(format!("{name} has {} entries, expected {len}", slice.len())));
    }
    Ok(slice)
}

fn rows_to_py(py: Python<'_>, rows: Vec<[f64; 3]>) -> Bound<'_, PyArray2<f64>> {
    let n = rows.len();
    Array2::from_shape_vec((n, 3), rows.into_flattened()).expect("n * 3 values").into_pyarray(py)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("DipoleRsError", m.py().get_type::<DipoleRsError>())?;
    normals::register(m)?;
    pipeline::register(m)?;
    refit::register(m)?;
    field::register(m)?;
    scale::register(m)?;
    side::register(m)?;
    slope::register(m)?;
    stacks::register(m)?;
    Ok(())
}

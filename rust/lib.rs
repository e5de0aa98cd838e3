//! dipole-rs: consistent, outward-facing normals for unoriented point clouds by dipole
//! propagation (Metzer et al., "Orienting Point Clouds with Dipole Propagation", 2021).
//!
//! The core is pure Rust (no Python); the `python` feature adds the PyO3 bindings in `py/`.

pub mod coherence;
pub mod error;
pub mod field;
pub mod jet;
pub mod knn;
pub mod linalg;
pub mod normalize;
pub mod patches;
pub mod pipeline;
pub mod propagate;
pub mod refit;
pub mod side;
pub mod slope;
pub mod stacks;
pub mod subsample;

#[cfg(feature = "python")]
mod py;

pub use error::{DipoleError, Result};

#[cfg(test)]
mod proptests;

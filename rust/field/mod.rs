//! Dipole potential and field of an oriented point cloud.
//!
//! Every source is a point `x` with a unit normal `n` and a weight `w` (area times confidence).
//! With `d = q - x` and the Plummer-softened distance `s = |d|^2 + eps^2`:
//!
//! * potential `u(q) = -w (n . d) / (4 pi s^(3/2))`. With area weights and outward normals this
//!   is the generalised winding number: about 1 inside a closed surface, 0 outside, 1/2 on it.
//! * field `E(q) = -grad u = w / (4 pi) * (n / s^(3/2) - 3 (n . d) d / s^(5/2))`: the paper's
//!   Eq. 2. On the surface, beside a source oriented like itself, a point sees `n_j . E > 0`.
//!
//! The softening `eps` keeps near-coincident points finite; `eps = 0` is the exact kernel (a
//! query on top of a source then gets no contribution from it).
//!
//! [`FieldEvaluator`] is the seam between the propagation and the evaluators: [`direct`]
//! sums all pairs, [`tree`] is the Barnes-Hut octree.

pub mod direct;
pub mod kernel;
pub mod tree;

pub use direct::DirectEvaluator;
pub use tree::{DipoleTree, TreeParams};

/// Oriented, weighted point sources, borrowed.
#[derive(Clone, Copy, Debug)]
pub struct Dipoles<'a> {
    pub points: &'a [[f64; 3]],
    pub normals: &'a [[f64; 3]],
    pub weights: &'a [f64],
}

impl<'a> Dipoles<'a> {
    /// # Panics
    /// When the three slices differ in length (a programming error, checked at the edge).
    pub fn new(points: &'a [[f64; 3]], normals: &'a [[f64; 3]], weights: &'a [f64]) -> Self {
        assert_eq!(points.len(), normals.len());
        assert_eq!(points.len(), weights.len());
        Self { points, normals, weights }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Something that evaluates the potential and the field of a fixed set of dipoles.
pub trait FieldEvaluator: Sync {
    /// Potential (winding number) at each query.
    fn potential(&self, queries: &[[f64; 3]]) -> Vec<f64>;
    /// Field `E = -grad u` at each query.
    fn field(&self, queries: &[[f64; 3]]) -> Vec<[f64; 3]>;
}

//! All-pairs evaluation: exact, O(sources * queries). The reference for the tree and the
//! fastest choice for small clouds.

use rayon::prelude::*;

use super::{kernel, Dipoles, FieldEvaluator};

pub struct DirectEvaluator<'a> {
    sources: Dipoles<'a>,
    eps2: f64,
}

impl<'a> DirectEvaluator<'a> {
    pub fn new(sources: Dipoles<'a>, softening: f64) -> Self {
        Self { sources, eps2: softening * softening }
    }

    fn moments(&self) -> impl Iterator<Item = ([f64; 3], [f64; 3])> + '_ {
        let s = self.sources;
        s.points.iter().zip(s.normals).zip(s.weights).map(|((p, n), w)| (*p, [w * n[0], w * n[1], w * n[2]]))
    }
}

impl FieldEvaluator for DirectEvaluator<'_> {
    fn potential(&self, queries: &[[f64; 3]]) -> Vec<f64> {
        queries
            .par_iter()
            .map(|q| self.moments().map(|(x, m)| kernel::potential(*q, x, m, self.eps2)).sum())
            .collect()
    }

    fn field(&self, queries: &[[f64; 3]]) -> Vec<[f64; 3]> {
        queries
            .par_iter()
            .map(|q| {
                self.moments().fold([0.0; 3], |acc, (x, m)| {
                    let e = kernel::field(*q, x, m, self.eps2);
                    [acc[0] + e[0], acc[1] + e[1], acc[2] + e[2]]
                })
            })
            .collect()
    }
}

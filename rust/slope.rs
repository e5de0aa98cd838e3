//! The per-point neighbour tests of the winding-number stages (`dipole_rs.refine`'s
//! `winding_slope` and `winding_gradient`): which points are tested at all, and how far the
//! nearest other sheet lies, one point at a time in parallel instead of numpy's (n, k, 3)
//! temporaries.

use rayon::prelude::*;

use crate::error::{DipoleError, Result};
use crate::knn::check_indices;
use crate::linalg::{dot, sub, Vec3};

/// The thresholds of `slope_rows` (the `SLOPE_*` constants of `dipole_rs.refine`).
#[derive(Clone, Copy, Debug)]
pub struct SlopeParams {
    /// A point is smooth where every neighbour's normal has a cosine above this with its own.
    pub smooth: f64,
    /// A neighbour lies on another sheet where its normal is within this of parallel (|cos|)...
    pub parallel: f64,
    /// ... and it lies more than this many spacings off the point's tangent plane.
    pub sheet_gap: f64,
}

/// Per point: whether it is rough (not every neighbour's normal within `params.smooth` of its
/// own) and the distance to the nearest other sheet among its neighbours, in spacings
/// (infinity where none).
///
/// `unit`: unit normals; `neighbours`: row-major `(n, m)` lists, the point itself first (its
/// column is skipped); `spacing > 0`.
pub fn slope_rows(points: &[Vec3], unit: &[Vec3], neighbours: &[i64], m: usize, spacing: f64, params: &SlopeParams) -> Result<(Vec<bool>, Vec<f64>)> {
    let n = points.len();
    if unit.len() != n || neighbours.len() != n * m {
        return Err(DipoleError::InvalidArgument(format!(
            "slope_rows: {n} points, {} normals, {} neighbour entries for {m} columns",
            unit.len(),
            neighbours.len()
        )));
    }
    if !(spacing > 0.0 && spacing.is_finite()) {
        return Err(DipoleError::InvalidArgument(format!("slope_rows: spacing must be positive and finite, got {spacing}")));
    }
    check_indices(neighbours, n, "neighbours")?;
    Ok((0..n)
        .into_par_iter()
        .map(|i| {
            let (mut rough, mut nearest) = (false, f64::INFINITY);
            for &j in &neighbours[i * m..(i + 1) * m][1.min(m)..] {
                let j = j as usize;
                let cos = dot(unit[i], unit[j]);
                // Not `<=`: a NaN cosine makes the point rough, as numpy's `~(dots > smooth)` did.
                #[allow(clippy::neg_cmp_op_on_partial_ord)]
                {
                    rough |= !(cos > params.smooth);
                }
                let height = dot(unit[i], sub(points[j], points[i])).abs() / spacing;
                if cos.abs() >= params.parallel && height > params.sheet_gap {
                    nearest = nearest.min(height);
                }
            }
            (rough, nearest)
        })
        .unzip())
}

#[cfg(test)]
mod tests {
    use super::*;

    const PARAMS: SlopeParams = SlopeParams { smooth: 0.5, parallel: 0.8, sheet_gap: 0.7 };

    #[test]
    fn two_facing_sheets_are_rough_and_see_each_other() {
        // Two points a spacing apart in the plane z = 0 and one 2 spacings above, facing down.
        let points = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 2.0]];
        let unit = [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]];
        let (rough, nearest) = slope_rows(&points, &unit, &[0, 1, 2, 1, 0, 2, 2, 0, 1], 3, 1.0, &PARAMS).unwrap();
        assert_eq!(rough, vec![true, true, true]);
        assert_eq!(nearest, vec![2.0, 2.0, 2.0]);
        // Without the other sheet: smooth, and no sheet near.
        let (rough, nearest) = slope_rows(&points[..2], &unit[..2], &[0, 1, 1, 0], 2, 1.0, &PARAMS).unwrap();
        assert_eq!(rough, vec![false, false]);
        assert!(nearest.iter().all(|d| d.is_infinite()));
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        let points = [[0.0; 3], [1.0, 0.0, 0.0]];
        let unit = [[0.0, 0.0, 1.0]; 2];
        assert!(slope_rows(&points, &unit, &[0, 2, 1, 0], 2, 1.0, &PARAMS).is_err());
        assert!(slope_rows(&points, &unit, &[0, 1, 1], 2, 1.0, &PARAMS).is_err());
        assert!(slope_rows(&points, &unit, &[0, 1, 1, 0], 2, 0.0, &PARAMS).is_err());
    }
}

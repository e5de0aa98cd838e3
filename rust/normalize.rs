//! Centre the cloud and scale it into the unit cube, in f64 so that clouds far from the origin
//! (a scan at 1e6 with millimetre detail) keep their detail.

use crate::error::{DipoleError, Result};

/// The similarity that maps input coordinates into `[-0.5, 0.5]^3` (longest side 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UnitCube {
    pub centre: [f64; 3],
    pub extent: f64,
}

impl UnitCube {
    /// Fits the bounding box of `points`.
    ///
    /// Errors on an empty cloud, on non-finite coordinates and on a cloud whose points all
    /// coincide (there is no surface to take normals of).
    pub fn fit(points: &[[f64; 3]]) -> Result<Self> {
        check_finite(points)?;
        if points.is_empty() {
            return Err(DipoleError::Degenerate("the point cloud is empty".into()));
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
        if extent.is_infinite() {
            // Finite coordinates whose span overflows f64 (e.g. -1e308 and 1e308): there is
            // no similarity into the unit cube; say so instead of "all points coincide".
            return Err(DipoleError::InvalidArgument(format!(
                "the coordinates of the {} points span more than the largest float ({:e}); \
                 rescale the cloud",
                points.len(),
                f64::MAX
            )));
        }
        // Halve before adding: `lo + hi` overflows for coordinates near f64::MAX.
        let centre = [0.5 * lo[0] + 0.5 * hi[0], 0.5 * lo[1] + 0.5 * hi[1], 0.5 * lo[2] + 0.5 * hi[2]];
        let largest = centre.iter().fold(0.0f64, |m, c| m.max(c.abs()));
        // Detail below ~1e-12 of the coordinates' magnitude is rounding noise, not geometry.
        if !(extent > 1e-12 * largest.max(f64::MIN_POSITIVE)) || !extent.is_finite() {
            return Err(DipoleError::Degenerate(format!(
                "all {} points coincide (bounding-box extent {extent:e}); normals are undefined",
                points.len()
            )));
        }
        Ok(Self { centre, extent })
    }

    /// One point in the unit cube, bit for bit as [`UnitCube::apply`] maps it (so a kd-tree
    /// over `apply`'s points finds a point queried this way at distance 0).
    pub fn point(&self, p: [f64; 3]) -> [f64; 3] {
        let s = 1.0 / self.extent;
        if !s.is_finite() {
            let e = self.extent;
            return [(p[0] - self.centre[0]) / e, (p[1] - self.centre[1]) / e, (p[2] - self.centre[2]) / e];
        }
        [(p[0] - self.centre[0]) * s, (p[1] - self.centre[1]) * s, (p[2] - self.centre[2]) * s]
    }

    pub fn apply(&self, points: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let s = 1.0 / self.extent;
        if !s.is_finite() {
            // A subnormal extent (< ~5.6e-309, e.g. a cloud scaled by 1e-310) has an infinite
            // reciprocal; multiplying by it gave inf/NaN coordinates and a panic downstream
            // in the kNN. Dividing stays finite.
            let e = self.extent;
            return points
                .iter()
                .map(|p| [(p[0] - self.centre[0]) / e, (p[1] - self.centre[1]) / e, (p[2] - self.centre[2]) / e])
                .collect();
        }
        points
            .iter()
            .map(|p| [(p[0] - self.centre[0]) * s, (p[1] - self.centre[1]) * s, (p[2] - self.centre[2]) * s])
            .collect()
    }
}

/// `NonFinite` naming how many coordinates are NaN/inf and the first offending point.
pub fn check_finite(points: &[[f64; 3]]) -> Result<()> {
    let mut count = 0;
    let mut first = usize::MAX;
    for (i, p) in points.iter().enumerate() {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            count += 1;
            first = first.min(i);
        }
    }
    if count > 0 {
        Err(DipoleError::NonFinite { count, first })
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_into_unit_cube_far_from_origin() {
        let pts = [[1e6, 1e6, 1e6], [1e6 + 0.001, 1e6, 1e6 + 0.0005]];
        let cube = UnitCube::fit(&pts).unwrap();
        let q = cube.apply(&pts);
        assert!((q[0][0] + 0.5).abs() < 1e-6 && (q[1][0] - 0.5).abs() < 1e-6);
        assert!((q[1][2] - q[0][2] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn rejects_degenerate_and_non_finite() {
        assert!(matches!(UnitCube::fit(&[]), Err(DipoleError::Degenerate(_))));
        assert!(matches!(UnitCube::fit(&[[1.0; 3]; 5]), Err(DipoleError::Degenerate(_))));
        let bad = [[0.0; 3], [f64::NAN, 0.0, 0.0], [1.0, f64::INFINITY, 0.0]];
        assert_eq!(UnitCube::fit(&bad), Err(DipoleError::NonFinite { count: 2, first: 1 }));
        // A span that overflows f64 is an argument error, not "all points coincide".
        assert!(matches!(UnitCube::fit(&[[-1e308, 0.0, 0.0], [1e308, 0.0, 0.0]]), Err(DipoleError::InvalidArgument(_))));
    }

    #[test]
    fn subnormal_and_huge_clouds_map_to_finite_unit_coordinates() {
        for scale in [1e-310, 3e-309, 1e300, 8e307] {
            let pts = [[0.0, 0.0, 0.0], [scale, 0.0, 0.0], [0.0, scale, 0.5 * scale], [-scale, 0.0, 0.0]];
            let cube = UnitCube::fit(&pts).unwrap();
            let q = cube.apply(&pts);
            assert!(q.iter().flatten().all(|v| v.is_finite() && v.abs() <= 0.5 + 1e-9), "{scale:e}: {q:?}");
            assert!((q[1][0] - q[3][0] - 1.0).abs() < 1e-6, "{scale:e}: {q:?}");
        }
    }
}

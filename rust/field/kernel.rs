//! The softened dipole kernel for one source and one query (see the module docs of `field`).

use std::f64::consts::PI;

const INV_4PI: f64 = 1.0 / (4.0 * PI);

/// Squared distances (softening included) at or below this count as a query on top of its
/// source, which contributes nothing: below it `s^(3/2)` underflows and the kernel would give
/// inf or NaN. The bindings evaluate in unit-cube coordinates, so this is 1e-100 of the cloud.
pub const COINCIDENT: f64 = 1e-200;

#[inline(always)]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Potential at `query` of a dipole at `source` with moment `moment` (= weight * normal).
#[inline(always)]
pub fn potential(query: [f64; 3], source: [f64; 3], moment: [f64; 3], eps2: f64) -> f64 {
    let d = [query[0] - source[0], query[1] - source[1], query[2] - source[2]];
    let s = dot(d, d) + eps2;
    if s <= COINCIDENT {
        return 0.0;
    }
    -INV_4PI * dot(moment, d) / (s * s.sqrt())
}

/// Field `-grad potential` at `query` of a dipole at `source` with moment `moment`.
#[inline(always)]
pub fn field(query: [f64; 3], source: [f64; 3], moment: [f64; 3], eps2: f64) -> [f64; 3] {
    let d = [query[0] - source[0], query[1] - source[1], query[2] - source[2]];
    let s = dot(d, d) + eps2;
    if s <= COINCIDENT {
        return [0.0; 3];
    }
    let inv_s = 1.0 / s;
    let inv_s32 = inv_s * inv_s.sqrt();
    let a = INV_4PI * inv_s32;
    let b = 3.0 * dot(moment, d) * inv_s * a;
    [a * moment[0] - b * d[0], a * moment[1] - b * d[1], a * moment[2] - b * d[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn field_matches_hand_computed_values() {
        // Unit dipole along +z at the origin.
        let m = [0.0, 0.0, 1.0];
        // On the axis: E = -2 m / (4 pi r^3).
        let e = field([0.0, 0.0, 2.0], [0.0; 3], m, 0.0);
        assert!((e[2] + 2.0 / (4.0 * PI * 8.0)).abs() < 1e-15);
        // In the equatorial plane: E = m / (4 pi r^3), parallel to the moment.
        let e = field([2.0, 0.0, 0.0], [0.0; 3], m, 0.0);
        assert!((e[2] - 1.0 / (4.0 * PI * 8.0)).abs() < 1e-15);
        assert!(e[0].abs() < 1e-15 && e[1].abs() < 1e-15);
        // Potential below the dipole (on the side it points away from) is positive.
        let u = potential([0.0, 0.0, -2.0], [0.0; 3], m, 0.0);
        assert!((u - 1.0 / (4.0 * PI * 4.0)).abs() < 1e-15);
    }

    #[test]
    fn field_is_minus_gradient_of_potential() {
        let src = [0.1, -0.2, 0.3];
        let m = [0.3, -0.5, 0.8];
        let q = [0.7, 0.4, -0.2];
        let eps2 = 1e-3;
        let h = 1e-6;
        let e = field(q, src, m, eps2);
        for axis in 0..3 {
            let mut qp = q;
            let mut qm = q;
            qp[axis] += h;
            qm[axis] -= h;
            let g = (potential(qp, src, m, eps2) - potential(qm, src, m, eps2)) / (2.0 * h);
            assert!((e[axis] + g).abs() < 1e-6, "axis {axis}: {} vs {}", e[axis], -g);
        }
    }

    #[test]
    fn coincident_points_are_finite() {
        assert_eq!(field([1.0; 3], [1.0; 3], [0.0, 0.0, 1.0], 0.0), [0.0; 3]);
        assert!(field([1.0; 3], [1.0; 3], [0.0, 0.0, 1.0], 1e-4).iter().all(|v| v.is_finite()));
    }
}

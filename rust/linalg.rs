//! Tiny dense linear algebra: 3-vectors, symmetric 3x3 eigen-decomposition, small solves.

pub type Vec3 = [f64; 3];

#[inline(always)]
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline(always)]
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[inline(always)]
pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// `a / |a|`, or `fallback` when `a` is (numerically) zero.
#[inline]
pub fn normalize_or(a: Vec3, fallback: Vec3) -> Vec3 {
    let n = norm(a);
    if n > 1e-300 && n.is_finite() {
        scale(a, 1.0 / n)
    } else {
        fallback
    }
}

/// Whether the edge from `a` (normal `na`) to `b` (normal `nb`) crosses between two sheets
/// (the two faces of a thin wall) rather than running along one: the displacement is close
/// to both normals. Such edges carry no orientation information, or the wrong one.
#[inline]
pub fn crosses_sheet(a: Vec3, na: Vec3, b: Vec3, nb: Vec3) -> bool {
    const ACROSS_COS: f64 = 0.5;
    let d = sub(b, a);
    let len2 = dot(d, d);
    let limit = ACROSS_COS * ACROSS_COS * len2;
    len2 > 0.0 && dot(d, na).powi(2) > limit && dot(d, nb).powi(2) > limit
}

/// Mean and covariance (not divided by the count) of a set of points.
pub fn centroid_and_scatter(points: impl Iterator<Item = Vec3> + Clone) -> (Vec3, [[f64; 3]; 3]) {
    let mut c = [0.0; 3];
    let mut count = 0usize;
    for p in points.clone() {
        c = [c[0] + p[0], c[1] + p[1], c[2] + p[2]];
        count += 1;
    }
    if count == 0 {
        return ([0.0; 3], [[0.0; 3]; 3]);
    }
    c = scale(c, 1.0 / count as f64);
    // The six distinct entries (the same products and sums as all nine: d_i d_j = d_j d_i).
    let mut s = [0.0; 6];
    for p in points {
        let d = sub(p, c);
        s[0] += d[0] * d[0];
        s[1] += d[0] * d[1];
        s[2] += d[0] * d[2];
        s[3] += d[1] * d[1];
        s[4] += d[1] * d[2];
        s[5] += d[2] * d[2];
    }
    (c, [[s[0], s[1], s[2]], [s[1], s[3], s[4]], [s[2], s[4], s[5]]])
}

/// Eigen-decomposition of a symmetric 3x3 matrix by cyclic Jacobi rotations.
///
/// Returns eigenvalues in ascending order and the matching unit eigenvectors (`vectors[i]`).
/// Jacobi is slower than a closed form but accurate for nearly degenerate spectra (flat
/// neighbourhoods), which is exactly where normals come from. Each rotation updates only the
/// six distinct entries (the symmetric form of Numerical Recipes' `jacobi`: the rotated pair's
/// entry becomes exactly zero), about a third of the work of rotating the full matrix.
pub fn sym_eigen3(m: [[f64; 3]; 3]) -> ([f64; 3], [Vec3; 3]) {
    let mut d = [m[0][0], m[1][1], m[2][2]];
    // The upper triangle: off[0] = (0, 1), off[1] = (0, 2), off[2] = (1, 2).
    let mut off = [m[0][1], m[0][2], m[1][2]];
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    // (p, q, and where `off` holds the entries (p, q), (r, p) and (r, q), r the third index)
    const PAIRS: [(usize, usize, usize, usize, usize); 3] = [(0, 1, 0, 1, 2), (0, 2, 1, 0, 2), (1, 2, 2, 0, 1)];
    for _sweep in 0..32 {
        let sum_off = off[0].abs() + off[1].abs() + off[2].abs();
        let diag = d[0].abs() + d[1].abs() + d[2].abs();
        if sum_off <= 1e-15 * diag || sum_off == 0.0 {
            break;
        }
        for (p, q, pq, rp, rq) in PAIRS {
            let apq = off[pq];
            if apq == 0.0 {
                continue;
            }
            let theta = (d[q] - d[p]) / (2.0 * apq);
            let t = if theta == 0.0 { 1.0 } else { theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt()) };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            let tau = s / (1.0 + c);
            d[p] -= t * apq;
            d[q] += t * apq;
            off[pq] = 0.0;
            let (arp, arq) = (off[rp], off[rq]);
            off[rp] = arp - s * (arq + tau * arp);
            off[rq] = arq + s * (arp - tau * arq);
            // V <- V J (columns are eigenvectors)
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = vp - s * (vq + tau * vp);
                row[q] = vq + s * (vp - tau * vq);
            }
        }
    }
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| d[i].total_cmp(&d[j]));
    let values = order.map(|i| d[i]);
    let vectors = order.map(|i| [v[0][i], v[1][i], v[2][i]]);
    (values, vectors)
}

/// Solves `A x = b` for a small dense symmetric positive semi-definite `A` (row-major, n x n)
/// by Gaussian elimination with partial pivoting. `None` when `A` is singular to working
/// precision relative to its largest pivot.
pub fn solve_dense<const N: usize>(a: [[f64; N]; N], b: [f64; N]) -> Option<[f64; N]> {
    solve_dense_tol(a, b, 1e-12)
}

/// [`solve_dense`], refusing (None) a system whose pivot falls to `min_pivot` times the largest
/// entry of `a` or below: a cheap test that the system is well conditioned.
pub fn solve_dense_tol<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N], min_pivot: f64) -> Option<[f64; N]> {
    let scale_ref = a.iter().flat_map(|r| r.iter()).fold(0.0f64, |m, v| m.max(v.abs()));
    if scale_ref == 0.0 || !scale_ref.is_finite() {
        return None;
    }
    for col in 0..N {
        let pivot = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() <= min_pivot * scale_ref {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in col + 1..N {
            let f = a[row][col] / a[col][col];
            if f != 0.0 {
                for k in col..N {
                    a[row][k] -= f * a[col][k];
                }
                b[row] -= f * b[col];
            }
        }
    }
    let mut x = [0.0; N];
    for row in (0..N).rev() {
        let mut s = b[row];
        for k in row + 1..N {
            s -= a[row][k] * x[k];
        }
        x[row] = s / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eigen_of_diagonal_and_rotated_matrices() {
        let (vals, vecs) = sym_eigen3([[3.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0]]);
        assert_eq!(vals, [1.0, 2.0, 3.0]);
        assert!((vecs[0][1].abs() - 1.0).abs() < 1e-12);
        // A = R diag(0.5, 2, 7) R^T for a rotation about (1,1,1).
        let m = [[3.0, 1.0, -0.5], [1.0, 4.0, 2.0], [-0.5, 2.0, 2.5]];
        let (vals, vecs) = sym_eigen3(m);
        for (lambda, v) in vals.iter().zip(vecs) {
            for i in 0..3 {
                let av = m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2];
                assert!((av - lambda * v[i]).abs() < 1e-10);
            }
            assert!((norm(v) - 1.0).abs() < 1e-12);
        }
        assert!(vals[0] <= vals[1] && vals[1] <= vals[2]);
    }

    #[test]
    fn eigen_decomposes_scatters_flat_and_degenerate_ones_included() {
        // Scatters of points on planes (one eigenvalue near 0), lines and isotropic clouds, from
        // a fixed pseudo-random sequence: A v = lambda v, orthonormal vectors, ascending values.
        let mut state = 0x2545f4914f6cdd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for case in 0..3000 {
            let squash = [[1.0, 1.0, 1e-9], [1.0, 1e-7, 1e-7], [1.0, 1.0, 1.0]][case % 3];
            let points: Vec<Vec3> = (0..20).map(|_| [next() * squash[0], next() * squash[1], next() * squash[2]]).collect();
            let angle = next() * 6.0;
            let (c, s) = (angle.cos(), angle.sin());
            let turned: Vec<Vec3> = points.iter().map(|p| [c * p[0] - s * p[2], p[1], s * p[0] + c * p[2]]).collect();
            let (_, m) = centroid_and_scatter(turned.iter().copied());
            let (vals, vecs) = sym_eigen3(m);
            let scale = vals[2].abs().max(1e-300);
            for (lambda, v) in vals.iter().zip(vecs) {
                for i in 0..3 {
                    let av = m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2];
                    assert!((av - lambda * v[i]).abs() <= 1e-12 * scale, "case {case}");
                }
            }
            for a in 0..3 {
                for b in 0..3 {
                    let expected = if a == b { 1.0 } else { 0.0 };
                    assert!((dot(vecs[a], vecs[b]) - expected).abs() < 1e-12, "case {case}");
                }
            }
            assert!(vals[0] <= vals[1] && vals[1] <= vals[2]);
        }
    }

    #[test]
    fn dense_solve_and_singular_detection() {
        let x = solve_dense([[4.0, 1.0], [1.0, 3.0]], [1.0, 2.0]).unwrap();
        assert!((4.0 * x[0] + x[1] - 1.0).abs() < 1e-12 && (x[0] + 3.0 * x[1] - 2.0).abs() < 1e-12);
        assert!(solve_dense([[1.0, 2.0], [2.0, 4.0]], [1.0, 2.0]).is_none());
    }
}

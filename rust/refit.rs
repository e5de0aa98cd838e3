//! Jets over agreeing neighbours, for the surface after orientation: the refit of oriented
//! normals and the denoising projection of `dipole_rs.reconstruct` (its module notes say what
//! each setting gained). One fit per point: a height function over the PCA plane of the
//! point's neighbours whose normals agree with its own, weighted by that agreement.

use crate::error::{DipoleError, Result};
use crate::knn::{map_in_spatial_order, NearbyQueries, PointIndex};
use crate::linalg::{dot, sym_eigen3, Vec3};
use crate::normalize::UnitCube;

/// Fewest agreeing neighbours (their weights' sum, the point included) of a fit; with fewer,
/// or a degenerate fit, the point keeps its given normal (or its place).
pub const MIN_NEIGHBOURS: f64 = 10.0;
/// A cubic fit needs this much weight (1.5 times its 10 coefficients); a point with less gets
/// the quadratic fit.
pub const CUBIC_MIN_NEIGHBOURS: f64 = 15.0;
/// A fit's Gram matrix is refused when its smallest eigenvalue is at most this share of its
/// largest: points on a line or on two scan lines leave the jet undetermined.
const MIN_EIGEN_RATIO: f64 = 1e-6;
/// Power iterations for the Gram matrix's largest eigenvalue (their Rayleigh quotient is within
/// a few percent of it; only a threshold depends on it).
const POWER_ITERATIONS: usize = 12;

/// What each point's fit returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JetOutput {
    /// The jet's normal at the point, on the side of the given one.
    Normals,
    /// The point moved along the PCA plane's normal to the jet's height at it.
    Feet,
}

/// Which neighbours a fit uses and how it weighs them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JetParams {
    /// Nearest neighbours considered (the point included).
    pub k: usize,
    /// Least cosine between a neighbour's normal and the point's for it to join the fit.
    pub agreement: f64,
    /// 2 (quadratic) or 3 (cubic; quadratic where fewer than 15 neighbours agree).
    pub degree: usize,
    /// Each agreeing neighbour weighted by `exp(-(angle / scale)^2)` for the angle (degrees)
    /// between the two normals; `None` weighs them alike.
    pub angle_scale: Option<f64>,
    /// Degree 2: a fit falls back to the plane where an F test of the quadratic terms stays
    /// below this value (degree 3 ignores it).
    pub plane_test: Option<f64>,
}

impl JetParams {
    fn check(&self, n: usize) -> Result<()> {
        let bad = |what: String| Err(DipoleError::InvalidArgument(what));
        if self.k < 3 || self.k > n.max(3) {
            return bad(format!("k must be in 3..={}, got {}", n.max(3), self.k));
        }
        if !(-1.0..=1.0).contains(&self.agreement) {
            return bad(format!("agreement must be a cosine in [-1, 1], got {}", self.agreement));
        }
        if self.degree != 2 && self.degree != 3 {
            return bad(format!("degree must be 2 or 3, got {}", self.degree));
        }
        if let Some(scale) = self.angle_scale {
            if !(scale > 0.0 && scale.is_finite()) {
                return bad(format!("angle_scale must be a positive number of degrees, got {scale}"));
            }
        }
        Ok(())
    }
}

/// Every point's fit (see [`JetOutput`]) over its `params.k` nearest neighbours whose
/// `normals` (unit, oriented) agree with its own. Fits run in a unit frame of the cloud (its
/// bounding box's centre and longest side), so tolerances are scale-free.
pub fn agreeing_jets(points: &[Vec3], normals: &[Vec3], params: &JetParams, output: JetOutput) -> Result<Vec<Vec3>> {
    if normals.len() != points.len() {
        return Err(DipoleError::InvalidArgument(format!(
            "normals has {} rows, points {}",
            normals.len(),
            points.len()
        )));
    }
    let n = points.len();
    params.check(n)?;
    let unchanged = || match output {
        JetOutput::Normals => normals.to_vec(),
        JetOutput::Feet => points.to_vec(),
    };
    if (n as f64) < MIN_NEIGHBOURS {
        return Ok(unchanged());
    }
    let cube = match UnitCube::fit(points) {
        Ok(cube) => cube,
        // All points coincide: no plane to fit, everything stays as given.
        Err(DipoleError::Degenerate(_)) => return Ok(unchanged()),
        Err(err) => return Err(err),
    };
    let local = cube.apply(points);
    let index = PointIndex::new(&local);
    let k = params.k.min(n);
    let fitted = map_in_spatial_order(&local, Scratch::default, |scratch, i| {
        let Scratch { queries, neighbours } = scratch;
        let found = queries.nearest(&index, &local[i], k);
        // The point itself first (as in `knn_graph`), then the others nearest first.
        neighbours.clear();
        neighbours.push(i as u32);
        neighbours.extend(found.iter().map(|nb| nb.1).filter(|&j| j as usize != i).take(k - 1));
        fit_point(&local, normals, i, neighbours, params, output)
    });
    Ok(match output {
        JetOutput::Normals => fitted,
        // Moved by the fitted offset, so that a point without a fit stays exactly where it was.
        JetOutput::Feet => fitted
            .iter()
            .zip(points)
            .map(|(step, p)| [0, 1, 2].map(|a| p[a] + step[a] * cube.extent))
            .collect(),
    })
}

#[derive(Default)]
struct Scratch {
    queries: NearbyQueries,
    neighbours: Vec<u32>,
}

/// One point's fit in the unit frame: its normal (or its given one) for
/// [`JetOutput::Normals`], the step to its foot (or none) for [`JetOutput::Feet`].
fn fit_point(points: &[Vec3], normals: &[Vec3], i: usize, neighbours: &[u32], params: &JetParams, output: JetOutput) -> Vec3 {
    let (centre, given) = (points[i], normals[i]);
    let keep = match output {
        JetOutput::Normals => given,
        JetOutput::Feet => [0.0; 3],
    };
    let radians = params.angle_scale.map(f64::to_radians);
    // Weights: 0 outside the agreement, the angle's Gaussian inside; the point itself 1.
    let mut count = 0.0;
    let mut mean = [0.0; 3];
    let weights: Vec<(f64, bool)> = neighbours
        .iter()
        .enumerate()
        .map(|(slot, &j)| {
            let cosine = dot(normals[j as usize], given);
            let agrees = slot == 0 || cosine >= params.agreement;
            let weight = match (slot, agrees, radians) {
                (0, _, _) => 1.0,
                (_, false, _) => 0.0,
                (_, true, None) => 1.0,
                (_, true, Some(scale)) => (-(cosine.clamp(-1.0, 1.0).acos() / scale).powi(2)).exp(),
            };
            count += weight;
            let q = points[j as usize];
            for a in 0..3 {
                mean[a] += weight * q[a];
            }
            (weight, agrees)
        })
        .collect();
    mean = mean.map(|m| m / count);
    let mut scatter = [[0.0; 3]; 3];
    for (&j, &(weight, _)) in neighbours.iter().zip(&weights) {
        let q = points[j as usize];
        let d = [q[0] - mean[0], q[1] - mean[1], q[2] - mean[2]];
        for r in 0..3 {
            for c in 0..3 {
                scatter[r][c] += weight * d[r] * d[c];
            }
        }
    }
    // Ascending eigenvalues: the plane's normal, then the minor and major axes.
    let (_, [plane_normal, minor, major]) = sym_eigen3(scatter);
    let local: Vec<Vec3> = neighbours
        .iter()
        .map(|&j| {
            let q = points[j as usize];
            let d = [q[0] - centre[0], q[1] - centre[1], q[2] - centre[2]];
            [dot(d, major), dot(d, minor), dot(d, plane_normal)]
        })
        .collect();
    // The radius over the agreeing neighbours (those weighted, however lightly).
    let radius = local
        .iter()
        .zip(&weights)
        .filter(|(_, &(_, agrees))| agrees)
        .map(|(d, _)| d[0] * d[0] + d[1] * d[1])
        .fold(0.0, f64::max)
        .sqrt();
    if !(count >= MIN_NEIGHBOURS && radius > 0.0) {
        return keep;
    }
    // One system per point: the quadratic's is the leading 6 x 6 block of the cubic's, the
    // plane's the leading 3 x 3 block of either.
    let coefficients = if params.degree == 3 && count >= CUBIC_MIN_NEIGHBOURS {
        let system = JetSystem::<10>::new(&local, &weights, radius);
        system.fit::<10>().or_else(|| system.fit::<6>())
    } else {
        let system = JetSystem::<6>::new(&local, &weights, radius);
        match (system.fit::<6>(), params.plane_test) {
            // Degree 2 only: a cubic's quadratic fallback has 10-14 neighbours, too few for
            // the test's large-sample level. The plane where the quadratic terms do not fit
            // significantly better (F test; count >= MIN_NEIGHBOURS > 6 here).
            (Some(q), Some(critical)) if params.degree == 2 => match system.fit::<3>() {
                Some(plane) if ((plane.3 - q.3) / 3.0) < critical * (q.3 / (count - 6.0)).max(0.0) => Some(plane),
                _ => Some(q),
            },
            (q, _) => q,
        }
    };
    let Some((height, slope_x, slope_y, _)) = coefficients else { return keep };
    match output {
        JetOutput::Feet => plane_normal.map(|v| height * v),
        JetOutput::Normals => {
            let fitted = [0, 1, 2].map(|a| plane_normal[a] - slope_x * major[a] - slope_y * minor[a]);
            let length = dot(fitted, fitted).sqrt();
            if !(length > 0.0 && length.is_finite()) {
                return keep;
            }
            let side = if dot(fitted, given) < 0.0 { -1.0 } else { 1.0 };
            fitted.map(|v| side * v / length)
        }
    }
}

/// The weighted least-squares system of a jet over `N` monomials (1, x, y, then the
/// quadratic and the cubic ones) through the `local` offsets `(x, y, z)`, x and y scaled by
/// `radius`: the Gram matrix, the right-hand side and the weighted sum of squares of z.
struct JetSystem<const N: usize> {
    gram: [[f64; N]; N],
    rhs: [f64; N],
    squares: f64,
    radius: f64,
}

impl<const N: usize> JetSystem<N> {
    fn new(local: &[Vec3], weights: &[(f64, bool)], radius: f64) -> Self {
        let mut gram = [[0.0; N]; N];
        let mut rhs = [0.0; N];
        let mut squares = 0.0;
        for (d, &(weight, _)) in local.iter().zip(weights) {
            if weight == 0.0 {
                continue;
            }
            let (x, y) = (d[0] / radius, d[1] / radius);
            let monomials = [1.0, x, y, x * x, x * y, y * y, x * x * x, x * x * y, x * y * y, y * y * y];
            for r in 0..N {
                let wr = weight * monomials[r];
                for c in r..N {
                    gram[r][c] += wr * monomials[c];
                }
                rhs[r] += wr * d[2];
            }
            squares += weight * d[2] * d[2];
        }
        for r in 0..N {
            for c in 0..r {
                gram[r][c] = gram[c][r];
            }
        }
        Self { gram, rhs, squares, radius }
    }

    /// The fit over the first `M` monomials (3: the plane, 6: the quadratic, 10: the cubic; at
    /// most `N`): `(height at the point, dz/dx, dz/dy, weighted residual sum of squares)` in
    /// the frame's units, or None where it is undetermined.
    fn fit<const M: usize>(&self) -> Option<(f64, f64, f64, f64)> {
        debug_assert!(M <= N);
        let gram: [[f64; M]; M] = std::array::from_fn(|r| std::array::from_fn(|c| self.gram[r][c]));
        let rhs: [f64; M] = std::array::from_fn(|r| self.rhs[r]);
        if !well_determined(&gram) {
            return None;
        }
        let a = solve_cholesky(gram, rhs)?;
        // The residual sum of squares of a least-squares fit: z'Wz - a'(B'Wz).
        let residual = self.squares - (0..M).map(|r| a[r] * rhs[r]).sum::<f64>();
        Some((a[0], a[1] / self.radius, a[2] / self.radius, residual))
    }
}

/// Whether the smallest eigenvalue of the symmetric positive semi-definite `gram` exceeds
/// `MIN_EIGEN_RATIO` times its largest: `gram - t I` is positive definite (its Cholesky
/// factorisation succeeds) for `t` that share of the largest eigenvalue, estimated by power
/// iteration.
fn well_determined<const N: usize>(gram: &[[f64; N]; N]) -> bool {
    let mut v = [1.0 / (N as f64).sqrt(); N];
    let mut largest = 0.0;
    for _ in 0..POWER_ITERATIONS {
        let mut w = [0.0; N];
        for r in 0..N {
            w[r] = (0..N).map(|c| gram[r][c] * v[c]).sum();
        }
        largest = (0..N).map(|r| w[r] * v[r]).sum::<f64>();
        let length = w.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(length > 0.0 && length.is_finite()) {
            return false;
        }
        v = w.map(|x| x / length);
    }
    if !(largest > 0.0) {
        return false;
    }
    let mut shifted = *gram;
    for (r, row) in shifted.iter_mut().enumerate() {
        row[r] -= MIN_EIGEN_RATIO * largest;
    }
    cholesky(shifted).is_some()
}

/// The lower Cholesky factor of a symmetric matrix, None unless it is positive definite.
fn cholesky<const N: usize>(a: [[f64; N]; N]) -> Option<[[f64; N]; N]> {
    let mut l = [[0.0; N]; N];
    for r in 0..N {
        for c in 0..=r {
            let s = a[r][c] - (0..c).map(|m| l[r][m] * l[c][m]).sum::<f64>();
            if r == c {
                if !(s > 0.0) {
                    return None;
                }
                l[r][r] = s.sqrt();
            } else {
                l[r][c] = s / l[c][c];
            }
        }
    }
    Some(l)
}

fn solve_cholesky<const N: usize>(a: [[f64; N]; N], b: [f64; N]) -> Option<[f64; N]> {
    let l = cholesky(a)?;
    let mut y = [0.0; N];
    for r in 0..N {
        y[r] = (b[r] - (0..r).map(|c| l[r][c] * y[c]).sum::<f64>()) / l[r][r];
    }
    let mut x = [0.0; N];
    for r in (0..N).rev() {
        x[r] = (y[r] - (r + 1..N).map(|c| l[c][r] * x[c]).sum::<f64>()) / l[r][r];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A noisy-free sphere of `n` points (a Fibonacci lattice) and its outward normals.
    fn sphere(n: usize) -> (Vec<Vec3>, Vec<Vec3>) {
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let normals: Vec<Vec3> = (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let t = golden * i as f64;
                [r * t.cos(), r * t.sin(), z]
            })
            .collect();
        (normals.iter().map(|v| v.map(|c| 3.0 * c + 10.0)).collect(), normals)
    }

    fn params(k: usize, degree: usize) -> JetParams {
        JetParams { k, agreement: 0.85, degree, angle_scale: None, plane_test: None }
    }

    #[test]
    fn sphere_normals_are_refitted_exactly_enough() {
        let (points, truth) = sphere(2000);
        // Given normals tilted by a few degrees: the refit recovers the sphere's.
        let tilted: Vec<Vec3> = truth
            .iter()
            .map(|n| {
                let t = [n[0] + 0.05, n[1], n[2]];
                let l = dot(t, t).sqrt();
                t.map(|v| v / l)
            })
            .collect();
        for degree in [2, 3] {
            let fitted = agreeing_jets(&points, &tilted, &params(30, degree), JetOutput::Normals).unwrap();
            let worst = fitted.iter().zip(&truth).map(|(a, b)| dot(*a, *b)).fold(1.0, f64::min);
            assert!(worst > 0.9999, "degree {degree}: worst cosine {worst}");
        }
    }

    #[test]
    fn feet_of_points_on_a_sphere_stay_on_it() {
        let (points, truth) = sphere(2000);
        let angle = JetParams { angle_scale: Some(25.0), agreement: 0.0, ..params(40, 2) };
        let feet = agreeing_jets(&points, &truth, &angle, JetOutput::Feet).unwrap();
        for f in &feet {
            let r = dot(f.map(|c| c - 10.0), f.map(|c| c - 10.0)).sqrt();
            assert!((r - 3.0).abs() < 1e-3, "radius {r}");
        }
    }

    #[test]
    fn opposite_normals_keep_out_of_a_fit() {
        // Two parallel planes 0.01 apart with opposite normals (a thin wall): each side's
        // feet stay on its own plane, where a fit over both would pull them to the middle.
        let mut points = Vec::new();
        let mut normals = Vec::new();
        for i in 0..30 {
            for j in 0..30 {
                for (z, nz) in [(0.0, -1.0), (0.01, 1.0)] {
                    points.push([i as f64 * 0.03, j as f64 * 0.03 + 0.013 * z * 100.0, z]);
                    normals.push([0.0, 0.0, nz]);
                }
            }
        }
        let agreeing = JetParams { agreement: 0.0, ..params(40, 2) };
        let feet = agreeing_jets(&points, &normals, &agreeing, JetOutput::Feet).unwrap();
        for (f, p) in feet.iter().zip(&points) {
            assert!((f[2] - p[2]).abs() < 1e-9);
        }
        let everyone = JetParams { agreement: -1.0, ..params(40, 2) };
        let feet = agreeing_jets(&points, &normals, &everyone, JetOutput::Feet).unwrap();
        assert!(feet.iter().zip(&points).any(|(f, p)| (f[2] - p[2]).abs() > 1e-3));
    }

    #[test]
    fn a_noisy_plane_gets_the_planes_normals_at_its_border() {
        let mut seed = 7u64;
        let mut noise = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.03
        };
        let mut points = Vec::new();
        for i in 0..60 {
            for j in 0..60 {
                points.push([i as f64 / 30.0, j as f64 / 30.0, noise()]);
            }
        }
        let up = vec![[0.0, 0.0, 1.0]; points.len()];
        let error = |plane_test| {
            let p = JetParams { plane_test, ..params(60, 2) };
            let fitted = agreeing_jets(&points, &up, &p, JetOutput::Normals).unwrap();
            // The mean angle off the plane's normal over the border rows (one-sided fits).
            let border: Vec<f64> = fitted
                .iter()
                .zip(&points)
                .filter(|(_, q)| q[0] < 0.1 || q[0] > 1.86)
                .map(|(n, _)| n[2].abs().min(1.0).acos())
                .collect();
            border.iter().sum::<f64>() / border.len() as f64
        };
        let (tested, quadratic) = (error(Some(2.6)), error(None));
        assert!(tested < 0.8 * quadratic, "plane test {tested}, quadratic {quadratic}");
    }

    #[test]
    fn collinear_points_keep_their_normals() {
        let points: Vec<Vec3> = (0..50).map(|i| [i as f64, 0.0, 0.0]).collect();
        let normals = vec![[0.0, 0.0, 1.0]; 50];
        let fitted = agreeing_jets(&points, &normals, &params(20, 3), JetOutput::Normals).unwrap();
        assert_eq!(fitted, normals);
        let feet = agreeing_jets(&points, &normals, &params(20, 2), JetOutput::Feet).unwrap();
        assert_eq!(feet, points);
    }

    #[test]
    fn bad_parameters_are_named() {
        let (points, normals) = sphere(100);
        let cases = [
            (JetParams { k: 2, ..params(20, 2) }, "k must be"),
            (JetParams { agreement: 1.5, ..params(20, 2) }, "agreement"),
            (JetParams { degree: 4, ..params(20, 2) }, "degree"),
            (JetParams { angle_scale: Some(0.0), ..params(20, 2) }, "angle_scale"),
        ];
        for (p, word) in cases {
            let err = agreeing_jets(&points, &normals, &p, JetOutput::Normals).unwrap_err().to_string();
            assert!(err.contains(word), "{err}");
        }
        assert!(agreeing_jets(&points, &normals[..99], &params(20, 2), JetOutput::Normals).is_err());
    }

    #[test]
    fn cholesky_refuses_what_is_not_positive_definite() {
        assert!(cholesky([[1.0, 2.0], [2.0, 1.0]]).is_none());
        let x = solve_cholesky([[4.0, 2.0], [2.0, 3.0]], [2.0, 1.0]).unwrap();
        assert!((4.0 * x[0] + 2.0 * x[1] - 2.0).abs() < 1e-12 && (2.0 * x[0] + 3.0 * x[1] - 1.0).abs() < 1e-12);
        assert!(!well_determined(&[[1.0, 1.0], [1.0, 1.0]]));
        assert!(well_determined(&[[1.0, 0.0], [0.0, 1e-3]]));
    }
}

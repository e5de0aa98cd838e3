//! Unoriented normals from k nearest neighbours: PCA, or CGAL-style degree-2 jets.
//!
//! A jet fit works in the neighbourhood's PCA frame `(e0, e1, e2)` (e2 the PCA normal), centred
//! on the query point and scaled by the neighbourhood radius, and fits the height function
//! `z = a0 + a1 x + a2 y + a3 x^2 + a4 x y + a5 y^2` by least squares. The normal of that
//! surface at the query is `(-a1, -a2, 1)` in the frame. Neighbourhoods too small or too
//! degenerate for the six coefficients fall back to the PCA normal. Two scales are tried, the k
//! neighbours and the nearest half of them, and the one that is clearly flatter wins (see
//! `FINE_RATIO`): that keeps thin walls and gaps from mixing two sheets into one fit.

use rayon::prelude::*;

use crate::error::{DipoleError, Result};
use crate::knn::PointIndex;
use crate::linalg::{centroid_and_scatter, normalize_or, solve_dense_tol, sym_eigen3, Vec3};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormalMethod {
    Jet,
    Pca,
}

impl std::str::FromStr for NormalMethod {
    type Err = DipoleError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "jet" => Ok(Self::Jet),
            "pca" => Ok(Self::Pca),
            other => Err(DipoleError::InvalidArgument(format!(
                "unknown normal estimation method {other:?}; expected \"jet\" or \"pca\""
            ))),
        }
    }
}

/// Unit normals (sign arbitrary).
pub struct LocalNormals {
    pub normals: Vec<Vec3>,
}

pub fn estimate_normals(points: &[Vec3], index: &PointIndex, k: usize, method: NormalMethod) -> Result<LocalNormals> {
    estimate_normals_at(points, &|i| points[i], index, k, method)
}

/// [`estimate_normals`] with the coordinates `index` was built on given point by point by
/// `at` (`order` only orders the work spatially: any affine image of them will do). A
/// large cloud then needs no second copy of itself beside the kd-tree's.
pub fn estimate_normals_at(
    order: &[Vec3],
    at: &(dyn Fn(usize) -> Vec3 + Sync),
    index: &PointIndex,
    k: usize,
    method: NormalMethod,
) -> Result<LocalNormals> {
    if k < 3 {
        return Err(DipoleError::InvalidArgument(format!("k must be at least 3 to fit a plane, got {k}")));
    }
    let normals = crate::knn::map_in_spatial_order(
        order,
        || (crate::knn::NearbyQueries::default(), Vec::with_capacity(k)),
        |(run, local): &mut (crate::knn::NearbyQueries, Vec<Vec3>), i| {
            let p = at(i);
            let nbrs = run.nearest(index, &p, k);
            local.clear();
            local.extend(nbrs.iter().map(|&(_, j)| at(j as usize)));
            normal_at(p, local, method)
        },
    );
    Ok(LocalNormals { normals })
}

/// Normals from a precomputed kNN graph (`k` entries a row, the point itself first).
pub fn normals_from_graph(points: &[Vec3], k: usize, graph: &[u32], method: NormalMethod) -> Vec<Vec3> {
    points
        .par_iter()
        .zip(graph.par_chunks(k))
        .map_init(
            || Vec::with_capacity(k),
            |local, (p, row)| {
                local.clear();
                local.extend(row.iter().map(|&j| points[j as usize]));
                normal_at(*p, local, method)
            },
        )
        .collect()
}

/// The finer of the two scales has at least this many points.
const FINE_MIN: usize = 8;
/// The finer scale (the nearest half of the neighbours) is used when its surface variation is
/// below this share of the full neighbourhood's: the full one then reaches across a thin wall
/// or gap (a second sheet a couple of spacings away), where PCA can even pick an in-plane
/// axis. Under noise the finer scale varies more, so it is not chosen (bench/accuracy.py:
/// thin shapes 0.937 -> 0.957, noisy clouds unchanged within 0.0005).
const FINE_RATIO: f64 = 0.25;
/// ... and when its middle eigenvalue is at least this share of its largest.
const FINE_SPREAD: f64 = 0.1;

/// `lambda_min / trace` of a scatter's eigenvalues: 0 on a plane, 1/3 for isotropic points.
fn surface_variation(values: [f64; 3]) -> f64 {
    let trace = values[0] + values[1] + values[2];
    if trace > 0.0 { values[0].max(0.0) / trace } else { 0.0 }
}

/// The normal at `p` of the surface through `neighbourhood` (which includes `p`; sorted by
/// distance from `p`).
pub fn normal_at(p: Vec3, neighbourhood: &[Vec3], method: NormalMethod) -> Vec3 {
    let (_, scatter) = centroid_and_scatter(neighbourhood.iter().copied());
    let (values, mut frame) = sym_eigen3(scatter);
    let mut used = neighbourhood;
    let fine = neighbourhood.len() / 2;
    if fine >= FINE_MIN {
        let (_, scatter) = centroid_and_scatter(neighbourhood[..fine].iter().copied());
        let (fine_values, fine_frame) = sym_eigen3(scatter);
        // The finer scale must still spread in two directions: duplicates or a scan line
        // make it collinear, and then flat says nothing about the normal.
        let spread = fine_values[1] >= FINE_SPREAD * fine_values[2];
        if spread && surface_variation(fine_values) < FINE_RATIO * surface_variation(values) {
            used = &neighbourhood[..fine];
            frame = fine_frame;
        }
    }
    let pca = normalize_or(frame[0], [0.0, 0.0, 1.0]);
    match method {
        NormalMethod::Pca => pca,
        NormalMethod::Jet => jet_normal(p, used, frame).unwrap_or(pca),
    }
}

/// The jet's least-squares system is refused (and the PCA normal used) when a pivot falls to
/// this share of its largest entry: on airborne scan lines five times denser along track than
/// across, a neighbourhood holds two or three lines, the quadratic across them is barely
/// determined and the fitted slope is wild (simulated strip: 58% of the judged normals more
/// than 45 degrees off with unguarded jets, as few as with PCA with this test). Neighbourhoods
/// of evenly sampled surfaces, thin walls and noisy scans included, stay far above it.
const JET_MIN_PIVOT: f64 = 1e-4;

fn jet_normal(p: Vec3, neighbourhood: &[Vec3], frame: [Vec3; 3]) -> Option<Vec3> {
    if neighbourhood.len() < 6 {
        return None;
    }
    let [e2, e1, e0] = [frame[0], frame[1], frame[2]];
    let local: Vec<Vec3> = neighbourhood
        .iter()
        .map(|q| {
            let d = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
            let proj = |e: Vec3| d[0] * e[0] + d[1] * e[1] + d[2] * e[2];
            [proj(e0), proj(e1), proj(e2)]
        })
        .collect();
    let r = local.iter().map(|d| (d[0] * d[0] + d[1] * d[1]).sqrt()).fold(0.0, f64::max);
    if !(r > 0.0) {
        return None;
    }
    let mut ata = [[0.0; 6]; 6];
    let mut atb = [0.0; 6];
    for d in &local {
        let (x, y, z) = (d[0] / r, d[1] / r, d[2] / r);
        let row = [1.0, x, y, x * x, x * y, y * y];
        for i in 0..6 {
            for j in 0..6 {
                ata[i][j] += row[i] * row[j];
            }
            atb[i] += row[i] * z;
        }
    }
    let a = solve_dense_tol(ata, atb, JET_MIN_PIVOT)?;
    // Back in world coordinates; the scale r cancels in the slope.
    let n = [
        -a[1] * e0[0] - a[2] * e1[0] + e2[0],
        -a[1] * e0[1] - a[2] * e1[1] + e2[1],
        -a[1] * e0[2] - a[2] * e1[2] + e2[2],
    ];
    let n = normalize_or(n, e2);
    n.iter().all(|v| v.is_finite()).then_some(n)
}

/// Neighbourhood size `auto_k` starts from (the default `k`).
pub const BASE_K: usize = 20;
/// ... and the most it picks.
pub const MAX_AUTO_K: usize = 60;
/// Points of the noise estimate (an even stride through the cloud).
const NOISE_SAMPLE: usize = 20_000;
/// Neighbours of the noise estimate: few enough to stay on one sheet of a thin wall.
const NOISE_K: usize = 10;
/// Wanted ratio of the noise (standard deviation off the surface) to the radius of a normal's
/// neighbourhood. The default k = 20 meets it up to a noise of about 0.27 spacings; heavier
/// noise gets more neighbours (bench/accuracy.py: 0.6% noise, 0.968 -> 0.979 outward).
const NOISE_TO_RADIUS: f64 = 0.107;

/// The medians over a sample of the cloud of two shapes of its `NOISE_K`-neighbourhoods: the
/// noise in point spacings (the RMS distance of the neighbours from their best-fit plane, over
/// the spacing implied by their radius, `r / sqrt(NOISE_K / pi)`; scale-free, about 0.02-0.09 on
/// clean scans) and the spread, the middle over the largest
/// eigenvalue of the scatter (about 0.46-0.55 on surfaces sampled evenly, 0.6-0.7 on scanner
/// grids, 0.24-0.35 on airborne scan lines two to five times denser along track than across,
/// where the nearest points lie on one line).
pub fn local_shape(points: &[Vec3], index: &PointIndex) -> (f64, f64) {
    local_shape_at(points.len(), &|i| points[i], index)
}

/// [`local_shape`] with the coordinates of the `n` points `index` was built on given by `at`.
pub fn local_shape_at(n: usize, at: &(dyn Fn(usize) -> Vec3 + Sync), index: &PointIndex) -> (f64, f64) {
    if n < NOISE_K {
        return (0.0, 1.0);
    }
    let stride = n.div_ceil(NOISE_SAMPLE).max(1);
    let (mut noise, mut spread): (Vec<f64>, Vec<f64>) = (0..n)
        .into_par_iter()
        .step_by(stride)
        .map_init(
            || (Vec::with_capacity(NOISE_K), Vec::with_capacity(NOISE_K)),
            |(nbrs, local): &mut (Vec<(f64, u32)>, Vec<Vec3>), i| {
                index.nearest(&at(i), NOISE_K, nbrs);
                local.clear();
                local.extend(nbrs.iter().map(|&(_, j)| at(j as usize)));
                let radius = nbrs.last().map_or(0.0, |nb| nb.0.sqrt());
                let (_, scatter) = centroid_and_scatter(local.iter().copied());
                let (values, _) = sym_eigen3(scatter);
                let spacing = radius / (NOISE_K as f64 / std::f64::consts::PI).sqrt();
                let off_plane = (values[0].max(0.0) / NOISE_K as f64).sqrt();
                let noise = if spacing > 0.0 { off_plane / spacing } else { 0.0 };
                let spread = if values[2] > 0.0 { values[1].max(0.0) / values[2] } else { 1.0 };
                (noise, spread)
            },
        )
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .unzip();
    if noise.is_empty() {
        return (0.0, 1.0);
    }
    let mid = noise.len() / 2;
    let noise = *noise.select_nth_unstable_by(mid, f64::total_cmp).1;
    let spread = *spread.select_nth_unstable_by(mid, f64::total_cmp).1;
    (noise, spread)
}

/// Below this median spread the sampling is anisotropic (scan lines): k grows so that a
/// neighbourhood spans several lines, like `(ISOTROPIC_SPREAD / spread)^2` (simulated strip at
/// five times: judged normals more than 45 degrees off 4.5% at k = 20, 2.3% at 40).
const ANISOTROPIC_SPREAD: f64 = 0.4;
const ISOTROPIC_SPREAD: f64 = 0.45;

/// Small clouds start from fewer neighbours: `n / SMALL_CLOUD_POINTS_PER_K`, at least
/// [`MIN_BASE_K`], at most [`BASE_K`]. At 1k points 20 neighbours are 2% of the cloud and reach
/// across ears, legs and fingers one to three spacings thick (15 meshes, 3 seeds each: 1k
/// clouds 97.8% outward at k = 20, 98.2% at 10; no change from 2k points on).
const SMALL_CLOUD_POINTS_PER_K: usize = 100;
const MIN_BASE_K: usize = 10;

pub fn auto_k(points: &[Vec3], index: &PointIndex) -> usize {
    auto_k_at(points.len(), &|i| points[i], index)
}

/// [`auto_k`] with the coordinates of the `n` points `index` was built on given by `at`.
pub fn auto_k_at(n: usize, at: &(dyn Fn(usize) -> Vec3 + Sync), index: &PointIndex) -> usize {
    let base = (n / SMALL_CLOUD_POINTS_PER_K).clamp(MIN_BASE_K, BASE_K);
    let (noise, spread) = local_shape_at(n, at, index);
    let wanted = std::f64::consts::PI * (noise / NOISE_TO_RADIUS).powi(2);
    let mut k = if wanted.is_finite() { wanted.round() as usize } else { MAX_AUTO_K };
    if spread < ANISOTROPIC_SPREAD {
        let scale = (ISOTROPIC_SPREAD / spread.max(1e-6)).powi(2);
        k = k.max((base as f64 * scale).round().min(MAX_AUTO_K as f64) as usize);
    }
    k.clamp(base, MAX_AUTO_K).min(n.max(3))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::dot;

    fn fibonacci_sphere(n: usize, radius: f64) -> Vec<Vec3> {
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let t = golden * i as f64;
                [radius * r * t.cos(), radius * r * t.sin(), radius * z]
            })
            .collect()
    }

    #[test]
    fn jets_on_a_sphere_are_radial() {
        let pts = fibonacci_sphere(4000, 0.4);
        let index = PointIndex::new(&pts);
        for method in [NormalMethod::Jet, NormalMethod::Pca] {
            let est = estimate_normals(&pts, &index, 20, method).unwrap();
            let worst = pts
                .iter()
                .zip(&est.normals)
                .map(|(p, n)| dot(normalize_or(*p, [0.0; 3]), *n).abs())
                .fold(1.0, f64::min);
            assert!(worst > 0.999, "{method:?}: worst |cos| = {worst}");
        }
        // Jets see the curvature, PCA does not: on a coarse sphere jets are better on average.
        let coarse = fibonacci_sphere(300, 0.4);
        let index = PointIndex::new(&coarse);
        let err = |m| {
            let est = estimate_normals(&coarse, &index, 30, m).unwrap();
            coarse.iter().zip(&est.normals).map(|(p, n)| 1.0 - dot(normalize_or(*p, [0.0; 3]), *n).abs()).sum::<f64>()
        };
        assert!(err(NormalMethod::Jet) < err(NormalMethod::Pca));
    }

    #[test]
    fn auto_k_grows_with_noise_and_ignores_scale() {
        let clean = fibonacci_sphere(6000, 0.4);
        let noisy: Vec<Vec3> = clean
            .iter()
            .enumerate()
            .map(|(i, p)| {
                // Deterministic radial noise of about half a spacing (spacing ~0.0092 here).
                let u = ((i as f64 * 12.9898).sin() * 43758.5453).fract() - 0.5;
                let s = 1.0 + 0.025 * u * 2.0;
                [p[0] * s, p[1] * s, p[2] * s]
            })
            .collect();
        let k_of = |pts: &[Vec3]| auto_k(pts, &PointIndex::new(pts));
        assert_eq!(k_of(&clean), BASE_K);
        let k_noisy = k_of(&noisy);
        assert!(k_noisy > BASE_K && k_noisy <= MAX_AUTO_K, "k = {k_noisy}");
        let scaled: Vec<Vec3> = noisy.iter().map(|p| [p[0] * 1e3 + 5.0, p[1] * 1e3, p[2] * 1e3]).collect();
        assert_eq!(k_of(&scaled), k_noisy);
        assert_eq!(k_of(&clean[..5]), 5.min(BASE_K).max(3));
        // Small clouds start from fewer neighbours (n / 100, at least 10).
        assert_eq!(k_of(&fibonacci_sphere(1000, 0.4)), MIN_BASE_K);
        assert_eq!(k_of(&fibonacci_sphere(1500, 0.4)), 15);
    }

    #[test]
    fn auto_k_grows_on_scan_lines() {
        // Lines 6 spacings apart, points 1 spacing apart along them, slightly jittered.
        let jitter = |i: usize| ((i as f64 * 78.233).sin() * 43758.5453).fract() * 0.2;
        let lines: Vec<Vec3> = (0..8000).map(|i| [(i % 200) as f64 + jitter(i), (i / 200) as f64 * 6.0 + jitter(i + 7), 0.0]).collect();
        let k = auto_k(&lines, &PointIndex::new(&lines));
        assert!(k > BASE_K + 10 && k <= MAX_AUTO_K, "k = {k}, shape {:?}", local_shape(&lines, &PointIndex::new(&lines)));
        let even: Vec<Vec3> = (0..8000).map(|i| [(i % 100) as f64 + jitter(i), (i / 100) as f64 + jitter(i + 7), 0.0]).collect();
        assert_eq!(auto_k(&even, &PointIndex::new(&even)), BASE_K);
    }

    #[test]
    fn plane_normals_are_exact() {
        let pts: Vec<Vec3> = (0..400).map(|i| [(i % 20) as f64 * 0.05, (i / 20) as f64 * 0.05, 0.3]).collect();
        let index = PointIndex::new(&pts);
        let est = estimate_normals(&pts, &index, 16, NormalMethod::Jet).unwrap();
        assert!(est.normals.iter().all(|n| (n[2].abs() - 1.0).abs() < 1e-9));
    }

    #[test]
    fn a_sheet_two_spacings_away_does_not_tilt_the_normals() {
        // Two jittered grids 2 spacings apart: 20 neighbours reach across, 10 do not.
        let mut pts = Vec::new();
        for layer in 0..2 {
            for i in 0..900 {
                let (x, y) = ((i % 30) as f64, (i / 30) as f64);
                let jitter = |s: f64| ((s * 12.9898).sin() * 43758.5453).fract() * 0.3;
                pts.push([x + jitter(i as f64 + 0.1), y + jitter(i as f64 + 0.7), 2.0 * layer as f64]);
            }
        }
        let index = PointIndex::new(&pts);
        let est = estimate_normals(&pts, &index, 20, NormalMethod::Jet).unwrap();
        // Away from the grid's border, where neighbourhoods are lopsided anyway.
        let interior = |p: &Vec3| (4.0..25.0).contains(&p[0]) && (4.0..25.0).contains(&p[1]);
        let inside = pts.iter().filter(|p| interior(p)).count();
        let bad = pts.iter().zip(&est.normals).filter(|(p, n)| interior(p) && n[2].abs() < 0.9).count();
        // One scale alone tilts 26 of these (1.5%).
        assert!(bad * 200 <= inside, "{bad} of {inside} normals tilted by the other sheet");
    }

    #[test]
    fn degenerate_neighbourhoods_give_unit_normals() {
        let line: Vec<Vec3> = (0..50).map(|i| [i as f64, 0.0, 0.0]).collect();
        let mut dup = vec![[0.2; 3]; 40];
        dup.push([0.3, 0.2, 0.2]);
        for pts in [line, dup] {
            let index = PointIndex::new(&pts);
            let est = estimate_normals(&pts, &index, 10, NormalMethod::Jet).unwrap();
            assert!(est.normals.iter().all(|n| ((dot(*n, *n)) - 1.0).abs() < 1e-9));
        }
        assert!(estimate_normals(&[[0.0; 3]], &PointIndex::new(&[[0.0; 3]]), 2, NormalMethod::Jet).is_err());
    }
}

//! Property tests (proptest) of the numeric entry points: small random clouds with
//! duplicates, NaN coordinates, lines, planes, tiny, huge and subnormal scales.
//!
//! Each entry point must return `Ok` with well-formed output (right length, finite, unit
//! normals, a partition, ...) or an `Err`, and never panic. Regression tests for fixed bugs are at the end.

use proptest::prelude::*;
use proptest::test_runner::Config;

use crate::error::{DipoleError, NeverCancel};
use crate::field::{DipoleTree, Dipoles, DirectEvaluator, FieldEvaluator, TreeParams};
use crate::jet::{self, NormalMethod};
use crate::knn::{knn_graph, PointIndex};
use crate::linalg::{dot, Vec3};
use crate::normalize::UnitCube;
use crate::patches::{voxel_patches, PatchParams};
use crate::pipeline::{self, Options};

fn config(cases: u32) -> Config {
    // PROPTEST_CASES=5000 for a longer hunt. No regression files in the source tree: the
    // failing input is printed instead.
    let cases = std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(cases);
    Config { cases, failure_persistence: None, ..Config::default() }
}

// ---------------------------------------------------------------------------------------------
// Clouds

#[derive(Clone, Copy, Debug)]
enum Shape {
    General,
    Planar,
    Collinear,
    /// Every point repeated this many times.
    Repeated(usize),
    /// Half of the points replaced by the first one.
    HalfOnePoint,
    /// All points identical.
    OnePoint,
}

fn shape() -> impl Strategy<Value = Shape> {
    prop_oneof![
        3 => Just(Shape::General),
        1 => Just(Shape::Planar),
        1 => Just(Shape::Collinear),
        1 => (2usize..6).prop_map(Shape::Repeated),
        1 => Just(Shape::HalfOnePoint),
        1 => Just(Shape::OnePoint),
    ]
}

/// Coordinates in [-1, 1]: continuous values, exact zeros and a coarse lattice (ties).
fn coord() -> impl Strategy<Value = f64> {
    prop_oneof![3 => -1.0..1.0f64, 1 => Just(0.0), 1 => (-4i32..=4).prop_map(|i| i as f64 * 0.25)]
}

fn base(max: usize) -> impl Strategy<Value = Vec<Vec3>> {
    prop::collection::vec(prop::array::uniform3(coord()), 0..max)
}

fn apply_shape(mut pts: Vec<Vec3>, shape: Shape) -> Vec<Vec3> {
    match shape {
        Shape::General => {}
        Shape::Planar => pts.iter_mut().for_each(|p| p[2] = 0.0),
        Shape::Collinear => {
            let dir = [0.3, -0.5, 0.8];
            pts.iter_mut().for_each(|p| *p = [p[0] * dir[0], p[0] * dir[1], p[0] * dir[2]]);
        }
        Shape::Repeated(r) => pts = pts.iter().flat_map(|p| std::iter::repeat_n(*p, r)).collect(),
        Shape::HalfOnePoint => {
            let h = pts.len() / 2;
            if let Some(&first) = pts.first() {
                pts[..h].iter_mut().for_each(|p| *p = first);
            }
        }
        Shape::OnePoint => {
            if let Some(&first) = pts.first() {
                pts.iter_mut().for_each(|p| *p = first);
            }
        }
    }
    pts
}

/// Moderate clouds: finite, |coordinates| <= ~1e6, so distances never over- or underflow.
fn finite_cloud(max: usize) -> impl Strategy<Value = Vec<Vec3>> {
    (base(max), shape(), prop::sample::select(vec![1.0, 1e-3, 1e3]), prop::sample::select(vec![0.0, -2.5, 1e3]))
        .prop_map(|(pts, shape, scale, offset)| {
            apply_shape(pts, shape).into_iter().map(|p| p.map(|c| c * scale + offset)).collect()
        })
}

/// Anything: also extreme scales (subnormal to 1e300), far offsets and NaN/inf coordinates.
fn wild_cloud(max: usize) -> impl Strategy<Value = Vec<Vec3>> {
    let scales = vec![1.0, 1e-9, 1e7, 1e-310, 1e300];
    let offsets = vec![0.0, 1e6, -1e9];
    let poison = prop::option::weighted(0.2, (any::<prop::sample::Index>(), 0usize..3, prop::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY])));
    (base(max), shape(), prop::sample::select(scales), prop::sample::select(offsets), poison).prop_map(
        |(pts, shape, scale, offset, poison)| {
            let mut pts: Vec<Vec3> = apply_shape(pts, shape).into_iter().map(|p| p.map(|c| c * scale + offset)).collect();
            if let (Some((at, axis, value)), false) = (poison, pts.is_empty()) {
                let i = at.index(pts.len());
                pts[i][axis] = value;
            }
            pts
        },
    )
}

fn all_finite(pts: &[Vec3]) -> bool {
    pts.iter().flatten().all(|c| c.is_finite())
}

fn assert_unit(normals: &[Vec3]) -> std::result::Result<(), TestCaseError> {
    for (i, n) in normals.iter().enumerate() {
        prop_assert!(n.iter().all(|c| c.is_finite()), "normal {i} is not finite: {n:?}");
        prop_assert!((dot(*n, *n).sqrt() - 1.0).abs() < 1e-9, "normal {i} is not unit: {n:?}");
    }
    Ok(())
}

fn dist2(a: Vec3, b: Vec3) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum()
}

// ---------------------------------------------------------------------------------------------
// The pipeline

proptest! {
    #![proptest_config(config(96))]

    #[test]
    fn orient_is_total(
        pts in wild_cloud(48),
        k in 3usize..12,
        grid in 0usize..4,
        min_size in 1usize..40,
        softening in prop::sample::select(vec![0.0, 1.0, 5.0]),
        diffusion_passes in 0usize..3,
        pca in any::<bool>(),
    ) {
        let opts = Options {
            k,
            method: if pca { NormalMethod::Pca } else { NormalMethod::Jet },
            patch: PatchParams { grid, min_size, ..PatchParams::default() },
            softening,
            diffusion_passes,
            ..Options::default()
        };
        match pipeline::orient(&pts, None, &opts, &NeverCancel) {
            Ok(normals) => {
                prop_assert_eq!(normals.len(), pts.len());
                prop_assert!(pts.len() >= 3);
                prop_assert!(all_finite(&pts), "non-finite input was accepted");
                assert_unit(&normals)?;
            }
            Err(e) => {
                if !all_finite(&pts) {
                    prop_assert!(matches!(e, DipoleError::NonFinite { .. }), "{e:?}");
                }
                prop_assert!(!e.to_string().is_empty());
            }
        }
    }

    #[test]
    fn orient_with_given_normals_only_flips_them(
        pts in finite_cloud(40),
        seed in any::<u64>(),
    ) {
        let mut s = seed | 1;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let given: Vec<Vec3> = pts.iter().map(|_| [next(), next(), next() + 1e-3]).collect();
        let opts = Options { patch: PatchParams { min_size: 5, ..PatchParams::default() }, ..Options::default() };
        if let Ok(normals) = pipeline::orient(&pts, Some(&given), &opts, &NeverCancel) {
            assert_unit(&normals)?;
            for (n, g) in normals.iter().zip(&given) {
                let c = dot(*n, *g) / dot(*g, *g).sqrt();
                prop_assert!((c.abs() - 1.0).abs() < 1e-9, "{n:?} is not +-{g:?}");
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The stages

proptest! {
    #![proptest_config(config(128))]

    #[test]
    fn jet_normals_are_unit_or_refused(
        pts in wild_cloud(60),
        k in 0usize..16,
        pca in any::<bool>(),
    ) {
        prop_assume!(!pts.is_empty());
        let method = if pca { NormalMethod::Pca } else { NormalMethod::Jet };
        let index = PointIndex::new(&pts);
        match jet::estimate_normals(&pts, &index, k, method) {
            Ok(est) => {
                prop_assert!(k >= 3);
                prop_assert_eq!(est.normals.len(), pts.len());
                if all_finite(&pts) {
                    assert_unit(&est.normals)?;
                }
            }
            Err(e) => prop_assert!(k < 3, "{e:?}"),
        }
    }

    #[test]
    fn knn_graph_rows_are_the_nearest_points(
        pts in finite_cloud(80),
        k in 1usize..20,
    ) {
        prop_assume!(!pts.is_empty());
        let n = pts.len();
        let index = PointIndex::new(&pts);
        let (kk, graph) = knn_graph(&pts, &index, k);
        prop_assert_eq!(kk, k.min(n));
        prop_assert_eq!(graph.len(), n * kk);
        for (i, row) in graph.chunks(kk).enumerate() {
            prop_assert_eq!(row[0] as usize, i);
            let mut seen = row.to_vec();
            seen.sort_unstable();
            seen.dedup();
            prop_assert_eq!(seen.len(), kk, "row {} repeats an index: {:?}", i, row);
            // The other entries are k - 1 nearest other points (as distances: ties may pick
            // either point).
            let mut got: Vec<f64> = row[1..].iter().map(|&j| dist2(pts[i], pts[j as usize])).collect();
            let mut all: Vec<f64> = (0..n).filter(|&j| j != i).map(|j| dist2(pts[i], pts[j])).collect();
            got.sort_by(f64::total_cmp);
            all.sort_by(f64::total_cmp);
            prop_assert_eq!(&got[..], &all[..kk - 1], "row {}", i);
        }
    }

    #[test]
    fn knn_graph_survives_non_finite_points(pts in wild_cloud(40), k in 1usize..10) {
        prop_assume!(!pts.is_empty());
        let index = PointIndex::new(&pts);
        let (kk, graph) = knn_graph(&pts, &index, k);
        prop_assert_eq!(graph.len(), pts.len() * kk);
        prop_assert!(graph.iter().all(|&j| (j as usize) < pts.len()));
        prop_assert!(graph.chunks(kk).enumerate().all(|(i, row)| row[0] as usize == i));
    }

    #[test]
    fn unit_cube_fit_maps_into_the_cube(pts in wild_cloud(60)) {
        match UnitCube::fit(&pts) {
            Ok(cube) => {
                prop_assert!(all_finite(&pts));
                prop_assert!(cube.extent.is_finite() && cube.extent > 0.0);
                prop_assert!(cube.centre.iter().all(|c| c.is_finite()));
                let unit = cube.apply(&pts);
                // The centre is rounded to the coordinates' precision: allow that much slack.
                let big = pts.iter().flatten().fold(0.0f64, |m, c| m.max(c.abs()));
                let slack = 1e-9 + 4.0 * f64::EPSILON * big / cube.extent;
                let mut lo = [f64::INFINITY; 3];
                let mut hi = [f64::NEG_INFINITY; 3];
                for p in &unit {
                    for a in 0..3 {
                        prop_assert!(p[a].is_finite() && p[a].abs() <= 0.5 + slack, "{p:?} outside the unit cube");
                        lo[a] = lo[a].min(p[a]);
                        hi[a] = hi[a].max(p[a]);
                    }
                }
                let span = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
                prop_assert!((span - 1.0).abs() < 1e-6 + 2.0 * slack, "longest side {span}");
            }
            Err(DipoleError::NonFinite { count, first }) => {
                prop_assert!(count > 0 && !pts[first].iter().all(|c| c.is_finite()));
                prop_assert!(pts[..first].iter().flatten().all(|c| c.is_finite()));
            }
            Err(DipoleError::Degenerate(_)) => {
                prop_assert!(all_finite(&pts));
                // Only an empty cloud or one without a resolvable extent is degenerate.
                let big = pts.iter().flatten().fold(0.0f64, |m, c| m.max(c.abs()));
                let spread = pts.iter().map(|p| dist2(*p, pts[0]).sqrt()).fold(0.0, f64::max);
                prop_assert!(pts.is_empty() || spread <= 1e-9 * big.max(1e-300), "spread {spread:e}, size {big:e}");
            }
            Err(e) => prop_assert!(matches!(e, DipoleError::InvalidArgument(_)), "{e:?}"),
        }
    }

    #[test]
    fn voxel_patches_partition_the_cloud(
        pts in finite_cloud(120),
        k in 3usize..12,
        grid in 0usize..6,
        min_size in 0usize..50,
        target_size in 1usize..100,
    ) {
        let Ok(cube) = UnitCube::fit(&pts) else { return Ok(()) };
        let unit = cube.apply(&pts);
        let n = unit.len();
        let index = PointIndex::new(&unit);
        let (k, knn) = knn_graph(&unit, &index, k);
        let normals = jet::normals_from_graph(&unit, k, &knn, NormalMethod::Jet);
        #[allow(clippy::needless_update)]
        let params = PatchParams { grid, min_size, target_size, ..PatchParams::default() };
        let patches = match voxel_patches(&unit, &normals, k, &knn, params) {
            Ok(p) => p,
            Err(e) => {
                prop_assert_eq!(min_size, 0, "{:?}", e);
                return Ok(());
            }
        };
        prop_assert_eq!(patches.labels.len(), n);
        prop_assert_eq!(patches.members.len(), n);
        prop_assert_eq!(patches.offsets.len(), patches.len() + 1);
        prop_assert_eq!(patches.offsets[0], 0);
        prop_assert_eq!(*patches.offsets.last().unwrap(), n);
        prop_assert!(patches.offsets.windows(2).all(|w| w[0] < w[1]), "an empty patch");
        let mut seen = vec![0u8; n];
        for p in 0..patches.len() {
            for &i in patches.members(p) {
                seen[i as usize] += 1;
                prop_assert_eq!(patches.labels[i as usize] as usize, p);
            }
            // A patch under the minimum size has no kNN edge to another patch left, except
            // edges across the faces of a thin wall, which never merge patches.
            if patches.members(p).len() < min_size {
                for &i in patches.members(p) {
                    let i = i as usize;
                    let row = &knn[i * k + 1..(i + 1) * k];
                    prop_assert!(
                        row.iter().all(|&j| patches.labels[j as usize] as usize == p
                            || crate::linalg::crosses_sheet(unit[i], normals[i], unit[j as usize], normals[j as usize])),
                        "small patch {p} has outside edges"
                    );
                }
            }
            let a = patches.axis[p];
            prop_assert!((dot(a, a).sqrt() - 1.0).abs() < 1e-9);
            prop_assert!(patches.radius[p].is_finite() && patches.flatness[p].is_finite());
        }
        prop_assert!(seen.iter().all(|&s| s == 1), "a point is in no patch or in two");
        // Ids in order of first appearance.
        let mut next = 0u32;
        for &l in &patches.labels {
            prop_assert!(l <= next);
            if l == next {
                next += 1;
            }
        }
        prop_assert_eq!(next as usize, patches.len());
    }
}

// ---------------------------------------------------------------------------------------------
// Field evaluation

/// Sources and queries on a 1/8 lattice in [-1, 1]^3: any two points coincide exactly or are
/// at least 1/8 apart, so the exact kernel is finite everywhere.
fn lattice_points(max: usize) -> impl Strategy<Value = Vec<Vec3>> {
    prop::collection::vec(prop::array::uniform3((-8i32..=8).prop_map(|i| i as f64 / 8.0)), 0..max)
}

fn unit_or_zero_normals(max: usize) -> impl Strategy<Value = Vec<Vec3>> {
    prop::collection::vec(prop::array::uniform3(-1.0..1.0f64), max..=max)
}

proptest! {
    #![proptest_config(config(128))]

    #[test]
    fn direct_evaluator_is_finite_and_linear(
        pts in lattice_points(40),
        queries in lattice_points(20),
        softening in prop::sample::select(vec![0.0, 1e-3, 0.5]),
        seed in any::<u64>(),
    ) {
        let n = pts.len();
        let normals: Vec<Vec3> = (0..n).map(|i| {
            let t = (seed.wrapping_add(i as u64 * 0x9E37_79B9)) as f64;
            [t.sin(), t.cos(), (t * 0.7).sin()]
        }).collect();
        let weights: Vec<f64> = (0..n).map(|i| 0.01 + (i % 7) as f64 * 0.1).collect();
        let double: Vec<f64> = weights.iter().map(|w| 2.0 * w).collect();
        let one = DirectEvaluator::new(Dipoles::new(&pts, &normals, &weights), softening);
        let two = DirectEvaluator::new(Dipoles::new(&pts, &normals, &double), softening);
        let (u, e) = (one.potential(&queries), one.field(&queries));
        prop_assert_eq!(u.len(), queries.len());
        prop_assert_eq!(e.len(), queries.len());
        prop_assert!(u.iter().all(|v| v.is_finite()), "{u:?}");
        prop_assert!(e.iter().flatten().all(|v| v.is_finite()), "{e:?}");
        // Doubling every weight doubles the sums exactly (scaling by 2 is exact).
        let (u2, e2) = (two.potential(&queries), two.field(&queries));
        for (a, b) in u.iter().zip(&u2) {
            prop_assert_eq!(2.0 * a, *b);
        }
        for (a, b) in e.iter().zip(&e2) {
            prop_assert_eq!([2.0 * a[0], 2.0 * a[1], 2.0 * a[2]], *b);
        }
        if n == 0 {
            prop_assert!(u.iter().all(|&v| v == 0.0) && e.iter().flatten().all(|&v| v == 0.0));
        }
    }

    #[test]
    fn tree_is_finite_and_close_to_direct(
        pts in lattice_points(60),
        normals in unit_or_zero_normals(60),
        queries in lattice_points(15),
        theta in 0.0..0.95f64,
        softening in prop::sample::select(vec![0.0, 0.05]),
    ) {
        let n = pts.len();
        let normals = &normals[..n];
        let weights = vec![0.02; n];
        let sources = Dipoles::new(&pts, normals, &weights);
        let tree = DipoleTree::new(sources, TreeParams { theta, softening, ..TreeParams::default() });
        let direct = DirectEvaluator::new(sources, softening);
        let (u, e) = (tree.potential(&queries), tree.field(&queries));
        prop_assert!(u.iter().all(|v| v.is_finite()) && e.iter().flatten().all(|v| v.is_finite()));
        let exact = direct.potential(&queries);
        // Loose: the bound of the whole sum, |u| <= sum w |n| / (4 pi d^2) with d >= 1/8 or a
        // coincident (skipped) source.
        let bound = weights.iter().sum::<f64>() * 3f64.sqrt() * 64.0 / (4.0 * std::f64::consts::PI) + 1e-300;
        for (a, b) in u.iter().zip(&exact) {
            prop_assert!((a - b).abs() <= 0.05 * bound, "tree {a} vs direct {b}");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Regressions of fixed bugs, and known bugs outside the files this suite may change

/// Fixed: coordinates ~1e-310 gave `1 / extent = inf`, NaN unit-cube coordinates and a kNN
/// panic ("index out of bounds: the len is 0 but the index is 0").
#[test]
fn subnormal_cloud_orients() {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let pts: Vec<Vec3> = (0..300)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / 300.0;
            let r = (1.0 - z * z).sqrt();
            let t = golden * i as f64;
            [1e-310 * r * t.cos(), 1e-310 * r * t.sin(), 1e-310 * z]
        })
        .collect();
    let normals = pipeline::orient(&pts, None, &Options::default(), &NeverCancel).unwrap();
    assert_eq!(normals.len(), pts.len());
    assert!(normals.iter().all(|n| (dot(*n, *n) - 1.0).abs() < 1e-9));
}

/// Regression (field/kernel.rs): a query 1e-110 from a source, with no softening, once got
/// `s * s.sqrt()` = 0 (underflow) and `1 / s` = inf, so -inf / NaN. Such a source now counts
/// as coincident (`kernel::COINCIDENT`) and contributes nothing.
#[test]
fn kernel_is_finite_for_near_coincident_queries() {
    let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
    let normals = [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
    let weights = [1.0, 1.0];
    let direct = DirectEvaluator::new(Dipoles::new(&pts, &normals, &weights), 0.0);
    let q = [[1e-110, 0.0, 0.0], [0.0, 1e-110, 0.0]];
    let u = direct.potential(&q);
    let e = direct.field(&q);
    assert!(u.iter().all(|v| v.is_finite()), "{u:?}");
    assert!(e.iter().flatten().all(|v| v.is_finite()), "{e:?}");
}

/// Regression (field/tree.rs `apply_field` / `apply_potential`): far from the sources (here
/// 1e120) the octupole term once computed `inf * 0`; an expansion whose `a^(3/2)` underflows
/// now contributes 0.
#[test]
fn tree_is_finite_far_away() {
    let pts: Vec<Vec3> = (0..200).map(|i| [(i % 7) as f64 * 0.1, (i % 11) as f64 * 0.1, (i % 13) as f64 * 0.1]).collect();
    let normals: Vec<Vec3> = (0..200).map(|i| [1.0, (i % 3) as f64, 0.5]).collect();
    let weights = vec![0.01; 200];
    let tree = DipoleTree::new(Dipoles::new(&pts, &normals, &weights), TreeParams { theta: 0.5, ..TreeParams::default() });
    let q = [[1e120, 0.0, 0.0]];
    assert!(tree.potential(&q)[0].is_finite());
    assert!(tree.field(&q)[0].iter().all(|v| v.is_finite()));
}

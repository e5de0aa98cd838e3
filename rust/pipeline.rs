//! The stages glued together: normalise, kNN, normals, patches, a coherent start,
//! propagation. The Python layer calls the stages one by one so that the network can replace
//! the coherent start; [`orient`] runs the whole network-free pipeline.

use rayon::prelude::*;

use crate::coherence;
use crate::error::{Cancel, DipoleError, Result};
use crate::field::{DipoleTree, Dipoles, DirectEvaluator, FieldEvaluator, TreeParams};
use crate::jet::{self, NormalMethod};
use crate::knn::{knn_graph, PointIndex};
use crate::linalg::{dot, Vec3};
use crate::normalize::{check_finite, UnitCube};
use crate::patches::{voxel_patches, PatchParams, Patches};
use crate::propagate::{self, MakeEvaluator, Propagated, PropagationParams};

/// `Options::k` that asks [`prepare`] to pick k from the cloud ([`jet::auto_k`]) on the
/// kd-tree it builds anyway.
pub const AUTO_K: usize = 0;

#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Neighbours for normals, patch connectivity and areas; [`AUTO_K`] picks them.
    pub k: usize,
    pub method: NormalMethod,
    pub patch: PatchParams,
    /// Dipole softening in units of the mean point spacing.
    pub softening: f64,
    pub diffusion_passes: usize,
    pub near_factor: f64,
    /// Neighbours [`prepare`] searches when more than `k` (0: `k`): the graph keeps the first
    /// `k` of each row and [`Prepared::searched`] the whole rows, for later stages that need
    /// more (one search instead of two).
    pub search_k: usize,
    /// Where the graph's `k` (given or picked) is above `noisy_k`, [`prepare`] searches
    /// `noisy_search_k` neighbours instead of `search_k` (0: never): auto_k grows with noise,
    /// and noisy clouds' later stages need wider rows.
    pub noisy_k: usize,
    pub noisy_search_k: usize,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            k: 20,
            method: NormalMethod::Jet,
            patch: PatchParams::default(),
            softening: 1.0,
            diffusion_passes: crate::propagate::DIFFUSION_PASSES,
            near_factor: 2.0,
            search_k: 0,
            noisy_k: 0,
            noisy_search_k: 0,
        }
    }
}

impl Options {
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(DipoleError::InvalidArgument(m));
        if self.k != AUTO_K && self.k < 3 {
            return bad(format!("k must be at least 3, got {}", self.k));
        }
        if self.patch.min_size == 0 {
            return bad("min_patch_size must be at least 1".into());
        }
        if !(self.softening >= 0.0 && self.softening.is_finite()) {
            return bad(format!("softening must be a finite number >= 0, got {}", self.softening));
        }
        if !(self.near_factor >= 0.0 && self.near_factor.is_finite()) {
            return bad(format!("near_factor must be a finite number >= 0, got {}", self.near_factor));
        }
        Ok(())
    }
}

/// Everything the coherent start and the propagation need, in unit-cube coordinates.
pub struct Prepared {
    pub cube: UnitCube,
    pub points: Vec<Vec3>,
    /// Unoriented normals flipped by the reference rule (see `coherence`).
    pub normals: Vec<Vec3>,
    /// Per-point area `pi r_k^2 / k`, `r_k` the distance to the k-th neighbour.
    pub areas: Vec<f64>,
    /// Mean point spacing, `sqrt(mean area)`.
    pub spacing: f64,
    pub k: usize,
    pub knn: Vec<u32>,
    pub patches: Patches,
    /// The wider search of [`Options::search_k`], `(columns, rows)`, when it was wider than `k`.
    pub searched: Option<(usize, Vec<u32>)>,
}

/// Unit normals from user input: finite and non-zero, or an error naming the first bad one.
pub fn unit_normals(normals: &[Vec3]) -> Result<Vec<Vec3>> {
    check_finite(normals).map_err(|e| match e {
        DipoleError::NonFinite { count, first } => DipoleError::InvalidArgument(format!(
            "{count} normal(s) have non-finite components; the first is index {first}"
        )),
        other => other,
    })?;
    if let Some(i) = normals.iter().position(|n| !(dot(*n, *n) > 1e-300)) {
        return Err(DipoleError::InvalidArgument(format!("normal {i} has zero length")));
    }
    Ok(normals.par_iter().map(|n| crate::linalg::scale(*n, 1.0 / dot(*n, *n).sqrt())).collect())
}

pub fn prepare(points: &[Vec3], normals: Option<&[Vec3]>, opts: &Options, cancel: &dyn Cancel) -> Result<Prepared> {
    opts.validate()?;
    if let Some(n) = normals {
        if n.len() != points.len() {
            return Err(DipoleError::InvalidArgument(format!(
                "normals has {} rows but points has {}",
                n.len(),
                points.len()
            )));
        }
    }
    let cube = UnitCube::fit(points)?;
    if points.len() < 3 {
        return Err(DipoleError::Degenerate(format!("at least 3 points are needed, got {}", points.len())));
    }
    let unit = cube.apply(points);
    cancel.check()?;
    let index = PointIndex::new(&unit);
    let wanted = if opts.k == AUTO_K { jet::auto_k(&unit, &index) } else { opts.k };
    let search_k = if opts.noisy_search_k > 0 && wanted > opts.noisy_k { opts.noisy_search_k } else { opts.search_k };
    let (width, rows) = knn_graph(&unit, &index, wanted.max(search_k));
    drop(index);
    // The graph is the nearest `wanted` of each row (rows are sorted, the point itself first).
    let k = wanted.min(width);
    let (knn, searched) = if width > k {
        let knn = rows.chunks(width).flat_map(|row| row[..k].iter().copied()).collect();
        (knn, Some((width, rows)))
    } else {
        (rows, None)
    };
    cancel.check()?;
    let raw_normals = match normals {
        Some(n) => unit_normals(n)?,
        None => jet::normals_from_graph(&unit, k, &knn, opts.method),
    };
    cancel.check()?;
    let areas = point_areas(&unit, k, &knn);
    let spacing = (areas.iter().sum::<f64>() / areas.len() as f64).sqrt();
    let (patches, reference) = patches_and_reference(&unit, &raw_normals, k, &knn, opts.patch)?;
    Ok(Prepared { cube, points: unit, normals: reference, areas, spacing, k, knn, patches, searched })
}

/// The voxel patches of unoriented `raw_normals` on the graph, and the normals each patch's
/// reference rule orients (what [`prepare`] and [`with_normals`] do once the normals exist).
fn patches_and_reference(unit: &[Vec3], raw_normals: &[Vec3], k: usize, knn: &[u32], patch: PatchParams) -> Result<(Patches, Vec<Vec3>)> {
    let patches = voxel_patches(unit, raw_normals, k, knn, patch)?;
    let reference = coherence::orient_from_reference(unit, raw_normals, &patches);
    Ok((patches, reference))
}

/// [`prepare`] again with other (given) normals on the same points: the kNN graph, areas and
/// spacing of `prep` serve as they are (they depend on the points alone); the patches and the
/// reference orientation are redone. The wider search's rows stay with `prep`.
pub fn with_normals(prep: &Prepared, normals: &[Vec3], patch: PatchParams) -> Result<Prepared> {
    if normals.len() != prep.points.len() {
        return Err(DipoleError::InvalidArgument(format!(
            "normals has {} rows but the cloud has {} points",
            normals.len(),
            prep.points.len()
        )));
    }
    // The unit cube is a translation and one scale: directions carry over unchanged.
    let raw_normals = unit_normals(normals)?;
    let (patches, reference) = patches_and_reference(&prep.points, &raw_normals, prep.k, &prep.knn, patch)?;
    Ok(Prepared {
        cube: prep.cube,
        points: prep.points.clone(),
        normals: reference,
        areas: prep.areas.clone(),
        spacing: prep.spacing,
        k: prep.k,
        knn: prep.knn.clone(),
        patches,
        searched: None,
    })
}

/// Areas bigger than this many times the median are capped: an isolated outlier would
/// otherwise outweigh the whole surface (a tenfold density change is a tenfold area change).
const AREA_CAP: f64 = 100.0;

/// Per-point areas `pi r_k^2 / k` (`r_k`: distance to the k-th neighbour in `knn`), capped at
/// `AREA_CAP` times the median.
pub fn point_areas(points: &[Vec3], k: usize, knn: &[u32]) -> Vec<f64> {
    let mut areas: Vec<f64> = knn
        .par_chunks(k)
        .zip(points)
        .map(|(row, p)| {
            let far = points[*row.last().expect("k >= 1") as usize];
            let d = crate::linalg::sub(far, *p);
            std::f64::consts::PI * dot(d, d) / k as f64
        })
        .collect();
    if areas.is_empty() {
        return areas;
    }
    let mut sorted = areas.clone();
    let mid = sorted.len() / 2;
    let median = *sorted.select_nth_unstable_by(mid, f64::total_cmp).1;
    let cap = AREA_CAP * median;
    if cap > 0.0 {
        areas.par_iter_mut().for_each(|a| *a = a.min(cap));
    }
    areas
}

/// The direct evaluator below this many sources, the tree above.
pub const DIRECT_LIMIT: usize = 4096;

/// Evaluators for propagation: exact sums for small clouds, the Barnes-Hut tree (opening angle
/// [`propagate::PROPAGATION_THETA`]) above [`DIRECT_LIMIT`] sources.
pub fn default_evaluator(softening: f64) -> impl Fn(Dipoles<'_>) -> Box<dyn FieldEvaluator + '_> + Sync {
    move |sources| {
        if sources.len() <= DIRECT_LIMIT {
            Box::new(DirectEvaluator::new(sources, softening))
        } else {
            Box::new(DipoleTree::new(sources, TreeParams { theta: propagate::PROPAGATION_THETA, softening, ..TreeParams::default() }))
        }
    }
}

pub fn propagate_prepared(
    prep: &Prepared,
    normals: &[Vec3],
    confidence: Option<&[f64]>,
    opts: &Options,
    cancel: &dyn Cancel,
) -> Result<Propagated> {
    let softening = opts.softening * prep.spacing;
    let params = PropagationParams {
        softening,
        near_factor: opts.near_factor,
        diffusion_passes: opts.diffusion_passes,
        ..PropagationParams::default()
    };
    let make = default_evaluator(softening);
    let make: &MakeEvaluator<'_> = &make;
    propagate::propagate(&prep.points, normals, &prep.areas, confidence, None, &prep.patches, (prep.k, &prep.knn), params, make, cancel)
}

/// The network-free pipeline end to end: unit normals in input order, pointing outward.
pub fn orient(points: &[Vec3], normals: Option<&[Vec3]>, opts: &Options, cancel: &dyn Cancel) -> Result<Vec<Vec3>> {
    let prep = prepare(points, normals, opts, cancel)?;
    let coherent = coherence::coherent_by_mst(&prep.points, &prep.normals, &prep.patches, prep.k, &prep.knn);
    cancel.check()?;
    Ok(propagate_prepared(&prep, &coherent, None, opts, cancel)?.normals)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::NeverCancel;

    #[test]
    fn with_normals_is_prepare_with_those_normals_without_the_search() {
        let mut s = 3u64;
        let mut next = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let points: Vec<Vec3> = (0..900)
            .map(|_| {
                let (z, t) = (2.0 * next() - 1.0, 6.283 * next());
                let r = (1.0 - z * z).sqrt();
                [r * t.cos(), r * t.sin(), z]
            })
            .collect();
        let normals: Vec<Vec3> = (0..900).map(|_| [next() - 0.5, next() - 0.5, next() - 0.5]).collect();
        let opts = Options { k: 12, ..Options::default() };
        let first = prepare(&points, None, &opts, &NeverCancel).unwrap();
        let direct = prepare(&points, Some(&normals), &opts, &NeverCancel).unwrap();
        let again = with_normals(&first, &normals, opts.patch).unwrap();
        assert_eq!(again.knn, direct.knn);
        assert_eq!(again.areas, direct.areas);
        assert_eq!(again.normals, direct.normals);
        assert_eq!(again.patches.labels, direct.patches.labels);
        assert_eq!(again.patches.planar, direct.patches.planar);
        assert!(with_normals(&first, &normals[1..], opts.patch).is_err());
        // A wider search leaves the graph as it was and keeps the whole rows.
        let wide = prepare(&points, None, &Options { search_k: 31, ..opts }, &NeverCancel).unwrap();
        assert_eq!((wide.k, &wide.knn, &wide.normals), (first.k, &first.knn, &first.normals));
        let (width, rows) = wide.searched.as_ref().unwrap();
        assert_eq!(*width, 31);
        let (_, direct) = knn_graph(&first.points, &PointIndex::new(&first.points), 31);
        assert_eq!(rows, &direct);
        assert!(prepare(&points, None, &Options { search_k: 5, ..opts }, &NeverCancel).unwrap().searched.is_none());
        // A graph's k above `noisy_k` searches `noisy_search_k` instead of `search_k`.
        let noisy = Options { search_k: 20, noisy_k: 11, noisy_search_k: 31, ..opts };
        assert_eq!(prepare(&points, None, &noisy, &NeverCancel).unwrap().searched.unwrap(), (31, direct.clone()));
        let clean = Options { noisy_k: 12, ..noisy };
        assert_eq!(prepare(&points, None, &clean, &NeverCancel).unwrap().searched.unwrap().0, 20);
        let zero = vec![[0.0; 3]; 900];
        assert!(with_normals(&first, &zero, opts.patch).is_err());
    }
}

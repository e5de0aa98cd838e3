//! Voxel patches: the cloud (in the unit cube) is cut by a cubical grid, each cell's points are
//! split into their kNN-connected pieces, and pieces under a minimum size are merged into the
//! neighbouring patch they share the most kNN edges with. Every point lands in exactly one
//! patch; nothing is dropped.

use rayon::prelude::*;

use crate::error::{DipoleError, Result};
use crate::linalg::{centroid_and_scatter, crosses_sheet, dot, normalize_or, sym_eigen3, Vec3};

/// A patch is planar when at most this share of its normals is more than 60 degrees off the
/// patch's PCA normal: it is then a height field over its plane, coherent by the plane normal.
const PLANAR_OUTLIER_SHARE: f64 = 0.02;
const PLANAR_MIN_COS: f64 = 0.5;

#[derive(Clone, Copy, Debug)]
pub struct PatchParams {
    /// Cells along each axis of the unit cube; 0 picks one for about `target_size` points a
    /// cell.
    pub grid: usize,
    /// Patches smaller than this are merged into a neighbour.
    pub min_size: usize,
    /// Mean cell population the automatic grid aims for.
    pub target_size: usize,
}

impl Default for PatchParams {
    /// The paper's scale: about 200 points a cell, at least 100 a patch.
    fn default() -> Self {
        Self { grid: 0, min_size: 100, target_size: 200 }
    }
}

/// Patches in CSR form plus per-patch PCA statistics.
#[derive(Clone, Debug)]
pub struct Patches {
    /// Patch id of each point.
    pub labels: Vec<u32>,
    /// Point indices grouped by patch: patch `p` is `members[offsets[p]..offsets[p + 1]]`.
    pub members: Vec<u32>,
    pub offsets: Vec<usize>,
    pub centroid: Vec<Vec3>,
    /// Unit PCA normal (smallest-eigenvalue axis) of each patch.
    pub axis: Vec<Vec3>,
    /// Largest distance of a member from the centroid.
    pub radius: Vec<f64>,
    /// Share of the normals' spread off the patch plane: `mean(1 - |n . axis|)`; 0 is flat.
    pub flatness: Vec<f64>,
    pub planar: Vec<bool>,
}

impl Patches {
    pub fn len(&self) -> usize {
        self.centroid.len()
    }

    pub fn is_empty(&self) -> bool {
        self.centroid.is_empty()
    }

    pub fn members(&self, patch: usize) -> &[u32] {
        &self.members[self.offsets[patch]..self.offsets[patch + 1]]
    }

    /// Rebuilds patches and their statistics from per-point labels (any ids below `n`).
    /// Ids are compacted in order of first appearance.
    pub fn from_labels(points: &[Vec3], normals: &[Vec3], labels: &[i64]) -> Result<Self> {
        if labels.len() != points.len() || normals.len() != points.len() {
            return Err(DipoleError::InvalidArgument(format!(
                "labels ({}), points ({}) and normals ({}) must have the same length",
                labels.len(),
                points.len(),
                normals.len()
            )));
        }
        let mut remap = std::collections::HashMap::new();
        let mut compact = Vec::with_capacity(labels.len());
        for (i, &l) in labels.iter().enumerate() {
            if l < 0 {
                return Err(DipoleError::InvalidArgument(format!("patch label {l} at index {i} is negative")));
            }
            let next = remap.len() as u32;
            compact.push(*remap.entry(l).or_insert(next));
        }
        Ok(Self::with_stats(points, normals, compact))
    }

    fn with_stats(points: &[Vec3], normals: &[Vec3], labels: Vec<u32>) -> Self {
        let count = labels.iter().map(|&l| l as usize + 1).max().unwrap_or(0);
        let mut offsets = vec![0usize; count + 1];
        for &l in &labels {
            offsets[l as usize + 1] += 1;
        }
        for p in 0..count {
            offsets[p + 1] += offsets[p];
        }
        let mut cursor = offsets.clone();
        let mut members = vec![0u32; labels.len()];
        for (i, &l) in labels.iter().enumerate() {
            members[cursor[l as usize]] = i as u32;
            cursor[l as usize] += 1;
        }
        let stats: Vec<(Vec3, Vec3, f64, f64, bool)> = (0..count)
            .into_par_iter()
            .map(|p| {
                let idx = &members[offsets[p]..offsets[p + 1]];
                let (c, scatter) = centroid_and_scatter(idx.iter().map(|&i| points[i as usize]));
                let (_, frame) = sym_eigen3(scatter);
                let axis = normalize_or(frame[0], [0.0, 0.0, 1.0]);
                let radius = idx
                    .iter()
                    .map(|&i| {
                        let d = crate::linalg::sub(points[i as usize], c);
                        dot(d, d)
                    })
                    .fold(0.0, f64::max)
                    .sqrt();
                let cosines = idx.iter().map(|&i| dot(normals[i as usize], axis).abs());
                let flatness = cosines.clone().map(|c| 1.0 - c).sum::<f64>() / idx.len().max(1) as f64;
                let off_plane = cosines.filter(|&c| c < PLANAR_MIN_COS).count();
                let planar = (off_plane as f64) <= PLANAR_OUTLIER_SHARE * idx.len() as f64;
                (c, axis, radius, flatness, planar)
            })
            .collect();
        let mut s = Self {
            labels,
            members,
            offsets,
            centroid: Vec::with_capacity(count),
            axis: Vec::with_capacity(count),
            radius: Vec::with_capacity(count),
            flatness: Vec::with_capacity(count),
            planar: Vec::with_capacity(count),
        };
        for (c, a, r, f, pl) in stats {
            s.centroid.push(c);
            s.axis.push(a);
            s.radius.push(r);
            s.flatness.push(f);
            s.planar.push(pl);
        }
        s
    }

    /// The patch propagation starts from: the flattest planar patch, counting size as a
    /// tie-breaker (bigger is steadier); the flattest patch of all when none is planar.
    pub fn flattest(&self) -> usize {
        let any_planar = self.planar.iter().any(|&p| p);
        (0..self.len())
            .filter(|&p| !any_planar || self.planar[p])
            .min_by(|&a, &b| {
                self.flatness[a]
                    .total_cmp(&self.flatness[b])
                    .then((self.offsets[b + 1] - self.offsets[b]).cmp(&(self.offsets[a + 1] - self.offsets[a])))
                    .then(a.cmp(&b))
            })
            .unwrap_or(0)
    }
}

/// Disjoint sets of the nodes `0..n`, with path halving; a join keeps the smaller root.
pub(crate) struct UnionFind {
    parent: Vec<u32>,
}

impl UnionFind {
    pub(crate) fn new(n: usize) -> Self {
        Self { parent: (0..n as u32).collect() }
    }
    pub(crate) fn find(&mut self, mut i: u32) -> u32 {
        while self.parent[i as usize] != i {
            let grand = self.parent[self.parent[i as usize] as usize];
            self.parent[i as usize] = grand;
            i = grand;
        }
        i
    }
    /// Joins the sets; the smaller root index becomes the root (deterministic).
    pub(crate) fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent[hi as usize] = lo;
        }
    }
}

/// Labels 0.. for a root id per node (each below `count`), numbered in the order the roots
/// first appear. Where each root is its set's smallest node, that is by smallest node.
pub(crate) fn number_in_order(roots: impl IntoIterator<Item = u32>, count: usize) -> Vec<i64> {
    let mut label = vec![-1i64; count];
    let mut next = 0i64;
    roots
        .into_iter()
        .map(|root| {
            let slot = &mut label[root as usize];
            if *slot < 0 {
                *slot = next;
                next += 1;
            }
            *slot
        })
        .collect()
}

/// Labels 0.. of the connected components of the graph on `n` nodes with edges
/// `first[e] - second[e]`, numbered in order of their smallest node (deterministic).
pub fn connected_components(n: usize, first: &[i64], second: &[i64]) -> Result<Vec<i64>> {
    if first.len() != second.len() {
        return Err(DipoleError::InvalidArgument(format!(
            "first has {} edges but second has {}",
            first.len(),
            second.len()
        )));
    }
    if n > u32::MAX as usize {
        return Err(DipoleError::InvalidArgument(format!("{n} nodes is more than {}", u32::MAX)));
    }
    let mut uf = UnionFind::new(n);
    for (&a, &b) in first.iter().zip(second) {
        if a < 0 || b < 0 || a as usize >= n || b as usize >= n {
            return Err(DipoleError::InvalidArgument(format!("edge ({a}, {b}) is outside 0..{n}")));
        }
        uf.union(a as u32, b as u32);
    }
    // Roots are each component's smallest node.
    Ok(number_in_order((0..n as u32).map(|i| uf.find(i)), n))
}

fn cell_of(p: Vec3, grid: usize) -> [u32; 3] {
    let g = grid as f64;
    p.map(|c| ((c + 0.5) * g).floor().clamp(0.0, g - 1.0) as u32)
}

fn occupied_cells(points: &[Vec3], grid: usize) -> usize {
    let mut cells: Vec<[u32; 3]> = points.iter().map(|p| cell_of(*p, grid)).collect();
    cells.par_sort_unstable();
    cells.dedup();
    cells.len()
}

/// Finest automatic grid: cells 2^-20 of the cube, the resolution the field's tree keeps.
const MAX_AUTO_GRID: usize = 1 << 20;

/// The grid for [`PatchParams::grid`] = 0: occupied cells grow like `grid^2` on a surface,
/// so one trial grid tells the size that gives about `target_size` points per cell. The trial
/// must be fine enough to show that growth: where halving its cells does not even double the
/// occupied ones (objects far apart in the cube, each within a few cells; the bench's clouds
/// grow 2.6-4.1 times), it is refined until they do. Two copies of a 10k-point cow 300 of their
/// sizes apart got 8 cells, two or so patches a cow, from the first trial.
pub fn auto_grid(points: &[Vec3], target_size: usize) -> usize {
    let wanted = (points.len() as f64 / target_size.max(1) as f64).max(1.0);
    let mut trial = 8;
    let mut occupied = occupied_cells(points, trial);
    while (occupied as f64) < wanted && trial < MAX_AUTO_GRID {
        let finer = occupied_cells(points, 2 * trial);
        if finer >= 2 * occupied {
            break;
        }
        trial *= 2;
        occupied = finer;
    }
    let extrapolate = |grid: usize, occupied: usize, finest: usize| {
        ((grid as f64 * (wanted / occupied.max(1) as f64).sqrt()).round() as usize).clamp(2, finest)
    };
    if trial == 8 {
        return extrapolate(8, occupied, 256); // at most 256 cells an axis, as ever
    }
    // A refined trial is only starting to grow like a surface: the grid it gives is checked
    // once more.
    let grid = extrapolate(trial, occupied, MAX_AUTO_GRID);
    extrapolate(grid, occupied_cells(points, grid), MAX_AUTO_GRID)
}

/// Cuts `points` (unit cube) into patches. `knn` is the kNN graph, `k` entries a row with
/// the point itself first. kNN edges that cross between the two faces of a thin wall (see
/// [`crosses_sheet`]) neither connect pieces nor merge them, so each face gets its own patches.
pub fn voxel_patches(points: &[Vec3], normals: &[Vec3], k: usize, knn: &[u32], params: PatchParams) -> Result<Patches> {
    if params.min_size == 0 {
        return Err(DipoleError::InvalidArgument("min_patch_size must be at least 1".into()));
    }
    let n = points.len();
    let grid = if params.grid == 0 { auto_grid(points, params.target_size) } else { params.grid };
    let cells: Vec<[u32; 3]> = points.par_iter().map(|p| cell_of(*p, grid)).collect();

    // 1. kNN-connected pieces of each cell.
    let mut uf = UnionFind::new(n);
    for i in 0..n {
        for &j in &knn[i * k + 1..(i + 1) * k] {
            let ju = j as usize;
            if cells[i] == cells[ju] && !crosses_sheet(points[i], normals[i], points[ju], normals[ju]) {
                uf.union(i as u32, j);
            }
        }
    }
    let roots: Vec<u32> = (0..n as u32).map(|i| uf.find(i)).collect();

    // 2. Merge small pieces into the neighbour they share the most kNN edges with.
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); n];
    for (i, &r) in roots.iter().enumerate() {
        members[r as usize].push(i as u32);
    }
    let mut owner = roots;
    loop {
        let mut small: Vec<u32> = (0..n as u32)
            .filter(|&r| !members[r as usize].is_empty() && members[r as usize].len() < params.min_size)
            .collect();
        small.sort_by_key(|&r| (members[r as usize].len(), r));
        let mut merged_any = false;
        for r in small {
            let size = members[r as usize].len();
            if size == 0 || size >= params.min_size {
                continue;
            }
            let mut votes: Vec<u32> = members[r as usize]
                .iter()
                .flat_map(|&i| {
                    let i = i as usize;
                    knn[i * k + 1..(i + 1) * k]
                        .iter()
                        .filter(move |&&j| !crosses_sheet(points[i], normals[i], points[j as usize], normals[j as usize]))
                        .map(|&j| owner[j as usize])
                })
                .filter(|&o| o != r)
                .collect();
            if votes.is_empty() {
                continue;
            }
            votes.sort_unstable();
            let mut best = (0usize, 0usize, u32::MAX); // (edges, size, -id) maximised
            let mut start = 0;
            while start < votes.len() {
                let o = votes[start];
                let end = start + votes[start..].iter().take_while(|&&v| v == o).count();
                let cand = (end - start, members[o as usize].len(), o);
                if (cand.0, cand.1, u32::MAX - cand.2) > (best.0, best.1, u32::MAX - best.2) {
                    best = cand;
                }
                start = end;
            }
            let target = best.2;
            let moved = std::mem::take(&mut members[r as usize]);
            for &i in &moved {
                owner[i as usize] = target;
            }
            members[target as usize].extend(moved);
            merged_any = true;
        }
        if !merged_any {
            break;
        }
    }

    // 3. Compact ids in order of each patch's first point.
    let mut id_of_owner = vec![u32::MAX; n];
    let mut labels = vec![0u32; n];
    let mut next = 0u32;
    for i in 0..n {
        let o = owner[i] as usize;
        if id_of_owner[o] == u32::MAX {
            id_of_owner[o] = next;
            next += 1;
        }
        labels[i] = id_of_owner[o];
    }
    Ok(Patches::with_stats(points, normals, labels))
}

#[cfg(test)]
mod tests {
    #[test]
    fn components_are_numbered_by_their_smallest_node() {
        let labels = super::connected_components(6, &[4, 1, 5], &[1, 3, 2]).unwrap();
        assert_eq!(labels, vec![0, 1, 2, 1, 1, 2]);
        assert!(super::connected_components(3, &[0], &[3]).is_err());
        assert!(super::connected_components(3, &[0, 1], &[2]).is_err());
    }

    use super::*;
    use crate::knn::{knn_graph, PointIndex};

    #[test]
    fn auto_grid_refines_a_trial_too_coarse_to_show_the_surface() {
        // Two spheres of 2000 points, 1/400 of the cube across, at opposite corners: the first
        // trial sees two cells; the refined grid gives cells of about the target population.
        let sphere = |centre: Vec3| -> Vec<Vec3> {
            (0..2000)
                .map(|i| {
                    let z = 1.0 - 2.0 * (i as f64 + 0.5) / 2000.0;
                    let t = i as f64 * 2.399_963;
                    let r = (1.0 - z * z).sqrt();
                    [centre[0] + 0.00125 * r * t.cos(), centre[1] + 0.00125 * r * t.sin(), centre[2] + 0.00125 * z]
                })
                .collect()
        };
        let mut points = sphere([-0.498, -0.498, -0.498]);
        points.extend(sphere([0.498, 0.498, 0.498]));
        assert!(occupied_cells(&points, 16) < 2 * occupied_cells(&points, 8));
        let grid = auto_grid(&points, 200);
        let cells = occupied_cells(&points, grid) as f64;
        assert!((10.0..=40.0).contains(&cells), "grid {grid}: {cells} cells for 20 wanted");
        // A cloud that fills the trial grid keeps its one extrapolation.
        let spread: Vec<Vec3> = (0..4000).map(|i| sphere([0.0; 3])[i % 2000].map(|c| c * 300.0 + 1e-4 * (i / 2000) as f64)).collect();
        assert!(occupied_cells(&spread, 16) >= 2 * occupied_cells(&spread, 8));
        let first = 8.0 * (20.0 / occupied_cells(&spread, 8) as f64).sqrt();
        assert_eq!(auto_grid(&spread, 200), (first.round() as usize).clamp(2, 256));
    }

    fn sphere(n: usize) -> Vec<Vec3> {
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let t = golden * i as f64;
                [0.5 * r * t.cos(), 0.5 * r * t.sin(), 0.5 * z]
            })
            .collect()
    }

    #[test]
    fn partition_covers_every_point_once_and_respects_min_size() {
        let pts = sphere(10_000);
        let normals: Vec<Vec3> = pts.iter().map(|p| normalize_or(*p, [0.0; 3])).collect();
        let index = PointIndex::new(&pts);
        let (k, knn) = knn_graph(&pts, &index, 20);
        let patches = voxel_patches(&pts, &normals, k, &knn, PatchParams::default()).unwrap();
        let mut seen = vec![0u8; pts.len()];
        for p in 0..patches.len() {
            let m = patches.members(p);
            assert!(m.len() >= 100, "patch {p} has {} points", m.len());
            for &i in m {
                seen[i as usize] += 1;
                assert_eq!(patches.labels[i as usize] as usize, p);
            }
        }
        assert!(seen.iter().all(|&s| s == 1));
        let mean = pts.len() as f64 / patches.len() as f64;
        assert!((100.0..=600.0).contains(&mean), "mean patch size {mean}");
        // A sphere cut into small patches: every patch is a height field over its plane.
        assert!(patches.planar.iter().all(|&p| p));
        let rebuilt = Patches::from_labels(&pts, &normals, &patches.labels.iter().map(|&l| l as i64).collect::<Vec<_>>()).unwrap();
        assert_eq!(rebuilt.members, patches.members);
    }

    #[test]
    fn a_tiny_cloud_is_one_patch() {
        let pts = sphere(30);
        let normals = pts.clone();
        let index = PointIndex::new(&pts);
        let (k, knn) = knn_graph(&pts, &index, 10);
        let patches = voxel_patches(&pts, &normals, k, &knn, PatchParams::default()).unwrap();
        assert_eq!(patches.len(), 1);
        assert_eq!(patches.members(0).len(), 30);
    }
}

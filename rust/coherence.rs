//! Patch-coherent starting orientations, before any global decision.
//!
//! * [`orient_from_reference`] is the paper's reference rule (and the network's input): normals
//!   of a non-planar patch point away from the patch centroid; a planar patch is aligned with
//!   its plane normal, which points away from the cloud's centre.
//! * [`coherent_by_mst`] is the non-learned rule used without the network: inside each
//!   non-planar patch, Hoppe-style propagation along the minimum spanning tree of the patch's
//!   kNN graph (edge cost `1 - |n_i . n_j|`), each connected piece then signed by a vote
//!   against the reference rule.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use rayon::prelude::*;

use crate::linalg::{crosses_sheet, dot, sub, Vec3};
use crate::patches::Patches;

fn flip(n: Vec3) -> Vec3 {
    [-n[0], -n[1], -n[2]]
}

/// The reference direction of point `i`: away from its patch centroid, or along the plane
/// normal (oriented away from `cloud_centre`) for planar patches.
fn reference(points: &[Vec3], patches: &Patches, cloud_centre: Vec3, i: usize) -> Vec3 {
    let p = patches.labels[i] as usize;
    if patches.planar[p] {
        let axis = patches.axis[p];
        if dot(axis, sub(patches.centroid[p], cloud_centre)) < 0.0 {
            flip(axis)
        } else {
            axis
        }
    } else {
        sub(points[i], patches.centroid[p])
    }
}

fn cloud_centre(points: &[Vec3]) -> Vec3 {
    let s = points.iter().fold([0.0; 3], |a, p| [a[0] + p[0], a[1] + p[1], a[2] + p[2]]);
    let n = points.len().max(1) as f64;
    [s[0] / n, s[1] / n, s[2] / n]
}

pub fn orient_from_reference(points: &[Vec3], normals: &[Vec3], patches: &Patches) -> Vec<Vec3> {
    let centre = cloud_centre(points);
    normals
        .par_iter()
        .enumerate()
        .map(|(i, &n)| if dot(n, reference(points, patches, centre, i)) < 0.0 { flip(n) } else { n })
        .collect()
}

/// Ordered edge cost for the heap (costs are finite and in [0, 1]).
#[derive(Clone, Copy)]
struct Cost(f64);
impl PartialEq for Cost {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other).is_eq()
    }
}
impl Eq for Cost {}
impl PartialOrd for Cost {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Cost {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

pub fn coherent_by_mst(points: &[Vec3], normals: &[Vec3], patches: &Patches, k: usize, knn: &[u32]) -> Vec<Vec3> {
    let centre = cloud_centre(points);
    let mut out = orient_from_reference(points, normals, patches);
    let updates: Vec<Vec<(u32, Vec3)>> = (0..patches.len())
        .into_par_iter()
        .filter(|&p| !patches.planar[p])
        .map(|p| mst_patch(points, &out, patches, p, k, knn, centre))
        .collect();
    for (i, n) in updates.into_iter().flatten() {
        out[i as usize] = n;
    }
    out
}

fn mst_patch(
    points: &[Vec3],
    normals: &[Vec3],
    patches: &Patches,
    patch: usize,
    k: usize,
    knn: &[u32],
    centre: Vec3,
) -> Vec<(u32, Vec3)> {
    let members = patches.members(patch);
    let label = patch as u32;
    // Symmetric adjacency inside the patch (the kNN relation itself is not symmetric).
    let mut adjacency: Vec<Vec<u32>> = vec![Vec::new(); members.len()];
    for (l, &i) in members.iter().enumerate() {
        let i = i as usize;
        for &j in &knn[i * k + 1..(i + 1) * k] {
            let ju = j as usize;
            if patches.labels[ju] == label && !crosses_sheet(points[i], normals[i], points[ju], normals[ju]) {
                if let Ok(lj) = members.binary_search(&j) {
                    adjacency[l].push(lj as u32);
                    adjacency[lj].push(l as u32);
                }
            }
        }
    }
    // Seeds in order of how well the reference rule is likely to hold: most radial first.
    let score: Vec<f64> = members
        .iter()
        .map(|&i| {
            let i = i as usize;
            let r = reference(points, patches, centre, i);
            let len = dot(r, r).sqrt();
            if len > 0.0 { dot(normals[i], r).abs() / len } else { 0.0 }
        })
        .collect();
    let mut seeds: Vec<usize> = (0..members.len()).collect();
    seeds.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(a.cmp(&b)));

    let mut in_tree = vec![false; members.len()];
    let mut sign = vec![1i8; members.len()];
    let mut result = Vec::with_capacity(members.len());
    let mut heap = BinaryHeap::new();
    for seed in seeds {
        if in_tree[seed] {
            continue;
        }
        // Prim's algorithm over one connected piece of the patch.
        let mut piece = Vec::new();
        heap.push(Reverse((Cost(0.0), seed as u32, seed as u32)));
        while let Some(Reverse((_, from, to))) = heap.pop() {
            let (from, to) = (from as usize, to as usize);
            if in_tree[to] {
                continue;
            }
            in_tree[to] = true;
            if to != from {
                let agree = dot(normals[members[from] as usize], normals[members[to] as usize]) >= 0.0;
                sign[to] = if agree { sign[from] } else { -sign[from] };
            }
            piece.push(to);
            let ni = normals[members[to] as usize];
            for &lj in &adjacency[to] {
                if !in_tree[lj as usize] {
                    let cost = 1.0 - dot(ni, normals[members[lj as usize] as usize]).abs();
                    heap.push(Reverse((Cost(cost), to as u32, lj)));
                }
            }
        }
        // Sign the piece by a vote against the reference rule.
        let votes: f64 = piece
            .iter()
            .map(|&l| {
                let i = members[l] as usize;
                sign[l] as f64 * dot(normals[i], reference(points, patches, centre, i)).signum()
            })
            .sum();
        let overall: i8 = if votes < 0.0 { -1 } else { 1 };
        for &l in &piece {
            let i = members[l] as usize;
            let n = if sign[l] * overall < 0 { flip(normals[i]) } else { normals[i] };
            result.push((i as u32, n));
        }
    }
    result
}

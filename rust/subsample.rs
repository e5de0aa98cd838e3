//! Large clouds: orient a well-spread subset of representatives, then hand each remaining
//! point the orientation of its nearest representatives (the paper's representative-subset
//! strategy, with a nearest-neighbour vote instead of a second field evaluation).

use rayon::prelude::*;

use crate::knn::PointIndex;
use crate::linalg::{dot, Vec3};

fn cell_keys(points: &[Vec3], cell: f64) -> Vec<(u64, u32)> {
    let inv = 1.0 / cell;
    let mut keys: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            // Unit-cube coordinates are in [-0.5, 0.5]; 21 bits per axis.
            let q = p.map(|c| (((c + 0.5) * inv).floor().max(0.0) as u64).min((1 << 21) - 1));
            ((q[0] << 42) | (q[1] << 21) | q[2], i as u32)
        })
        .collect();
    keys.par_sort_unstable();
    keys
}

/// One point per occupied voxel (the lowest index in the cell), with the voxel size chosen so
/// that about `target` points are kept. Indices come back sorted.
pub fn representatives(points: &[Vec3], target: usize) -> Vec<u32> {
    if points.len() <= target {
        return (0..points.len() as u32).collect();
    }
    let pick = |cell: f64| -> Vec<u32> {
        let keys = cell_keys(points, cell);
        let mut reps: Vec<u32> = keys
            .chunk_by(|a, b| a.0 == b.0)
            .map(|run| run.iter().map(|x| x.1).min().expect("non-empty run"))
            .collect();
        reps.par_sort_unstable();
        reps
    };
    // Occupied cells of a surface grow like cell^-2: two probes pin the size down.
    let mut cell = (1.0 / target as f64).sqrt();
    let mut reps = pick(cell);
    for _ in 0..3 {
        let ratio = reps.len() as f64 / target as f64;
        if (0.8..=1.25).contains(&ratio) {
            break;
        }
        cell *= ratio.sqrt();
        reps = pick(cell);
    }
    reps
}

/// Orients every point's unoriented `normals` by a distance-weighted vote of its `k` nearest
/// representatives' oriented normals.
pub fn transfer(points: &[Vec3], normals: &[Vec3], rep_points: &[Vec3], rep_normals: &[Vec3], k: usize) -> Vec<Vec3> {
    let index = PointIndex::new(rep_points);
    crate::knn::map_in_spatial_order(points, Vec::new, |buf, i| {
        let (p, n) = (points[i], normals[i]);
        index.nearest(&p, k.max(1), buf);
        let vote: f64 = buf.iter().map(|&(d2, r)| dot(n, rep_normals[r as usize]) / (d2.sqrt() + 1e-12)).sum();
        if vote < 0.0 { [-n[0], -n[1], -n[2]] } else { n }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn representatives_are_spread_and_close_to_target() {
        let n = 40_000;
        let pts: Vec<Vec3> = (0..n)
            .map(|i| {
                let t = i as f64 / n as f64 * std::f64::consts::TAU * 50.0;
                let z = i as f64 / n as f64 - 0.5;
                [0.4 * t.cos(), 0.4 * t.sin(), z]
            })
            .collect();
        let reps = representatives(&pts, 5000);
        assert!(reps.windows(2).all(|w| w[0] < w[1]));
        assert!((2500..10000).contains(&reps.len()), "{}", reps.len());
        assert_eq!(representatives(&pts[..100], 5000).len(), 100);
    }

    #[test]
    fn transfer_copies_the_local_orientation() {
        let reps = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let rep_normals = [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]];
        let pts = [[0.1, 0.0, 0.0], [0.9, 0.0, 0.0]];
        let out = transfer(&pts, &[[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], &reps, &rep_normals, 1);
        assert_eq!(out, vec![[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]);
    }
}

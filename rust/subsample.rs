//! Large clouds: orient a well-spread subset of representatives, then hand each remaining
//! point the orientation of its nearest representatives (the paper's representative-subset
//! strategy, with a nearest-neighbour vote instead of a second field evaluation).

use rayon::prelude::*;

use crate::knn::{NearbyQueries, PointIndex};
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

/// The distinct rows of an `(n, width)` row-major table (bit-exact, with -0.0 equal to 0.0):
/// `(first, inverse)`, the index of each distinct row's first occurrence (ascending) and, for
/// every row, the position in `first` of its copy. Duplicate points (quantised LiDAR, merged
/// overlapping scans) carry no geometry of their own but crowd the neighbourhoods that every
/// fit relies on; the pipeline orients the distinct rows and hands each copy the result.
pub fn distinct_rows(values: &[f64], width: usize) -> (Vec<u32>, Vec<u32>) {
    let width = width.max(1);
    let n = values.len() / width;
    let bits: Vec<u64> = values[..n * width].par_iter().map(|v| (v + 0.0).to_bits()).collect();
    let row = |i: u32| &bits[i as usize * width..(i as usize + 1) * width];
    // Sorted by a hash of the row (pairs of integers sort fast); rows of one hash are compared
    // in full, so a collision only costs a sort of its run.
    let mut keyed: Vec<(u64, u32)> = (0..n as u32).into_par_iter().map(|i| (row_hash(row(i)), i)).collect();
    keyed.par_sort_unstable();
    let mut leader = vec![0u32; n];
    let mut first = Vec::new();
    for run in keyed.chunk_by(|a, b| a.0 == b.0) {
        if let [(_, i)] = run {
            // A hash of its own (nearly every row of a cloud without copies): no sort.
            first.push(*i);
            leader[*i as usize] = *i;
            continue;
        }
        let mut members: Vec<u32> = run.iter().map(|&(_, i)| i).collect();
        // Ties broken by index: each group of copies starts at its first occurrence.
        members.sort_unstable_by(|&a, &b| row(a).cmp(row(b)).then(a.cmp(&b)));
        for group in members.chunk_by(|&a, &b| row(a) == row(b)) {
            first.push(group[0]);
            for &i in group {
                leader[i as usize] = group[0];
            }
        }
    }
    first.par_sort_unstable();
    let mut slot = vec![0u32; n];
    for (position, &i) in first.iter().enumerate() {
        slot[i as usize] = position as u32;
    }
    let inverse = leader.par_iter().map(|&i| slot[i as usize]).collect();
    (first, inverse)
}

/// SplitMix64's finaliser folded over a row's bits.
fn row_hash(row: &[u64]) -> u64 {
    row.iter().fold(0x9E37_79B9_7F4A_7C15u64, |h, &v| {
        let mut z = (h ^ v).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    })
}

/// Orients every point's unoriented `normals` by a distance-weighted vote of its `k` nearest
/// representatives' oriented normals.
pub fn transfer(points: &[Vec3], normals: &[Vec3], rep_points: &[Vec3], rep_normals: &[Vec3], k: usize) -> Vec<Vec3> {
    transfer_with_confidence(points, normals, rep_points, rep_normals, None, k).0
}

/// [`transfer`], plus a confidence per point: the vote-weighted mean confidence of the
/// representatives that agree with the chosen sign (0 for those that disagree), so a point
/// whose neighbours are split, or unsure themselves, gets a low one. `rep_confidence` None
/// counts every representative as sure.
pub fn transfer_with_confidence(
    points: &[Vec3],
    normals: &[Vec3],
    rep_points: &[Vec3],
    rep_normals: &[Vec3],
    rep_confidence: Option<&[f64]>,
    k: usize,
) -> (Vec<Vec3>, Vec<f64>) {
    let index = PointIndex::new(rep_points);
    // Keeps coincident representatives finite, at the scale of the cloud (any coordinates).
    let eps = 1e-12 * bounding_extent(rep_points).max(f64::MIN_POSITIVE);
    let mut out = vec![[0.0; 3]; points.len()];
    let mut confidence = vec![0.0; points.len()];
    let vote = |run: &mut NearbyQueries, i: usize| {
        let (p, n) = (points[i], normals[i]);
        let buf = run.nearest(&index, &p, k.max(1));
        let terms = buf.iter().map(|&(d2, r)| (dot(n, rep_normals[r as usize]) / (d2.sqrt() + eps), r as usize));
        let vote: f64 = terms.clone().map(|(t, _)| t).sum();
        let sign = if vote < 0.0 { -1.0 } else { 1.0 };
        let (mut agree, mut total) = (0.0, 0.0);
        for (t, r) in terms {
            total += t.abs();
            if t * sign > 0.0 {
                agree += t.abs() * rep_confidence.map_or(1.0, |c| c[r]);
            }
        }
        let confidence = if total > 0.0 { agree / total } else { 0.0 };
        ([sign * n[0], sign * n[1], sign * n[2]], confidence)
    };
    crate::knn::for_each_in_spatial_order(points, NearbyQueries::default, vote, |i, (n, c)| {
        out[i] = n;
        confidence[i] = c;
    });
    (out, confidence)
}

/// The longest side of the bounding box (0 for no points).
fn bounding_extent(points: &[Vec3]) -> f64 {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max)
}

/// Evidence in [-1, 1] about each point's given normal sign from an oriented reference cloud.
/// The distance-weighted agreement `a = sum w_j (n . m_j) / sum w_j` of its `k` nearest
/// reference points within `max_distance` (`w_j = 1 / (d_j + max_distance / 10)`) counts
/// fully from `|a| >= 0.8` (certain), not at all below 0.2 (a normal across the reference's),
/// and fades as the nearest reference point gets farther than half `max_distance` (0 beyond
/// it: parts the reference does not cover get no evidence).
pub fn reference_evidence(
    points: &[Vec3],
    normals: &[Vec3],
    ref_points: &[Vec3],
    ref_normals: &[Vec3],
    k: usize,
    max_distance: f64,
) -> Vec<f64> {
    let index = PointIndex::new(ref_points);
    crate::knn::map_in_spatial_order(points, NearbyQueries::default, |run, i| {
        let (p, n) = (points[i], normals[i]);
        let buf = run.nearest(&index, &p, k.max(1));
        let (mut vote, mut total, mut nearest) = (0.0, 0.0, f64::INFINITY);
        for &(d2, r) in buf.iter() {
            let d = d2.sqrt();
            nearest = nearest.min(d);
            if d <= max_distance {
                let w = 1.0 / (d + 0.1 * max_distance);
                vote += w * dot(n, ref_normals[r as usize]);
                total += w;
            }
        }
        if total > 0.0 && max_distance > 0.0 {
            let coverage = (2.0 * (1.0 - nearest / max_distance)).clamp(0.0, 1.0);
            let agreement = vote / total;
            let strength = ((agreement.abs() - 0.2) / 0.6).clamp(0.0, 1.0);
            agreement.signum() * strength * coverage
        } else {
            0.0
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distinct_rows_find_copies_in_first_occurrence_order() {
        let values = [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, -0.0, 0.0, 0.0, 1.0, 2.0, 3.5];
        let (first, inverse) = distinct_rows(&values, 3);
        assert_eq!(first, vec![0, 1, 4]);
        assert_eq!(inverse, vec![0, 1, 0, 1, 2]);
        let (first, inverse) = distinct_rows(&values, 5);
        assert_eq!((first, inverse), (vec![0, 1, 2], vec![0, 1, 2]));
        assert_eq!(distinct_rows(&[], 3), (vec![], vec![]));
    }

    #[test]
    fn distinct_rows_match_a_plain_sort() {
        // 20k rows of few distinct values: many copies, every group checked against a sort.
        let values: Vec<f64> = (0..60_000u64).map(|i| ((i * 2_654_435_761) % 7) as f64 * 0.5).collect();
        let (first, inverse) = distinct_rows(&values, 3);
        let rows: Vec<&[f64]> = values.chunks(3).collect();
        let mut seen: Vec<&[f64]> = Vec::new();
        let mut expected_first = Vec::new();
        let mut expected_inverse = Vec::new();
        for (i, r) in rows.iter().enumerate() {
            match seen.iter().position(|s| s == r) {
                Some(p) => expected_inverse.push(p as u32),
                None => {
                    seen.push(r);
                    expected_first.push(i as u32);
                    expected_inverse.push((seen.len() - 1) as u32);
                }
            }
        }
        assert_eq!(first, expected_first);
        assert_eq!(inverse, expected_inverse);
    }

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

    #[test]
    fn transfer_confidence_drops_where_representatives_disagree() {
        let reps = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let rep_normals = [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]];
        let pts = [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]];
        let (_, conf) = transfer_with_confidence(&pts, &[[0.0, 0.0, 1.0]; 2], &reps, &rep_normals, Some(&[0.8, 0.8]), 2);
        assert!(conf[0] > 0.79, "{conf:?}");
        assert!(conf[1] < 0.5, "{conf:?}");
    }

    #[test]
    fn reference_evidence_is_signed_and_fades_outside_the_reference() {
        let refs = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]];
        let ref_normals = [[0.0, 0.0, 1.0]; 2];
        let pts = [[0.05, 0.0, 0.0], [0.05, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let normals = [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]];
        let e = reference_evidence(&pts, &normals, &refs, &ref_normals, 2, 0.2);
        assert!(e[0] > 0.9 && e[1] < -0.9 && e[2] == 0.0, "{e:?}");
    }
}

//! The side of the local medial surface on thin walls: the per-point work of
//! `dipole_rs.thin.side_evidence` (whose docstring states the rule), one point at a time in
//! parallel instead of numpy's (n, k, ...) temporaries.
//!
//! Per point: a quadric fit of its neighbours' offsets along its normal, an Otsu split of the
//! residuals into two clusters, a refit as two parallel sheets, and the tests that make the
//! neighbourhood two-sheet; then every point is judged against the mid-surfaces of its nearest
//! two-sheet neighbourhoods.

use rayon::prelude::*;

use crate::error::{DipoleError, Result};
use crate::knn::check_indices;
use crate::linalg::{cross, dot, norm, solve_dense, sub, Vec3};

/// Nearest neighbours (the point itself first) whose mid-surfaces judge a point's side.
pub const VOTERS: usize = 16;

/// The thresholds of one neighbourhood's two-sheet fit (pass 1; see the Python docstring of
/// `side_evidence` for each).
#[derive(Clone, Debug)]
pub struct FitParams {
    pub k: usize,
    pub min_separation: f64,
    pub min_gap: f64,
    pub min_share: f64,
    pub max_lateral: f64,
}

/// All thresholds of `side_evidence`: the fit's, then the votes'.
#[derive(Clone, Debug)]
pub struct SideParams {
    pub fit: FitParams,
    pub full_margin: f64,
    pub min_voters: usize,
    pub full_voters: usize,
    /// A looser separation where the region around a point is bimodal along the normal.
    pub loose_separation: Option<f64>,
    pub max_kurtosis: f64,
    pub min_support: f64,
}

/// One neighbourhood's two-sheet fit.
#[derive(Clone, Copy, Debug, Default)]
struct Fit {
    /// e1, e2 and the normal, each divided by the neighbourhood radius.
    frame: [Vec3; 3],
    /// The mid-surface's quadric in (1, u, v, u^2, uv, v^2), in radii.
    coef: [f64; 6],
    /// RMS residual about the two sheets (at least 1e-12).
    spread: f64,
    /// Sheet offset over spread where the shape tests pass, else 0.
    separation: f64,
    /// Kurtosis of the residuals about the single quadric (under 2: bimodal).
    kurtosis: f64,
}

fn basis(u: f64, v: f64) -> [f64; 6] {
    [1.0, u, v, u * u, u * v, v * v]
}

/// Per-thread buffers of [`fit`] (one neighbourhood at a time).
#[derive(Default)]
struct Scratch {
    local: Vec<[f64; 3]>,
    resid: Vec<f64>,
    sorted: Vec<f64>,
    keys: Vec<u64>,
    in_high: Vec<bool>,
}

/// `x` as an unsigned integer whose order is `f64::total_cmp`'s: a negative value (sign bit
/// set, NaNs included) with every bit flipped, any other with the sign bit set.
fn total_order_key(x: f64) -> u64 {
    let bits = x.to_bits();
    if bits >> 63 == 1 {
        !bits
    } else {
        bits | 1 << 63
    }
}

fn from_total_order_key(key: u64) -> f64 {
    f64::from_bits(if key >> 63 == 1 { key & !(1 << 63) } else { !key })
}

fn fit(points: &[Vec3], unit: Vec3, centre: Vec3, row: &[u32], p: &FitParams, scratch: &mut Scratch) -> Fit {
    let Scratch { local, resid, sorted, keys, in_high } = scratch;
    let k = row.len();
    let helper = if unit[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
    let e1 = cross(unit, helper);
    let e1 = {
        let l = norm(e1);
        [e1[0] / l, e1[1] / l, e1[2] / l]
    };
    let e2 = cross(unit, e1);
    let radius = norm(sub(points[row[k - 1] as usize], centre));
    let radius = if radius > 0.0 { radius } else { 1.0 };
    let frame = [e1, e2, unit].map(|e| e.map(|c| c / radius));
    local.clear();
    local.extend(row.iter().map(|&j| {
        let o = sub(points[j as usize], centre);
        [dot(o, frame[0]), dot(o, frame[1]), dot(o, frame[2])]
    }));
    // Quadric fit (least squares, a little ridge for degenerate neighbourhoods). The upper
    // triangle only, then mirrored: b_r b_c = b_c b_r, summed in the same order.
    let ridge = 1e-6 * k as f64;
    let mut gram = [[0.0; 6]; 6];
    let mut rhs = [0.0; 6];
    for l in local.iter() {
        let b = basis(l[0], l[1]);
        for r in 0..6 {
            rhs[r] += b[r] * l[2];
            for c in r..6 {
                gram[r][c] += b[r] * b[c];
            }
        }
    }
    for r in 1..6 {
        for c in 0..r {
            gram[r][c] = gram[c][r];
        }
    }
    for (r, row) in gram.iter_mut().enumerate() {
        row[r] += ridge;
    }
    let Some(coef1) = solve_dense(gram, rhs) else {
        return Fit { frame, spread: 1e-12, ..Fit::default() };
    };
    resid.clear();
    resid.extend(local.iter().map(|l| l[2] - dot6(coef1, basis(l[0], l[1]))));
    // Otsu split of the sorted residuals: the lower cluster's size with the least
    // within-cluster sum of squares, each cluster at least `least` points. Sorted as integer
    // keys in `total_cmp`'s order (about twice as fast as by the comparison; values it ties are
    // equal bit for bit, so an unstable sort gives the same sequence).
    keys.clear();
    keys.extend(resid.iter().map(|r| total_order_key(*r)));
    keys.sort_unstable();
    sorted.clear();
    sorted.extend(keys.iter().map(|&key| from_total_order_key(key)));
    let (total1, total2) = sorted.iter().fold((0.0, 0.0), |(a, b), &r| (a + r, b + r * r));
    let least = ((p.min_share * k as f64).ceil() as usize).max(1);
    let (mut c1, mut c2) = (0.0, 0.0);
    let (mut best, mut split) = (f64::INFINITY, 1usize);
    for (s, &r) in sorted.iter().enumerate().take(k - 1) {
        c1 += r;
        c2 += r * r;
        let lower = s + 1;
        if lower < least || lower > k - least {
            continue;
        }
        let ss = (c2 - c1 * c1 / lower as f64) + ((total2 - c2) - (total1 - c1).powi(2) / (k - lower) as f64);
        if ss < best {
            best = ss;
            split = lower;
        }
    }
    let low_sum: f64 = sorted[..split].iter().sum();
    let mean_low = low_sum / split as f64;
    let mean_high = (total1 - low_sum) / (k - split) as f64;
    let mid = 0.5 * (mean_low + mean_high);
    in_high.clear();
    in_high.extend(resid.iter().map(|&r| r > mid));
    // Refit as two parallel sheets: one quadric, an offset for the high cluster.
    let mut gram7 = [[0.0; 7]; 7];
    let mut rhs7 = [0.0; 7];
    for r in 0..6 {
        gram7[r][..6].copy_from_slice(&gram[r]);
        rhs7[r] = rhs[r];
    }
    for (l, &high) in local.iter().zip(in_high.iter()) {
        if high {
            let b = basis(l[0], l[1]);
            for r in 0..6 {
                gram7[r][6] += b[r];
                gram7[6][r] += b[r];
            }
            rhs7[6] += l[2];
        }
    }
    gram7[6][6] = gram7[0][6] + ridge;
    let Some(coef2) = solve_dense(gram7, rhs7) else {
        return Fit { frame, spread: 1e-12, ..Fit::default() };
    };
    let mut sheet = [0.0; 6];
    sheet.copy_from_slice(&coef2[..6]);
    let gap = coef2[6];
    let sq: f64 = local
        .iter()
        .zip(in_high.iter())
        .map(|(l, &high)| {
            let e = l[2] - dot6(sheet, basis(l[0], l[1])) - if high { gap } else { 0.0 };
            e * e
        })
        .sum();
    let spread = (sq / k as f64).sqrt();
    let mut coef = sheet;
    coef[0] += 0.5 * gap; // the mid-surface: the lower sheet raised by half the gap
    let own_high = in_high[0];
    let own_count = in_high.iter().filter(|&&h| h == own_high).count();
    let other_count = k - own_count;
    // Spacing from the own sheet's density: its points fill a disc of the neighbourhood radius.
    let spacing = (std::f64::consts::PI / own_count.max(1) as f64).sqrt();
    let (mut lu, mut lv) = (0.0, 0.0);
    for (l, &high) in local.iter().zip(in_high.iter()) {
        let w = if high == own_high { 1.0 / own_count.max(1) as f64 } else { -1.0 / other_count.max(1) as f64 };
        lu += w * l[0];
        lv += w * l[1];
    }
    let lateral = lu.hypot(lv);
    let shape_ok = gap >= p.min_gap * spacing && own_count.min(other_count) >= least && lateral <= p.max_lateral;
    let separation = if shape_ok { gap / spread.max(1e-12) } else { 0.0 };
    let (m2, m4) = resid.iter().fold((0.0, 0.0), |(a, b), &r| (a + r * r, b + r.powi(4)));
    let (m2, m4) = (m2 / k as f64, m4 / k as f64);
    let kurtosis = m4 / (m2 * m2).max(1e-300);
    Fit { frame, coef, spread: spread.max(1e-12), separation, kurtosis }
}

fn dot6(a: [f64; 6], b: [f64; 6]) -> f64 {
    a.iter().zip(&b).map(|(x, y)| x * y).sum()
}

/// Side evidence per point before `reliability` and the sign canonicalisation of the Python
/// wrapper: positive where `x_i` lies on the side of its two-sheet neighbours' mid-surfaces
/// that `unit[i]` points to.
///
/// `unit`: unit normals (any fixed sign per point); `valid[i]` false for a point without a
/// normal (it neither votes nor gets evidence). `knn`: row-major `(n, m)` neighbour lists, the
/// point itself (or a coincident duplicate) first, `m >= params.fit.k`; the first `params.fit.k`
/// columns are used.
pub fn side_evidence(points: &[Vec3], unit: &[Vec3], valid: &[bool], knn: &[u32], m: usize, params: &SideParams) -> Result<Vec<f64>> {
    let n = points.len();
    let k = params.fit.k;
    if unit.len() != n || valid.len() != n || knn.len() != n * m {
        return Err(DipoleError::InvalidArgument(format!(
            "side_evidence: {n} points, {} normals, {} flags, {} neighbour entries for {m} columns",
            unit.len(),
            valid.len(),
            knn.len()
        )));
    }
    if k < 2 || k > m {
        return Err(DipoleError::InvalidArgument(format!("side_evidence: k must be in [2, {m}], got {k}")));
    }
    if let Some(&j) = knn.iter().find(|&&j| j as usize >= n) {
        return Err(DipoleError::InvalidArgument(format!("side_evidence: neighbour index {j} out of range for {n} points")));
    }
    let row = |i: usize| &knn[i * m..i * m + k];
    // Pass 1: each point's neighbourhood, two-sheet or not, and its mid-surface.
    let fits: Vec<Fit> = (0..n)
        .into_par_iter()
        .map_init(Scratch::default, |scratch, i| fit(points, unit[i], points[i], row(i), &params.fit, scratch))
        .collect();
    let voters = k.min(VOTERS);
    let two_sheet: Vec<bool> = (0..n)
        .into_par_iter()
        .map(|i| {
            let f = &fits[i];
            let mut two = f.separation >= params.fit.min_separation;
            if let Some(loose) = params.loose_separation.filter(|&l| l < params.fit.min_separation) {
                // Where the region is clearly bimodal along the normal, a less clear split counts.
                let regional = row(i)[..voters].iter().map(|&j| fits[j as usize].kurtosis).sum::<f64>() / voters as f64;
                two |= f.separation >= loose && regional <= params.max_kurtosis;
            }
            two && valid[i]
        })
        .collect();
    // Pass 2: every point judged against the mid-surfaces of its nearest two-sheet neighbours.
    let votes: Vec<f64> = (0..n)
        .into_par_iter()
        .map(|i| {
            let (mut count, mut total) = (0usize, 0.0);
            for &j in &row(i)[..voters] {
                let j = j as usize;
                if !two_sheet[j] {
                    continue;
                }
                let f = &fits[j];
                let diff = sub(points[i], points[j]);
                let (u, v, d) = (dot(diff, f.frame[0]), dot(diff, f.frame[1]), dot(diff, f.frame[2]));
                let surface = dot6(f.coef, basis(u, v));
                let z = ((d - surface) / (params.full_margin * f.spread)).clamp(-1.0, 1.0);
                let aligned = dot(unit[i], unit[j]);
                let aligned = if aligned > 0.0 { 1.0 } else if aligned < 0.0 { -1.0 } else { 0.0 };
                count += 1;
                total += z * aligned;
            }
            if count >= params.min_voters {
                total / count.max(params.full_voters) as f64
            } else {
                0.0
            }
        })
        .collect();
    if params.min_support <= 0.0 {
        return Ok(votes);
    }
    // Walls are wide: evidence that few of a point's k neighbours share is a clump of noise.
    Ok((0..n)
        .into_par_iter()
        .map(|i| {
            let support = row(i).iter().filter(|&&j| votes[j as usize] != 0.0).count() as f64 / k as f64;
            if support < params.min_support {
                0.0
            } else {
                votes[i]
            }
        })
        .collect())
}

/// Share of two-sheet neighbourhoods (separation at least `params.min_separation`; the
/// fit of pass 1 only, no votes) among every `every`-th point, its `params.k` nearest
/// neighbours found on a kd-tree over all points: a cheap measure of how much of a cloud is
/// thin walls (0 for no points).
pub fn two_sheet_share(points: &[Vec3], unit: &[Vec3], every: usize, params: &FitParams) -> Result<f64> {
    let n = points.len();
    if unit.len() != n {
        return Err(DipoleError::InvalidArgument(format!("two_sheet_share: {n} points, {} normals", unit.len())));
    }
    if every == 0 || params.k < 2 {
        return Err(DipoleError::InvalidArgument(format!("two_sheet_share: every >= 1 and k >= 2, got {every} and {}", params.k)));
    }
    if n <= params.k {
        return Ok(0.0);
    }
    let index = crate::knn::PointIndex::new(points);
    let queries: Vec<usize> = (0..n).step_by(every).collect();
    let two = queries
        .par_iter()
        .map_init(
            || (Vec::new(), Vec::new(), Scratch::default()),
            |(buf, row, scratch): &mut (Vec<(f64, u32)>, Vec<u32>, Scratch), &i| {
                index.nearest(&points[i], params.k, buf);
                row.clear();
                row.push(i as u32);
                row.extend(buf.iter().map(|nb| nb.1).filter(|&j| j as usize != i).take(params.k - 1));
                row.len() == params.k
                    && fit(points, unit[i], points[i], row, params, scratch).separation >= params.min_separation
            },
        )
        .filter(|&two| two)
        .count();
    Ok(two as f64 / queries.len() as f64)
}

/// Thresholds of [`grow_signs`] (`dipole_rs.thin.wall_faces`' growth step).
#[derive(Clone, Copy, Debug)]
pub struct GrowParams {
    /// Least number of trusted points with an opposite trusted neighbour for the step to run.
    pub min_region: usize,
    pub passes: usize,
    /// Least share of a point's neighbours that are trusted for it to vote.
    pub share: f64,
    /// Least `|n_i . n_j|` of a neighbour that counts.
    pub parallel: f64,
}

/// Signs by position from trusted neighbours, for the points not yet decided on noisy walls
/// (step 3 of `dipole_rs.thin.wall_faces`, whose docstring states the rule): `trusted` the
/// seeds, `open` the points that may take a sign, `neighbours` row-major with `m` columns (the
/// point itself not among them). Returns which points turn, or None where the step does not
/// apply (too few seeds with an opposite face beside them, or no positive thickness).
pub fn grow_signs(
    points: &[Vec3],
    normals: &[Vec3],
    trusted: &[bool],
    open: &[bool],
    neighbours: &[i64],
    m: usize,
    params: &GrowParams,
) -> Result<Option<Vec<bool>>> {
    let n = points.len();
    if normals.len() != n || trusted.len() != n || open.len() != n || m == 0 || neighbours.len() != n * m {
        return Err(DipoleError::InvalidArgument(format!(
            "grow_signs: {n} points, {} normals, {} trusted, {} open and {} neighbour entries for {m} columns",
            normals.len(),
            trusted.len(),
            open.len(),
            neighbours.len()
        )));
    }
    check_indices(neighbours, n, "neighbours")?;
    let row = |i: usize| neighbours[i * m..(i + 1) * m].iter().map(|&j| j as usize);
    // The wall's thickness: how far behind a trusted point its trusted neighbours of opposite
    // normal lie (their median).
    let mut behind: Vec<f64> = (0..n)
        .filter(|&i| trusted[i])
        .flat_map(|i| {
            row(i).filter(move |&j| trusted[j] && dot(normals[i], normals[j]) < -0.8).map(move |j| -dot(normals[i], sub(points[j], points[i])))
        })
        .collect();
    if behind.len() < params.min_region {
        return Ok(None);
    }
    behind.sort_unstable_by(f64::total_cmp);
    let mid = behind.len() / 2;
    let thickness = if behind.len() % 2 == 1 { behind[mid] } else { 0.5 * (behind[mid - 1] + behind[mid]) };
    if !(thickness > 0.0) {
        return Ok(None);
    }
    let half = 0.5 * thickness;
    let mut trusted = trusted.to_vec();
    let mut open = open.to_vec();
    let mut sign = vec![1.0f64; n];
    let mut candidates: Vec<usize> = (0..n).filter(|&i| open[i]).collect();
    for _ in 0..params.passes {
        candidates.retain(|&i| row(i).filter(|&j| trusted[j]).count() as f64 / m as f64 >= params.share);
        if candidates.is_empty() {
            break;
        }
        // Each candidate's vote on the signs as they are at the start of the pass.
        let votes: Vec<Option<bool>> = candidates
            .par_iter()
            .map(|&i| {
                let (mut total, mut signed, mut magnitude, mut on_other, mut on_same) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for j in row(i) {
                    let height = dot(normals[j], sub(points[i], points[j])) * sign[j];
                    let aligned = dot(normals[i], normals[j]);
                    let along = aligned * sign[j] * sign[i];
                    let same = height > -half;
                    let other = height <= -half && height > -3.0 * half;
                    let counted = trusted[j] && aligned.abs() >= params.parallel && (same || other);
                    let w = if counted { ((height + half).abs() / half).clamp(0.0, 1.0) } else { 0.0 };
                    total += w;
                    signed += along * if same { 1.0 } else { -1.0 } * w;
                    magnitude += along.abs() * w;
                    if other {
                        on_other += w;
                    }
                    if same {
                        on_same += w;
                    }
                }
                let vote = signed / magnitude.max(1e-12);
                let decided = vote.abs() >= 0.5 && total >= 2.0 && on_other >= 1.0 && on_same >= 1.0;
                decided.then_some(vote < 0.0)
            })
            .collect();
        let decided: Vec<(usize, bool)> = candidates.iter().zip(&votes).filter_map(|(&i, v)| v.map(|turn| (i, turn))).collect();
        if decided.is_empty() {
            break;
        }
        let mut changed = vec![false; n];
        for &(i, turn) in &decided {
            if turn {
                sign[i] = -sign[i];
            }
            trusted[i] = true;
            open[i] = false;
            changed[i] = true;
        }
        // Only points beside the newly decided ones can change their vote.
        candidates = (0..n).filter(|&i| open[i] && row(i).any(|j| changed[j])).collect();
    }
    Ok(Some(sign.iter().map(|&s| s < 0.0).collect()))
}

/// Edges that stay in a point's tangent plane: the offset to the neighbour may lie along the
/// point's normal by at most `max_normal_share` of its length (0.3: 17 degrees out of the
/// plane), so that sheets stacked a spacing or two apart (a wall's faces, a gap's) part.
#[derive(Clone, Copy)]
pub struct TangentEdges<'a> {
    pub points: &'a [Vec3],
    pub max_normal_share: f64,
}

/// Pieces of the points in `mask` connected through neighbour edges whose normals are within
/// `|n_i . n_j| >= parallel` (`signed`: `n_i . n_j >= parallel`, so that opposite normals part
/// the pieces; either end's row makes the edge), and with `tangent` only the edges in the
/// row's point's tangent plane: `(n,)` labels `0..` numbered by each piece's smallest index, -1
/// outside `mask` and for pieces of fewer than `minimum` points. `neighbours` row-major, `m`
/// columns (the point itself need not be among them).
#[allow(clippy::too_many_arguments)]
pub fn parallel_components(
    mask: &[bool],
    neighbours: &[i64],
    m: usize,
    unit: &[Vec3],
    parallel: f64,
    minimum: usize,
    signed: bool,
    tangent: Option<TangentEdges>,
) -> Result<Vec<i64>> {
    let n = mask.len();
    if unit.len() != n || neighbours.len() != n * m {
        return Err(DipoleError::InvalidArgument(format!(
            "parallel_components: {} normals and {} neighbour entries for {n} points and {m} columns",
            unit.len(),
            neighbours.len()
        )));
    }
    if let Some(edges) = tangent {
        if edges.points.len() != n {
            return Err(DipoleError::InvalidArgument(format!(
                "parallel_components: {} points for {n} normals",
                edges.points.len()
            )));
        }
        if !(0.0..=1.0).contains(&edges.max_normal_share) {
            return Err(DipoleError::InvalidArgument(format!(
                "max_normal_share must be in [0, 1], got {}",
                edges.max_normal_share
            )));
        }
    }
    check_indices(neighbours, n, "neighbours")?;
    let in_plane = |i: usize, j: usize| match tangent {
        None => true,
        Some(edges) => {
            let offset = sub(edges.points[j], edges.points[i]);
            dot(offset, unit[i]).abs() <= edges.max_normal_share * norm(offset)
        }
    };
    let mut sets = crate::patches::UnionFind::new(n);
    for i in (0..n).filter(|&i| mask[i]) {
        for &j in &neighbours[i * m..(i + 1) * m] {
            let j = j as usize;
            let cosine = dot(unit[i], unit[j]);
            if mask[j] && (if signed { cosine } else { cosine.abs() }) >= parallel && in_plane(i, j) {
                sets.union(i as u32, j as u32);
            }
        }
    }
    // Each root is its piece's smallest index (the union keeps the smaller root).
    let roots: Vec<u32> = (0..n as u32).map(|i| sets.find(i)).collect();
    let mut size = vec![0usize; n];
    for i in (0..n).filter(|&i| mask[i]) {
        size[roots[i] as usize] += 1;
    }
    let mut label = vec![-1i64; n];
    for (next, i) in (0..n).filter(|&i| mask[i] && roots[i] as usize == i && size[i] >= minimum).enumerate() {
        label[i] = next as i64;
    }
    Ok((0..n).map(|i| if mask[i] { label[roots[i] as usize] } else { -1 }).collect())
}

#[cfg(test)]
mod tests {
    #[test]
    fn parallel_components_join_parallel_neighbours_and_drop_small_pieces() {
        // A chain 0-1-2-3 of parallel normals, 4 tilted away from 3, 5-6 a pair, 7 outside the mask.
        let up = [0.0, 0.0, 1.0];
        let side = [1.0, 0.0, 0.0];
        let unit = [up, up, [0.0, 0.0, -1.0], up, side, side, side, up];
        let mask = [true, true, true, true, true, true, true, false];
        // One neighbour a row (the next point), so edges go one way only.
        let neighbours: Vec<i64> = vec![1, 2, 3, 4, 5, 6, 5, 0];
        let labels = super::parallel_components(&mask, &neighbours, 1, &unit, 0.7, 1, false, None).unwrap();
        // 2 is anti-parallel (|cos| counts); 3-4 is not parallel; 4-5-6 are; 7 is masked out.
        assert_eq!(labels, vec![0, 0, 0, 0, 1, 1, 1, -1]);
        let labels = super::parallel_components(&mask, &neighbours, 1, &unit, 0.7, 4, false, None).unwrap();
        assert_eq!(labels, vec![0, 0, 0, 0, -1, -1, -1, -1]);
        // Signed: the anti-parallel 2 parts 0-1 from 3 (and is a piece of its own).
        let labels = super::parallel_components(&mask, &neighbours, 1, &unit, 0.7, 1, true, None).unwrap();
        assert_eq!(labels, vec![0, 0, 1, 2, 3, 3, 3, -1]);
        assert!(super::parallel_components(&mask, &neighbours, 1, &unit[..7], 0.7, 1, false, None).is_err());
        assert!(super::parallel_components(&mask, &[1, 2, 3, 4, 5, 6, 5, 8], 1, &unit, 0.7, 1, false, None).is_err());
    }

    #[test]
    fn tangent_edges_part_stacked_sheets() {
        // Two rows of points along x, the second 1.5 above the first, all normals +z, each
        // point's neighbours the next along its row and the one above or below it.
        let up = [0.0, 0.0, 1.0];
        let points: Vec<Vec3> = (0..8).map(|i| [(i % 4) as f64, 0.0, if i < 4 { 0.0 } else { 1.5 }]).collect();
        let unit = vec![up; 8];
        let mask = vec![true; 8];
        let neighbours: Vec<i64> = (0..8).flat_map(|i: i64| [if i % 4 == 3 { i - 1 } else { i + 1 }, (i + 4) % 8]).collect();
        let joined = super::parallel_components(&mask, &neighbours, 2, &unit, 0.5, 1, true, None).unwrap();
        assert_eq!(joined, vec![0; 8]);
        let tangent = super::TangentEdges { points: &points, max_normal_share: 0.3 };
        let parted = super::parallel_components(&mask, &neighbours, 2, &unit, 0.5, 1, true, Some(tangent)).unwrap();
        assert_eq!(parted, vec![0, 0, 0, 0, 1, 1, 1, 1]);
        // An edge half a unit out of the plane over a unit along it (0.45 of its length) joins at 0.5.
        let tilted: Vec<Vec3> = points.iter().map(|p| [p[0], 0.0, p[2] + 0.5 * p[0]]).collect();
        let loose = super::TangentEdges { points: &tilted, max_normal_share: 0.5 };
        let labels = super::parallel_components(&mask, &neighbours, 2, &unit, 0.5, 1, true, Some(loose)).unwrap();
        assert_eq!(labels, vec![0, 0, 0, 0, 1, 1, 1, 1]);
        assert!(super::parallel_components(&mask, &neighbours, 2, &unit, 0.5, 1, true,
            Some(super::TangentEdges { points: &points[..7], max_normal_share: 0.3 })).is_err());
        assert!(super::parallel_components(&mask, &neighbours, 2, &unit, 0.5, 1, true,
            Some(super::TangentEdges { points: &points, max_normal_share: 1.5 })).is_err());
    }

    use super::*;
    use crate::knn::{knn_graph, PointIndex};

    fn params(k: usize) -> SideParams {
        SideParams {
            fit: FitParams { k, min_separation: 4.5, min_gap: 0.5, min_share: 0.2, max_lateral: 0.4 },
            full_margin: 2.0,
            min_voters: 4,
            full_voters: 8,
            loose_separation: Some(3.0),
            max_kurtosis: 2.0,
            min_support: 0.5,
        }
    }

    /// Two parallel 30 x 30 grids one spacing apart (top first), with a small deterministic
    /// jitter that keeps the neighbourhoods generic.
    fn two_grids() -> Vec<Vec3> {
        let mut points = Vec::new();
        for z in [0.5, -0.5] {
            for i in 0..30 {
                for j in 0..30 {
                    let e = ((i * 7 + j * 13) % 11) as f64 * 1e-3;
                    points.push([i as f64 + e, j as f64 - e, z]);
                }
            }
        }
        points
    }

    /// All normals +z: the top face points away from the bottom one (positive), the bottom
    /// face towards the top (negative).
    #[test]
    fn two_sheets_get_opposite_sides_and_one_sheet_none() {
        let points = two_grids();
        let n = points.len();
        let unit = vec![[0.0, 0.0, 1.0]; n];
        let valid = vec![true; n];
        let index = PointIndex::new(&points);
        let (m, knn) = knn_graph(&points, &index, 40);
        let side = side_evidence(&points, &unit, &valid, &knn, m, &params(40)).unwrap();
        let interior = |i: usize| {
            let (x, y) = (points[i][0], points[i][1]);
            (5.0..25.0).contains(&x) && (5.0..25.0).contains(&y)
        };
        assert!((0..n / 2).filter(|&i| interior(i)).all(|i| side[i] > 0.3), "top face");
        assert!((n / 2..n).filter(|&i| interior(i)).all(|i| side[i] < -0.3), "bottom face");
        // One sheet alone: no evidence anywhere.
        let top = &points[..n / 2];
        let index = PointIndex::new(top);
        let (m, knn) = knn_graph(top, &index, 40);
        let side = side_evidence(top, &unit[..n / 2], &valid[..n / 2], &knn, m, &params(40)).unwrap();
        assert!(side.iter().all(|&s| s == 0.0));
    }

    #[test]
    fn total_order_keys_sort_as_total_cmp_and_round_trip() {
        let mut values = vec![3.5, -0.0, 0.0, -1e-300, f64::INFINITY, -2.0, 1e-310, f64::NEG_INFINITY, f64::NAN, -f64::NAN, 7.0];
        let mut keys: Vec<u64> = values.iter().map(|&x| total_order_key(x)).collect();
        keys.sort_unstable();
        values.sort_by(f64::total_cmp);
        let back: Vec<u64> = keys.iter().map(|&k| from_total_order_key(k).to_bits()).collect();
        assert_eq!(back, values.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
    }

    #[test]
    fn two_sheet_share_sees_a_wall_and_not_a_sheet() {
        let points = two_grids();
        let n = points.len();
        let unit = vec![[0.0, 0.0, 1.0]; n];
        let wall = two_sheet_share(&points, &unit, 7, &params(40).fit).unwrap();
        let sheet = two_sheet_share(&points[..n / 2], &unit[..n / 2], 7, &params(40).fit).unwrap();
        assert!(wall > 0.5, "{wall}");
        assert_eq!(sheet, 0.0);
        assert!(two_sheet_share(&points, &unit, 0, &params(40).fit).is_err());
        assert_eq!(two_sheet_share(&points[..10], &unit[..10], 1, &params(40).fit).unwrap(), 0.0);
    }

    #[test]
    fn bad_graph_is_an_error_not_a_panic() {
        let points = vec![[0.0; 3]; 4];
        let unit = vec![[0.0, 0.0, 1.0]; 4];
        let valid = vec![true; 4];
        assert!(side_evidence(&points, &unit, &valid, &[0, 1, 2, 9, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3], 4, &params(4)).is_err());
        assert!(side_evidence(&points, &unit, &valid, &[0; 16], 4, &params(5)).is_err());
    }
}

//! Stacked sheets: the per-point relations and the flip rounds of
//! `dipole_rs.stacks.stack_consistency` (whose docstring states the rule). Two parallel faces
//! next to each other along their normal have opposite normals; same-sheet neighbours agree.

use rayon::prelude::*;

use crate::error::{DipoleError, Result};
use crate::jet::{normal_at, NormalMethod};
use crate::knn::{by_distance_then_index, check_indices, PointIndex};
use crate::linalg::{centroid_and_scatter, cross, dot, norm, sub, sym_eigen3, Vec3};
use crate::patches::{number_in_order, UnionFind};

/// Thresholds of the relations, lengths in point spacings.
#[derive(Clone, Debug)]
pub struct RelationParams {
    pub spacing: f64,
    pub parallel: f64,
    pub same_sheet: f64,
    pub gap: f64,
    pub reach: f64,
    pub lateral: f64,
}

/// Thresholds of the flip rounds.
#[derive(Clone, Debug)]
pub struct RoundParams {
    pub across_weight: f64,
    pub broken_share: f64,
    pub min_gain: f64,
    pub per_round: usize,
    pub max_rounds: usize,
    /// A clean cloud: pieces keep across pairs apart (see [`sheet_pieces`]) and the tree signs
    /// follow the rounds. On a noisy one the relations are too loose for either.
    pub clean: bool,
}

/// Same-sheet pairs and across pairs `(i, j)` from each point's kNN row (`knn` row-major,
/// `m` columns, the point itself first).
pub fn relations(
    points: &[Vec3],
    unit: &[Vec3],
    knn: &[i64],
    m: usize,
    p: &RelationParams,
) -> Result<(Vec<[u32; 2]>, Vec<[u32; 2]>)> {
    let n = points.len();
    check_relation_inputs("relations", n, unit, knn, m)?;
    // Each thread appends its points' relations to its own lists; joined in point order.
    let empty = || (Vec::new(), Vec::new());
    let (same, across) = (0..n)
        .into_par_iter()
        .fold(empty, |(mut same, mut across), i| {
            point_relations(points, unit, &knn[i * m + 1..(i + 1) * m], i, p, &mut same, &mut across);
            (same, across)
        })
        .reduce(empty, |(mut same, mut across), (more_same, more_across)| {
            same.extend(more_same);
            across.extend(more_across);
            (same, across)
        });
    Ok((same, across))
}

/// The inputs of [`relations`] and [`across_share`]: a normal per point and `m` neighbour
/// columns of indices into the `n` points.
fn check_relation_inputs(what: &str, n: usize, unit: &[Vec3], knn: &[i64], m: usize) -> Result<()> {
    if unit.len() != n || m == 0 || knn.len() != n * m {
        return Err(DipoleError::InvalidArgument(format!(
            "{what}: {n} points, {} normals, knn of {} entries for {m} columns",
            unit.len(),
            knn.len()
        )));
    }
    check_indices(knn, n, "knn")
}

/// Appends point `i`'s same-sheet and across pairs (see [`relations`]) from its neighbours `row`.
fn point_relations(
    points: &[Vec3],
    unit: &[Vec3],
    row: &[i64],
    i: usize,
    p: &RelationParams,
    same: &mut Vec<[u32; 2]>,
    across: &mut Vec<[u32; 2]>,
) {
    let s = p.spacing;
    let ni = unit[i];
    let before = same.len();
    // Nearest face across on each side: (offset, index), and whether a point lies in the gap
    // on that side.
    let mut nearest = [(f64::INFINITY, 0u32); 2];
    let mut in_gap = [false; 2];
    for &j in row {
        let j = j as usize;
        let o = sub(points[j], points[i]);
        let along = dot(ni, o);
        let aside = (dot(o, o) - along * along).max(0.0).sqrt();
        let parallel = dot(ni, unit[j]).abs() >= p.parallel;
        let side = usize::from(along < 0.0);
        let depth = along.abs();
        if parallel && depth < p.same_sheet * s && aside < 2.5 * s {
            same.push([i as u32, j as u32]);
        }
        if aside < p.lateral * s {
            if depth > p.same_sheet * s && depth < p.gap * s {
                in_gap[side] = true;
            }
            if parallel && depth >= p.gap * s && depth < p.reach * s && depth < nearest[side].0 {
                nearest[side] = (depth, j as u32);
            }
        }
    }
    if same.len() - before >= 3 {
        for side in 0..2 {
            if nearest[side].0.is_finite() && !in_gap[side] {
                across.push([i as u32, nearest[side].1]);
            }
        }
    }
}

/// Every relation with whether it is same-sheet and its weight (1, or `across_weight`).
fn weighted<'a>(
    same: &'a [[u32; 2]],
    across: &'a [[u32; 2]],
    across_weight: f64,
) -> impl Iterator<Item = (&'a [u32; 2], bool, f64)> {
    same.iter().map(|e| (e, true, 1.0)).chain(across.iter().map(move |e| (e, false, across_weight)))
}

/// Whether the signs of `unit` keep a relation: same-sheet signs agree, across ones differ.
fn kept(unit: &[Vec3], e: &[u32; 2], same_sheet: bool) -> bool {
    (dot(unit[e[0] as usize], unit[e[1] as usize]) > 0.0) == same_sheet
}

/// The sign of each relation's dot product under `unit`: 1, -1, or 0 (zero or NaN, which no
/// flip changes).
fn dot_signs(unit: &[Vec3], relations: &[[u32; 2]]) -> Vec<i8> {
    relations
        .iter()
        .map(|e| {
            let d = dot(unit[e[0] as usize], unit[e[1] as usize]);
            if d > 0.0 {
                1
            } else if d < 0.0 {
                -1
            } else {
                0
            }
        })
        .collect()
}

/// Whether a relation's dot product is positive once the points marked in `flipped` have their
/// signs turned (negation is exact, so this is `dot > 0` on the turned vectors).
fn positive_after(sign: i8, e: &[u32; 2], flipped: &[bool]) -> bool {
    sign != 0 && ((sign > 0) != (flipped[e[0] as usize] != flipped[e[1] as usize]))
}

/// Least net gain of a piece's flip per point of the piece (beside `RoundParams::min_gain`): a
/// wrong sheet of a stack has nearly every point's relations across broken (a gain of 3-6 a
/// point), while on a noisy single surface a piece of hundreds of points (spot at 0.3% noise,
/// 15k points: 611 points flipped, 500 of them wrong; bench/accuracy.py's noisy cow, draw 6:
/// 0.94 outward) had its few broken relations at its rim. It was 0.02. At 0.1, together with
/// `thin.wall_faces`' growth kept off noisy single surfaces, 10 of bench/accuracy.py's noisy mesh
/// clouds changed over 8 draws, every one for the better (cow at 0.3% noise, draw 6: 0.943 ->
/// 0.977), and the wall shapes by at most 0.0002.
pub const MIN_GAIN_PER_POINT: f64 = 0.1;

/// Runs the flip rounds on `unit` in place; returns the number of rounds that flipped.
pub fn flip_rounds(unit: &mut [Vec3], same: &[[u32; 2]], across: &[[u32; 2]], p: &RoundParams) -> Result<usize> {
    check_relations(unit.len(), same, across)?;
    // The rounds track which points they turned, and each relation's dot product's sign is read
    // once: a round's work is then lookups, not dot products.
    let (same_signs, across_signs) = (dot_signs(unit, same), dot_signs(unit, across));
    // The pieces keep across pairs apart on a clean cloud only; the partners do not change.
    let apart = AcrossPartners::new(unit.len(), if p.clean { across } else { &[] });
    let mut flipped = vec![false; unit.len()];
    let mut rounds = 0;
    for _ in 0..p.max_rounds {
        let joins = |i: usize| positive_after(same_signs[i], &same[i], &flipped);
        let labels = pieces_with(unit.len(), same, &apart, joins);
        let pieces = labels.iter().max().map_or(0, |&l| l as usize + 1);
        let mut score = vec![0.0f64; pieces];
        let mut total = vec![0.0f64; pieces];
        let mut size = vec![0usize; pieces];
        for &l in &labels {
            size[l as usize] += 1;
        }
        // Relations between pieces: (piece a, piece b) for the independence test.
        let mut between: Vec<[u32; 2]> = Vec::new();
        let signs = same_signs.iter().chain(&across_signs);
        for ((e, same_sheet, weight), &sign) in weighted(same, across, p.across_weight).zip(signs) {
            let (a, b) = (labels[e[0] as usize] as usize, labels[e[1] as usize] as usize);
            if a == b {
                continue;
            }
            let signed = if positive_after(sign, e, &flipped) == same_sheet { weight } else { -weight };
            score[a] += signed;
            score[b] += signed;
            total[a] += weight;
            total[b] += weight;
            between.push([a as u32, b as u32]);
        }
        let share: Vec<f64> = (0..pieces).map(|c| 0.5 - 0.5 * score[c] / total[c].max(1e-12)).collect();
        // Flipping a piece turns each of its relations to other pieces: the gain is -score.
        let mut candidates: Vec<usize> = (0..pieces)
            .filter(|&c| -score[c] > p.min_gain.max(MIN_GAIN_PER_POINT * size[c] as f64) && share[c] > p.broken_share)
            .collect();
        if candidates.is_empty() {
            break;
        }
        // Most broken first (to the percent), then the largest gain; ties by piece number.
        let percent = |c: usize| (share[c] * 100.0).round() as i64;
        candidates.sort_by(|&x, &y| {
            percent(y).cmp(&percent(x)).then(score[x].total_cmp(&score[y])).then(x.cmp(&y))
        });
        // The pieces next to each candidate (only a chosen candidate's neighbours are blocked,
        // so no other piece needs its list).
        let mut slot = vec![u32::MAX; pieces];
        for (k, &c) in candidates.iter().enumerate() {
            slot[c] = k as u32;
        }
        let mut neighbours: Vec<Vec<u32>> = vec![Vec::new(); candidates.len()];
        for &[a, b] in &between {
            if slot[a as usize] != u32::MAX {
                neighbours[slot[a as usize] as usize].push(b);
            }
            if slot[b as usize] != u32::MAX {
                neighbours[slot[b as usize] as usize].push(a);
            }
        }
        let mut blocked = vec![false; pieces];
        let mut flip = vec![false; pieces];
        let mut chosen = 0;
        for c in candidates {
            if blocked[c] {
                continue;
            }
            flip[c] = true;
            chosen += 1;
            if chosen == p.per_round {
                break;
            }
            for &d in &neighbours[slot[c] as usize] {
                blocked[d as usize] = true;
            }
        }
        for (f, &l) in flipped.iter_mut().zip(&labels) {
            *f ^= flip[l as usize];
        }
        rounds += 1;
    }
    for (v, _) in unit.iter_mut().zip(&flipped).filter(|(_, &f)| f) {
        *v = [-v[0], -v[1], -v[2]];
    }
    Ok(rounds)
}

/// The pieces of `unit`'s signs: the points joined by same-sheet relations whose signs agree,
/// a component label per point (numbered in order of their first point). Two points with an
/// across relation are on different faces, so no piece may hold both: the same-sheet
/// relations join in their given order (`same` sorted by depth, the surest first, see
/// [`relations`]) and a join that would put an across pair in one piece is refused. (Without
/// that, the same-sheet chains round the tip of a fin one spacing thick put both its faces in
/// one piece, with one sign.)
pub fn sheet_pieces(unit: &[Vec3], same: &[[u32; 2]], across: &[[u32; 2]]) -> Result<Vec<i64>> {
    check_relations(unit.len(), same, across)?;
    Ok(pieces_of(unit, same, across))
}

/// Every relation's ends in `0..n`.
fn check_relations(n: usize, same: &[[u32; 2]], across: &[[u32; 2]]) -> Result<()> {
    match same.iter().chain(across).flatten().find(|&&j| j as usize >= n) {
        Some(bad) => Err(DipoleError::InvalidArgument(format!("relation holds {bad}, outside 0..{n}"))),
        None => Ok(()),
    }
}

/// [`sheet_pieces`] on relations already checked.
fn pieces_of(unit: &[Vec3], same: &[[u32; 2]], across: &[[u32; 2]]) -> Vec<i64> {
    pieces_with(unit.len(), same, &AcrossPartners::new(unit.len(), across), |i| kept(unit, &same[i], true))
}

/// Each point's across partners, as a CSR table (`partners[start[i]..start[i + 1]]`).
struct AcrossPartners {
    start: Vec<usize>,
    partners: Vec<u32>,
}

impl AcrossPartners {
    fn new(n: usize, across: &[[u32; 2]]) -> Self {
        let mut start = vec![0usize; n + 1];
        for e in across {
            start[e[0] as usize + 1] += 1;
            start[e[1] as usize + 1] += 1;
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        let mut partners = vec![0u32; start[n]];
        let mut filled = start[..n].to_vec();
        for e in across {
            for (from, to) in [(e[0], e[1]), (e[1], e[0])] {
                partners[filled[from as usize]] = to;
                filled[from as usize] += 1;
            }
        }
        Self { start, partners }
    }
}

/// The pieces of `n` points whose same-sheet relations `joins` (by index into `same`) says
/// agree in sign, as [`sheet_pieces`].
fn pieces_with(n: usize, same: &[[u32; 2]], apart: &AcrossPartners, joins: impl Fn(usize) -> bool) -> Vec<i64> {
    const NONE: u32 = u32::MAX;
    let mut sets = UnionFind::new(n);
    let (start, partners) = (&apart.start, &apart.partners);
    // Per root: its points that have partners (a linked list) and their number of partners.
    let mut degree: Vec<usize> = (0..n).map(|i| start[i + 1] - start[i]).collect();
    let mut head: Vec<u32> = (0..n as u32).map(|i| if degree[i as usize] > 0 { i } else { NONE }).collect();
    let mut tail = head.clone();
    let mut next = vec![NONE; n];
    for (i, e) in same.iter().enumerate() {
        if !joins(i) {
            continue;
        }
        let (a, b) = (sets.find(e[0]), sets.find(e[1]));
        if a == b {
            continue;
        }
        // Whether an across pair would join: scanned from the side with fewer partners.
        let (small, large) = if degree[a as usize] <= degree[b as usize] { (a, b) } else { (b, a) };
        let mut member = head[small as usize];
        let mut apart = false;
        while member != NONE && !apart {
            let m = member as usize;
            apart = partners[start[m]..start[m + 1]].iter().any(|&x| sets.find(x) == large);
            member = next[m];
        }
        if apart {
            continue;
        }
        sets.union(a, b);
        let (root, other) = (a.min(b) as usize, a.max(b) as usize);
        if head[other] != NONE {
            if head[root] == NONE {
                head[root] = head[other];
            } else {
                next[tail[root] as usize] = head[other];
            }
            tail[root] = tail[other];
        }
        degree[root] += degree[other];
    }
    number_in_order((0..n as u32).map(|i| sets.find(i)), n)
}

/// Least net weight (kept minus broken) of the relations between two pieces, and least share
/// of their total, for [`tree_signs`] to tie the two pieces' signs.
pub const TREE_MIN_WEIGHT: f64 = 6.0;
pub const TREE_MIN_SHARE: f64 = 0.3;
/// Least net weight of a tie, per point of the smaller of the two trees it would join: a
/// tie sets the sign of a whole tree, so it must be strong for the tree's size. Adjacent faces
/// of a stack overlap over their whole area (net weights of 1.5-3 a point of the smaller
/// face); on the clean teapot (bench/accuracy.py, seed 2) the lid, 1402 points, was tied to
/// the body (8326) through a piece of 3 points (net 15 on one side, -6 on the other), and
/// the tree turned the lid inside out.
pub const TREE_MIN_WEIGHT_PER_POINT: f64 = 0.1;

/// Signs of whole pieces from the relations between them, in place: each pair of pieces that
/// their relations tie (net weight, kept minus broken, at least [`TREE_MIN_WEIGHT`] and
/// [`TREE_MIN_SHARE`] of their total) wants the same relative sign as the majority of its
/// relations, and a maximum spanning tree over those ties (the strongest first) decides every
/// piece relative to the others of its tree; each tree keeps the overall sign that changes the
/// fewest points. Where the rounds leave a stack in runs of faces, each run consistent and the
/// wrong way round to the next, every piece at a run's end has about half its relations broken
/// and none is flipped; the tree ties each pair of faces by their own relations, so the runs
/// join up. Returns a tree label per point (numbered in order of their first point).
pub fn tree_signs(unit: &mut [Vec3], same: &[[u32; 2]], across: &[[u32; 2]], across_weight: f64) -> Result<Vec<i64>> {
    let labels = sheet_pieces(unit, same, across)?;
    let count = labels.iter().max().map_or(0, |&l| l as usize + 1);
    let mut between: std::collections::HashMap<(u32, u32), (f64, f64)> = std::collections::HashMap::new();
    for (e, same_sheet, weight) in weighted(same, across, across_weight) {
        let (a, b) = (labels[e[0] as usize] as u32, labels[e[1] as usize] as u32);
        if a == b {
            continue;
        }
        let entry = between.entry((a.min(b), a.max(b))).or_insert((0.0, 0.0));
        entry.0 += if kept(unit, e, same_sheet) { weight } else { -weight };
        entry.1 += weight;
    }
    let mut ties: Vec<(u32, u32, f64)> = between
        .into_iter()
        .filter(|&(_, (net, total))| net.abs() >= TREE_MIN_WEIGHT && net.abs() >= TREE_MIN_SHARE * total)
        .map(|((a, b), (net, _))| (a, b, net))
        .collect();
    ties.sort_by(|x, y| y.2.abs().total_cmp(&x.2.abs()).then((x.0, x.1).cmp(&(y.0, y.1))));
    let mut size = vec![0usize; count];
    for &l in &labels {
        size[l as usize] += 1;
    }
    // Union-find with each piece's parity (flipped or not) relative to its parent, and each
    // root's tree size in points.
    let mut parent: Vec<u32> = (0..count as u32).collect();
    let mut parity = vec![false; count];
    let mut tree_size = size.clone();
    fn root(parent: &mut [u32], parity: &mut [bool], i: u32) -> (u32, bool) {
        let mut path = Vec::new();
        let mut r = i;
        while parent[r as usize] != r {
            path.push(r);
            r = parent[r as usize];
        }
        // Compress: each node on the path points at the root with its parity to it.
        let mut acc = false;
        for &node in path.iter().rev() {
            acc ^= parity[node as usize];
            parity[node as usize] = acc;
            parent[node as usize] = r;
        }
        (r, if path.is_empty() { false } else { parity[i as usize] })
    }
    for (a, b, net) in ties {
        let (ra, pa) = root(&mut parent, &mut parity, a);
        let (rb, pb) = root(&mut parent, &mut parity, b);
        let smaller = tree_size[ra as usize].min(tree_size[rb as usize]);
        if ra == rb || net.abs() < TREE_MIN_WEIGHT_PER_POINT * smaller as f64 {
            continue;
        }
        let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
        parent[hi as usize] = lo;
        parity[hi as usize] = pa ^ pb ^ (net < 0.0);
        tree_size[lo as usize] += tree_size[hi as usize];
    }
    let relative: Vec<(u32, bool)> = (0..count as u32).map(|c| root(&mut parent, &mut parity, c)).collect();
    // Per tree, the points its relative signs would flip; flipping the tree instead flips the rest.
    let (mut flipped, mut total) = (vec![0usize; count], vec![0usize; count]);
    for (c, &(r, p)) in relative.iter().enumerate() {
        total[r as usize] += size[c];
        if p {
            flipped[r as usize] += size[c];
        }
    }
    let turn: Vec<bool> = (0..count).map(|r| 2 * flipped[r] > total[r]).collect();
    for (v, &l) in unit.iter_mut().zip(&labels) {
        let (r, p) = relative[l as usize];
        if p ^ turn[r as usize] {
            *v = [-v[0], -v[1], -v[2]];
        }
    }
    Ok(number_in_order(labels.iter().map(|&l| relative[l as usize].0), count))
}

/// What [`stack_flips`] returns: the normals, the agreement and the relation weight per point,
/// and the tree labels of [`tree_signs`] (empty where the rounds did not run).
pub type StackResult = (Vec<Vec3>, Vec<f64>, Vec<f64>, Vec<i64>);

/// The whole pass on `unit`: the relations and, when at least `min_broken` across relations
/// are broken and at least `min_across` points have a face across (as [`across_share`] counts
/// them: a stack, not a single surface with a few thin parts), the flip rounds and (on a clean
/// cloud) the tree signs, then the agreement (see [`agreement`]) of the result.
#[allow(clippy::too_many_arguments)]
pub fn stack_flips(
    points: &[Vec3],
    unit: &[Vec3],
    knn: &[i64],
    m: usize,
    relation: &RelationParams,
    rounds: &RoundParams,
    min_broken: usize,
    min_across: usize,
) -> Result<StackResult> {
    let (mut same, across) = relations(points, unit, knn, m, relation)?;
    let broken = across.iter().filter(|e| !kept(unit, e, false)).count();
    let mut has_across = vec![false; points.len()];
    for e in &across {
        has_across[e[0] as usize] = true;
    }
    let with_across = has_across.iter().filter(|&&has| has).count();
    let mut out = unit.to_vec();
    let mut trees = Vec::new();
    if broken >= min_broken && with_across >= min_across {
        if rounds.clean {
            // The surest same-sheet relations join pieces first (see `sheet_pieces`): by depth,
            // the offset along the first point's normal, ties by the pair.
            // (A depth >= 0 orders as its bits do.)
            let depth = |e: &[u32; 2]| dot(unit[e[0] as usize], sub(points[e[1] as usize], points[e[0] as usize])).abs();
            let mut keyed: Vec<(u64, [u32; 2])> = same.par_iter().map(|e| (depth(e).to_bits(), *e)).collect();
            keyed.par_sort_unstable();
            same = keyed.into_iter().map(|(_, e)| e).collect();
        }
        flip_rounds(&mut out, &same, &across, rounds)?;
        if rounds.clean {
            trees = tree_signs(&mut out, &same, &across, rounds.across_weight)?;
        }
    }
    let (share, weight) = agreement(&out, &same, &across, rounds.across_weight);
    Ok((out, share, weight, trees))
}

/// Share of the points that have an across relation (a parallel face beyond a clear gap, see
/// [`relations`]) under the directions of `unit`: most points of a stack of sheets whose
/// directions are right, few of a single surface.
pub fn across_share(points: &[Vec3], unit: &[Vec3], knn: &[i64], m: usize, p: &RelationParams) -> Result<f64> {
    let n = points.len();
    check_relation_inputs("across_share", n, unit, knn, m)?;
    // Only whether each point has an across pair counts: no lists kept.
    let with_across = (0..n)
        .into_par_iter()
        .map_init(
            || (Vec::new(), Vec::new()),
            |(same, across), i| {
                same.clear();
                across.clear();
                point_relations(points, unit, &knn[i * m + 1..(i + 1) * m], i, p, same, across);
                !across.is_empty()
            },
        )
        .filter(|&has| has)
        .count();
    Ok(with_across as f64 / n.max(1) as f64)
}

/// Candidate planes come from pairs of this many nearest neighbours.
pub const SHEET_CANDIDATES: usize = 8;

/// Own-sheet normals: per point the plane through it that holds the most of its neighbours
/// within `band` times its 4th-neighbour distance (planes through pairs of its
/// `SHEET_CANDIDATES` nearest neighbours), refitted by PCA over the neighbours within twice
/// the band. Where sheets are stacked closer than a neighbourhood, a smooth fit (jets) over
/// all neighbours mixes sheets; this one follows the point's own. Returns the unit normals
/// and the share of neighbours the best plane holds, and with `reference` (unit normals) the
/// share their planes hold (0 without). `knn` row-major, `m` columns, the point itself first.
pub fn sheet_normals(
    points: &[Vec3],
    knn: &[i64],
    m: usize,
    band: f64,
    reference: Option<&[Vec3]>,
    passes: usize,
    refit: bool,
) -> Result<(Vec<Vec3>, Vec<f64>, Vec<f64>)> {
    let n = points.len();
    if m < SHEET_CANDIDATES + 1 || knn.len() != n * m {
        return Err(DipoleError::InvalidArgument(format!(
            "sheet_normals: knn of {} entries for {n} points and {m} columns (at least {})",
            knn.len(),
            SHEET_CANDIDATES + 1
        )));
    }
    check_indices(knn, n, "knn")?;
    if reference.is_some_and(|r| r.len() != n) {
        return Err(DipoleError::InvalidArgument(format!("reference must have {n} rows")));
    }
    let fits: Vec<(Vec3, f64, f64)> = (0..n)
        .into_par_iter()
        .map_init(
            || (Columns::with_capacity(m), Vec::with_capacity(m)),
            |(offsets, near): &mut (Columns, Vec<Vec3>), i| {
                let row = &knn[i * m + 1..(i + 1) * m];
                offsets.fill(row.iter().map(|&j| sub(points[j as usize], points[i])));
                let h = band * norm(offsets.get(3.min(offsets.len() - 1)));
                let held = |c: Vec3| offsets.count_within(c, h);
                let reference_share = reference.map_or(0.0, |r| held(r[i]) as f64 / offsets.len() as f64);
                let mut best = ([0.0, 0.0, 1.0], -1i64);
                for a in 0..SHEET_CANDIDATES {
                    for b in a + 1..SHEET_CANDIDATES {
                        let (oa, ob) = (offsets.get(a), offsets.get(b));
                        let c = cross(oa, ob);
                        let length = norm(c);
                        if !(length > 0.3 * norm(oa) * norm(ob)) {
                            continue; // nearly collinear: no plane
                        }
                        let c = [c[0] / length, c[1] / length, c[2] / length];
                        let count = held(c) as i64;
                        if count > best.1 {
                            best = (c, count);
                        }
                    }
                }
                if best.1 < 0 {
                    return ([0.0, 0.0, 1.0], 0.0, reference_share);
                }
                let share = best.1 as f64 / offsets.len() as f64;
                if !refit {
                    return (best.0, share, reference_share);
                }
                // PCA over the point (the origin of the offsets) and the neighbours near the best plane
                // (gathered once: the scatter reads them twice).
                offsets.within_into(best.0, 2.0 * h, near);
                near.push([0.0, 0.0, 0.0]);
                let (_, scatter) = centroid_and_scatter(near.iter().copied());
                let (_, vectors) = sym_eigen3(scatter);
                (vectors[0], share, reference_share)
            },
        )
        .collect();
    let mut normals = Vec::with_capacity(n);
    let mut share = Vec::with_capacity(n);
    let mut reference_share = Vec::with_capacity(n);
    for (v, s, r) in fits {
        normals.push(v);
        share.push(s);
        reference_share.push(r);
    }
    for _ in 0..passes {
        normals = consistent_sheets(points, knn, m, band, &normals);
    }
    Ok((normals, share, reference_share))
}

/// Largest angle between a candidate plane's normal and the normal of a neighbour it holds
/// for that neighbour to count in `consistent_sheets` (cos 25 degrees).
const SHEET_AGREEMENT: f64 = 0.906;

/// One pass that makes own-sheet normals agree along each sheet: per point, among its own
/// normal and its `SHEET_CANDIDATES` nearest neighbours', the one whose plane holds the most neighbours that have (nearly)
/// that normal too, refitted by PCA as in `sheet_normals`. Between stacked sheets a plane across
/// them (through points of two sheets) can hold as many neighbours as the point's own sheet,
/// but those neighbours' own normals disagree with it: on one spacing between sheets this
/// brought the normals more than 30 degrees off from 14% to 4% (slabs) and 23% to 7% (fins).
fn consistent_sheets(points: &[Vec3], knn: &[i64], m: usize, band: f64, normals: &[Vec3]) -> Vec<Vec3> {
    (0..points.len())
        .into_par_iter()
        .map_init(
            || (Columns::with_capacity(m), Columns::with_capacity(m), Vec::with_capacity(m)),
            |(offsets, near_normals, near): &mut (Columns, Columns, Vec<Vec3>), i| {
                let row = &knn[i * m + 1..(i + 1) * m];
                // The row's offsets and normals gathered once, as columns (each candidate reads
                // them all, in a loop the compiler vectorises).
                offsets.fill(row.iter().map(|&j| sub(points[j as usize], points[i])));
                near_normals.fill(row.iter().map(|&j| normals[j as usize]));
                let h = band * norm(offsets.get(3.min(offsets.len() - 1)));
                let mut best = (normals[i], -1i64);
                // Candidates: its own normal and those of its nearest neighbours (the most likely
                // on its sheet; all 30 found the same planes at three times the cost).
                let nearest = (0..SHEET_CANDIDATES.min(near_normals.len())).map(|a| near_normals.get(a));
                for c in std::iter::once(normals[i]).chain(nearest) {
                    let count = offsets.count_agreeing(c, h, near_normals, SHEET_AGREEMENT) as i64;
                    if count > best.1 {
                        best = (c, count);
                    }
                }
                offsets.within_into(best.0, 2.0 * h, near);
                near.push([0.0, 0.0, 0.0]);
                let (_, scatter) = centroid_and_scatter(near.iter().copied());
                let (_, vectors) = sym_eigen3(scatter);
                vectors[0]
            },
        )
        .collect()
}

/// Vectors stored as three coordinate columns, so that counts over them vectorise.
struct Columns {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
}

impl Columns {
    fn with_capacity(m: usize) -> Self {
        Self { x: Vec::with_capacity(m), y: Vec::with_capacity(m), z: Vec::with_capacity(m) }
    }

    fn fill(&mut self, vectors: impl ExactSizeIterator<Item = Vec3>) {
        let n = vectors.len();
        for c in [&mut self.x, &mut self.y, &mut self.z] {
            c.clear();
            c.resize(n, 0.0);
        }
        let columns = self.x.iter_mut().zip(self.y.iter_mut()).zip(self.z.iter_mut());
        for (((x, y), z), v) in columns.zip(vectors) {
            (*x, *y, *z) = (v[0], v[1], v[2]);
        }
    }

    fn len(&self) -> usize {
        self.x.len()
    }

    fn get(&self, a: usize) -> Vec3 {
        [self.x[a], self.y[a], self.z[a]]
    }

    /// The vectors `o` with `|c . o| < limit` (the same sums as `dot`), in order, into `out`.
    fn within_into(&self, c: Vec3, limit: f64, out: &mut Vec<Vec3>) {
        // Every vector is written and only the kept ones advance: no pushes, no branches.
        out.clear();
        out.resize(self.len(), [0.0; 3]);
        let mut kept = 0;
        for ((x, y), z) in self.x.iter().zip(&self.y).zip(&self.z) {
            out[kept] = [*x, *y, *z];
            kept += usize::from((c[0] * x + c[1] * y + c[2] * z).abs() < limit);
        }
        out.truncate(kept);
    }

    /// How many vectors `o` have `|c . o| < h` (the same sums as `dot`, term for term).
    fn count_within(&self, c: Vec3, h: f64) -> usize {
        let mut count = 0;
        for ((x, y), z) in self.x.iter().zip(&self.y).zip(&self.z) {
            count += usize::from((c[0] * x + c[1] * y + c[2] * z).abs() < h);
        }
        count
    }

    /// How many vectors `o` have `|c . o| < h` while the matching vector `n` of `normals` has
    /// `|c . n| > agreement`.
    fn count_agreeing(&self, c: Vec3, h: f64, normals: &Columns, agreement: f64) -> usize {
        let mut count = 0;
        // Zipped slices rather than indices: no bounds checks, so the loop vectorises.
        let offsets = self.x.iter().zip(&self.y).zip(&self.z);
        let along = normals.x.iter().zip(&normals.y).zip(&normals.z);
        for (((x, y), z), ((nx, ny), nz)) in offsets.zip(along) {
            let height = (c[0] * x + c[1] * y + c[2] * z).abs();
            let along = (c[0] * nx + c[1] * ny + c[2] * nz).abs();
            count += usize::from((height < h) & (along > agreement));
        }
        count
    }
}

/// Unoriented PCA normals over each point's `k` nearest points (itself included), as
/// `jet::estimate_normals` with `NormalMethod::Pca` gives them (up to the order of the sums),
/// for wide neighbourhoods (`k` = 200 for `dipole_rs.stacks.wide_sheet_normals`). The search
/// is a radius search per point from the distance to the last neighbour of its row of `guide`
/// (`m` columns, the point itself first), scaled as on a surface: no heap and no sort, which
/// take most of a kNN search's time at this k.
///
/// With `every > 1` the fits are made at the points whose index is a multiple of `every` (a
/// sample), and every point takes the normal of the first sample point in its row of `guide`
/// (itself where it has none): neighbourhoods of `k` points that overlap nearly whole have
/// nearly one normal, at `1 / every` of the cost.
pub fn wide_normals(points: &[Vec3], guide: &[i64], m: usize, k: usize, every: usize) -> Result<Vec<Vec3>> {
    let n = points.len();
    if m < 2 || guide.len() != n * m || k < 3 || every == 0 {
        return Err(DipoleError::InvalidArgument(format!(
            "wide_normals: guide of {} entries for {n} points and {m} columns (at least 2), k = {k} (at least 3), \
             every = {every} (at least 1)",
            guide.len()
        )));
    }
    check_indices(guide, n, "guide")?;
    let index = PointIndex::new(points);
    // On a surface the k-th distance grows as sqrt(k); a little over it, so that one search
    // usually holds k points.
    let scale = RADIUS_MARGIN * k as f64 / m as f64;
    let fit = |(found, local): &mut (Vec<(f64, u32)>, Vec<Vec3>), i: usize| {
        let far = sub(points[guide[i * m + m - 1] as usize], points[i]);
        index.nearest_unordered(&points[i], k, scale * dot(far, far), found);
        // `normal_at` reads its finer scale from the nearest half.
        let half = found.len() / 2;
        if half > 0 && half < found.len() {
            found.select_nth_unstable_by(half - 1, by_distance_then_index);
        }
        local.clear();
        local.extend(found.iter().map(|&(_, j)| points[j as usize]));
        normal_at(points[i], local, NormalMethod::Pca)
    };
    let init = || (Vec::with_capacity(2 * k), Vec::with_capacity(k));
    if every == 1 {
        return Ok(crate::knn::map_in_spatial_order(points, init, fit));
    }
    let source: Vec<usize> = (0..n)
        .map(|i| guide[i * m..(i + 1) * m].iter().map(|&j| j as usize).find(|j| j % every == 0).unwrap_or(i))
        .collect();
    let mut fitted = vec![false; n];
    for &s in &source {
        fitted[s] = true;
    }
    let at: Vec<usize> = (0..n).filter(|&i| fitted[i]).collect();
    let mut normal = vec![[0.0; 3]; n];
    let normals: Vec<Vec3> = at.par_iter().map_init(init, |state, &i| fit(state, i)).collect();
    for (&i, v) in at.iter().zip(normals) {
        normal[i] = v;
    }
    Ok(source.iter().map(|&s| normal[s]).collect())
}

/// [`wide_normals`]' first radius, in squared k-th distances as a surface would give them.
const RADIUS_MARGIN: f64 = 1.3;

/// Own-sheet smoothing: `passes` times, every unit normal is replaced by the normalised sum of
/// itself and the (sign-aligned) normals of its neighbours on its own sheet: those within
/// `band` times its 4th-neighbour distance of its tangent plane and with `|n_i . n_j| >=
/// parallel`. A neighbour on the next sheet of a stack (a spacing or more off the plane) does
/// not count. `knn` row-major, `m` columns, the point itself first.
pub fn own_sheet_smoothing(
    points: &[Vec3],
    normals: &[Vec3],
    knn: &[i64],
    m: usize,
    band: f64,
    parallel: f64,
    passes: usize,
) -> Result<Vec<Vec3>> {
    let n = points.len();
    if m < 2 || knn.len() != n * m || normals.len() != n {
        return Err(DipoleError::InvalidArgument(format!(
            "own_sheet_smoothing: {} normals and knn of {} entries for {n} points and {m} columns (at least 2)",
            normals.len(),
            knn.len()
        )));
    }
    check_indices(knn, n, "knn")?;
    let width: Vec<f64> = (0..n)
        .map(|i| band * norm(sub(points[knn[i * m + 4.min(m - 1)] as usize], points[i])))
        .collect();
    let mut unit = normals.to_vec();
    for _ in 0..passes {
        unit = (0..n)
            .into_par_iter()
            .map(|i| {
                let own = unit[i];
                let mut sum = own;
                for &j in &knn[i * m + 1..(i + 1) * m] {
                    let j = j as usize;
                    let height = dot(sub(points[j], points[i]), own).abs();
                    let cos = dot(unit[j], own);
                    if height < width[i] && cos.abs() >= parallel {
                        let s = cos.signum();
                        sum = [sum[0] + s * unit[j][0], sum[1] + s * unit[j][1], sum[2] + s * unit[j][2]];
                    }
                }
                // The point's own normal keeps the sum non-zero (aligned terms only add to it).
                let length = norm(sum);
                [sum[0] / length, sum[1] / length, sum[2] / length]
            })
            .collect();
    }
    Ok(unit)
}

/// Per point, the weighted share of its relations that the signs of `unit` keep, as a value
/// in [-1, 1] (1: all kept, -1: all broken), and the total weight; 0 and 0 without relations.
pub fn agreement(unit: &[Vec3], same: &[[u32; 2]], across: &[[u32; 2]], across_weight: f64) -> (Vec<f64>, Vec<f64>) {
    let n = unit.len();
    let mut signed = vec![0.0f64; n];
    let mut total = vec![0.0f64; n];
    for (e, same_sheet, weight) in weighted(same, across, across_weight) {
        let value = if kept(unit, e, same_sheet) { weight } else { -weight };
        for end in [e[0] as usize, e[1] as usize] {
            signed[end] += value;
            total[end] += weight;
        }
    }
    let share = signed.iter().zip(&total).map(|(&s, &t)| if t > 0.0 { s / t } else { 0.0 }).collect();
    (share, total)
}

#[cfg(test)]
mod tests {
    #[test]
    fn own_sheet_smoothing_averages_along_a_sheet_but_not_across_the_next() {
        // Two parallel grids one step apart, each normal tilted by a different amount: the
        // smoothing brings each sheet's normals towards its mean and leaves the other out.
        let mut points = Vec::new();
        let mut normals = Vec::new();
        for (sheet, z) in [0.0, 1.0].iter().enumerate() {
            for a in 0..12 {
                for b in 0..12 {
                    points.push([a as f64 * 0.5, b as f64 * 0.5, *z]);
                    let tilt = 0.3 * (((a * 7 + b * 3 + sheet) % 5) as f64 - 2.0) / 2.0;
                    let sign = if (a + b) % 2 == 0 { 1.0 } else { -1.0 }; // signs do not matter
                    let v = [tilt, 0.0, 1.0];
                    let l = norm(v);
                    normals.push([sign * v[0] / l, sign * v[1] / l, sign * v[2] / l]);
                }
            }
        }
        let n = points.len();
        let m = 13;
        let mut knn = Vec::with_capacity(n * m);
        for i in 0..n {
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&a, &b| norm(sub(points[a], points[i])).total_cmp(&norm(sub(points[b], points[i]))).then(a.cmp(&b)));
            knn.extend(order[..m].iter().map(|&j| j as i64));
        }
        let off = |u: &[Vec3]| u.iter().map(|v| 1.0 - v[2].abs()).sum::<f64>() / u.len() as f64;
        let smoothed = own_sheet_smoothing(&points, &normals, &knn, m, 0.6, 0.8, 2).unwrap();
        assert!(off(&smoothed) < 0.5 * off(&normals), "{} -> {}", off(&normals), off(&smoothed));
        // Signs are kept: each smoothed normal lies on its input's side.
        assert!(smoothed.iter().zip(&normals).all(|(a, b)| dot(*a, *b) > 0.0));
        // With no band (no neighbour is on the sheet), nothing changes.
        let same = own_sheet_smoothing(&points, &normals, &knn, m, 0.0, 0.8, 2).unwrap();
        assert!(same.iter().zip(&normals).all(|(a, b)| norm(sub(*a, *b)) < 1e-12));
        // The next sheet, half a step away (among the nearest neighbours) and tilted by 30
        // degrees (parallel enough to count), does not reach the flat sheet's normals.
        let stacked: Vec<Vec3> = points.iter().map(|p| [p[0], p[1], 0.5 * p[2]]).collect();
        let tilted: Vec<Vec3> = stacked.iter().map(|p| if p[2] > 0.0 { [0.5, 0.0, 0.866] } else { [0.0, 0.0, 1.0] }).collect();
        let mut near = Vec::with_capacity(n * m);
        for i in 0..n {
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&a, &b| norm(sub(stacked[a], stacked[i])).total_cmp(&norm(sub(stacked[b], stacked[i]))).then(a.cmp(&b)));
            near.extend(order[..m].iter().map(|&j| j as i64));
        }
        assert!((0..n).any(|i| near[i * m + 1..(i + 1) * m].iter().any(|&j| (stacked[j as usize][2] > 0.0) != (stacked[i][2] > 0.0))));
        let kept = own_sheet_smoothing(&stacked, &tilted, &near, m, 0.6, 0.8, 2).unwrap();
        let flat = (0..n).filter(|&i| stacked[i][2] == 0.0);
        assert!(flat.map(|i| norm(sub(kept[i], tilted[i]))).all(|d| d < 1e-9));
        assert!(own_sheet_smoothing(&points, &normals, &knn[..n * m - 1], m, 0.6, 0.8, 1).is_err());
        let mut bad = knn.clone();
        bad[5] = n as i64;
        assert!(own_sheet_smoothing(&points, &normals, &bad, m, 0.6, 0.8, 1).is_err());
    }

    use super::*;

    fn stack(flip_sheet: Option<usize>) -> (Vec<Vec3>, Vec<Vec3>) {
        let mut points = Vec::new();
        let mut normals = Vec::new();
        for (s, z) in [(-1.0, 0.0), (1.0, 1.5), (-1.0, 3.0), (1.0, 4.5)].iter().enumerate().map(|(i, v)| (i, *v)) {
            let (sign, level) = z;
            for x in 0..20 {
                for y in 0..20 {
                    points.push([x as f64, y as f64, level]);
                    let sign = if flip_sheet == Some(s) { -sign } else { sign };
                    normals.push([0.0, 0.0, sign]);
                }
            }
        }
        (points, normals)
    }

    fn brute_knn(points: &[Vec3], m: usize) -> Vec<i64> {
        let mut out = Vec::new();
        for p in points {
            let mut d: Vec<(f64, usize)> =
                points.iter().enumerate().map(|(j, q)| (dot(sub(*q, *p), sub(*q, *p)), j)).collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            out.extend(d[..m].iter().map(|&(_, j)| j as i64));
        }
        out
    }

    #[test]
    fn wide_normals_are_the_pca_normals_of_the_k_nearest() {
        use crate::jet::estimate_normals;
        // A jittered stack: no ties at the k-th distance.
        let (mut points, _) = stack(None);
        let mut s = 7u64;
        for p in &mut points {
            for c in p.iter_mut() {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                *c += 0.05 * ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5);
            }
        }
        let index = PointIndex::new(&points);
        let expected = estimate_normals(&points, &index, 60, NormalMethod::Pca).unwrap().normals;
        for m in [5, 20] {
            let guide = brute_knn(&points, m);
            let wide = wide_normals(&points, &guide, m, 60, 1).unwrap();
            for (a, b) in wide.iter().zip(&expected) {
                assert!(dot(*a, *b).abs() > 1.0 - 1e-9, "{a:?} against {b:?}");
            }
            // Sampled: each point has the normal of the first point of its row whose index is
            // a multiple of 3 (itself where none is).
            let sampled = wide_normals(&points, &guide, m, 60, 3).unwrap();
            for (i, v) in sampled.iter().enumerate() {
                let row = &guide[i * m..(i + 1) * m];
                let source = row.iter().map(|&j| j as usize).find(|j| j % 3 == 0).unwrap_or(i);
                assert!(dot(*v, expected[source]).abs() > 1.0 - 1e-9, "point {i}");
            }
        }
        assert!(wide_normals(&points, &[0, 1], 2, 60, 1).is_err());
        assert!(wide_normals(&points, &vec![points.len() as i64; points.len() * 2], 2, 60, 1).is_err());
        assert!(wide_normals(&points, &brute_knn(&points, 5), 5, 60, 0).is_err());
    }

    #[test]
    fn a_wrong_sheet_is_flipped_back() {
        let (points, truth) = stack(None);
        let (_, mut given) = stack(Some(1));
        let knn = brute_knn(&points, 31);
        let rp = RelationParams { spacing: 1.0, parallel: 0.9, same_sheet: 0.3, gap: 0.6, reach: 3.0, lateral: 1.2 };
        let (same, across) = relations(&points, &given, &knn, 31, &rp).unwrap();
        assert!(!same.is_empty() && !across.is_empty());
        let params = RoundParams { across_weight: 3.0, broken_share: 0.65, min_gain: 5.0, per_round: 4, max_rounds: 100, clean: true };
        let (before, weight) = agreement(&given, &same, &across, 3.0);
        flip_rounds(&mut given, &same, &across, &params).unwrap();
        assert_eq!(given, truth);
        let (after, _) = agreement(&given, &same, &across, 3.0);
        assert!(weight.iter().all(|&w| w > 0.0));
        let related = weight.iter().map(|&w| w > 0.0);
        assert!(after.iter().zip(related).all(|(&a, r)| !r || a == 1.0) && before.iter().any(|&a| a < 1.0));
    }

    #[test]
    fn sheet_normals_follow_each_sheet_of_a_tight_stack() {
        // Sheets two grid steps apart: every neighbourhood spans three of them.
        let (points, truth) = stack(None);
        let points: Vec<Vec3> = points.iter().map(|p| [0.5 * p[0], 0.5 * p[1], p[2] / 1.5]).collect();
        let knn = brute_knn(&points, 31);
        let (normals, share, truth_share) = sheet_normals(&points, &knn, 31, 0.2, Some(&truth), 2, true).unwrap();
        assert!(truth_share.iter().zip(&share).all(|(t, s)| t >= s));
        // Without the refit, the shares are the same.
        let (_, unrefitted, _) = sheet_normals(&points, &knn, 31, 0.2, Some(&truth), 0, false).unwrap();
        assert_eq!(unrefitted, share);
        let right = normals.iter().zip(&truth).filter(|(n, t)| dot(**n, **t).abs() > 0.99).count();
        assert!(right as f64 >= 0.99 * points.len() as f64, "{right} of {} right", points.len());
        assert!(share.iter().all(|&s| s > 0.2 && s <= 1.0));
        assert!(sheet_normals(&points, &knn[..30], 31, 0.2, None, 0, true).is_err());
        assert!(sheet_normals(&points, &knn, 31, 0.2, Some(&truth[..5]), 0, true).is_err());
    }

    #[test]
    fn pieces_keep_the_ends_of_an_across_relation_apart() {
        // A chain of agreeing same-sheet relations 0-1-2-3 round a tip, and 0 across from 3.
        let unit = vec![[0.0, 0.0, 1.0]; 4];
        let same = [[0, 1], [1, 2], [2, 3]];
        let joined = sheet_pieces(&unit, &same, &[]).unwrap();
        assert!(joined.iter().all(|&l| l == 0));
        let apart = sheet_pieces(&unit, &same, &[[0, 3]]).unwrap();
        assert_ne!(apart[0], apart[3]);
        assert_eq!(apart[0], apart[1]); // the surest (first) relations still join
        assert!(sheet_pieces(&unit, &[[0, 9]], &[]).is_err());
    }

    #[test]
    fn runs_of_a_stack_join_up_in_the_tree() {
        // Eight sheets one step apart (four plates, alternating signs); sheets 5-7 are a run
        // the wrong way round, so sheets 4 and 5 each have half their across relations broken.
        let mut points = Vec::new();
        let mut truth = Vec::new();
        for sheet in 0..8 {
            for x in 0..12 {
                for y in 0..12 {
                    points.push([x as f64, y as f64, 1.5 * sheet as f64]);
                    truth.push([0.0, 0.0, if sheet % 2 == 0 { -1.0 } else { 1.0 }]);
                }
            }
        }
        let mut given: Vec<Vec3> =
            truth.iter().enumerate().map(|(i, &t)| if i >= 5 * 144 { [0.0, 0.0, -t[2]] } else { t }).collect();
        let knn = brute_knn(&points, 31);
        let rp = RelationParams { spacing: 1.0, parallel: 0.9, same_sheet: 0.3, gap: 0.6, reach: 3.0, lateral: 1.2 };
        let (same, across) = relations(&points, &given, &knn, 31, &rp).unwrap();
        let params = RoundParams { across_weight: 3.0, broken_share: 0.65, min_gain: 5.0, per_round: 4, max_rounds: 100, clean: true };
        flip_rounds(&mut given, &same, &across, &params).unwrap();
        assert_ne!(given, truth, "the rounds alone leave the run");
        let trees = tree_signs(&mut given, &same, &across, 3.0).unwrap();
        assert_eq!(given, truth);
        assert!(trees.iter().all(|&t| t == 0));
    }

    #[test]
    fn a_large_piece_is_not_flipped_for_a_few_relations_at_its_rim() {
        // Pieces A (200 points) and B (50), both up, with three across relations between them
        // (all broken): both are candidates by their share, but a gain of 9 is too little to
        // turn 200 points; B, for which it is enough, is the one flipped.
        let mut unit: Vec<Vec3> = vec![[0.0, 0.0, 1.0]; 250];
        let mut same: Vec<[u32; 2]> = (0..199).map(|i| [i, i + 1]).collect();
        same.extend((200..249).map(|i| [i, i + 1]));
        let across = [[0, 200], [1, 201], [2, 202]];
        let params = RoundParams { across_weight: 3.0, broken_share: 0.65, min_gain: 5.0, per_round: 4, max_rounds: 100, clean: false };
        flip_rounds(&mut unit, &same, &across, &params).unwrap();
        assert!(unit[..200].iter().all(|v| v[2] > 0.0), "A keeps its sign");
        assert!(unit[200..].iter().all(|v| v[2] < 0.0), "B is flipped");
    }

    #[test]
    fn a_tie_too_weak_for_the_tree_it_joins_sets_no_sign() {
        // Two large pieces, A (200 points, up) and B (100, down), tied only through a piece
        // C of 3 points (down): strongly to A (five across relations kept, net 15), weakly to
        // B (two broken, net -6). Through C the tree would turn B over; the weak tie may not
        // decide a tree of 100 points (the clean teapot's lid, turned by such a piece).
        let mut unit: Vec<Vec3> = (0..303).map(|i| if i < 200 { [0.0, 0.0, 1.0] } else { [0.0, 0.0, -1.0] }).collect();
        let given = unit.clone();
        let mut same: Vec<[u32; 2]> = (0..199).map(|i| [i, i + 1]).collect();
        same.extend((200..299).map(|i| [i, i + 1]));
        same.extend([[300, 301], [301, 302]]);
        let mut across: Vec<[u32; 2]> = (0..5).map(|i| [10 * i, 300 + i % 3]).collect();
        across.extend([[250, 300], [260, 301]]);
        tree_signs(&mut unit, &same, &across, 3.0).unwrap();
        assert_eq!(unit, given);
        // A tie as strong as B is large does join it: 40 broken across relations, net -120.
        across.extend((0..38).map(|i| [200 + 2 * i, 300 + i % 3]));
        tree_signs(&mut unit, &same, &across, 3.0).unwrap();
        assert!(unit[200..300].iter().all(|v| v[2] > 0.0), "B is turned to agree with its ties");
        assert!(unit[..200].iter().all(|v| v[2] > 0.0));
    }

    #[test]
    fn the_rounds_run_only_where_enough_points_have_a_face_across() {
        let (points, truth) = stack(None);
        let (_, given) = stack(Some(1));
        let knn = brute_knn(&points, 31);
        let rp = RelationParams { spacing: 1.0, parallel: 0.9, same_sheet: 0.3, gap: 0.6, reach: 3.0, lateral: 1.2 };
        let params = RoundParams { across_weight: 3.0, broken_share: 0.65, min_gain: 5.0, per_round: 4, max_rounds: 100, clean: true };
        let with_across = (across_share(&points, &given, &knn, 31, &rp).unwrap() * points.len() as f64).round() as usize;
        assert!(with_across > points.len() / 2);
        let (out, _, _, trees) = stack_flips(&points, &given, &knn, 31, &rp, &params, 1, with_across).unwrap();
        assert_eq!(out, truth);
        assert_eq!(trees.len(), points.len());
        // One point more than have a face across: no rounds, no trees, the agreement still read.
        let (out, share, weight, trees) = stack_flips(&points, &given, &knn, 31, &rp, &params, 1, with_across + 1).unwrap();
        assert_eq!(out, given);
        assert!(trees.is_empty());
        assert!(weight.iter().all(|&w| w > 0.0) && share.iter().any(|&a| a < 1.0));
    }

    #[test]
    fn across_share_sees_a_stack_and_not_a_sheet() {
        let (points, truth) = stack(None);
        let knn = brute_knn(&points, 31);
        let rp = RelationParams { spacing: 1.0, parallel: 0.9, same_sheet: 0.3, gap: 0.6, reach: 3.0, lateral: 1.2 };
        assert!(across_share(&points, &truth, &knn, 31, &rp).unwrap() > 0.9);
        let sheet = &points[..400];
        let knn = brute_knn(sheet, 31);
        assert_eq!(across_share(sheet, &truth[..400], &knn, 31, &rp).unwrap(), 0.0);
        assert!(across_share(sheet, &truth[..400], &knn[..31], 31, &rp).is_err());
    }

    #[test]
    fn bad_relations_are_errors_not_panics() {
        let mut unit = vec![[0.0, 0.0, 1.0]; 3];
        let params = RoundParams { across_weight: 3.0, broken_share: 0.65, min_gain: 5.0, per_round: 4, max_rounds: 3, clean: true };
        assert!(flip_rounds(&mut unit, &[[0, 7]], &[], &params).is_err());
        let rp = RelationParams { spacing: 1.0, parallel: 0.9, same_sheet: 0.3, gap: 0.6, reach: 3.0, lateral: 1.2 };
        assert!(relations(&[[0.0; 3]; 3], &unit, &[0, 1, 9, 1, 0, 2, 2, 1, 0], 3, &rp).is_err());
    }
}

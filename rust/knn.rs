//! k-nearest neighbours over a static cloud (kiddo's immutable kd-tree, which copes with any
//! number of duplicate points).

use std::num::NonZero;

use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use rayon::prelude::*;

use crate::error::{DipoleError, Result};
use crate::linalg::{norm, sub};

/// Checks that every entry of a neighbour table (`name`, as the error says it) indexes one of
/// `n` points.
pub fn check_indices(indices: &[i64], n: usize, name: &str) -> Result<()> {
    match indices.iter().find(|&&j| j < 0 || j as usize >= n) {
        Some(&bad) => Err(DipoleError::InvalidArgument(format!("{name} holds {bad}, outside 0..{n}"))),
        None => Ok(()),
    }
}

/// Answers of up to this many points kiddo keeps in a sorted vector (its `MAX_VEC_RESULT_SIZE`).
const KIDDO_SORTED_MAX: usize = 20;

pub struct PointIndex {
    /// Leaves of 16 points: about 10% less CPU than 32 for 20-50 neighbours at 1M points
    /// (process time of jet normals, k = 20 and 50), 64 no better.
    tree: ImmutableKdTree<f64, u32, 3, 16>,
    len: usize,
}

impl PointIndex {
    /// # Panics
    /// On more than `u32::MAX` points (callers validate sizes first).
    pub fn new(points: &[[f64; 3]]) -> Self {
        assert!(points.len() < u32::MAX as usize, "too many points for u32 indices");
        Self { tree: ImmutableKdTree::new_from_slice(points), len: points.len() }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The `k` nearest points to `query` as `(squared distance, index)`, nearest first, ties
    /// broken by index so that the answer never depends on traversal order.
    pub fn nearest(&self, query: &[f64; 3], k: usize, out: &mut Vec<(f64, u32)>) {
        out.clear();
        let k = k.min(self.len);
        let Some(k) = NonZero::new(k) else { return };
        // kiddo sorts small answers as it collects them; a larger one comes from a heap, whose
        // own sort the one below (which breaks ties) makes redundant.
        let sorted = k.get() <= KIDDO_SORTED_MAX;
        let found = self.tree.nearest_n_within::<SquaredEuclidean>(query, f64::INFINITY, k, sorted);
        out.extend(found.into_iter().map(|nb| (nb.distance, nb.item)));
        out.sort_unstable_by(by_distance_then_index);
    }

    /// The `k` nearest points to `query` as `(squared distance, index)` in no particular order
    /// (the same set as [`PointIndex::nearest`], ties at the k-th distance broken by index), by
    /// radius searches from `radius2`, a guess at the k-th squared distance that is grown until
    /// the ball holds `k` points. Without a heap or a sort, about a third cheaper than
    /// `nearest` at k = 200 when the guess is close.
    pub fn nearest_unordered(&self, query: &[f64; 3], k: usize, radius2: f64, out: &mut Vec<(f64, u32)>) {
        let k = k.min(self.len);
        out.clear();
        if k == 0 {
            return;
        }
        let mut r2 = radius2;
        for _ in 0..RADIUS_GROWTHS {
            if !(r2 > 0.0 && r2.is_finite()) {
                break;
            }
            if self.nearest_in_ball(query, k, r2, out) {
                return;
            }
            r2 *= 4.0;
        }
        // A guess of zero (duplicates) or one far too small: the heap search finds the k-th
        // distance, and the ball of that radius (its boundary included: every point tied there)
        // gives the nearest k by index as above. The heap's own choice among tied points
        // depends on the traversal, which would make a row depend on where a parallel split
        // put its query.
        self.nearest(query, k, out);
        if let Some(&(kth, _)) = out.last() {
            self.nearest_in_ball(query, k, kth, out);
        }
    }

    /// Whether the ball of squared radius `radius2` around `query` (its boundary included)
    /// holds `k` points; if so, `out` gets the nearest `k` of them (ties by index), unordered,
    /// and otherwise stays as it was.
    fn nearest_in_ball(&self, query: &[f64; 3], k: usize, radius2: f64, out: &mut Vec<(f64, u32)>) -> bool {
        let found = self.tree.within_unsorted::<SquaredEuclidean>(query, radius2);
        if found.len() < k {
            return false;
        }
        out.clear();
        out.extend(found.into_iter().map(|nb| (nb.distance, nb.item)));
        if out.len() > k {
            out.select_nth_unstable_by(k - 1, by_distance_then_index);
            out.truncate(k);
        }
        true
    }
}

/// Radius searches tried before [`PointIndex::nearest_unordered`] falls back to the heap
/// search (the radius doubles each time).
const RADIUS_GROWTHS: usize = 6;

/// The order of neighbours: nearer first, ties by index.
pub fn by_distance_then_index(a: &(f64, u32), b: &(f64, u32)) -> std::cmp::Ordering {
    a.0.total_cmp(&b.0).then(a.1.cmp(&b.1))
}

/// Point indices in Morton (Z-curve) order: neighbouring queries then walk the same tree
/// nodes, which keeps them in cache. Ties are broken by index, so the order is deterministic.
pub fn spatial_order(points: &[[f64; 3]]) -> Vec<u32> {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    let scale = if extent > 0.0 { ((1u64 << 21) - 1) as f64 / extent } else { 0.0 };
    let spread = |v: u64| {
        // Interleave 21 bits with two zero bits between each.
        let mut x = v & 0x1f_ffff;
        x = (x | x << 32) & 0x1f00000000ffff;
        x = (x | x << 16) & 0x1f0000ff0000ff;
        x = (x | x << 8) & 0x100f00f00f00f00f;
        x = (x | x << 4) & 0x10c30c30c30c30c3;
        (x | x << 2) & 0x1249249249249249
    };
    // Keys and indices apart (12 bytes a point, not 16 plus the 4 of the result): this runs
    // on every point of the largest clouds.
    let keys: Vec<u64> = points
        .par_iter()
        .map(|p| {
            let q = |a: usize| ((p[a] - lo[a]) * scale) as u64;
            spread(q(0)) | spread(q(1)) << 1 | spread(q(2)) << 2
        })
        .collect();
    let mut order: Vec<u32> = (0..points.len() as u32).collect();
    order.par_sort_unstable_by_key(|&i| (keys[i as usize], i));
    order
}

/// k-nearest searches for a run of queries each near the last (Morton order): a query's k-th
/// distance `r` bounds the next one's, as the ball of radius `r + d` around a point `d` away
/// holds the last query's k nearest. One radius search (no heap) then finds the answer: about
/// 30-40% less time than [`PointIndex::nearest`] for 20-80 neighbours. The answers are
/// [`PointIndex::nearest`]'s (ties at the k-th distance broken by index).
#[derive(Default)]
pub struct NearbyQueries {
    found: Vec<(f64, u32)>,
    last: Option<([f64; 3], f64)>,
}

impl NearbyQueries {
    /// The `k` nearest points to `query` as `(squared distance, index)`, nearest first.
    pub fn nearest(&mut self, index: &PointIndex, query: &[f64; 3], k: usize) -> &[(f64, u32)] {
        let guess = match self.last {
            Some((q, r2)) => {
                let (r, d) = (r2.sqrt(), norm(sub(q, *query)));
                // A far jump (between Morton cells): the last radius, grown as needed.
                if d <= r { (r + d) * (r + d) } else { r2 }
            }
            None => 0.0,
        };
        index.nearest_unordered(query, k, guess, &mut self.found);
        self.found.sort_unstable_by(by_distance_then_index);
        self.last = self.found.last().map(|nb| (*query, nb.0));
        &self.found
    }
}

/// Results computed (in Morton order) before they are handed back in input order: bounds the
/// memory the reordering costs to a block instead of a second copy of the whole output.
const SPATIAL_BLOCK: usize = 1 << 18;

/// Runs `f` on every point in Morton order (for cache locality), in parallel over blocks of
/// points, and hands each result to `sink(index, result)` (sequentially, block after block).
pub fn for_each_in_spatial_order<T: Send, S: Send>(
    points: &[[f64; 3]],
    init: impl Fn() -> S + Send + Sync,
    f: impl Fn(&mut S, usize) -> T + Send + Sync,
    mut sink: impl FnMut(usize, T),
) {
    let order = spatial_order(points);
    for block in order.chunks(SPATIAL_BLOCK) {
        let computed: Vec<T> = block.par_iter().map_init(&init, |s, &i| f(s, i as usize)).collect();
        for (&i, v) in block.iter().zip(computed) {
            sink(i as usize, v);
        }
    }
}

/// [`for_each_in_spatial_order`], collecting the results in input order.
pub fn map_in_spatial_order<T: Send + Clone + Default, S: Send>(
    points: &[[f64; 3]],
    init: impl Fn() -> S + Send + Sync,
    f: impl Fn(&mut S, usize) -> T + Send + Sync,
) -> Vec<T> {
    let mut out = vec![T::default(); points.len()];
    for_each_in_spatial_order(points, init, f, |i, v| out[i] = v);
    out
}

/// The kNN graph of a cloud: row `i` of the returned `(n * k)` array holds `i` itself first,
/// then its `k - 1` nearest other points. `k` is clamped to the number of points.
pub fn knn_graph(points: &[[f64; 3]], index: &PointIndex, k: usize) -> (usize, Vec<u32>) {
    let k = k.clamp(1, points.len().max(1));
    // Rows are filled in Morton order (cache-friendly queries), then put back in input order.
    let order = spatial_order(points);
    let mut ordered = vec![0u32; points.len() * k];
    ordered.par_chunks_mut(k).zip(order.par_iter()).for_each_init(NearbyQueries::default, |run, (row, &i)| {
        let i = i as usize;
        let p = &points[i];
        let buf = run.nearest(index, p, k);
        row[0] = i as u32;
        let mut filled = 1;
        for &(_, j) in buf.iter() {
            if j as usize != i && filled < k {
                row[filled] = j;
                filled += 1;
            }
        }
        // Only reached when buf holds fewer than k points, which the kd-tree does only for
        // non-finite coordinates (NaN distances): the old `buf[filled - 1]` then indexed an
        // empty buffer and panicked. Callers reject such clouds; pad with `i` to stay total.
        while filled < k {
            row[filled] = buf.get(filled - 1).map_or(i as u32, |nb| nb.1);
            filled += 1;
        }
    });
    let mut graph = vec![0u32; points.len() * k];
    for (row, &i) in ordered.chunks(k).zip(&order) {
        graph[i as usize * k..(i as usize + 1) * k].copy_from_slice(row);
    }
    (k, graph)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg_cloud(n: usize) -> Vec<[f64; 3]> {
        let mut s = 12345u64;
        let mut next = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n).map(|_| [next(), next(), next()]).collect()
    }

    #[test]
    fn matches_brute_force() {
        let pts = lcg_cloud(800);
        let index = PointIndex::new(&pts);
        let (k, graph) = knn_graph(&pts, &index, 8);
        for i in (0..pts.len()).step_by(7) {
            let mut d: Vec<(f64, usize)> = pts
                .iter()
                .enumerate()
                .map(|(j, q)| ((0..3).map(|a| (q[a] - pts[i][a]).powi(2)).sum(), j))
                .collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let brute: Vec<u32> = d.iter().take(k).map(|x| x.1 as u32).collect();
            assert_eq!(&graph[i * k..(i + 1) * k], &brute[..]);
        }
    }

    #[test]
    fn copes_with_many_duplicates_and_tiny_clouds() {
        let mut pts = vec![[0.5, 0.5, 0.5]; 500];
        pts.extend(lcg_cloud(50));
        let index = PointIndex::new(&pts);
        let (k, graph) = knn_graph(&pts, &index, 10);
        assert_eq!(k, 10);
        assert!(graph.chunks(k).enumerate().all(|(i, row)| row[0] as usize == i));
        let two = [[0.0; 3], [1.0, 0.0, 0.0]];
        let (k, graph) = knn_graph(&two, &PointIndex::new(&two), 30);
        assert_eq!((k, graph), (2, vec![0, 1, 1, 0]));
    }

    #[test]
    fn unordered_search_finds_the_nearest_set_from_any_guess() {
        let mut pts = lcg_cloud(600);
        pts.extend(vec![[0.25, 0.25, 0.25]; 40]); // ties at distance zero
        let index = PointIndex::new(&pts);
        let (mut sorted, mut unordered) = (Vec::new(), Vec::new());
        for i in (0..pts.len()).step_by(11) {
            for &(k, guess) in &[(1usize, 0.01), (30, 0.0), (30, 1e-9), (60, 0.02), (60, 10.0), (700, 0.01)] {
                index.nearest(&pts[i], k, &mut sorted);
                index.nearest_unordered(&pts[i], k, guess, &mut unordered);
                unordered.sort_unstable_by(by_distance_then_index);
                // The same distances; the same points where no tie decides (the heap keeps
                // tied points in the order it meets them).
                let distances = |v: &[(f64, u32)]| v.iter().map(|x| x.0).collect::<Vec<_>>();
                assert_eq!(distances(&sorted), distances(&unordered), "point {i}, k {k}, guess {guess}");
                let mut wider = Vec::new();
                index.nearest(&pts[i], k + 1, &mut wider);
                let m = sorted.len();
                if wider.len() == m || wider[m].0 > wider[m - 1].0 {
                    assert_eq!(sorted, unordered, "point {i}, k {k}, guess {guess}");
                }
            }
        }
        index.nearest_unordered(&pts[0], 0, 0.1, &mut unordered);
        assert!(unordered.is_empty());
    }

    #[test]
    fn nearby_queries_answer_as_the_heap_search_in_any_order() {
        let mut pts = lcg_cloud(700);
        pts.extend(vec![[0.75, 0.25, 0.5]; 30]); // ties at distance zero
        let index = PointIndex::new(&pts);
        let mut sorted = Vec::new();
        // Morton order (near steps), input order (far jumps) and one k after another.
        let morton: Vec<usize> = spatial_order(&pts).into_iter().map(|i| i as usize).collect();
        let input: Vec<usize> = (0..pts.len()).collect();
        for order in [&morton, &input] {
            for &k in &[1usize, 8, 40, 45] {
                let mut run = NearbyQueries::default();
                for &i in order.iter() {
                    index.nearest(&pts[i], k, &mut sorted);
                    let found = run.nearest(&index, &pts[i], k);
                    let distances = |v: &[(f64, u32)]| v.iter().map(|x| x.0).collect::<Vec<_>>();
                    assert_eq!(distances(&sorted), distances(found), "point {i}, k {k}");
                    // The same points where no tie at the k-th distance decides (the heap
                    // keeps tied points in the order it meets them, these by index).
                    let mut wider = Vec::new();
                    index.nearest(&pts[i], k + 1, &mut wider);
                    if wider[k].0 > wider[k - 1].0 {
                        assert_eq!(&sorted[..], found, "point {i}, k {k}");
                    }
                }
            }
        }
    }

    #[test]
    fn graph_rows_do_not_depend_on_the_threads() {
        // A grid: ties at the k-th distance everywhere. Each parallel split starts its own run of
        // nearby queries; the rows must not depend on where the splits fall.
        let pts: Vec<[f64; 3]> =
            (0..30).flat_map(|i| (0..30).map(move |j| [i as f64, j as f64, ((i * j) % 3) as f64 * 0.5])).collect();
        let index = PointIndex::new(&pts);
        let graph = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| knn_graph(&pts, &index, 13))
        };
        let one = graph(1);
        for threads in [2, 3, 7] {
            assert_eq!(graph(threads), one, "{threads} threads");
        }
    }

    #[test]
    fn non_finite_points_do_not_panic() {
        let pts = [[0.0; 3], [f64::NAN, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, f64::INFINITY, 0.0]];
        let (k, graph) = knn_graph(&pts, &PointIndex::new(&pts), 3);
        assert_eq!(graph.len(), pts.len() * k);
        assert!(graph.iter().all(|&j| (j as usize) < pts.len()));
    }
}

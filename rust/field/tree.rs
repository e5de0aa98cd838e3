//! Barnes-Hut octree evaluator with a multipole far field, for the dipole potential and field.
//!
//! # Tree
//!
//! The sources are sorted along a 63-bit Morton curve of their bounding cube; the octree is the
//! implicit radix tree of the sorted codes (a node splits at the highest 3-bit digit in which
//! its codes differ, so chains of one-child cells never appear). A range whose codes are all
//! equal (duplicate points, or points within 2^-21 of the cube side) is a leaf whatever its size.
//! Nodes are stored flat in depth-first preorder with a `skip` index (the node after the
//! subtree), so a walk needs one index and no stack: accepted or leaf → `skip`, opened → next.
//!
//! # Far field
//!
//! Each node stores, about its expansion centre `c` (the |m|-weighted centroid of its sources),
//! the three lowest multipole moments of its dipole distribution, `delta = x - c`:
//!
//! * `M = sum m` (the total dipole moment),
//! * `Q = sum sym(m (x) delta)`, detraced,
//! * `O = 1/2 sum sym(m (x) delta (x) delta)`, detraced,
//!
//! which is the second-order Taylor expansion of the kernel in `delta`. With `r = q - c`,
//! `a = 1 / (|r|^2 + eps^2)`, and the moments pre-divided by `4 pi`:
//!
//! ```text
//! u(q) = -(M.r a^3/2 + 3 r.Q.r a^5/2 + 15 O(r,r,r) a^7/2)
//! E(q) = M a^3/2 + 6 Q.r a^5/2 + 45 O(r,r,.) a^7/2
//!        - r (3 M.r a^5/2 + 15 r.Q.r a^7/2 + 105 O(r,r,r) a^9/2)
//! ```
//!
//! The order-0 term is exactly `kernel::field` of one dipole `M` at `c`. The detracing uses
//! that the derivatives of `1/|r|` are traceless; with softening that holds only up to a relative
//! `eps^2 / |r|^2`, negligible at the distances where a node is accepted.
//!
//! Why order 2: the centroid makes `Q` vanish for a flat patch of equal normals, so on smooth
//! surfaces the dipole-only and the quadrupole expansions are about equally good (median 1e-3
//! at theta = 0.5) and the octupole is what buys the next factor of ten.
//!
//! # Evaluation
//!
//! Queries are grouped by tree cell (see `DipoleTree::eval_groups`): a group walks the tree once
//! and accepts a node of bounding radius `rho` only when `rho / R < theta` for *every* point of
//! the group's cell, `R` being the distance to the node's centre; nodes not accepted are opened,
//! leaves summed exactly (the same operations as [`super::kernel`]). A query outside every small cell
//! walks alone, with the stricter `rho / (R - rho) < theta`. The walk yields two lists (nodes,
//! sources) that every query of the group then sums in lane-parallel loops which the compiler
//! vectorises (AVX2 / AVX-512 chosen at run time, same results bit for bit).
//!
//! # Determinism
//!
//! The tree depends only on the sources (sort keys are unique), the moments of large nodes are
//! summed over fixed-size chunks in a fixed order, a query's group and lists depend only on the
//! query and the tree, and sums run in a fixed order. Results are therefore bitwise identical for
//! any number of threads, and a query gets the same value whichever other queries come with it.

// Index loops over lanes and tensor components are the clearest way to write the kernels,
// and the form the vectoriser handles best.
#![allow(clippy::needless_range_loop)]

use rayon::prelude::*;

use super::kernel::COINCIDENT;
use super::{Dipoles, FieldEvaluator};

const INV_4PI: f64 = 1.0 / (4.0 * std::f64::consts::PI);

/// Morton bits per axis.
const MORTON_BITS: u32 = 21;
/// Ranges at least this large are built (and their moments summed) in parallel, in fixed chunks.
const PAR_CHUNK: usize = 1 << 15;
/// Leaves this small are always summed directly: cheaper than applying an expansion.
const SMALL_LEAF: usize = 2;
/// Expansion order used by [`DipoleTree::new`]: 0 = dipole only, 1 = + quadrupole, 2 = + octupole.
const DEFAULT_ORDER: u8 = 2;

/// Parameters of the tree.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TreeParams {
    /// Opening angle: a node of bounding radius `rho` is used as a whole (through its
    /// expansion) for a query at distance `R` from its centre only if `rho / R < theta`. Must
    /// lie in `[0, 1)`: `0` sums every pair exactly, and at 1 or above a node could be accepted
    /// for a query inside its own bounding sphere.
    pub theta: f64,
    /// Most sources in a leaf (a leaf of identical points may hold more). 0 is taken as 1.
    pub leaf_size: usize,
    /// Plummer softening `eps`, as in [`super::DirectEvaluator::new`].
    pub softening: f64,
}

impl Default for TreeParams {
    /// `theta = 0.5`, the classic Barnes-Hut opening angle: with the octupole expansion and the
    /// group-wise acceptance test it gives a median relative field error of about 1e-4 (99th
    /// percentile a few 1e-3) on surface clouds: spheres, tori, ellipsoids with 30 % flipped
    /// normals, 1M-point lumpy tori (see the tests and `speed`). That is an order of magnitude
    /// below the 1e-3 the orientation needs, at a cost that grows like `theta^-2` on a surface
    /// (theta = 0.3 is about 6x more accurate and 2x slower; 0.7 about 3x less accurate).
    /// `leaf_size = 16`: leaves are summed exactly; 8-64 all run within 15 % of each other and
    /// 16 keeps the node count (memory) moderate. `softening = 0`: the exact kernel.
    fn default() -> Self {
        Self { theta: 0.5, leaf_size: 16, softening: 0.0 }
    }
}

/// One node as the walk reads it (hot data; the expansion is kept apart).
#[derive(Clone, Copy, Debug)]
struct Node {
    /// Expansion centre.
    c: [f64; 3],
    /// `radius / theta`: the node is accepted for a group of queries within `rg` of `g` when
    /// `|g - c| > rot + rg` (then `radius / |q - c| < theta` for each of them). Infinite for
    /// leaves too small to be worth an expansion.
    rot: f64,
    /// Index of the first node after this subtree; `skip == index + 1` for leaves.
    skip: u32,
    /// Source range `start..end` in tree order.
    start: u32,
    end: u32,
}

/// Tree topology before the moments are known (indices local to the vector while building).
#[derive(Clone, Copy, Debug)]
struct Topo {
    start: u32,
    end: u32,
    skip: u32,
}

/// Number of `f64` per expansion: M (3), Q (6: xx yy zz xy xz yz), O (10).
const EXP_LEN: usize = 19;
type Expansion = [f64; EXP_LEN];

/// Sources in tree order, structure of arrays.
struct Sources {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    mx: Vec<f64>,
    my: Vec<f64>,
    mz: Vec<f64>,
}

impl Sources {
    #[inline(always)]
    fn point(&self, j: usize) -> [f64; 3] {
        [self.x[j], self.y[j], self.z[j]]
    }

    #[inline(always)]
    fn moment(&self, j: usize) -> [f64; 3] {
        [self.mx[j], self.my[j], self.mz[j]]
    }
}

/// Barnes-Hut octree over a set of dipoles. Owns a copy of the sources, sorted into tree order.
pub struct DipoleTree {
    src: Sources,
    nodes: Vec<Node>,
    exps: Vec<Expansion>,
    params: TreeParams,
    eps2: f64,
    order: u8,
    /// Morton cell `(prefix, level)` of each node: the smallest cell holding its codes, i.e. the
    /// codes `c` with `c >> 3 level == prefix`.
    cells: Vec<(u64, u32)>,
    /// Most sources in a group node (see `eval_groups`).
    group_size: usize,
    /// Cube used for the Morton codes (also used to order the queries).
    lo: [f64; 3],
    scale: f64,
}

impl DipoleTree {
    /// Builds the tree: O(n log n) time, O(n) memory (48 bytes per source plus about
    /// 200 bytes per node, with about `2 n / leaf_size` nodes).
    ///
    /// # Panics
    /// When `theta` is not in `[0, 1)`, `softening` is negative or not finite, or there are
    /// `2^32 - 1` sources or more.
    pub fn new(sources: Dipoles<'_>, params: TreeParams) -> Self {
        Self::with_order(sources, params, DEFAULT_ORDER)
    }

    /// As [`new`](Self::new) with an explicit expansion order (0, 1 or 2), for tests.
    pub(crate) fn with_order(sources: Dipoles<'_>, params: TreeParams, order: u8) -> Self {
        assert!(params.theta >= 0.0 && params.theta < 1.0, "theta must be in [0, 1)");
        assert!(params.softening.is_finite() && params.softening >= 0.0, "softening must be finite and >= 0");
        assert!(order <= 2, "expansion order must be 0, 1 or 2");
        let n = sources.len();
        assert!(n < u32::MAX as usize, "too many sources for one tree");
        let leaf_size = params.leaf_size.max(1);

        let (lo, scale) = bounding_cube(sources.points);
        let mut keys: Vec<(u64, u32)> =
            sources.points.par_iter().enumerate().map(|(i, p)| (morton(p, lo, scale), i as u32)).collect();
        keys.par_sort_unstable();

        let gather =
            |f: &(dyn Fn(usize) -> f64 + Sync)| -> Vec<f64> { keys.par_iter().map(|&(_, i)| f(i as usize)).collect() };
        let (p, nn, w) = (sources.points, sources.normals, sources.weights);
        let src = Sources {
            x: gather(&|i| p[i][0]),
            y: gather(&|i| p[i][1]),
            z: gather(&|i| p[i][2]),
            mx: gather(&|i| w[i] * nn[i][0]),
            my: gather(&|i| w[i] * nn[i][1]),
            mz: gather(&|i| w[i] * nn[i][2]),
        };
        let codes: Vec<u64> = keys.into_iter().map(|(c, _)| c).collect();

        let topo = if n == 0 { Vec::new() } else { build_par(&codes, 0, n, leaf_size) };
        let cells: Vec<(u64, u32)> = topo
            .par_iter()
            .map(|t| {
                let (first, last) = (codes[t.start as usize], codes[t.end as usize - 1]);
                let level = if first == last { 0 } else { (63 - (first ^ last).leading_zeros()) / 3 + 1 };
                (if level >= 21 { 0 } else { first >> (3 * level) }, level)
            })
            .collect();
        drop(codes);

        let (nodes, exps): (Vec<Node>, Vec<Expansion>) = topo
            .par_iter()
            .enumerate()
            .map(|(i, t)| {
                let (s, e) = (t.start as usize, t.end as usize);
                let (c, r2, exp) = node_expansion(&src, s, e, order);
                let is_leaf = t.skip as usize == i + 1;
                let rot = if is_leaf && e - s <= SMALL_LEAF {
                    f64::INFINITY
                } else if r2 == 0.0 {
                    // All sources at the centre: the expansion is exact wherever it is finite.
                    0.0
                } else {
                    r2.sqrt() / params.theta
                };
                (Node { c, rot, skip: t.skip, start: t.start, end: t.end }, exp)
            })
            .unzip();

        let eps2 = params.softening * params.softening;
        Self { src, nodes, exps, params, eps2, order, cells, group_size: GROUP_SIZE, lo, scale }
    }

    /// Number of sources.
    pub fn len(&self) -> usize {
        self.src.x.len()
    }

    /// Whether there are no sources (every field and potential is then 0).
    pub fn is_empty(&self) -> bool {
        self.src.x.is_empty()
    }

    /// Number of tree nodes.
    pub fn num_nodes(&self) -> usize {
        self.nodes.len()
    }

    /// The parameters the tree was built with.
    pub fn params(&self) -> TreeParams {
        self.params
    }

    /// Evaluates at every query. Queries are grouped by tree cell: a query inside the Morton
    /// cell of the highest node on its path with at most [`GROUP_SIZE`] sources belongs to that
    /// node's group; any other query (outside the cube, or in empty space between the cells of
    /// a large node) is a group of its own. A group walks the tree once, accepting a node only
    /// when it is well separated from the group's whole cell (its circumscribed sphere), and
    /// every query of the group then sums the resulting lists in lane-parallel (vectorised)
    /// loops. What a query gets thus depends only on the query and the tree: not on the other
    /// queries of the call, their order, or the number of threads.
    fn eval_groups<T, G>(&self, queries: &[[f64; 3]], group_fn: G) -> Vec<T>
    where
        T: Copy + Default + Send + Sync,
        G: Fn(&[[f64; 3]], &Lists, &mut Vec<T>) + Sync,
    {
        if self.nodes.is_empty() || queries.is_empty() {
            return vec![T::default(); queries.len()];
        }
        assert!(queries.len() < u32::MAX as usize, "too many queries for one call");
        // (code, index, group) sorted by code for locality.
        let mut keys: Vec<(u64, u32, u32)> = queries
            .par_iter()
            .enumerate()
            .map(|(i, q)| {
                let (code, inside) = morton_checked(q, self.lo, self.scale);
                (code, i as u32, if inside { self.group_of(code) } else { NO_GROUP })
            })
            .collect();
        keys.par_sort_unstable();
        let sorted_q: Vec<[f64; 3]> = keys.iter().map(|k| queries[k.1 as usize]).collect();
        // Runs of consecutive queries of one group, at most RUN_MAX long; singletons otherwise.
        let mut runs: Vec<(usize, usize, u32)> = Vec::with_capacity(queries.len() / 8 + 1);
        let mut a = 0;
        while a < keys.len() {
            let g = keys[a].2;
            let mut b = a + 1;
            if g != NO_GROUP {
                while b < keys.len() && b - a < RUN_MAX && keys[b].2 == g {
                    b += 1;
                }
            }
            runs.push((a, b, g));
            a = b;
        }

        let parts: Vec<Vec<T>> = runs
            .par_iter()
            .map_init(Lists::default, |lists, &(a, b, g)| {
                let qs = &sorted_q[a..b];
                if g == NO_GROUP {
                    self.walk_group(qs[0], 0.0, 1.0 + self.params.theta, lists);
                } else {
                    let (centre, radius) = self.cell_sphere(g as usize);
                    self.walk_group(centre, radius, 1.0, lists);
                }
                let mut out = Vec::with_capacity(b - a);
                group_fn(qs, lists, &mut out);
                out
            })
            .collect();
        let mut out = vec![T::default(); queries.len()];
        for (k, v) in keys.iter().zip(parts.into_iter().flatten()) {
            out[k.1 as usize] = v;
        }
        out
    }

    /// The group node of a query with Morton code `code` (inside the cube), or [`NO_GROUP`].
    fn group_of(&self, code: u64) -> u32 {
        let in_cell = |i: usize| {
            let (prefix, level) = self.cells[i];
            code >> (3 * level) == prefix
        };
        if !in_cell(0) {
            return NO_GROUP;
        }
        let mut i = 0usize;
        loop {
            let nd = &self.nodes[i];
            if nd.skip as usize == i + 1 || (nd.end - nd.start) as usize <= self.group_size {
                return i as u32;
            }
            // The child whose cell holds the query, if any (children's cells are disjoint).
            let mut j = i + 1;
            loop {
                if j >= nd.skip as usize {
                    return NO_GROUP;
                }
                if in_cell(j) {
                    break;
                }
                j = self.nodes[j].skip as usize;
            }
            i = j;
        }
    }

    /// Centre and radius of the sphere circumscribing node `i`'s Morton cell, slightly
    /// enlarged to cover the rounding of the quantisation.
    fn cell_sphere(&self, i: usize) -> ([f64; 3], f64) {
        let (prefix, level) = self.cells[i];
        let corner = if level >= 21 { 0 } else { prefix << (3 * level) };
        let ic = [compact3(corner >> 2), compact3(corner >> 1), compact3(corner)];
        let side = (1u64 << level) as f64;
        let c = [0, 1, 2].map(|k| self.lo[k] + (ic[k] as f64 + 0.5 * side) / self.scale);
        (c, 0.5 * 3f64.sqrt() * side / self.scale * (1.0 + 1e-9))
    }

    /// Fills `lists` with the nodes accepted for every query within `rg` of `g` and the sources
    /// to sum directly. A node is accepted when `|g - c| > widen * radius / theta + rg`.
    ///
    /// A query on its own (`rg = 0`) is walked with `widen = 1 + theta`, as if it were a group
    /// as wide as each node: the bare criterion `radius / R < theta` is much less accurate on
    /// average than what a group's conservative test gives its queries (the median error of a
    /// lone query would be about ten times that of a grouped one at theta = 0.5).
    fn walk_group(&self, g: [f64; 3], rg: f64, widen: f64, lists: &mut Lists) {
        lists.clear();
        let nodes = &self.nodes[..];
        let mut i = 0usize;
        while i < nodes.len() {
            let nd = &nodes[i];
            let d2 = dist2(nd.c, g);
            let reach = nd.rot * widen + rg;
            if d2 > reach * reach {
                lists.push_node(nd.c, &self.exps[i]);
                i = nd.skip as usize;
            } else {
                if nd.skip as usize == i + 1 {
                    for j in nd.start as usize..nd.end as usize {
                        lists.push_source(self.src.point(j), self.src.moment(j));
                    }
                }
                i += 1;
            }
        }
    }
}

/// Most sources in a group node.
const GROUP_SIZE: usize = 64;
/// Most queries evaluated from one walk (a larger group is cut, each part walks again).
const RUN_MAX: usize = 64;
/// Group id of a query evaluated on its own.
const NO_GROUP: u32 = u32::MAX;

#[inline(always)]
fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

// ---------------------------------------------------------------------------------------------
// Interaction lists and their lane-parallel evaluation

/// Lanes per block: the inner loops run over the lanes of one block, which the compiler
/// vectorises. Each lane keeps its own accumulator and lanes are added in a fixed order, so the
/// result does not depend on the instruction set (Rust never contracts to FMA).
const LANES: usize = 8;

#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct NodeBlock {
    c: [[f64; LANES]; 3],
    e: [[f64; LANES]; EXP_LEN],
}

#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct SourceBlock {
    p: [[f64; LANES]; 3],
    m: [[f64; LANES]; 3],
}

/// Padding lanes: zero moment (and, for nodes, a zero expansion), so they add exactly zero.
/// Their position is that of the block's first entry, so that their powers of the distance are
/// finite whenever the first entry's are (a fixed padding position could sit next to a query
/// and overflow, and `inf * 0` is NaN).
const EMPTY_NODES: NodeBlock = NodeBlock { c: [[0.0; LANES]; 3], e: [[0.0; LANES]; EXP_LEN] };
const EMPTY_SOURCES: SourceBlock = SourceBlock { p: [[0.0; LANES]; 3], m: [[0.0; LANES]; 3] };

/// The interaction lists of one query group, in blocks of [`LANES`].
#[derive(Default)]
struct Lists {
    nodes: Vec<NodeBlock>,
    n_nodes: usize,
    sources: Vec<SourceBlock>,
    n_sources: usize,
}

impl Lists {
    fn clear(&mut self) {
        self.nodes.clear();
        self.sources.clear();
        self.n_nodes = 0;
        self.n_sources = 0;
    }

    #[inline]
    fn push_node(&mut self, c: [f64; 3], e: &Expansion) {
        let (b, l) = (self.n_nodes / LANES, self.n_nodes % LANES);
        if l == 0 {
            self.nodes.push(NodeBlock { c: c.map(|x| [x; LANES]), ..EMPTY_NODES });
        }
        let blk = &mut self.nodes[b];
        for k in 0..3 {
            blk.c[k][l] = c[k];
        }
        for k in 0..EXP_LEN {
            blk.e[k][l] = e[k];
        }
        self.n_nodes += 1;
    }

    #[inline]
    fn push_source(&mut self, p: [f64; 3], m: [f64; 3]) {
        let (b, l) = (self.n_sources / LANES, self.n_sources % LANES);
        if l == 0 {
            self.sources.push(SourceBlock { p: p.map(|x| [x; LANES]), ..EMPTY_SOURCES });
        }
        let blk = &mut self.sources[b];
        for k in 0..3 {
            blk.p[k][l] = p[k];
            blk.m[k][l] = m[k];
        }
        self.n_sources += 1;
    }
}

/// `1 / s`, or 0 where `s == 0` (a query on a source).
#[inline(always)]
fn safe_inv(s: f64) -> f64 {
    if s > COINCIDENT {
        1.0 / s
    } else {
        0.0
    }
}

/// Field at each query of the group: lists summed lane by lane, lanes added in order.
#[inline(always)]
fn field_group_body<const P: u8>(qs: &[[f64; 3]], lists: &Lists, eps2: f64, out: &mut Vec<[f64; 3]>) {
    for q in qs {
        let mut acc = [[0.0f64; LANES]; 3];
        for blk in &lists.nodes {
            let mut r = [[0.0f64; LANES]; 3];
            let mut e = [0.0f64; EXP_LEN];
            for l in 0..LANES {
                for k in 0..3 {
                    r[k][l] = q[k] - blk.c[k][l];
                }
            }
            for l in 0..LANES {
                let rl = [r[0][l], r[1][l], r[2][l]];
                let s = rl[0] * rl[0] + rl[1] * rl[1] + rl[2] * rl[2] + eps2;
                for k in 0..EXP_LEN {
                    e[k] = blk.e[k][l];
                }
                let f = apply_field::<P>(rl, safe_inv(s), &e);
                for k in 0..3 {
                    acc[k][l] += f[k];
                }
            }
        }
        for blk in &lists.sources {
            for l in 0..LANES {
                // Same operations, in the same order, as `kernel::field`.
                let d = [q[0] - blk.p[0][l], q[1] - blk.p[1][l], q[2] - blk.p[2][l]];
                let m = [blk.m[0][l], blk.m[1][l], blk.m[2][l]];
                let s = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + eps2;
                let inv_s = safe_inv(s);
                let inv_s32 = inv_s * inv_s.sqrt();
                let a = INV_4PI * inv_s32;
                let b = 3.0 * (m[0] * d[0] + m[1] * d[1] + m[2] * d[2]) * inv_s * a;
                acc[0][l] += a * m[0] - b * d[0];
                acc[1][l] += a * m[1] - b * d[1];
                acc[2][l] += a * m[2] - b * d[2];
            }
        }
        out.push([lane_sum(&acc[0]), lane_sum(&acc[1]), lane_sum(&acc[2])]);
    }
}

/// Potential at each query of the group.
#[inline(always)]
fn potential_group_body<const P: u8>(qs: &[[f64; 3]], lists: &Lists, eps2: f64, out: &mut Vec<f64>) {
    for q in qs {
        let mut acc = [0.0f64; LANES];
        for blk in &lists.nodes {
            let mut e = [0.0f64; EXP_LEN];
            for l in 0..LANES {
                let rl = [q[0] - blk.c[0][l], q[1] - blk.c[1][l], q[2] - blk.c[2][l]];
                let s = rl[0] * rl[0] + rl[1] * rl[1] + rl[2] * rl[2] + eps2;
                for k in 0..EXP_LEN {
                    e[k] = blk.e[k][l];
                }
                acc[l] += apply_potential::<P>(rl, safe_inv(s), &e);
            }
        }
        for blk in &lists.sources {
            for l in 0..LANES {
                // Same operations, in the same order, as `kernel::potential`.
                let d = [q[0] - blk.p[0][l], q[1] - blk.p[1][l], q[2] - blk.p[2][l]];
                let s = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + eps2;
                let md = blk.m[0][l] * d[0] + blk.m[1][l] * d[1] + blk.m[2][l] * d[2];
                let v = -INV_4PI * md / (s * s.sqrt());
                acc[l] += if s > COINCIDENT { v } else { 0.0 };
            }
        }
        out.push(lane_sum(&acc));
    }
}

#[inline(always)]
fn lane_sum(a: &[f64; LANES]) -> f64 {
    // Pairwise, fixed order.
    let mut v = *a;
    let mut w = LANES / 2;
    while w > 0 {
        for l in 0..w {
            v[l] += v[l + w];
        }
        w /= 2;
    }
    v[0]
}

/// The instruction sets the group loops are compiled for; picked once per call at run time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Isa {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Isa {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return Isa::Avx2;
            }
        }
        Isa::Baseline
    }
}

macro_rules! isa_variants {
    ($body:ident, $plain:ident, $avx2:ident, $avx512:ident, $out:ty) => {
        fn $plain<const P: u8>(qs: &[[f64; 3]], lists: &Lists, eps2: f64, out: &mut Vec<$out>) {
            $body::<P>(qs, lists, eps2, out)
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        fn $avx2<const P: u8>(qs: &[[f64; 3]], lists: &Lists, eps2: f64, out: &mut Vec<$out>) {
            $body::<P>(qs, lists, eps2, out)
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        fn $avx512<const P: u8>(qs: &[[f64; 3]], lists: &Lists, eps2: f64, out: &mut Vec<$out>) {
            $body::<P>(qs, lists, eps2, out)
        }
    };
}
isa_variants!(field_group_body, field_group_plain, field_group_avx2, field_group_avx512, [f64; 3]);
isa_variants!(potential_group_body, potential_group_plain, potential_group_avx2, potential_group_avx512, f64);

impl DipoleTree {
    fn field_with<const P: u8>(&self, queries: &[[f64; 3]], isa: Isa) -> Vec<[f64; 3]> {
        let eps2 = self.eps2;
        self.eval_groups(queries, |qs, lists, out| match isa {
            Isa::Baseline => field_group_plain::<P>(qs, lists, eps2, out),
            // SAFETY: the features were detected at run time.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { field_group_avx2::<P>(qs, lists, eps2, out) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { field_group_avx512::<P>(qs, lists, eps2, out) },
        })
    }

    fn potential_with<const P: u8>(&self, queries: &[[f64; 3]], isa: Isa) -> Vec<f64> {
        let eps2 = self.eps2;
        self.eval_groups(queries, |qs, lists, out| match isa {
            Isa::Baseline => potential_group_plain::<P>(qs, lists, eps2, out),
            // SAFETY: the features were detected at run time.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { potential_group_avx2::<P>(qs, lists, eps2, out) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { potential_group_avx512::<P>(qs, lists, eps2, out) },
        })
    }

    fn field_isa(&self, queries: &[[f64; 3]], isa: Isa) -> Vec<[f64; 3]> {
        match self.order {
            0 => self.field_with::<0>(queries, isa),
            1 => self.field_with::<1>(queries, isa),
            _ => self.field_with::<2>(queries, isa),
        }
    }

    fn potential_isa(&self, queries: &[[f64; 3]], isa: Isa) -> Vec<f64> {
        match self.order {
            0 => self.potential_with::<0>(queries, isa),
            1 => self.potential_with::<1>(queries, isa),
            _ => self.potential_with::<2>(queries, isa),
        }
    }
}

impl FieldEvaluator for DipoleTree {
    fn potential(&self, queries: &[[f64; 3]]) -> Vec<f64> {
        self.potential_isa(queries, Isa::detect())
    }

    fn field(&self, queries: &[[f64; 3]]) -> Vec<[f64; 3]> {
        self.field_isa(queries, Isa::detect())
    }
}

// ---------------------------------------------------------------------------------------------
// Expansions

/// Field of an expansion at offset `r = q - c`, with `a = 1 / (|r|^2 + eps^2)`.
#[inline(always)]
fn apply_field<const P: u8>(r: [f64; 3], a: f64, e: &Expansion) -> [f64; 3] {
    let a32 = a * a.sqrt();
    if a32 == 0.0 {
        // So far away that |r|^3 overflows: the higher terms would be inf * 0.
        return [0.0; 3];
    }
    let a52 = a32 * a;
    let mr = e[0] * r[0] + e[1] * r[1] + e[2] * r[2];
    let mut v = [e[0] * a32, e[1] * a32, e[2] * a32];
    let mut coef = -3.0 * mr * a52;
    if P >= 1 {
        let a72 = a52 * a;
        let qr = [
            e[3] * r[0] + e[6] * r[1] + e[7] * r[2],
            e[6] * r[0] + e[4] * r[1] + e[8] * r[2],
            e[7] * r[0] + e[8] * r[1] + e[5] * r[2],
        ];
        let rqr = qr[0] * r[0] + qr[1] * r[1] + qr[2] * r[2];
        let k = 6.0 * a52;
        v[0] += k * qr[0];
        v[1] += k * qr[1];
        v[2] += k * qr[2];
        coef -= 15.0 * rqr * a72;
        if P >= 2 {
            let a92 = a72 * a;
            let orr = octupole_rr(r, e);
            let orrr = orr[0] * r[0] + orr[1] * r[1] + orr[2] * r[2];
            let k = 45.0 * a72;
            v[0] += k * orr[0];
            v[1] += k * orr[1];
            v[2] += k * orr[2];
            coef -= 105.0 * orrr * a92;
        }
    }
    [v[0] + coef * r[0], v[1] + coef * r[1], v[2] + coef * r[2]]
}

/// Potential of an expansion at offset `r = q - c`, with `a = 1 / (|r|^2 + eps^2)`.
#[inline(always)]
fn apply_potential<const P: u8>(r: [f64; 3], a: f64, e: &Expansion) -> f64 {
    let a32 = a * a.sqrt();
    if a32 == 0.0 {
        return 0.0;
    }
    let mut u = (e[0] * r[0] + e[1] * r[1] + e[2] * r[2]) * a32;
    if P >= 1 {
        let a52 = a32 * a;
        let qr = [
            e[3] * r[0] + e[6] * r[1] + e[7] * r[2],
            e[6] * r[0] + e[4] * r[1] + e[8] * r[2],
            e[7] * r[0] + e[8] * r[1] + e[5] * r[2],
        ];
        u += 3.0 * (qr[0] * r[0] + qr[1] * r[1] + qr[2] * r[2]) * a52;
        if P >= 2 {
            let orr = octupole_rr(r, e);
            u += 15.0 * (orr[0] * r[0] + orr[1] * r[1] + orr[2] * r[2]) * a52 * a;
        }
    }
    -u
}

/// `O(r, r, .)` for the octupole stored in `e[9..19]` as xxx yyy zzz xxy xxz xyy yyz xzz yzz xyz.
#[inline(always)]
fn octupole_rr(r: [f64; 3], e: &Expansion) -> [f64; 3] {
    let o = &e[9..19];
    let (xx, yy, zz) = (r[0] * r[0], r[1] * r[1], r[2] * r[2]);
    let (xy2, xz2, yz2) = (2.0 * r[0] * r[1], 2.0 * r[0] * r[2], 2.0 * r[1] * r[2]);
    [
        o[0] * xx + o[5] * yy + o[7] * zz + o[3] * xy2 + o[4] * xz2 + o[9] * yz2,
        o[3] * xx + o[1] * yy + o[8] * zz + o[5] * xy2 + o[9] * xz2 + o[6] * yz2,
        o[4] * xx + o[6] * yy + o[2] * zz + o[9] * xy2 + o[7] * xz2 + o[8] * yz2,
    ]
}

/// Sums `f` over `s..e`: directly when short, else over fixed chunks in parallel, combined in
/// order (so the rounding does not depend on the thread count).
fn chunked_sum<T, F, C>(s: usize, e: usize, f: F, combine: C) -> T
where
    T: Send,
    F: Fn(usize, usize) -> T + Sync,
    C: Fn(T, T) -> T,
{
    if e - s <= PAR_CHUNK {
        return f(s, e);
    }
    let parts: Vec<T> =
        (s..e).step_by(PAR_CHUNK).collect::<Vec<_>>().into_par_iter().map(|a| f(a, (a + PAR_CHUNK).min(e))).collect();
    let mut it = parts.into_iter();
    let first = it.next().expect("non-empty range");
    it.fold(first, combine)
}

fn add_arrays<const N: usize>(mut a: [f64; N], b: [f64; N]) -> [f64; N] {
    for k in 0..N {
        a[k] += b[k];
    }
    a
}

/// Centre, squared radius and expansion (divided by `4 pi`, up to `order`) of sources `s..e`.
fn node_expansion(src: &Sources, s: usize, e: usize, order: u8) -> ([f64; 3], f64, Expansion) {
    // Pass 1: |m|-weighted centroid (plain centroid when all moments vanish).
    let sums = chunked_sum(
        s,
        e,
        |a, b| {
            let mut t = [0.0f64; 7];
            for j in a..b {
                let p = src.point(j);
                let m = src.moment(j);
                let w = (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt();
                t[0] += w;
                for k in 0..3 {
                    t[1 + k] += w * p[k];
                    t[4 + k] += p[k];
                }
            }
            t
        },
        add_arrays,
    );
    let c = if sums[0] > 0.0 {
        [sums[1] / sums[0], sums[2] / sums[0], sums[3] / sums[0]]
    } else {
        let n = (e - s) as f64;
        [sums[4] / n, sums[5] / n, sums[6] / n]
    };

    // Pass 2: radius and moments about c.
    let acc = chunked_sum(
        s,
        e,
        |a, b| {
            // [M 3, Q 6, O 10, r2max]
            let mut t = [0.0f64; EXP_LEN + 1];
            for j in a..b {
                let p = src.point(j);
                let m = src.moment(j);
                let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
                let r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                if r2 > t[EXP_LEN] {
                    t[EXP_LEN] = r2;
                }
                t[0] += m[0];
                t[1] += m[1];
                t[2] += m[2];
                if order >= 1 {
                    for (k, &(i, jj)) in Q_IDX.iter().enumerate() {
                        t[3 + k] += 0.5 * (m[i] * d[jj] + m[jj] * d[i]);
                    }
                }
                if order >= 2 {
                    for (k, &(i, jj, l)) in O_IDX.iter().enumerate() {
                        t[9 + k] += (m[i] * d[jj] * d[l] + m[jj] * d[i] * d[l] + m[l] * d[i] * d[jj]) * (1.0 / 6.0);
                    }
                }
            }
            t
        },
        |mut x, y| {
            for k in 0..EXP_LEN {
                x[k] += y[k];
            }
            x[EXP_LEN] = x[EXP_LEN].max(y[EXP_LEN]);
            x
        },
    );

    let mut exp = [0.0f64; EXP_LEN];
    exp.copy_from_slice(&acc[..EXP_LEN]);
    // Detrace Q: subtract tr/3 from the diagonal.
    let tr = (exp[3] + exp[4] + exp[5]) / 3.0;
    for v in &mut exp[3..6] {
        *v -= tr;
    }
    // Detrace O: O_abc -= (d_ab t_c + d_ac t_b + d_bc t_a) / 5 with t_c = O_aac.
    let o = &exp[9..19];
    let t = [o[0] + o[5] + o[7], o[3] + o[1] + o[8], o[4] + o[6] + o[2]];
    let mut od = [0.0f64; 10];
    for (k, &(a, b, cc)) in O_IDX.iter().enumerate() {
        let mut v = o[k];
        if a == b {
            v -= t[cc] / 5.0;
        }
        if a == cc {
            v -= t[b] / 5.0;
        }
        if b == cc {
            v -= t[a] / 5.0;
        }
        od[k] = v;
    }
    exp[9..19].copy_from_slice(&od);
    for v in &mut exp {
        *v *= INV_4PI;
    }
    (c, acc[EXP_LEN], exp)
}

/// Index pairs of the stored symmetric 2-tensor components.
const Q_IDX: [(usize, usize); 6] = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)];
/// Index triples of the stored symmetric 3-tensor components.
const O_IDX: [(usize, usize, usize); 10] =
    [(0, 0, 0), (1, 1, 1), (2, 2, 2), (0, 0, 1), (0, 0, 2), (0, 1, 1), (1, 1, 2), (0, 2, 2), (1, 2, 2), (0, 1, 2)];

// ---------------------------------------------------------------------------------------------
// Morton order and tree topology

/// Lower corner and `2^21 / side` of a cube holding all points.
fn bounding_cube(points: &[[f64; 3]]) -> ([f64; 3], f64) {
    if points.is_empty() {
        return ([0.0; 3], 1.0);
    }
    let (lo, hi) = points
        .par_iter()
        .fold(
            || ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
            |(mut lo, mut hi), p| {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
                (lo, hi)
            },
        )
        .reduce(
            || ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
            |(mut lo, mut hi), (l2, h2)| {
                for k in 0..3 {
                    lo[k] = lo[k].min(l2[k]);
                    hi[k] = hi[k].max(h2[k]);
                }
                (lo, hi)
            },
        );
    let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f64, f64::max);
    let side = if side > 0.0 && side.is_finite() { side * (1.0 + 1e-12) } else { 1.0 };
    (lo, (1u64 << MORTON_BITS) as f64 / side)
}

/// Spreads the low 21 bits of `v` to every third bit.
#[inline]
fn spread3(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | (x << 32)) & 0x001f_0000_0000_ffff;
    x = (x | (x << 16)) & 0x001f_0000_ff00_00ff;
    x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x << 2)) & 0x1249_2492_4924_9249;
    x
}

/// 63-bit Morton code of `p` in the cube (points outside are clamped).
#[inline]
fn morton(p: &[f64; 3], lo: [f64; 3], scale: f64) -> u64 {
    let max = ((1u64 << MORTON_BITS) - 1) as f64;
    let q = |k: usize| ((p[k] - lo[k]) * scale).clamp(0.0, max) as u64;
    (spread3(q(0)) << 2) | (spread3(q(1)) << 1) | spread3(q(2))
}

/// Morton code of `p`, and whether `p` lies inside the cube (else the code is clamped).
#[inline]
fn morton_checked(p: &[f64; 3], lo: [f64; 3], scale: f64) -> (u64, bool) {
    let max = (1u64 << MORTON_BITS) as f64;
    let inside = (0..3).all(|k| {
        let t = (p[k] - lo[k]) * scale;
        (0.0..max).contains(&t)
    });
    (morton(p, lo, scale), inside)
}

/// Inverse of [`spread3`]: gathers every third bit into the low 21 bits.
#[inline]
fn compact3(v: u64) -> u64 {
    let mut x = v & 0x1249_2492_4924_9249;
    x = (x | (x >> 2)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x >> 4)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x >> 8)) & 0x001f_0000_ff00_00ff;
    x = (x | (x >> 16)) & 0x001f_0000_0000_ffff;
    x = (x | (x >> 32)) & 0x1f_ffff;
    x
}

/// Child ranges of the node over sorted `codes[s..e]`, or `None` for a leaf.
fn split(codes: &[u64], s: usize, e: usize, leaf_size: usize) -> Option<Vec<(usize, usize)>> {
    let (first, last) = (codes[s], codes[e - 1]);
    if e - s <= leaf_size || first == last {
        return None;
    }
    let top_bit = 63 - (first ^ last).leading_zeros();
    let shift = top_bit / 3 * 3;
    let digit = |c: u64| (c >> shift) & 7;
    let mut out = Vec::with_capacity(8);
    let mut a = s;
    while a < e {
        let d = digit(codes[a]);
        let b = a + codes[a..e].partition_point(|&c| digit(c) <= d);
        out.push((a, b));
        a = b;
    }
    Some(out)
}

fn build_seq(codes: &[u64], s: usize, e: usize, leaf_size: usize, out: &mut Vec<Topo>) {
    let me = out.len();
    out.push(Topo { start: s as u32, end: e as u32, skip: 0 });
    if let Some(children) = split(codes, s, e, leaf_size) {
        for (a, b) in children {
            build_seq(codes, a, b, leaf_size, out);
        }
    }
    out[me].skip = out.len() as u32;
}

/// Preorder topology of `codes[s..e]`, indices local to the returned vector.
fn build_par(codes: &[u64], s: usize, e: usize, leaf_size: usize) -> Vec<Topo> {
    if e - s < PAR_CHUNK {
        let mut out = Vec::with_capacity(2 * (e - s) / leaf_size + 1);
        build_seq(codes, s, e, leaf_size, &mut out);
        return out;
    }
    let Some(children) = split(codes, s, e, leaf_size) else {
        return vec![Topo { start: s as u32, end: e as u32, skip: 1 }];
    };
    let subs: Vec<Vec<Topo>> = children.par_iter().map(|&(a, b)| build_par(codes, a, b, leaf_size)).collect();
    let total = 1 + subs.iter().map(Vec::len).sum::<usize>();
    let mut out = Vec::with_capacity(total);
    out.push(Topo { start: s as u32, end: e as u32, skip: total as u32 });
    for sub in subs {
        let off = out.len() as u32;
        out.extend(sub.into_iter().map(|t| Topo { skip: t.skip + off, ..t }));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::{kernel, DirectEvaluator};
    use super::*;
    use std::f64::consts::PI;

    /// splitmix64 in [0, 1).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn unit(&mut self) -> [f64; 3] {
            let z = 2.0 * self.next() - 1.0;
            let phi = 2.0 * PI * self.next();
            let r = (1.0 - z * z).sqrt();
            [r * phi.cos(), r * phi.sin(), z]
        }
    }

    struct Cloud {
        p: Vec<[f64; 3]>,
        n: Vec<[f64; 3]>,
        w: Vec<f64>,
    }
    impl Cloud {
        fn dipoles(&self) -> Dipoles<'_> {
            Dipoles::new(&self.p, &self.n, &self.w)
        }
    }

    /// Random points on a sphere of radius `r`, outward normals, area weights.
    fn sphere(n: usize, r: f64, seed: u64) -> Cloud {
        let mut rng = Rng(seed);
        let n_: Vec<[f64; 3]> = (0..n).map(|_| rng.unit()).collect();
        let p = n_.iter().map(|u| [r * u[0], r * u[1], r * u[2]]).collect();
        Cloud { p, n: n_, w: vec![4.0 * PI * r * r / n as f64; n] }
    }

    /// Fibonacci sphere: quasi-uniform, for winding numbers.
    fn fibonacci_sphere(n: usize) -> Cloud {
        let ga = PI * (3.0 - 5f64.sqrt());
        let n_: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                let z = 1.0 - (2.0 * i as f64 + 1.0) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let phi = ga * i as f64;
                [r * phi.cos(), r * phi.sin(), z]
            })
            .collect();
        Cloud { p: n_.clone(), n: n_, w: vec![4.0 * PI / n as f64; n] }
    }

    /// Random points on a torus (R = 1, r = 0.3), outward normals, area weights.
    fn torus(n: usize, seed: u64) -> Cloud {
        let (big, small) = (1.0, 0.3);
        let mut rng = Rng(seed);
        let mut c = Cloud { p: vec![], n: vec![], w: vec![] };
        while c.p.len() < n {
            let (u, v) = (2.0 * PI * rng.next(), 2.0 * PI * rng.next());
            // Rejection sampling for uniform area density.
            if rng.next() * (big + small) > big + small * v.cos() {
                continue;
            }
            let nn = [v.cos() * u.cos(), v.cos() * u.sin(), v.sin()];
            c.p.push([(big + small * v.cos()) * u.cos(), (big + small * v.cos()) * u.sin(), small * v.sin()]);
            c.n.push(nn);
        }
        c.w = vec![4.0 * PI * PI * big * small / n as f64; n];
        c
    }

    /// Random points in the unit cube with random unit normals and random weights.
    fn random_cloud(n: usize, seed: u64) -> Cloud {
        let mut rng = Rng(seed);
        let p = (0..n).map(|_| [rng.next(), rng.next(), rng.next()]).collect();
        let nn = (0..n).map(|_| rng.unit()).collect();
        let w = (0..n).map(|_| 0.5 + rng.next()).collect();
        Cloud { p, n: nn, w }
    }

    fn flip_some(c: &mut Cloud, frac: f64, seed: u64) {
        let mut rng = Rng(seed);
        for n in &mut c.n {
            if rng.next() < frac {
                *n = [-n[0], -n[1], -n[2]];
            }
        }
    }

    fn norm(v: [f64; 3]) -> f64 {
        (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
    }

    /// (median, 99th percentile, max) of |a - b| / (|b| + tiny).
    fn field_errors(a: &[[f64; 3]], b: &[[f64; 3]]) -> (f64, f64, f64) {
        let scale = b.iter().map(|v| norm(*v)).sum::<f64>() / b.len() as f64;
        let mut e: Vec<f64> = a
            .iter()
            .zip(b)
            .map(|(x, y)| norm([x[0] - y[0], x[1] - y[1], x[2] - y[2]]) / (norm(*y) + 1e-9 * scale))
            .collect();
        e.sort_by(f64::total_cmp);
        (e[e.len() / 2], e[e.len() * 99 / 100], e[e.len() - 1])
    }

    fn field_err_for(c: &Cloud, q: &[[f64; 3]], params: TreeParams, order: u8) -> (f64, f64, f64) {
        let tree = DipoleTree::with_order(c.dipoles(), params, order);
        let direct = DirectEvaluator::new(c.dipoles(), params.softening);
        field_errors(&tree.field(q), &direct.field(q))
    }

    #[test]
    fn expansion_orders_converge_for_a_far_cluster() {
        // One node: a ball of radius 0.1 seen from distance ~1: error should drop ~10x per order.
        let c = {
            let mut rng = Rng(7);
            let p: Vec<[f64; 3]> = (0..200)
                .map(|_| {
                    let u = rng.unit();
                    let r = 0.1 * rng.next();
                    [0.3 + r * u[0], -0.2 + r * u[1], 0.1 + r * u[2]]
                })
                .collect();
            let n = (0..200).map(|_| rng.unit()).collect();
            let w = (0..200).map(|_| rng.next()).collect();
            Cloud { p, n, w }
        };
        let src = Sources {
            x: c.p.iter().map(|p| p[0]).collect(),
            y: c.p.iter().map(|p| p[1]).collect(),
            z: c.p.iter().map(|p| p[2]).collect(),
            mx: c.n.iter().zip(&c.w).map(|(n, w)| n[0] * w).collect(),
            my: c.n.iter().zip(&c.w).map(|(n, w)| n[1] * w).collect(),
            mz: c.n.iter().zip(&c.w).map(|(n, w)| n[2] * w).collect(),
        };
        let direct = DirectEvaluator::new(c.dipoles(), 0.0);
        let mut rng = Rng(8);
        let qs: Vec<[f64; 3]> = (0..50).map(|_| rng.unit()).map(|u| [0.3 + u[0], -0.2 + u[1], 0.1 + u[2]]).collect();
        let ef = direct.field(&qs);
        let eu = direct.potential(&qs);
        let (cen, _, e2) = node_expansion(&src, 0, 200, 2);
        let mut prev = (f64::INFINITY, f64::INFINITY);
        for order in 0..=2u8 {
            let (_, _, ex) = node_expansion(&src, 0, 200, order);
            assert!(order < 2 || ex == e2);
            let (mut ferr, mut uerr) = (0.0f64, 0.0f64);
            for (k, q) in qs.iter().enumerate() {
                let r = [q[0] - cen[0], q[1] - cen[1], q[2] - cen[2]];
                let s = 1.0 / (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
                let (f, u) = match order {
                    0 => (apply_field::<0>(r, s, &ex), apply_potential::<0>(r, s, &ex)),
                    1 => (apply_field::<1>(r, s, &ex), apply_potential::<1>(r, s, &ex)),
                    _ => (apply_field::<2>(r, s, &ex), apply_potential::<2>(r, s, &ex)),
                };
                let d = [f[0] - ef[k][0], f[1] - ef[k][1], f[2] - ef[k][2]];
                ferr = ferr.max(norm(d) / norm(ef[k]));
                uerr = uerr
                    .max((u - eu[k]).abs() / eu[k].abs().max(1e-3 * eu.iter().map(|v| v.abs()).fold(0.0, f64::max)));
            }
            eprintln!("order {order}: max rel field err {ferr:.2e}, potential err {uerr:.2e}");
            assert!(ferr < prev.0 / 4.0 && uerr < prev.1 / 4.0, "order {order} does not improve");
            prev = (ferr, uerr);
        }
        assert!(prev.0 < 1e-2);
    }

    #[test]
    fn field_matches_direct_on_surfaces() {
        let p = TreeParams::default();
        let mut cases: Vec<(&str, Cloud)> = vec![("sphere", sphere(4000, 1.3, 1)), ("torus", torus(4000, 2))];
        let mut flipped = sphere(4000, 1.0, 3);
        flipped.p.iter_mut().for_each(|x| x[0] *= 2.0);
        flip_some(&mut flipped, 0.3, 4);
        cases.push(("ellipsoid, 30% flipped", flipped));
        for (name, c) in &cases {
            for order in 0..=2 {
                let (med, p99, max) = field_err_for(c, &c.p, p, order);
                eprintln!("{name}, order {order}: median {med:.2e}, p99 {p99:.2e}, max {max:.2e}");
                if order == DEFAULT_ORDER {
                    assert!(med < 3e-4 && p99 < 1e-2 && max < 0.2, "{name}: {med} {p99} {max}");
                }
            }
        }
    }

    #[test]
    fn field_matches_direct_on_a_random_cloud() {
        // Random normals in a volume: no coherence, so the field is a sum of many cancelling
        // terms and the relative error is much larger than on surfaces.
        let c = random_cloud(3000, 5);
        let mut rng = Rng(6);
        let q: Vec<[f64; 3]> = (0..1000).map(|_| [rng.next(), rng.next(), rng.next()]).collect();
        let p = TreeParams::default();
        let (med, p99, max) = field_err_for(&c, &q, p, DEFAULT_ORDER);
        eprintln!("random cloud: median {med:.2e}, p99 {p99:.2e}, max {max:.2e}");
        assert!(med < 1e-2 && p99 < 0.1 && max < 0.5);
        let (med2, _, max2) = field_err_for(&c, &q, TreeParams { theta: 0.2, ..p }, DEFAULT_ORDER);
        eprintln!("random cloud, theta 0.2: median {med2:.2e}, max {max2:.2e}");
        assert!(med2 < med / 10.0 && max2 < 0.05);
        // Softened kernel: the expansions use the same softened distance.
        let soft = TreeParams { softening: 0.01, ..p };
        let (med_s, _, max_s) = field_err_for(&c, &q, soft, DEFAULT_ORDER);
        eprintln!("random cloud, eps = 0.01: median {med_s:.2e}, max {max_s:.2e}");
        assert!(med_s < 1e-2 && max_s < 0.5);
        // Sources as queries.
        let (med_q, p99_q, _) = field_err_for(&c, &c.p, p, DEFAULT_ORDER);
        eprintln!("random cloud at the sources: median {med_q:.2e}, p99 {p99_q:.2e}");
        assert!(med_q < 1e-2);
    }

    #[test]
    fn error_decreases_with_theta() {
        let c = torus(3000, 9);
        let mut last = f64::INFINITY;
        for theta in [0.7, 0.5, 0.3, 0.2] {
            let (med, _, max) = field_err_for(&c, &c.p, TreeParams { theta, ..Default::default() }, DEFAULT_ORDER);
            eprintln!("theta {theta}: median {med:.2e}, max {max:.2e}");
            assert!(med < last, "theta {theta}: {med} >= {last}");
            last = med;
        }
        assert!(last < 1e-5);
        // theta = 0 is exact up to rounding.
        let (_, _, max) = field_err_for(&c, &c.p, TreeParams { theta: 0.0, ..Default::default() }, DEFAULT_ORDER);
        assert!(max < 1e-10);
    }

    #[test]
    fn winding_numbers_on_a_closed_sphere() {
        let c = fibonacci_sphere(3000);
        let tree = DipoleTree::new(c.dipoles(), TreeParams::default());
        let direct = DirectEvaluator::new(c.dipoles(), 0.0);
        let mut rng = Rng(11);
        let mut q = vec![];
        let mut inside = vec![];
        for _ in 0..400 {
            let u = rng.unit();
            let r = if rng.next() < 0.5 { 0.8 * rng.next() } else { 1.2 + 2.0 * rng.next() };
            q.push([r * u[0], r * u[1], r * u[2]]);
            inside.push(r < 1.0);
        }
        let ut = tree.potential(&q);
        let ud = direct.potential(&q);
        let mut max_diff = 0.0f64;
        for k in 0..q.len() {
            let want = if inside[k] { 1.0 } else { 0.0 };
            assert!((ut[k] - want).abs() < 1e-2, "query {k}: {} (direct {})", ut[k], ud[k]);
            max_diff = max_diff.max((ut[k] - ud[k]).abs());
        }
        eprintln!("winding numbers: max |tree - direct| = {max_diff:.2e}");
        assert!(max_diff < 3e-3);
    }

    #[test]
    fn bitwise_identical_across_thread_counts() {
        let c = torus(20000, 12);
        let q: Vec<[f64; 3]> = c.p.iter().step_by(3).copied().collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let tree = DipoleTree::new(c.dipoles(), TreeParams { leaf_size: 8, ..Default::default() });
                (tree.field(&q), tree.potential(&q))
            })
        };
        let (f1, u1) = run(1);
        let (f2, u2) = run(2);
        let (f3, u3) = run(3);
        let bits = |f: &[[f64; 3]]| f.iter().flat_map(|v| v.map(f64::to_bits)).collect::<Vec<_>>();
        assert_eq!(bits(&f1), bits(&f2));
        assert_eq!(bits(&f1), bits(&f3));
        assert_eq!(
            u1.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            u2.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(
            u1.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            u3.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn large_nodes_use_chunked_moments_deterministically() {
        // More sources than PAR_CHUNK so the parallel build and chunked sums are exercised.
        let c = sphere(PAR_CHUNK * 2 + 17, 1.0, 13);
        let q: Vec<[f64; 3]> = c.p.iter().step_by(97).copied().collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| DipoleTree::new(c.dipoles(), TreeParams::default()).field(&q))
        };
        let f1 = run(1);
        assert_eq!(f1, run(2));
        let direct = DirectEvaluator::new(c.dipoles(), 0.0).field(&q);
        let (med, _, max) = field_errors(&f1, &direct);
        eprintln!("sphere {}: median {med:.2e}, max {max:.2e}", c.p.len());
        assert!(med < 1e-3 && max < 0.1);
    }

    #[test]
    fn preorder_skips_are_consistent() {
        let c = torus(5000, 14);
        let tree = DipoleTree::new(c.dipoles(), TreeParams { leaf_size: 4, ..Default::default() });
        let nodes = &tree.nodes;
        assert_eq!(nodes[0].skip as usize, nodes.len());
        assert_eq!((nodes[0].start, nodes[0].end), (0, 5000));
        let mut covered = 0;
        for (i, nd) in nodes.iter().enumerate() {
            assert!(nd.skip as usize > i && nd.skip as usize <= nodes.len());
            if nd.skip as usize == i + 1 {
                assert_eq!(nd.start as usize, covered, "leaves tile the sources in order");
                covered = nd.end as usize;
                assert!(nd.end - nd.start <= 4);
            } else {
                // Children tile the parent.
                let mut k = i + 1;
                let mut at = nd.start;
                while k < nd.skip as usize {
                    assert_eq!(nodes[k].start, at);
                    at = nodes[k].end;
                    k = nodes[k].skip as usize;
                }
                assert_eq!(at, nd.end);
            }
        }
        assert_eq!(covered, 5000);
    }

    #[test]
    fn empty_single_and_duplicate_sources() {
        let q = vec![[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]];
        let empty = DipoleTree::new(Dipoles::new(&[], &[], &[]), TreeParams::default());
        assert!(empty.is_empty());
        assert_eq!(empty.field(&q), vec![[0.0; 3]; 2]);
        assert_eq!(empty.potential(&q), vec![0.0; 2]);
        assert!(empty.field(&[]).is_empty());

        let (p, n, w) = ([[0.5, 0.5, 0.5]], [[0.0, 0.0, 1.0]], [2.0]);
        let one = DipoleTree::new(Dipoles::new(&p, &n, &w), TreeParams::default());
        assert_eq!(one.len(), 1);
        let qs = vec![[0.5, 0.5, 0.5], [0.5, 0.5, 2.5], [3.0, 0.0, 0.5]];
        let d = DirectEvaluator::new(Dipoles::new(&p, &n, &w), 0.0);
        assert_eq!(one.field(&qs), d.field(&qs));
        assert_eq!(one.potential(&qs), d.potential(&qs));

        // 1000 copies of one point plus two others: the duplicate leaf exceeds leaf_size.
        let mut p = vec![[0.1, 0.2, 0.3]; 1000];
        let mut n = vec![[0.0, 1.0, 0.0]; 1000];
        p.push([1.0, 1.0, 1.0]);
        n.push([1.0, 0.0, 0.0]);
        p.push([-1.0, 0.0, 0.0]);
        n.push([0.0, 0.0, -1.0]);
        let w = vec![1e-3; p.len()];
        let src = Dipoles::new(&p, &n, &w);
        for softening in [0.0, 1e-2] {
            let params = TreeParams { softening, ..Default::default() };
            let tree = DipoleTree::new(src, params);
            let qs = vec![[0.1, 0.2, 0.3], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5], [0.1, 0.2, 0.31], [5.0, 5.0, 5.0]];
            let (ft, fd) = (tree.field(&qs), DirectEvaluator::new(src, softening).field(&qs));
            let (med, _, max) = field_errors(&ft, &fd);
            assert!(ft.iter().all(|v| v.iter().all(|x| x.is_finite())));
            assert!(med < 1e-6 && max < 1e-3, "softening {softening}: {med} {max}");
            let (ut, ud) = (tree.potential(&qs), DirectEvaluator::new(src, softening).potential(&qs));
            let umax = ud.iter().map(|v| v.abs()).fold(0.0, f64::max);
            for (a, b) in ut.iter().zip(&ud) {
                assert!((a - b).abs() <= 1e-4 * umax, "{a} vs {b}");
            }
        }

        // All sources at one point.
        let p = vec![[2.0, 2.0, 2.0]; 50];
        let n = vec![[0.0, 0.0, 1.0]; 50];
        let w = vec![1.0; 50];
        let tree = DipoleTree::new(Dipoles::new(&p, &n, &w), TreeParams::default());
        assert_eq!(tree.num_nodes(), 1);
        let f = tree.field(&[[2.0, 2.0, 2.0], [2.0, 2.0, 3.0]]);
        assert_eq!(f[0], [0.0; 3]);
        let want = kernel::field([2.0, 2.0, 3.0], [2.0; 3], [0.0, 0.0, 50.0], 0.0);
        assert!(norm([f[1][0] - want[0], f[1][1] - want[1], f[1][2] - want[2]]) < 1e-12);
    }

    #[test]
    fn queries_near_the_origin_stay_finite() {
        // Padding lanes must not overflow for a query next to where a padding entry might sit.
        let c = sphere(1000, 1.0, 51);
        let tree = DipoleTree::new(c.dipoles(), TreeParams::default());
        let q = [[0.0; 3], [1e-40, 0.0, 0.0], [0.0, -1e-200, 1e-160]];
        let (f, u) = (tree.field(&q), tree.potential(&q));
        let (fd, ud) =
            (DirectEvaluator::new(c.dipoles(), 0.0).field(&q), DirectEvaluator::new(c.dipoles(), 0.0).potential(&q));
        for k in 0..q.len() {
            assert!(f[k].iter().all(|v| v.is_finite()) && u[k].is_finite(), "query {k}: {:?} {}", f[k], u[k]);
            assert!((u[k] - ud[k]).abs() < 1e-3, "query {k}: {} vs {}", u[k], ud[k]);
            assert!(norm([0, 1, 2].map(|i| f[k][i] - fd[k][i])) < 1e-2 * (1.0 + norm(fd[k])));
        }
    }

    #[test]
    fn a_tree_that_is_one_leaf_matches_direct() {
        let c = random_cloud(11, 52);
        let tree = DipoleTree::new(c.dipoles(), TreeParams::default());
        assert_eq!(tree.num_nodes(), 1);
        let mut rng = Rng(53);
        let q: Vec<[f64; 3]> =
            (0..50).map(|_| [rng.next(), rng.next(), rng.next()]).chain(c.p.iter().copied()).collect();
        let d = DirectEvaluator::new(c.dipoles(), 0.0);
        let (med, _, max) = field_errors(&tree.field(&q), &d.field(&q));
        assert!(med < 1e-14 && max < 1e-12, "{med} {max}");
        for (a, b) in tree.potential(&q).iter().zip(d.potential(&q)) {
            assert!((a - b).abs() < 1e-12 * (1.0 + b.abs()));
        }
    }

    #[test]
    fn zero_weights_are_harmless() {
        let mut c = sphere(500, 1.0, 15);
        c.w.iter_mut().for_each(|w| *w = 0.0);
        let tree = DipoleTree::new(c.dipoles(), TreeParams::default());
        assert!(tree.field(&c.p).iter().all(|v| *v == [0.0; 3]));
    }

    #[test]
    #[ignore]
    fn walk_stats() {
        let n: usize = std::env::var("TREE_SPEED_N").ok().and_then(|s| s.parse().ok()).unwrap_or(100_000);
        let theta: f64 = std::env::var("TREE_SPEED_THETA").ok().and_then(|s| s.parse().ok()).unwrap_or(0.5);
        let leaf: usize = std::env::var("TREE_SPEED_LEAF").ok().and_then(|s| s.parse().ok()).unwrap_or(16);
        let c = torus(n, 21);
        let tree = DipoleTree::new(c.dipoles(), TreeParams { theta, leaf_size: leaf, ..Default::default() });
        let mut hist = vec![0usize; leaf + 2];
        for (i, nd) in tree.nodes.iter().enumerate() {
            if nd.skip as usize == i + 1 {
                hist[((nd.end - nd.start) as usize).min(leaf + 1)] += 1;
            }
        }
        eprintln!("{} nodes, leaf sizes {hist:?}", tree.nodes.len());
        let stats = std::sync::Mutex::new((0usize, 0usize, 0usize, 0usize));
        let _: Vec<u8> = tree.eval_groups(&c.p, |qs, l, out| {
            let mut st = stats.lock().unwrap();
            st.0 += 1;
            st.1 += qs.len();
            st.2 += l.n_nodes;
            st.3 += l.n_sources;
            out.extend(qs.iter().map(|_| 0u8));
        });
        let (g, q, nodes, pairs) = stats.into_inner().unwrap();
        eprintln!(
            "n {n} theta {theta} leaf {leaf} group {GROUP_SIZE}: {:.1} queries per walk, per group {:.0} nodes, {:.0} sources",
            q as f64 / g as f64,
            nodes as f64 / g as f64,
            pairs as f64 / g as f64
        );
    }

    #[test]
    fn morton_round_trip() {
        for v in [0u64, 1, 2, 0x1f_ffff, 0x15_5555, 123_456] {
            assert_eq!(compact3(spread3(v)), v);
            assert_eq!(compact3(spread3(v) << 1 >> 1), v);
        }
        let (lo, scale) = ([0.0; 3], (1u64 << MORTON_BITS) as f64);
        let code = morton(&[0.25, 0.5, 0.75], lo, scale);
        assert_eq!([compact3(code >> 2), compact3(code >> 1), compact3(code)], [1 << 19, 1 << 20, 3 << 19]);
        assert!(!morton_checked(&[1.0, 0.5, 0.5], lo, scale).1);
        assert!(morton_checked(&[0.999, 0.0, 0.5], lo, scale).1);
    }

    #[test]
    fn results_do_not_depend_on_the_other_queries() {
        let c = torus(5000, 41);
        let tree = DipoleTree::new(c.dipoles(), TreeParams::default());
        let mut rng = Rng(42);
        // Sources, points near the surface, points in empty space and outside the cube.
        let mut q: Vec<[f64; 3]> = c.p.iter().step_by(7).copied().collect();
        q.extend(c.p.iter().step_by(11).map(|p| [p[0] * 1.02, p[1] * 1.02, p[2] + 0.01]));
        q.extend((0..200).map(|_| [3.0 * rng.next() - 1.5, 3.0 * rng.next() - 1.5, rng.next() - 0.5]));
        q.extend((0..20).map(|_| [5.0 * rng.next() + 2.0, rng.next(), rng.next()]));
        let all_f = tree.field(&q);
        let all_u = tree.potential(&q);
        for k in (0..q.len()).step_by(13) {
            assert_eq!(tree.field(&q[k..k + 1])[0], all_f[k], "query {k}");
            assert_eq!(tree.potential(&q[k..k + 1])[0], all_u[k], "query {k}");
        }
        let rev: Vec<[f64; 3]> = q.iter().rev().copied().collect();
        let rev_f = tree.field(&rev);
        assert!(rev_f.iter().rev().eq(all_f.iter()));
        let direct = DirectEvaluator::new(c.dipoles(), 0.0).field(&q);
        let n1 = c.p.iter().step_by(7).count();
        let n2 = n1 + c.p.iter().step_by(11).count();
        let n3 = n2 + 200;
        let surface_scale = direct[..n1].iter().map(|v| norm(*v)).sum::<f64>() / n1 as f64;
        for (name, a, b) in
            [("sources", 0, n1), ("near surface", n1, n2), ("empty space", n2, n3), ("outside", n3, q.len())]
        {
            let (med, p99, max) = field_errors(&all_f[a..b], &direct[a..b]);
            let abs = (a..b).map(|k| norm([0, 1, 2].map(|i| all_f[k][i] - direct[k][i]))).fold(0.0, f64::max);
            eprintln!(
                "{name}: relative median {med:.2e}, p99 {p99:.2e}, max {max:.2e}; max abs / surface |E| {:.2e}",
                abs / surface_scale
            );
            // Off the surface the field of a closed double layer nearly cancels, so there only
            // the absolute error is meaningful.
            if b <= n2 {
                assert!(med < 1e-3 && p99 < 1e-2, "{name}");
            }
            assert!(abs / surface_scale < 1e-3, "{name}");
        }
    }

    #[test]
    fn instruction_sets_agree_bitwise() {
        let c = torus(3000, 31);
        let mut q = c.p.clone();
        q.push([0.0; 3]);
        let tree = DipoleTree::new(c.dipoles(), TreeParams { softening: 1e-3, ..Default::default() });
        let f0 = tree.field_isa(&q, Isa::Baseline);
        let u0 = tree.potential_isa(&q, Isa::Baseline);
        let isa = Isa::detect();
        eprintln!("detected {isa:?}");
        assert_eq!(f0, tree.field_isa(&q, isa));
        assert_eq!(u0, tree.potential_isa(&q, isa));
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            assert_eq!(f0, tree.field_isa(&q, Isa::Avx2));
            assert_eq!(u0, tree.potential_isa(&q, Isa::Avx2));
        }
    }

    /// Process CPU seconds (user + system) from /proc, or 0 where unavailable.
    fn cpu_seconds() -> f64 {
        let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return 0.0 };
        let Some(after) = stat.rsplit_once(')').map(|x| x.1) else { return 0.0 };
        let f: Vec<&str> = after.split_whitespace().collect();
        let ticks = |k: usize| f.get(k).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
        (ticks(11) + ticks(12)) / 100.0
    }

    /// `cargo test --release --lib field::tree::tests::speed -- --ignored --nocapture`; knobs:
    /// `TREE_SPEED_N` (1e6), `TREE_SPEED_SHAPE` (torus, or sphere), `TREE_SPEED_THETA`,
    /// `TREE_SPEED_LEAF`, `TREE_SPEED_GROUP`, `TREE_SPEED_DIRECT` (queries checked against direct),
    /// `TREE_SPEED_ISAS` (time each instruction set), `TREE_SPEED_BUILD_ONLY`.
    #[test]
    #[ignore]
    fn speed() {
        use std::time::Instant;
        let n: usize = std::env::var("TREE_SPEED_N").ok().and_then(|s| s.parse().ok()).unwrap_or(1_000_000);
        let mut c = if std::env::var("TREE_SPEED_SHAPE").as_deref() == Ok("sphere") {
            sphere(n, 1.0, 21)
        } else {
            torus(n, 21)
        };
        // A lumpy surface rather than a perfect one: perturb radially and flip 10 % of normals.
        let mut rng = Rng(22);
        for p in &mut c.p {
            let f = 1.0 + 0.01 * (rng.next() - 0.5);
            *p = [p[0] * f, p[1] * f, p[2] * f];
        }
        flip_some(&mut c, 0.1, 23);
        let theta: f64 = std::env::var("TREE_SPEED_THETA").ok().and_then(|s| s.parse().ok()).unwrap_or(0.5);
        let leaf: usize = std::env::var("TREE_SPEED_LEAF").ok().and_then(|s| s.parse().ok()).unwrap_or(16);
        let params = TreeParams { theta, leaf_size: leaf, ..Default::default() };
        let (t, cpu) = (Instant::now(), cpu_seconds());
        let mut tree = DipoleTree::new(c.dipoles(), params);
        let (build, build_cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - cpu);
        eprintln!("build: {build:.3} s wall, {build_cpu:.2} cpu-s, {} nodes", tree.num_nodes());
        if std::env::var("TREE_SPEED_BUILD_ONLY").is_ok() {
            return;
        }
        if let Some(g) = std::env::var("TREE_SPEED_GROUP").ok().and_then(|s| s.parse().ok()) {
            tree.group_size = g;
        }
        if std::env::var("TREE_SPEED_ISAS").is_ok() {
            let sub: Vec<[f64; 3]> = c.p.iter().step_by(5).copied().collect();
            let mut isas = vec![Isa::Baseline];
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx2") {
                    isas.push(Isa::Avx2);
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    isas.push(Isa::Avx512);
                }
            }
            for isa in isas {
                let cpu = cpu_seconds();
                let _ = tree.field_isa(&sub, isa);
                let t_cpu = cpu_seconds() - cpu;
                eprintln!("{isa:?}: {:.3e} queries per cpu-second", sub.len() as f64 / t_cpu);
            }
        }
        let (t, cpu) = (Instant::now(), cpu_seconds());
        let f = tree.field(&c.p);
        let (eval, eval_cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - cpu);
        let (t, cpu) = (Instant::now(), cpu_seconds());
        let _u = tree.potential(&c.p);
        eprintln!(
            "potential at all sources: {:.3} s wall, {:.2} cpu-s",
            t.elapsed().as_secs_f64(),
            cpu_seconds() - cpu
        );
        let m: usize = std::env::var("TREE_SPEED_DIRECT").ok().and_then(|s| s.parse().ok()).unwrap_or(1000).min(n);
        let sub: Vec<[f64; 3]> = c.p.iter().step_by(n / m).take(m).copied().collect();
        let (t, cpu) = (Instant::now(), cpu_seconds());
        let fd = DirectEvaluator::new(c.dipoles(), 0.0).field(&sub);
        let (direct, direct_cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - cpu);
        eprintln!(
            "cpu seconds: build {build_cpu:.2}, tree field {eval_cpu:.2} ({:.3e} queries per cpu-second), direct {direct_cpu:.2} ({:.3e} queries per cpu-second)",
            n as f64 / eval_cpu,
            m as f64 / direct_cpu
        );
        let ft: Vec<[f64; 3]> = (0..m).map(|k| f[k * (n / m)]).collect();
        let (med, p99, max) = field_errors(&ft, &fd);
        eprintln!(
            "n = {n}, theta = {theta}, leaf = {leaf}, group = {}, threads = {}: build {build:.3} s ({} nodes), field at all sources {eval:.3} s = {:.3e} queries/s; direct {:.3e} queries/s; errors median {med:.2e} p99 {p99:.2e} max {max:.2e}",
            tree.group_size,
            rayon::current_num_threads(),
            tree.num_nodes(),
            n as f64 / eval,
            m as f64 / direct
        );
    }
}

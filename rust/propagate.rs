//! Dipole propagation (paper Algorithm 1), diffusion and the global sign.
//!
//! Flipping a patch only changes its sign, so the greedy loop works on patch-to-patch
//! interaction energies `W_km = sum_{i in m} w_i n_i . E_k(x_i)`, where `E_k` is the field of
//! patch `k`. The dipole-dipole interaction is symmetric, so `W_km = W_mk`. Near pairs (centres
//! closer than `near_factor * (r_k + r_m)`) are summed exactly over their points; far pairs use
//! each patch's total moment at its weighted centre. The loop then keeps one scalar `V_m` per
//! unvisited patch: memory O(P + near pairs), time O(P^2) cheap updates plus the near sums.

use rayon::prelude::*;

use crate::error::{Cancel, Result};
use crate::field::{kernel, DipoleTree, Dipoles, FieldEvaluator, TreeParams};
use crate::linalg::{dot, Vec3};
use crate::patches::Patches;

#[derive(Clone, Copy, Debug)]
pub struct PropagationParams {
    /// Plummer softening length, in the coordinates of the points.
    pub softening: f64,
    /// Patch pairs closer than `near_factor * (r_k + r_m)` interact exactly.
    pub near_factor: f64,
    /// Diffusion passes after propagation, at most (they stop at the first that flips
    /// nothing; 0 turns diffusion off).
    pub diffusion_passes: usize,
    /// Winding numbers (smoothed over the sheet) outside this band flip a point in the
    /// nesting pass; see [`WINDING_BAND`].
    pub nesting_band: (f64, f64),
    /// Also measure, at the end, how well each point agrees with the field of the other
    /// patches ([`Propagated::field_cos`], [`Propagated::field_strength`]); one more field
    /// evaluation.
    pub measure_agreement: bool,
}

/// Diffusion passes by default: passes repeat (each against the field of the signs the last
/// one left) until one flips nothing, at most this many. The paper runs one; a second and third
/// settle the points the first one's flips left disagreeing (bench/accuracy.py's clouds,
/// draws 0-3: 80 better and 50 worse of 480; bench/reconstruct.py's meshes: fewer wrong signs
/// on thin parts and in narrow gaps, which Poisson bridges).
pub const DIFFUSION_PASSES: usize = 3;

impl Default for PropagationParams {
    fn default() -> Self {
        Self { softening: 0.01, near_factor: 2.0, diffusion_passes: DIFFUSION_PASSES, nesting_band: WINDING_BAND, measure_agreement: false }
    }
}

/// A patch whose area-weighted mean prior reaches this is anchored: its sign is taken from the
/// prior and it seeds the propagation.
pub const ANCHOR_EVIDENCE: f64 = 0.2;
/// A point whose prior reaches this in magnitude is certain: no later step flips it against it.
pub const CERTAIN_PRIOR: f64 = 0.999;

#[derive(Clone, Debug)]
pub struct Propagated {
    pub normals: Vec<Vec3>,
    /// +1 or -1 for each patch (before diffusion and the global sign).
    pub patch_sign: Vec<i8>,
    /// Patches in the order they were oriented.
    pub order: Vec<u32>,
    pub diffusion_flips: usize,
    /// Points flipped by the nesting pass (cavity walls, objects turned inside out).
    pub nesting_flips: usize,
    /// Whether the global-sign step flipped everything.
    pub global_flip: bool,
    /// Area-weighted mean winding number at the points after the global sign (about 0.5 on a
    /// closed surface).
    pub mean_winding: f64,
    /// Patches whose sign came from the prior (0 without one).
    pub anchored_patches: usize,
    /// With `measure_agreement`: cosine between each final normal and the field of all other
    /// patches at its point (1 = the field agrees fully), else empty. Points a certain prior
    /// decides are not measured: they count as fully backed (1).
    pub field_cos: Vec<f64>,
    /// With `measure_agreement`: |field of the other patches| at each point, divided by its
    /// median over the measured points (1 at points a certain prior decides), else empty.
    pub field_strength: Vec<f64>,
    /// With `measure_agreement`: mean dot product of each final normal with its kNN
    /// neighbours' (1 = all agree), else empty.
    pub neighbour_agreement: Vec<f64>,
}

/// Builds the evaluator for a set of sources: lets callers choose direct or tree evaluation.
pub type MakeEvaluator<'e> = dyn Fn(Dipoles<'_>) -> Box<dyn FieldEvaluator + '_> + Sync + 'e;

fn moment(w: f64, n: Vec3) -> Vec3 {
    [w * n[0], w * n[1], w * n[2]]
}

/// Exact interaction energy of two point sets: `sum_{i in a} sum_{j in b} m_i . E_j(x_i)`.
fn exact_interaction(points: &[Vec3], moments: &[Vec3], a: &[u32], b: &[u32], eps2: f64) -> f64 {
    let mut total = 0.0;
    for &i in a {
        let (xi, mi) = (points[i as usize], moments[i as usize]);
        let mut e = [0.0; 3];
        for &j in b {
            let f = kernel::field(xi, points[j as usize], moments[j as usize], eps2);
            e = [e[0] + f[0], e[1] + f[1], e[2] + f[2]];
        }
        total += dot(mi, e);
    }
    total
}

/// Exact-to-tree-accuracy `W_ab` for each near pair `(a, b)`, `a < b`: the field of patch `a`
/// (a small Barnes-Hut tree over its points when it is large) at the points of each `b`.
#[allow(clippy::too_many_arguments)]
fn near_energies(
    points: &[Vec3],
    normals: &[Vec3],
    moments: &[Vec3],
    weights: &[f64],
    patches: &Patches,
    pairs: &[(u32, u32)],
    eps2: f64,
    softening: f64,
) -> Vec<f64> {
    // Pairs come grouped by `a` (generated in order of a).
    let groups: Vec<&[(u32, u32)]> = pairs.chunk_by(|x, y| x.0 == y.0).collect();
    groups
        .par_iter()
        .flat_map_iter(|group| {
            let a = group[0].0 as usize;
            let members = patches.members(a);
            if members.len() <= TREE_MIN_PATCH {
                return group
                    .iter()
                    .map(|&(a, b)| exact_interaction(points, moments, patches.members(b as usize), patches.members(a as usize), eps2))
                    .collect::<Vec<_>>();
            }
            let src_points: Vec<Vec3> = members.iter().map(|&i| points[i as usize]).collect();
            let src_normals: Vec<Vec3> = members.iter().map(|&i| normals[i as usize]).collect();
            let src_weights: Vec<f64> = members.iter().map(|&i| weights[i as usize]).collect();
            let tree = DipoleTree::new(
                Dipoles::new(&src_points, &src_normals, &src_weights),
                TreeParams { theta: PROPAGATION_THETA, softening, ..TreeParams::default() },
            );
            group
                .iter()
                .map(|&(_, b)| {
                    let targets = patches.members(b as usize);
                    let queries: Vec<Vec3> = targets.iter().map(|&i| points[i as usize]).collect();
                    let e = tree.field(&queries);
                    targets.iter().zip(&e).map(|(&i, e)| dot(moments[i as usize], *e)).sum()
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Patches up to this size interact by plain pair sums; larger ones get a tree.
const TREE_MIN_PATCH: usize = 64;

struct PatchInteractions {
    centre: Vec<Vec3>,
    moment: Vec<Vec3>,
    /// CSR near lists: `near[near_offsets[k]..near_offsets[k+1]]` = (m, W_km).
    near_offsets: Vec<usize>,
    near: Vec<(u32, f64)>,
    /// Whether each patch has a near patch at all (before pairs of fixed patches are dropped).
    has_near: Vec<bool>,
    eps2: f64,
}

impl PatchInteractions {
    fn new(
        points: &[Vec3],
        normals: &[Vec3],
        moments: &[Vec3],
        weights: &[f64],
        patches: &Patches,
        params: &PropagationParams,
        fixed: &[bool],
        cancel: &dyn Cancel,
    ) -> Result<Self> {
        let count = patches.len();
        let eps2 = params.softening * params.softening;
        let (centre, moment): (Vec<Vec3>, Vec<Vec3>) = (0..count)
            .into_par_iter()
            .map(|p| {
                let mut c = [0.0; 3];
                let mut m = [0.0; 3];
                let mut wsum = 0.0;
                for &i in patches.members(p) {
                    let (x, mi, w) = (points[i as usize], moments[i as usize], weights[i as usize]);
                    c = [c[0] + w * x[0], c[1] + w * x[1], c[2] + w * x[2]];
                    m = [m[0] + mi[0], m[1] + mi[1], m[2] + mi[2]];
                    wsum += w;
                }
                let c = if wsum > 0.0 { [c[0] / wsum, c[1] / wsum, c[2] / wsum] } else { patches.centroid[p] };
                (c, m)
            })
            .unzip();
        // Radii about the weighted centres (which can sit off the plain centroid).
        let radius: Vec<f64> = (0..count)
            .into_par_iter()
            .map(|p| {
                patches
                    .members(p)
                    .iter()
                    .map(|&i| {
                        let d = crate::linalg::sub(points[i as usize], centre[p]);
                        dot(d, d)
                    })
                    .fold(0.0, f64::max)
                    .sqrt()
            })
            .collect();
        let pairs: Vec<(u32, u32)> = (0..count)
            .into_par_iter()
            .flat_map_iter(|a| {
                let (centre, radius) = (&centre, &radius);
                (a + 1..count).filter_map(move |b| {
                    let d = crate::linalg::sub(centre[a], centre[b]);
                    let reach = params.near_factor * (radius[a] + radius[b]);
                    (dot(d, d) < reach * reach).then_some((a as u32, b as u32))
                })
            })
            .collect();
        let mut has_near = vec![false; count];
        for &(a, b) in &pairs {
            has_near[a as usize] = true;
            has_near[b as usize] = true;
        }
        // The greedy loop never reads the energy between two patches whose signs are fixed
        // beforehand (anchors): on a hinted scan most pairs.
        let pairs: Vec<(u32, u32)> = if fixed.is_empty() {
            pairs
        } else {
            pairs.into_iter().filter(|&(a, b)| !(fixed[a as usize] && fixed[b as usize])).collect()
        };
        cancel.check()?;
        let energies = near_energies(points, normals, moments, weights, patches, &pairs, eps2, params.softening);
        cancel.check()?;
        let mut near_offsets = vec![0usize; count + 1];
        for &(a, b) in &pairs {
            near_offsets[a as usize + 1] += 1;
            near_offsets[b as usize + 1] += 1;
        }
        for p in 0..count {
            near_offsets[p + 1] += near_offsets[p];
        }
        let mut cursor = near_offsets.clone();
        let mut near = vec![(0u32, 0.0); pairs.len() * 2];
        for (&(a, b), &w) in pairs.iter().zip(&energies) {
            near[cursor[a as usize]] = (b, w);
            cursor[a as usize] += 1;
            near[cursor[b as usize]] = (a, w);
            cursor[b as usize] += 1;
        }
        Ok(Self { centre, moment, near_offsets, near, has_near, eps2 })
    }

    fn far(&self, k: usize, m: usize) -> f64 {
        dot(self.moment[m], kernel::field(self.centre[m], self.centre[k], self.moment[k], self.eps2))
    }
}

/// The greedy loop: returns each patch's sign and the visiting order. `seeds` are visited
/// first with the given signs (the flattest patch with +1 when there is no prior).
fn greedy_signs(inter: &PatchInteractions, seeds: &[(usize, i8)], cancel: &dyn Cancel) -> Result<(Vec<i8>, Vec<u32>)> {
    let count = inter.centre.len();
    let mut energy = vec![0.0f64; count];
    let mut sign = vec![0i8; count];
    let mut is_near = vec![false; count];
    let mut seeded = vec![false; count];
    for &(p, _) in seeds {
        seeded[p] = true;
    }
    let mut unvisited: Vec<u32> = (0..count as u32).filter(|&p| !seeded[p as usize]).collect();
    let mut order = Vec::with_capacity(count);
    let mut visit = |k: usize, s: i8, unvisited: &[u32], energy: &mut [f64], sign: &mut [i8]| {
        sign[k] = s;
        order.push(k as u32);
        let sf = s as f64;
        let near = &inter.near[inter.near_offsets[k]..inter.near_offsets[k + 1]];
        for &(m, w) in near {
            energy[m as usize] += sf * w;
            is_near[m as usize] = true;
        }
        for &m in unvisited {
            if !is_near[m as usize] {
                energy[m as usize] += sf * inter.far(k, m as usize);
            }
        }
        for &(m, _) in near {
            is_near[m as usize] = false;
        }
    };
    if count == 0 {
        return Ok((sign, vec![]));
    }
    for &(p, s) in seeds {
        visit(p, s, &unvisited, &mut energy, &mut sign);
    }
    let mut step = 0usize;
    while !unvisited.is_empty() {
        step += 1;
        if step % 256 == 0 {
            cancel.check()?;
        }
        let (pos, _) = unvisited
            .iter()
            .enumerate()
            .max_by(|(_, &a), (_, &b)| {
                energy[a as usize].abs().total_cmp(&energy[b as usize].abs()).then(b.cmp(&a))
            })
            .expect("non-empty");
        let m = unvisited.remove(pos) as usize;
        let s = if energy[m] < 0.0 { -1 } else { 1 };
        visit(m, s, &unvisited, &mut energy, &mut sign);
    }
    Ok((sign, order))
}

/// Field at the points `at` from all sources outside each point's own patch.
fn field_of_other_patches(
    points: &[Vec3],
    weights: &[f64],
    normals: &[Vec3],
    patches: &Patches,
    eps2: f64,
    make: &MakeEvaluator<'_>,
    at: &[usize],
) -> Vec<Vec3> {
    if at.is_empty() {
        return Vec::new();
    }
    let evaluator = make(Dipoles::new(points, normals, weights));
    let queries: Vec<Vec3> = at.iter().map(|&i| points[i]).collect();
    let mut e = evaluator.field(&queries);
    e.par_iter_mut().zip(at).for_each(|(t, &i)| {
        let xi = points[i];
        let mut own = [0.0; 3];
        for &j in patches.members(patches.labels[i] as usize) {
            let j = j as usize;
            let f = kernel::field(xi, points[j], moment(weights[j], normals[j]), eps2);
            own = [own[0] + f[0], own[1] + f[1], own[2] + f[2]];
        }
        *t = [t[0] - own[0], t[1] - own[1], t[2] - own[2]];
    });
    e
}

/// Below this mean winding number the cloud encloses too little to tell inside from outside.
const ENCLOSING_WINDING: f64 = 0.1;
/// Below this normalised flux the cloud has no convex side either: it is flat.
const CURVED_FLUX: f64 = 0.02;

/// Positive when `normals` already point outward, negative when all should flip.
///
/// 1. A closed (or nearly closed) surface: its winding number is about +1/2 at its own points
///    with outward normals and -1/2 with inward ones.
/// 2. An open surface that encloses little (a bowl, a terrain): the flux of the position field,
///    `sum a_i n_i . (x_i - c)`, is positive when normals point to the convex side (for a closed
///    surface it is three times the volume, so this agrees with 1).
/// 3. A flat cloud: normals point to the positive side of the axis they are closest to.
fn outward_sign(points: &[Vec3], normals: &[Vec3], weights: &[f64], mean_winding: f64) -> f64 {
    if mean_winding.abs() > ENCLOSING_WINDING {
        return mean_winding;
    }
    let total: f64 = weights.iter().sum();
    if !(total > 0.0) {
        return 1.0;
    }
    let mut centre = [0.0; 3];
    let mut mean_normal = [0.0; 3];
    for ((p, n), &w) in points.iter().zip(normals).zip(weights) {
        for a in 0..3 {
            centre[a] += w * p[a] / total;
            mean_normal[a] += w * n[a] / total;
        }
    }
    let (flux, radius) = points.iter().zip(normals).zip(weights).fold((0.0, 0.0f64), |(f, r), ((p, n), &w)| {
        let d = crate::linalg::sub(*p, centre);
        (f + w * dot(*n, d), r.max(dot(d, d).sqrt()))
    });
    if radius > 0.0 && (flux / (total * radius)).abs() > CURVED_FLUX {
        return flux;
    }
    let axis = (0..3).max_by(|&a, &b| mean_normal[a].abs().total_cmp(&mean_normal[b].abs())).unwrap_or(2);
    if mean_normal[axis] < 0.0 { -1.0 } else { 1.0 }
}

/// A point whose winding number (from the whole oriented cloud) leaves this band sits on a
/// sheet oriented against its surroundings: about 1/2 is right, 3/2 is the wall of a cavity
/// facing into the material (or the inside of a cup turned outward: about 1.3, as the
/// opening lets some of the winding out), -1/2 a separate object turned inside out. The upper
/// edge is halfway between right and wrong; the lower edge is wider, as open surfaces dip
/// below 0 near their borders (bench/accuracy.py: 0.0 cost 3% on the noisy open meshes).
pub const WINDING_BAND: (f64, f64) = (-0.25, 1.0);
/// Neighbours within this |cos| of the tangent plane count as the same sheet.
const SAME_SHEET_COS: f64 = 0.5;
/// Opening angle of the trees behind propagation (interactions, diffusion, winding numbers,
/// nesting): 0.7 rather than the tree's default 0.5, which is about three times as accurate
/// (errors near 1e-3 of a unit winding number) at about 1.4 times the cost. The signs these
/// stages choose need far less: on the 120 clouds of bench/accuracy.py every condition's mean
/// outward share came out the same to within 0.0002, and the stage 25% faster (79 -> 58 ms on
/// 10k-point meshes).
pub const PROPAGATION_THETA: f64 = 0.7;

/// Rounds of the nesting pass.
const NESTING_PASSES: usize = 4;

/// `sign` times the mean of `values` over each point of `at` and its kNN neighbours on the
/// same sheet (displaced along the tangent plane rather than across a thin wall).
fn same_sheet_mean(points: &[Vec3], normals: &[Vec3], values: &[f64], sign: f64, (k, knn): (usize, &[u32]), at: &[usize]) -> Vec<f64> {
    at.par_iter()
        .map(|&i| {
            let (p, n) = (points[i], normals[i]);
            let (mut sum, mut count) = (values[i], 1.0);
            for &j in &knn[i * k + 1..(i + 1) * k] {
                let d = crate::linalg::sub(points[j as usize], p);
                let len = dot(d, d).sqrt();
                if len > 0.0 && dot(d, n).abs() < SAME_SHEET_COS * len {
                    sum += values[j as usize];
                    count += 1.0;
                }
            }
            sign * sum / count
        })
        .collect()
}

/// Seeds of the greedy loop: the anchored patches (area-weighted mean prior over the points
/// that have one, at least [`ANCHOR_EVIDENCE`] in magnitude), strongest first, or the flattest patch with +1; and how
/// many of them are anchors.
fn seed_patches(areas: &[f64], prior: Option<&[f64]>, patches: &Patches) -> (Vec<(usize, i8)>, usize) {
    let mut anchored: Vec<(usize, f64)> = match prior {
        Some(prior) => (0..patches.len())
            .filter_map(|p| {
                // Mean over the points with any evidence: a few trusted normals in a patch
                // anchor it as surely as a sensor seeing all of it.
                let (mut sum, mut total) = (0.0, 0.0);
                for &i in patches.members(p) {
                    if prior[i as usize] != 0.0 {
                        sum += areas[i as usize] * prior[i as usize];
                        total += areas[i as usize];
                    }
                }
                let evidence = if total > 0.0 { sum / total } else { 0.0 };
                (evidence.abs() >= ANCHOR_EVIDENCE).then_some((p, evidence))
            })
            .collect(),
        None => Vec::new(),
    };
    if anchored.is_empty() {
        return (if patches.is_empty() { vec![] } else { vec![(patches.flattest(), 1)] }, 0);
    }
    anchored.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()).then(a.0.cmp(&b.0)));
    let count = anchored.len();
    (anchored.into_iter().map(|(p, e)| (p, if e < 0.0 { -1 } else { 1 })).collect(), count)
}

fn certain(prior: Option<&[f64]>, i: usize) -> Option<f64> {
    prior.map(|p| p[i]).filter(|v| v.abs() >= CERTAIN_PRIOR)
}

/// Whether point `i` has prior evidence enough to anchor a patch: the nesting pass leaves it
/// alone (a hint may well ask for inward normals, which have winding numbers about -1/2).
fn hinted(prior: Option<&[f64]>, i: usize) -> bool {
    prior.is_some_and(|p| p[i].abs() >= ANCHOR_EVIDENCE)
}

/// The part of propagation that depends only on the coherent normals and the dipole weights:
/// patch-to-patch interaction energies. Runs with different priors (a probe without one, then
/// the hinted run) share it.
pub struct Interactions {
    inter: PatchInteractions,
    /// Patches whose mutual energies were not computed (both fixed by anchors); empty: none.
    fixed: Vec<bool>,
    /// Per-point dipole strength: area times confidence.
    weights: Vec<f64>,
    /// Patches with no near patch (a small separate object) only see far fields, too weak to
    /// second-guess their coherent orientation point by point: diffusion leaves them alone.
    isolated: Vec<bool>,
}

impl Interactions {
    /// `areas` per point, `confidence` optional per-point confidences in [0, 1]: the dipole
    /// strengths are their product. `normals` must be coherent within each patch. `fixed`,
    /// optional, marks patches whose signs the run will fix beforehand ([`anchored`]): the
    /// energies between two of them are skipped, so only runs anchoring at least those may
    /// use the result.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        points: &[Vec3],
        normals: &[Vec3],
        areas: &[f64],
        confidence: Option<&[f64]>,
        patches: &Patches,
        params: &PropagationParams,
        fixed: Option<&[bool]>,
        cancel: &dyn Cancel,
    ) -> Result<Self> {
        let fixed = fixed.map(<[bool]>::to_vec).unwrap_or_default();
        if !fixed.is_empty() && fixed.len() != patches.len() {
            return Err(crate::error::DipoleError::InvalidArgument(format!(
                "fixed has {} entries for {} patches",
                fixed.len(),
                patches.len()
            )));
        }
        let weights: Vec<f64> = match confidence {
            Some(c) => areas.iter().zip(c).map(|(a, c)| a * c).collect(),
            None => areas.to_vec(),
        };
        let moments: Vec<Vec3> = normals.par_iter().zip(&weights).map(|(n, &w)| moment(w, *n)).collect();
        let inter = PatchInteractions::new(points, normals, &moments, &weights, patches, params, &fixed, cancel)?;
        let isolated = inter.has_near.iter().map(|&near| !near).collect();
        Ok(Self { inter, fixed, weights, isolated })
    }

    /// Whether a run anchoring the patches `anchors` may use these interactions.
    pub fn serves(&self, anchors: &[bool]) -> bool {
        self.fixed.is_empty() || (self.fixed.len() == anchors.len() && self.fixed.iter().zip(anchors).all(|(&f, &a)| !f || a))
    }
}

/// The patches a prior anchors (see [`ANCHOR_EVIDENCE`]): their signs are fixed before the
/// greedy loop.
pub fn anchored(areas: &[f64], prior: Option<&[f64]>, patches: &Patches) -> Vec<bool> {
    let (seeds, count) = seed_patches(areas, prior, patches);
    let mut out = vec![false; patches.len()];
    for &(p, _) in &seeds[..count] {
        out[p] = true;
    }
    out
}

/// Orients coherent patches globally.
///
/// `areas` are per-point areas, `confidence` optional per-point confidences in [0, 1]; the
/// dipole strengths are their product. `normals` must be coherent within each patch.
/// `prior`, optional, is evidence in [-1, 1] per point about the sign of its given normal
/// (positive: it is right as given; from a sensor position, an up direction or known
/// normals): patches with enough of it are anchored and seed the propagation, which then
/// orients the rest by their field, and points with a prior of magnitude
/// [`CERTAIN_PRIOR`] end with its sign whatever the later steps say. With anchors, the prior
/// also fixes the global sign (the winding-number rule is skipped).
#[allow(clippy::too_many_arguments)]
pub fn propagate(
    points: &[Vec3],
    normals: &[Vec3],
    areas: &[f64],
    confidence: Option<&[f64]>,
    prior: Option<&[f64]>,
    patches: &Patches,
    knn: (usize, &[u32]),
    params: PropagationParams,
    make: &MakeEvaluator<'_>,
    cancel: &dyn Cancel,
) -> Result<Propagated> {
    let fixed = anchored(areas, prior, patches);
    let interactions = Interactions::new(points, normals, areas, confidence, patches, &params, Some(&fixed), cancel)?;
    propagate_with(&interactions, points, normals, areas, prior, patches, knn, params, make, cancel)
}

/// Most points the probe's mean winding number is taken over (an even stride through the
/// cloud): its error is far below the [`ENCLOSING_WINDING`]-sized margins it is compared with.
pub const PROBE_SAMPLE: usize = 20_000;
/// ... and the probe's (an even stride: a mean of values in [0, 1] whose thresholds lie 0.1
/// or more from where closed and open clouds put it; on bench/accuracy.py's clouds and the
/// real captures every decision it makes was the same over 20,000).
pub const PROBE_QUERIES: usize = 4_000;

/// A quick look at how much the cloud encloses: the greedy loop without a prior, then the
/// area-weighted mean of `min(|w|, 1)`, `w` the winding number, over at most
/// [`PROBE_QUERIES`] evenly strided points (no diffusion, nesting or global sign). About 1/2
/// for closed surfaces, near 0 for an open one (a terrain, a single view). Taking `|w|` per
/// point keeps a separate object that the greedy loop turned inside out (-1/2 at its points,
/// which nesting would fix later) from cancelling the others; the cap keeps a few
/// near-singular values (coincident points without softening) from deciding.
#[allow(clippy::too_many_arguments)]
pub fn probe_enclosure(
    interactions: &Interactions,
    points: &[Vec3],
    normals: &[Vec3],
    areas: &[f64],
    patches: &Patches,
    make: &MakeEvaluator<'_>,
    cancel: &dyn Cancel,
) -> Result<f64> {
    let (seeds, _) = seed_patches(areas, None, patches);
    let (patch_sign, _) = greedy_signs(&interactions.inter, &seeds, cancel)?;
    let normals = signed_by_patch(normals, &patches.labels, &patch_sign);
    let sample = strided_sample(points.len(), PROBE_QUERIES);
    let queries: Vec<Vec3> = sample.iter().map(|&i| points[i]).collect();
    let winding = make(Dipoles::new(points, &normals, areas)).potential(&queries);
    let (mut sum, mut total) = (0.0, 0.0);
    for (&i, w) in sample.iter().zip(&winding) {
        sum += areas[i] * w.abs().min(1.0);
        total += areas[i];
    }
    Ok(if total > 0.0 { sum / total } else { 0.0 })
}

/// Every `ceil(n / most)`-th index of `0..n`: all of them when `n <= most`.
fn strided_sample(n: usize, most: usize) -> Vec<usize> {
    let stride = n.div_ceil(most.max(1)).max(1);
    (0..n).step_by(stride).collect()
}

fn signed_by_patch(normals: &[Vec3], labels: &[u32], patch_sign: &[i8]) -> Vec<Vec3> {
    normals
        .par_iter()
        .zip(labels)
        .map(|(n, &l)| if patch_sign[l as usize] < 0 { [-n[0], -n[1], -n[2]] } else { *n })
        .collect()
}

/// [`propagate`] on interactions built beforehand for the same `normals` (and confidences).
///
/// With a prior, the work at points it already decides is skipped: diffusion and agreement
/// are evaluated only where no certain prior holds, the winding number only where the
/// nesting pass may act (points without anchoring evidence and their neighbours) and on an
/// even sample for the mean.
#[allow(clippy::too_many_arguments)]
pub fn propagate_with(
    interactions: &Interactions,
    points: &[Vec3],
    normals: &[Vec3],
    areas: &[f64],
    prior: Option<&[f64]>,
    patches: &Patches,
    knn: (usize, &[u32]),
    params: PropagationParams,
    make: &MakeEvaluator<'_>,
    cancel: &dyn Cancel,
) -> Result<Propagated> {
    let weights = &interactions.weights[..];
    let isolated = &interactions.isolated;
    let eps2 = params.softening * params.softening;
    let given = normals;
    let (seeds, anchored_patches) = seed_patches(areas, prior, patches);
    if !interactions.serves(&anchored(areas, prior, patches)) {
        return Err(crate::error::DipoleError::InvalidArgument("interactions were built for other anchors".into()));
    }
    let (patch_sign, order) = greedy_signs(&interactions.inter, &seeds, cancel)?;
    let mut normals = signed_by_patch(normals, &patches.labels, &patch_sign);
    let n = points.len();
    // Where a certain prior decides the sign, nothing later may flip it: no need to look.
    let open_to_diffusion: Vec<usize> =
        (0..n).filter(|&i| !isolated[patches.labels[i] as usize] && certain(prior, i).is_none()).collect();

    let mut diffusion_flips = 0;
    for _ in 0..params.diffusion_passes {
        cancel.check()?;
        let e = field_of_other_patches(points, weights, &normals, patches, eps2, make, &open_to_diffusion);
        let mut flips = 0;
        for (&i, e) in open_to_diffusion.iter().zip(&e) {
            let n = &mut normals[i];
            if dot(*n, *e) < 0.0 {
                *n = [-n[0], -n[1], -n[2]];
                flips += 1;
            }
        }
        diffusion_flips += flips;
        if flips == 0 {
            break;
        }
    }

    // Global sign, then nesting: the winding number (area weights only). Without a prior at
    // every point; with one, where the nesting pass can act and on a sample for the mean.
    cancel.check()?;
    let (evaluated, sample) = match prior {
        None => ((0..n).collect::<Vec<usize>>(), None),
        Some(_) => {
            let mut wanted = vec![false; n];
            let (k, graph) = knn;
            for i in (0..n).filter(|&i| !hinted(prior, i)) {
                for &j in &graph[i * k..(i + 1) * k] {
                    wanted[j as usize] = true;
                }
            }
            let sample = strided_sample(n, PROBE_SAMPLE);
            for &i in &sample {
                wanted[i] = true;
            }
            ((0..n).filter(|&i| wanted[i]).collect(), Some(sample))
        }
    };
    let winding_at = |normals: &[Vec3]| {
        let queries: Vec<Vec3> = evaluated.iter().map(|&i| points[i]).collect();
        let values = make(Dipoles::new(points, normals, areas)).potential(&queries);
        let mut winding = vec![f64::NAN; n];
        for (&i, v) in evaluated.iter().zip(values) {
            winding[i] = v;
        }
        winding
    };
    let mut winding = winding_at(&normals);
    let mean = |w: &[f64]| {
        let (mut sum, mut total) = (0.0, 0.0);
        let mut add = |i: usize| {
            sum += w[i] * areas[i];
            total += areas[i];
        };
        match &sample {
            None => (0..n).for_each(&mut add),
            Some(sample) => sample.iter().copied().for_each(&mut add),
        }
        if total > 0.0 { sum / total } else { 0.0 }
    };
    let global_flip = anchored_patches == 0 && outward_sign(points, &normals, areas, mean(&winding)) < 0.0;
    if global_flip {
        normals.par_iter_mut().for_each(|n| *n = [-n[0], -n[1], -n[2]]);
        winding.par_iter_mut().for_each(|w| *w = -*w);
    }
    // Anchors may ask for inward normals (a room scanned from inside): then the winding
    // numbers of a right orientation are about -1/2 and the band is mirrored.
    let nesting_sign = if anchored_patches > 0 && mean(&winding) < 0.0 { -1.0 } else { 1.0 };
    let nestable: Vec<usize> = (0..n).filter(|&i| !hinted(prior, i)).collect();
    let mut nesting_flips = 0;
    for _ in 0..NESTING_PASSES {
        if nestable.is_empty() {
            break;
        }
        cancel.check()?;
        let smoothed = same_sheet_mean(points, &normals, &winding, nesting_sign, knn, &nestable);
        let mut flipped = Vec::new();
        for (&i, &w) in nestable.iter().zip(&smoothed) {
            if !(params.nesting_band.0..=params.nesting_band.1).contains(&w) {
                let n = &mut normals[i];
                *n = [-n[0], -n[1], -n[2]];
                flipped.push(i);
            }
        }
        if flipped.is_empty() {
            break;
        }
        nesting_flips += flipped.len();
        add_flip_winding(&mut winding, points, &normals, areas, &flipped, params.softening, &evaluated);
    }
    // Certain priors win over every step above (they were protected in diffusion and
    // nesting; this covers a patch whose seed sign went against a few of its points).
    if prior.is_some() {
        let mut flipped = Vec::new();
        for (i, n) in normals.iter_mut().enumerate() {
            if let Some(p) = certain(prior, i) {
                if dot(*n, given[i]) * p < 0.0 {
                    *n = [-n[0], -n[1], -n[2]];
                    flipped.push(i);
                }
            }
        }
        if !flipped.is_empty() {
            add_flip_winding(&mut winding, points, &normals, areas, &flipped, params.softening, &evaluated);
        }
    }
    let mean_winding = mean(&winding);
    let (field_cos, field_strength, neighbour_agreement) = if params.measure_agreement {
        let measured: Vec<usize> = (0..n).filter(|&i| certain(prior, i).is_none()).collect();
        let (cos, strength) = field_agreement(points, &normals, weights, patches, eps2, make, &measured);
        (cos, strength, neighbour_dots(&normals, knn))
    } else {
        (Vec::new(), Vec::new(), Vec::new())
    };
    Ok(Propagated {
        normals,
        patch_sign,
        order,
        diffusion_flips,
        nesting_flips,
        global_flip,
        mean_winding,
        anchored_patches,
        field_cos,
        field_strength,
        neighbour_agreement,
    })
}
/// Mean of `n_i . n_j` over each point's kNN neighbours (itself excluded).
fn neighbour_dots(normals: &[Vec3], (k, knn): (usize, &[u32])) -> Vec<f64> {
    (0..normals.len())
        .into_par_iter()
        .map(|i| {
            let row = &knn[i * k + 1..(i + 1) * k];
            if row.is_empty() {
                return 1.0;
            }
            row.iter().map(|&j| dot(normals[i], normals[j as usize])).sum::<f64>() / row.len() as f64
        })
        .collect()
}

/// Updates `winding` at the points `at` for the sign flips of the points in `flipped`, whose
/// new normals are in `normals`: each flip changes its dipole's potential from `-u` to `u`,
/// so the winding number gains twice the potential of the flipped dipoles. A tree over the
/// flipped points alone is far cheaper than the whole cloud's again.
fn add_flip_winding(winding: &mut [f64], points: &[Vec3], normals: &[Vec3], areas: &[f64], flipped: &[usize], softening: f64, at: &[usize]) {
    let src_points: Vec<Vec3> = flipped.iter().map(|&i| points[i]).collect();
    let src_normals: Vec<Vec3> = flipped.iter().map(|&i| normals[i]).collect();
    let src_areas: Vec<f64> = flipped.iter().map(|&i| areas[i]).collect();
    let tree = DipoleTree::new(Dipoles::new(&src_points, &src_normals, &src_areas), TreeParams { theta: PROPAGATION_THETA, softening, ..TreeParams::default() });
    let queries: Vec<Vec3> = at.iter().map(|&i| points[i]).collect();
    let change = tree.potential(&queries);
    for (&i, c) in at.iter().zip(change) {
        winding[i] += 2.0 * c;
    }
}

/// Cosine between each normal and the field of all other patches at its point, and that
/// field's magnitude over its median, at the points `measured`: how firmly the rest of the
/// cloud backs each sign. Points not measured (a certain prior decides them) get 1 and 1.
fn field_agreement(
    points: &[Vec3],
    normals: &[Vec3],
    weights: &[f64],
    patches: &Patches,
    eps2: f64,
    make: &MakeEvaluator<'_>,
    measured: &[usize],
) -> (Vec<f64>, Vec<f64>) {
    let e = field_of_other_patches(points, weights, normals, patches, eps2, make, measured);
    let magnitude: Vec<f64> = e.par_iter().map(|e| dot(*e, *e).sqrt()).collect();
    let mut cos = vec![1.0; points.len()];
    for ((&i, e), &m) in measured.iter().zip(&e).zip(&magnitude) {
        cos[i] = if m > 0.0 { (dot(normals[i], *e) / m).clamp(-1.0, 1.0) } else { 0.0 };
    }
    let mut sorted = magnitude.clone();
    let median = if sorted.is_empty() {
        0.0
    } else {
        let mid = sorted.len() / 2;
        *sorted.select_nth_unstable_by(mid, f64::total_cmp).1
    };
    let mut strength = vec![1.0; points.len()];
    for (&i, &m) in measured.iter().zip(&magnitude) {
        strength[i] = if median > 0.0 { m / median } else { 0.0 };
    }
    (cos, strength)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::NeverCancel;
    use crate::pipeline::{prepare, Options};

    fn sphere(n: usize) -> Vec<Vec3> {
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let t = std::f64::consts::PI * (3.0 - 5f64.sqrt()) * i as f64;
                [r * t.cos(), r * t.sin(), z]
            })
            .collect()
    }

    fn run(points: &[Vec3], prior: Option<&dyn Fn(usize, Vec3) -> f64>) -> Propagated {
        let opts = Options::default();
        let prep = prepare(points, None, &opts, &NeverCancel).unwrap();
        let coherent = crate::coherence::coherent_by_mst(&prep.points, &prep.normals, &prep.patches, prep.k, &prep.knn);
        let prior: Option<Vec<f64>> = prior.map(|f| (0..points.len()).map(|i| f(i, coherent[i])).collect());
        let make = crate::pipeline::default_evaluator(prep.spacing);
        let params = PropagationParams { softening: prep.spacing, measure_agreement: true, ..Default::default() };
        propagate(&prep.points, &coherent, &prep.areas, None, prior.as_deref(), &prep.patches, (prep.k, &prep.knn), params, &make, &NeverCancel)
            .unwrap()
    }

    fn inward_share(points: &[Vec3], normals: &[Vec3]) -> f64 {
        points.iter().zip(normals).filter(|(p, n)| dot(**p, **n) < 0.0).count() as f64 / points.len() as f64
    }

    #[test]
    fn without_prior_a_sphere_faces_outward_and_agreement_is_high() {
        let points = sphere(3000);
        let out = run(&points, None);
        assert_eq!(out.anchored_patches, 0);
        assert!(inward_share(&points, &out.normals) < 0.01);
        let agreeing = out.field_cos.iter().zip(&out.neighbour_agreement).filter(|(c, a)| **c > 0.5 && **a > 0.5).count();
        assert!(agreeing as f64 > 0.95 * points.len() as f64, "{agreeing}");
    }

    #[test]
    fn diffusion_repeats_until_no_point_flips() {
        // A cap turned inward across its patches (5% of the points): each pass turns the points
        // whose other patches' field is now right, so the cap shrinks from its rim pass by pass.
        let points = sphere(3000);
        let prep = prepare(&points, None, &Options::default(), &NeverCancel).unwrap();
        let mut coherent = crate::coherence::coherent_by_mst(&prep.points, &prep.normals, &prep.patches, prep.k, &prep.knn);
        for (n, p) in coherent.iter_mut().zip(&points) {
            if p[2] > 0.9 {
                *n = [-n[0], -n[1], -n[2]];
            }
        }
        let make = crate::pipeline::default_evaluator(prep.spacing);
        let with_passes = |passes: usize| {
            let params = PropagationParams { softening: prep.spacing, diffusion_passes: passes, ..Default::default() };
            propagate(&prep.points, &coherent, &prep.areas, None, None, &prep.patches, (prep.k, &prep.knn), params, &make, &NeverCancel)
                .unwrap()
        };
        let inward = |passes: usize| inward_share(&points, &with_passes(passes).normals);
        let (none, one, default) = (inward(0), inward(1), inward(DIFFUSION_PASSES));
        assert!(none > 0.04 && one < none && default < one, "{none} {one} {default}");
        // Enough passes turn the whole cap, then stop: more flip nothing more.
        let (settled, more) = (with_passes(200), with_passes(400));
        assert!(inward_share(&points, &settled.normals) < 0.002, "{}", inward_share(&points, &settled.normals));
        assert_eq!(settled.diffusion_flips, more.diffusion_flips);
    }

    #[test]
    fn sparse_certain_inward_prior_anchors_the_whole_sphere_inward() {
        let points = sphere(3000);
        // Every 25th point is known to face inward: certain evidence against outward normals.
        let prior = |i: usize, n: Vec3| if i % 25 == 0 { -dot(n, points[i]).signum() } else { 0.0 };
        let out = run(&points, Some(&prior));
        assert!(out.anchored_patches > 0);
        assert!(!out.global_flip);
        assert!(inward_share(&points, &out.normals) > 0.99, "{}", inward_share(&points, &out.normals));
    }

    #[test]
    fn probe_tells_a_closed_sphere_from_an_open_sheet() {
        let probe = |points: &[Vec3]| {
            let prep = prepare(points, None, &Options::default(), &NeverCancel).unwrap();
            let coherent = crate::coherence::coherent_by_mst(&prep.points, &prep.normals, &prep.patches, prep.k, &prep.knn);
            let params = PropagationParams { softening: prep.spacing, ..Default::default() };
            let make = crate::pipeline::default_evaluator(prep.spacing);
            let inter = Interactions::new(&prep.points, &coherent, &prep.areas, None, &prep.patches, &params, None, &NeverCancel).unwrap();
            probe_enclosure(&inter, &prep.points, &coherent, &prep.areas, &prep.patches, &make, &NeverCancel).unwrap()
        };
        let closed = probe(&sphere(3000));
        assert!((0.4..0.6).contains(&closed), "{closed}");
        let sheet: Vec<Vec3> = (0..3000).map(|i| [(i % 60) as f64 / 60.0, (i / 60) as f64 / 50.0, 0.1 * ((i % 60) as f64 / 60.0).powi(2)]).collect();
        let open = probe(&sheet);
        assert!(open < 0.1, "{open}");
    }
}

"""The side of the local medial surface: evidence about normal signs on thin walls.

On a wall a few point spacings thick, a point's neighbourhood holds points of both faces. Their
offsets along the point's normal, ``d_j = n_i . (x_j - x_i)``, form two clusters: one at 0 (its
own face) and one at ``+t`` or ``-t`` (the other face), and the outward normal of a face points
away from the other one, i.e. away from the wall's mid-surface. Dipole propagation cannot see
this (the two faces' dipoles cancel at a distance), so it is given to the pipeline as evidence,
in the form `hints.prior` uses: a number in [-1, 1] per point, positive where the given normal
already points away from the mid-surface.

The rule (`side_evidence`), per point:

1. Offsets of the ``k`` nearest neighbours in the point's normal frame; a quadric ``d ~ a + b u
   + c v + e u^2 + f uv + g v^2`` fitted to all of them is taken off, so that a curved wall (both
   faces bend together) looks flat, and a single curved surface leaves only its noise.
2. The residuals are split into two clusters along the normal by Otsu's criterion (the split of
   the sorted values with the least within-cluster sum of squares), and the split is refitted
   as two parallel sheets: one quadric with an offset for each cluster (a single quadric through
   both sheets tilts towards whichever has more points on one side and smears both).
3. The neighbourhood counts as two-sheet when the split is clear: the sheets' offset is at
   least `min_separation` times the pooled spread about them (or `loose_separation` times where
   the region around the point is bimodal along the normal: noisy walls) and at least `min_gap` point spacings (the spacing
   from the own cluster's density), the smaller cluster holds at least `min_share` of the
   neighbours, and the clusters overlap laterally (their lateral centroids less than
   `max_lateral` of the neighbourhood radius apart: a crease or a step puts its "other sheet" to
   one side).
4. Every point is judged against the mid-surfaces (halfway between the two sheets) of its
   `VOTERS` nearest two-sheet neighbourhoods, its own included: each says ``+1`` when the point
   lies on the side the given normal points to, i.e. the normal points away from the other
   sheet, scaled by how clearly (0 at the mid-surface, full at `full_margin` spreads from it).
   Their mean, times ``min(1, voters / full_voters)`` and `reliability`, is the evidence; a
   point with fewer than `min_voters` two-sheet voters gets none (isolated splits are noise).

Everything else gets 0: a single sheet, a crease, three or more sheets in one neighbourhood
(two slabs one spacing apart: the middle faces have a sheet on either side, and neither side
is "away from the other sheet"), and points too near the mid-surface to tell.

The rule cannot tell a wall (material between the sheets) from a gap (air between two thick
parts, e.g. an arm against a body): on a gap it is wrong with the same confidence. Magnitudes
are calibrated on walls (bench/accuracy.py's thin-wall set: about 99% right at 0.6 and above,
98% over all the evidence it gives); `reliability` caps them below `hints.CERTAIN` by default,
so a caller decides what survives propagation.
"""

from __future__ import annotations

import numpy as np

__all__ = ["side_evidence", "wall_faces", "two_sheet_share", "DEFAULT_K"]

#: `side_evidence`'s largest magnitude by default: below `hints.CERTAIN`, so that propagation
#: can still overrule it.
SIDE_RELIABILITY = 0.9
#: Neighbours per point when no kNN graph is given: a wall one spacing thick still has about
#: 15 of them on the other face.
DEFAULT_K = 40
#: Nearest neighbours (the point itself first) whose mid-surfaces judge a point's side.
VOTERS = 16
#: Points per chunk of the vectorised fit (bounds memory at about 40 MB per chunk with k = 40).
_CHUNK = 16_384


def side_evidence(
    points,
    normals,
    knn=None,
    *,
    k=DEFAULT_K,
    min_separation=4.5,
    min_gap=0.5,
    min_share=0.2,
    max_lateral=0.4,
    full_margin=2.0,
    min_voters=4,
    full_voters=8,
    reliability=SIDE_RELIABILITY,
    loose_separation=3.0,
    max_kurtosis=2.0,
    min_support=0.5,
):
    """Evidence in [-1, 1] that each given normal points away from the other face of a thin wall.

    Parameters
    ----------
    points : (n, 3) float
        The cloud (any scale: every length is relative to the local point spacing).
    normals : (n, 3) float
        Unoriented normals, one per point (unit length not needed; a zero row gets 0).
    knn : (n, m) int, optional
        Indices of each point's nearest neighbours, itself first, nearest first
        (`dipole_rs._core.knn`); the first `k` columns are used. Computed when None.
    k : int, optional
        Neighbours per point (at least 12).
    min_separation : float, optional
        Least offset between the two fitted sheets, in standard deviations of the neighbours
        about them (a single noisy sheet split in two gives about 2.7, a crease about 3.5).
    min_gap : float, optional
        Least gap between the clusters in point spacings.
    min_share : float, optional
        Least share of the neighbours in the smaller cluster.
    max_lateral : float, optional
        Largest distance between the clusters' lateral centroids, in neighbourhood radii.
    full_margin : float, optional
        Distance from the mid-surface, in pooled within-cluster standard deviations, at which a
        point's evidence reaches `reliability` (linear from 0 at the mid-surface).
    loose_separation : float or None, optional
        A split at least this clear (in the units of `min_separation`) also counts where the
        region is bimodal along the normal: the mean kurtosis of the offsets about the single
        quadric over the `VOTERS` nearest neighbourhoods at most `max_kurtosis` (one noisy
        sheet: about 3; two sheets: under 2). None: only `min_separation` counts.
    max_kurtosis : float, optional
        See `loose_separation`.
    min_support : float, optional
        Least share of a point's `k` neighbours that have evidence themselves for it to keep its
        own (0: no such test).
    min_voters : int, optional
        Least number of two-sheet neighbourhoods among a point's `VOTERS` nearest points (itself
        included) for it to get any evidence: isolated splits (noise on a single sheet) say
        nothing.
    full_voters : int, optional
        Evidence is scaled by ``min(1, voters / full_voters)``.
    reliability : float, optional
        Largest magnitude returned, in [0, 1] (values of at least `hints.CERTAIN` make the
        pipeline keep the sign whatever propagation says).

    Returns
    -------
    (n,) float64
        Positive where the normal as given points away from the other face (outward on a thin
        wall), negative where it points towards it, 0 where the neighbourhood is not a clear
        two-sheet one.

    Raises
    ------
    ValueError
        Shapes that do not match, non-finite values, a `knn` with out-of-range indices or
        fewer than `k` columns, parameters out of range.
    TypeError
        Non-numeric input.
    """
    points = _rows(points, "points")
    normals = _rows(normals, "normals")
    n = len(points)
    if len(normals) != n:
        raise ValueError(f"normals must have one row per point ({n}, 3), got shape {normals.shape}")
    k = _int(k, "k", minimum=12)
    min_voters = _int(min_voters, "min_voters", minimum=1)
    full_voters = _int(full_voters, "full_voters", minimum=1)
    for name, value, low, high in (
        ("min_separation", min_separation, 0.0, np.inf),
        ("min_gap", min_gap, 0.0, np.inf),
        ("min_share", min_share, 0.0, 0.5),
        ("max_lateral", max_lateral, 0.0, np.inf),
        ("full_margin", full_margin, 1e-9, np.inf),
        ("reliability", reliability, 0.0, 1.0),
        ("max_kurtosis", max_kurtosis, 0.0, np.inf),
        ("min_support", min_support, 0.0, 1.0),
        *([] if loose_separation is None else [("loose_separation", loose_separation, 0.0, np.inf)]),
    ):
        if not isinstance(value, (int, float, np.integer, np.floating)) or not low <= float(value) <= high:
            raise ValueError(f"{name} must be a number in [{low}, {high}], got {value!r}")
    if n == 0:
        return np.zeros(0)
    k = min(k, n)
    if knn is None:
        if n < 12:
            return np.zeros(n)
        from . import _core

        knn = _core.knn(np.ascontiguousarray(points), k)
    knn = _knn(knn, n, k)
    if k < 12:
        return np.zeros(n)
    length = np.linalg.norm(normals, axis=1)
    unit = normals / np.where(length > 0, length, 1.0)[:, None]
    unit[length == 0] = (0.0, 0.0, 1.0)  # any frame: such points neither vote nor get evidence
    # Work on a canonical sign of every normal (largest component positive), so that the result
    # depends on the given signs only through the final factor: exactly antisymmetric.
    canonical = np.sign(unit[np.arange(n), np.argmax(np.abs(unit), axis=1)])
    unit *= canonical[:, None]
    out = _side_votes(
        points - points.mean(axis=0), unit, length > 0, knn, k=k, min_separation=min_separation, min_gap=min_gap,
        min_share=min_share, max_lateral=max_lateral, full_margin=full_margin, min_voters=min_voters,
        full_voters=full_voters, loose_separation=loose_separation, max_kurtosis=max_kurtosis, min_support=min_support,
    )
    out *= reliability * canonical
    out[length == 0] = 0.0
    return out


def _side_votes(centred, unit, valid, knn, *, k, min_separation, min_gap, min_share, max_lateral, full_margin,
                min_voters, full_voters, loose_separation, max_kurtosis, min_support, engine="rust"):
    """Steps 1-4 of the rule on centred points and unit normals of fixed signs: (n,) float64
    before `reliability`. ``engine="rust"`` runs `dipole_rs._core.side_evidence` (per point, in
    parallel); ``"numpy"`` the vectorised reference below, kept as its test oracle."""
    if engine == "rust":
        from . import _core

        return _core.side_evidence(
            np.ascontiguousarray(centred, dtype=np.float64), np.ascontiguousarray(unit, dtype=np.float64),
            np.ascontiguousarray(valid, dtype=bool), np.ascontiguousarray(knn, dtype=np.uint32), k=k,
            min_separation=float(min_separation), min_gap=float(min_gap), min_share=float(min_share),
            max_lateral=float(max_lateral), full_margin=float(full_margin), min_voters=min_voters,
            full_voters=full_voters, loose_separation=None if loose_separation is None else float(loose_separation),
            max_kurtosis=float(max_kurtosis), min_support=float(min_support),
        )
    if engine != "numpy":
        raise ValueError(f"engine must be 'rust' or 'numpy', got {engine!r}")
    n = len(centred)
    # float32 offsets are plenty relative to the neighbourhood once the cloud is centred (a scan
    # far from the origin keeps its detail: the centring is in float64).
    local32 = centred.astype(np.float32)
    # Pass 1: each point's neighbourhood, two-sheet or not, and its mid-surface.
    frame = np.empty((n, 3, 3), dtype=np.float32)
    coef = np.empty((n, 6))
    spread = np.empty(n)
    separation = np.empty(n)
    kurtosis = np.empty(n)
    for start in range(0, n, _CHUNK):
        rows = slice(start, min(n, start + _CHUNK))
        frame[rows], coef[rows], spread[rows], separation[rows], kurtosis[rows] = _fit(
            local32, unit[rows], local32[rows], knn[rows], min_separation, min_gap, min_share, max_lateral
        )
    two_sheet = separation >= min_separation
    if loose_separation is not None and loose_separation < min_separation:
        # Where the region around a point is clearly bimodal along the normal (the mean
        # kurtosis of its nearest neighbourhoods), a less clear split of its own counts too.
        regional = kurtosis[knn[:, : min(k, VOTERS)]].mean(axis=1)
        two_sheet |= (separation >= loose_separation) & (regional <= max_kurtosis)
    two_sheet &= valid
    # Pass 2: every point is judged against the mid-surfaces of its nearest two-sheet
    # neighbours (itself included), so a point whose own neighbourhood split less clearly (a
    # rim, an unlucky sample) still learns its side, and one noisy split is outvoted.
    voters = knn[:, : min(k, VOTERS)]
    out = np.zeros(n)
    for start in range(0, n, _CHUNK):
        rows = slice(start, min(n, start + _CHUNK))
        out[rows] = _vote(local32, unit, frame, coef, spread, two_sheet, voters[rows], rows, full_margin, min_voters, full_voters)
    if min_support > 0:
        # Walls are wide: evidence that few of a point's k neighbours share is a clump of noise.
        support = (out[knn] != 0).mean(axis=1)
        out[support < min_support] = 0.0
    return out


def _vote(points, unit, frame, coef, spread, two_sheet, voters, rows, full_margin, min_voters, full_voters):
    """Mean over the two-sheet voters j of each point i of ``sign(n_i . n_j) * clip(h_ij /
    (full_margin * spread_j), -1, 1)``, ``h_ij`` the height of ``x_i`` over j's mid-surface along
    ``n_j``; scaled down where fewer than `full_voters` voters are two-sheet, 0 where fewer
    than `min_voters`."""
    j = voters
    diff = points[rows][:, None, :] - points[j]  # (m, v, 3)
    f = frame[j]  # (m, v, 3, 3): columns e1, e2, normal over the radius
    u = diff[..., 0] * f[..., 0, 0] + diff[..., 1] * f[..., 1, 0] + diff[..., 2] * f[..., 2, 0]
    v = diff[..., 0] * f[..., 0, 1] + diff[..., 1] * f[..., 1, 1] + diff[..., 2] * f[..., 2, 1]
    d = diff[..., 0] * f[..., 0, 2] + diff[..., 1] * f[..., 1, 2] + diff[..., 2] * f[..., 2, 2]
    c = coef[j]
    surface = c[..., 0] + c[..., 1] * u + c[..., 2] * v + c[..., 3] * u * u + c[..., 4] * u * v + c[..., 5] * v * v
    z = np.clip((d - surface) / (full_margin * spread[j]), -1.0, 1.0)
    aligned = np.sign(np.einsum("ij,ikj->ik", unit[rows], unit[j]))
    weight = two_sheet[j]
    count = weight.sum(axis=1)
    total = (z * aligned * weight).sum(axis=1)
    return np.where(count >= min_voters, total / np.maximum(count, full_voters), 0.0)


def _fit(points, unit, centre, knn, min_separation, min_gap, min_share, max_lateral):
    m, k = knn.shape
    # A frame (e1, e2, normal) per point; offsets in it, in units of the neighbourhood radius.
    # float32 from here to the residuals: they are relative to the neighbourhood, and the fit's
    # small system is solved in float64.
    helper = np.where(np.abs(unit[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(unit, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(unit, e1)
    radius = np.linalg.norm((points[knn[:, -1]] - centre).astype(np.float64), axis=1)
    radius = np.where(radius > 0, radius, 1.0)
    frame = np.stack([e1, e2, unit], axis=2) / radius[:, None, None]  # (m, 3, 3)
    offsets = points[knn] - centre[:, None, :]  # (m, k, 3) float32
    local = np.matmul(offsets, frame.astype(np.float32))  # (m, k, 3): u, v, d
    u, v, dn = local[..., 0], local[..., 1], local[..., 2]
    # Quadric fit of the offsets (least squares, a little ridge for degenerate neighbourhoods).
    design = np.empty((m, 6, k), dtype=np.float32)  # one basis function a row
    design[:, 0] = 1.0
    design[:, 1] = u
    design[:, 2] = v
    np.multiply(u, u, out=design[:, 3])
    np.multiply(u, v, out=design[:, 4])
    np.multiply(v, v, out=design[:, 5])
    gram = np.matmul(design, design.transpose(0, 2, 1)).astype(np.float64)
    gram += 1e-6 * k * np.eye(6)[None]
    rhs = np.matmul(design, dn[..., None]).astype(np.float64)
    coef = np.linalg.solve(gram, rhs)  # (m, 6, 1)
    resid = dn - np.matmul(coef.transpose(0, 2, 1).astype(np.float32), design)[:, 0]  # (m, k) float32, in radii
    # Otsu split of the sorted residuals.
    sorted_r = np.sort(resid, axis=1)
    c1 = np.cumsum(sorted_r, axis=1)
    c2 = np.cumsum(sorted_r * sorted_r, axis=1)
    total1, total2 = c1[:, -1:], c2[:, -1:]
    lower = np.arange(1, k)[None, :]
    ss = (c2[:, :-1] - c1[:, :-1] ** 2 / lower) + ((total2 - c2[:, :-1]) - (total1 - c1[:, :-1]) ** 2 / (k - lower))
    least = max(1, int(np.ceil(min_share * k)))
    if least > 1:
        ss[:, : least - 1] = np.inf
        ss[:, k - least:] = np.inf
    split = np.argmin(ss, axis=1) + 1  # points in the lower cluster
    row = np.arange(m)
    mean_low = c1[row, split - 1] / split
    mean_high = (total1[:, 0] - c1[row, split - 1]) / (k - split)
    spread = np.sqrt(np.maximum(ss[row, split - 1], 0.0) / k)
    gap = mean_high - mean_low
    mid = 0.5 * (mean_low + mean_high)
    in_high = resid > mid[:, None]
    # Refit with the split: two parallel sheets (one quadric, two offsets). A single quadric
    # through both sheets tilts towards whichever sheet has more points on one side, which
    # smears both clusters; the two-offset model fits a wall exactly.
    high = in_high.astype(np.float32)
    cross = np.matmul(design, high[..., None])[..., 0].astype(np.float64)  # (m, 6): basis over the high sheet
    gram7 = np.empty((m, 7, 7))
    gram7[:, :6, :6] = gram
    gram7[:, :6, 6] = cross
    gram7[:, 6, :6] = cross
    gram7[:, 6, 6] = cross[:, 0] + 1e-6 * k  # the constant basis function summed over the high sheet
    rhs7 = np.empty((m, 7, 1))
    rhs7[:, :6] = rhs
    rhs7[:, 6, 0] = (dn * high).sum(axis=1)
    coef2 = np.linalg.solve(gram7, rhs7)[..., 0]  # (m, 7)
    fitted = np.matmul(coef2[:, None, :6].astype(np.float32), design)[:, 0] + coef2[:, 6:7].astype(np.float32) * high
    resid2 = dn - fitted
    gap = coef2[:, 6]
    spread = np.sqrt(np.mean(resid2 * resid2, axis=1, dtype=np.float64))
    coef = coef2[:, :6].copy()
    coef[:, 0] += 0.5 * gap  # the mid-surface: the lower sheet raised by half the gap
    own_high = in_high[:, 0]
    own = in_high == own_high[:, None]
    own_count = own.sum(axis=1)
    other_count = k - own_count
    # Spacing from the own sheet's density: its points fill a disc of the neighbourhood radius.
    spacing = np.sqrt(np.pi / np.maximum(own_count, 1))  # in neighbourhood radii
    weight = (own / np.maximum(own_count, 1)[:, None] - ~own / np.maximum(other_count, 1)[:, None]).astype(np.float32)
    lateral = np.hypot((weight * u).sum(axis=1), (weight * v).sum(axis=1))
    shape_ok = (gap >= min_gap * spacing) & (np.minimum(own_count, other_count) >= least) & (lateral <= max_lateral)
    separation = gap / np.maximum(spread, 1e-12)
    # Kurtosis of the offsets about the single quadric: about 3 for one noisy sheet, under 2 for
    # two sheets (a bimodal mixture), whatever the noise.
    m2 = np.mean(resid * resid, axis=1, dtype=np.float64)
    m4 = np.mean((resid * resid) ** 2, axis=1, dtype=np.float64)
    kurtosis = m4 / np.maximum(m2 * m2, 1e-300)
    return frame, coef, np.maximum(spread, 1e-12), np.where(shape_ok, separation, 0.0), kurtosis


def _rows(array, name):
    try:
        a = np.asarray(array)
    except Exception as exc:  # noqa: BLE001 - any conversion failure is a type problem
        raise TypeError(f"{name} must be an (n, 3) array of real numbers: {exc}") from None
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_) or np.iscomplexobj(a):
        raise TypeError(f"{name} must be an (n, 3) array of real numbers, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got shape {a.shape}")
    a = a.astype(np.float64, copy=False)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise ValueError(f"{name} has {int(bad.sum())} rows with NaN or inf (first at index {int(np.flatnonzero(bad)[0])})")
    return a


def _int(value, name, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {value}")
    return int(value)


def _knn(knn, n, k):
    a = np.asarray(knn)
    if not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"knn must be an (n, k) array of integer indices, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[0] != n:
        raise ValueError(f"knn must have shape ({n}, k), got shape {a.shape}")
    if a.shape[1] < k:
        raise ValueError(f"knn has {a.shape[1]} columns, fewer than k = {k}")
    a = a[:, :k].astype(np.int64, copy=False)
    if a.size and (a.min() < 0 or a.max() >= n):
        raise ValueError(f"knn indices must lie in [0, {n}), got values in [{int(a.min())}, {int(a.max())}]")
    return a


#: `wall_faces(noisy=True)`: where the default rule speaks on at least `NOISY_WALL_SHARE` of
#: the points, it is rerun over `NOISY_WALL_K` neighbours with `NOISY_SIDE_OPTIONS`. A noisy
#: wall one spacing thick splits clearly only over more neighbours, and a looser split counts
#: where the region is bimodal (kurtosis up to 2.3: one noisy sheet gives about 3). Measured at
#: 0.3% noise (10k points), share of the points with evidence and its accuracy: plates one
#: spacing thick 0.35 -> 0.97 at 0.95 -> 0.94 (the noise puts about 5% of the points past the
#: mid-surface), bent sheets 0.38 -> 0.96, combs 0.07 -> 0.64. Noisy meshes, where the default
#: rule speaks on at most 0.007 of the points, would get 1-3% at 50-70% right: they keep it.
NOISY_WALL_K = 80
NOISY_WALL_SHARE = 0.03
NOISY_SIDE_OPTIONS = {"loose_separation": 2.5, "max_kurtosis": 2.3}
#: ... and where at least this share of a sample of neighbourhoods is two-sheet
#: (`two_sheet_share`), the default rule's pass is skipped: it would speak on far more than
#: `NOISY_WALL_SHARE` (bench/accuracy.py's noisy thin and wall sets: a sampled share of 0.1 or
#: more came with 0.35-0.99 of the points given evidence; the noisy meshes' samples are at most
#: 0.013, with at most 0.007).
CLEAR_WALL_SHARE = 0.1
#: Every this many points are sampled for `two_sheet_share`.
TWO_SHEET_SAMPLE_EVERY = 16
#: Side evidence at least this strong counts in `wall_faces` (the rule is about 99% right there).
WALL_EVIDENCE = 0.6
#: A face is flipped when at least this share of its neighbours with strong evidence agree with it.
WALL_AGREEING_SHARE = 0.25
#: Evidence at least this strong puts a point in a wall region (the rule is about 98% right there).
REGION_EVIDENCE = 0.3
#: Wall regions and growth seeds need at least this many points; smaller pieces keep the
#: neighbour rule (`share`).
MIN_REGION = 20
#: Two points are in one region when their normals are within about 45 degrees of parallel
#: (either sign: the two faces of a wall are anti-parallel).
REGION_PARALLEL = 0.7
#: A region's two readings (wall or gap) must differ by this much in mean distance from the
#: on-surface winding-number level, or the region keeps the neighbour rule.
LEVEL_MARGIN = 0.03
#: Points whose winding number gives the cloud's on-surface level (an even sample).
LEVEL_SAMPLE = 3000
#: At most about this many points a region (an even subsample) judge its two readings.
REGION_QUERIES = 1500
#: Neighbours of the growth step (the first of the given kNN graph) and its passes.
GROW_K = 20
GROW_PASSES = 60
#: A point grows from its trusted neighbours once at least this share of them are trusted.
GROW_SHARE = 0.1
#: Neighbours count in growth when their normals are within about 70 degrees of parallel
#: (noisy normals of a wall one spacing thick scatter by tens of degrees); each counts by its
#: normal's dot product with the candidate's.
GROW_PARALLEL = 0.3


def two_sheet_share(points, normals, *, every=TWO_SHEET_SAMPLE_EVERY):
    """Share of two-sheet neighbourhoods (the first steps of `side_evidence`, its default
    thresholds, `DEFAULT_K` neighbours) among every `every`-th point: a cheap look at whether a
    cloud has thin walls.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float
        Unit normals (signs do not matter).
    every : int, optional
        Sample every this many points (>= 1).

    Returns
    -------
    float
        In [0, 1]; 0 for clouds of at most `DEFAULT_K` points.
    """
    from . import _core

    points = _rows(points, "points")
    normals = _rows(normals, "normals")
    if len(normals) != len(points):
        raise ValueError(f"normals has {len(normals)} rows but points has {len(points)}")
    return _core.two_sheet_share(
        np.ascontiguousarray(points - points.mean(axis=0)), np.ascontiguousarray(normals, dtype=np.float64),
        every=_int(every, "every", 1), k=DEFAULT_K, **_SPLIT_DEFAULTS,
    )


#: `side_evidence`'s defaults for a clear two-sheet split.
_SPLIT_DEFAULTS = {name: float(side_evidence.__kwdefaults__[name])
                   for name in ("min_separation", "min_gap", "min_share", "max_lateral")}


def wall_faces(points, normals, knn=None, *, k=DEFAULT_K, strong=WALL_EVIDENCE, share=WALL_AGREEING_SHARE, grow=True,
               noisy=False):
    """Orient both faces of thin walls: the side of the mid-surface, wall or gap by the winding number.

    Propagation can give both faces of a wall one or two spacings thick the same sign: their
    dipoles cancel from afar, and nearby each face's field is the other's. The side of the
    local mid-surface (`side_evidence`) says which way each face of a wall points, but it cannot
    tell a wall (material between the sheets) from a gap (air between them, e.g. an arm against
    a body, the slots of a comb), where both faces point the other way. Three steps:

    1. **Regions.** Points with evidence of at least `REGION_EVIDENCE` in magnitude, connected
       through kNN edges with near-parallel normals, form regions (a whole plate is one). Each
       region of at least `MIN_REGION` points is read both ways: as a wall (every strong enough
       point away from the mid-surface) and as a gap (every such point towards it). The reading
       kept is the one whose generalised winding number, at the region's points and their
       nearest neighbours, lies nearer the cloud's on-surface level (the median over an even
       sample): the faces of a wall read as a gap, or of a gap read as a wall, put the winding
       number half a turn off it. This also fixes a wall whose faces both came out inward,
       which no local rule can tell from a gap.
    2. **Small pieces** and regions whose two readings are about equally consistent
       (`LEVEL_MARGIN`) keep the neighbour rule: a point with strong evidence against its
       sign (`strong`) is flipped when a fair share (`share`) of its neighbours with strong
       evidence agree with theirs (that is the right face beside it); where all disagree,
       nothing flips.
    3. **Growth** (`grow`): on a noisy wall about one spacing thick the two-sheet split is
       unclear at most points, so most get no evidence. Starting from the points whose strong
       evidence agrees with their (now final) sign, in groups of at least `MIN_REGION`, each
       point without strong evidence takes the sign its trusted neighbours give it by
       position: the same as a neighbour that lies on its own face (less than half the wall's
       thickness behind it), the opposite of one on the other face (half to one and a half
       thicknesses behind it), counting neighbours within about 70 degrees of parallel
       (`GROW_PARALLEL`) by their normals' dot product and needing both faces among them; decided points become trusted, for `GROW_PASSES` passes. The thickness is
       the median offset between trusted neighbours with opposite normals.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float
        Oriented normals.
    knn : (n, m) int, optional
        Nearest neighbours, itself first (`dipole_rs._core.knn`); computed when None.
    k : int, optional
        Neighbours of the side evidence, the regions and the neighbour rule (at least 12).
    strong : float, optional
        Evidence magnitude of the neighbour rule and of growth seeds, in (0, 1].
    share : float, optional
        Least share of agreeing neighbours among those with strong evidence, in (0, 1].
    grow : bool, optional
        Run step 3 (on a `noisy` cloud only where the rule speaks on at least
        `NOISY_WALL_SHARE` of the points: walls, not a noisy single surface).
    noisy : bool, optional
        The cloud is noisy: where the rule speaks on at least `NOISY_WALL_SHARE` of the points
        (thin walls, not a noisy single surface), it is rerun over `NOISY_WALL_K` neighbours
        with `NOISY_SIDE_OPTIONS` (`knn`, when given, is used if it is that wide).

    Returns
    -------
    normals : (n, 3) float64
        With the wrong faces flipped.
    flipped : (n,) bool
    evidence : (n,) float64
        How far the side of the mid-surface backs each returned sign, in [-1, 1]:
        `side_evidence` relative to the returned normals, negated in the regions read as a
        gap (where facing the mid-surface is right).

    Examples
    --------
    >>> import numpy as np
    >>> from dipole_rs.thin import wall_faces
    >>> g = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0)), axis=-1).reshape(-1, 2)
    >>> top = np.c_[g, np.full(len(g), 0.5)]; bottom = np.c_[g, np.full(len(g), -0.5)]
    >>> points = np.vstack([top, bottom]) + np.random.default_rng(0).normal(0, 0.02, (3200, 3))
    >>> normals = np.tile([0.0, 0.0, 1.0], (3200, 1))          # both faces up: one is wrong
    >>> fixed, flipped, _ = wall_faces(points, normals)
    >>> bool(np.mean(fixed[1600:, 2] < 0) > 0.9 and np.mean(fixed[:1600, 2] > 0) > 0.9)
    True
    """
    points = _rows(points, "points")
    normals = _rows(normals, "normals")
    if len(normals) != len(points):
        raise ValueError(f"normals has {len(normals)} rows but points has {len(points)}")
    for name, value in (("strong", strong), ("share", share)):
        if not isinstance(value, (int, float, np.integer, np.floating)) or not 0.0 < float(value) <= 1.0:
            raise ValueError(f"{name} must be a number in (0, 1], got {value!r}")
    if not isinstance(grow, (bool, np.bool_)):
        raise TypeError(f"grow must be True or False, got {grow!r}")
    if not isinstance(noisy, (bool, np.bool_)):
        raise TypeError(f"noisy must be True or False, got {noisy!r}")
    n = len(points)
    k = _int(k, "k", 12)
    if knn is None and n >= 12:
        from . import _core

        knn = _core.knn(np.ascontiguousarray(points), min(k, n))
    # A noisy cloud whose sample is clearly two-sheet goes straight to the noisy walls' pass.
    noisy_pass = noisy and n >= NOISY_WALL_K
    clear = noisy_pass and two_sheet_share(points, normals) >= CLEAR_WALL_SHARE
    evidence = None if clear else side_evidence(points, normals, knn, k=k)
    if clear or (noisy_pass and np.mean(evidence != 0) >= NOISY_WALL_SHARE):
        wide = knn if knn is not None and np.shape(knn)[1] >= NOISY_WALL_K else None
        evidence = side_evidence(points, normals, wide, k=NOISY_WALL_K, **NOISY_SIDE_OPTIONS)
    out = np.array(normals, dtype=np.float64)
    flipped = np.zeros(n, dtype=bool)
    if n < 12:
        return out, flipped, evidence
    knn = _knn(knn, n, min(k, n))
    neighbours = knn[:, 1:]
    covered = np.abs(evidence) >= strong
    agreeing = covered & (evidence > 0)
    counted = covered[neighbours].sum(axis=1)
    neighbour_rule = covered & (evidence < 0) & (counted > 0) & (agreeing[neighbours].sum(axis=1) >= share * np.maximum(counted, 1))
    regional = np.abs(evidence) >= REGION_EVIDENCE
    region = _components(regional, neighbours, out, REGION_PARALLEL, MIN_REGION)
    small = neighbour_rule & (region < 0)
    out[small] *= -1.0
    flipped |= small
    gap = np.zeros(n, dtype=bool)
    if (region >= 0).any():
        out, flipped, gap = _read_regions(points, out, flipped, evidence, region, knn, neighbour_rule)
    # Growth fills in noisy walls, where the rule speaks on most points; on a noisy cloud where
    # it speaks on fewer than `NOISY_WALL_SHARE` (a noisy single surface: its evidence is a clump
    # of noise, about half right) it would spread a clump's flips over its neighbourhood.
    if grow and not (noisy and np.mean(evidence != 0) < NOISY_WALL_SHARE):
        out, flipped = _grow(points, out, flipped, np.where(flipped, -evidence, evidence), neighbours[:, :GROW_K], strong)
    # Support for the final signs: in a region read as a gap, facing the mid-surface is right.
    return out, flipped, np.where(flipped ^ gap, -evidence, evidence)


def _components(mask, neighbours, normals, parallel, minimum):
    """(n,) int64 labels 0.. of the pieces of `mask` connected through kNN edges whose normals
    are within ``|n_i . n_j| >= parallel``, -1 outside `mask` and for pieces under `minimum`
    points (labels of the kept pieces are consecutive, by each piece's smallest index; union-find
    in Rust, `rust/side.rs`)."""
    from . import _core

    if np.count_nonzero(mask) < minimum:
        return np.full(len(mask), -1, dtype=np.int64)
    return _core.parallel_components(np.ascontiguousarray(mask, dtype=bool),
                                     np.ascontiguousarray(neighbours, dtype=np.int64),
                                     np.ascontiguousarray(normals, dtype=np.float64),
                                     parallel=float(parallel), minimum=int(minimum))


def _read_regions(points, out, flipped, evidence, region, knn, neighbour_rule):
    """Step 1 of `wall_faces`: each region as a wall or a gap, by the winding number."""
    from . import _core
    from .refine import STAGE_THETA

    n = len(points)
    # Areas of the 20 nearest neighbours' disc and a softening of one spacing (the pipeline's).
    radius = np.linalg.norm(points[knn[:, min(GROW_K, knn.shape[1]) - 1]] - points, axis=1)
    areas = np.pi * radius * radius / GROW_K
    softening = float(np.sqrt(np.mean(areas)))

    def winding(queries, normals):
        return _core.winding_number(np.ascontiguousarray(points[queries]), points, normals, areas, theta=STAGE_THETA, softening=softening)

    inside = region >= 0
    decisive = inside & (np.abs(evidence) >= REGION_EVIDENCE)
    wall = decisive & (evidence < 0)
    out[wall] *= -1.0  # read every region as a wall
    flipped ^= wall
    # Where each region is judged: its points and their nearest neighbours (a face's sign shows
    # in the winding number at the other face), at most `REGION_QUERIES` of them a region.
    judged = region.copy()
    near = region[knn[:, 1 : GROW_K + 1]]
    outside = (judged < 0) & (near >= 0).any(axis=1)
    judged[outside] = near[outside, np.argmax(near[outside] >= 0, axis=1)]
    count = region.max() + 1
    queries = np.flatnonzero(judged >= 0)
    size = np.bincount(judged[queries], minlength=count)
    # An even, deterministic subsample of each large region's queries.
    stride = np.maximum(size // REGION_QUERIES, 1)[judged[queries]]
    queries = queries[np.arange(len(queries)) % stride == 0]
    which = judged[queries]
    sample = np.linspace(0, n - 1, min(n, LEVEL_SAMPLE)).astype(np.int64)
    as_wall = winding(np.concatenate([sample, queries]), out)
    level = float(np.median(as_wall[: len(sample)]))
    as_gap = out.copy()
    as_gap[decisive] *= -1.0
    total = np.maximum(np.bincount(which, minlength=count), 1)
    off_wall = np.bincount(which, weights=np.abs(as_wall[len(sample):] - level), minlength=count) / total
    off_gap = np.bincount(which, weights=np.abs(winding(queries, as_gap) - level), minlength=count) / total
    gap = (off_gap < off_wall)[region]
    turn = decisive & gap
    out[turn] *= -1.0
    flipped ^= turn
    unsure = inside & (np.abs(off_gap - off_wall) < LEVEL_MARGIN)[region]
    gap_points = inside & gap & ~unsure
    if unsure.any():
        # Neither reading is clearly more consistent: back to the given signs, then the
        # neighbour rule.
        back = unsure & flipped
        out[back] *= -1.0
        flipped[back] = False
        rule = unsure & neighbour_rule
        out[rule] *= -1.0
        flipped[rule] = True
    return out, flipped, gap_points


def _grow(points, out, flipped, evidence, neighbours, strong):
    """Step 3 of `wall_faces`: signs by position from trusted neighbours on noisy walls (Rust,
    `side::grow_signs`)."""
    from . import _core

    trusted = evidence >= strong
    seeds = _components(trusted, neighbours, out, REGION_PARALLEL, MIN_REGION)
    trusted = seeds >= 0
    if trusted.sum() < MIN_REGION:
        return out, flipped
    turned = _core.grow_signs(
        np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(out, dtype=np.float64), trusted,
        np.abs(evidence) < strong, np.ascontiguousarray(neighbours, dtype=np.int64),
        min_region=MIN_REGION, passes=GROW_PASSES, share=GROW_SHARE, parallel=GROW_PARALLEL)
    if turned is None:
        return out, flipped
    out[turned] *= -1.0
    flipped ^= turned
    return out, flipped

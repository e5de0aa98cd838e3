"""Winding-number refinement of oriented normals (a WNNC-style pass after propagation).

On a closed surface with outward normals the generalised winding number ``w`` of the oriented
cloud is 0 outside, 1 inside and 1/2 on the surface itself (Barill et al. 2018). A region
whose normals are flipped leaves that level: an inside-out ear or leg sits near 0 (or below),
a wrongly signed face of a thin part drags its neighbourhood off 1/2 too. `refine` starts from
an orientation that is already nearly right (dipole propagation's) and flips the points that
keep the level off, on the Barnes-Hut tree of the Rust core:

1. ``w`` at every point (softened by about a point spacing), averaged over each point's ``k``
   nearest neighbours so that noise across the surface cancels; ``m`` is its median over
   the cloud (the discrete on-surface level sits a little under 1/2: about 0.45 at 10k
   points, 0.40 at 1k).
2. Points whose level is low, ``w_i < m - level_band``, are candidates (high levels are
   left to propagation's nesting pass, see `upper_band`).
3. The energy ``sum_i a_i (w_i - m)^2`` is linear in each point's sign; its change when point
   ``j`` alone flips is ``-4 a_j n_j . E(x_j)`` to first order, with ``E`` the Coulomb field
   of the charges ``a_i (w_i - m)`` (WNNC's update, reduced to a sign). Candidates where
   ``n_j . E(x_j) > threshold`` are flipped on trial.
4. The trial flips are grouped into kNN-connected pieces. ``w`` is updated (it is linear
   in the signs: flipping points subtracts twice their own winding number, a tree over
   just those points), and a piece is kept only where it brought its own points and their neighbours clearly nearer
   to the level (the mean of ``|w - m|`` over them falls by ``acceptance`` at least) and
   where it closes a seam rather than opening one (a wrong region disagrees with the right
   surface around it; a piece that agrees with all its same-sheet neighbours is off the
   level only because the surface is open there); the other pieces are flipped back. So a
   first-order estimate never lands a flip that the actual field does not back.

An open surface has no such level (its ``w`` falls towards its rims), so a cloud whose
median level is under `closed_level` is returned unchanged.

What it cannot see: a wrong patch on a smooth, convex stretch of surface lowers the level
everywhere about equally (on a sphere exactly so), so it stands out only where the rest of
the surface is far from it: protrusions (ears, legs, tails, handles), tube segments, thin
parts. That is where propagation's errors are; the rest it already gets right.

`winding_slope` is the pointwise counterpart, run last (after the thin-wall stages): each point
whose normal points up the slope of ``w`` (higher a step ahead than a step behind) is flipped.
It needs no on-surface level, so it holds on open surfaces too, and it mends what pieces do
not: single points and strips a spacing or two wide (the sides of thin parts, their edges).

What the last tests leave (the 24 clouds of ``bench/reconstruct.py``, 15k points, 1605 wrong
signs): mostly surfaces a spacing or so from another one, where the winding number of the
rest of the cloud does not tell the sides apart. Cheburashka's legs meet in a slit about a
spacing wide (most of its 55 wrong points on the clean cloud); cow's tail passes through its
body (the mesh intersects itself: 43 of the 162 wrong points of the clean cloud lie inside the
solid, most of the rest at the junction: surface that no scan could see, whose face normals
need not point out of the object). Measured and left out: islands also cut where two neighbours lie off each
other's tangent plane by more than 0.3 or 0.5 spacings, so that such sheets part (with
agreement within 60, 37 or 26 degrees: 1579-1583 wrong signs; the wrong regions part from the
surface, but the rest's winding number passes them, a margin of +0.05 at their median); a
pointwise slope test with each point's own sheet (its 30 or 50 nearest neighbours within 0.5
spacings of its tangent plane) taken out of the winding number (1592-1596: 27 fixed, 14
broken): the other sheet's softened dipoles, a spacing away, outweigh the hole left in the
point's own.
"""

from __future__ import annotations

import numpy as np

from . import _core
from ._validate import as_rows, as_vector, non_negative_float, positive_int, scaled_rows, unit_rows

__all__ = ["refine", "winding_slope", "winding_gradient", "surface_level"]

#: A cloud whose median on-surface winding number is under this is treated as open and left
#: alone: closed clouds measured 0.37-0.52 (1k to 10k points, noise up to 0.6%), open sheets
#: 0.0-0.25.
CLOSED_LEVEL = 0.3


def refine(
    points,
    normals,
    *,
    areas=None,
    confidence=None,
    neighbours=None,
    k=20,
    iterations=3,
    threshold=0.03,
    level_band=0.2,
    upper_band=None,
    acceptance=0.1,
    protect=1.0,
    softening=None,
    theta=0.5,
    closed_level=CLOSED_LEVEL,
):
    """Flip the points whose sign keeps the winding number of a closed cloud off its level.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud.
    normals : (n, 3) array_like of float
        Oriented normals to refine (e.g. `orient`'s output); normalised here.
    areas : (n,) array_like of float, optional
        Area each point stands for (>= 0); ``pi r_k^2 / k`` from the `k` nearest neighbours
        when omitted (`dipole_rs.field.point_areas`).
    confidence : (n,) array_like of float, optional
        Per-point confidence in the given sign (`orient`'s ``return_confidence``); points at
        or above `protect` are never flipped.
    neighbours : (n, m) array_like of int, optional
        A kNN graph to reuse (each row a point's nearest neighbours, itself first, as
        `_core.prepare` returns it); built from `k` when omitted.
    k : int, optional
        Neighbours for the level smoothing, the pieces and the default areas (>= 2), when
        `neighbours` is not given.
    iterations : int, optional
        Rounds of trial flips, 0 returns the input. Each round costs the Coulomb field at
        the candidates (three tree passes) and one or two small trees over the trial flips;
        the bench clouds settle within two rounds.
    threshold : float, optional
        Smallest ``n . E`` (dimensionless: a field of charges ``a_i (w_i - m)``) that
        proposes a flip.
    level_band : float, optional
        How far below the median level a point's level must lie for it to be a candidate.
    upper_band : float, optional
        How far above the median level a point's level must lie for it to be a candidate; None
        (default): points above the level are never flipped. High levels are mostly
        surfaces inside another part of the same solid (a spout passing into a teapot's
        body) or hollow inner walls, which the nesting pass of propagation already handles;
        flipping them cost more than it fixed on the bench clouds.
    acceptance : float, optional
        Share by which a piece of trial flips must reduce the mean ``|w - m|`` over its
        points and their neighbours to be kept, in [0, 1).
    protect : float, optional
        Confidence at or above which a point is never flipped (only with `confidence`).
    softening : float, optional
        Plummer softening of the winding number, in point spacings (the square root of the
        median area). None (default) picks it from the noise: four times the median
        distance of points from their neighbours' tangent plane, in neighbour spacings,
        within [0.5, 2] (0.5 on clean clouds, about 1 at 0.3% noise, 1.6 at 0.6%).
    theta : float, optional
        Opening angle of the Barnes-Hut tree, in [0, 1).
    closed_level : float, optional
        Median level under which the cloud counts as open and is returned unchanged.

    Returns
    -------
    normals : (n, 3) float32
        Unit normals, the flipped points negated.
    flips : (n,) bool
        The points that were flipped.

    Raises
    ------
    TypeError
        An argument of the wrong type (non-numeric arrays, a float `k`, ...).
    ValueError
        Wrong shapes, NaN/inf values, zero-length normals, negative areas or an option out
        of range; the message names the argument.

    Examples
    --------
    A torus (a grid of 120 x 40 points) with a segment of its tube turned inside out:

    >>> import numpy as np
    >>> from dipole_rs.refine import refine
    >>> u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 120, endpoint=False), np.linspace(0, 2 * np.pi, 40, endpoint=False))
    >>> u, v = u.ravel(), v.ravel()
    >>> outward = np.stack([np.cos(u) * np.cos(v), np.sin(u) * np.cos(v), np.sin(v)], axis=1)
    >>> points = np.stack([np.cos(u), np.sin(u), 0 * u], axis=1) + 0.35 * outward
    >>> normals = np.where((u < 1.0)[:, None], -outward, outward)
    >>> fixed, flips = refine(points, normals)
    >>> bool(np.all(np.einsum("ij,ij->i", fixed, outward) > 0)), bool(np.array_equal(flips, u < 1.0))
    (True, True)
    """
    points = as_rows(points, "points")
    n = len(points)
    unit = unit_rows(normals, n)
    k = positive_int(k, "k", minimum=2)
    iterations = positive_int(iterations, "iterations", minimum=0)
    threshold = non_negative_float(threshold, "threshold")
    band_below = non_negative_float(level_band, "level_band")
    band_above = np.inf if upper_band is None else non_negative_float(upper_band, "upper_band")
    acceptance = non_negative_float(acceptance, "acceptance", below=1.0)
    protect = non_negative_float(protect, "protect")
    softening = None if softening is None else non_negative_float(softening, "softening")
    theta = non_negative_float(theta, "theta", below=1.0)
    closed_level = non_negative_float(closed_level, "closed_level")
    areas, neighbours = _checked_areas_and_graph(areas, neighbours, n)
    protected = np.zeros(n, dtype=bool)
    if confidence is not None:
        protected = as_vector(confidence, "confidence", n) >= protect

    flips = np.zeros(n, dtype=bool)
    if n < 4 or iterations == 0:
        return unit.astype(np.float32), flips

    neighbours, areas, spacing = _graph_areas_spacing(points, neighbours, areas, k)
    if softening is None:
        softening = float(np.clip(SOFTENING_PER_NOISE * _noise(points, unit, neighbours), *SOFTENING_RANGE))
    soft = softening * spacing
    signs = np.ones(n)

    def smoothed(w):
        return w[neighbours].mean(axis=1)

    def change(indices):
        # w is linear in the dipoles: flipping `indices` subtracts twice their own winding
        # number, a tree over just those points.
        own = _core.winding_number(points, points[indices], unit[indices] * signs[indices, None], areas[indices],
                                   theta=theta, softening=soft)
        return -2.0 * smoothed(own)

    w = smoothed(_core.winding_number(points, points, unit, areas, theta=theta, softening=soft))
    centre = float(np.median(w))
    if not centre >= closed_level:
        return unit.astype(np.float32), flips
    for _ in range(iterations):
        off = np.abs(w - centre)
        candidates = np.flatnonzero(((w < centre - band_below) | (w > centre + band_above)) & ~protected)
        if len(candidates) == 0:
            break
        # Charges under COULOMB_FLOOR in magnitude are left out: they are the noise of the
        # level, about as often positive as negative, and their field mostly cancels.
        charged = np.flatnonzero(off > COULOMB_FLOOR)
        field = _coulomb_field(points[candidates], points[charged], areas[charged] * (w[charged] - centre), theta, soft)
        push = np.einsum("ij,ij->i", unit[candidates] * signs[candidates, None], field)
        trial = candidates[push > threshold]
        if len(trial) == 0:
            break
        w_trial = w + change(trial)
        off_trial = np.abs(w_trial - centre)
        kept = []
        for piece in _pieces(trial, neighbours):
            around = np.unique(neighbours[piece])
            if off_trial[around].mean() <= (1.0 - acceptance) * off[around].mean():
                if not _opens_a_seam(piece, neighbours, points, unit * signs[:, None]):
                    kept.append(piece)
        if not kept:
            break
        kept = np.concatenate(kept)
        w = w_trial if len(kept) == len(trial) else w + change(kept)
        signs[kept] *= -1
        flips[kept] ^= True
    return (unit * signs[:, None]).astype(np.float32), flips


#: `winding_slope`: the step along each normal, in spacings, where no other sheet is near; the
#: share of the distance to the nearest other sheet that the step takes where one is (so the
#: step stays within a wall or a gap), and the shortest step.
SLOPE_STEP = 1.0
SLOPE_GAP_SHARE = 0.45
SLOPE_MIN_STEP = 0.3
#: A neighbour lies on another sheet when it is this many spacings off the point's tangent
#: plane and its normal within `SLOPE_PARALLEL` of parallel (|cos|).
SLOPE_SHEET_GAP = 0.7
SLOPE_PARALLEL = 0.8
#: Points whose neighbours' normals all lie within 60 degrees of their own (``cos >``
#: `SLOPE_SMOOTH`) are not tested: a smooth, consistently signed stretch of surface. None of
#: them flipped on the bench's clouds (bench/accuracy.py), and they are 80-85% of a mesh's
#: points (about half of a thin-walled shape's).
SLOPE_SMOOTH = 0.5


def winding_slope(points, normals, *, areas=None, neighbours=None, k=20, softening=1.0, theta=0.5, protect=None,
                  return_margin=False):
    """Flip the points whose normal points up the winding number's slope.

    The generalised winding number ``w`` of an oriented cloud falls from about 1 inside to 0
    outside across the surface, so an outward normal points down its slope. Each point's
    sign is tested by ``w`` a step in front of the point and a step behind it (along its
    normal): where it is higher in front, the normal points inward and is flipped. The step
    is one spacing, or 0.45 of the distance to the nearest other sheet among the point's
    neighbours (a neighbour at least 0.7 spacings off its tangent plane, within 37 degrees
    of parallel), at least 0.3 spacings: a step must not reach across a wall or a gap one or
    two spacings wide. One pass, all points tested against the same field; points whose
    neighbours' normals all lie within 60 degrees of their own are not tested (a smooth stretch
    of surface, consistently signed: 80-85% of a mesh's points).

    Unlike `refine`, which moves whole pieces towards the on-surface level of a closed cloud,
    this is a pointwise test that also holds on open surfaces: it mends the single points and
    narrow strips that propagation leaves wrong (the sides of thin parts and their edges,
    sparse detail). On the bench's clouds (``bench/accuracy.py``, 10k points, 1k for
    sparse-1k), after every other stage: clean 0.9967 -> 0.9970, 0.3% noise 0.9922 ->
    0.9929, 0.6% 0.9910 -> 0.9915, sparse 0.9867 -> 0.9880, thin walls 0.9818 -> 0.9855
    (combs two spacings thick 0.956 -> 0.972, fins 0.946 -> 0.963), noisy thin walls
    0.9600 -> 0.9611.

    Parameters
    ----------
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float
        Oriented normals (normalised here; zero rows are an error).
    areas : (n,) array_like of float, optional
        Area each point stands for (>= 0), as in `refine`.
    neighbours : (n, m) array_like of int, optional
        A kNN graph to reuse (each point's nearest neighbours, itself first); built from `k`
        when omitted.
    k : int, optional
        Neighbours searched for the other sheets (>= 2), when `neighbours` is not given.
    softening : float, optional
        Plummer softening of the winding number, in spacings (the square root of the median
        area).
    theta : float, optional
        Opening angle of the Barnes-Hut tree, in [0, 1).
    protect : (n,) array_like of bool, optional
        Points that keep their sign.
    return_margin : bool, optional
        Also return each point's margin.

    Returns
    -------
    normals : (n, 3) float64
        Unit normals, the flipped points negated.
    flips : (n,) bool
    margin : (n,) float64
        Only with ``return_margin=True``: the winding number (of the cloud as given) behind
        each tested point less the one ahead of it, along its returned normal (>= 0; near 0 the
        test could barely tell); ``inf`` where a point was not tested (smooth or protected).

    Examples
    --------
    A sphere with 30 scattered points turned inward:

    >>> import numpy as np
    >>> from dipole_rs.refine import winding_slope
    >>> i = np.arange(2000) + 0.5
    >>> z = 1 - 2 * i / 2000
    >>> t = np.pi * (3 - 5 ** 0.5) * i
    >>> outward = np.c_[np.sqrt(1 - z * z) * np.cos(t), np.sqrt(1 - z * z) * np.sin(t), z]
    >>> wrong = np.zeros(2000, dtype=bool); wrong[::67] = True
    >>> fixed, flips = winding_slope(outward, np.where(wrong[:, None], -outward, outward))
    >>> bool(np.array_equal(flips, wrong)), bool(np.all(np.einsum("ij,ij->i", fixed, outward) > 0))
    (True, True)
    """
    points, unit, k, softening, theta, areas, neighbours, protected = _winding_stage_inputs(
        points, normals, areas, neighbours, k, softening, theta, protect, min_k=2)
    n = len(points)
    _check_flag(return_margin, "return_margin")
    flips = np.zeros(n, dtype=bool)

    def result(normals, flips, margin):
        return (normals, flips, margin) if return_margin else (normals, flips)

    if n < 4:
        return result(unit, flips, np.full(n, np.inf))
    neighbours, areas, spacing = _graph_areas_spacing(points, neighbours, areas, k)
    if not spacing > 0:
        return result(unit, flips, np.full(n, np.inf))
    tested, nearest_sheet = _slope_rows(points, unit, neighbours, spacing)
    tested &= ~protected
    candidates = np.flatnonzero(tested)
    margin = np.full(n, np.inf)
    if len(candidates):
        level, _, _ = _ahead_and_behind(points, unit, areas, candidates, nearest_sheet, spacing, theta, softening)
        margin[candidates] = level[len(candidates):] - level[:len(candidates)]
    flips = margin < 0
    return result(np.where(flips[:, None], -unit, unit), flips, np.where(flips, -margin, margin))


#: `winding_islands`: islands are the pieces joined by kNN edges (the first `ISLAND_NEIGHBOURS`
#: of each point's row) whose normals agree within 60 degrees (``cos >=`` `ISLAND_AGREEMENT`),
#: so that a region signed against the surface around it parts from it; the pieces of at most
#: `ISLAND_SHARE` of the points are tested, and one flips when the winding number of the rest
#: of the cloud, a step behind its points less a step ahead, is below ``-ISLAND_MARGIN`` on
#: average (its normals point up the rest's slope).
ISLAND_NEIGHBOURS = 10
ISLAND_AGREEMENT = 0.5
ISLAND_SHARE = 0.02
ISLAND_MARGIN = 0.05
#: ... and only the edges in a point's tangent plane join: the offset to the neighbour lies along
#: the point's normal by at most this share of its length (17 degrees out of the plane). A
#: sheet a spacing or two from another (the faces of a gap or a wall) then parts from it: a
#: region signed against its own sheet agrees with the sheet across and was joined to it
#: (cheburashka's legs 2 spacings apart; cow's tail on its rump).
ISLAND_TANGENT = 0.3
#: ... on clean clouds only: where the points scatter off their tangent planes by this much of
#: their spacing or more (`_noise`; 0.25-0.43 at 0.3-0.6% noise), the offsets along the normal
#: are the noise's, and every edge joins as before. Measured as `orient`'s stage, against no
#: cut: ``bench/accuracy.py``'s 120 clouds over draws 0-3, mean outward 0.98772 -> 0.98781 (46
#: draws better, 14 worse; walls 0.99259 -> 0.99302, clean 0.99730 -> 0.99736, sparse-1k
#: 0.98683 -> 0.98678, noisy sets unchanged); the 120 clouds of ``bench/reconstruct.py`` over 5
#: draws, 8405 wrong signs -> 8319 (cow clean 857 -> 774, its mean (a)/(b) 1.146 -> 1.133).
#: The cut on noisy clouds too turned homer at 0.3% noise's 439 wrong signs into 433 (334 at a
#: share of 0.2), but face at 0.6% noise's 86 into 135, its surface 0.9% farther from the truth;
#: shares of 0.2 and 0.4 there: 8221 and 8350 wrong signs, noisy walls 0.96461 and 0.96474.
ISLAND_TANGENT_MAX_NOISE = 0.15


def winding_islands(points, normals, *, areas=None, neighbours=None, k=20, softening=1.0, theta=0.5, protect=None,
                    return_margin=False):
    """Flip the small regions whose normals point up the winding number of the rest of the cloud.

    `winding_slope` tests points against the winding number of the whole oriented cloud, and
    does not test those whose neighbours all agree with them: a region of a few dozen points
    signed against the surface around it keeps its inner points untested, and at its rim its
    own dipoles, a spacing away, outweigh the rest of the cloud. Here the cloud is cut into
    islands, the pieces joined by kNN edges whose normals agree within 60 degrees and, on a
    clean cloud, that stay within 17 degrees of the point's tangent plane (the first 10
    neighbours of each point), so that such a region parts from the surface around it and
    from the sheet across a narrow gap or wall, whose normals it may share;
    each island of at most 2% of the points is tested against the winding number ``w`` of the
    cloud *without it* (the whole cloud's less its own dipoles', which is linear in them): a
    step behind each of its points (along the normal) less a step ahead, averaged over the
    island. Where that falls below -0.05 the island's normals point up the rest's slope and
    flip together. The step is `winding_slope`'s (one spacing, less near another sheet). A
    correctly signed island passes: the rest of the surface around the hole it leaves still
    has the level fall outward across it.

    As the stage after `winding_slope` in `orient` (``bench/accuracy.py``, 10k points, share
    outward): noisy-0.3 0.9939 -> 0.9946 (7 of 15 clouds better, none worse), thin-noisy
    0.9980 -> 0.9984, walls 0.9903 -> 0.9930 (19 of 24 better, none worse), walls-noisy
    0.9649 -> 0.9652, clean and noisy-0.6 within 0.0001; one cloud lost 0.001 or more
    (sparse-1k cow, 0.001). On the clouds of ``bench/reconstruct.py`` (8 meshes, 15k points,
    clean and 0.3% / 0.6% noise): 1766 wrong points -> 1602 (homer at 0.3% noise 114 -> 72,
    cheburashka 138 -> 74); an island margin of -0.03 or -0.08 instead of -0.05, islands of up
    to 1% or 5% of the points, or agreement within 45 or 73 degrees changed that total by at
    most 20.

    Parameters
    ----------
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float
        Oriented normals (normalised here; zero rows are an error).
    areas : (n,) array_like of float, optional
        Area each point stands for (>= 0), as in `refine`.
    neighbours : (n, m) array_like of int, optional
        A kNN graph to reuse (each point's nearest neighbours, itself first; m >= 11); built
        from `k` when omitted.
    k : int, optional
        Neighbours searched when `neighbours` is not given (>= 11).
    softening : float, optional
        Plummer softening of the winding number, in spacings (the square root of the median
        area).
    theta : float, optional
        Opening angle of the Barnes-Hut tree, in [0, 1).
    protect : (n,) array_like of bool, optional
        Points that keep their sign; an island holding one is not flipped.
    return_margin : bool, optional
        Also return each point's margin.

    Returns
    -------
    normals : (n, 3) float64
        Unit normals, the flipped islands negated.
    flips : (n,) bool
    margin : (n,) float64
        Only with ``return_margin=True``: the mean over each tested point's island of the rest's
        winding number behind less ahead, along the returned normals (``inf`` where a point was
        not tested: its piece is larger than 2% of the cloud).

    Examples
    --------
    A sphere with a cap of 40 points turned inward:

    >>> import numpy as np
    >>> from dipole_rs.refine import winding_islands
    >>> i = np.arange(4000) + 0.5
    >>> z = 1 - 2 * i / 4000
    >>> t = np.pi * (3 - 5 ** 0.5) * i
    >>> outward = np.c_[np.sqrt(1 - z * z) * np.cos(t), np.sqrt(1 - z * z) * np.sin(t), z]
    >>> cap = z > 0.98
    >>> int(cap.sum())
    40
    >>> fixed, flips = winding_islands(outward, np.where(cap[:, None], -outward, outward))
    >>> bool(np.array_equal(flips, cap)), bool(np.all(np.einsum("ij,ij->i", fixed, outward) > 0))
    (True, True)
    """
    points, unit, k, softening, theta, areas, neighbours, protected = _winding_stage_inputs(
        points, normals, areas, neighbours, k, softening, theta, protect, min_k=ISLAND_NEIGHBOURS + 1)
    n = len(points)
    if neighbours is not None and neighbours.shape[1] < ISLAND_NEIGHBOURS + 1:
        raise ValueError(f"neighbours needs at least {ISLAND_NEIGHBOURS + 1} columns (the point itself first), "
                         f"got {neighbours.shape[1]}")
    _check_flag(return_margin, "return_margin")
    flips = np.zeros(n, dtype=bool)
    margin = np.full(n, np.inf)

    def result(normals, flips, margin):
        return (normals, flips, margin) if return_margin else (normals, flips)

    if n <= ISLAND_NEIGHBOURS:
        return result(unit, flips, margin)
    neighbours, areas, spacing = _graph_areas_spacing(points, neighbours, areas, k)
    if not spacing > 0:
        return result(unit, flips, margin)
    # The tangent-plane cut on clean clouds only (see ISLAND_TANGENT_MAX_NOISE).
    tangent = (dict(points=np.ascontiguousarray(points, dtype=np.float64), max_normal_share=ISLAND_TANGENT)
               if _noise(points, unit, neighbours) < ISLAND_TANGENT_MAX_NOISE else {})
    label = _core.parallel_components(np.ones(n, dtype=bool), np.ascontiguousarray(neighbours[:, 1:ISLAND_NEIGHBOURS + 1]),
                                      unit, parallel=ISLAND_AGREEMENT, minimum=1, signed=True, **tangent)
    size = np.bincount(label)
    tested = np.flatnonzero(size[label] <= ISLAND_SHARE * n)
    if not len(tested):
        return result(unit, flips, margin)
    _, nearest_sheet = _slope_rows(points, unit, neighbours, spacing)
    level, step, queries = _ahead_and_behind(points, unit, areas, tested, nearest_sheet, spacing, theta, softening)
    ahead, behind = queries[:len(tested)], queries[len(tested):]
    # Less each island's own dipoles: a lone point's in closed form (its dipole on its own
    # axis), a larger island's by a tree over its points.
    eps2 = (softening * spacing) ** 2
    own = np.where(size[label[tested]] == 1, areas[tested] * step / (4 * np.pi * (step * step + eps2) ** 1.5), 0.0)
    own_ahead, own_behind = -own, own.copy()
    islands = label[tested]
    order = np.argsort(islands, kind="stable")
    cuts = np.flatnonzero(np.diff(islands[order])) + 1
    for rows in np.split(order, cuts):
        if len(rows) == 1:
            continue
        members = tested[rows]
        own_level = _core.winding_number(np.concatenate([ahead[rows], behind[rows]]), points[members], unit[members],
                                         areas[members], theta=theta, softening=softening * spacing)
        own_ahead[rows], own_behind[rows] = own_level[:len(rows)], own_level[len(rows):]
    point_margin = (level[len(tested):] - own_behind) - (level[:len(tested)] - own_ahead)
    island_margin = np.bincount(islands, weights=point_margin, minlength=len(size)) / np.maximum(size, 1)
    held = np.zeros(len(size), dtype=bool)
    held[label[protected]] = True
    flip_island = (island_margin < -ISLAND_MARGIN) & ~held
    flips[tested] = flip_island[islands]
    margin[tested] = np.abs(island_margin[islands]) * np.where(flips[tested] | (island_margin[islands] >= 0), 1.0, -1.0)
    return result(np.where(flips[:, None], -unit, unit), flips, margin)


#: Opening angle of the winding-number trees inside the pipeline's stages (`refine` as the
#: pipeline calls it, the thin walls' regions, the stacks' trees): 0.8 rather than the public
#: functions' 0.5. Only the signs of point sets depend on them; with these and propagation's
#: trees at 0.7 every condition of bench/accuracy.py kept its mean outward share within 0.0002,
#: and from 0.7 to 0.8 every set kept it to 4 decimals (one cloud of 120 moved, by 0.0002).
STAGE_THETA = 0.8

#: `winding_gradient`: a tested point takes the field's direction where it lies further than
#: this (cosine; 0.85 is 32 degrees) from its normal's line. Measured on the bench's clouds
#: (``bench/accuracy.py``'s, applied to `orient`'s output before the stage), share outward: at
#: 0.5 (60 degrees) clean 0.9970 -> 0.9971, thin walls 0.9855 -> 0.9885, noisy thin walls
#: 0.9611 -> 0.9623; at 0.7 0.9972, 0.9886, 0.9630; at 0.85 0.9973, 0.9903, 0.9652; at 0.95
#: 0.9973, 0.9924, 0.9717, but the directions of noisy thin walls then got worse on average
#: (points more than 30 degrees off 7.9% -> 10.5%; at 0.85 8.8%, within 0.03 degrees of the
#: mean angle).
GRADIENT_AGREEMENT = 0.85


def winding_gradient(points, normals, *, areas=None, neighbours=None, k=20, softening=1.0, theta=0.5, protect=None,
                     agreement=GRADIENT_AGREEMENT, return_field=False):
    """Turn the normals that lie far off the winding number's slope to follow it.

    The generalised winding number ``w`` of an oriented cloud falls from about 1 inside to 0
    outside across the surface, so its steepest descent, ``E = -grad w`` (the dipole field
    of the cloud with the points' areas as weights), points outward. Where a point's normal
    line lies more than ``arccos(agreement)`` from E's direction at the point, the normal
    estimated from its neighbours is likely wrong in direction, not only in sign: the sides
    of a thin part one or two spacings thick (a comb's teeth, a plate's rim) are sampled
    by a strip or two of points whose neighbourhoods are mostly the faces, so their fits
    return a face's normal, 80-90 degrees off and with a sign nothing can tell. There the
    normal becomes E's direction: sign and direction both from the whole cloud, the principle
    of iterated winding-number methods (WNNC) applied once, to the points that need it. The
    points are tested as `winding_slope` tests them (not those whose neighbours' normals all
    lie within 60 degrees of their own); the field is evaluated with a softening of one spacing,
    at each tested point itself.

    On the bench's clouds (``bench/accuracy.py``, 10k points, 1k for sparse-1k), as the last
    stage of `orient`, share outward: clean 0.9970 -> 0.9973, 0.3% noise 0.9929 -> 0.9938,
    0.6% 0.9915 -> 0.9924, sparse 0.9880 -> 0.9913, thin shapes 0.9970 -> 0.9995 (0.3% noise
    0.9966 -> 0.9980), thin walls 0.9855 -> 0.9903, noisy thin walls 0.9611 -> 0.9648. It
    changed 0.3-2.6% of the points; their mean angle from the true normal's line fell on
    every set (sparse 32.6 -> 26.9 degrees, thin walls 56.4 -> 40.9, noisy ones 47.9 -> 45.6),
    and the mean over all points with it, but for noisy thin walls (10.79 -> 10.82 degrees).

    Parameters
    ----------
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float
        Oriented normals (normalised here; zero rows are an error).
    areas : (n,) array_like of float, optional
        Area each point stands for (>= 0), as in `refine`.
    neighbours : (n, m) array_like of int, optional
        A kNN graph to reuse (each point's nearest neighbours, itself first); built from `k`
        when omitted.
    k : int, optional
        Neighbours of the smoothness test (>= 2), when `neighbours` is not given.
    softening : float, optional
        Plummer softening of the field, in spacings (the square root of the median area).
    theta : float, optional
        Opening angle of the Barnes-Hut tree, in [0, 1).
    protect : (n,) array_like of bool, optional
        Points that keep their normal.
    agreement : float, optional
        Least ``|cos|`` between a normal and the field's direction for the normal to stay,
        in [0, 1].
    return_field : bool, optional
        Also return the field's strength and its agreement with the normal at each tested
        point.

    Returns
    -------
    normals : (n, 3) float64
        Unit normals, the turned ones along the field.
    turned : (n,) bool
    strength : (n,) float64
        Only with ``return_field=True``: ``|E|`` times the spacing (scale-free; across a
        closed surface ``w`` falls by 1 over a few spacings, so about 0.1-0.5), NaN where a
        point was not tested. The stronger the field, the surer its direction: on the bench's
        clouds 71% of the turned normals under 0.12 pointed outward, 98% of those over 0.29.
    cosine : (n,) float64
        Only with ``return_field=True``: the cosine between the field and the given normal
        (its sign included), NaN where a point was not tested. The further a kept normal lies
        from the field, the less sure its sign: on the bench's clouds 16% of the kept normals
        at 0.8-0.9 pointed inward, 10% at 0.9-0.95, 4.4% at 0.95-0.98, 0.6% above.

    Examples
    --------
    A plate 2 x 2 x 0.1 sampled every 0.05 whose two narrow sides got normals along the faces
    with arbitrary signs (as fits over the faces give them): the field turns them outward and
    leaves the faces alone.

    >>> import numpy as np
    >>> from dipole_rs.refine import winding_gradient
    >>> g = np.linspace(-1, 1, 41)
    >>> x, y = [a.ravel() for a in np.meshgrid(g, g)]
    >>> faces = [np.c_[x, y, np.full_like(x, z)] for z in (0.05, -0.05)]
    >>> t = g[1:-1]
    >>> sides = np.vstack([np.c_[np.full_like(t, s), t, np.zeros_like(t)] for s in (-1.0, 1.0)])
    >>> along_faces = np.c_[np.zeros((78, 2)), np.where(np.arange(78) % 2 == 0, 1.0, -1.0)]
    >>> normals = np.vstack([np.tile([0, 0, 1.0], (len(x), 1)), np.tile([0, 0, -1.0], (len(x), 1)), along_faces])
    >>> fixed, turned = winding_gradient(np.vstack(faces + [sides]), normals)
    >>> bool(np.all(fixed[-78:, 0] * sides[:, 0] > 0.5)), bool(turned[:2 * len(x)].any())
    (True, False)
    """
    points, unit, k, softening, theta, areas, neighbours, protected = _winding_stage_inputs(
        points, normals, areas, neighbours, k, softening, theta, protect, min_k=2)
    n = len(points)
    agreement = non_negative_float(agreement, "agreement")
    if agreement > 1:
        raise ValueError(f"agreement must lie in [0, 1], got {agreement}")
    _check_flag(return_field, "return_field")
    turned = np.zeros(n, dtype=bool)
    measured, cosine = np.full(n, np.nan), np.full(n, np.nan)

    def result(normals):
        return (normals, turned, measured, cosine) if return_field else (normals, turned)

    if n < 4:
        return result(unit)
    neighbours, areas, spacing = _graph_areas_spacing(points, neighbours, areas, k)
    if not spacing > 0:
        return result(unit)
    tested = _slope_rows(points, unit, neighbours, spacing)[0]
    candidates = np.flatnonzero(tested & ~protected)
    if not len(candidates):
        return result(unit)
    field = _core.dipole_field(np.ascontiguousarray(points[candidates]), points, unit, areas, theta=theta,
                               softening=softening * spacing)
    # Scaled per row before the norm: near-coincident points (a spacing of 1e-300) make the
    # field overflow; such rows are left as they are.
    direction, largest, usable = scaled_rows(field)
    length = np.linalg.norm(direction, axis=1)
    direction /= np.where(usable, length, 1.0)[:, None]
    along = np.where(usable, np.einsum("ij,ij->i", direction, unit[candidates]), 1.0)
    off = usable & (np.abs(along) < agreement)
    turned[candidates[off]] = True
    with np.errstate(over="ignore"):
        measured[candidates] = np.where(usable, largest * length * spacing, 0.0)
    cosine[candidates] = along
    out = unit.copy()
    out[candidates[off]] = direction[off]
    return result(out)


#: Automatic softening: this many times the noise (`_noise`), clipped to this range, in
#: spacings. Clean clouds measured best at 0.5 (1k and 10k points), 0.3% noise at 1, 0.6% at 2.
SOFTENING_PER_NOISE = 4.0
#: Residual charges ``|w_i - m|`` under this are left out of the Coulomb field (speed).
COULOMB_FLOOR = 0.05
SOFTENING_RANGE = (0.5, 2.0)


#: `surface_level`: points of the even stride it measures at most.
SURFACE_LEVEL_SAMPLE = 20_000


def surface_level(points, normals, *, areas=None, neighbours=None, k=20, softening=1.0, theta=0.5):
    """The median over the points (an even stride of at most `SURFACE_LEVEL_SAMPLE`) of the
    winding number on the surface: the mean of the levels a step ahead of a point and a step
    behind it, as `winding_slope` steps.

    The winding number jumps by one across any consistently signed sheet, so the slope tests
    cannot tell a closed cloud from the same cloud inside out; its level can: about +1/2 on
    the surface with outward normals, -1/2 inside out, near 0 on an open sheet. Stepping off
    the points keeps the reading finite where points nearly coincide.

    Parameters
    ----------
    points, normals, areas, neighbours, k, softening, theta
        As for `winding_slope`.

    Returns
    -------
    float
    """
    points, unit, k, softening, theta, areas, neighbours, _ = _winding_stage_inputs(
        points, normals, areas, neighbours, k, softening, theta, None, min_k=2)
    if len(points) < 4:
        return 0.0
    neighbours, areas, spacing = _graph_areas_spacing(points, neighbours, areas, k)
    if not spacing > 0:
        return 0.0
    rows = np.arange(0, len(points), max(1, len(points) // SURFACE_LEVEL_SAMPLE))
    _, nearest_sheet = _slope_rows(points, unit, neighbours, spacing)
    level, _, _ = _ahead_and_behind(points, unit, areas, rows, nearest_sheet, spacing, theta, softening)
    return float(np.median(0.5 * (level[:len(rows)] + level[len(rows):])))


def _ahead_and_behind(points, unit, areas, rows, nearest_sheet, spacing, theta, softening):
    """The winding number of the cloud a step ahead of each of the points `rows` (along its
    normal), then a step behind each (one tree for both: ``(2 m,)``), the steps ``(m,)`` (one
    spacing, or `SLOPE_GAP_SHARE` of the distance to the nearest other sheet, at least
    `SLOPE_MIN_STEP` spacings) and the query points, ahead then behind ``(2 m, 3)``."""
    step = np.clip(SLOPE_GAP_SHARE * nearest_sheet[rows], SLOPE_MIN_STEP, SLOPE_STEP) * spacing
    offsets = step[:, None] * unit[rows]
    queries = np.concatenate([points[rows] + offsets, points[rows] - offsets])
    level = _core.winding_number(queries, points, unit, areas, theta=theta, softening=softening * spacing)
    return level, step, queries


def _winding_stage_inputs(points, normals, areas, neighbours, k, softening, theta, protect, min_k):
    """The arguments the winding-number stages (`winding_slope`, `winding_islands`,
    `winding_gradient`) share, checked: ``(points, unit normals, k, softening, theta, areas,
    neighbours, protected)``, the last three None or arrays (`_checked_areas_and_graph`)."""
    points = as_rows(points, "points")
    n = len(points)
    unit = unit_rows(normals, n)
    k = positive_int(k, "k", minimum=min_k)
    softening = non_negative_float(softening, "softening")
    theta = non_negative_float(theta, "theta", below=1.0)
    areas, neighbours = _checked_areas_and_graph(areas, neighbours, n)
    return points, unit, k, softening, theta, areas, neighbours, _protect_mask(protect, n)


def _check_flag(value, name):
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r:.60}")


def _protect_mask(protect, n):
    """(n,) bool: `protect` checked, or all False when None."""
    if protect is None:
        return np.zeros(n, dtype=bool)
    protected = np.asarray(protect)
    if protected.dtype != np.bool_ or protected.shape != (n,):
        raise ValueError(f"protect must be a boolean array of shape ({n},), got {protected.dtype} {protected.shape}")
    return protected


def _noise(points, unit, neighbours, sample=2000):
    """Median over the points of the median distance of its nearest neighbours (up to 9)
    from its tangent plane, in units of their mean distance: about 0.05 on clean clouds,
    0.25-0.33 at 0.3% noise and 0.37-0.43 at 0.6% (bench clouds, 10k points). Measured on
    an evenly strided `sample` of the points (a median needs no more)."""
    rows = np.arange(0, len(points), max(1, len(points) // sample))
    near = neighbours[rows, 1:min(10, neighbours.shape[1])]
    offsets = points[near] - points[rows, None, :]
    height = np.abs(np.einsum("ijk,ik->ij", offsets, unit[rows]))
    reach = np.sqrt(np.einsum("ijk,ijk->ij", offsets, offsets)).mean(axis=1)
    return float(np.median(np.median(height, axis=1) / np.maximum(reach, np.finfo(float).tiny)))


def _opens_a_seam(piece, neighbours, points, oriented):
    """Whether flipping `piece` would open a seam where it has none: no same-sheet kNN edge
    leaving it disagrees in sign now, and some would after the flip.

    A wrong region meets the right surface along a seam of disagreeing neighbours, which its
    flip closes. A piece that agrees with everything around it on its sheet is only off the
    level because the surface is open there (a rim), and flipping it would cut a new seam.
    Edges between sheets (normals within 60 degrees of perpendicular, or an offset more
    than 30 degrees out of the tangent plane) do not count: both faces of a thin part
    legitimately disagree."""
    inside = np.zeros(len(points), dtype=bool)
    inside[piece] = True
    rows = neighbours[piece][:, 1:]
    src = np.repeat(piece, rows.shape[1])
    dst = rows.ravel()
    leaving = ~inside[dst]
    src, dst = src[leaving], dst[leaving]
    dots = np.einsum("ij,ij->i", oriented[src], oriented[dst])
    offset = points[dst] - points[src]
    across = np.abs(np.einsum("ij,ij->i", offset, oriented[src])) > 0.5 * np.linalg.norm(offset, axis=1)
    same_sheet = (np.abs(dots) > 0.5) & ~across
    return not np.any(same_sheet & (dots < 0)) and bool(np.any(same_sheet & (dots > 0)))


def _checked_areas_and_graph(areas, neighbours, n):
    """`areas` as (n,) float64 >= 0 and `neighbours` as a graph (`_graph`), each None if not given."""
    if areas is not None:
        areas = as_vector(areas, "areas", n)
        if (areas < 0).any():
            raise ValueError(f"areas must be >= 0; index {int(np.argmax(areas < 0))} is {areas[areas < 0][0]}")
    return areas, None if neighbours is None else _graph(neighbours, n)


def _graph_areas_spacing(points, neighbours, areas, k):
    """The kNN graph (`neighbours`, or `k` nearest searched), the areas (`areas`, or from that
    graph) and the spacing they imply, the square root of the median area."""
    if neighbours is None:
        neighbours = _core.knn(points, min(k, len(points)))
    areas = _knn_areas(points, neighbours) if areas is None else areas
    return neighbours, areas, float(np.sqrt(np.median(areas)))


def _slope_rows(points, unit, neighbours, spacing):
    """The points the winding-number tests test (rough ones: not every neighbour's normal
    within 60 degrees of their own, `SLOPE_SMOOTH`) and the distance from each to the nearest
    other sheet among its neighbours (`SLOPE_PARALLEL`, `SLOPE_SHEET_GAP`), in spacings (inf
    where none); `spacing` > 0."""
    return _core.slope_rows(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(unit, dtype=np.float64),
                            np.ascontiguousarray(neighbours, dtype=np.int64), spacing=spacing, smooth=SLOPE_SMOOTH,
                            parallel=SLOPE_PARALLEL, sheet_gap=SLOPE_SHEET_GAP)


def _knn_areas(points, neighbours):
    """``pi r_k^2 / k`` per point, from the farthest of its `neighbours` (itself first)."""
    far = points[neighbours[:, -1]]
    return np.pi * np.sum((far - points) ** 2, axis=1) / neighbours.shape[1]


def _graph(neighbours, n):
    """`neighbours` as a C-contiguous (n, m) int64 array of indices into the cloud, m >= 2."""
    array = np.asarray(neighbours)
    if array.dtype.kind not in "iu":
        raise TypeError(f"neighbours must be an integer array of shape (n, m), got dtype {array.dtype}")
    if array.ndim != 2 or array.shape[0] != n or array.shape[1] < 2:
        raise ValueError(f"neighbours must have shape ({n}, m) with m >= 2, got shape {array.shape}")
    if array.size and (array.min() < 0 or array.max() >= n):
        raise ValueError(f"neighbours holds indices outside [0, {n})")
    return np.ascontiguousarray(array, dtype=np.int64)


def _coulomb_field(queries, points, charges, theta, softening):
    """``E(x) = sum_i q_i (x - x_i) / (4 pi |x - x_i|^3)`` at `queries`, (m, 3) float64.

    The core evaluates dipole potentials only, so each component is the winding number of
    unit dipoles along that axis carrying the charges' magnitudes (their signs in the
    dipoles' direction): ``w_c(x) = sum_i q_i (x_i - x)_c / (4 pi r^3) = -E_c(x)``."""
    direction = np.where(charges >= 0, 1.0, -1.0)
    magnitude = np.abs(charges)
    out = np.empty((len(queries), 3))
    axis_normals = np.zeros((len(points), 3))
    for c in range(3):
        axis_normals[:] = 0.0
        axis_normals[:, c] = direction
        out[:, c] = -_core.winding_number(queries, points, axis_normals, magnitude, theta=theta, softening=softening)
    return out


def _pieces(members, neighbours):
    """The kNN-connected pieces of the point set `members` (sorted int64 indices): a list of
    index arrays, in order of their smallest member."""
    n = len(neighbours)
    inside = np.zeros(n, dtype=bool)
    inside[members] = True
    label = np.full(n, n, dtype=np.int64)
    label[members] = members
    rows = neighbours[members]
    edge_ok = inside[rows]
    src = np.repeat(members, rows.shape[1])[edge_ok.ravel()]
    dst = rows.ravel()[edge_ok.ravel()].astype(np.int64)
    # Min-label propagation over the (symmetrised) edges until nothing changes; pieces are
    # small, so this converges in a few rounds.
    while True:
        before = label[members].copy()
        np.minimum.at(label, src, label[dst])
        np.minimum.at(label, dst, label[src])
        label[members] = label[label[members]]
        if np.array_equal(before, label[members]):
            break
    groups = label[members]
    order = np.argsort(groups, kind="stable")
    sorted_members, sorted_groups = members[order], groups[order]
    cuts = np.flatnonzero(np.diff(sorted_groups)) + 1
    return np.split(sorted_members, cuts)

"""Stacked sheets: the nearest parallel face along a normal faces the other way.

Along any line through a closed surface, inside and outside alternate, so two faces that are
parallel and next to each other along their normal have opposite normals, whether material
lies between them (the two faces of a wall) or air (two walls a gap apart: slabs, the fins of
a heat sink, the teeth of a comb). The thin-wall stage (`dipole_rs.thin`) reads a wall
and its gap from the side of a two-sheet mid-surface; a stack of three or more sheets within
a neighbourhood has no such mid-surface, and there dipole propagation, whose patches straddle
the sheets, leaves whole regions of a sheet with the sign of its neighbour.

`stack_consistency` builds two kinds of relations from the oriented normals' directions:

* *same sheet*: kNN neighbours that are parallel and within a small offset of the point's
  tangent plane (their signs should agree),
* *across*: for each side of a point, its nearest parallel neighbour beyond a clear gap (no
  point in between) within a few spacings along the normal (their signs should differ),

then groups the points into pieces (connected by same-sheet relations whose current signs
agree) and flips, a few at a time (the most broken first, then the largest gain), the pieces
most of whose relations to other pieces are broken, until no piece has a clear majority of
broken relations. A piece whose broken
relations are a minority is left alone: a large, right region bordered by many small wrong
ones is not flipped for their sake. On noisy clouds the sheets are wider bands (a few
times the noise) and the gaps begin beyond them; above `MAX_NOISE` a sheet's noise spans the
gaps and the pass is skipped.

On a clean cloud (noise under `CLEAN_NOISE`) two more steps follow. Flips of single pieces
can leave a stack in runs of faces, each consistent and each the wrong way round to the next
(the piece at a run's end has half its relations broken); so every pair of pieces gets the
relative sign the majority of their relations asks for, a maximum spanning tree over those
ties (strongest first) sets each piece's sign within its tree, and each tree is then turned
as a whole where that brings the winding number on the points closer to 1/2 (a closed
surface's value there). Pieces never hold both ends of an across relation (the chain of
same-sheet relations round the tip of a fin one spacing thick would otherwise join its two
faces). At the end the whole cloud is turned outward if its mean winding number went
negative.

`sheet_normals` gives the pass (and propagation) normals to work with where the sheets are
stacked closer than a neighbourhood: a jet over all neighbours averages the sheets into a
wrong direction, the plane through a point that holds the most of its neighbours follows its
own sheet, and a few passes that prefer the planes its neighbours agree with keep it there.
`orient` uses them on clean clouds whose jets saw noise (see
`dipole_rs.pipeline.STACKED_SHARE`).
"""

from __future__ import annotations

import numpy as np

from . import _core, hints
from ._validate import as_rows, as_vector, non_negative_float, positive_int, unit_interval, unit_rows
from .refine import STAGE_THETA, _graph, _noise

__all__ = ["across_share", "sheet_normals", "stack_consistency", "wide_sheet_normals"]

#: The relations' defaults (`stack_consistency`, `across_share`): least ``|n_i . n_j|`` of related
#: points; in point spacings, the same-sheet band, where the face across may begin and end, and
#: its largest distance from the normal line.
PARALLEL, SAME_SHEET, GAP, REACH, LATERAL = 0.9, 0.3, 0.6, 3.0, 1.2
#: A relation across a gap counts as much as this many same-sheet relations: a point has one
#: or two across relations against several same-sheet ones.
ACROSS_WEIGHT = 3.0
#: Noise (median distance of neighbours from the tangent plane, in neighbour spacings; see
#: `dipole_rs.refine`) at which the pass is skipped: there a sheet's noise spans the gaps it
#: would read between sheets (measured: clean clouds 0.0-0.08, 0.3% noise 0.18-0.33, 0.6%
#: noise and walls one spacing thick at 0.3% 0.35-0.40; above 0.3 it flipped more right
#: points than wrong ones).
MAX_NOISE = 0.3
#: On a noisy cloud the same-sheet band widens to this many times the noise (in spacings)...
NOISE_BAND = 2.5
#: ... and the gap begins this many spacings beyond it.
NOISY_GAP_MARGIN = 0.4
#: A cloud whose mean winding number after the pass is under minus this is turned around.
OUTWARD_WINDING = 0.1
#: Noise (as `MAX_NOISE`) under which the cloud counts as clean for the rounds: pieces keep
#: the two ends of an across relation apart, and the rounds are followed by the tree signs
#: (`rust/stacks.rs` ``tree_signs``: each piece's sign tied to its neighbours' by the majority
#: of their relations). On noisy meshes (0.3%: 0.18-0.33) the smaller pieces and the ties took
#: a part's noisy relations for a stack's (homer 0.992 -> 0.975), and noisy walls gained nothing.
CLEAN_NOISE = 0.15
#: The noise `orient` gives the pass on a cloud it found to be a noisy stack, at most: sheets one
#: spacing apart (slabs at 0.3% noise, about 0.2 spacings per sheet) measure 0.31-0.36 even
#: along their true normals, because the next sheet's points are among the nearest and shorten
#: the neighbour distances the noise is measured in; with bands for that noise the faces across
#: are lost in the band between the sheets (0.50), with bands for 0.25 the pass gets 0.96.
NOISY_STACK_NOISE = 0.25
#: `_outward_trees`: a tree is flipped when that lowers the squared distance of the winding
#: numbers on the points from 1/2 by at least `TREE_GAIN` per point of the tree; trees of at
#: least `TREE_MIN_POINTS` and `TREE_MIN_SHARE` of the points, at most `TREE_FIELD_BUDGET`
#: field values in all (trees times points; the largest trees first).
TREE_GAIN = 0.2
#: `stack_consistency(evidence=...)`: a tree whose evidence sums to this either way takes the
#: sign it asks for (a few points sure of their side: the rule is about 98% right where it speaks).
TREE_EVIDENCE = 3.0
TREE_MIN_POINTS = 50
TREE_MIN_SHARE = 0.01
#: ... and at most this many trees (each costs a winding-number evaluation over the cloud).
TREE_MAX = 32
TREE_FIELD_BUDGET = 5_000_000  # 40 MB of float64
#: Least share of the points with a face across (as `across_share` counts them) for the rounds
#: and the tree signs to run. A stack has most of its points facing another sheet; a single
#: surface has a face across only at its thin parts, and there the rounds did more harm than
#: good. Measured (``bench/accuracy.py``'s clouds, with the relations of `orient`): meshes
#: 0.014-0.081 (clean, 0.3% noise and 1k points, 8 draws of the 1k clouds), walls, plates and
#: stacks 0.53-0.89. On the 1k-point mesh clouds over draws 0-7, the rounds ran on 6 clouds
#: and made 139 signs right and 234 wrong (cheburashka, draw 7: 0.980 -> 0.881; decimated-
#: knight, draw 2: 0.976 -> 0.935); at 10k points with 0.3% noise they made no cloud better by
#: more than 0.0003. A body with a small stack of its own (fins on a block) can fall under it
#: and keeps propagation's and the wall stage's signs.
MIN_ACROSS_SHARE = 0.15
#: A point's own sheet for its area (`_sheet_areas`), in 4th-neighbour distances.
SHEET_AREA_BAND = 0.3
#: Consistency passes of `sheet_normals` (measured, walls one spacing apart: normals more than
#: 30 degrees off 14% -> 4.4% -> 3.6% -> 3.6% on slabs, 23% -> 9% -> 7% -> 7% on fins).
SHEET_PASSES = 2


def stack_consistency(points, normals, *, k=30, parallel=PARALLEL, same_sheet=SAME_SHEET, gap=GAP, reach=REACH,
                      lateral=LATERAL,
                      broken_share=0.65, per_round=4, max_rounds=100, min_broken=0.01, min_across=MIN_ACROSS_SHARE, max_noise=MAX_NOISE, min_gain=5.0, return_agreement=False,
                      neighbours=None, clean=None, evidence=None, noise=None):
    """Flip the regions whose signs break the alternation of stacked parallel sheets.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud.
    normals : (n, 3) array_like of float
        Oriented normals (e.g. `orient`'s); their directions define the sheets.
    k : int, optional
        Neighbours searched for relations (>= 4).
    parallel : float, optional
        Smallest ``|n_i . n_j|`` of two related points, in (0, 1].
    same_sheet : float, optional
        Largest offset along the normal of a same-sheet neighbour, in point spacings (on a
        noisy cloud at least `NOISE_BAND` times its noise, the gap `NOISY_GAP_MARGIN` beyond).
    gap : float, optional
        Smallest offset of the face across, in point spacings; no point may lie between
        `same_sheet` and `gap` on that side.
    reach : float, optional
        Largest offset of the face across, in point spacings.
    lateral : float, optional
        Largest distance of the face across from the normal line, in point spacings.
    broken_share : float, optional
        Share of a piece's (weighted) relations to other pieces that must be broken for it to
        be flipped, in [0.5, 1).
    per_round : int, optional
        Pieces flipped per round at most (non-adjacent ones, the most broken first, then the largest gain).
    max_rounds : int, optional
        Rounds at most.
    min_broken : float, optional
        The pass runs only when the broken across relations are at least this share of the
        points (a cloud without stacks skips it after the relations).
    min_across : float, optional
        The pass runs only when at least this share of the points has a face across
        (`MIN_ACROSS_SHARE`; a single surface with a few thin parts skips it after the
        relations), in [0, 1].
    max_noise : float, optional
        The pass runs only on clouds whose noise (`MAX_NOISE`) is under this.
    min_gain : float, optional
        Smallest net number of (weighted) relations a flip must mend.
    return_agreement : bool, optional
        Also return each point's relation agreement and its weight.
    neighbours : (n, k + 1) array_like of int, optional
        The `k` nearest neighbours of each point, itself first (as `_core.knn` returns them),
        to reuse; searched when omitted.
    clean : bool, optional
        Whether to treat the cloud as clean (pieces keep across pairs apart; tree signs and
        turns follow the rounds; see the module notes). None (default): when its noise is under
        `CLEAN_NOISE`. True suits a cloud known to be a stack whose directions follow its
        sheets (`orient` passes it for noisy stacks).
    evidence : (n,) array_like of float, optional
        Evidence in [-1, 1] for each given sign (positive: it is right), e.g. the side of a
        wall's mid-surface (`dipole_rs.thin.wall_faces`). A tree of pieces (clean mode) whose
        evidence sums to at least `TREE_EVIDENCE` either way takes the sign it asks for; the
        others are turned by the winding number. (`orient` passes the wall rule's side for
        noisy stacks only: on the clean teapot a few points of the lid, a gap that the rule
        read as a wall, turned it inside out.)
    noise : float, optional
        The cloud's noise (as `MAX_NOISE`) for the bands and `max_noise`; measured when None.
        (`orient` caps it at `NOISY_STACK_NOISE` on a noisy stack: see there.)

    Returns
    -------
    normals : (n, 3) float64
        Unit normals, the flipped points negated.
    flips : (n,) bool
        The points whose sign changed.
    agreement : (n,) float64
        Only with `return_agreement`: the weighted share of each point's relations that the
        returned signs keep, in [-1, 1] (1: all kept, -1: all broken; 0 without relations).
    weight : (n,) float64
        Only with `return_agreement`: the total weight of each point's relations (a
        same-sheet relation counts 1, an across one `ACROSS_WEIGHT`); 0 where it has none or
        the pass was skipped.

    Raises
    ------
    TypeError
        Non-numeric arrays or a float `k`.
    ValueError
        Wrong shapes, NaN/inf values, zero-length normals or an option out of range.

    Examples
    --------
    Two plates a gap apart (four sheets, a spacing of 0.05 apart) with the lower plate's top
    face given the sign of the face below it:

    >>> import numpy as np
    >>> from dipole_rs.stacks import stack_consistency
    >>> g = np.linspace(0, 1, 21)
    >>> x, y = [a.ravel() for a in np.meshgrid(g, g)]
    >>> sheets = [(0.0, -1), (0.05, 1), (0.1, -1), (0.15, 1)]
    >>> points = np.vstack([np.column_stack([x, y, np.full_like(x, z)]) for z, _ in sheets])
    >>> truth = np.vstack([np.tile([0.0, 0.0, s], (len(x), 1)) for _, s in sheets])
    >>> given = truth.copy(); given[len(x):2 * len(x)] *= -1
    >>> fixed, flips = stack_consistency(points, given)
    >>> bool(np.all(np.einsum("ij,ij->i", fixed, truth) > 0)), int(flips.sum())
    (True, 441)
    """
    points = as_rows(points, "points")
    n = len(points)
    unit = unit_rows(normals, n)
    k = positive_int(k, "k", minimum=4)
    parallel = non_negative_float(parallel, "parallel")
    if not 0 < parallel <= 1:
        raise ValueError(f"parallel must be in (0, 1], got {parallel}")
    same_sheet = non_negative_float(same_sheet, "same_sheet")
    gap = non_negative_float(gap, "gap")
    reach = non_negative_float(reach, "reach")
    lateral = non_negative_float(lateral, "lateral")
    if not same_sheet < gap < reach:
        raise ValueError(f"need same_sheet < gap < reach, got {same_sheet}, {gap}, {reach}")
    broken_share = non_negative_float(broken_share, "broken_share", below=1.0)
    if broken_share < 0.5:
        raise ValueError(f"broken_share must be in [0.5, 1), got {broken_share}")
    per_round = positive_int(per_round, "per_round", minimum=1)
    max_rounds = positive_int(max_rounds, "max_rounds", minimum=0)
    min_broken = non_negative_float(min_broken, "min_broken")
    min_across = unit_interval(min_across, "min_across")
    max_noise = non_negative_float(max_noise, "max_noise")
    min_gain = non_negative_float(min_gain, "min_gain")
    if clean is not None and not isinstance(clean, (bool, np.bool_)):
        raise TypeError(f"clean must be True, False or None, got {clean!r:.60}")
    if evidence is not None:
        evidence = as_vector(evidence, "evidence", n)
        if n and np.abs(evidence).max() > 1.0:
            raise ValueError(f"evidence must lie in [-1, 1]; index {int(np.argmax(np.abs(evidence)))} is "
                             f"{evidence[np.argmax(np.abs(evidence))]!r}")

    flips = np.zeros(n, dtype=bool)
    skipped = (unit, flips, np.zeros(n), np.zeros(n)) if return_agreement else (unit, flips)
    if n <= k or max_rounds == 0:
        return skipped
    knn = _neighbours(points, k, neighbours)
    noise = _noise(points, unit, knn) if noise is None else non_negative_float(noise, "noise")
    if noise >= max_noise:
        return skipped
    same_sheet, gap, reach = _noisy_bands(noise, same_sheet, gap, reach)
    spacing = _spacing(points, knn[:, 1:])
    # The relations and the rounds run in Rust (`rust/stacks.rs`): per round, the pieces
    # (same-sheet relations whose signs agree), each piece's share of broken relations to
    # other pieces and its gain, and the chosen flips.
    out, agreement, weight, trees = _core.stack_flips(
        np.ascontiguousarray(points), np.ascontiguousarray(unit), np.ascontiguousarray(knn, dtype=np.int64),
        spacing=spacing, parallel=parallel, same_sheet=same_sheet, gap=gap, reach=reach, lateral=lateral,
        across_weight=ACROSS_WEIGHT, broken_share=broken_share, min_gain=min_gain, per_round=per_round,
        max_rounds=max_rounds, min_broken=int(np.ceil(min_broken * n)), min_across=int(np.ceil(min_across * n)), clean=bool(noise < CLEAN_NOISE if clean is None else clean),
    )
    winding = None
    if len(trees):
        undecided = None
        if evidence is not None:
            out, undecided = _trees_by_evidence(out, unit, trees, evidence)
        out, winding = _outward_trees(points, out, trees, knn, spacing, undecided)
    flips = np.einsum("ij,ij->i", out, unit) < 0
    if flips.any():
        if winding is None:
            areas = np.full(n, spacing**2)  # each point stands for a spacing squared
            winding = _core.winding_number(points, points, out, areas, theta=STAGE_THETA, softening=spacing)
        if float(np.mean(winding)) < -OUTWARD_WINDING:
            out = -out
            flips = ~flips
    return (out, flips, agreement, weight) if return_agreement else (out, flips)


def _noisy_bands(noise, same_sheet, gap, reach):
    """The relation bands for a cloud of this noise: on a noisy one a wider sheet (`NOISE_BAND`
    times the noise) and the gap beyond it."""
    if NOISE_BAND * noise > same_sheet:
        same_sheet = NOISE_BAND * noise
        gap = max(gap, same_sheet + NOISY_GAP_MARGIN)
        reach = max(reach, gap + 2.0)
    return same_sheet, gap, reach


def across_share(points, normals, *, k=30, neighbours=None):
    """Share of the points that have a parallel face across a clear gap (the across relations
    of `stack_consistency`, with its default bands, widened for the cloud's noise) under the
    directions of `normals`.

    Most points of a stack of sheets have one where the directions follow the sheets; few of
    a single surface, noisy or not (the noisy meshes of ``bench/accuracy.py``: 0.06-0.40).

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud (n > `k`).
    normals : (n, 3) array_like of float
        Directions (signs do not matter); zero rows are an error.
    k : int, optional
        Neighbours searched (>= 4).
    neighbours : (n, k + 1) array_like of int, optional
        As for `stack_consistency`.

    Returns
    -------
    float
        In [0, 1].

    Examples
    --------
    Three sheets 1.5 spacings apart, and one alone:

    >>> import numpy as np
    >>> from dipole_rs.stacks import across_share
    >>> rng = np.random.default_rng(0)
    >>> def sheet(z):
    ...     return np.column_stack([rng.uniform(0, 10, (400, 2)), np.full(400, z)])
    >>> stack = np.vstack([sheet(0.0), sheet(0.75), sheet(1.5)])
    >>> up = np.tile([0.0, 0.0, 1.0], (1200, 1))
    >>> bool(across_share(stack, up) > 0.9), bool(across_share(sheet(0.0), up[:400]) < 0.05)
    (True, True)
    """
    points = as_rows(points, "points")
    n = len(points)
    unit = unit_rows(normals, n)
    k = positive_int(k, "k", minimum=4)
    if n <= k:
        raise ValueError(f"points has {n} rows; across_share needs more than k = {k}")
    knn = _neighbours(points, k, neighbours)
    same_sheet, gap, reach = _noisy_bands(_noise(points, unit, knn), SAME_SHEET, GAP, REACH)
    return float(_core.across_share(
        np.ascontiguousarray(points), np.ascontiguousarray(unit), np.ascontiguousarray(knn, dtype=np.int64),
        spacing=_spacing(points, knn[:, 1:]), parallel=PARALLEL, same_sheet=same_sheet, gap=gap, reach=reach,
        lateral=LATERAL,
    ))


def _sheet_areas(points, unit, knn, band):
    """Per point the area it stands for on its own sheet: the disk of its kNN radius over the
    neighbours on that sheet (within `band` times its 4th-neighbour distance of its plane).
    (Over all neighbours, a ball that holds three sheets would give a third of it.)"""
    offsets = points[knn[:, 1:]] - points[:, None, :]
    radius2 = np.sum(offsets[:, -1] ** 2, axis=1)
    h = band * np.linalg.norm(offsets[:, 3], axis=1)
    on_sheet = np.sum(np.abs(np.einsum("ijk,ik->ij", offsets, unit)) < h[:, None], axis=1)
    return np.pi * radius2 / (1.0 + on_sheet)


def _trees_by_evidence(out, unit, trees, evidence):
    """`out` with each tree whose `evidence` (for the signs of `unit`) sums to at most
    ``-TREE_EVIDENCE`` on the signs of `out` flipped, and a (trees,) bool mask of the trees
    whose evidence is weaker than that either way (left to the winding-number turn).

    A stack's faces alternate either way round: the relations set a tree's signs relative to
    each other, and its outer faces say which way round it is (each faces away from the other
    sheets: on fins one spacing apart at 0.3% noise the side rule speaks on 2% of the points,
    and their sum (-101 on a tree of 7500 points turned inwards) tells the tree's sign where
    the winding number could not: 0.17 -> 0.88; letting the turn overrule it afterwards cost
    fins two spacings apart 0.977 -> 0.943)."""
    backing = evidence * np.sign(np.einsum("ij,ij->i", out, unit))
    total = np.bincount(trees, weights=backing)
    wrong = total <= -TREE_EVIDENCE
    return np.where(wrong[trees][:, None], -out, out), np.abs(total) < TREE_EVIDENCE


def _outward_trees(points, out, trees, knn, spacing, undecided=None):
    """`out` with whole trees (`trees` labels: pieces whose signs the relations tie, see
    `rust/stacks.rs` ``tree_signs``) flipped where that brings the winding number on the points
    closer to 1/2, the largest gain first, and the winding number on the points after it
    (None without large trees). Only the `undecided` trees ((trees,) bool; None: all) turn;
    the others count in the field.

    A tree's signs are consistent with each other (a stack's faces alternate), but its sign
    as a whole is what the field around it says: on the points of a closed surface the
    winding number is about 1/2, and a tree the wrong way round moves it by about 1 on the
    faces next to it (a point does not see its own sheet). Each large tree's share of the
    field is computed once (and the rest's), so a flip is a subtraction; flips go on while one
    gains at least `TREE_GAIN` per point of the tree or of the rest of the cloud, the fewer."""
    n = len(points)
    size = np.bincount(trees)
    movable = size >= max(TREE_MIN_POINTS, TREE_MIN_SHARE * n)
    if undecided is not None:
        movable &= undecided
    large = np.flatnonzero(movable)
    large = large[np.argsort(-size[large], kind="stable")][: max(1, min(TREE_MAX, TREE_FIELD_BUDGET // n - 1))]
    if len(large) == 0:
        return out, None
    areas = _sheet_areas(points, out, knn, SHEET_AREA_BAND)
    members = [np.flatnonzero(trees == c) for c in large]
    rest = np.ones(n, dtype=bool)
    for m in members:
        rest[m] = False

    def field(m):
        return _core.winding_number(points, points[m], out[m], areas[m], theta=STAGE_THETA, softening=spacing)

    fields = np.stack([field(m) for m in members])
    excess = fields.sum(axis=0) + (field(rest) if rest.any() else 0.0) - 0.5
    # A tree's turn is its complement's turn and a turn of the whole: the gain asked for scales
    # with the smaller of the two (a tree of most of the cloud the wrong way round: fins one
    # spacing apart at 0.3% noise, 0.10 per point of the tree, 0.25 per point of the rest).
    counts = np.array([min(len(m), n - len(m)) for m in members], dtype=np.float64)
    out = out.copy()
    for _ in range(len(large)):
        # Flipping field f: w -> w - 2 f, so sum((e - 2 f)^2 - e^2) = 4 sum(f^2 - f e).
        gain = -4.0 * (np.einsum("ij,ij->i", fields, fields) - fields @ excess)
        gain[gain <= TREE_GAIN * counts] = -np.inf
        best = int(np.argmax(gain))
        if not np.isfinite(gain[best]):
            break
        out[members[best]] *= -1
        excess -= 2.0 * fields[best]
        fields[best] *= -1
    return out, excess + 0.5


def sheet_normals(points, *, k=30, band=0.2, reference=None, passes=SHEET_PASSES, neighbours=None, smoothing=0,
                  refit=True):
    """Unoriented normals that follow each point's own sheet, for sheets stacked closer than a
    neighbourhood.

    A smooth fit over all `k` neighbours (jets, PCA) averages the sheets of a stack one or
    1.5 spacings apart (slabs, fins, a wall's two faces) into a wrong direction. Here each
    point takes the plane through it, among the planes through it and pairs of its 8 nearest
    neighbours, that holds the most neighbours within `band` times its 4th-neighbour distance,
    refitted by PCA over the neighbours within twice that (Rust, `rust/stacks.rs`). Then
    `passes` times, each point takes, among its own normal and its neighbours', the one whose
    plane holds the most neighbours that have (within 25 degrees) that normal too: a plane
    across two sheets can hold as many points as the point's own, but their normals disagree.
    Last, `smoothing` times, each normal is averaged with those of its own sheet's neighbours
    (`_own_sheet_smoothing`): on noisy sheets a plane through three points tilts by the noise.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud (n > `k`).
    k : int, optional
        Neighbours per point (>= 9).
    band : float, optional
        Half-width of a sheet, in 4th-neighbour distances (> 0).
    reference : (n, 3) array_like of float, optional
        Other normals (e.g. jets) whose planes through the points are scored the same way.
    passes : int, optional
        Consistency passes after the first fit (>= 0; `SHEET_PASSES` by default).
    neighbours : (n, k + 1) array_like of int, optional
        As for `stack_consistency`.
    smoothing : int, optional
        Averaging passes over each point's own sheet after the fit (>= 0; default 0).
    refit : bool, optional
        Refit the first fit's planes by PCA (False: each point keeps the plane through it and two
        neighbours, about half the time; the shares are the same, for callers that want only
        them).

    Returns
    -------
    normals : (n, 3) float64
        Unit normals, unoriented.
    share : (n,) float64
        Share of the `k` neighbours on the plane the first fit chose: about 0.5 on clean stacked sheets,
        0.3-0.4 on noisy ones.
    reference_share : (n,) float64
        Only with `reference`: the same share for the plane of each reference normal. Where it
        is about the sheet's or more (a smooth surface, scan lines), the reference fits
        already; where it is well under (0.2-0.35 against 0.45-0.6 on stacks one or 1.5
        spacings apart), the reference mixes sheets.

    Raises
    ------
    TypeError
        Non-numeric points or a float `k`.
    ValueError
        Wrong shape, NaN/inf values, too few points or an option out of range.

    Examples
    --------
    Three sheets two grid steps apart, where every neighbourhood holds all three:

    >>> import numpy as np
    >>> from dipole_rs.stacks import sheet_normals
    >>> g = np.arange(0.0, 10.0, 0.5)
    >>> x, y = [a.ravel() for a in np.meshgrid(g, g)]
    >>> points = np.vstack([np.column_stack([x, y, np.full_like(x, z)]) for z in (0.0, 1.0, 2.0)])
    >>> normals, share = sheet_normals(points)
    >>> bool(np.mean(np.abs(normals[:, 2]) > 0.99) > 0.99)  # jets over 30 neighbours: 0.43
    True
    """
    points = as_rows(points, "points")
    k = positive_int(k, "k", minimum=9)
    band = non_negative_float(band, "band")
    if band == 0:
        raise ValueError("band must be > 0")
    passes = positive_int(passes, "passes", minimum=0)
    smoothing = positive_int(smoothing, "smoothing", minimum=0)
    if len(points) <= k:
        raise ValueError(f"points has {len(points)} rows; sheet_normals needs more than k = {k}")
    if reference is not None:
        reference = as_rows(reference, "reference")
        if len(reference) != len(points):
            raise ValueError(f"reference has {len(reference)} rows but points has {len(points)}")
    knn = _neighbours(points, k, neighbours)
    unit = None if reference is None else np.ascontiguousarray(hints.unit_rows(reference))  # zero rows stay zero
    if not isinstance(refit, (bool, np.bool_)):
        raise TypeError(f"refit must be True or False, got {refit!r:.60}")
    normals, share, reference_share = _core.sheet_normals(np.ascontiguousarray(points), knn, band=band, reference=unit,
                                                         passes=passes, refit=bool(refit))
    if smoothing:
        normals = _own_sheet_smoothing(points, normals, knn[:, :SMOOTHING_NEIGHBOURS + 1], smoothing)
    return (normals, share) if reference is None else (normals, share, reference_share)


#: `_own_sheet_smoothing`: neighbours averaged (the nearest of the fit's), the sheet's half-width
#: in 4th-neighbour distances and the least ``|n_i . n_j|`` of a neighbour on the same sheet.
#: Measured at 0.3% noise (10k points, after 60-neighbour fits with 2 passes): normals more than
#: 30 degrees off on slabs one spacing apart 28% -> 21%, median 8.2 -> 5.0 degrees; on fins
#: one spacing apart median 2.8 -> 1.8 degrees, faces across a gap 0.59 -> 0.63 of the points.
SMOOTHING_NEIGHBOURS = 40
#: `wide_sheet_normals`: neighbours of its PCA planes.
WIDE_NEIGHBOURS = 200
#: ... fitted at every this many points (neighbourhoods of 200 points a few apart are nearly
#: one): bench/accuracy.py's noisy wall set at seeds 0 and 1, where the wide planes are chosen
#: (slabs one spacing apart), 0.9604 / 0.9576 outward with a plane per point, 0.9587 / 0.9577
#: with one every 4 points, the other clouds unchanged; a quarter of the fits' time.
WIDE_SAMPLE_EVERY = 4
SMOOTHING_BAND = 0.6
SMOOTHING_PARALLEL = 0.8


def wide_sheet_normals(points, *, k=WIDE_NEIGHBOURS, smoothing=2, neighbours=None, every=WIDE_SAMPLE_EVERY):
    """Unoriented normals of flat stacks thicker than a neighbourhood is wide: PCA over `k`
    neighbours, then `smoothing` passes over each point's own sheet (as `sheet_normals`).

    Four sheets one spacing apart at 0.3% noise fill a neighbourhood of 60 points as deep as it
    is wide, and a plane through three of them tilts by the noise: 22% of the own-sheet normals
    are more than 30 degrees off. Over 200 neighbours the stack is much wider than deep: 4%.
    Where sheets are stacked deeper than that (fins), the wide planes mix them.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud (n > `k`).
    k : int, optional
        Neighbours of the PCA fit (>= 9).
    smoothing : int, optional
        Passes over each point's own sheet (>= 0).
    neighbours : (n, m + 1) array_like of int, optional
        At least `SMOOTHING_NEIGHBOURS` nearest neighbours of each point, itself first, for the
        smoothing (searched when omitted).
    every : int, optional
        The PCA planes are fitted at every `every`-th point (by index; >= 1): each point starts
        from the plane of the first such point among its `neighbours` (itself where there is
        none), and the smoothing makes the normals its own sheet's.

    Returns
    -------
    (n, 3) float64
    """
    points = as_rows(points, "points")
    k = positive_int(k, "k", minimum=9)
    smoothing = positive_int(smoothing, "smoothing", minimum=0)
    every = positive_int(every, "every", minimum=1)
    if len(points) <= k:
        raise ValueError(f"points has {len(points)} rows; wide_sheet_normals needs more than k = {k}")
    if neighbours is None:
        knn = _neighbours(points, SMOOTHING_NEIGHBOURS, None)
    else:
        rows = np.asarray(neighbours)
        if rows.ndim != 2 or rows.shape[0] != len(points) or rows.shape[1] < SMOOTHING_NEIGHBOURS + 1:
            raise ValueError(f"neighbours must have shape ({len(points)}, m) with m >= {SMOOTHING_NEIGHBOURS + 1}, "
                             f"got {rows.shape}")
        knn = _neighbours(points, SMOOTHING_NEIGHBOURS, rows[:, :SMOOTHING_NEIGHBOURS + 1])
    # The PCA of `estimate_normals(points, k, "pca")`, by radius searches that the smoothing's
    # neighbours guide (Rust, `rust/stacks.rs`): a third of the time at k = 200.
    guide = knn if neighbours is None else _neighbours(points, rows.shape[1] - 1, rows)
    normals = _core.wide_normals(np.ascontiguousarray(points, dtype=np.float64), guide, k=k, every=every)
    return _own_sheet_smoothing(points, normals, knn, smoothing) if smoothing else normals


def _own_sheet_smoothing(points, normals, knn, passes):
    """(n, 3) unit `normals`, each replaced `passes` times by the sum of itself and the normals
    (sign-aligned) of its neighbours on its own sheet: within `SMOOTHING_BAND` 4th-neighbour
    distances of its tangent plane and within `SMOOTHING_PARALLEL` of parallel. A neighbour on
    the next sheet of a stack (a spacing or more off the plane) does not count (Rust,
    `rust/stacks.rs`)."""
    return _core.own_sheet_smoothing(np.ascontiguousarray(points, dtype=np.float64),
                                     np.ascontiguousarray(normals, dtype=np.float64),
                                     np.ascontiguousarray(knn, dtype=np.int64),
                                     band=SMOOTHING_BAND, parallel=SMOOTHING_PARALLEL, passes=int(passes))


def _neighbours(points, k, given):
    """(n, k + 1) int64 C-contiguous kNN rows, the point itself first: `given` checked, or searched."""
    if given is None:
        return np.ascontiguousarray(_core.knn(points, k + 1), dtype=np.int64)
    rows = np.asarray(given)
    if rows.ndim != 2 or rows.shape != (len(points), k + 1) or not np.issubdtype(rows.dtype, np.integer):
        raise ValueError(f"neighbours must be an integer array of shape ({len(points)}, {k + 1}), got "
                         f"{rows.dtype} {rows.shape}")
    return _graph(rows, len(points))  # indices in range, as refine's graphs


def _spacing(points, neighbours):
    """Median point spacing: sqrt of the median ``pi r^2 / k`` over the kNN radius ``r``."""
    far = points[neighbours[:, -1]]
    return float(np.sqrt(np.median(np.pi * np.sum((far - points) ** 2, axis=1) / (neighbours.shape[1] + 1))))

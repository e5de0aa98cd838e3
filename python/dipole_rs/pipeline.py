"""The orientation pipeline: Rust stages, with the patch network in between."""

from __future__ import annotations

import functools
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from . import _core, hints
from .artefacts import MIN_DISTINCT_ROWS, dequantised, distinct_rows, far_apart
from ._validate import as_rows, choice, non_negative_float, positive_int

METHODS = ("jet", "pca")



# Peak memory of `orient` per input point, with margin: bench/scaling.py measured a peak RSS of
# 1.4 GiB at 10M points (about 150 B a point, input included).
BYTES_PER_POINT = 250
BASE_BYTES = 200 * 2**20


def available_memory():
    """Bytes the system can still give this process (MemAvailable), or None if unknown."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(n_points):
    """Raise `MemoryError` before any work when orienting `n_points` cannot fit in memory."""
    needed = BASE_BYTES + BYTES_PER_POINT * n_points
    available = available_memory()
    if available is not None and needed > available:
        raise MemoryError(
            f"orienting {n_points} points needs about {needed / 2**30:.1f} GiB of memory, but only "
            f"{available / 2**30:.1f} GiB is available"
        )


def _unit_float32(normals):
    out = np.array(normals, dtype=np.float32, order="C")  # a copy, normalised in place
    length = np.linalg.norm(out, axis=1, keepdims=True)
    out /= np.where(length > 0, length, 1)
    return out


@dataclass
class Orientation:
    """What `orient_detailed` found, beside the normals.

    Attributes
    ----------
    normals : (n, 3) float32
        Unit normals in input order, outward (see `orient`).
    confidence : (n,) float32 or None
        How sure the pipeline is of each point's sign, in [0, 1] (None unless asked for).
    k : int
        Neighbours used (chosen by `auto_k` unless given).
    hints : dict
        The hints in use (``viewpoint``, ``up``, ``known``, ``reference``), empty without any.
    stats : dict
        Counts from the stages: ``points``, ``oriented_points`` (representatives on large
        clouds), ``patches``, ``anchored_patches``, ``diffusion_flips``, ``nesting_flips``,
        ``global_flip``, ``mean_winding``, ``refine_flips``, ``wall_flips``, ``stack_flips``,
        ``slope_flips``, ``island_flips`` (points each of those stages flipped), ``final_flip`` (the
        stages had turned an enclosing cloud inside out and the final winding number turned it
        back), ``gradient_turns`` (normals
        `refine.winding_gradient` turned to the winding number's slope), ``sheet_normals``,
        ``noisy_stack``, ``network`` (whether the ensemble ran: not where own-sheet normals
        replaced the jets, nor on a cloud that is mostly thin walls); and ``implied_hint`` when an open cloud without
        hints was found to be a single view (``{"viewpoint": [0, 0, 0]}`` or
        ``{"up": [0, 0, 1]}``); ``ignored_hints`` when a given viewpoint could not be the
        sensor (`hints.check_visibility`: too many points hidden behind others from it), with
        the reason; ``duplicate_points`` (rows that copy an earlier one exactly, oriented once
        with it: `artefacts.distinct_rows`) and ``far_points`` (points far from the bulk of the
        cloud, oriented on their own: `artefacts.far_apart`).
    timings : dict
        Seconds per stage (``normals``, ``prepare``, ``coherence``, ``probe`` (no hint given:
        does the cloud imply one), ``network``, ``propagation``, ``refine``, ``thin walls``,
        ``stacks``, ``winding slope``, ``winding islands``, ``winding gradient``, ``transfer``,
        ``global sign``, ``confidence``, ``far points``), in the order they ran.
    """

    normals: np.ndarray
    confidence: np.ndarray | None
    k: int
    hints: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


def orient(
    points,
    normals=None,
    *,
    viewpoint=None,
    up=None,
    known=None,
    implied_hints=True,
    return_confidence=False,
    network=True,
    k=None,
    method="jet",
    grid=0,
    patch_size=None,
    min_patch_size=None,
    softening=1.0,
    diffusion_passes=3,
    refine=True,
    thin_walls=True,
    turn_normals=True,
    max_points=None,
    progress=None,
):
    """Consistent, outward-facing unit normals for an unoriented point cloud.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud, any real dtype (float32/float64/ints); converted to float64. Open3D point
        clouds and trimesh ``PointCloud``/``Trimesh`` objects are accepted too (their
        points, and their normals when `normals` is not given).
    normals : (n, 3) array_like of float, optional
        Unoriented normals to orient instead of estimating them (their sign is ignored, except
        where `known` trusts it).
    viewpoint : (3,) or (n, 3) array_like of float, optional
        Where the sensor was: one position, or one per point (merged scans). Every surface a
        sensor sees faces it, so this is evidence for the propagation: points whose normal is
        at most 84 degrees off the view ray get the sign facing the sensor; the rest (grazing,
        occluded or noisy parts) get theirs from the dipole field, seeded by the former. A
        viewpoint from which many points are hidden behind others (a closed object seen from
        outside: no single view) cannot be the sensor; it is ignored with a `UserWarning`.
    up : (3,) array_like of float, optional
        A direction the captured surfaces face from far away (aerial LiDAR: ``(0, 0, 1)``).
        Surfaces within 72.5 degrees of it face it; walls get their sign from propagation.
    known : (n,) array_like of bool, optional
        Points whose given `normals` sign is trusted: they keep it and anchor the rest.
    implied_hints : bool, optional
        Without `viewpoint`, `up` or `known`, let the cloud's geometry imply a hint (default
        True): a frame or a scan in its sensor's coordinates faces the origin, a height field
        faces up (`hints.scanned_from_origin`, `hints.implied`; `Orientation.stats` names it).
        False: never; the winding number and the dipole field alone decide.
    return_confidence : bool, optional
        Also return each point's confidence in its sign.
    network, k, method, grid, patch_size, min_patch_size, softening, diffusion_passes, refine, thin_walls, turn_normals, max_points, progress
        See `orient_detailed`: the network ensemble (default on), neighbours (None: `auto_k`),
        the normal estimator ("jet" or "pca"), the patch grid and sizes, dipole softening,
        diffusion passes, the winding-number refinement, the thin-wall rule and the turning of
        normals far off the winding number's slope (default on),
        the representative count for large clouds (None: a fifth of the points, 100 000 to
        200 000) and a ``progress(stage, fraction)`` callback.

    Returns
    -------
    normals : (n, 3) float32
        Unit normals in input order. With hints, as the hints say. Without hints, on a
        closed surface they point outward; an open one that its geometry shows to be a
        single view faces that view (a frame in its sensor's coordinates: the origin; a
        height field such as terrain: up, +z, as GIS tools have it; see `hints.implied`), and
        so does a scan in its scanner's coordinates taken from inside, open or closed (a room
        from a tripod: `hints.scanned_from_origin`);
        any other open surface faces the side where its winding number is lower (the convex
        side). Exact copies of a row get the same normal (they are oriented once). Points far
        from the bulk of the cloud (`artefacts.far_apart`: junk records, stray returns) are
        oriented on their own, with the hint the bulk implied; fewer than three such points
        face the hint, else away from the bulk, with confidence 0.
    confidence : (n,) float32
        Only with ``return_confidence=True``: how sure the pipeline is of each point's sign,
        in [0, 1] (see `orient_detailed`).

    Raises
    ------
    MemoryError
        The cloud cannot fit in the memory available (checked before any work).
    TypeError
        `points` or `normals` is not a real numeric array, or an option has the wrong type.
    ValueError
        Wrong shape, NaN/inf coordinates (the message gives their count and first index),
        or a bad option value.
    DipoleRsError
        A cloud that cannot be oriented: fewer than 3 distinct points (exact copies count
        once), all points coincide, or (without `normals`) all lie on one line.

    Examples
    --------
    >>> import numpy as np, dipole_rs
    >>> rng = np.random.default_rng(0)
    >>> points = rng.normal(size=(2000, 3))
    >>> points /= np.linalg.norm(points, axis=1, keepdims=True)     # a unit sphere
    >>> normals, confidence = dipole_rs.orient(points, network=False, return_confidence=True)
    >>> bool(np.mean(np.einsum("ij,ij->i", normals, points) > 0) > 0.99)   # outward
    True
    >>> normals.shape, confidence.dtype.name
    ((2000, 3), 'float32')
    """
    if not isinstance(return_confidence, (bool, np.bool_)):
        raise TypeError(f"return_confidence must be True or False, got {return_confidence!r}")
    result = orient_detailed(
        points, normals, viewpoint=viewpoint, up=up, known=known, implied_hints=implied_hints,
        confidence=bool(return_confidence),
        network=network, k=k, method=method, grid=grid, patch_size=patch_size, min_patch_size=min_patch_size,
        softening=softening, diffusion_passes=diffusion_passes, refine=refine, thin_walls=thin_walls,
        turn_normals=turn_normals, max_points=max_points, progress=progress,
    )
    return (result.normals, result.confidence) if return_confidence else result.normals


def orient_detailed(
    points,
    normals=None,
    *,
    viewpoint=None,
    up=None,
    known=None,
    implied_hints=True,
    confidence=True,
    network=True,
    k=None,
    method="jet",
    grid=0,
    patch_size=None,
    min_patch_size=None,
    softening=1.0,
    diffusion_passes=3,
    refine=True,
    thin_walls=True,
    turn_normals=True,
    max_points=None,
    progress=None,
    reference=None,
    reference_distance=None,
    _capture=None,
):
    """`orient`, returning an `Orientation` with confidences, counts and stage timings.

    Parameters
    ----------
    points, normals, viewpoint, up, known, implied_hints
        As in `orient`.
    reference : (reference_points, reference_normals) or point cloud, optional
        An oriented cloud (an earlier or denser scan, in the same coordinates) to be
        consistent with: see `transfer_orientation`. Open3D clouds with normals are accepted.
    reference_distance : float, optional
        Reference points farther than this do not vote (default: 4 point spacings, the larger
        of the two clouds' median nearest-neighbour distances).
    confidence : bool, optional
        Compute `Orientation.confidence` (default True; about one more field evaluation).
        A point's confidence combines how firmly the dipole field of all other patches backs
        its sign (the cosine between normal and field, scaled down where the field is weak),
        the network ensemble's certainty for its patch, and the hints (1 where a hint is
        certain and agrees).
    network : bool, optional
        Make patches coherent with the shipped network ensemble (the paper's method, default).
        The ensemble refines the network-free rule (minimum-spanning-tree propagation inside
        each patch): where it is at least 90% sure it decides, and its confidence weights the
        point's dipole. It is not run where own-sheet normals replaced the jets (stacked
        sheets, thin walls: patches unlike those it learned), nor, with `thin_walls`, on a
        cloud whose neighbourhoods are mostly two-sheet (the wall stages decide its faces).
        False uses the rule alone: about
        a quarter less time on a 10k-point mesh cloud, and it needs no model.
    k : int, optional
        Neighbours for normal estimation, patch connectivity and point areas (>= 3). None
        (default) picks it from the cloud's noise: 20 on clean and mildly noisy clouds (fewer
        below 2000 points: n / 100, at least 10), more (up to 60) when the noise is a large
        share of the point spacing or the sampling follows scan lines (`auto_k`).
    method : {"jet", "pca"}, optional
        Normal estimator when `normals` is not given: degree-2 jets (default) or PCA.
    grid : int, optional
        Voxel cells along each axis of the unit cube; 0 (default) picks the grid that gives
        about `patch_size` points a cell.
    patch_size : int, optional
        Mean cell population the automatic grid aims for. The paper uses about 200 points a
        patch (100 at least); finer patches measured better here, with and without the
        network (bench/accuracy.py: 60 -> 30 took clean 10k clouds from 99.52% to 99.62%
        outward with the refinement). None (default): `auto_patch_size` of the points the
        pipeline orients (30; 20 below 10 000 points).
    min_patch_size : int, optional
        Patches with fewer points are merged into a neighbour. None (default): half of
        `patch_size`.
    softening : float, optional
        Dipole softening length in units of the mean point spacing (>= 0). Wider softening
        blurs the field over whole parts: on a clean 10k-point cow, 98.9% of the normals
        came out outward at 1, 98.5% at 10, 95.5% at 20 and 58% at 50.
    diffusion_passes : int, optional
        Passes of the diffusion step after propagation, at most: each flips the points that
        disagree with the field of all other patches as the last one left them, and they stop
        at the first that flips nothing (0 turns diffusion off). The paper runs one; with up
        to 3 (the default) the accuracy bench's clouds came out better on 80 of 480 draws and
        worse on 50, and ``bench/reconstruct_seeds.py``'s mean ratio to the true normals went
        from 1.1002 to 1.0987.
    refine : bool, optional
        After propagation, flip the pieces of a closed cloud that keep its winding number off
        the on-surface level (`dipole_rs.refine.refine`: inside-out ears, legs, tails), never
        a point a hint is certain about (default True; open clouds, whose mean winding number
        is at most 0.25, are left as they are); and, after the thin-wall stages, flip each
        point whose normal points up the slope of the whole cloud's winding number
        (`dipole_rs.refine.winding_slope`; not where a hint decides).
    thin_walls : bool, optional
        Then flip the face of a thin wall (one or two spacings thick) that took its other
        face's sign, where the side of the local mid-surface says so (`dipole_rs.thin`): each
        wall region is read as a wall or as a gap of air, whichever keeps the winding number
        there nearer the on-surface level, and on noisy walls the faces grow from the trusted
        ones. What still goes against it lowers the confidence. Default True; not where a hint
        given by the caller decides, nor on a single view its geometry shows, nor on a height
        field that is one sheet (terrain). Bench (10k points): walls sets 84.8% -> 90.0%,
        noisy 73.2% -> 87.0%, the mesh sets level or better.
    turn_normals : bool, optional
        With `refine`, last, a normal estimated here whose line lies more than 32 degrees off
        the winding number's steepest descent takes that direction (`dipole_rs.refine.winding_gradient`:
        the sides of parts one or two spacings thick, whose fits return a face's normal).
        Default True; False keeps every estimated direction and chooses signs only (given
        `normals` always keep theirs). `dipole_rs.reconstruct` orients with False: it refits
        the directions for the surface itself, and the turned ones made the meshes 0.1% worse.
    max_points : int, optional
        Clouds larger than this are oriented through about `max_points` well-spread
        representatives: their orientation is computed in full, then every other point takes
        the orientation of its nearest representatives; then the points that came out least
        confident (below 0.9) are oriented again at full resolution, with the confident points
        around them as trusted signs (at most `max_points` points in that pass, on clouds at least
        four times denser than the representatives). 0 never
        subsamples. None (default): a fifth of the points, at least 100 000 and at most
        200 000 (`auto_max_points`). At 1M points (bench clouds, 0.03% noise): cheburashka
        99.93% -> 99.94% outward with the full-resolution pass, cow 99.32% -> 99.49%.
    progress : callable, optional
        ``progress(stage: str, fraction: float)`` called as the stages advance.

    Returns
    -------
    Orientation
    """
    from ._interop import as_points_and_normals

    points, normals = as_points_and_normals(points, normals)
    points = as_rows(points, "points")
    n = len(points)
    if normals is not None:
        normals = as_rows(normals, "normals")
        if len(normals) != n:
            raise ValueError(f"normals has {len(normals)} rows but points has {n}")
    viewpoint = hints.check_viewpoint(viewpoint, n)
    up = hints.check_direction(up, "up")
    known = hints.check_known(known, normals, n)
    k = None if k is None else positive_int(k, "k", minimum=3)
    method = choice(method, "method", METHODS)
    grid = positive_int(grid, "grid", minimum=0)
    for flag, name in ((network, "network"), (confidence, "confidence"), (refine, "refine"), (thin_walls, "thin_walls"),
                       (turn_normals, "turn_normals"), (implied_hints, "implied_hints")):
        if not isinstance(flag, (bool, np.bool_)):
            raise TypeError(f"{name} must be True or False, got {flag!r}")
    network, confidence, refine, thin_walls = bool(network), bool(confidence), bool(refine), bool(thin_walls)
    implied_hints = bool(implied_hints)
    turn_normals = bool(turn_normals)
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be a callable progress(stage, fraction) or None, got {progress!r}")
    max_points = None if max_points is None else positive_int(max_points, "max_points", minimum=0)
    if max_points is not None and 0 < max_points < MIN_DISTINCT_ROWS:
        raise ValueError(f"max_points must be 0 (never subsample) or at least {MIN_DISTINCT_ROWS} "
                         f"representatives, got {max_points}")
    patch_size = None if patch_size is None else positive_int(patch_size, "patch_size")
    min_patch_size = None if min_patch_size is None else positive_int(min_patch_size, "min_patch_size")
    softening = non_negative_float(softening, "softening")
    diffusion_passes = positive_int(diffusion_passes, "diffusion_passes", minimum=0)
    check_memory(n)
    ignored = {}
    if viewpoint is not None:  # work (a kNN over directions): only once the input is valid
        reason = hints.check_visibility(points, viewpoint)
        if reason is not None:
            warnings.warn(f"viewpoint ignored: {reason}", UserWarning, stacklevel=2)
            ignored["viewpoint"], viewpoint = reason, None
    options = dict(
        implied_hints=implied_hints, confidence=confidence, network=network, k=k, method=method, grid=grid,
        patch_size=patch_size, min_patch_size=min_patch_size, softening=softening, diffusion_passes=diffusion_passes,
        refine=refine, thin_walls=thin_walls, turn_normals=turn_normals, max_points=max_points,
        reference=reference, reference_distance=reference_distance,
    )
    rows = _Rows(points, normals, viewpoint, known)
    copies = distinct_rows(points, normals, known, viewpoint)
    if copies is not None and len(copies[0]) < MIN_DISTINCT_ROWS:
        # As for a cloud of fewer rows: copies add no geometry (500 copies of one point and one
        # other point are two points, whose normals no fit defines). Points that all coincide
        # are left to the core, which says so for the whole cloud.
        if not _all_coincide(points[copies[0]]):
            raise _core.DipoleRsError(f"at least {MIN_DISTINCT_ROWS} distinct points are needed, got "
                                      f"{len(copies[0])} (the other {n - len(copies[0])} rows copy them exactly)")
        copies = None
    if copies is not None:  # the distinct rows are oriented; each copy takes its row's result
        rows = rows.take(copies[0])
    result, referenced = _orient_pieces(rows, up, progress, _capture, options)
    if copies is not None:
        result.normals = result.normals[copies[1]]
        result.confidence = None if result.confidence is None else result.confidence[copies[1]]
        referenced = None if referenced is None else referenced[copies[1]]
    result.stats["points"] = n
    result.stats["duplicate_points"] = 0 if copies is None else n - len(copies[0])
    result.stats.setdefault("far_points", 0)
    if ignored:
        result.stats["ignored_hints"] = ignored
    result.hints = hints.describe(viewpoint, up, known, referenced)
    return result


def _all_coincide(points):
    """Whether the core takes (m, 3) `points` for one point (its relative precision)."""
    try:
        _core.knn(np.ascontiguousarray(points), 1)
    except _core.DipoleRsError:
        return True
    return False


#: Points that all lie within this share of their coordinates' magnitude of one line are
#: collinear: the core's precision (`_all_coincide`), below which detail is rounding noise.
COLLINEAR_PRECISION = 1e-12
#: `_all_collinear` looks at this many points (evenly spread) before it reads them all, in
#: chunks of `COLLINEAR_CHUNK` rows.
COLLINEAR_SAMPLE = 1024
COLLINEAR_CHUNK = 1 << 20
#: What `orient_detailed`'s refusal of a line advises (the CLI words it in its own terms).
LINE_ADVICE = "pass normals= to choose only their signs"


def _all_collinear(points, rows=None):
    """Whether (m, 3) distinct `points` (those of `rows`, an index array, where given) all lie
    on one line (within `COLLINEAR_PRECISION`) without all coinciding: no fit defines their
    normals. A sample off the line settles it without a pass over every point (or a search)."""
    count = len(points) if rows is None else len(rows)
    picks = np.linspace(0, count - 1, min(count, COLLINEAR_SAMPLE)).astype(np.int64)
    sample = points[picks if rows is None else rows[picks]]
    if not _on_line(sample, sample):
        return False
    points = points if rows is None else points[rows]
    return _on_line(points, sample) and not _all_coincide(points)


def _on_line(points, reference):
    """Whether every row of `points` lies on the line through `reference`'s mean along its
    principal axis, within `COLLINEAR_PRECISION` of the coordinates' magnitude (in chunks: no
    copy of a large cloud). False where `reference` coincides (it has no axis) and where the
    coordinates span past the float range (the core refuses those by name)."""
    with np.errstate(over="ignore", invalid="ignore"):
        lo, hi = points.min(axis=0), points.max(axis=0)
        # As the core measures coincidence: a width against the bounding box centre's
        # magnitude (or the extent, for a line through the origin).
        limit = COLLINEAR_PRECISION * max(float(np.abs(0.5 * lo + 0.5 * hi).max()), float((hi - lo).max()))
        centre = reference.mean(axis=0)
        centred = reference - centre
        extent = np.abs(centred).max()
        if not (np.isfinite(limit) and np.isfinite(extent) and extent > 0.0):
            return False
        axis = np.linalg.svd(centred / extent, full_matrices=False)[2][0]
        for start in range(0, len(points), COLLINEAR_CHUNK):
            chunk = points[start:start + COLLINEAR_CHUNK] - centre
            if not 2.0 * np.abs(chunk - np.outer(chunk @ axis, axis)).max() <= limit:  # the width off the line
                return False
    return True


@dataclass
class _Rows:
    """The per-point inputs of `orient_detailed`, validated: points, and normals, viewpoints
    (one per point, or one for all) and the known mask or None."""

    points: np.ndarray
    normals: np.ndarray | None
    viewpoint: np.ndarray | None
    known: np.ndarray | None

    def take(self, index):
        def part(values):
            return None if values is None else values[index]

        per_point = self.viewpoint is not None and np.ndim(self.viewpoint) == 2
        return _Rows(self.points[index], part(self.normals), part(self.viewpoint) if per_point else self.viewpoint,
                     part(self.known))


def _orient_pieces(rows, up, progress, capture, options):
    """`_orient_rows` for the points of `rows` near the bulk of the cloud, and for those far
    apart (`far_apart`) on their own: ``(Orientation, referenced)``."""
    far = far_apart(rows.points)
    near = None if far is None else np.flatnonzero(~far)
    if rows.normals is None:
        count = len(rows.points) if near is None else len(near)
        if count >= MIN_DISTINCT_ROWS and _all_collinear(rows.points, near):
            # (Far points on a line are junk, which the caller gives isolated normals.)
            apart = "" if far is None else f", apart from {len(rows.points) - count} far away"
            raise _core.DipoleRsError(f"the points lie on one line ({count} distinct{apart}): a line has no "
                                      f"surface normal ({LINE_ADVICE})")
    if far is None:
        return _orient_rows(rows, up, progress, capture, **options)
    far = np.flatnonzero(far)
    bulk, referenced = _orient_rows(rows.take(near), up, progress, capture, **options)
    apart = rows.take(far)
    implied = bulk.stats.get("implied_hint")
    if implied and apart.viewpoint is None and up is None:
        # The far points are of the same capture: the sensor the bulk implied saw them too.
        apart = _Rows(apart.points, apart.normals, np.asarray(implied["viewpoint"], dtype=np.float64)
                      if "viewpoint" in implied else None, apart.known)
        apart_up = np.asarray(implied["up"], dtype=np.float64) if "up" in implied else None
    else:
        apart_up = up
    start = time.perf_counter()
    rest = None
    if len(far) >= MIN_DISTINCT_ROWS:
        try:
            rest, rest_referenced = _orient_pieces(apart, apart_up, None, None, options)
            rest_normals, rest_confidence = rest.normals, rest.confidence
        except ValueError:  # junk that no fit holds (a DipoleRsError; a span past the float range)
            rest = None
    if rest is None:
        rest_normals, rest_confidence = _isolated_normals(apart, apart_up, rows.points[near].mean(axis=0))
        rest_referenced = None if referenced is None else np.zeros(len(far), dtype=bool)
        rest_confidence = rest_confidence if options["confidence"] else None
    normals = np.empty((len(rows.points), 3), dtype=np.float32)
    normals[near], normals[far] = bulk.normals, rest_normals
    confidence = None
    if bulk.confidence is not None:
        confidence = np.empty(len(rows.points), dtype=np.float32)
        confidence[near], confidence[far] = bulk.confidence, rest_confidence
    if referenced is not None:
        whole = np.zeros(len(rows.points), dtype=bool)
        whole[near], whole[far] = referenced, rest_referenced
        referenced = whole
    bulk.normals, bulk.confidence = normals, confidence
    bulk.stats["far_points"] = bulk.stats.get("far_points", 0) + len(far)
    bulk.timings["far points"] = time.perf_counter() - start
    return bulk, referenced


def _isolated_normals(rows, up, centre):
    """Normals of fewer than `MIN_DISTINCT_ROWS` far points, which no neighbourhood surrounds:
    facing the viewpoint or `up` where given, else away from `centre` (the bulk's mean); given
    normals keep their direction (and, where known, their sign). Confidence 0 (1 where known)."""
    points = rows.points
    if up is not None and rows.viewpoint is None:
        towards = np.broadcast_to(up, points.shape)
    else:
        # From `a` to `b` in units of the larger coordinate, so that junk near the float range
        # neither overflows nor vanishes.
        a, b = (points, rows.viewpoint) if rows.viewpoint is not None else (centre, points)
        a, b = np.broadcast_to(a, points.shape), np.broadcast_to(b, points.shape)
        unit = np.maximum(np.abs(a).max(axis=1), np.abs(b).max(axis=1))[:, None]
        unit = np.where(unit > 0, unit, 1.0)
        towards = b / unit - a / unit
    length = np.linalg.norm(towards, axis=1, keepdims=True)
    towards = np.where(length > 0, towards / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])
    confidence = np.zeros(len(points), dtype=np.float32)
    if rows.normals is None:
        return _unit_float32(towards), confidence
    given = hints.unit_rows(rows.normals)
    normals = np.where(np.einsum("ij,ij->i", given, towards)[:, None] < 0, -given, given)
    if rows.known is not None:
        normals[rows.known] = given[rows.known]
        confidence[rows.known] = 1.0
    return _unit_float32(normals), confidence


def _orient_rows(rows, up, progress, _capture, *, implied_hints, confidence, network, k, method, grid, patch_size,
                 min_patch_size, softening, diffusion_passes, refine, thin_walls, turn_normals, max_points, reference,
                 reference_distance):
    """`orient_detailed` on validated, distinct `rows`: ``(Orientation, referenced)``, the
    latter the (n,) bool mask of the points that the reference gave evidence about (None
    without a reference)."""
    points, normals, viewpoint, known = rows.points, rows.normals, rows.viewpoint, rows.known
    n = len(points)
    points = dequantised(points)  # the positions the stages see; the normals are the rows'
    max_points = auto_max_points(n) if max_points is None else max_points
    oriented_points = min(n, max_points) if max_points else n
    patch_size = auto_patch_size(oriented_points) if patch_size is None else patch_size
    min_patch_size = max(1, patch_size // 2) if min_patch_size is None else min_patch_size
    report = progress if progress is not None else (lambda stage, fraction: None)
    timings = {}
    clock = _Stages(report, timings)
    # k = 0 lets each Rust stage pick k (`auto_k`) on the kd-tree it builds anyway.
    k = AUTO_K if k is None else k
    large = bool(max_points) and n > max_points
    reference_vectors = None
    if normals is None and (reference is not None or large):
        with clock("normals"):
            normals, k = _core.estimate_normals_auto(points, k, method)
    elif k == AUTO_K and large:
        k = _auto_k(points)  # given normals: k for the representatives' patches, from all points
    if reference is not None:
        reference_vectors = _reference_vectors(points, normals, reference, reference_distance)
    options = dict(
        network=network, k=k, method=method, grid=grid, patch_size=patch_size, min_patch_size=min_patch_size,
        softening=softening, diffusion_passes=diffusion_passes, refine=refine, thin_walls=thin_walls,
        turn_normals=turn_normals, confidence=confidence, implied_hints=implied_hints,
    )
    # Hint evidence relative to any normals: `reference` holds evidence-signed unit vectors.
    def evidence(rows, subset=slice(None), trusted=None):
        known_mask = None if known is None else known[subset]
        known_rows = None if normals is None else normals[subset]
        if trusted is not None:  # (mask, oriented rows) of the subset: more signs to keep
            known_mask = trusted[0] if known_mask is None else known_mask | trusted[0]
            known_rows = trusted[1]  # they agree with every certain hint already
        return hints.prior(
            points[subset], rows, viewpoint=viewpoint if np.ndim(viewpoint) != 2 else viewpoint[subset], up=up,
            known=known_mask, known_normals=known_rows,
            reference=None if reference_vectors is None else np.einsum("ij,ij->i", hints.unit_rows(rows), reference_vectors[subset]),
        )

    # `_capture` (private, for `orient_tiled`): ``(points, normals, even)``, some of the same
    # capture at its full density where `points` is a random sample of it, and an even sample
    # of all its rays, for the scan and frame tests (`hints.scan_statistics`).
    if not large:
        out, conf, stats = _orient_all(points, normals, evidence=evidence, clock=clock, **options, sample=_capture)
    else:
        reps = _core.representatives(points, max_points)
        # Confidences always: the full-resolution pass needs them.
        rep_normals, rep_conf, stats = _orient_all(
            points[reps], normals[reps], evidence=lambda rows: evidence(rows, reps), clock=clock,
            **{**options, "confidence": True}, sample=(points, normals) if _capture is None else _capture,
        )
        with clock("transfer"):
            out, conf = _core.transfer_orientation(points, normals, reps, rep_normals, rep_conf.astype(np.float64))
            conf = conf.astype(np.float32)
            stats["oriented_points"] = len(reps)
            final = evidence(out)
            hints.enforce_certain(out, final)
            if final is not None:
                # The representatives' confidences already carry the hints' backing; only the
                # points a hint is certain about (now all agreeing with it) are certain.
                conf[np.abs(final) >= hints.CERTAIN] = 1.0
            # Freed before the next pass (which trusts the signs of `out`, not these normals):
            # three float64 copies of a 10M cloud at once were the peak.
            normals = final = None
        with clock("full resolution"):
            stats.update(_full_resolution(points, out, conf, reps, max_points, evidence, options))
            out = _unit_float32(out)
            conf = conf if confidence else None
    k = stats.pop("k")
    stats["points"] = n
    referenced = None if reference_vectors is None else np.linalg.norm(reference_vectors, axis=1) > 0
    return Orientation(
        normals=out if out.dtype == np.float32 else _unit_float32(out),
        confidence=np.ascontiguousarray(conf, dtype=np.float32) if confidence else None,
        k=int(k),
        hints={},
        stats=stats,
        timings=timings,
    ), referenced


class _Stages:
    """Times stages and reports their progress: ``with clock("stage"): ...``."""

    def __init__(self, report, timings):
        self.report, self.timings = report, timings

    @contextmanager
    def __call__(self, stage):
        self.report(stage, 0.0)
        start = time.perf_counter()
        yield
        self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - start
        self.report(stage, 1.0)


#: `k` that asks the Rust stages to choose it (`auto_k`) on the kd-tree they build anyway.
AUTO_K = 0

#: Below this enclosure (`PreparedCloud.probe_enclosure`: the mean |winding number| after the
#: greedy loop) a cloud counts as open: only then may its geometry imply a sensor hint
#: (`hints.implied`). Closed clouds sit near 1/2; a terrain tile encloses a little (0.13 on
#: autzen), RGB-D frames less (0.08-0.09).
OPEN_WINDING = 0.25

#: Below this winding number (the mean at the points after propagation; the median after the
#: stages) a cloud encloses too little to tell inside from outside: the propagation's own
#: threshold (``ENCLOSING_WINDING`` in rust/propagate.rs).
ENCLOSING_WINDING = 0.1

#: A world-coordinate frame (`hints.implied`'s specific frame test) may enclose a little more:
#: the probe measured 0.20-0.29 on simulated 240-640 pixel frames.
FRAME_WINDING = 0.35
#: Near-field reach of the probe's interactions when they cannot serve the propagation (the
#: propagation's default is 2).
PROBE_NEAR_FACTOR = 1.0
#: The probe's largest softening, in spacings (the default of `orient`'s ``softening``, at
#: which `OPEN_WINDING` and `FRAME_WINDING` were measured).
PROBE_SOFTENING = 1.0

#: A patch in which at least this share of the points has a certain hint is decided by the
#: hints: the network is not run on it (its points keep the hint's sign in propagation anyway,
#: the rest follow the network-free rule).
HINT_DECIDED_SHARE = 0.8


#: A height field (implied ``up``) in which at least this share of a sample of neighbourhoods
#: is two-sheet (`thin.two_sheet_share`) is a thin part seen from both sides (a plate, a sheet, a
#: comb: 3-94% on the bench's wall shapes), not a terrain (autzen 0.8%): only then do its
#: faces go through the thin-wall stage.
HEIGHT_FIELD_WALL_SHARE = 0.02


def _hint_decided(evidence, labels, patch_count):
    """(P,) bool: patches that `HINT_DECIDED_SHARE` of certain hint evidence decides, or None."""
    if evidence is None:
        return None
    certain = np.abs(evidence) >= hints.CERTAIN
    sizes = np.bincount(labels, minlength=patch_count)
    return np.bincount(labels, weights=certain, minlength=patch_count) >= HINT_DECIDED_SHARE * np.maximum(sizes, 1)


#: The field of the other patches backs a sign fully once it is this share of its median
#: magnitude over the cloud; weaker fields (far from everything, or cancelling) count less.
FIELD_STRENGTH_FULL = 0.5


def _confidence(field_cos, field_strength, neighbour_agreement, net_confidence):
    """Per-point confidence in [0, 1]: ``1/2 + 1/2 * min(field, neighbours) * network``.

    ``field`` is the cosine between the normal and the field of all other patches, scaled
    down where that field is weak; ``neighbours`` the mean dot product with the kNN
    neighbours' normals; ``network`` the ensemble's certainty (1/2 to 1; 1 without it). Chosen
    on the bench clouds (training and open meshes, thin shapes): each signal alone ranked the
    wrong points lower less well (rank AUC 0.89 field, 0.88 neighbours, 0.83 network).
    """
    field_agreement = field_cos * np.minimum(1.0, field_strength / FIELD_STRENGTH_FULL)
    agreement = np.minimum(field_agreement, neighbour_agreement)
    if net_confidence is not None:
        agreement = agreement * net_confidence
    return np.clip(0.5 + 0.5 * agreement, 0.0, 1.0)


#: Relations (`dipole_rs.stacks`, weighted) a point needs for their agreement to count in its
#: confidence (a few same-sheet neighbours, or one across and a couple on its sheet), and the
#: weight at which it counts fully.
RELATION_WEIGHT_MIN = 4.0
RELATION_WEIGHT_FULL = 24.0
#: Wall or stack evidence above this for a point's final sign raises its confidence to
#: ``1/2 + e/2`` whichever stage set the sign (the field of a thin wall's other face says the
#: opposite: the right faces of the bench's clean walls sat at 0.47, below most wrong points).
WALL_BACKING = 0.5


def _wall_evidence(side, agreement, relation_weight):
    """(n,) evidence in [-1, 1] for the final signs from the wall and stack stages: the
    agreement of the stack relations where a point has them (scaled by their weight up to
    `RELATION_WEIGHT_FULL`), else the side of the wall's mid-surface. In a stack the middle
    faces have a sheet on either side and the side rule misreads them (right points at
    -0.2 to -0.6 on noisy slabs), while their relations hold."""
    related = relation_weight >= RELATION_WEIGHT_MIN
    return np.where(related, agreement * np.minimum(1.0, relation_weight / RELATION_WEIGHT_FULL), side)


def _after_wall_stages(conf, flipped, side, agreement, relation_weight):
    """`conf` of the points the wall or stack stage flipped: the field measured the other sign
    (``1 - conf``), and the stage's own evidence backs this one (``1/2 + e/2``); the larger
    stands. (Only ``1 - conf`` put the right faces of thin walls, which the field had wrong,
    at the bottom: 0.10 mean confidence on the bench's walls, 97% of them right.)"""
    backing = 0.5 + 0.5 * np.clip(_wall_evidence(side, agreement, relation_weight), 0.0, 1.0)
    return np.where(flipped, np.maximum(1.0 - conf, backing), conf)


def _by_thin_walls(conf, side, agreement, relation_weight, noisy):
    """`conf` moved by the wall and stack evidence about the final signs (`_wall_evidence`):

    * lowered where it says the sign is wrong: a face the wall rule could not fix (three
      sheets, a gap it took for a wall) can still have a firm field behind it;
    * raised to ``1/2 + e/2`` where it backs the sign by more than `WALL_BACKING`;
    * on a `noisy` cloud, capped at ``1/2 + 1/2 |side| / 0.9`` where the side rule is the
      evidence (it speaks and no stack relations do): a point near a wall's mid-surface may
      have been sampled on either face (plates one spacing thick at 0.3% noise: about 5% of
      the points lie past the mid-surface). In a stack, the middle faces' side says nothing.

    On the bench's clouds (bench/confidence.py) these took the points at 0.9 and above from
    99.19% to 99.54% right and the share of the wrong points in the bottom 5% from 0.26 to 0.54
    (capping the stacks' points too: 0.50)."""
    evidence = _wall_evidence(side, agreement, relation_weight)
    conf = conf * (1.0 - np.clip(-evidence, 0.0, 1.0))
    conf = np.where(evidence > WALL_BACKING, np.maximum(conf, 0.5 + 0.5 * np.clip(evidence, 0.0, 1.0)), conf)
    if noisy:
        from .thin import SIDE_RELIABILITY

        near = np.minimum(1.0, np.abs(side) / SIDE_RELIABILITY)
        by_side = (side != 0) & (relation_weight < RELATION_WEIGHT_MIN)
        conf = np.where(by_side, np.minimum(conf, 0.5 + 0.5 * near), conf)
    return conf


def _with_hints(conf, evidence):
    """`conf` moved by the hint evidence about the final signs: towards 1 as far as the
    evidence backs a sign (1 where it is certain), down by up to half where it goes against it."""
    if evidence is None:
        return conf
    backing = np.clip(evidence, 0.0, 1.0)
    against = np.clip(-evidence, 0.0, 1.0)
    conf = conf + (1.0 - conf) * backing
    return np.where(backing >= hints.CERTAIN, 1.0, conf * (1.0 - 0.5 * against))


#: A cloud whose sampled two-sheet share (`thin.two_sheet_share` of the jets) is at least this
#: is mostly thin walls: the network is not run (with the thin-wall stages on). On
#: bench/accuracy.py's clouds the share is 0-0.032 on the 10k mesh clouds (0-0.16 at 1k points),
#: 0.14-0.55 on the thin shapes and 0.03-0.96 on the wall set; where it was 0.1 or more the
#: network changed no cloud's outward share by more than 0.003 (fins two spacings apart: 0.9917
#: without it, 0.9888 with it; slabs: 0.9982 and 0.9987), and it cost 0.02-0.16 s a 10k cloud.
WALLED_SHARE = 0.1
#: Clouds of up to this many points (representatives) get the noisy wall rule's rows from
#: prepare's search when auto_k finds them noisy: at most about 50 MB of rows. The 1M-point
#: scaling run (200k representatives at k > 20, single surfaces that never use them) peaked at
#: 658 MiB with them for every size, 488 MiB without.
NOISY_SEARCH_MAX_POINTS = 50_000
#: `auto_k` above this (the jets' neighbourhoods look noisy) on a cloud whose own-sheet planes
#: hold at least `STACKED_SHARE` of `STACKED_NEIGHBOURS` neighbours within `STACKED_TIGHT_BAND`
#: (clean: exact sheets, not noise) means sheets stacked closer than a neighbourhood: the
#: own-sheet normals replace the jets. Measured (10k points; the share within the tight band):
#: clean walls of 1-1.5 spacings (bench walls) auto_k 31-57, share 0.38-0.59; the same at 0.3%
#: noise 0.17-0.20, noisy meshes 0.17-0.19 (0.3% and 0.6%), depth frames 0.45-0.52. Within
#: `STACKED_BAND` the shares overlapped (clean fins one spacing apart 0.41, noisy meshes up to
#: 0.41). The jets' own planes must also hold fewer neighbours than the sheets' within
#: `STACKED_BAND` (stacks: 0.46-0.92 of it; airborne scan lines, where auto_k is 37-60 and the
#: jets fit: 1.04-1.2 of it, though their tight shares pass).
STACKED_MIN_K = 20
STACKED_SHARE = 0.3
STACKED_NEIGHBOURS = 30
STACKED_TIGHT_BAND = 0.05
#: The sheet's half-width (in 4th-neighbour distances) for the jets' test, and for the fit of
#: the normals the test admits (walls 0.935 -> 0.942 against a fit at 0.2: fins 1.5 spacings
#: apart 0.63 -> 0.92).
STACKED_BAND = 0.2
STACKED_FIT_BAND = 0.25
#: A noisy cloud (the tight test fails, or the jets see noise at auto_k 20) is a stack when
#: own-sheet normals over `NOISY_STACK_NEIGHBOURS` neighbours (`NOISY_SHEET_PASSES` consistency
#: passes, `NOISY_SHEET_SMOOTHING` smoothing passes over each point's own sheet) give at least
#: `NOISY_STACK_ACROSS` of the points a face across a gap (`stacks.across_share`), and at least
#: `NOISY_STACK_GAIN` more of them than the jets do. Measured at 0.3-0.6% noise (10k points):
#: stacks 1-2 spacings apart 0.52-0.81 against the jets' 0.11-0.36; single walls and plates
#: 0.33-0.52, within 0.05 of the jets; noisy meshes 0.06-0.34, at most 0.03 above the jets.
#: Those normals are looked for only where the first own-sheet planes (30 neighbours, no
#: passes) give `NOISY_STACK_PROBE` of the points a face across (noisy walls and stacks at
#: 0.3% noise 0.07-0.60, fins 0.18; noisy meshes at most 0.056 over 4 draws of the bench's 10k
#: clouds). The probe only saves the look on clouds that are no stack: it was 0.08, and slabs
#: one spacing apart measure 0.079-0.096 (8 draws), so on one draw in eight they were not looked
#: at, read as a height field (implied up) and came out 0.50 outward instead of 0.95.
#: A noisy stack then gets the stack pass of a clean cloud (pieces that keep across pairs
#: apart, tree signs from the wall rule's side evidence, and turns): fins 1.5 spacings apart
#: 0.77 -> 0.97. Four consistency passes rather than two: fins one spacing apart, normals more
#: than 60 degrees off 22% -> 16% and 0.86 -> 0.90 outward (six: slabs one spacing apart
#: 0.96 -> 0.85).
NOISY_STACK_PROBE = 0.065
NOISY_STACK_NEIGHBOURS = 60
NOISY_SHEET_PASSES = 4
NOISY_SHEET_SMOOTHING = 2
#: Where those normals give fewer than `NOISY_STACK_SURE` of the points a face across, wide
#: ones (`stacks.wide_sheet_normals`) replace them if they give `NOISY_WIDE_MARGIN` more.
#: Measured (0.3% noise, two consistency passes): slabs one spacing apart 0.48 -> 0.68
#: (own-sheet normals more than 30 degrees off 22% -> 4%); fins one spacing apart 0.62 (kept:
#: wide planes mix their 16 sheets, 0.50); slabs 1.5 spacings apart 0.77 (kept). With four
#: passes a synthetic stack of four noisy sheets one spacing apart reaches 0.60 (12% off)
#: against the wide normals' 0.69 (none off): hence 0.7. The margin: trays 2 spacings thick
#: gain 0.06 from wide normals that mix their walls and bottom (22% off against 7%), the slabs
#: 0.10 and the synthetic stack 0.09.
NOISY_STACK_SURE = 0.7
NOISY_WIDE_MARGIN = 0.08
NOISY_STACK_ACROSS = 0.45
NOISY_STACK_GAIN = 0.15

#: Neighbours among which `refine.winding_slope` looks for other sheets (at most the cloud's k).
SLOPE_NEIGHBOURS = 20
#: ... and the opening angle of its tree: the bench's clouds came out the same at 0.8 as at 0.5
#: (to 0.0001 per set), at about two thirds of the time.
SLOPE_THETA = 0.8
#: Confidence is capped at ``1/2 + 1/2 * margin / SLOPE_SURE_MARGIN`` by the winding slope's
#: margin (`refine.winding_slope`: the winding number behind a point less the one ahead), and a
#: sign the slope set takes that value. On the bench's clouds (bench/confidence.py, pooled,
#: every point tested) 0.15 took the points at 0.9 and above from 99.54% to 99.58% right and the
#: share of the wrong points in the bottom 5% from 0.514 to 0.531, with 83% of the points at 0.9
#: and above instead of 84% (0.2: 99.60% and 0.535, with 81%). With the smooth points untested
#: (and uncapped): 99.67%, 0.549 and 83%.
SLOPE_SURE_MARGIN = 0.15
#: Confidence of a normal that `refine.winding_gradient` turned: ``1/2 + GRADIENT_CONFIDENCE_SPAN
#: * min(strength / GRADIENT_SURE_STRENGTH, 1)`` of the field's strength. On the bench's clouds
#: 71% of the turned normals were right where the strength was under 0.12, 88% at 0.12-0.18,
#: 92% at 0.18-0.23, 95% at 0.23-0.29, 98% above.
GRADIENT_SURE_STRENGTH = 0.3
GRADIENT_CONFIDENCE_SPAN = 0.39
#: A kept normal's confidence is capped at ``1/2 + 1/2 * (c - a) / (1 - a)`` of the cosine c
#: between it and the field, a = `refine.GRADIENT_AGREEMENT` (0.85): 1/2 where the field
#: barely left it as it is.

#: A wall stage that turned at least this share of the signs has the stack rounds check its
#: reading however few points have a face across (`stacks.MIN_ACROSS_SHARE`): a ground patch
#: quantised to 0.96 spacings at 0.4% noise read as a wall (24% of the points turned) and the
#: rounds turned them back (0.88 -> 1.00 up). The wall stage turns at most 4% of the 1k-point
#: mesh clouds (8 draws), where the rounds are kept off.
WALL_RECHECK_SHARE = 0.1
#: A nesting band that no winding number leaves: no nesting pass (on a piece of a cloud, whose
#: winding numbers say nothing about the whole).
NO_NESTING = (-1e300, 1e300)


def _orient_all(points, normals, *, evidence, clock, network, k, method, grid, patch_size, min_patch_size, softening, diffusion_passes, refine, thin_walls, turn_normals, confidence, implied_hints=True, nesting=True, sample=None):
    """Every stage on every point: (n, 3) float64 oriented normals, (n,) confidence or None,
    and the stage counts. ``nesting=False``: the points are a piece of a cloud (no nesting
    pass). `sample`: ``(points, normals)`` with the whole capture's density when `points` are
    its representatives (for `hints.implied`); None: the points are the whole cloud."""
    from .thin import DEFAULT_K as WALL_K, NOISY_WALL_K, two_sheet_share

    with clock("prepare"):
        # The thin walls and stacks need `WALL_K` neighbours (the wall rule) or
        # `STACKED_NEIGHBOURS` and the point itself: prepare's search finds them beside the
        # graph's k (one search instead of two where k is smaller). A noisy cloud (auto_k above
        # `STACKED_MIN_K`) gets the noisy wall rule's: with noisy sheets or walls the stages need
        # them (a third more search than at its k, against a second search of that width), on
        # clouds of up to `NOISY_SEARCH_MAX_POINTS` (on larger ones the rows would cost more
        # memory than the search time they save).
        cloud = _core.prepare(
            points, normals, k=k, method=method, grid=grid, min_patch_size=min_patch_size, patch_size=patch_size,
            search_k=max(WALL_K, STACKED_NEIGHBOURS + 1) if thin_walls else 0,
            noisy_k=STACKED_MIN_K,
            noisy_search_k=NOISY_WALL_K if thin_walls and len(points) <= NOISY_SEARCH_MAX_POINTS else 0,
        )
    # Prepare's wider rows, taken from the cloud (no copy) and kept as int64 once a stage needs them.
    spare = [cloud.take_searched()]
    sheets = noisy_stack = False
    found = []

    def stack_knn(width=STACKED_NEIGHBOURS):
        # The stacked-sheet steps share one neighbour search, made when the first needs it (as
        # wide as the widest asks for); prepare's rows or the cloud's graph serve where they are
        # wide enough.
        if len(points) <= width:
            return None
        if not found or found[0].shape[1] < width + 1:
            if cloud.k >= width + 1:
                found[:] = [np.ascontiguousarray(cloud.knn[:, :width + 1], dtype=np.int64)]
            elif spare[0] is not None and spare[0].shape[1] >= width + 1:
                found[:] = [np.ascontiguousarray(spare[0], dtype=np.int64)]
                spare[0] = None
            else:
                found[:] = [_core.knn(points, width + 1)]
        return np.ascontiguousarray(found[0][:, :width + 1])

    from .refine import _noise
    from .stacks import CLEAN_NOISE, NOISY_STACK_NOISE

    # The jets saw noise (a large auto_k, or noise in their planes at a small one) where a
    # clean cloud has sheets stacked closer than their neighbourhood (walls and gaps of 1-1.5
    # spacings) or a noisy one has sheets: then each point's own sheet gives its normal
    # (`stacks.sheet_normals`).
    if normals is None and thin_walls and len(points) > STACKED_NEIGHBOURS and (
            cloud.k > STACKED_MIN_K or _noise(points, cloud.normals, cloud.knn) >= CLEAN_NOISE):
        from .stacks import WIDE_NEIGHBOURS, across_share, sheet_normals, wide_sheet_normals

        with clock("sheet normals"):
            exact = False  # exact sheets (the tight test): a clean stack, or scan lines that the jets fit
            if cloud.k > STACKED_MIN_K:
                _, tight = sheet_normals(points, k=STACKED_NEIGHBOURS, band=STACKED_TIGHT_BAND, passes=0,
                                         neighbours=stack_knn(), refit=False)
                first, share, jet_share = sheet_normals(points, k=STACKED_NEIGHBOURS, band=STACKED_BAND, passes=0,
                                                        reference=cloud.normals, neighbours=stack_knn())
                exact = float(np.mean(tight)) >= STACKED_SHARE
                if exact:
                    # Scan lines also look noisy to the jets, but the jets' planes hold their points.
                    sheets = float(np.mean(jet_share)) < float(np.mean(share))
                    if sheets:
                        sheet, _ = sheet_normals(points, k=STACKED_NEIGHBOURS, band=STACKED_FIT_BAND,
                                                 neighbours=stack_knn())
            else:  # a noisy cloud at a small auto_k: walls and gaps of 2 spacings at 0.3% noise
                first, _ = sheet_normals(points, k=STACKED_NEIGHBOURS, band=STACKED_BAND, passes=0,
                                         neighbours=stack_knn())
            if not exact and len(points) > NOISY_STACK_NEIGHBOURS:
                # Noisy sheets: a wider neighbourhood finds each one's plane through the noise,
                # and the stack shows itself in the faces across gaps that those planes have
                # and the jets' have not. The first planes' faces across decide whether to look.
                if across_share(points, first, k=STACKED_NEIGHBOURS, neighbours=stack_knn()) >= NOISY_STACK_PROBE:
                    # Noisy sheets are likely noisy walls too: one search serves both (the
                    # noisy wall rule's neighbours are the wider).
                    stack_knn(max(NOISY_STACK_NEIGHBOURS, NOISY_WALL_K - 1))
                    sheet, _ = sheet_normals(points, k=NOISY_STACK_NEIGHBOURS, band=STACKED_FIT_BAND,
                                             passes=NOISY_SHEET_PASSES, neighbours=stack_knn(NOISY_STACK_NEIGHBOURS),
                                             smoothing=NOISY_SHEET_SMOOTHING)
                    stacked = across_share(points, sheet, k=STACKED_NEIGHBOURS, neighbours=stack_knn())
                    if stacked < NOISY_STACK_SURE and len(points) > WIDE_NEIGHBOURS:
                        # A flat stack as deep as the neighbourhood is wide: wider planes.
                        wide = wide_sheet_normals(points, neighbours=stack_knn(NOISY_STACK_NEIGHBOURS))
                        wide_share = across_share(points, wide, k=STACKED_NEIGHBOURS, neighbours=stack_knn())
                        if wide_share >= stacked + NOISY_WIDE_MARGIN:
                            sheet, stacked = wide, wide_share
                    noisy_stack = sheets = (stacked >= NOISY_STACK_ACROSS and stacked - across_share(
                        points, cloud.normals, k=STACKED_NEIGHBOURS, neighbours=stack_knn()) >= NOISY_STACK_GAIN)
            if sheets:
                cloud = cloud.with_normals(sheet, grid=grid, min_patch_size=min_patch_size, patch_size=patch_size)
    # The ensemble learned patches of jet normals on single surfaces: where own-sheet normals
    # replaced the jets (stacked sheets, a wall's two faces), its patches are outside what it
    # saw, and the stack and wall passes decide those signs. Measured on bench/accuracy.py's
    # walls / walls-noisy / thin-noisy sets, the network changed their mean outward share by at
    # most 0.0002 (0.9903 / 0.9648 / 0.9980 with it, 0.9903 / 0.9650 / 0.9980 without) and
    # cost 0.07-0.25 s a 10k cloud. The same holds where the jets stay but most of the cloud is
    # thin walls (`WALLED_SHARE` of a sample two-sheet): the wall stages decide their faces.
    network = network and not sheets and not (
        thin_walls and two_sheet_share(cloud.points, cloud.normals) >= WALLED_SHARE)
    # Each attribute read is a fresh copy: the ones several stages use are read once.
    unit_points, labels = cloud.points, cloud.labels
    with clock("coherence"):
        rule = cloud.coherent_patches()
    options = dict(softening=softening * cloud.spacing)
    implied = None
    prior = evidence(rule)
    if prior is None and implied_hints:
        # A cloud without hints may still carry its sensor in its geometry (a frame in camera
        # coordinates, a terrain seen from above, a room scanned from inside): then that is the hint. Probed on the
        # network-free patch signs, before the network, so that the network is not run on the
        # patches such a hint decides (on a terrain, nearly all); the probe's interactions
        # serve the propagation when the network is off.
        capture = (points, rule) if sample is None else sample  # the capture's own density and rays
        with clock("probe"):
            # First a scan in its scanner's coordinates seen from inside, open (a street) or
            # closed (a room, whose surfaces would otherwise face away from the scanner): its
            # tests do not need the probe.
            implied = hints.scanned_from_origin(points, rule, labels, cloud.areas, sample=capture)
            if implied is None:
                # With the network on, the probe's interactions cannot serve the propagation (other
                # normals and weights): then a smaller near field does, at half the cost (measured:
                # the same enclosure to 0.015 on the real and simulated captures and mesh clouds).
                near = {"near_factor": PROBE_NEAR_FACTOR} if network else {}
                # Its thresholds were measured at the default softening: a wider one lowers every
                # winding number (a closed sphere at 10 spacings probed as open, and the implied
                # hint it then got turned half of it inward), so the probe softens by at most that.
                probe_softening = min(options["softening"], PROBE_SOFTENING * cloud.spacing)
                enclosure = cloud.probe_enclosure(rule, None, **{**options, "softening": probe_softening}, **near)
                if enclosure <= FRAME_WINDING:
                    implied = hints.implied(points, rule, labels, cloud.areas, sample=capture,
                                            weak_tests=enclosure <= OPEN_WINDING)
        if implied is not None:
            evidence = functools.partial(hints.prior, points, **{implied[0]: implied[1]})
            prior = evidence(rule)
    coherent, net_conf = rule, None
    if network:
        from .network import coherent_patches

        with clock("network"):
            reference, planar = cloud.normals, cloud.planar
            # Evidence flips with the normal's sign: its magnitude on the rule's signs is the
            # magnitude on any others.
            coherent, net_conf = coherent_patches(
                unit_points, reference, labels, planar, rule=rule,
                decided=_hint_decided(prior, labels, len(planar)),
            )
        prior = evidence(coherent)  # the network may have flipped points of the rule's signs
    with clock("propagation"):
        if not nesting:
            options["nesting_band"] = NO_NESTING
        result = cloud.propagate(
            coherent, net_conf, prior, diffusion_passes=diffusion_passes, measure_agreement=confidence, **options
        )
    out = result["normals"]
    # The graph and the areas serve refine, the thin walls and the winding slope (each
    # attribute read is a copy).
    graph = cloud.knn if refine or thin_walls else None
    areas = cloud.areas if refine else None
    refined = None
    # Open clouds have no on-surface level to refine towards (refine would find that out
    # itself, after a winding-number pass over every point).
    if refine and abs(result["mean_winding"]) > OPEN_WINDING:
        from .refine import STAGE_THETA, refine as refine_signs

        with clock("refine"):
            out, refined = refine_signs(
                unit_points, out, areas=areas, neighbours=graph,
                confidence=None if prior is None else np.abs(prior), protect=hints.CERTAIN, theta=STAGE_THETA,
            )
            out = out.astype(np.float64)
    side = None
    # Thin walls, where no hint decides their faces: not where the user gave one, nor on a
    # single view that its geometry shows (every face it holds faces the sensor), nor on a
    # height field that is one sheet (terrain) rather than a thin part seen from both sides.
    undecided = prior is None or ((thin_walls or refine) and implied is not None and implied[0] == "up"
                                  and two_sheet_share(unit_points, out) >= HEIGHT_FIELD_WALL_SHARE)
    if thin_walls and undecided:
        from .thin import DEFAULT_K, NOISY_WALL_K, NOISY_WALL_SHARE, wall_faces

        with clock("thin walls"):
            # The cloud's own graph serves where it has the neighbours the rule needs (noisy
            # clouds: auto_k picks 35-60).
            noisy_walls = _noise(unit_points, out, graph) >= CLEAN_NOISE
            # A search made for the stacks serves where it is wide enough for the rule (on noisy
            # walls, its wider rerun's); else the cloud's graph; else one search serves the rule
            # and the stacks.
            wide_enough = NOISY_WALL_K if noisy_walls else DEFAULT_K
            if found and found[0].shape[1] >= wide_enough:
                wall_graph = found[0]
            elif cloud.k >= DEFAULT_K:
                wall_graph = graph
            else:
                wall_graph = stack_knn(max(DEFAULT_K - 1, STACKED_NEIGHBOURS))
            out, wall_flips, side = wall_faces(unit_points, out, wall_graph, noisy=noisy_walls)
        from .stacks import stack_consistency

        with clock("stacks"):
            # Three or more sheets in a neighbourhood (slabs, fins) have no two-sheet
            # mid-surface for the wall rule: their faces alternate instead. A cloud with few
            # broken alternations skips it after the relations.
            stack_options = {}
            if noisy_stack:
                # Clean mode, the wall rule's side for the trees, and the noise capped (see
                # `stacks.NOISY_STACK_NOISE`).
                noise = min(_noise(unit_points, out, stack_knn()), NOISY_STACK_NOISE)
                stack_options = dict(clean=True, evidence=side, noise=noise)
            if np.mean(wall_flips) >= WALL_RECHECK_SHARE:
                stack_options["min_across"] = 0.0  # see WALL_RECHECK_SHARE
            out, stack_flips, agreement, relation_weight = stack_consistency(
                unit_points, out, k=STACKED_NEIGHBOURS, return_agreement=True, neighbours=stack_knn(), **stack_options)
        side = np.where(stack_flips, -side, side)  # relative to the final normals
        if noisy_walls and np.mean(side != 0) >= NOISY_WALL_SHARE:
            # Noisy walls: a point that the side rule puts on the other face takes that face's
            # sign, however near the mid-surface, where no stack relation speaks or where its
            # relations too say the sign is wrong (the growth and the regions leave such
            # points as propagation had them).
            weak = (side < 0) & ((relation_weight < RELATION_WEIGHT_MIN) | (agreement < 0))
            out = np.where(weak[:, None], -out, out)
            side = np.where(weak, -side, side)
            agreement = np.where(weak, -agreement, agreement)  # its partners keep their signs
            wall_flips = wall_flips ^ weak
    slope_flips = island_flips = turned = None
    if refine and undecided:
        # Last, the pointwise test against the winding number of the whole oriented cloud:
        # single points and narrow strips (the sides and edges of thin parts) that the stages
        # above left facing inward. Not where a hint decides (an open view's winding number
        # is the hint's business), as for the thin walls.
        from .refine import GRADIENT_AGREEMENT, ISLAND_NEIGHBOURS, winding_gradient, winding_islands, winding_slope

        with clock("winding slope"):
            out, slope_flips, slope_margin = winding_slope(
                unit_points, out, areas=areas, neighbours=graph[:, :SLOPE_NEIGHBOURS + 1],
                theta=SLOPE_THETA, return_margin=True)
        # Then the regions of a few points to a few dozen that the surface around them
        # contradicts, each against the winding number of the cloud without it.
        with clock("winding islands"):
            out, island_flips, island_margin = winding_islands(
                unit_points, out, areas=areas, theta=SLOPE_THETA, return_margin=True,
                neighbours=graph[:, :SLOPE_NEIGHBOURS + 1] if graph.shape[1] > ISLAND_NEIGHBOURS else None)
        # Then the normals that lie far off the winding number's slope (the sides of thin
        # parts, which their fits gave a face's normal) turn to follow it; not given normals
        # (only their signs are chosen) nor the representatives of a large cloud (only their
        # signs reach the other points).
        if turn_normals and normals is None:
            with clock("winding gradient"):
                out, turned, field_strength, field_cosine = winding_gradient(
                    unit_points, out, areas=areas, neighbours=graph[:, :SLOPE_NEIGHBOURS + 1], theta=SLOPE_THETA,
                    return_field=True)
    final_flip = False
    if undecided and (side is not None or slope_flips is not None) and abs(result["mean_winding"]) > ENCLOSING_WINDING:
        # The wall, stack and winding stages flip regions; none may turn a cloud that encloses
        # (as the propagation found it) inside out, whose global sign the winding number fixes:
        # +1/2 on the surface at most of its points with outward normals, -1/2 inside out
        # (`refine.surface_level`; the median: scattered points off the surface read 0 or 1).
        # Such points inside a closed surface (10-20% of spot's, cow's and fandisk's 10k
        # points, uniform in their boxes) had the stack pass flip the whole surface.
        from .refine import surface_level

        with clock("global sign"):
            level = surface_level(unit_points, out, areas=areas, neighbours=graph[:, :SLOPE_NEIGHBOURS + 1],
                                  theta=SLOPE_THETA)
        if level < -ENCLOSING_WINDING:
            out, final_flip = -out, True
    conf = None
    if confidence:
        with clock("confidence"):
            conf = _confidence(result["field_cos"], result["field_strength"], result["neighbour_agreement"], net_conf)
            if refined is not None:
                conf = np.where(refined, 1.0 - conf, conf)  # it measured the other sign
            if side is not None:
                conf = _after_wall_stages(conf, wall_flips ^ stack_flips, side, agreement, relation_weight)
            if prior is not None:
                conf = _with_hints(conf, prior * np.sign(np.einsum("ij,ij->i", out, coherent)))
            if side is not None:  # a guessed (implied) hint does not outweigh a wall's side
                conf = _by_thin_walls(conf, side, agreement, relation_weight, noisy_walls)
            if slope_flips is not None:
                # A sign that the winding number's slope barely backs is not sure; one that it
                # set has its margin alone to go by.
                by_slope = 0.5 + 0.5 * np.clip(slope_margin / SLOPE_SURE_MARGIN, 0.0, 1.0)
                conf = np.where(slope_flips, by_slope, np.minimum(conf, by_slope))
                # The islands likewise, by their mean margin.
                by_island = 0.5 + 0.5 * np.clip(island_margin / SLOPE_SURE_MARGIN, 0.0, 1.0)
                conf = np.where(island_flips, by_island, np.minimum(conf, by_island))
                # A turned normal has the field's strength to go by (below 0.9: even the
                # strongest fields' turns were right 98% of the time); a kept one that the
                # field backs only loosely is not sure.
                if turned is not None:
                    strength = np.nan_to_num(field_strength)
                    by_field = 0.5 + GRADIENT_CONFIDENCE_SPAN * np.clip(strength / GRADIENT_SURE_STRENGTH, 0.0, 1.0)
                    backed = 0.5 + 0.5 * np.clip((np.nan_to_num(field_cosine, nan=1.0) - GRADIENT_AGREEMENT)
                                                 / (1.0 - GRADIENT_AGREEMENT), 0.0, 1.0)
                    conf = np.where(turned, by_field, np.minimum(conf, backed))
    stats = {
        "k": int(cloud.k),
        "oriented_points": len(points),
        "patches": int(result["patches"]),
        "anchored_patches": int(result["anchored_patches"]),
        "diffusion_flips": int(result["diffusion_flips"]),
        "nesting_flips": int(result["nesting_flips"]),
        "global_flip": bool(result["global_flip"]),
        "mean_winding": float(result["mean_winding"]),
        "refine_flips": 0 if refined is None else int(refined.sum()),
        "wall_flips": 0 if side is None else int(wall_flips.sum()),
        "sheet_normals": bool(sheets),
        "noisy_stack": bool(noisy_stack),
        "network": bool(network),
        "stack_flips": 0 if side is None else int(stack_flips.sum()),
        "slope_flips": 0 if slope_flips is None else int(slope_flips.sum()),
        "island_flips": 0 if island_flips is None else int(island_flips.sum()),
        "gradient_turns": 0 if turned is None else int(turned.sum()),
        "final_flip": final_flip,
    }
    if implied is not None:
        stats["implied_hint"] = {implied[0]: [float(v) for v in implied[1]]}
    return out, conf, stats


#: After transfer from representatives, points less confident than this are oriented again at
#: full resolution (`_full_resolution`).
FULL_RESOLUTION_BELOW = 0.9
#: ... when the cloud has at least this many points per representative (with fewer, the
#: representatives already have nearly its detail).
FULL_RESOLUTION_MIN_RATIO = 4.0
#: Fewer points around them than this are left as they are (too few for patches).
FULL_RESOLUTION_MIN_POINTS = 200
#: Their context: the points in the cells (this many representative spacings wide) that hold
#: them and the cells around those.
FULL_RESOLUTION_CELL = 4.0


def _full_resolution(points, out, conf, reps, budget, evidence, options):
    """Orient the least confident points of a large cloud again, at full resolution, in place.

    The representatives' result is coarser than the cloud: where it is unsure (a part that
    nearly touches another, a thin piece a few representative spacings wide) the full cloud
    has the detail to decide. Those points and their surroundings (`FULL_RESOLUTION_CELL`) go
    through the pipeline again, with every confident point there trusted as a known sign, so
    the dipoles around the unsure points decide them; at most `budget` points (the least
    confident first), and only on clouds `FULL_RESOLUTION_MIN_RATIO` times denser than
    the representatives. `out` (n, 3) and `conf` (n,) are updated; returns stats.
    """
    low = conf < FULL_RESOLUTION_BELOW
    count = int(np.count_nonzero(low))
    if count == 0 or len(points) < FULL_RESOLUTION_MIN_RATIO * len(reps):
        return {"full_resolution_points": 0, "full_resolution_flips": 0}
    rep_points = points[reps]
    cell = FULL_RESOLUTION_CELL * max(_median_spacing(rep_points), np.finfo(float).tiny)
    lower, upper = points.min(axis=0), points.max(axis=0)
    while True:
        around = _dilated_cells(np.unique(_cell_keys(points[low], cell, lower)))
        region = _in_cells(points, cell, lower, around)
        if len(region) <= budget or count <= 1:
            break
        # Too many unsure points for the budget: the least confident half of them.
        count //= 2
        low = conf <= np.partition(conf, count - 1)[count - 1]
        low &= conf < FULL_RESOLUTION_BELOW
    if len(region) < FULL_RESOLUTION_MIN_POINTS:
        return {"full_resolution_points": 0, "full_resolution_flips": 0}
    sub_points, sub_low, sub_out = points[region], low[region], out[region]
    grid = _region_grid(rep_points, len(points), (lower, upper), sub_points, options["grid"], options["patch_size"])
    try:
        oriented, sub_conf, _ = _orient_all(
            sub_points, sub_out, evidence=lambda rows: evidence(rows, region, trusted=(~sub_low, sub_out)),
            clock=_Stages(lambda stage, fraction: None, {}),
            **{**options, "refine": False, "thin_walls": False, "turn_normals": False, "confidence": True, "grid": grid},
            nesting=False,
        )
    except _core.DipoleRsError as exc:
        # A piece the core cannot orient on its own (degenerate: a line of points): the
        # representatives' result stands there.
        return {"full_resolution_points": 0, "full_resolution_flips": 0, "full_resolution_skipped": str(exc)}
    changed = region[sub_low]
    flips = int(np.count_nonzero(np.einsum("ij,ij->i", oriented[sub_low], out[changed]) < 0))
    out[changed] = oriented[sub_low]
    conf[changed] = sub_conf[sub_low]
    return {"full_resolution_points": int(len(region)), "full_resolution_flips": flips}


def _region_grid(rep_points, n_points, bounds, sub_points, grid, patch_size):
    """The patch grid for a region (`sub_points`) of a cloud of `n_points` within `bounds`
    (lower, upper) that makes its cells as large (in the cloud's units) as those of the whole
    cloud at full resolution: `grid` of the whole, or the grid that gives about `patch_size`
    points a cell (occupied cells at a trial grid of 8, as the core's automatic grid counts
    them, from the representatives `rep_points`: they fill the same cells)."""
    lower, upper = bounds
    extent = float(np.max(upper - lower))
    if not extent > 0:
        return max(grid, 2)
    if grid == 0:
        trial = 8
        cells = np.clip(np.floor((rep_points - lower) / extent * trial), 0, trial - 1).astype(np.int64)
        occupied = len(np.unique(cells[:, 0] * trial * trial + cells[:, 1] * trial + cells[:, 2]))
        grid = trial * np.sqrt(max(n_points / max(patch_size, 1), 1.0) / max(occupied, 1))
    sub_extent = float(np.max(sub_points.max(axis=0) - sub_points.min(axis=0)))
    return int(np.clip(round(grid * sub_extent / extent), 2, 256))


def _cell_keys(points, cell, lower):
    """(n,) int64 key of the cubic cell of side `cell` (grid from `lower`) holding each point
    (21 bits an axis)."""
    ijk = np.floor((points - lower) / cell).astype(np.int64)
    np.clip(ijk, 0, (1 << 21) - 2, out=ijk)
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def _in_cells(points, cell, lower, cells, chunk=1_000_000):
    """Indices of the points that lie in the sorted `cells` (keys of `_cell_keys`), a chunk of
    points at a time (no key array of the whole cloud)."""
    found = []
    for start in range(0, len(points), chunk):
        keys = _cell_keys(points[start:start + chunk], cell, lower)
        at = np.minimum(np.searchsorted(cells, keys), len(cells) - 1)
        found.append(start + np.flatnonzero(cells[at] == keys))
    return np.concatenate(found) if found else np.zeros(0, dtype=np.int64)


def _dilated_cells(keys):
    """Sorted unique keys of the given cells and their 26 neighbours."""
    mask = (1 << 21) - 1
    ijk = np.stack([(keys >> 42) & mask, (keys >> 21) & mask, keys & mask], axis=1)
    steps = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])
    near = np.clip((ijk[:, None, :] + steps[None]).reshape(-1, 3), 0, mask)
    return np.unique((near[:, 0] << 42) | (near[:, 1] << 21) | near[:, 2])


def _median_spacing(points):
    """Median distance from a point to its nearest other point (0 for a single point)."""
    if len(points) < 2:
        return 0.0
    nearest = _core.knn(points, 2)[:, 1]
    return float(np.median(np.linalg.norm(points[nearest] - points, axis=1)))


#: Reference points count for a point up to this many spacings away (the larger of the two
#: clouds' median spacings), fading linearly to nothing there.
REFERENCE_REACH = 4.0
#: Nearest reference points that vote.
REFERENCE_VOTERS = 8


def transfer_orientation(points, normals, reference_points, reference_normals, *, max_distance=None, return_confidence=False, **options):
    """Orient a cloud consistently with an oriented reference cloud (an earlier or a denser scan).

    Where the reference covers the cloud, each point takes the sign its nearest reference
    normals agree on (a distance-weighted vote; certain where they agree fully and are close),
    and those points anchor the dipole propagation, which orients the parts the reference does
    not cover.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud to orient.
    normals : (n, 3) array_like of float or None
        Its unoriented normals; None estimates them (as `orient` does).
    reference_points : (m, 3) array_like of float
        The reference cloud, in the same coordinates.
    reference_normals : (m, 3) array_like of float
        Its oriented normals.
    max_distance : float, optional
        Reference points farther than this from a point do not vote (default: 4 point
        spacings, the larger of the two clouds' median nearest-neighbour distances).
    return_confidence : bool, optional
        Also return per-point confidences, as `orient`.
    **options
        Any option of `orient_detailed` (`network`, `k`, `method`, `max_points`, ...).

    Returns
    -------
    normals : (n, 3) float32
        Unit normals in input order.
    confidence : (n,) float32
        Only with ``return_confidence=True``.

    Examples
    --------
    >>> import numpy as np, dipole_rs
    >>> rng = np.random.default_rng(0)
    >>> sphere = rng.normal(size=(3000, 3)); sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    >>> inward = -sphere                           # a reference oriented inward, on purpose
    >>> scan = rng.normal(size=(2000, 3)); scan /= np.linalg.norm(scan, axis=1, keepdims=True)
    >>> normals = dipole_rs.transfer_orientation(scan, None, sphere, inward, network=False)
    >>> bool(np.mean(np.einsum("ij,ij->i", normals, scan) < 0) > 0.99)   # follows the reference
    True
    """
    result = orient_detailed(
        points, normals, reference=(reference_points, reference_normals), reference_distance=max_distance,
        confidence=bool(return_confidence), **options,
    )
    return (result.normals, result.confidence) if return_confidence else result.normals


def _reference_vectors(points, normals, reference, max_distance):
    """Per-point evidence from an oriented reference, as evidence-scaled unit `normals` rows."""
    from ._interop import as_points_and_normals

    if isinstance(reference, (tuple, list)) and len(reference) == 2:
        reference_points, reference_normals = reference
    else:
        reference_points, reference_normals = reference, None
    reference_points, reference_normals = as_points_and_normals(reference_points, reference_normals)
    reference_points = as_rows(reference_points, "reference_points")
    if reference_normals is None:
        raise ValueError("reference_normals is required: the oriented normals of the reference cloud")
    reference_normals = as_rows(reference_normals, "reference_normals")
    if len(reference_normals) != len(reference_points):
        raise ValueError(
            f"reference_normals has {len(reference_normals)} rows but reference_points has {len(reference_points)}"
        )
    if len(reference_points) == 0:
        raise ValueError("reference_points is empty")
    lengths = np.linalg.norm(reference_normals, axis=1)
    if np.any(lengths == 0):
        raise ValueError(f"reference_normals row {int(np.argmin(lengths))} has zero length")
    if max_distance is None:
        max_distance = REFERENCE_REACH * max(_median_spacing(points), _median_spacing(reference_points))
        if not max_distance > 0:
            max_distance = 1.0
    else:
        max_distance = non_negative_float(max_distance, "max_distance")
        if max_distance == 0:
            raise ValueError("max_distance must be > 0")
    unit = hints.unit_rows(normals)
    evidence = _core.reference_evidence(
        points, unit, reference_points, hints.unit_rows(reference_normals), k=REFERENCE_VOTERS, max_distance=max_distance
    )
    return evidence[:, None] * unit


#: Representatives of large clouds: a fifth of the points, within these bounds.
MAX_POINTS_RANGE = (100_000, 200_000)


#: `auto_patch_size`: patches of clouds under `SPARSE_POINTS` points, and of the others.
PATCH_SIZES = (20, 30)
SPARSE_POINTS = 10_000


def auto_patch_size(n_points):
    """Mean patch population `orient` aims for on a cloud of ``n_points`` oriented points: 30,
    or 20 below 10 000 points, where 30-point patches reach across the few points of thin
    parts (bench/accuracy.py clouds, clean, two seeds: at 1000 points 98.35% -> 98.52% mean
    outward, 2500 99.09% -> 99.13%, 5000 99.44% -> 99.47%; at 10 000 no difference).

    Parameters
    ----------
    n_points : int

    Returns
    -------
    int
    """
    sparse, dense = PATCH_SIZES
    return sparse if int(n_points) < SPARSE_POINTS else dense


def auto_max_points(n_points):
    """Representatives `orient` uses for a cloud of ``n_points`` points by default: a fifth of
    them, at least 100 000 and at most 200 000 (clouds up to 100 000 points are oriented in
    full).

    Parameters
    ----------
    n_points : int

    Returns
    -------
    int
    """
    low, high = MAX_POINTS_RANGE
    return int(np.clip(int(n_points) // 5, low, high))


def auto_k(points):
    """Neighbours for normal estimation that suit the cloud's noise.

    The noise is measured as the median distance of points from the plane of their 10 nearest
    neighbours, in point spacings; k grows with its square so that the noise stays about a
    tenth of a neighbourhood's radius: 20 up to about 0.27 spacings of noise, at most 60.
    Clouds under 2000 points start from n / 100 (at least 10) instead of 20: on a sparse
    cloud 20 neighbours reach across thin parts.

    Parameters
    ----------
    points : (n, 3) array_like of float

    Returns
    -------
    int
    """
    return _auto_k(as_rows(points, "points"))


def _auto_k(points):
    """`auto_k` of validated (n, 3) float64 points; 20 when there are too few to measure
    (orienting them then fails with a clear error)."""
    return int(_core.auto_k(points)) if len(points) >= 3 else 20


def estimate_normals(points, *, k=20, method="jet"):
    """Unoriented unit normals (the sign of each is arbitrary).

    Parameters
    ----------
    points : (n, 3) array_like of float
    k : int, optional
        Neighbours of each fit (>= 3; clamped to the number of points). Exact copies of a
        point count once (`artefacts.distinct_rows`) and all get its normal.
    method : {"jet", "pca"}, optional
        Degree-2 jet fitting in the local PCA frame (CGAL-style) or plain PCA.

    Returns
    -------
    (n, 3) float32

    Raises
    ------
    DipoleRsError
        All points coincide, or all lie on one line (no fit defines a normal).
    """
    points = as_rows(points, "points")
    k = positive_int(k, "k", minimum=3)
    method = choice(method, "method", METHODS)
    copies = distinct_rows(points)
    distinct = points if copies is None else points[copies[0]]
    if len(points) >= 2 and _all_collinear(distinct):  # two points too
        raise _core.DipoleRsError(f"the points lie on one line ({len(distinct)} distinct): a line has no surface normal")
    if copies is None or _all_coincide(distinct):  # one point: the core says so for every row
        return _unit_float32(_core.estimate_normals(points, k, method))
    return _unit_float32(_core.estimate_normals(distinct, k, method))[copies[1]]

"""Artefacts of raw captures that the stages must not see: exact copies of points, points far
from the rest of the cloud, coordinates quantised to a coarse grid.

Files hold points as their sensors and tools wrote them. A dense scan stored at a LAS scale of
1 cm repeats points and lays them on a grid; a LiDAR tile may carry junk records at its
origin. `dipole_rs.orient_detailed` orients each distinct row once (`distinct_rows`), the
points far from the bulk on their own (`far_apart`), and dithers coarsely quantised axes
within their cells for its stages (`dequantised`).
"""

from __future__ import annotations

import numpy as np

from . import _core

__all__ = ["distinct_rows", "far_apart", "coordinate_steps", "spacing_estimate", "dequantised",
           "MIN_DISTINCT_ROWS"]

#: Fewest distinct rows worth orienting apart from their copies (or from the rest, for far
#: points): below it the cloud goes through whole (and gets the core's error for too few or
#: coincident points, by its count).
MIN_DISTINCT_ROWS = 3


def distinct_rows(points, normals=None, known=None, viewpoint=None):
    """``(first, inverse)`` (int64) of the distinct rows of the inputs (a point with the same
    given normal, trust and per-point viewpoint, bit for bit), or None where every row is
    distinct. There may be fewer than `MIN_DISTINCT_ROWS` distinct rows: the caller decides
    what that means (`orient_detailed` cannot orient them).

    Exact copies of a point crowd its neighbourhoods without adding geometry: on a LiDAR tile
    quantised to 1 cm where 60% of the points are copies (laspy's ``plane.laz``), `auto_k`
    took 60 instead of 38 and the stacked-sheet test read the coincident points as sheets,
    turning 5% of the plane's normals more than 60 degrees (0.9% faced down); its 18k distinct
    points gave none that faced down. `dipole_rs.orient_detailed` orients ``points[first]``;
    row ``i`` takes the result of ``first[inverse[i]]``, so copies always agree.
    """
    columns = [points]
    if normals is not None:
        columns.append(normals)
    if known is not None:
        columns.append(np.asarray(known, dtype=np.float64)[:, None])
    if viewpoint is not None and np.ndim(viewpoint) == 2:
        columns.append(viewpoint)
    table = np.ascontiguousarray(np.hstack(columns) if len(columns) > 1 else points, dtype=np.float64)
    first, inverse = _core.distinct_rows(table)
    if len(first) == len(points):
        return None
    return first, inverse


#: `far_apart`: the box that holds all but this share of the points at each end of each axis
#: is the cloud's bulk ...
FAR_QUANTILE = 0.001
#: ... and points more than this many of its longest sides outside it are far apart.
FAR_MARGIN = 1.0
#: Rows of the even stride through a cloud whose quantiles give the bulk's box.
FAR_SAMPLE = 200_000


def far_apart(points):
    """(n,) bool mask of the points far from the bulk of the cloud, or None where there are none.

    The bulk is the box between the `FAR_QUANTILE` and ``1 - FAR_QUANTILE`` quantiles of each
    coordinate (over at most about `FAR_SAMPLE` rows, an even stride); a point more than
    `FAR_MARGIN` times the box's longest side outside it is far apart. Such points (junk
    records at the origin of a LiDAR tile, stray returns kilometres away) stretch the bounding
    box that the voxel patches, the representatives and the field's tree are laid out in: two
    points 10 or 20 tile widths from autzen's tile left it 279 patches instead of 1484 and
    facing down (3% of its ground up against 99.8%), and took 4-6 times as long.
    `dipole_rs.orient_detailed` orients the far points on their own.
    """
    if len(points) < 2:
        return None
    # The box from an even stride through a large cloud; every point is tested against it.
    sample = points[::max(1, len(points) // FAR_SAMPLE)]
    lo, hi = np.quantile(sample, [FAR_QUANTILE, 1.0 - FAR_QUANTILE], axis=0)
    with np.errstate(over="ignore", invalid="ignore"):  # spans past the largest float: the core names them
        side = float(np.max(hi - lo))
        if not (side > 0 and np.isfinite(side)):
            return None
        margin = FAR_MARGIN * side
        far = np.any((points < lo - margin) | (points > hi + margin), axis=1)
    return far if far.any() else None


#: `dequantised`: an axis is dithered where its grid step is at least this share of the
#: point spacing (see `dequantised`).
DITHER_SHARE = 0.4
#: Points of the sample the grid steps are looked for in (an even stride), and of the random
#: sample whose nearest-neighbour distances estimate the spacing.
STEP_SAMPLE = 20_000
SPACING_SAMPLE = 50_000
#: A step holds where every coordinate lies within this share of a step of the grid, and
#: where the sample has at most this many distinct values a point (levels shared by two points
#: on average).
STEP_TOLERANCE = 1e-3
STEP_SHARING = 0.5


def coordinate_steps(points):
    """(3,) float64: per axis, the step of the grid every coordinate lies on (a LAS file's
    scale, the last decimal of a text file), or 0 where the values lie on none (a constant
    axis, floats as sampled)."""
    steps = np.zeros(3)
    stride = max(1, len(points) // STEP_SAMPLE)
    for axis in range(3):
        sample = points[::stride, axis]
        values = np.unique(sample)
        # A grid that points share: on a line or a curve sampled at even steps each value is
        # one point's own, and no cell holds more than the point it was placed at.
        if len(values) < 3 or len(values) > STEP_SHARING * len(sample):
            continue
        step = float(np.min(np.diff(values)))
        with np.errstate(over="ignore", invalid="ignore"):
            levels = (points[:, axis] - values[0]) / step
            if step > 0 and np.all(np.abs(levels - np.round(levels)) <= STEP_TOLERANCE):
                steps[axis] = step
    return steps


def spacing_estimate(points):
    """The median nearest-neighbour distance: over a random sample of at most
    `SPACING_SAMPLE` points, scaled by ``sqrt(m / n)`` as a surface's spacing scales."""
    n = len(points)
    m = min(n, SPACING_SAMPLE)
    sample = points if m == n else points[np.sort(np.random.default_rng(0).choice(n, m, replace=False))]
    nearest = _core.knn(np.ascontiguousarray(sample), 2)[:, 1]
    with np.errstate(over="ignore", invalid="ignore"):  # spans past the largest float: no dither
        return float(np.median(np.linalg.norm(sample[nearest] - sample, axis=1))) * np.sqrt(m / n)


def dequantised(points):
    """`points`, or a copy with each coarsely quantised axis dithered: moved by up to half its
    grid step (`coordinate_steps`), uniformly, by a hash of the point's coordinates (the same
    point gets the same move, whatever its row), on the axes whose step is at least
    `DITHER_SHARE` of the spacing.

    A surface along an axis that is quantised that coarsely is a stack of terraces one step
    apart, which the thin-wall and stack stages read as sheets: a gently curved ground patch
    (18k points, 1.6 cm spacing, noise 0.13-0.5 spacings) quantised to 0.64 or 0.96 spacings
    came out 41-75% facing down without hints; dithered, none did. Below 0.5 spacings no
    quantisation turned any, and on curved mesh clouds (6 meshes, 10k points, steps of 0.5
    and 1 spacing) it changed the outward share by at most 0.5% either way, dithered or not.
    The true position is anywhere in its cell: the dither turns the terraces into the noise
    the quantisation was.
    """
    steps = coordinate_steps(points)
    if not np.any(steps > 0):
        return points
    coarse = steps >= DITHER_SHARE * spacing_estimate(points)
    if not np.any(coarse):
        return points
    bits = np.ascontiguousarray(points + 0.0).view(np.uint64)
    key = bits[:, 0] ^ np.left_shift(bits[:, 1], np.uint64(21)) ^ np.right_shift(bits[:, 1], np.uint64(43)) \
        ^ np.left_shift(bits[:, 2], np.uint64(42)) ^ np.right_shift(bits[:, 2], np.uint64(22))
    out = points.copy()
    for axis in np.flatnonzero(coarse):
        out[:, axis] += (_unit_hash(key + np.uint64(axis + 1)) - 0.5) * steps[axis]
    return out


def _unit_hash(keys):
    """Uniform floats in [0, 1) from uint64 keys (SplitMix64's finaliser)."""
    z = keys * np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(2**53)

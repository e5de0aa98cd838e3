"""Tiled orientation on Dask: clouds larger than one machine, oriented tile by tile.

The cloud is split into spatial tiles in xy (aerial and terrestrial captures spread in xy far
more than in z) of about `tile_size` points each, and every tile is oriented on a Dask worker
with `dipole_rs.orient_detailed`, together with a halo: the points of the other tiles within
`halo` of its box, so that its normals and signs near its border see the surface beyond it.
Every tile is also given, as its `reference`, the part near it of one global sample of the
cloud (about 95 000 points, oriented first in one piece as `orient` orients its representatives):
so all tiles start from one global orientation, and an open tile of a closed surface does not
imply a hint of its own (a tile of a box's top and bottom looks like a height field facing up).
The tiles' signs are then reconciled globally:

1. Halo agreement. Points near the border between two tiles are oriented by both; the sum of
   the dot products of the two tiles' normals there is a signed edge weight between them
   (positive: same sign). A maximum spanning tree of the tile graph fixes the relative signs,
   then single-tile flips that raise the total agreement are applied until none does.
2. One sign per connected group of tiles. Each tile summarises its oriented core in a few
   hundred aggregate dipoles (area-weighted normal sums over a coarse grid). A group that is
   closed (the winding number of its dipoles at their own positions averages beyond 1/4) is
   made to face outward; an open one that is the largest group keeps the sign most of its
   points had in their own tiles (so an implied hint such as terrain facing +z carries over);
   any other open group (a tile that touches nothing) takes the sign the dipole field of the
   groups already signed gives its dipoles, largest groups first. But where the cloud was
   oriented by a hint (a viewpoint or up given, or one the global sample implied), every group
   takes the sign of the global sample near its tiles (`_reference_agreement`): the sample was
   oriented by the hint in one piece, and outward would turn a room scanned from inside
   inside out.

Where every input file carries scan positions (E57 scan poses, a PCD VIEWPOINT), each point's
is its viewpoint (`file_viewpoints`): its rows travel as (x, y, z, viewpoint) through the
strips, the sample and the tiles.

The global sample is random, and a random sample of a scan keeps no lattice of rays, which the
test for a scan in its scanner's coordinates (`hints.scanned_from_origin`) needs: where the
origin lies inside the cloud's bounds, the sample's orientation also sees every point within
`CAPTURE_CONES` narrow cones from the origin (`_capture_cones`).

Each point keeps its own (core) tile's normal times that tile's sign. Sources are an (n, 3)
array, a list of point-cloud files or a directory of them; for files every worker reads the
points it needs itself (headers first, to plan), and the output is written file by file, so no
process ever holds the whole cloud. The default cluster is a `dask.distributed.LocalCluster`;
a scheduler address or a `Client` runs the same code on a real cluster (the files must then be
at the same paths on every worker).

Needs the ``dask`` extra: ``pip install "dipole-rs[dask]"``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._validate import as_rows, non_negative_float, positive_int, unit_interval

#: Core points per tile aimed for (a tile is split in xy at its median until it has at most
#: this many). 1.5M points orient in about 10 s and peak near 0.5 GB (bench/tiled.py).
DEFAULT_TILE_POINTS = 1_500_000
#: Default halo width in point spacings (bench/tiled.py measures agreement against it).
HALO_SPACINGS = 16
#: Halo-agreement records (per tile) that are enough for a reliable edge weight; more are
#: subsampled by a hash of the point id (the same points in every tile).
RIM_RECORDS = 20_000
#: Aggregate dipoles per tile: a grid of this many cells along each axis of the tile's box.
MOMENT_GRID = 6
#: |mean winding number| above which a group of tiles counts as closed (as `orient` does).
CLOSED_WINDING = 0.25
#: An isolated group takes the field's sign when sum(m . E) is beyond this share of sum |m| |E|.
FIELD_DECISIVE = 0.1
#: Points of the whole cloud oriented together first (as `orient` orients its representatives):
#: every tile takes them as its `reference`, so that open tiles of a closed surface do not each
#: imply a hint of their own (a side of a box is a height field) and all tiles start from one
#: global orientation; the halos then reconcile what the tiles still disagree on.
GLOBAL_SAMPLE = 95_000  # under orient's default max_points, so it is oriented in full
#: The reference points a tile gets: those within this many halos of its box.
REFERENCE_MARGIN = 2.0
#: A scan in its scanner's coordinates is told by its lattice of rays from the origin
#: (`hints.scan_statistics`), which the random global sample does not keep: where the origin
#: lies inside the cloud's bounds, the sample's orientation also gets, as the capture, every
#: point within a few narrow cones from the origin (each cone as wide as would hold
#: `CAPTURE_CONE_POINTS` of a full panorama of the cloud's points, at most `CAPTURE_CONE_MAX`
#: nearest its axis), around `CAPTURE_CONES` directions spread over the sphere; the random
#: sample itself is the even sample of rays its occlusion-edge test needs (in narrow cones at
#: full density that test sees a finer angular resolution, and fewer edges: a shuffled 2M-point
#: room scan measured 0.17% there, under the test's 0.2%, and 1.3% on the sample).
CAPTURE_CONES = 16
CAPTURE_CONE_POINTS = 8000
CAPTURE_CONE_MAX = 24_000
#: Points of the whole cloud (spread over the tiles by a hash of the id) whose final normals
#: the report's ``preview`` holds: a picture of a cloud larger than one machine (the CLI's
#: ``--preview`` with ``--out-dir``).
PREVIEW_POINTS = 60_000
#: Core points per tile whose agreement with the global sample near them is measured (what a
#: hinted cloud's groups of tiles are signed by).
REFERENCE_CHECKS = 20_000
#: Points sampled to measure the point spacing.
SPACING_SAMPLE = 50_000
#: Edges carried by fewer shared points are ignored (too little evidence).
MIN_SHARED = 10
#: Options of `orient_detailed` a tile may be given (the rest are per point or per cloud).
TILE_OPTIONS = ("viewpoint", "up", "network", "k", "method", "grid", "patch_size", "min_patch_size",
                "softening", "diffusion_passes", "refine", "thin_walls", "turn_normals", "max_points", "implied_hints")

_ID_BITS = 40  # a point's id: (part index << 40) | row in its part
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _dask():
    """``dask.distributed``, or an ImportError naming the extra."""
    try:
        import dask.distributed as distributed  # noqa: F401
    except ImportError as error:
        raise ImportError(
            'dipole_rs.distributed needs dask.distributed: pip install "dipole-rs[dask]"'
        ) from error
    return distributed


# --------------------------------------------------------------------------------------------
# Plan: parts (the input array or files), their tiles, halo boxes


@dataclass
class Part:
    """One input: the whole array (index 0) or one file."""

    index: int
    path: str | None
    count: int
    lo: np.ndarray  # (3,) bounds
    hi: np.ndarray
    tree: object = None  # xy median-split tree of the part's tiles; None: the part is one tile
    viewpoints: bool = False  # its rows are (x, y, z, viewpoint x, y, z): the file's scan positions


@dataclass
class Tile:
    """A tile: the points of one part inside a leaf box of that part's split tree."""

    index: int
    part: int
    leaf: int
    lo: np.ndarray  # (2,) xy box, clipped to the part's bounds
    hi: np.ndarray


@dataclass
class TiledProgress:
    """What `orient_tiled` reports to its `progress` callback after each finished task.

    Attributes
    ----------
    stage : str
        ``"orient"`` (a tile was oriented) or ``"write"`` (an output file was written).
    done, total : int
        Tiles (or files) finished and in all.
    points_done, points_total : int
        Core points of the finished tiles (or files) and of all.
    seconds : float
        Since the job started.
    points_per_second : float
        ``points_done`` over the seconds the stage has run.
    """

    stage: str
    done: int
    total: int
    points_done: int
    points_total: int
    seconds: float
    points_per_second: float

    def line(self):
        """One line for a log: ``orient 12/96 tiles, 18.3M points, 210k points/s, 87 s``."""
        unit = "files" if self.stage == "write" else "tiles"
        return (f"{self.stage} {self.done}/{self.total} {unit}, {self.points_done / 1e6:.1f}M of "
                f"{self.points_total / 1e6:.1f}M points, {self.points_per_second / 1e3:.0f}k points/s, "
                f"{self.seconds:.0f} s")


def _split_tree(xy, target):
    """Median splits of (m, 2) `xy` along the longer axis until leaves hold <= `target`
    points: a nested tuple ``(axis, threshold, left, right)`` or a leaf number (int)."""
    counter = [0]

    def build(idx, depth):
        if len(idx) <= target or depth > 40:
            counter[0] += 1
            return counter[0] - 1
        sub = xy[idx]
        extent = sub.max(axis=0) - sub.min(axis=0)
        axis = int(np.argmax(extent))
        threshold = float(np.median(sub[:, axis]))
        left = sub[:, axis] < threshold
        if left.all() or not left.any():  # all on one coordinate: cannot split further
            counter[0] += 1
            return counter[0] - 1
        return (axis, threshold, build(idx[left], depth + 1), build(idx[~left], depth + 1))

    return build(np.arange(len(xy)), 0), counter[0]


def _leaves(tree, xy):
    """(m,) int32 leaf of each row of `xy` in `tree` (0 everywhere for no tree)."""
    out = np.zeros(len(xy), dtype=np.int32)
    if tree is None or isinstance(tree, int):
        return out

    def walk(node, idx):
        if isinstance(node, int):
            out[idx] = node
            return
        axis, threshold, left, right = node
        go_left = xy[idx, axis] < threshold
        walk(left, idx[go_left])
        walk(right, idx[~go_left])

    walk(tree, np.arange(len(xy)))
    return out


def _leaf_boxes(tree, lo, hi):
    """{leaf: (lo (2,), hi (2,))} boxes of the tree's leaves inside the xy box lo..hi."""
    boxes = {}

    def walk(node, lo, hi):
        if isinstance(node, int):
            boxes[node] = (lo.copy(), hi.copy())
            return
        axis, threshold, left, right = node
        mid_hi, mid_lo = hi.copy(), lo.copy()
        mid_hi[axis] = threshold
        mid_lo[axis] = threshold
        walk(left, lo, mid_hi)
        walk(right, mid_lo, hi)

    walk(tree if tree is not None else 0, np.asarray(lo, float)[:2], np.asarray(hi, float)[:2])
    return boxes


def _tiles_of(parts):
    tiles = []
    for part in parts:
        for leaf, (lo, hi) in sorted(_leaf_boxes(part.tree, part.lo, part.hi).items()):
            tiles.append(Tile(len(tiles), part.index, leaf, lo, hi))
    return tiles


def _spacing(points):
    """Point spacing of a surface sample: the median nearest-neighbour distance of a random
    subset, scaled by sqrt(subset share) (on a surface, spacing goes as 1/sqrt(density))."""
    from . import _core

    n = len(points)
    if n < 3:
        return 0.0
    m = min(n, SPACING_SAMPLE)
    rows = np.sort(np.random.default_rng(0).choice(n, m, replace=False)) if m < n else np.arange(n)
    sub = np.ascontiguousarray(points[rows], dtype=np.float64)
    nearest = _core.knn(sub, 2)[:, 1]
    return float(np.median(np.linalg.norm(sub[nearest] - sub, axis=1)) * np.sqrt(m / n))


def _area_per_point(points, k=8):
    """Surface area a point stands for, ``pi r_k^2 / k`` (r_k: distance to the k-th nearest
    neighbour) on a random subset, times the subset share."""
    from . import _core

    n = len(points)
    if n <= k:
        return 0.0
    m = min(n, SPACING_SAMPLE)
    rows = np.sort(np.random.default_rng(0).choice(n, m, replace=False)) if m < n else np.arange(n)
    sub = np.ascontiguousarray(points[rows], dtype=np.float64)
    far = _core.knn(sub, k + 1)[:, -1]
    return float(np.pi * np.median(np.sum((sub[far] - sub) ** 2, axis=1)) / k * (m / n))


def _in_box(xy, lo, hi, pad):
    return ((xy[:, 0] >= lo[0] - pad) & (xy[:, 0] <= hi[0] + pad)
            & (xy[:, 1] >= lo[1] - pad) & (xy[:, 1] <= hi[1] + pad))


def _box_distance(xy, lo, hi):
    """Signed xy distance to the box boundary: > 0 outside, < 0 inside (minus the depth)."""
    outside = np.maximum(np.maximum(lo[0] - xy[:, 0], xy[:, 0] - hi[0]), np.maximum(lo[1] - xy[:, 1], xy[:, 1] - hi[1]))
    return outside


def _boxes_touch(lo_a, hi_a, lo_b, hi_b, pad):
    return bool(np.all(lo_a[:2] - pad <= hi_b[:2]) and np.all(lo_b[:2] - pad <= hi_a[:2]))


# --------------------------------------------------------------------------------------------
# Reading parts (on the workers)


def _is_las(path):
    with open(path, "rb") as f:
        return f.read(4) == b"LASF"


def _read_xyz(path, viewpoints=False):
    """(n, 3) float64 coordinates of a point-cloud file (LAS/LAZ: only x, y, z are kept); with
    `viewpoints`, (n, 6): each point's scan position after them (E57 scan poses, a PCD
    VIEWPOINT), where the file has them (else (n, 3) still)."""
    if _is_las(path):
        from .io.las import _laspy

        laspy = _laspy("reading LAS")
        with laspy.open(path) as reader:
            n = int(reader.header.point_count)
            out = np.empty((n, 3), dtype=np.float64)
            done = 0
            for chunk in reader.chunk_iterator(1_000_000):
                m = len(chunk)
                out[done:done + m, 0], out[done:done + m, 1], out[done:done + m, 2] = chunk.x, chunk.y, chunk.z
                done += m
        if done != n:
            from .io import PointCloudFormatError

            raise PointCloudFormatError(path, f"header declares {n} points but {done} could be read")
        return out
    from .io import read_point_cloud

    cloud = read_point_cloud(path)
    positions = _scan_positions(cloud) if viewpoints else None
    return cloud.points if positions is None else np.hstack([cloud.points, positions])


def _scan_positions(cloud):
    """Each point's scan position, (n, 3), where the file has one (E57 poses, a PCD
    VIEWPOINT; a broadcast view for one position), else None."""
    positions = cloud.viewpoints if cloud.viewpoints is not None else cloud.viewpoint
    if positions is None or len(cloud.points) == 0:
        return None
    return np.broadcast_to(np.asarray(positions, dtype=np.float64), cloud.points.shape)


def _scan_file(path):
    """(count, lo (3,), hi (3,), has scan positions) of a file: from the header for LAS/LAZ,
    else by reading it."""
    if _is_las(path):
        from .io.las import _laspy

        laspy = _laspy("reading LAS")
        try:
            with laspy.open(path) as reader:
                header = reader.header
                return int(header.point_count), np.array(header.mins, float), np.array(header.maxs, float), False
        except Exception as error:
            from .io import PointCloudFormatError

            raise PointCloudFormatError(path, f"unreadable LAS/LAZ header ({error})") from error
    from .io import read_point_cloud

    cloud = read_point_cloud(path)
    points = cloud.points
    if len(points) == 0:
        return 0, np.zeros(3), np.zeros(3), False
    return len(points), points.min(axis=0), points.max(axis=0), _scan_positions(cloud) is not None


def _split_file(path, target):
    """Split tree, leaf count and spacing of a file read in full."""
    points = _read_xyz(path)
    tree, count = _split_tree(points[:, :2], target)
    return tree, count, _spacing(points)


def _file_spacing(path):
    return _spacing(_read_xyz(path))


def _ids(part, rows):
    return (np.int64(part) << _ID_BITS) | rows.astype(np.int64)


def _strips(part, points, tiles, halo):
    """{tile index: (ids, xyz)}: this part's points in the halo of every tile near it."""
    xy = points[:, :2]
    leaves = _leaves(part.tree, xy)
    out = {}
    for tile in tiles:
        if not _boxes_touch(tile.lo, tile.hi, part.lo, part.hi, halo):
            continue
        mask = _in_box(xy, tile.lo, tile.hi, halo)
        if tile.part == part.index:
            mask &= leaves != tile.leaf
        rows = np.flatnonzero(mask)
        if len(rows):
            out[tile.index] = (_ids(part.index, rows), points[rows])
    return out


def _file_strips(part, tiles, halo, rate, scratch, cones=None):
    """This part's halo strips (see `_strips`) and its share (ids, xyz) of the global sample
    (with its points in the capture `cones`, when given: ``(ids, xyz, in_cones)``).
    With a `scratch` folder, the part's coordinates are also left there (raw float64) for its
    tiles, so that a compressed file is decoded once for the halos and once for the output
    rather than once more per tile."""
    points = _read_xyz(part.path, viewpoints=part.viewpoints)
    if len(points) != part.count:
        raise ValueError(f"{part.path} has {len(points)} points but its header says {part.count}")
    ids = _ids(part.index, np.arange(len(points)))
    rows = _id_sample(ids, rate)
    strips = _strips(part, points, tiles, halo)
    if scratch is not None:
        # On disk rather than in worker memory: all strips together grow with the cloud.
        np.save(_scratch_xyz(scratch, part), points)
        for tile_index, (strip_ids, strip_points) in list(strips.items()):
            path = os.path.join(scratch, f"strip-{part.index}-{tile_index}.npz")
            np.savez(path, ids=strip_ids, points=strip_points)
            strips[tile_index] = path
    sample = (ids[rows], points[rows]) if cones is None else (ids[rows], points[rows], _in_cones(points[:, :3], cones))
    return strips, sample


def _scratch_xyz(scratch, part):
    return os.path.join(scratch, f"part-{part.index}.npy")


def _capture_cones(lo, hi, n_points, sample_rate, options):
    """``(axes (CAPTURE_CONES, 3), cos_min)`` of the capture cones (see `CAPTURE_CONES`), or
    None where no scan test could use them: the sample is the whole cloud, the origin is
    outside its bounds, or a hint is given or none may be implied."""
    if sample_rate >= 1 or not options.get("implied_hints", True):
        return None
    if options.get("viewpoint") is not None or options.get("up") is not None:
        return None
    if np.any(np.asarray(lo) >= 0) or np.any(np.asarray(hi) <= 0):
        return None
    # A Fibonacci lattice: directions spread evenly over the sphere, the same every run.
    i = np.arange(CAPTURE_CONES) + 0.5
    z = 1 - 2 * i / CAPTURE_CONES
    azimuth = np.pi * (1 + 5**0.5) * i
    radius = np.sqrt(1 - z**2)
    axes = np.stack([radius * np.cos(azimuth), radius * np.sin(azimuth), z], axis=1)
    return axes, 1.0 - 2.0 * CAPTURE_CONE_POINTS / n_points


def _in_cones(points, cones, chunk=1_000_000):
    """The points within the capture cones: ``(points (m, 3), cone (m,), closeness (m,))``,
    each point in the cone whose axis is nearest (closeness: the cosine to it)."""
    axes, cos_min = cones
    kept = []
    for start in range(0, len(points), chunk):
        part = points[start:start + chunk]
        distance = np.linalg.norm(part, axis=1)
        closeness = (part @ axes.T) / np.where(distance > 0, distance, np.inf)[:, None]
        cone = np.argmax(closeness, axis=1)
        best = closeness[np.arange(len(part)), cone]
        rows = np.flatnonzero(best >= cos_min)
        kept.append((part[rows], cone[rows], best[rows]))
    return tuple(np.concatenate(column) for column in zip(*kept)) if kept else None


def _capture_of(pieces):
    """``(points, normals)`` of the capture cones' points from every part, each cone cut to
    the `CAPTURE_CONE_MAX` points nearest its axis (a narrower cone, still at full density),
    or None when too few for the scan test. The normals are jets over the capture alone
    (unoriented: the tests weigh the rays by their incidence)."""
    from . import _core

    pieces = [p for p in pieces if p is not None and len(p[0])]
    if not pieces:
        return None
    points, cone, closeness = (np.concatenate(column) for column in zip(*pieces))
    # Nearest the axis first, then by coordinates: the same capture whatever the parts' order.
    order = np.lexsort((points[:, 2], points[:, 1], points[:, 0], -closeness, cone))
    points, cone = points[order], cone[order]
    first = np.searchsorted(cone, cone, side="left")
    keep = (np.arange(len(cone)) - first) < CAPTURE_CONE_MAX
    points = np.ascontiguousarray(points[keep], dtype=np.float64)
    if len(points) < 100:
        return None
    try:
        normals, _ = _core.estimate_normals_auto(points, 0, "jet")
    except _core.DipoleRsError:  # (all coincide: no rays to test, not an error of the cloud)
        return None
    return points, normals


def _orient_sample(pieces, options):
    """Orient the global sample (about GLOBAL_SAMPLE points of the whole cloud) in one go:
    (points, normals, stats), the coarse reference every tile is made consistent with. Each
    piece is ``(ids, points)`` or ``(ids, points, cones)``, `cones` its points in the capture
    cones (`_in_cones`), which the hints' scan test sees as the capture."""
    from .pipeline import orient_detailed

    points = np.concatenate([p[1] for p in pieces])
    if len(points) < 3:
        return None
    if points.shape[1] == 6:  # each point's scan position after its coordinates
        options = {**options, "viewpoint": points[:, 3:]}
        points = np.ascontiguousarray(points[:, :3])
    capture = _capture_of([p[2] for p in pieces if len(p) > 2])
    # The sample itself, random, is the even sample of rays the occlusion-edge test needs.
    capture = None if capture is None else (*capture, points)
    result = orient_detailed(points, confidence=False, **options, _capture=capture)
    return points, result.normals, result.stats


# --------------------------------------------------------------------------------------------
# Orienting one tile (on a worker)


def _peak_rss_bytes():
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _id_sample(ids, rate):
    """Rows of `ids` kept at `rate` by a hash of the id (the same ids in every tile)."""
    if rate >= 1:
        return np.arange(len(ids))
    hashed = (ids.astype(np.uint64) * _GOLDEN) >> np.uint64(40)
    return np.flatnonzero(hashed < np.uint64(int(rate * 2**24)))


def _moments(points, normals, area):
    """Aggregate dipoles of an oriented cloud: per cell of a MOMENT_GRID^3 grid over its box,
    the centroid and the area-weighted normal sum. (c, 3) positions, (c, 3) moments."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    cells = np.clip(((points - lo) / np.maximum(hi - lo, 1e-12) * MOMENT_GRID).astype(np.int64), 0, MOMENT_GRID - 1)
    key = (cells[:, 0] * MOMENT_GRID + cells[:, 1]) * MOMENT_GRID + cells[:, 2]
    uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    centroids = np.stack([np.bincount(inverse, points[:, d]) for d in range(3)], axis=1) / counts[:, None]
    moments = np.stack([np.bincount(inverse, normals[:, d].astype(np.float64)) for d in range(3)], axis=1) * area
    return centroids, moments


def _reference_agreement(ids, points, normals, reference):
    """How far a tile's oriented normals agree with the global sample near it: the sum of
    `orient`'s reference evidence (positive: the same sign) over up to `REFERENCE_CHECKS` of
    its points (by a hash of the id). 0 without a reference."""
    if reference is None or len(points) == 0:
        return 0.0
    from .hints import unit_rows
    from .pipeline import _reference_vectors

    rows = _id_sample(ids, min(1.0, REFERENCE_CHECKS / len(points)))
    normals = unit_rows(normals[rows])
    evidence = np.einsum("ij,ij->i", _reference_vectors(points[rows], normals, reference, None), normals)
    return float(np.sum(evidence))


def _core_artefacts(points, n_core, viewpoints):
    """How many of a tile's first `n_core` rows of `points` (core, then halo) are exact copies of
    other core rows (with their per-point `viewpoints`, None where there are none) and how many
    lie far from the tile's bulk (`dipole_rs.artefacts`), as `orient_detailed` treats them: a
    copy has its original's coordinates, so both lie in the same tile's core."""
    from .artefacts import distinct_rows, far_apart

    core_viewpoints = None if viewpoints is None else viewpoints[:n_core]
    copies = distinct_rows(points[:n_core], None, None, core_viewpoints)
    far = far_apart(points)
    return {"duplicate_points": 0 if copies is None else n_core - len(copies[0]),
            "far_points": 0 if far is None else int(np.count_nonzero(far[:n_core]))}


def _orient_tile(tile, core_rows, core_points, halo_ids, halo_points, core_ids, halo, rate, options, confidence, sample,
                 preview_rate=0.0):
    """Orient one tile (core + halo), consistently with the oriented global `sample`.
    Returns (summary dict, payload dict); the summary's ``preview`` holds `preview_rate` of
    its core points (by a hash of the id), their normals, confidences and viewpoints (None
    where it has none)."""
    from . import orient_detailed

    start = time.perf_counter()
    tile_viewpoints = None
    if core_points.shape[1] == 6:  # each point's scan position after its coordinates
        halo_points = np.reshape(halo_points, (-1, 6))
        tile_viewpoints = np.concatenate([core_points[:, 3:], halo_points[:, 3:]])
        core_points, halo_points = core_points[:, :3], halo_points[:, :3]
    n_core = len(core_points)
    if n_core == 0:
        summary = {"tile": tile.index, "core": 0, "halo": len(halo_points), "records": None, "moments": None,
                   "stats": {}, "seconds": 0.0, "peak_rss": _peak_rss_bytes()}
        return summary, {"rows": core_rows, "normals": np.zeros((0, 3), np.float32), "confidence": None}
    points = np.concatenate([core_points, halo_points]) if len(halo_points) else core_points
    tile_options = dict(options)
    # A tile is one piece of a cloud: the 100 000 representatives the tiled bench was sized
    # for, not the larger count a whole large cloud gets (`auto_max_points`).
    tile_options.setdefault("max_points", 100_000)
    # The scan positions, unless the global sample's orientation ignored them (a viewpoint from
    # which much of the cloud is hidden: a tile alone cannot see what hides it).
    if tile_viewpoints is not None and _positions_ignored(sample) is None:
        tile_options["viewpoint"] = tile_viewpoints
    if sample is not None:
        near = _in_box(sample[0][:, :2], tile.lo, tile.hi, REFERENCE_MARGIN * halo)
        if np.count_nonzero(near) >= 3:
            tile_options["reference"] = (sample[0][near], sample[1][near])
    result = orient_detailed(points, confidence=confidence, **tile_options)
    normals = result.normals
    artefacts = _core_artefacts(points, n_core, tile_viewpoints)
    core_normals = normals[:n_core]
    # Halo-agreement records: core points within halo/2 of the box edge, and halo points within
    # halo/2 of the box (there both tiles have full neighbourhoods on both sides).
    core_near = np.flatnonzero(_box_distance(core_points[:, :2], tile.lo, tile.hi) >= -halo / 2)
    halo_near = np.flatnonzero(_box_distance(halo_points[:, :2], tile.lo, tile.hi) <= halo / 2) if len(halo_points) else np.zeros(0, np.int64)
    core_near = core_near[_id_sample(core_ids[core_near], rate)]
    halo_near = halo_near[_id_sample(halo_ids[halo_near], rate)]
    records = {
        "ids": np.concatenate([core_ids[core_near], halo_ids[halo_near]]),
        "normals": np.concatenate([core_normals[core_near], normals[n_core:][halo_near]]).astype(np.float32),
        "core": np.concatenate([np.ones(len(core_near), bool), np.zeros(len(halo_near), bool)]),
    }
    spacing = _spacing(core_points)
    centroids, moments = _moments(core_points, core_normals, _area_per_point(core_points))
    agreement = _reference_agreement(core_ids, core_points, core_normals, tile_options.get("reference"))
    shown = _id_sample(core_ids, preview_rate) if preview_rate > 0 else np.zeros(0, np.int64)
    preview = {"points": core_points[shown], "normals": np.asarray(core_normals[shown], np.float32),
               "confidence": None if result.confidence is None else result.confidence[:n_core][shown],
               "viewpoints": None if tile_viewpoints is None else tile_viewpoints[:n_core][shown]}
    summary = {
        "tile": tile.index, "core": n_core, "halo": len(halo_points), "records": records,
        "moments": (centroids, moments), "spacing": spacing, "k": result.k, "reference_agreement": agreement,
        "preview": preview,
        "stats": {**{key: value for key, value in result.stats.items()
                     if key in ("implied_hint", "mean_winding", "global_flip", "ignored_hints")}, **artefacts},
        "seconds": time.perf_counter() - start, "peak_rss": _peak_rss_bytes(),
    }
    payload = {"rows": core_rows, "normals": core_normals,
               "confidence": None if result.confidence is None else result.confidence[:n_core]}
    return summary, payload


def _orient_array_tile(tile, core_rows, core_points, halo_ids, halo_points, halo, rate, options, confidence, sample,
                       preview_rate=0.0):
    return _orient_tile(tile, core_rows, core_points, halo_ids, halo_points, _ids(0, core_rows), halo, rate,
                        options, confidence, sample, preview_rate=preview_rate)


def _orient_file_tile(tile, part, halo_pieces, halo, rate, options, confidence, sample, scratch, preview_rate=0.0):
    cached = None if scratch is None else _scratch_xyz(scratch, part)
    points = (np.load(cached) if cached is not None and os.path.exists(cached)
              else _read_xyz(part.path, viewpoints=part.viewpoints))
    if len(points) != part.count:
        raise ValueError(f"{part.path} changed while being oriented: {len(points)} points, {part.count} planned")
    rows = np.flatnonzero(_leaves(part.tree, points[:, :2]) == tile.leaf)
    core = points[rows]
    del points
    pieces = [_load_strip(piece) for piece in halo_pieces if piece is not None]
    halo_ids = np.concatenate([p[0] for p in pieces]) if pieces else np.zeros(0, np.int64)
    halo_points = np.concatenate([p[1] for p in pieces]) if pieces else np.zeros((0, core.shape[1]))
    summary, payload = _orient_tile(tile, rows, core, halo_ids, halo_points, _ids(part.index, rows), halo, rate,
                                    options, confidence, sample, preview_rate=preview_rate)
    if scratch is not None:
        # Spilled to the output folder until the file is written: a worker holds one tile at a time.
        path = os.path.join(scratch, f"tile-{tile.index}.npz")
        arrays = {"rows": payload["rows"], "normals": payload["normals"]}
        if payload["confidence"] is not None:
            arrays["confidence"] = payload["confidence"]
        np.savez(path, **arrays)
        payload = {"path": path}
    return summary, payload


def _load_strip(piece):
    if not isinstance(piece, str):
        return piece
    with np.load(piece) as f:
        return f["ids"], f["points"]


def _load_payload(payload):
    if "path" not in payload:
        return payload
    with np.load(payload["path"]) as f:
        return {"rows": f["rows"], "normals": f["normals"], "confidence": f["confidence"] if "confidence" in f else None}


def _pick(strips_and_sample, key):
    return strips_and_sample[0].get(key)


def _sample_of(strips_and_sample):
    return strips_and_sample[1]


# --------------------------------------------------------------------------------------------
# Reconciliation (on the client: a few hundred numbers per tile)


def _edges(summaries, n_tiles):
    """Symmetric (n_tiles, n_tiles) agreement sums and shared-point counts from the records."""
    ids, normals, core, tile = [], [], [], []
    for s in summaries:
        r = s["records"]
        if r is None or len(r["ids"]) == 0:
            continue
        ids.append(r["ids"])
        normals.append(r["normals"])
        core.append(r["core"])
        tile.append(np.full(len(r["ids"]), s["tile"], np.int64))
    weight = np.zeros((n_tiles, n_tiles))
    count = np.zeros((n_tiles, n_tiles))
    if not ids:
        return weight, count
    ids, normals, core, tile = map(np.concatenate, (ids, normals, core, tile))
    core_ids, core_rows = ids[core], np.flatnonzero(core)
    order = np.argsort(core_ids, kind="stable")
    core_ids, core_rows = core_ids[order], core_rows[order]
    halo_rows = np.flatnonzero(~core)
    if len(core_ids) == 0 or len(halo_rows) == 0:
        return weight, count
    at = np.clip(np.searchsorted(core_ids, ids[halo_rows]), 0, len(core_ids) - 1)
    found = core_ids[at] == ids[halo_rows]
    a = tile[core_rows[at[found]]]
    b = tile[halo_rows[found]]
    dots = np.einsum("ij,ij->i", normals[core_rows[at[found]]].astype(np.float64), normals[halo_rows[found]].astype(np.float64))
    np.add.at(weight, (a, b), dots)
    np.add.at(count, (a, b), 1)
    return weight + weight.T, count + count.T


def _solve_signs(weight, count):
    """Tile signs (+1/-1) maximising sum w_ij s_i s_j, and the connected groups.

    A maximum spanning tree (Kruskal on |w|) fixes the relative signs; then any tile whose
    flip raises the total agreement flips, until none does."""
    n = len(weight)
    usable = (count >= MIN_SHARED) & (np.abs(weight) > 0)
    np.fill_diagonal(usable, False)
    a, b = np.nonzero(np.triu(usable))
    order = np.argsort(-np.abs(weight[a, b]), kind="stable")
    parent = list(range(n))
    relative = np.ones(n)  # sign relative to the union-find parent

    def find(i):
        sign = 1.0
        while parent[i] != i:
            sign *= relative[i]
            i = parent[i]
        return i, sign

    for e in order:
        i, j = int(a[e]), int(b[e])
        (ri, si), (rj, sj) = find(i), find(j)
        if ri == rj:
            continue
        want = np.sign(weight[i, j])  # s_i s_j should be this
        parent[rj] = ri
        relative[rj] = want * si * sj
    signs = np.array([find(i)[1] for i in range(n)])
    roots = np.array([find(i)[0] for i in range(n)])
    w = np.where(usable, weight, 0.0)
    for _ in range(4 * n + 10):
        gain = signs * (w @ signs)
        worst = int(np.argmin(gain))
        if gain[worst] >= 0:
            break
        signs[worst] = -signs[worst]
    groups = [np.flatnonzero(roots == r) for r in np.unique(roots)]
    return signs, groups


def _positions_ignored(sample):
    """Why the global sample's orientation ignored its viewpoints (`orient`'s reason), or None."""
    return None if sample is None else sample[2].get("ignored_hints", {}).get("viewpoint")


def _hinted(options, sample, file_viewpoints=False):
    """Whether the cloud was oriented by a hint: a viewpoint or up given, the files' scan
    positions, or one that the global sample's geometry implied (`orient`'s ``implied_hint``)."""
    given = file_viewpoints or any(options.get(name) is not None for name in ("viewpoint", "up"))
    return given or (sample is not None and "implied_hint" in sample[2])


def _group_signs(summaries, signs, groups, hinted=False):
    """Flip whole groups: where the cloud was `hinted`, as the global sample near their tiles
    says; else closed ones outward, the largest open one as its tiles had it, any other open
    one as the field of the groups signed before it says. Returns the signs and per-group
    decisions."""
    from .field import dipole_field, winding_number

    by_tile = {s["tile"]: s for s in summaries}

    def dipoles(tiles):
        pos, mom, cell = [], [], []
        for t in tiles:
            s = by_tile.get(int(t))
            if s is None or s["moments"] is None:
                continue
            centroids, moments = s["moments"]
            pos.append(centroids)
            mom.append(moments * signs[t])
            cell.append(np.full(len(centroids), s["spacing"] * np.sqrt(s["core"] / max(len(centroids), 1))))
        if not pos:
            return None
        return np.concatenate(pos), np.concatenate(mom), np.concatenate(cell)

    sizes = [sum(by_tile[int(t)]["core"] for t in g if int(t) in by_tile) for g in groups]
    order = np.argsort(-np.asarray(sizes), kind="stable")
    decided = []
    decisions = []
    for rank, gi in enumerate(order):
        group = groups[gi]
        d = dipoles(group)
        if d is None:
            decisions.append({"tiles": group.tolist(), "rule": "empty"})
            continue
        pos, mom, cell = d
        strength = np.linalg.norm(mom, axis=1)
        unit = mom / np.where(strength > 0, strength, 1)[:, None]
        # Softened by the cell size: an aggregate dipole stands for a patch, not a point.
        winding = winding_number(pos, pos, unit, areas=strength, softening=float(np.median(cell)))
        mean_winding = float(np.sum(winding * strength) / max(np.sum(strength), 1e-300))
        rule, flip = None, False
        sample_agreement = sum(signs[t] * by_tile[int(t)].get("reference_agreement", 0.0) for t in group
                               if int(t) in by_tile)
        if hinted and sample_agreement != 0:
            # The global sample was oriented in one piece by the hint (with `orient`'s own
            # checks: a viewpoint that would see too little is ignored): the group takes its
            # sign. (Outward by the winding number would turn a room scanned from inside
            # inside out.)
            rule, flip = "sample", sample_agreement < 0
        elif abs(mean_winding) > CLOSED_WINDING:
            rule, flip = "closed", mean_winding < 0
        elif rank > 0 and decided:
            other = np.concatenate([x[0] for x in decided]), np.concatenate([x[1] for x in decided])
            other_strength = np.linalg.norm(other[1], axis=1)
            field_ = dipole_field(pos, other[0], other[1] / np.where(other_strength > 0, other_strength, 1)[:, None],
                                  other_strength, softening=float(np.median(cell)))
            agreement = float(np.sum(np.einsum("ij,ij->i", field_, mom)))
            scale = float(np.sum(np.linalg.norm(field_, axis=1) * strength))
            # Only a field that clearly backs one sign decides (cosine-like share beyond 0.1).
            if np.isfinite(agreement) and scale > 0 and abs(agreement) > FIELD_DECISIVE * scale:
                rule, flip = "field", agreement < 0
        if rule is None:
            # Open and first (or no field): the sign most of its points had in their own tile.
            own = sum(by_tile[int(t)]["core"] * signs[t] for t in group if int(t) in by_tile)
            rule, flip = "majority", own < 0
        if flip:
            signs[group] = -signs[group]
            mom = -mom
        decided.append((pos, mom))
        decisions.append({"tiles": group.tolist(), "rule": rule, "mean_winding": mean_winding, "flipped": bool(flip)})
    return signs, decisions


# --------------------------------------------------------------------------------------------
# Writing (on the workers)


def _write_file(part, out_path, payloads, signs, confidence_name, scratch=None, min_confidence=None):
    """Write one input's oriented file (`like=` the input); the points whose confidence is below
    `min_confidence` left out. Returns ``(points read, points written)``."""
    from .cli import write_oriented
    from .io import read_point_cloud

    cloud = read_point_cloud(part.path)
    n = len(cloud.points)
    normals = np.zeros((n, 3), np.float32)
    conf = np.zeros(n, np.float32) if confidence_name or min_confidence is not None else None
    filled = np.zeros(n, bool)
    for (tile_index, payload) in payloads:
        payload = _load_payload(payload)
        normals[payload["rows"]] = payload["normals"] * np.float32(signs[tile_index])
        filled[payload["rows"]] = True
        if conf is not None and payload["confidence"] is not None:
            conf[payload["rows"]] = payload["confidence"]
    if not filled.all():
        raise RuntimeError(f"{part.path}: {int((~filled).sum())} points were in no tile (the file changed?)")
    written = write_oriented(out_path, cloud, normals, confidence=conf, confidence_property=confidence_name,
                             keep=None if min_confidence is None else conf >= min_confidence,
                             stale=(confidence_name,) if confidence_name else ())
    if scratch is not None:  # this part's spilled tiles and coordinates are no longer needed
        for path in [p["path"] for _, p in payloads if "path" in p] + [_scratch_xyz(scratch, part)]:
            if os.path.exists(path):
                os.remove(path)
    return n, len(written.points)


# --------------------------------------------------------------------------------------------
# The job


def _local_cluster(n_tiles):
    distributed = _dask()
    cpus = os.cpu_count() or 1
    workers = max(1, min(cpus, n_tiles))
    total = _total_memory()
    memory_limit = int(0.9 * total / workers) if total else "auto"
    # One thread per worker and the Rust/onnxruntime pools sized to the cores each worker has:
    # tiles run side by side instead of fighting over the same cores.
    threads = str(max(1, cpus // workers))
    env = {"RAYON_NUM_THREADS": threads, "OMP_NUM_THREADS": threads}
    cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                       memory_limit=memory_limit, env=env,
                                       dashboard_address=":0")  # any free port: never a clash
    return cluster, distributed.Client(cluster)


def _total_memory():
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return None


def _files_of(source):
    """The list of files a file/directory source names (sorted for a directory)."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
            if not files:
                raise ValueError(f"directory {path} contains no files")
            return files
        if not path.exists():
            raise FileNotFoundError(f"no such file or directory: {path}")
        return [path]
    files = [Path(p) for p in source]
    if not files:
        raise ValueError("source is an empty list of files")
    for p in files:
        if not p.is_file():
            raise FileNotFoundError(f"no such file: {p}")
    if len({os.path.realpath(p) for p in files}) != len(files):
        raise ValueError("source names the same file more than once")
    return files


def _is_file_source(source):
    if isinstance(source, (str, os.PathLike)):
        return True
    if isinstance(source, (list, tuple)) and source and all(isinstance(p, (str, os.PathLike)) for p in source):
        return True
    if isinstance(source, (list, tuple)) and not source:
        raise ValueError("source is an empty list of files")
    return False


def orient_tiled(source, *, tile_size=None, halo=None, client=None, out_dir=None, progress=None,
                 confidence=False, return_report=False, file_viewpoints=True, min_confidence=None,
                 out_format=None, **orient_options):
    """Orient a cloud tile by tile on Dask workers, with globally consistent signs.

    Parameters
    ----------
    source : (n, 3) array_like of float, str, Path, or list of str/Path
        The cloud: an array, a list of point-cloud files (anything `dipole_rs.io.read_point_cloud`
        reads; LAS/LAZ are planned from their headers), or a directory whose files are the tiles.
    tile_size : int, optional
        Core points per tile aimed for (default 1 500 000): a file or array with more is split
        in xy at its median until each tile has at most this many. A file with fewer is one tile.
    halo : float, optional
        Width of the halo around each tile, in the points' units (default 16 point spacings,
        the spacing measured on a sample of the cloud, or of its median-sized file).
    client : dask.distributed.Client or str, optional
        Where to run: a client, or a scheduler address (``"tcp://host:8786"``). None starts a
        `LocalCluster` with one process per core (never more than tiles) and one thread each,
        the memory limit per worker 90% of the machine's memory over the workers, and closes it.
    out_dir : str or Path, optional
        File sources: write ``<out_dir>/<input name>`` per input file, in its format (`like=`
        the input: every attribute kept, normals replaced; confidence as the property
        ``orientation_confidence`` when asked). Files are written one at a time on the workers
        (atomically), and tile results are spilled to a hidden folder there until then (removed
        at the end): on a cluster it must be at the same path on every worker, as the inputs.
        Not allowed for an array source.
    progress : callable, optional
        ``progress(TiledProgress)`` after each tile is oriented and each file written.
    confidence : bool, optional
        Also compute each point's confidence in its sign (see `orient_detailed`).
    return_report : bool, optional
        Also return a report dict: tiles, halo, spacing, signs and the rule that set them,
        edges, worker peak RSS, seconds per phase, whether the files' scan positions were used,
        ``duplicate_points`` and ``far_points`` (as in `orient_detailed`'s stats, summed over
        the tiles' cores; far: from the rest of their tile), and ``preview``: about
        `PREVIEW_POINTS` of the points spread over the tiles, with their final normals
        (``points``, ``normals``, ``confidence``, ``viewpoints``).
    file_viewpoints : bool, optional
        File sources whose every file carries scan positions (E57 scan poses, a PCD VIEWPOINT):
        each point's is its viewpoint, as `dipole-rs-cli` uses them on one machine (a
        registered multi-station scan in world coordinates shows no sensor in its geometry).
        Default True; a given ``viewpoint`` overrules them; False ignores them.
    min_confidence : float in [0, 1], optional
        With `out_dir`: leave out of the written files the points whose confidence in their
        sign is below this (`dipole_rs.io.PointCloud.select`: LAS keeps its header, an organised
        PCD frame its size, the points left out becoming NaN pixels; E57 its scans and poses).
        The report's ``points_written`` counts those kept.
    out_format : str, optional
        With `out_dir`: write every output as this format (a key of `dipole_rs.io.FORMATS`:
        ``"e57"``, ``"laz"``, ``"ply"`` ...), named ``<input stem>.<its extension>``, instead of
        each input's own format (which a read-only input, PTX, cannot be written back as).
    **orient_options
        Passed to `orient_detailed` for every tile: ``viewpoint`` (one position), ``up``,
        ``network``, ``k``, ``method``, ``grid``, ``patch_size``, ``min_patch_size``,
        ``softening``, ``diffusion_passes``, ``max_points``.

    Returns
    -------
    normals : (n, 3) float32 or list of (n_i, 3) float32 or None
        Array source: the unit normals in input order. File source without `out_dir`: one array
        per file (gathered on this machine). With `out_dir`: None.
    confidence : (n,) float32 or list, optional
        Only with ``confidence=True`` and no `out_dir`.
    report : dict, optional
        Only with ``return_report=True``; always last.

    Raises
    ------
    ImportError
        dask.distributed is missing: ``pip install "dipole-rs[dask]"``.
    ValueError, TypeError
        Bad source, option or value (before any work starts on the workers).
    FileNotFoundError
        An input file does not exist.
    """
    _dask()
    start = time.perf_counter()
    unknown = sorted(set(orient_options) - set(TILE_OPTIONS))
    if unknown:
        raise TypeError(f"orient_tiled does not take {', '.join(unknown)} (per-tile options: {', '.join(TILE_OPTIONS)})")
    if "viewpoint" in orient_options and orient_options["viewpoint"] is not None and np.ndim(orient_options["viewpoint"]) != 1:
        raise ValueError("orient_tiled takes one viewpoint position (3,), not one per point")
    tile_size = DEFAULT_TILE_POINTS if tile_size is None else positive_int(tile_size, "tile_size", minimum=1000)
    if halo is not None:
        halo = non_negative_float(halo, "halo")
        if halo == 0:
            raise ValueError("halo must be > 0 (tiles need overlap to agree on signs)")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be a callable progress(TiledProgress) or None, got {progress!r}")
    if not isinstance(confidence, (bool, np.bool_)):
        raise TypeError(f"confidence must be True or False, got {confidence!r}")
    if not isinstance(file_viewpoints, (bool, np.bool_)):
        raise TypeError(f"file_viewpoints must be True or False, got {file_viewpoints!r}")
    if min_confidence is not None:
        min_confidence = unit_interval(min_confidence, "min_confidence")
        if out_dir is None:
            raise ValueError("min_confidence is for files written to out_dir; without it, pass "
                             "confidence=True and select the points yourself")
    out_format = _out_format(out_format)
    if out_format is not None and out_dir is None:
        raise ValueError("out_format is for files written to out_dir")
    files = None
    array = None
    if _is_file_source(source):
        files = _files_of(source)
        if out_dir is not None:
            out_dir = Path(out_dir)
            if not out_dir.is_dir():
                raise FileNotFoundError(f"output directory does not exist: {out_dir}")
            names = [output_name(p, out_format) for p in files]
            if len(set(names)) != len(names):
                raise ValueError("two input files have the same output name; their outputs would collide in out_dir")
            for p, name in zip(files, names):
                if os.path.realpath(out_dir / name) == os.path.realpath(p):
                    raise ValueError(f"out_dir {out_dir} holds the input {p.name}: the output would replace it")
            from .io import READ_ONLY_FORMATS, output_format

            read_only = [name for name in names if output_format(name) in READ_ONLY_FORMATS]
            if read_only:
                raise ValueError(f"out_dir writes each input in its format, and {read_only[0]} is "
                                 f"{output_format(read_only[0]).upper()}, which is read only (no field for "
                                 "normals): pass out_format (e.g. \"e57\", which keeps the scans)")
    else:
        if out_dir is not None:
            raise ValueError("out_dir is for file sources; an array source returns its normals")
        array = as_rows(source, "points")
        if len(array) < 3:
            raise ValueError(f"points has {len(array)} rows; at least 3 are needed")

    own_cluster = None
    distributed = _dask()
    if client is None:
        n_guess = len(array) if array is not None else len(files)
        own_cluster, client = _local_cluster(max(1, n_guess // tile_size + 1) if array is not None else len(files))
    elif isinstance(client, str):
        own_cluster, client = "address", distributed.Client(client)
    elif not isinstance(client, distributed.Client):
        raise TypeError(f"client must be a dask.distributed.Client, a scheduler address or None, got {type(client).__name__}")
    try:
        return _run(client, array, files, tile_size, halo, out_dir, progress, bool(confidence), return_report,
                    orient_options, start, bool(file_viewpoints), min_confidence, out_format)
    finally:
        if own_cluster is not None:
            client.close()
            if own_cluster != "address":
                own_cluster.close()


def _report_progress(progress, stage, done, total, points_done, points_total, start, stage_start):
    if progress is None:
        return
    now = time.perf_counter()
    progress(TiledProgress(stage, done, total, points_done, points_total, now - start,
                           points_done / max(now - stage_start, 1e-9)))


def _out_format(value):
    """`orient_tiled`'s ``out_format``: None, or a writable key of `dipole_rs.io.FORMATS`."""
    if value is None:
        return None
    from .io import FORMATS, READ_ONLY_FORMATS

    if not isinstance(value, str):
        raise TypeError(f"out_format must be a format name such as 'e57', got {value!r:.40}")
    name = value.lower().lstrip(".")
    writable = [f for f in FORMATS if f not in READ_ONLY_FORMATS]
    if name not in writable:
        raise ValueError(f"out_format must be one of {', '.join(writable)}; got {value!r}")
    return name


def output_name(path, out_format=None):
    """The file name `orient_tiled` writes for the input `path` in its out_dir: the same name,
    or ``<stem>.<out_format's extension>``."""
    from .io import FORMATS

    path = Path(path)
    return path.name if out_format is None else path.stem + FORMATS[out_format][0]


def _run(client, array, files, tile_size, halo, out_dir, progress, confidence, return_report, options, start,
         file_viewpoints, min_confidence=None, out_format=None):
    if out_dir is None:
        return _run_in(client, array, files, tile_size, halo, out_dir, progress, confidence, return_report,
                       options, start, None, file_viewpoints)
    import shutil
    import tempfile

    scratch = tempfile.mkdtemp(prefix=".dipole-rs-tiles-", dir=out_dir)
    try:
        return _run_in(client, array, files, tile_size, halo, out_dir, progress, confidence, return_report,
                       options, start, scratch, file_viewpoints, min_confidence, out_format)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _run_in(client, array, files, tile_size, halo, out_dir, progress, confidence, return_report, options, start,
            scratch, file_viewpoints, min_confidence=None, out_format=None):
    distributed = _dask()
    # The tiles compute confidences where they are returned, written or filtered by.
    tile_confidence = confidence or min_confidence is not None
    timings = {}
    phase = time.perf_counter()
    # --- plan
    if array is not None:
        lo, hi = array.min(axis=0), array.max(axis=0)
        tree, _ = _split_tree(array[:, :2], tile_size)
        parts = [Part(0, None, len(array), lo, hi, None if isinstance(tree, int) else tree)]
        spacing = _spacing(array)
    else:
        scans = client.gather(client.map(_scan_file, [str(p) for p in files], pure=False))
        parts = [Part(i, str(p), c, lo, hi) for i, (p, (c, lo, hi, _)) in enumerate(zip(files, scans))]
        empty = [p.path for p in parts if p.count == 0]
        if empty:
            raise ValueError(f"{empty[0]} contains no points")
        # The files' scan positions are every point's viewpoint where each file has them and no
        # viewpoint is given (a file without them would leave its points without one).
        use_positions = (file_viewpoints and options.get("viewpoint") is None
                         and all(has for (_, _, _, has) in scans))
        for part in parts:
            part.viewpoints = use_positions
        big = [p for p in parts if p.count > tile_size]
        spacings = []
        if big:
            splits = client.gather(client.map(_split_file, [p.path for p in big], [tile_size] * len(big), pure=False))
            for p, (tree, _, sp) in zip(big, splits):
                p.tree = None if isinstance(tree, int) else tree
                spacings.append(sp)
        else:
            median_part = sorted(parts, key=lambda p: p.count)[len(parts) // 2]
            spacings.append(client.submit(_file_spacing, median_part.path, pure=False).result())
        spacing = float(np.median(spacings))
    if halo is None:
        halo = HALO_SPACINGS * spacing
        if not halo > 0:
            raise ValueError("cannot measure the point spacing (all points coincide?); pass halo=")
    tiles = _tiles_of(parts)
    n_tiles = len(tiles)
    # Rim records per tile: a strip of width halo (halo/2 on each side of every edge).
    rim_share = max(1 - max(t.hi[0] - t.lo[0] - halo, 0) * max(t.hi[1] - t.lo[1] - halo, 0)
                    / max((t.hi[0] - t.lo[0]) * (t.hi[1] - t.lo[1]), 1e-300) for t in tiles)
    rate = min(1.0, RIM_RECORDS / max(rim_share * tile_size, 1.0))
    timings["plan"] = time.perf_counter() - phase
    phase = time.perf_counter()
    points_total = sum(p.count for p in parts)

    # --- orient the tiles
    sample_rate = min(1.0, GLOBAL_SAMPLE / max(points_total, 1))
    preview_rate = min(1.0, PREVIEW_POINTS / max(points_total, 1))
    positions = any(p.viewpoints for p in parts)
    cones = None if positions else _capture_cones(np.min([p.lo for p in parts], axis=0),
                                                  np.max([p.hi for p in parts], axis=0), points_total, sample_rate,
                                                  options)
    if array is not None:
        part = parts[0]
        leaves = _leaves(part.tree, array[:, :2])
        sample_rows = _id_sample(_ids(0, np.arange(len(array))), sample_rate)
        piece = (None, array[sample_rows]) + (() if cones is None else (_in_cones(array, cones),))
        sample = client.submit(_orient_sample, [piece], options, pure=False)

        def submit(tile):
            core_rows = np.flatnonzero(leaves == tile.leaf)
            halo_rows = np.flatnonzero(_in_box(array[:, :2], tile.lo, tile.hi, halo) & (leaves != tile.leaf))
            core_f, halo_f = client.scatter([array[core_rows], array[halo_rows]])
            return client.submit(_orient_array_tile, tile, core_rows, core_f, _ids(0, halo_rows), halo_f, halo, rate,
                                 options, tile_confidence, sample, preview_rate=preview_rate, pure=False)
    else:
        strip_futures = {p.index: client.submit(_file_strips, p, tiles, halo, sample_rate, scratch, cones, pure=False)
                         for p in parts}
        sample = client.submit(_orient_sample, [client.submit(_sample_of, f, pure=False) for f in strip_futures.values()],
                               options, pure=False)
        touching = {t.index: [p.index for p in parts if _boxes_touch(t.lo, t.hi, p.lo, p.hi, halo)] for t in tiles}

        def submit(tile):
            pieces = [client.submit(_pick, strip_futures[i], tile.index, pure=False) for i in touching[tile.index]]
            future = client.submit(_orient_file_tile, tile, parts[tile.part], pieces, halo, rate, options,
                                   tile_confidence, sample, scratch, preview_rate=preview_rate, pure=False)
            # A part's strips are released once its last tile is submitted.
            for i in touching[tile.index]:
                waiting[i] -= 1
                if waiting[i] == 0:
                    del strip_futures[i]
            return future

        waiting = {p.index: sum(p.index in touching[t.index] for t in tiles) for p in parts}
    summaries = [None] * n_tiles
    payloads = [None] * n_tiles
    points_done = 0
    # Tiles go out a few per worker at a time, and each result is fetched as soon as it is
    # done (so freed on its worker; files' normals are spilled under out_dir), so that a
    # worker holds a bounded number of tiles whatever the cloud's size.
    in_flight = max(1, 2 * len(client.scheduler_info().get("workers", {})))
    queue = iter(tiles)
    index_of = {}
    running = distributed.as_completed()
    for _ in range(min(in_flight, n_tiles)):
        first = next(queue)
        future = submit(first)
        index_of[future.key] = first.index
        running.add(future)
    for done, future in enumerate(running, 1):
        summary, payload = future.result()
        i = index_of.pop(future.key)
        summaries[i], payloads[i] = summary, payload
        future.release()
        following = next(queue, None)
        if following is not None:
            new = submit(following)
            index_of[new.key] = following.index
            running.add(new)
        points_done += summary["core"]
        _report_progress(progress, "orient", done, n_tiles, points_done, points_total, start, phase)
    timings["orient"] = time.perf_counter() - phase
    phase = time.perf_counter()

    # --- reconcile
    weight, count = _edges(summaries, n_tiles)
    signs, groups = _solve_signs(weight, count)
    ignored = _positions_ignored(sample.result()) if positions else None
    positions = positions and ignored is None
    signs, decisions = _group_signs(summaries, signs, groups, _hinted(options, sample.result(), positions))
    timings["reconcile"] = time.perf_counter() - phase
    phase = time.perf_counter()

    # --- output
    def assemble(n, tile_indices):
        normals = np.zeros((n, 3), np.float32)
        conf = np.zeros(n, np.float32) if confidence else None
        for t in tile_indices:
            payload = payloads[t]
            normals[payload["rows"]] = payload["normals"] * np.float32(signs[t])
            if conf is not None:
                conf[payload["rows"]] = payload["confidence"]
            payloads[t] = None
        return normals, conf

    if array is not None:
        normals, conf = assemble(len(array), range(n_tiles))
        result = [normals] + ([conf] if confidence else [])
    elif out_dir is not None:
        from .cli import CONFIDENCE_PROPERTY

        writes = []
        for part in parts:
            mine = [(t.index, payloads[t.index]) for t in tiles if t.part == part.index]
            writes.append(client.submit(_write_file, part, str(out_dir / output_name(part.path, out_format)), mine, signs,
                                        CONFIDENCE_PROPERTY if confidence else None, scratch, min_confidence,
                                        pure=False))
        written = kept = 0
        for done, future in enumerate(distributed.as_completed(writes), 1):
            read, wrote = future.result()
            written, kept = written + read, kept + wrote
            _report_progress(progress, "write", done, len(parts), written, points_total, start, phase)
        result = [None]
    else:
        per_file = [assemble(part.count, [t.index for t in tiles if t.part == part.index]) for part in parts]
        result = [[n for n, _ in per_file]] + ([[c for _, c in per_file]] if confidence else [])
    timings["output"] = time.perf_counter() - phase
    timings["total"] = time.perf_counter() - start
    if return_report:
        peaks = [s["peak_rss"] for s in summaries if s["peak_rss"] is not None]
        report = {
            "points": points_total, "tiles": n_tiles, "tile_size": tile_size, "halo": halo, "spacing": spacing,
            "core_points": [s["core"] for s in summaries], "halo_points": [s["halo"] for s in summaries],
            "tile_seconds": [s["seconds"] for s in summaries], "tile_stats": [s["stats"] for s in summaries],
            "duplicate_points": sum(s["stats"].get("duplicate_points", 0) for s in summaries),
            "far_points": sum(s["stats"].get("far_points", 0) for s in summaries),
            "signs": signs.astype(int).tolist(), "groups": decisions,
            "edges": int(np.count_nonzero(np.triu(count >= MIN_SHARED, 1))),
            "edge_agreement": _edge_agreement(weight, count, signs),
            "worker_peak_rss": max(peaks) if peaks else None, "timings": timings,
            "sample": None if sample.result() is None else {"points": len(sample.result()[0]), "stats": sample.result()[2]},
            "file_viewpoints": positions,
            "file_viewpoints_ignored": ignored,
            "preview": _preview_sample(summaries, signs),
            "points_per_second": points_total / max(timings["total"], 1e-9),
            "points_written": kept if out_dir is not None else None,
            "min_confidence": min_confidence,
        }
        result.append(report)
    return result[0] if len(result) == 1 else tuple(result)


def _preview_sample(summaries, signs):
    """The tiles' preview points with their final signs: ``{"points", "normals", "confidence",
    "viewpoints"}`` ((m, 3), (m, 3), (m,) or None, (m, 3) or None)."""
    pieces = [(s["preview"], signs[s["tile"]]) for s in summaries if s.get("preview") is not None]
    pieces = [(p, sign) for p, sign in pieces if len(p["points"])]
    if not pieces:
        return {"points": np.zeros((0, 3)), "normals": np.zeros((0, 3), np.float32), "confidence": None,
                "viewpoints": None}

    def column(name, signed=False):
        if any(p[name] is None for p, _ in pieces):
            return None
        return np.concatenate([p[name] * (np.float32(sign) if signed else 1) for p, sign in pieces])

    return {"points": column("points"), "normals": column("normals", signed=True), "confidence": column("confidence"),
            "viewpoints": column("viewpoints")}


def _edge_agreement(weight, count, signs):
    """Share of shared halo points whose two tiles agree in sign after reconciliation
    (weights are dot products, so this is the mean agreement mapped to [0, 1])."""
    iu = np.triu_indices(len(weight), 1)
    total = count[iu].sum()
    if total == 0:
        return None
    signed = (weight * np.outer(signs, signs))[iu].sum()
    return float(0.5 + 0.5 * signed / total)


# --------------------------------------------------------------------------------------------
# The CLI's tiled path: dipole-rs-cli tiles/*.laz --out-dir oriented/ [--dask [ADDRESS]]


def run_cli(args, progress, error):
    """``dipole-rs-cli INPUT... --out-dir DIR [--dask [ADDRESS]]``: `orient_tiled` on the inputs.

    Parameters
    ----------
    args : argparse.Namespace
        The CLI's arguments (``input`` is the list of inputs).
    progress : dipole_rs.cli.Progress
        Where the per-tile lines go (stderr).
    error : type
        The CLI's user-error exception (reported as one line, exit status 2).

    Returns
    -------
    int
        0 on success.
    """
    inputs = [Path(p) for p in args.input]
    address = args.dask
    if address not in (None, "local") and "://" not in address and Path(address).exists():
        # `--dask a.laz b.laz` read the first input as the address: it is an input.
        inputs.insert(0, Path(address))
        address = "local"
    if args.out_dir is None:
        raise error("several inputs and --dask need --out-dir (one oriented file per input is written there)")
    for flag, value in (("-o/--output", args.output), ("--mesh", args.mesh), ("--reference", args.reference)):
        if value is not None:
            raise error(f"{flag} is not available with --out-dir (tiled orientation)")
    if args.json is not None and not Path(args.json).parent.is_dir():
        raise error(f"--json directory does not exist: {Path(args.json).parent}")
    if args.normals == "keep":
        raise error("--normals keep is not available with --out-dir (tiled orientation)")
    if args.k is not None and args.k < 3:
        raise error(f"--k must be at least 3, got {args.k}")
    for p in inputs:
        if not p.exists():
            raise error(f"input file not found: {p}")
        if p.is_dir():
            raise error(f"input is a directory: {p}")
    out_dir = Path(args.out_dir)
    if not out_dir.is_dir():
        raise error(f"--out-dir does not exist: {out_dir}")
    from .cli import _check_confidence_output, _check_extras, _check_min_confidence, _check_writable_format

    _check_min_confidence(args, error)
    try:
        out_format = _out_format(args.out_format)
    except ValueError as exc:
        raise error(f"--out-format: {exc}") from None
    targets = [out_dir / output_name(p, out_format) for p in inputs]
    for target in targets:  # without --out-format, each input is written back in its format
        _check_writable_format(target, "--out-dir output", error, remedy="pass --out-format (e57 keeps the scans)")
    _check_confidence_output(args, targets)
    for p, target in zip(inputs, targets):  # --preview: a PNG, its folder there, matplotlib installed, no input or output
        _check_extras(args, p, target)
    options = {"network": not args.no_network, "refine": not args.no_refine, "thin_walls": not args.no_thin_walls,
               "turn_normals": not args.keep_directions, "method": args.normals}
    if args.k is not None:
        options["k"] = args.k
    said = []
    if args.viewpoint is not None:
        options["viewpoint"] = np.array(args.viewpoint, dtype=np.float64)
        said.append(f"viewpoint {tuple(args.viewpoint)} from --viewpoint")
    if args.up is not None:
        if not np.any(args.up):
            raise error("--up must not be the zero vector")
        options["up"] = np.array(args.up, dtype=np.float64)
        said.append(f"up {tuple(args.up)} from --up")
    elif not args.no_hints and all(_is_las(p) for p in inputs):
        options["up"] = np.array([0.0, 0.0, 1.0])
        said.append("up (0, 0, 1) for LAS/LAZ (aerial data is seen from above; --no-hints ignores it)")
    if args.no_hints:
        options["implied_hints"] = False
    if said:
        progress.message("hint: " + "; ".join(said))
    client = None if address in (None, "local") else address
    progress.message(f"tiled orientation of {len(inputs)} file(s) on "
                     f"{'a local Dask cluster' if client is None else client}")
    _, report = orient_tiled(inputs, client=client, out_dir=out_dir, confidence=bool(args.confidence),
                             progress=lambda info: progress.message(info.line()), return_report=True,
                             file_viewpoints=not args.no_hints, min_confidence=args.min_confidence,
                             out_format=out_format, **options)
    if report.get("file_viewpoints"):
        progress.message("hint: per-point viewpoints from the files' scan positions (--no-hints ignores them)")
    elif report.get("file_viewpoints_ignored"):
        progress.message(f"hint ignored: the files' scan positions: {report['file_viewpoints_ignored']}")
    left_out = "" if args.min_confidence is None else (
        f" of {report['points']} ({report['points'] - report['points_written']} below confidence "
        f"{args.min_confidence:g} left out)")
    from .cli import _report_artefacts

    _report_artefacts(progress, report)
    progress.message(f"wrote {len(inputs)} file(s), {report['points_written']} points{left_out}, {report['tiles']} tiles, to "
                     f"{out_dir} ({report['timings']['total']:.1f} s, {report['points_per_second'] / 1e3:.0f}k points/s)")
    preview = None
    if args.preview is not None:
        # The report's preview sample (about `PREVIEW_POINTS` of the cloud with their final
        # normals), seen as the single-machine CLI sees a cloud.
        from .cli import _write_preview

        shown = report["preview"]
        hints = {name: options[name] for name in ("viewpoint", "up") if options.get(name) is not None}
        if "viewpoint" not in hints and shown["viewpoints"] is not None:
            hints["viewpoint"] = shown["viewpoints"]
        hints.update((report.get("sample") or {}).get("stats", {}).get("implied_hint", {}))
        preview = _write_preview(Path(args.preview), shown["points"], shown["normals"], shown["confidence"], hints,
                                 progress, title=f"dipole-rs tiled orientation preview: a sample of the "
                                                 f"{report['points']:,} points")
    if args.json is not None:
        _write_cli_report(Path(args.json), inputs, out_dir, options, bool(args.confidence), report, preview,
                          min_confidence=args.min_confidence, out_format=out_format)
        progress.message(f"wrote a report to {args.json}")
    return 0


#: The `orient_tiled` report entries the CLI's --json repeats (the per-tile lists too).
CLI_REPORT = ("points", "tiles", "tile_size", "halo", "spacing", "edges", "edge_agreement", "signs", "groups",
              "duplicate_points", "far_points",
              "core_points", "halo_points", "tile_seconds", "worker_peak_rss", "timings", "points_per_second")


def _write_cli_report(path, inputs, out_dir, options, confidence, report, preview=None, min_confidence=None,
                      out_format=None):
    """The tiled CLI's --json report, written atomically: version, inputs, options, hints (given
    and implied by the global sample) and `orient_tiled`'s report."""
    import json

    from . import __version__
    from ._version import model_version
    from .cli import CONFIDENCE_PROPERTY
    from .io import _atomic_write

    def plain(value):
        return value.tolist() if isinstance(value, np.ndarray) else value

    sample = report.get("sample") or {}
    body = {
        "version": __version__,
        "model_version": model_version(),
        "inputs": [str(p) for p in inputs],
        "output": {"out_dir": str(out_dir), "confidence_property": CONFIDENCE_PROPERTY if confidence else None,
                   "min_confidence": min_confidence, "points": report.get("points_written"),
                   "out_format": out_format},
        "options": {name: plain(value) for name, value in options.items() if name not in ("viewpoint", "up")},
        "hints": {name: plain(options[name]) for name in ("viewpoint", "up") if options.get(name) is not None},
        "implied_hint": sample.get("stats", {}).get("implied_hint"),
        "file_viewpoints": bool(report.get("file_viewpoints")),
        "file_viewpoints_ignored": report.get("file_viewpoints_ignored"),
        "sample_points": sample.get("points"),
        "tiled": {name: report[name] for name in CLI_REPORT if name in report},
        **({} if preview is None else {"preview": preview}),
    }
    text = json.dumps(body, indent=2, default=float) + "\n"
    _atomic_write(path, lambda f: f.write(text.encode()))

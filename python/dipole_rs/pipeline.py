"""The orientation pipeline: Rust stages, with the patch network in between."""

from __future__ import annotations

import numpy as np

from . import _core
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
    out = np.asarray(normals, dtype=np.float32)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.ascontiguousarray(out / np.where(length > 0, length, 1), dtype=np.float32)


def orient(
    points,
    normals=None,
    *,
    network=True,
    k=None,
    method="jet",
    grid=0,
    patch_size=60,
    min_patch_size=30,
    softening=1.0,
    diffusion_passes=1,
    max_points=100_000,
    progress=None,
):
    """Consistent, outward-facing unit normals for an unoriented point cloud.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud, any real dtype (float32/float64/ints); converted to float64.
    normals : (n, 3) array_like of float, optional
        Unoriented normals to orient instead of estimating them (their sign is ignored).
    network : bool, optional
        Make patches coherent with the shipped network ensemble (the paper's method, default).
        The ensemble refines the network-free rule (minimum-spanning-tree propagation inside
        each patch): where it is at least 90% sure it decides, and its confidence weights the
        point's dipole. False uses the rule alone: about twice as fast,
        and it needs no model.
    k : int, optional
        Neighbours for normal estimation, patch connectivity and point areas (>= 3). None
        (default) picks it from the cloud's noise: 20 on clean and mildly noisy clouds, more
        (up to 60) when the noise is a large share of the point spacing (`auto_k`).
    method : {"jet", "pca"}, optional
        Normal estimator when `normals` is not given: degree-2 jets (default) or PCA.
    grid : int, optional
        Voxel cells along each axis of the unit cube; 0 (default) picks the grid that gives
        about `patch_size` points a cell.
    patch_size : int, optional
        Mean cell population the automatic grid aims for. The paper uses about 200 points a
        patch (100 at least); finer patches measured better here, with and without the
        network (bench/accuracy.py), so the default is 60.
    min_patch_size : int, optional
        Patches with fewer points are merged into a neighbour.
    softening : float, optional
        Dipole softening length in units of the mean point spacing (>= 0).
    diffusion_passes : int, optional
        Passes of the diffusion step after propagation (0 turns it off).
    max_points : int, optional
        Clouds larger than this are oriented through about `max_points` well-spread
        representatives: their orientation is computed in full, then every other point takes
        the orientation of its nearest representatives. 0 never subsamples.
    progress : callable, optional
        ``progress(stage: str, fraction: float)`` called as the stages advance.

    Returns
    -------
    (n, 3) float32
        Unit normals in input order. On a closed surface they point outward; on an open one,
        towards the side where the cloud's winding number is lower (the convex side).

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
        A cloud that cannot be oriented: fewer than 3 points, or all points coincide.
    """
    points = as_rows(points, "points")
    if normals is not None:
        normals = as_rows(normals, "normals")
        if len(normals) != len(points):
            raise ValueError(f"normals has {len(normals)} rows but points has {len(points)}")
    k = None if k is None else positive_int(k, "k", minimum=3)
    method = choice(method, "method", METHODS)
    grid = positive_int(grid, "grid", minimum=0)
    if not isinstance(network, (bool, np.bool_)):
        raise TypeError(f"network must be True or False, got {network!r}")
    network = bool(network)
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be a callable progress(stage, fraction) or None, got {progress!r}")
    patch_size = positive_int(patch_size, "patch_size")
    min_patch_size = positive_int(min_patch_size, "min_patch_size")
    softening = non_negative_float(softening, "softening")
    diffusion_passes = positive_int(diffusion_passes, "diffusion_passes", minimum=0)
    max_points = positive_int(max_points, "max_points", minimum=0)
    check_memory(len(points))
    report = progress if progress is not None else (lambda stage, fraction: None)
    if k is None:
        k = _auto_k(points)
    options = dict(
        network=network, k=k, method=method, grid=grid, patch_size=patch_size, min_patch_size=min_patch_size,
        softening=softening, diffusion_passes=diffusion_passes,
    )
    if not max_points or len(points) <= max_points:
        return _unit_float32(_orient_all(points, normals, report=report, **options))

    report("normals", 0.0)
    if normals is None:
        normals = _core.estimate_normals(points, k, method)
    report("normals", 1.0)
    reps = _core.representatives(points, max_points)
    oriented = _orient_all(points[reps], normals[reps], report=report, **options)
    report("transfer", 0.0)
    out = _core.transfer_orientation(points, normals, reps, oriented)
    report("transfer", 1.0)
    return _unit_float32(out)


def _orient_all(points, normals, *, network, k, method, grid, patch_size, min_patch_size, softening, diffusion_passes, report):
    """Every stage on every point: (n, 3) float64 oriented normals."""
    report("prepare", 0.0)
    prep = _core.prepare(
        points, normals, k=k, method=method, grid=grid, min_patch_size=min_patch_size, patch_size=patch_size
    )
    report("prepare", 1.0)
    report("coherence", 0.0)
    if network:
        from .network import coherent_patches

        coherent, confidence = coherent_patches(prep["points"], prep["normals"], prep["labels"], prep["planar"], k=prep["k"])
    else:
        coherent = _core.coherent_patches(prep["points"], prep["normals"], prep["labels"], k=prep["k"])
        confidence = None
    report("coherence", 1.0)
    report("propagation", 0.0)
    result = _core.propagate(
        prep["points"],
        coherent,
        prep["labels"],
        prep["areas"],
        confidence,
        softening=softening * prep["spacing"],
        k=prep["k"],
        diffusion_passes=diffusion_passes,
    )
    report("propagation", 1.0)
    return result["normals"]


def auto_k(points):
    """Neighbours for normal estimation that suit the cloud's noise.

    The noise is measured as the median distance of points from the plane of their 10 nearest
    neighbours, in point spacings; k grows with its square so that the noise stays about a
    tenth of a neighbourhood's radius: 20 up to about 0.27 spacings of noise, at most 60.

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
        Neighbours of each fit (>= 3; clamped to the number of points).
    method : {"jet", "pca"}, optional
        Degree-2 jet fitting in the local PCA frame (CGAL-style) or plain PCA.

    Returns
    -------
    (n, 3) float32
    """
    points = as_rows(points, "points")
    k = positive_int(k, "k", minimum=3)
    method = choice(method, "method", METHODS)
    return _unit_float32(_core.estimate_normals(points, k, method))

"""Recover where a capture was taken from, when the file does not say.

- `estimate_viewpoint`: the centre of a single-view frame (RGB-D, one terrestrial scan) from
  the points and their unoriented normals. A depth camera spends one pixel's solid angle on
  every point, so the area a point covers grows with its squared distance to the camera and
  with the obliquity of the surface there: ``sqrt(area_i) ~ r_i / (f * sqrt(cos theta_i))``,
  with ``r_i = |c - x_i|`` and ``cos theta_i = |n_i . (c - x_i)| / r_i``. Fitting this to the
  local point spacing gives the camera centre ``c`` (and the focal length ``f``) without any
  normal signs.
- `viewpoints_from_scanlines`: the aircraft's position at every pulse of an airborne LiDAR
  strip, from the LAS records' GPS time, scan angle and scan direction flag (what CGAL's
  ``scanline_orient_normals`` uses): each sweep's points lie in one plane across track with
  the sensor, and each point's scan angle is the angle of its ray from the vertical there.
- `orient_towards`: the trivial rule, every normal facing its viewpoint.
- `scanline_normals`: unoriented normals that stay right on scanline-sampled clouds, where the
  nearest neighbours of a point all lie on its own scanline (pass them as ``normals=``).
"""

from __future__ import annotations

import numpy as np

from ._validate import as_rows

__all__ = ["estimate_viewpoint", "viewpoints_from_scanlines", "orient_towards", "scanline_normals"]


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def orient_towards(points, normals, viewpoints):
    """Flip each normal to face its viewpoint.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float
        Unoriented normals.
    viewpoints : (3,) or (n, 3) float
        One sensor position, or one per point.

    Returns
    -------
    (n, 3) float64
        ``normals`` with the sign that makes ``dot(normal, viewpoint - point) >= 0``.
    """
    points = as_rows(points, "points")
    normals = as_rows(normals, "normals")
    if len(normals) != len(points):
        raise ValueError(f"normals has {len(normals)} rows but points has {len(points)}")
    viewpoints = np.asarray(viewpoints, dtype=np.float64)
    if viewpoints.shape not in ((3,), (len(points), 3)) or not np.all(np.isfinite(viewpoints)):
        raise ValueError(f"viewpoints must be finite with shape (3,) or ({len(points)}, 3), got {viewpoints.shape}")
    facing = np.einsum("ij,ij->i", normals, np.broadcast_to(viewpoints, points.shape) - points) >= 0
    return np.where(facing[:, None], normals, -normals)


def _spacing(points, k):
    """Root of the area each point covers: mean distance to its k nearest neighbours."""
    from . import _core

    neighbours = _core.knn(points, k + 1)
    d = np.linalg.norm(points[neighbours[:, 1:]] - points[:, None, :], axis=-1)
    return d.mean(axis=1)


#: Points below this obliquity cosine (80 degrees) are left out of the fit: their spacing is
#: dominated by noise.
_FIT_COS_FLOOR = float(np.cos(np.radians(80.0)))


def _fit_residuals(c, x, n, log_s):
    """Log-spacing residuals of the perspective model at centre `c` on the points seen at
    less than 80 degrees: ``(residuals, used mask, offsets c - x, distances)``."""
    d = c - x
    r = np.linalg.norm(d, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", n, d)) / np.maximum(r, 1e-300)
    use = cos > _FIT_COS_FLOOR
    pred = np.log(np.maximum(r[use], 1e-300)) - 0.5 * np.log(cos[use])
    res = pred - np.median(pred - log_s[use]) - log_s[use] if use.any() else pred
    return res, use, d, r


def _gauss_newton(c, x, n, log_s, iterations, size):
    """`iterations` robust (Huber) Gauss-Newton steps of the centre from `c`; None if the fit
    loses the points (fewer than 20 seen at less than 80 degrees) or leaves the finite numbers."""
    for _ in range(iterations):
        res, use, d, r = _fit_residuals(c, x, n, log_s)
        if use.sum() < 20:
            return None
        scale = 1.4826 * np.median(np.abs(res)) + 1e-12
        w = np.minimum(1.0, 1.345 * scale / np.maximum(np.abs(res), 1e-300))
        du, nu = d[use], n[use]
        ru2 = (r[use] ** 2)[:, None]
        dot = np.einsum("ij,ij->i", nu, du)[:, None]
        # model: log s = log r - 0.5 log cos - log f; d log r / dc = d / r^2,
        # d log cos / dc = n / (n . d) - d / r^2 (the sign of n . d cancels)
        jac_c = du / ru2 - 0.5 * (nu / np.where(np.abs(dot) > 1e-300, dot, 1e-300) - du / ru2)
        jac = np.concatenate([jac_c, -np.ones((len(du), 1))], axis=1)
        jtw = jac.T * w
        step = np.linalg.lstsq(jtw @ jac + 1e-9 * np.eye(4), -(jtw @ res), rcond=None)[0]
        move = step[:3]
        limit = 0.5 * size
        if np.linalg.norm(move) > limit:  # damp: a step across the cloud jumps to the other side
            move *= limit / np.linalg.norm(move)
        c = c + move
        if not np.all(np.isfinite(c)):
            return None
        if np.linalg.norm(move) < 1e-6 * size:
            break
    return c


def _fit_cost(c, x, n, log_s):
    """``(cost, residual, spread)`` of centre `c`: the median absolute log-spacing residual plus
    the share of points not seen at less than 80 degrees (a centre that sees fewer points
    face-on explains less of the cloud), the residual, and the median absolute deviation of the
    log spacing itself over the same points (what a centre could explain)."""
    res, use, _, _ = _fit_residuals(c, x, n, log_s)
    if use.sum() < 20:
        return np.inf, np.inf, 0.0
    residual = float(np.median(np.abs(res)))
    spread = float(np.median(np.abs(log_s[use] - np.median(log_s[use]))))
    return residual + 1.0 - float(use.mean()), residual, spread


def estimate_viewpoint(points, normals, *, k=8, max_points=8000, seed=0, iterations=20, return_residual=False):
    """The camera centre of a single-view frame, from its point density.

    Parameters
    ----------
    points : (n, 3) float
        One frame (every point seen from the same centre; n >= 50).
    normals : (n, 3) float
        Unit normals; their signs are not used.
    k : int, optional
        Neighbours that measure each point's local spacing (within the fitted subset).
    max_points : int, optional
        Fit on at most this many points: a seeded uniform random subset, whose spacing keeps
        the frame's density ratios (measured on the simulated frames: 8000 points place the
        centre within 3-9% of the viewing distance, as 50 000 do, in a twentieth of the time).
    seed : int, optional
        Seed of that subset.
    iterations : int, optional
        Gauss-Newton iterations of the best starts.
    return_residual : bool, optional
        Also return the fit's median absolute residual (in log spacing): how well one
        perspective centre explains the cloud's density.

    Returns
    -------
    viewpoint : (3,) float64
        The estimated sensor position.
    residual : float
        Only with ``return_residual=True``.

    Raises
    ------
    ValueError
        Too few points, mismatched shapes, non-finite values, or no fit converged (the cloud
        does not look like one perspective frame).

    Notes
    -----
    The model ``log s_i = log r_i - 0.5 log cos theta_i - log f`` (s: local spacing) is fitted
    by Gauss-Newton with a robust (Huber) weight. Eight starts (both sides of the cloud along
    its least-spread axis and along the mean normal, at 1.5 and 4 cloud radii) take a few steps
    on a quarter of the subset; the two with the lowest cost go on to convergence on all of
    it, and the fit with the lowest cost wins. Points seen at more than 80 degrees of obliquity
    are left out of the fit. A random subset (not a voxel grid, which evens the density out)
    thins the density by the same factor everywhere, which only changes ``f``. A frame whose
    points all lie on one plane cannot fix the distance (any centre on a ray gives the same
    relative areas up to ``f``), so the estimate then is only good for orienting, not as a
    position.
    """
    centre, residual, _ = _fit_viewpoint(points, normals, k=k, max_points=max_points, seed=seed, iterations=iterations)
    return (centre, residual) if return_residual else centre


def _fit_viewpoint(points, normals, *, k, max_points, seed, iterations):
    """`estimate_viewpoint`'s fit: ``(centre, residual, spread)``, spread being the median
    absolute deviation of the log spacing the fit explains (`_fit_cost`)."""
    points = as_rows(points, "points")
    normals = as_rows(normals, "normals")
    if len(normals) != len(points):
        raise ValueError(f"normals has {len(normals)} rows but points has {len(points)}")
    if len(points) < 50:
        raise ValueError(f"estimate_viewpoint needs at least 50 points, got {len(points)}")
    if not (isinstance(max_points, (int, np.integer)) and max_points >= 50):
        raise ValueError(f"max_points must be an integer >= 50, got {max_points!r}")
    rng = np.random.default_rng(seed)
    pick = np.arange(len(points)) if len(points) <= max_points else np.sort(rng.choice(len(points), max_points, replace=False))
    x, n = points[pick], _unit(normals[pick])
    log_s = np.log(np.maximum(_spacing(x, k), 1e-300))
    centroid = x.mean(axis=0)
    size = float(np.sqrt(((x - centroid) ** 2).sum(axis=1).mean()))
    if not size > 0:
        raise ValueError("all points coincide; no viewpoint can be estimated")
    # starts: both sides along the mean normal and along the axis of least spread
    flipped = np.where((n @ n.mean(axis=0))[:, None] >= 0, n, -n).mean(axis=0)
    _, _, vt = np.linalg.svd(x - centroid, full_matrices=False)
    starts = [centroid + side * dist * size * axis
              for axis in (_unit(flipped), vt[2]) for side in (1.0, -1.0) for dist in (1.5, 4.0)]
    # coarse: a few steps of every start on a quarter of the points (a strided, so even, share)
    coarse = slice(None, None, 4) if len(x) >= 800 else slice(None)
    xc, nc, sc = x[coarse], n[coarse], log_s[coarse]
    ranked = []
    for start in starts:
        c = _gauss_newton(start.copy(), xc, nc, sc, 6, size)
        if c is not None:
            ranked.append((_fit_cost(c, xc, nc, sc)[0], len(ranked), c))
    ranked.sort(key=lambda item: item[:2])
    best = None
    for _, _, c in ranked[:2]:
        c = _gauss_newton(c, x, n, log_s, iterations, size)
        if c is None:
            continue
        cost, residual, spread = _fit_cost(c, x, n, log_s)
        if np.isfinite(cost) and (best is None or cost < best[0]):
            best = (cost, c, residual, spread)
    if best is None:
        raise ValueError("no viewpoint fit converged: the cloud does not look like a single perspective frame")
    return best[1], best[2], best[3]


def viewpoints_from_scanlines(points, gps_time, scan_angle, scan_direction, *, degree=3, min_line_points=10):
    """The sensor position at every pulse of an airborne strip, from its LAS records.

    Parameters
    ----------
    points : (n, 3) float
        One flight strip (several strips: call once per ``point_source_id``).
    gps_time : (n,) float
        Pulse times (seconds).
    scan_angle : (n,) float
        Scan angle of each pulse in degrees from nadir (LAS ``scan_angle_rank`` or
        ``scan_angle``); the sign convention does not matter.
    scan_direction : (n,) int
        The LAS scan direction flag; a sweep ends where it changes.
    degree : int, optional
        Degree of the polynomial in time fitted to the per-sweep positions (the trajectory is
        smooth over a strip).
    min_line_points : int, optional
        Sweeps with fewer points are not used for the fit.

    Returns
    -------
    (n, 3) float64
        The sensor position at each point's GPS time, in input order.

    Raises
    ------
    ValueError
        Mismatched lengths, non-finite values, or fewer than ``degree + 2`` usable sweeps.

    Notes
    -----
    A sweep's points lie in one plane with the sensor across the flight direction. In that
    plane, with ``u`` the across-track coordinate, ``u_i - u_s = (z_s - z_i) tan(angle_i)``
    for every point, which is linear in the sensor's ``(u_s, z_s)``; both signs of the angle
    convention are tried and the one that puts the sensor above the points with the smaller
    residual is kept. The per-sweep positions are then smoothed by a robust polynomial in time,
    which also gives the along-track position at each pulse.
    """
    points = as_rows(points, "points")
    n = len(points)
    gps_time = np.asarray(gps_time, dtype=np.float64).reshape(-1)
    scan_angle = np.asarray(scan_angle, dtype=np.float64).reshape(-1)
    scan_direction = np.asarray(scan_direction).reshape(-1)
    for name, arr in (("gps_time", gps_time), ("scan_angle", scan_angle), ("scan_direction", scan_direction)):
        if len(arr) != n:
            raise ValueError(f"{name} has {len(arr)} values but points has {n}")
        if not np.all(np.isfinite(arr.astype(np.float64))):
            raise ValueError(f"{name} holds NaN or inf")
    order = np.argsort(gps_time, kind="stable")
    t, p, ang, sd = gps_time[order], points[order], np.radians(scan_angle[order]), scan_direction[order]
    # a new sweep where the flag changes or the time jumps (a gap in the records)
    dt = np.diff(t)
    typical = np.median(dt[dt > 0]) if np.any(dt > 0) else 0.0
    breaks = np.flatnonzero((sd[1:] != sd[:-1]) | (dt > 50 * typical)) + 1
    bounds = np.concatenate([[0], breaks, [n]])
    times, positions, weights = [], [], []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a < min_line_points:
            continue
        q, th = p[a:b], ang[a:b]
        if np.ptp(th) < np.radians(2.0):
            continue
        xy = q[:, :2] - q[:, :2].mean(axis=0)
        _, _, vt = np.linalg.svd(xy, full_matrices=False)
        across = vt[0]
        u = xy @ across
        best = None
        for sign in (1.0, -1.0):
            tan = np.tan(sign * th)
            # u_i + z_i tan_i = u_s + tan_i z_s
            design = np.stack([np.ones(len(u)), tan], axis=1)
            rhs = u + q[:, 2] * tan
            sol, *_ = np.linalg.lstsq(design, rhs, rcond=None)
            res = float(np.sqrt(np.mean((design @ sol - rhs) ** 2)))
            if sol[1] > q[:, 2].max() and (best is None or res < best[0]):
                best = (res, sol)
        if best is None:
            continue
        u_s, z_s = best[1]
        centre = q[:, :2].mean(axis=0) + u_s * across
        times.append(t[a:b].mean())
        positions.append([centre[0], centre[1], z_s])
        weights.append(b - a)
    if len(times) < degree + 2:
        raise ValueError(f"only {len(times)} usable sweeps (need {degree + 2}): are gps_time, scan_angle and "
                         "scan_direction the records of one airborne strip?")
    times, positions, weights = np.array(times), np.array(positions), np.array(weights, dtype=np.float64)
    t0, span = times.mean(), max(np.ptp(times), 1e-12)
    basis = lambda tt: np.vander((tt - t0) / span, degree + 1)  # noqa: E731
    design = basis(times)
    w = weights.copy()
    for _ in range(5):  # robust refit: sweeps whose fit went wrong (a roof edge, a tree) get little weight
        coef = np.linalg.lstsq(design * np.sqrt(w)[:, None], positions * np.sqrt(w)[:, None], rcond=None)[0]
        err = np.linalg.norm(design @ coef - positions, axis=1)
        scale = 1.4826 * np.median(err) + 1e-9
        w = weights * np.minimum(1.0, 2.0 * scale / np.maximum(err, 1e-300))
    out = np.empty((n, 3))
    out[order] = basis(t) @ coef
    return out


def _pca_normals(points, neighbours, chunk=200_000):
    """Smallest-eigenvalue eigenvectors and sorted eigenvalues of each point's neighbourhood."""
    normals = np.empty((len(neighbours), 3))
    eigenvalues = np.empty((len(neighbours), 3))
    for start in range(0, len(neighbours), chunk):
        nb = neighbours[start:start + chunk]
        q = points[nb] - points[nb].mean(axis=1, keepdims=True)
        w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
        normals[start:start + chunk] = v[:, :, 0]
        eigenvalues[start:start + chunk] = w
    return normals, eigenvalues


def scanline_normals(points, *, k=20, k_wide=80, min_spread=0.05):
    """PCA normals whose neighbourhood is widened where it is nearly one line.

    Airborne (and mobile) LiDAR samples a surface far more densely along each scanline than
    between scanlines, so a point's k nearest neighbours can all lie on its own scanline: a
    line fixes only one direction of the tangent plane, and a fit to it (a jet or a plane)
    returns an arbitrary normal around that line. Where the middle eigenvalue of the k
    neighbours' covariance is under ``min_spread`` times the largest, the normal is taken from
    ``k_wide`` neighbours instead, which reach the adjacent scanlines.

    Parameters
    ----------
    points : (n, 3) float
    k : int, optional
        Neighbours of an ordinary fit (>= 3).
    k_wide : int, optional
        Neighbours where the ordinary neighbourhood is a line (>= k).
    min_spread : float, optional
        Middle / largest eigenvalue below which a neighbourhood counts as a line.

    Returns
    -------
    (n, 3) float64
        Unit normals with arbitrary signs.
    """
    from . import _core

    points = as_rows(points, "points")
    if len(points) < 3:
        raise ValueError(f"scanline_normals needs at least 3 points, got {len(points)}")
    if not (isinstance(k, (int, np.integer)) and isinstance(k_wide, (int, np.integer))) or k < 3 or k_wide < k:
        raise ValueError(f"need integers 3 <= k <= k_wide, got k={k!r}, k_wide={k_wide!r}")
    if not 0 <= min_spread < 1:
        raise ValueError(f"min_spread must be in [0, 1), got {min_spread}")
    k, k_wide = min(int(k), len(points)), min(int(k_wide), len(points))
    normals, eigenvalues = _pca_normals(points, _core.knn(points, k))
    line = eigenvalues[:, 1] < min_spread * np.maximum(eigenvalues[:, 2], 1e-300)
    if line.any():
        wide = _core.knn(points, k_wide)[line]
        normals[line] = _pca_normals(points, wide)[0]
    return _unit(normals)

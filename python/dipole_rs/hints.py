"""The capture's context as evidence about normal signs: sensor positions, an up direction,
trusted normals and oriented reference clouds.

Each hint becomes a *prior* per point, a number in [-1, 1] saying how sure the hint is that a
point's current normal has the right sign (negative: it should flip). Propagation anchors the
patches with enough prior and orients the rest by their dipole field; points with a prior of
magnitude 1 (*certain*) end with its sign, whatever the field says. A hint is certain only where
it is unambiguous:

- ``viewpoint``: a surface seen from a sensor faces it, however obliquely it was seen. Certain
  where the view ray is at most 84 degrees off the normal (``|cos| >= 0.1``), fading to nothing
  at 88 degrees (``|cos| = 0.03``): only there can a noisy normal fall on either side of the ray.
  (At 70 degrees, the edge of what the README's judges score, propagation got 1.5% of a
  simulated RGB-D frame's judged points wrong: normals tilted by depth noise.)
- ``up``: surfaces seen from far away along ``up`` (aerial LiDAR: ``(0, 0, 1)``) face it.
  Certain within 72.5 degrees of ``up`` (``|cos| >= 0.3``), nothing beyond 84 degrees: walls get
  their sign from propagation (a wall's noisy normal can tilt either way).
- ``known``: the given normal's sign is trusted: certain.
- a reference cloud (`transfer_orientation`): the distance-weighted agreement with the nearest
  reference normals, fading where the reference does not reach.
"""

from __future__ import annotations

import numpy as np

from ._validate import as_rows, scaled_rows

#: ``(start, full)`` |cos| between normal and hint direction: no evidence below ``start``,
#: certain from ``full`` on, linear between.
VIEW_RAMP = (0.03, 0.1)
UP_RAMP = (0.1, 0.3)
#: A prior at least this large in magnitude is certain (as `_core.propagate` reads it).
CERTAIN = 0.999


def check_viewpoint(viewpoint, n):
    """`viewpoint` as (3,) or (n, 3) float64 (None passes through)."""
    if viewpoint is None:
        return None
    if np.shape(viewpoint) == (3,):
        return as_rows(np.reshape(viewpoint, (1, 3)), "viewpoint")[0]
    rows = as_rows(viewpoint, "viewpoint")
    if len(rows) != n:
        raise ValueError(f"viewpoint must be one position (3,) or one per point ({n}, 3), got shape {rows.shape}")
    return rows


def check_direction(direction, name):
    """`direction` as a (3,) unit float64 vector (None passes through)."""
    if direction is None:
        return None
    array = np.asarray(direction)
    if array.shape != (3,):
        raise ValueError(f"{name} must be a direction of shape (3,), got shape {array.shape}")
    vector = as_rows(array.reshape(1, 3), name)[0]
    length = float(np.linalg.norm(vector))
    if not length > 0:
        raise ValueError(f"{name} must be a non-zero direction, got {vector.tolist()}")
    return vector / length


def check_known(known, normals, n):
    """`known` as an (n,) bool mask; it needs the `normals` whose signs it trusts."""
    if known is None:
        return None
    mask = np.asarray(known)
    if mask.dtype != np.bool_:
        raise TypeError(f"known must be a boolean mask of shape ({n},), got dtype {mask.dtype}")
    if mask.shape != (n,):
        raise ValueError(f"known must have shape ({n},), got shape {mask.shape}")
    if normals is None and mask.any():
        raise ValueError("known marks trusted normal signs, so it needs normals= (the normals to keep)")
    return mask


def unit_rows(rows):
    """`rows` (n, 3) as float64 unit vectors (zero rows stay zero)."""
    rows = np.asarray(rows, dtype=np.float64)
    length = np.linalg.norm(rows, axis=1, keepdims=True)
    return rows / np.where(length > 0, length, 1.0)


def _ramp(cos, ramp):
    start, full = ramp
    strength = np.clip((np.abs(cos) - start) / (full - start), 0.0, 1.0)
    return np.sign(cos) * strength


def prior(points, normals, *, viewpoint=None, up=None, known=None, known_normals=None, reference=None):
    """Evidence in [-1, 1] per point that its normal in `normals` has the right sign.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float
        The normals whose signs are judged (unit length not needed).
    viewpoint : (3,) or (n, 3) float, optional
        Sensor position(s) (checked by `check_viewpoint`).
    up : (3,) float, optional
        Unit direction the surfaces face from far away.
    known : (n,) bool, optional
        Points whose sign in `known_normals` is trusted.
    known_normals : (n, 3) float, optional
        The trusted normals (required with `known`).
    reference : (n,) float, optional
        Evidence from a reference cloud, relative to `normals`.

    Returns
    -------
    (n,) float64 or None
        None when no hint applies.
    """
    if viewpoint is None and up is None and reference is None and (known is None or not known.any()):
        return None
    unit = unit_rows(normals)
    evidence = np.zeros(len(points))
    if viewpoint is not None:
        with np.errstate(over="ignore", invalid="ignore"):
            # Scaled per row before the norm (coordinates near the float limits would overflow
            # its squares); a ray that overflowed gives no evidence.
            ray, _, usable = scaled_rows(np.asarray(viewpoint, dtype=np.float64) - points)
            distance = np.linalg.norm(ray, axis=1)
            cos = np.where(usable, np.einsum("ij,ij->i", unit, ray) / np.where(usable, distance, 1.0), 0.0)
        evidence += _ramp(cos, VIEW_RAMP)
    if up is not None:
        evidence += _ramp(unit @ up, UP_RAMP)
    if reference is not None:
        evidence += reference
    evidence = np.clip(evidence, -1.0, 1.0)
    if known is not None and known.any():
        agree = np.einsum("ij,ij->i", unit[known], known_normals[known])
        evidence[known] = np.where(agree < 0, -1.0, 1.0)
    return evidence


def enforce_certain(normals, evidence):
    """Flip the rows of `normals` (in place) whose evidence is certainly against them."""
    if evidence is not None:
        normals[evidence <= -CERTAIN] *= -1
    return normals


def describe(viewpoint, up, known, reference):
    """The hints in use, for reports: a dict of short strings and counts."""
    used = {}
    if viewpoint is not None:
        used["viewpoint"] = "per point" if np.ndim(viewpoint) == 2 else [float(v) for v in viewpoint]
    if up is not None:
        used["up"] = [float(v) for v in up]
    if known is not None and known.any():
        used["known"] = int(known.sum())
    if reference is not None:
        used["reference"] = int(np.count_nonzero(reference))
    return used


#: An implied hint needs at least this share of the area seen clearly (not at a grazing
#: angle) from it, and at least this patch-wise agreement there.
IMPLIED_COVERAGE = 0.5
IMPLIED_AGREEMENT = 0.9
#: |cos| between normal and hint direction below which a point is grazing for that hint.
GRAZING = 0.3


def _patch_agreement(cos, labels, areas):
    """How consistently each patch faces one side of the hint: ``sum_p |sum_i w_i sign(cos_i)|
    / sum_i w_i`` over the clearly seen points (weights: areas), and their share of the area."""
    seen = np.abs(cos) >= GRAZING
    weights = np.where(seen, areas, 0.0)
    total = weights.sum()
    if not total > 0:
        return 0.0, 0.0
    per_patch = np.bincount(labels, weights=weights * np.sign(cos))
    return float(np.abs(per_patch).sum() / total), float(total / areas.sum())


#: World-coordinate frames (`frame_statistics`): points of the density sample the camera centre
#: is fitted on (`sensor.estimate_viewpoint`), and of the angular windows the visibility and
#: lattice tests look at, in this many windows.
FRAME_FIT_POINTS = 4000
FRAME_WINDOW_POINTS = 16_000
FRAME_WINDOWS = 8
#: A frame lies inside its camera's field of view: every point within this many degrees of
#: the mean view direction (measured 18-45 on the real and simulated frames; a centre fitted
#: inside a closed object sees all round).
FRAME_HALF_ANGLE = 75.0
#: A camera samples its frame on a lattice of pixel rays: the angular distance from each point
#: to its nearest direction neighbour varies little from one point to the next (the median of
#: ``|log(nn / median nn of its neighbours)|``), where random samples of a surface (a cloud
#: sampled from a mesh, however dense or noisy) do not. Measured: 0.003-0.19 on the real and
#: simulated frames at their fitted centres, 0.33-0.48 on the 240 accuracy-bench clouds
#: (sparse-1k lowest) from theirs.
FRAME_IRREGULARITY = 0.25
#: The cheap test first, on the sample itself (no centre needed): the nearest-neighbour
#: distances of a depth camera's points are as regular in space as in angle wherever the depth
#: is quantised or its noise is small beside the pixel spacing (0.000-0.002 on the real and
#: simulated frames, 0.25-0.41 on the accuracy-bench clouds, 0.14 on the autzen tile), in the
#: better of `FRAME_PRETEST_WINDOWS` windows of `FRAME_PRETEST_POINTS` points.
FRAME_PRETEST_IRREGULARITY = 0.15
FRAME_PRETEST_POINTS = 2000
FRAME_PRETEST_WINDOWS = 2
#: A frame whose camera looks along z (up or down) to within this many degrees and whose
#: patches face along z is left to the height-field rule (`up`): the density of a nearly
#: planar capture cannot tell its side (the mirror image of the centre through the plane fits
#: as well: the autzen tile's fit lands 3 km below the ground, looking up), and airborne
#: captures fit a centre 3-12 degrees off vertical; table-top frames look 70 degrees and more
#: off it.
FRAME_VERTICAL = 30.0
#: At most this share of the window points hidden behind others from the fitted centre (a
#: closed object seen from outside hides about 30%; a frame hides up to 3% from its camera
#: and, from the fitted centre, a few per cent of the distance off, up to 16% of the
#: simulated cluttered table-tops: parallax at every depth jump).
FRAME_HIDDEN = 0.2


def _irregularity(neighbours, distance, inner):
    """Median over the `inner` rows of ``|log(nearest / median nearest of the neighbours)|``:
    ``neighbours`` (m, k) int of each row's nearest others, ``distance`` (m,) the distance to
    the first of them."""
    nearest = np.maximum(distance, 1e-12)
    local = np.median(nearest[neighbours], axis=1)
    if not inner.any():
        return np.inf
    # A ratio that under- or overflows (raw coordinates near the float limits) counts as
    # infinitely irregular, which is what its log says.
    with np.errstate(divide="ignore", over="ignore"):
        return float(np.median(np.abs(np.log(nearest / local))[inner]))


#: Unit directions that all lie within this of one another (the core's kNN takes a cloud so
#: small against its coordinates for coincident points) lie along one ray: a viewpoint a
#: trillion times the cloud's size away, or copies of a point.
ONE_RAY_SPREAD = 1e-12


def _direction_neighbours(directions):
    """(m, `OCCLUSION_K`) int64: each of the unit `directions`' nearest others, or None where
    they all lie along one ray (`ONE_RAY_SPREAD`) and have no neighbours to tell apart."""
    from . import _core

    directions = np.ascontiguousarray(directions)
    if not np.ptp(directions, axis=0).max() > ONE_RAY_SPREAD:
        return None
    return _core.knn(directions, OCCLUSION_K + 1)[:, 1:]


def _lattice_irregularity(directions, inner):
    """`_irregularity` of the nearest-neighbour angles of unit `directions` (m, 3) over their
    `inner` rows, and their `OCCLUSION_K` direction neighbours: ``(irregularity, neighbours)``.
    Directions along one ray are no lattice: ``(inf, None)``."""
    neighbours = _direction_neighbours(directions)
    if neighbours is None:
        return np.inf, None
    nearest = np.linalg.norm(directions[neighbours[:, 0]] - directions, axis=1)
    return _irregularity(neighbours, nearest, inner), neighbours


def _hidden_rows(depth, neighbours):
    """(m,) bool: the rows with a direction neighbour `OCCLUSION_DEPTH` nearer or more
    (`neighbours` None: all rows lie along one ray, and each has every other as neighbour)."""
    if neighbours is None:
        return depth.min() < (1.0 - OCCLUSION_DEPTH) * depth
    return (depth[neighbours] < (1.0 - OCCLUSION_DEPTH) * depth[:, None]).any(axis=1)


def _spatial_irregularity(points, seed):
    """`_irregularity` of the 3-D nearest-neighbour distances in the most regular of a few
    windows of `points` (each the `FRAME_PRETEST_POINTS` nearest to a seeded point)."""
    from . import _core

    rng = np.random.default_rng(seed)
    count = min(len(points), FRAME_PRETEST_POINTS)
    best = np.inf
    for centre in points[rng.choice(len(points), size=min(FRAME_PRETEST_WINDOWS, len(points)), replace=False)]:
        reach = np.einsum("ij,ij->i", points - centre, points - centre)
        rows = np.argpartition(reach, count - 1)[:count] if count < len(points) else np.arange(len(points))
        window = np.ascontiguousarray(points[rows])
        neighbours = _core.knn(window, OCCLUSION_K + 1)[:, 1:]
        distance = np.linalg.norm(window[neighbours[:, 0]] - window, axis=1)
        inner = reach[rows] <= 0.64 * reach[rows].max()  # the outer fifth of the radius: neighbours outside
        best = min(best, _irregularity(neighbours, distance, inner))
    return best


def _window(direction, centre, count):
    """One angular window of `direction` (unit rows): the rows of the `count` nearest to the
    unit `centre`, and which of them are inner (a window's outer fifth of angle has neighbours
    outside it): ``(rows, inner)``."""
    closeness = direction @ centre
    rows = np.argpartition(-closeness, count - 1)[:count] if count < len(direction) else np.arange(len(direction))
    angle = np.arccos(np.clip(closeness[rows], -1.0, 1.0))
    return rows, angle <= 0.8 * np.arccos(np.clip(closeness[rows].min(), -1.0, 1.0))


def _angular_windows(direction, rng):
    """Rows of `FRAME_WINDOWS` angular windows of `direction` (unit rows), each the
    ``FRAME_WINDOW_POINTS / FRAME_WINDOWS`` nearest to a random one of them (`_window`), so
    that every ray in a window is complete, and which of those rows are inner:
    ``(rows, inner)``."""
    per_window = max(1, min(len(direction), FRAME_WINDOW_POINTS) // FRAME_WINDOWS)
    seeds = direction[rng.choice(len(direction), size=min(FRAME_WINDOWS, len(direction)), replace=False)]
    rows, interior = [], []
    for s in seeds:
        chosen, inner = _window(direction, s, per_window)
        rows.append(chosen)
        interior.append(chosen[inner])
    rows = np.unique(np.concatenate(rows))
    return rows, np.isin(rows, np.concatenate(interior))


def frame_statistics(points, normals, labels, areas, *, sample=None, seed=0):
    """The tests that tell a single-view frame in world coordinates, at its fitted centre.

    Parameters
    ----------
    points : (n, 3) float
        The cloud (or its representatives).
    normals : (n, 3) float
        Unit normals, coherent within each patch (signs otherwise free).
    labels : (n,) int
        Patch of every point.
    areas : (n,) float
        Point areas (any common scale).
    sample : tuple of (m, 3) float arrays, optional
        ``(points, normals)`` whose density is the capture's: the whole cloud where `points`
        are a voxel grid's representatives (which even the density out). Default: `points`,
        `normals`.
    seed : int, optional
        Seed of the fit's subset and of the windows.

    Returns
    -------
    dict or None
        None when there is too little to test or no centre could be fitted; only
        ``spatial_irregularity`` where that first, cheap test fails (`FRAME_PRETEST_IRREGULARITY`);
        else ``viewpoint`` (3,) float64, ``axis`` (3,)
        float64 (the unit mean view direction) and the statistics: ``half_angle`` (degrees,
        the widest point from the mean view direction), ``irregularity`` (of the
        nearest-neighbour angles), ``hidden`` (share of the window points behind others),
        ``agreement`` and ``coverage`` (`_patch_agreement` towards the centre), ``residual``
        (of the density fit) and ``explained`` (``1 - residual / spread``
        of the log spacing: a diagnostic, not a test, since it is 0.05-0.6 on frames and up to
        0.26 on noisy mesh samples with a density gradient). Cheapest first: a statistic that
        already fails its threshold ends the tests (the later ones are missing).

    Notes
    -----
    The fit needs the capture's own density: voxel representatives (what `orient` propagates
    on for clouds over ``max_points``) even it out, and a centre fitted to them can be a whole
    viewing distance off (measured on the 300k frames: 0.6-1.4), so pass the whole cloud as
    `sample` there.
    """
    from .sensor import _fit_viewpoint

    fit_points, fit_normals = (points, normals) if sample is None else sample[:2]
    fit_points = as_rows(fit_points, "sample points")
    if len(fit_points) < OCCLUSION_K + 2:
        return None
    pretest = _spatial_irregularity(fit_points, seed)
    if pretest > FRAME_PRETEST_IRREGULARITY:
        return dict(spatial_irregularity=pretest)
    try:
        centre, residual, spread = _fit_viewpoint(fit_points, fit_normals, k=8, max_points=FRAME_FIT_POINTS, seed=seed,
                                                  iterations=20)
    except ValueError:
        return None
    stats = dict(viewpoint=centre, spatial_irregularity=pretest, residual=residual,
                 explained=1.0 - residual / max(spread, 1e-300))
    offset = points - centre
    depth = np.linalg.norm(offset, axis=1)
    if not np.all(depth > 0):
        stats["half_angle"] = 180.0
        return stats
    direction = offset / depth[:, None]
    axis = direction.mean(axis=0)
    axis /= max(np.linalg.norm(axis), 1e-300)
    stats["axis"] = axis
    stats["half_angle"] = float(np.degrees(np.arccos(np.clip((direction @ axis).min(), -1.0, 1.0))))
    if stats["half_angle"] > FRAME_HALF_ANGLE:
        return stats
    # Angular windows (all points around a few seed directions): every ray in them is
    # complete, so the occlusion and lattice tests see what they would on the whole cloud.
    rows, inner = _angular_windows(direction, np.random.default_rng(seed))
    if len(rows) < OCCLUSION_K + 2:
        return stats
    stats["irregularity"], neighbours = _lattice_irregularity(direction[rows], inner)
    if stats["irregularity"] > FRAME_IRREGULARITY:
        return stats
    stats["hidden"] = float(_hidden_rows(depth[rows], neighbours).mean())
    if stats["hidden"] > FRAME_HIDDEN:
        return stats
    cos = -np.einsum("ij,ij->i", normals, direction)
    stats["agreement"], stats["coverage"] = _patch_agreement(cos, labels, areas)
    return stats


#: A scan in its scanner's own coordinates, taken from inside what it saw (`scan_statistics`:
#: a room or a street from a terrestrial scanner's tripod, a rotating LiDAR's frame): the
#: origin is inside the cloud's bounds, the points lie on a lattice of rays from it
#: (`FRAME_IRREGULARITY`, as a camera's pixels; 0.00 on the simulated rooms and streets,
#: 0.35-0.40 from the centre of each accuracy-bench cloud) and their spacing grows with the
#: range: the slope of log spacing on log range is at least `SCAN_DENSITY_SLOPE` with a
#: correlation of at least `SCAN_DENSITY_CORRELATION` (1.2-2.1 and 0.6-0.9 on the simulated
#: scans, -0.5-0.03 and under 0.02 in size on the accuracy-bench clouds, whose density does not
#: follow the range from their centre). Both together, since a closed object centred on the
#: origin would be turned inside out by a wrong hint.
SCAN_DENSITY_SLOPE = 0.5
SCAN_DENSITY_CORRELATION = 0.5
#: ... and something in it hides something else: at least this share of an even sample of
#: `SCAN_EDGE_SAMPLE` rays has a direction neighbour a fifth nearer (an occlusion edge; 1-2.4%
#: on the simulated rooms). A convex or star-shaped surface sampled on a lattice of rays from
#: its centre (an ellipsoid on a latitude-longitude grid, a scaled UV sphere's vertices) passes
#: every other test, and has none.
SCAN_MIN_EDGES = 0.002
SCAN_EDGE_SAMPLE = 20_000
#: Rays of the lattice test's first, single window.
SCAN_PRETEST_POINTS = 500
#: Points of each window whose spacing the density test measures (at least this far from the
#: sensor, in the window's median range: nearer points' spacing is the noise).
SCAN_MIN_RANGE = 0.05
#: The spacing test looks at points seen at most this far off their normal (|cos| of the ray):
#: grazing rays stretch the spacing for another reason than range.
SCAN_MIN_INCIDENCE = 0.3


def scan_statistics(points, normals, labels, areas, *, sample=None, seed=0):
    """The tests that tell a scan in its scanner's coordinates, seen from the origin inside it.

    Parameters
    ----------
    points : (n, 3) float
        The cloud (or its representatives), in the caller's coordinates.
    normals : (n, 3) float
        Unit normals, coherent within each patch (signs otherwise free).
    labels : (n,) int
        Patch of every point.
    areas : (n,) float
        Point areas (any common scale).
    sample : tuple of (m, 3) float arrays, optional
        ``(points, normals)`` with the capture's own density and rays (the whole cloud where
        `points` are representatives, which keep neither). Default: `points`, `normals`. A
        third array, ``(points, normals, even)``, is an even sample of all the capture's rays
        for the occlusion-edge test, where the first two hold only some of its rays at full
        density (`distributed.orient_tiled`'s capture cones: the test's share depends on the
        angular resolution of its sample, finer in narrow cones).
    seed : int, optional
        Seed of the windows.

    Returns
    -------
    dict or None
        None when the origin is outside the cloud's bounds or there is too little to test;
        else ``irregularity`` (of the rays' nearest-neighbour angles, as in
        `frame_statistics`: of one window of `SCAN_PRETEST_POINTS` rays where that fails
        already, else of all windows), then, as each test passes, ``density_slope`` and
        ``density_correlation`` (log spacing on log range), ``hidden`` (share of the window
        points behind others), ``occlusion_edges`` (share of an even sample of rays at an
        occlusion edge), ``agreement`` and ``coverage`` (`_patch_agreement` towards the
        origin, each point weighted by the solid angle it fills). Cheapest first: a statistic
        that already fails its threshold ends the tests.
    """
    from . import _core

    lower, upper = points.min(axis=0), points.max(axis=0)
    if np.any(lower >= 0.0) or np.any(upper <= 0.0):
        return None
    scan_points, scan_normals = (points, normals) if sample is None else sample[:2]
    even = None if sample is None or len(sample) < 3 else as_rows(sample[2], "even sample")
    scan_points = as_rows(scan_points, "sample points")
    scan_normals = as_rows(scan_normals, "sample normals")
    # Every test is scale-free: in units of the farthest coordinate, so that neither 1e200 nor
    # 1e-200 over- or underflows.
    scale = float(np.abs(scan_points).max())
    if not (scale > 0 and np.isfinite(scale)):
        return None
    scan_points = scan_points / scale
    points = points / scale
    depth = np.linalg.norm(scan_points, axis=1)
    if not np.all(depth > 0):
        # Returns at the origin are no rays (a LiDAR writes its missing returns as zeros).
        ray_rows = depth > 0
        scan_points, scan_normals, depth = scan_points[ray_rows], scan_normals[ray_rows], depth[ray_rows]
    if len(scan_points) < OCCLUSION_K + 2:
        return None
    direction = scan_points / depth[:, None]
    rng = np.random.default_rng(seed)
    # A cheap first look: one window of `SCAN_PRETEST_POINTS` rays around a random one
    # (random samples of a surface fail here, at a tenth of the whole test's cost).
    chosen, inner = _window(direction, direction[rng.integers(len(scan_points))],
                            min(len(scan_points), SCAN_PRETEST_POINTS))
    pretest, _ = _lattice_irregularity(direction[chosen], inner)
    if not pretest <= FRAME_IRREGULARITY:  # (NaN too: coordinates near the float limits)
        return {"irregularity": pretest}
    # Angular windows, as in `frame_statistics`: the spacing and occlusion tests see the
    # whole cloud's there too.
    rows, inner = _angular_windows(direction, rng)
    if len(rows) < OCCLUSION_K + 2:
        return None
    irregularity, neighbours = _lattice_irregularity(direction[rows], inner)
    stats = {"irregularity": irregularity}
    if not stats["irregularity"] <= FRAME_IRREGULARITY:
        return stats
    # Spacing against range, in space, within the windows (their inner points' nearest
    # neighbours are in them too).
    window_points = np.ascontiguousarray(scan_points[rows])
    spatial = _core.knn(window_points, 2)[:, 1]
    spacing = np.linalg.norm(window_points[spatial] - window_points, axis=1)
    window_depth = depth[rows]
    incidence = np.abs(np.einsum("ij,ij->i", scan_normals[rows], direction[rows]))
    measured = inner & (spacing > 0) & (incidence >= SCAN_MIN_INCIDENCE) & (
        window_depth >= SCAN_MIN_RANGE * np.median(window_depth))
    if measured.sum() < 3:
        return stats
    x, y = np.log(window_depth[measured]), np.log(spacing[measured])
    spread = float(np.std(x))
    if not spread > 0:
        return stats
    stats["density_slope"] = float(np.cov(x, y, bias=True)[0, 1] / spread**2)
    stats["density_correlation"] = float(np.corrcoef(x, y)[0, 1])
    if not (stats["density_slope"] >= SCAN_DENSITY_SLOPE and stats["density_correlation"] >= SCAN_DENSITY_CORRELATION):
        return stats
    stats["hidden"] = float(_hidden_rows(window_depth, neighbours).mean())
    if not stats["hidden"] <= FRAME_HIDDEN:
        return stats
    # Occlusion edges at a coarse angular resolution, whatever the scan's own: the share of an
    # even sample of the rays hidden from the origin.
    rays = scan_points if even is None else even[np.linalg.norm(even, axis=1) > 0] / scale
    rows = rng.choice(len(rays), size=min(len(rays), SCAN_EDGE_SAMPLE), replace=False)
    stats["occlusion_edges"] = hidden_share(rays[rows], np.zeros(3)) if len(rows) > OCCLUSION_K else 0.0
    if not stats["occlusion_edges"] >= SCAN_MIN_EDGES:
        return stats
    ray = -points
    distance = np.linalg.norm(ray, axis=1)
    cos = np.einsum("ij,ij->i", normals, ray) / np.where(distance > 0, distance, np.inf)
    # Each patch as the scanner sees it, by the solid angle it fills (its rays): by area, a
    # street's far ground, seen at grazing angles, would outweigh everything near (coverage
    # 0.40 on a simulated street scan, 0.71 by solid angle).
    solid_angle = areas * np.abs(cos) / np.where(distance > 0, distance, np.inf) ** 2  # (areas: any common scale)
    stats["agreement"], stats["coverage"] = _patch_agreement(cos, labels, solid_angle)
    return stats


def scanned_from_origin(points, normals, labels, areas, *, sample=None):
    """``("viewpoint", origin)`` when the cloud is a scan in its scanner's coordinates seen
    from inside (`scan_statistics` passes every test), else None. Unlike `implied`, it is
    asked of closed clouds too: a room scanned from inside encloses its volume, and without
    the hint its surfaces would face away from the scanner (outward of the room's air)."""
    from ._core import DipoleRsError

    try:
        with np.errstate(over="ignore", invalid="ignore"):
            stats = scan_statistics(points, normals, labels, areas, sample=sample)
    except DipoleRsError:  # the rays of a window coincide (a cloud along a few rays): no scan
        return None
    return ("viewpoint", np.zeros(3)) if _is_frame(stats) else None


def _is_frame(stats):
    """Whether `frame_statistics` passed every test."""
    return (stats is not None and stats.get("coverage", 0.0) >= IMPLIED_COVERAGE
            and stats.get("agreement", 0.0) >= IMPLIED_AGREEMENT)


def implied(points, normals, labels, areas, *, sample=None, weak_tests=True):
    """The sensor context a cloud without hints implies, if any: ``(name, value)`` or None.

    Tried in order, on an open cloud (the caller checks):

    1. a cloud in its sensor's own coordinates (an RGB-D frame, one terrestrial scan: the
       origin outside the cloud, every coherent patch seen clearly from it faces it or away as
       a whole) -> ``("viewpoint", origin)``;
    2. given `sample`, a single-view frame in world coordinates -> ``("viewpoint", centre)``:
       the camera centre fitted to the point density (`sensor.estimate_viewpoint`), seen from
       which the cloud lies inside one field of view (`FRAME_HALF_ANGLE`), sampled on a
       lattice of rays (`FRAME_IRREGULARITY`: a mesh's random samples are not), hides almost
       nothing (`FRAME_HIDDEN`) and faces it patch by patch (as the origin in 1.); see
       `frame_statistics`. Not where the camera looks along z (`FRAME_VERTICAL`) on a height
       field: that is 3.;
    3. a height field (terrain, a roof scan: most of the area faces along z, patch by patch)
       -> ``("up", +z)``, the convention of GIS tools. (A frame seen from below or from the
       side can pass this test too: 2. comes first for it.)

    Parameters
    ----------
    points : (n, 3) float
        In the caller's coordinates (the origin means something there).
    normals : (n, 3) float
        Unit normals, coherent within each patch.
    labels : (n,) int
        Patch of every point.
    areas : (n,) float
        Point areas (any common scale).
    sample : tuple of (m, 3) float arrays, optional
        ``(points, normals)`` with the capture's density, for the camera fit of 2.: the whole
        cloud (``(points, normals)`` themselves when they are the whole cloud). Without it, 2.
        is not tried: on voxel representatives alone (whose density is even) the fitted
        centre can be a viewing distance off and still pass every test where the frame is
        mostly one plane (measured: the PCL table frame moved into world coordinates, 0.41
        judged outward with that centre).
    weak_tests : bool, optional
        Try 1. and 3. (default). They hold on many closed clouds too (planar patches agree
        from almost any direction), so the caller asks for them only on clearly open clouds;
        2. is specific enough for clouds that enclose a little more (a frame's objects).

    Returns
    -------
    tuple or None
        ``("viewpoint", (3,) float64)``, ``("up", (3,) float64)`` or None.
    """
    # Coordinates near the float limit overflow to inf in the tests below, which then simply
    # fail (infinite distances; NaN cosines count as not seen clearly): no warnings for them.
    with np.errstate(over="ignore", invalid="ignore"):
        return _implied(points, normals, labels, areas, sample, weak_tests)


def _implied(points, normals, labels, areas, sample, weak_tests):
    """`implied` without its floating-point error state."""
    lower, upper = points.min(axis=0), points.max(axis=0)
    margin = 0.05 * (upper - lower)
    outside = np.any(0.0 < lower - margin) or np.any(0.0 > upper + margin)
    if weak_tests and outside:  # the origin is outside
        ray = -points
        distance = np.linalg.norm(ray, axis=1)
        cos = np.einsum("ij,ij->i", normals, ray) / np.where(distance > 0, distance, np.inf)
        agreement, coverage = _patch_agreement(cos, labels, areas)
        if coverage >= IMPLIED_COVERAGE and agreement >= IMPLIED_AGREEMENT:
            return "viewpoint", np.zeros(3)
    agreement, coverage = _patch_agreement(normals[:, 2], labels, areas)
    height_field = coverage >= IMPLIED_COVERAGE and agreement >= IMPLIED_AGREEMENT
    # Without the capture's own density the camera fit cannot be trusted: no frame test.
    stats = None if sample is None else frame_statistics(points, normals, labels, areas, sample=sample)
    if _is_frame(stats):
        vertical = float(np.degrees(np.arccos(min(abs(float(stats["axis"][2])), 1.0)))) <= FRAME_VERTICAL
        if not (height_field and vertical):
            return "viewpoint", stats["viewpoint"]
    if height_field and weak_tests:
        return "up", np.array([0.0, 0.0, 1.0])
    return None


#: Direction neighbours that decide whether a point is hidden from a viewpoint.
OCCLUSION_K = 8
#: A direction neighbour this much nearer the viewpoint (relative depth) hides a point.
OCCLUSION_DEPTH = 0.2
#: A viewpoint from which more than this share of the points is hidden cannot be their sensor.
OCCLUDED_MAX = 0.15
#: Points of each viewpoint's group the visibility check looks at (an even sample beyond).
VISIBILITY_SAMPLE = 200_000
#: Per-point viewpoints with more distinct positions than this are not checked (a trajectory).
CHECKED_VIEWPOINTS = 64


def hidden_share(points, viewpoint):
    """Share of `points` hidden behind others as seen from `viewpoint` (3,).

    A sensor sees one surface along each ray, so in a real single view almost no point has a
    neighbour in direction that is much nearer (a few per cent at depth jumps: mixed pixels and
    silhouettes); a closed object seen from outside has its far side behind its near side
    (measured: 0.03-0.07% of the PCL frames, 1% of the simulated ones; 30% of a sphere seen
    from outside). Direction neighbours: the `OCCLUSION_K` nearest on the unit sphere around
    the viewpoint; hidden: one of them is `OCCLUSION_DEPTH` nearer or more.
    """
    offset = points - viewpoint
    depth = np.linalg.norm(offset, axis=1)
    valid = depth > 0
    if valid.sum() < OCCLUSION_K + 1:
        return 0.0
    direction = offset[valid] / depth[valid, None]
    return float(_hidden_rows(depth[valid], _direction_neighbours(direction)).mean())


def check_visibility(points, viewpoint):
    """None when `viewpoint` (3,) or (n, 3) could be the sensor of `points`, else the reason it
    cannot (a sentence): too many points hidden behind others from it."""
    if viewpoint is None:
        return None
    if np.ndim(viewpoint) == 1:
        groups = [(viewpoint, slice(None))]
    else:
        unique, inverse = np.unique(viewpoint, axis=0, return_inverse=True)
        if len(unique) > CHECKED_VIEWPOINTS:
            return None
        groups = [(unique[g], np.flatnonzero(inverse.reshape(-1) == g)) for g in range(len(unique))]
    for position, rows in groups:
        group = points[rows]
        # A share is measured as well on an even sample: bounds the kNN on huge clouds.
        share = hidden_share(group[:: max(1, -(-len(group) // VISIBILITY_SAMPLE))], position)
        if share > OCCLUDED_MAX:
            where = [round(float(v), 6) for v in position]
            return (f"{share:.0%} of the points it would have seen are hidden behind others from the viewpoint "
                    f"{where}, so it cannot be their sensor (a single view sees one surface along each ray)")
    return None

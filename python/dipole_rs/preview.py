"""A picture of an oriented cloud that a person can judge at a glance (headless, matplotlib).

Each panel looks at the cloud from one direction (orthographic, painter's order: far points
first, so the near side covers the far one). A point that faces the camera is drawn in a
colour that encodes its normal direction in cool hues only (`LIT_BASE` + `LIT_SPREAD` n: +x
towards violet, +y towards green, +z towards blue; red stays below blue), darkened by Lambert
shading from a light at the camera; a point that faces away from the camera is drawn dark
red, a colour no facing point can take. On a correctly oriented closed surface every panel is
therefore bright and cool, and an inward-facing region shows up as a dark red patch. (With
the whole colour circle, normals facing down and towards the camera came out brick red, as a
frame's table top does, and read as facing away.)
Points whose confidence is below a threshold are drawn larger, in magenta.

Needs matplotlib (``pip install "dipole-rs[preview]"``); it uses the Agg canvas directly, so no
display and no pyplot state are involved.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._interop import as_points_and_normals
from ._validate import as_rows, as_vector, non_negative_float, positive_int
from .hints import unit_rows

__all__ = ["render_preview", "sensor_views", "Preview", "VIEWS"]

#: View name -> (direction from the cloud towards the camera, screen-up direction), in the
#: cloud's own axes (many meshes and scans are y-up).
VIEWS = {
    "front": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
    "back": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
    "side": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "left": ((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "top": ((0.0, 1.0, 0.0), (0.0, 0.0, -1.0)),
    "bottom": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "oblique": ((1.0, 0.8, 1.0), (0.0, 1.0, 0.0)),
    "oblique-back": ((-1.0, -0.6, -1.0), (0.0, 1.0, 0.0)),
}
DEFAULT_VIEWS = ("front", "side", "top", "oblique")

#: Brightness of a point that faces the camera edge-on (1 when it faces it squarely): high
#: enough that a floor seen at a grazing angle (a frame's table top) is not as dark as the
#: facing-away colour.
LIT_FLOOR = 0.4
#: A facing point's colour before shading: ``LIT_BASE + LIT_SPREAD * normal`` per channel, so
#: red (0.25-0.55) always stays below blue (0.65-1.0).
LIT_BASE = np.array([0.40, 0.62, 0.83])
LIT_SPREAD = np.array([0.15, 0.30, 0.17])
#: Splat radius in local spacings (mean distance to 7 neighbours): 1.2 spacings wide closes
#: the gaps (in the panorama, the angle it subtends).
SPLAT_RADIUS = 0.6
#: Widest splat, in median local spacings.
SPLAT_SPACING_CAP = 3.0
#: Colours (RGB in [0, 1]).
FACING_AWAY = (0.50, 0.04, 0.10)
LOW_CONFIDENCE = (1.0, 0.0, 1.0)
NO_NORMAL = (0.55, 0.55, 0.55)
BACKGROUND = (1.0, 1.0, 1.0)

_INSTALL_HINT = 'pip install "dipole-rs[preview]"'


@dataclass
class Preview:
    """What `render_preview` drew.

    Attributes
    ----------
    path : Path
        The PNG written.
    size : (int, int)
        Width and height in pixels.
    panels : list of (str, (int, int, int, int))
        Each view's name and its drawing area in pixels ``(left, top, right, bottom)``, image
        coordinates (origin at the top left).
    drawn : int
        Points drawn in each panel (the cloud, subsampled to `max_points`).
    low_confidence : int
        Points of the whole cloud below the confidence threshold (0 without confidences).
    """

    path: Path
    size: tuple
    panels: list = field(default_factory=list)
    drawn: int = 0
    low_confidence: int = 0


def _matplotlib():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Patch
    except ImportError as exc:
        raise ImportError(f"dipole_rs.render_preview needs matplotlib: {_INSTALL_HINT} ({exc})") from exc
    return Figure, FigureCanvasAgg, Patch


def _view(name_or_direction):
    """``(label, unit direction to the camera, unit screen right, unit screen up)``."""
    up = None
    if (isinstance(name_or_direction, (tuple, list)) and len(name_or_direction) in (2, 3)
            and isinstance(name_or_direction[0], str)):
        label, direction = name_or_direction[0], as_vector(name_or_direction[1], f"view {name_or_direction[0]!r} direction", 3)
        if len(name_or_direction) == 3:
            up = as_vector(name_or_direction[2], f"view {label!r} screen up", 3)
    elif isinstance(name_or_direction, str):
        if name_or_direction not in VIEWS:
            raise ValueError(f"unknown view {name_or_direction!r}; choose from {', '.join(VIEWS)} "
                             "or give a direction (3 numbers)")
        direction, up = VIEWS[name_or_direction]
        label = name_or_direction
    else:
        direction = as_vector(name_or_direction, "view direction", 3)
        label = "(" + ", ".join(f"{c:g}" for c in direction) + ")"
    direction = np.asarray(direction, dtype=np.float64)
    length = np.linalg.norm(direction)
    if not length > 0:
        raise ValueError("a view direction must not be zero")
    direction = direction / length
    if up is None:
        up = (0.0, 1.0, 0.0) if abs(direction[1]) < 0.9 else (0.0, 0.0, -1.0)
    right = np.cross(np.asarray(up, dtype=np.float64), direction)
    if not np.linalg.norm(right) > 1e-9:
        raise ValueError(f"view {label!r}: its screen up must not lie along its direction")
    right /= np.linalg.norm(right)
    screen_up = np.cross(direction, right)
    return label, direction, right, screen_up


#: How far `sensor_views`' other three views turn from the sensor's (degrees): far enough to
#: show depth, near enough that what faced the sensor still faces them.
SENSOR_VIEW_TURN = 40.0


#: `sensor_views`: below this length of the mean unit ray from the points to the viewpoint, the
#: cloud surrounds its sensor (0 for a full panorama, about 0.9 for a camera's 60-degree view).
SURROUNDED = 0.5
#: `sensor_views` of a surrounded sensor.
SURROUNDED_VIEWS = ("panorama", "front", "back", "side")


def sensor_views(points, normals=None, *, viewpoint=None, up=None, vertical=None):
    """Views of a cloud from the side its sensor saw it: for `render_preview`'s `views`.

    A frame or a scan is seen from one side, and its normals face the sensor: the default
    views look along the cloud's axes and may all see it from behind (an RGB-D frame in camera
    coordinates, seen from +z, is all "faces away"). These look from the sensor instead, and
    from three directions `SENSOR_VIEW_TURN` degrees off it (left, right, up). From a
    viewpoint, screen up is the axis across the view that the oriented normals clearly face
    most, where they are given (`_facing_axis`: floors and table tops face up, whether the
    frame's coordinates have y down, as a camera's, or z up): so the frame is upright and the
    third view looks down on them. From above, north (+y) is up, as on a map.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud.
    normals : (n, 3) array_like of float, optional
        Its oriented normals.
    viewpoint : (3,) or (n, 3) array_like of float, optional
        The sensor position, or one per point: the view is along the mean of the unit
        directions from the points to it.
    up : (3,) array_like of float, optional
        Where no viewpoint is given: the direction the surfaces face (aerial data: +z); the
        view is from there.
    vertical : (3,) array_like of float, optional
        A surrounded sensor's vertical axis (its scan pose's z axis), for the views besides its
        panorama: from above, from below and from the side, upright. Default: the axes, as a
        scan in its levelled scanner's own coordinates has them (`SURROUNDED_VIEWS`).

    Returns
    -------
    list of (str, (3,) float64, (3,) float64)
        ``(label, direction from the cloud towards the camera, screen up)`` per view;
        `DEFAULT_VIEWS` (as names) when neither is given; `SURROUNDED_VIEWS` (names: the
        panorama from the viewpoint and three axis views) when the cloud surrounds the
        viewpoint (the mean unit ray to it is shorter than `SURROUNDED`; with `vertical`, the
        panorama and the views from above, below and the side along it): pass it to
        `render_preview` then, which draws the panorama from it and cuts each other view at it.

    Examples
    --------
    >>> import numpy as np
    >>> from dipole_rs.preview import sensor_views
    >>> frame = np.c_[np.random.default_rng(0).uniform(-1, 1, (500, 2)), np.full(500, 3.0)]
    >>> views = sensor_views(frame, viewpoint=(0, 0, 0))
    >>> [label for label, *_ in views]
    ['sensor', 'sensor, 40° left', 'sensor, 40° right', 'sensor, 40° up']
    >>> bool(views[0][1][2] < -0.99)  # from the sensor: towards -z
    True
    """
    points = as_rows(points, "points")
    if len(points) == 0:
        raise ValueError("sensor_views needs at least one point, got an empty cloud")
    if normals is not None:
        normals = as_rows(normals, "normals")
        if len(normals) != len(points):
            raise ValueError(f"normals has {len(normals)} rows but points has {len(points)}")
    if up is not None:
        up = as_vector(up, "up", 3)
    if viewpoint is not None:
        viewpoint = (as_vector(viewpoint, "viewpoint", 3) if np.ndim(viewpoint) == 1
                     else as_rows(viewpoint, "viewpoint"))
        if viewpoint.ndim == 2 and len(viewpoint) != len(points):
            raise ValueError(f"viewpoint has {len(viewpoint)} rows but points has {len(points)}: give one "
                             "position (3,) or one per point")
        viewpoint = _one_position(viewpoint)
        rays = viewpoint - points
        rays /= np.maximum(np.linalg.norm(rays, axis=1), 1e-300)[:, None]
        towards, label = rays.mean(axis=0), "sensor"
    elif up is not None:
        towards, label = up, "above"
    else:
        return list(DEFAULT_VIEWS)
    length = float(np.linalg.norm(towards))
    # A sensor the cloud surrounds (a room or street scanned from inside) has no one side to
    # look from: its panorama, and views along the axes, which `render_preview(viewpoint=)`
    # cuts at it (a scan in its scanner's coordinates is levelled, so one axis is up: both of
    # its views, and one across; no oblique one, whose cut would show walls and ceiling from
    # behind).
    if viewpoint is not None and not (length > SURROUNDED):
        # (Several stations, one per point: no one position to draw the panorama from or cut at.)
        if viewpoint.ndim != 1:
            return list(DEFAULT_VIEWS)
        if vertical is None:
            return list(SURROUNDED_VIEWS)
        east, north, level_up = _vertical_frame(vertical)
        return [PANORAMA, ("above", level_up, north), ("below", -level_up, north), ("side", east, level_up)]
    if not (length > 1e-6 and np.isfinite(length)):
        return list(DEFAULT_VIEWS)
    up_axis = None if normals is None or label != "sensor" else _facing_axis(towards / length, normals)
    _, direction, right, screen_up = _view((label, towards / length) if up_axis is None
                                           else (label, towards / length, up_axis))
    turn = np.radians(SENSOR_VIEW_TURN)
    views = [(label, direction, screen_up)]
    for name, side in (("left", -right), ("right", right), ("up", screen_up)):
        tilted = np.cos(turn) * direction + np.sin(turn) * side
        # The up view's own screen up stays in the plane of the turn.
        tilted_up = screen_up if name != "up" else np.cos(turn) * screen_up - np.sin(turn) * direction
        views.append((f"{label}, {SENSOR_VIEW_TURN:g}\N{DEGREE SIGN} {name}", tilted, tilted_up))
    return views


def _one_position(viewpoint):
    """(n, 3) viewpoints that are all one position (one station's per-point copies) as that
    (3,) position; any other `viewpoint` as it is."""
    if viewpoint.ndim == 2 and len(viewpoint) and np.all(viewpoint == viewpoint[0]):
        return viewpoint[0]
    return viewpoint


#: `_facing_axis`: the least mean normal component along an axis that makes it screen up.
FACING_AXIS_SHARE = 0.1


def _facing_axis(direction, normals):
    """The axis (+-x, +-y, +-z) across the view `direction` that the unit normals face most on
    average, where they clearly do (beyond `FACING_AXIS_SHARE`: floors and table tops face up,
    whether a frame's coordinates have y down or z up), else None."""
    mean = unit_rows(normals).mean(axis=0)
    best, score = None, FACING_AXIS_SHARE
    for axis in np.vstack([np.eye(3), -np.eye(3)]):
        if abs(axis @ direction) < 0.9 and mean @ axis > score:
            best, score = axis, float(mean @ axis)
    return best


#: The view name of `_panorama`: what a sensor the cloud surrounds saw, all round it.
PANORAMA = "panorama"


def _vertical_frame(vertical):
    """``(east, north, up)`` as the rows of a (3, 3) array: unit axes with `up` along
    `vertical` (validated: three finite numbers, not all zero) and azimuth 0 towards `east`
    (the x axis, or y where x is nearly vertical, made level)."""
    up = as_vector(vertical, "vertical", 3)
    length = np.linalg.norm(up)
    if not length > 0:
        raise ValueError("vertical must not be the zero vector")
    up = up / length
    reference = np.eye(3)[0] if abs(up[0]) < 0.9 else np.eye(3)[1]
    east = reference - (reference @ up) * up
    east /= np.linalg.norm(east)
    return np.stack([east, np.cross(up, east), up])


def _panorama(xyz, normals, viewpoint, spacing, level=None):
    """The panorama from `viewpoint` (the cloud's frame): azimuth (turning right is rightwards)
    and elevation above the plane across the vertical (the `level` frame of `_vertical_frame`;
    None: +z), in degrees, as a levelled scanner's image is; depth the negated range (far first), facing towards the viewpoint,
    splat radii by angle. Returns ``(xy, depth, lambert, radius, keep)``, `keep` the points
    not at the viewpoint."""
    offset = xyz - viewpoint
    distance = np.linalg.norm(offset, axis=1)
    keep = distance > 0
    safe = np.where(keep, distance, 1.0)
    ray = offset / safe[:, None]
    lambert = -np.einsum("ij,ij->i", normals, ray)
    if level is not None:  # the rays in the scanner's level frame
        ray = ray @ level.T
    azimuth = -np.degrees(np.arctan2(ray[:, 1], ray[:, 0]))
    elevation = np.degrees(np.arcsin(np.clip(ray[:, 2], -1.0, 1.0)))
    radius = np.degrees(SPLAT_RADIUS * spacing / safe)
    return np.stack([azimuth, elevation], axis=1), -distance, lambert, radius, keep


def _subsample(n, max_points, low):
    """Sorted indices of at most `max_points` points, the same on every call: low-confidence
    points are kept first (up to a quarter of the budget), the rest drawn evenly at random."""
    if n <= max_points:
        return np.arange(n)
    rng = np.random.default_rng(0)
    low_index = np.flatnonzero(low)
    if len(low_index) > max_points // 4:
        low_index = np.sort(rng.choice(low_index, max_points // 4, replace=False))
    rest = np.setdiff1d(np.arange(n), low_index, assume_unique=True)
    chosen = rng.choice(rest, max_points - len(low_index), replace=False)
    return np.sort(np.concatenate([low_index, chosen]))


def _local_spacing(xyz):
    """Per-point spacing (mean distance to the 7 nearest other points), (m,) float64."""
    from . import _core

    extent = float(np.ptp(xyz, axis=0).max()) if len(xyz) else 0.0
    fallback = np.full(len(xyz), extent / np.sqrt(len(xyz)) if extent > 0 else 1.0)
    k = min(8, len(xyz))
    if k < 2:
        return fallback
    try:
        neighbours = _core.knn(np.ascontiguousarray(xyz, dtype=np.float64), k)[:, 1:]
    except _core.DipoleRsError:  # e.g. coincident points: any splat size will do
        return fallback
    spacing = np.linalg.norm(xyz[neighbours] - xyz[:, None, :], axis=2).mean(axis=1)
    positive = spacing[spacing > 0]
    return np.where(spacing > 0, spacing, positive.min() if len(positive) else 1.0)


def _visible(xy, depth, radius):
    """Points not hidden behind nearer ones: each point's splat (a disc of `radius`) writes its
    depth into a coarse depth buffer, and a point is kept when it lies within about two splat
    radii of the nearest depth in its own cell. Without this, the far side of a sparse region
    shows through the gaps of the near side and reads as inward-facing normals."""
    cell = float(np.median(radius))
    if not cell > 0:
        return np.ones(len(xy), dtype=bool)
    ij = np.floor((xy - xy.min(axis=0)) / cell).astype(np.int64)
    reach = np.minimum(np.ceil(radius / cell).astype(np.int64), 4)
    span = int(ij.max()) + 10
    zbuffer = np.full((span + 10) ** 2, -np.inf)
    for di in range(-4, 5):
        for dj in range(-4, 5):
            covers = (di * di + dj * dj) <= reach**2
            if not covers.any():
                continue
            ids = (ij[covers, 0] + di + 5) * (span + 10) + (ij[covers, 1] + dj + 5)
            np.maximum.at(zbuffer, ids, depth[covers])
    nearest = zbuffer[(ij[:, 0] + 5) * (span + 10) + (ij[:, 1] + 5)]
    return depth >= nearest - 4.0 * radius


def render_preview(
    points,
    normals,
    path,
    *,
    confidence=None,
    threshold=0.5,
    views=DEFAULT_VIEWS,
    size=(1200, 1000),
    max_points=60_000,
    title=None,
    viewpoint=None,
    vertical=None,
):
    """Write a PNG with several views of an oriented cloud, shaded by its normals.

    Parameters
    ----------
    points : (n, 3) array_like of float, Open3D PointCloud, trimesh PointCloud or Trimesh
        The cloud (an Open3D cloud may carry its normals).
    normals : (n, 3) array_like of float or None
        Oriented normals; None takes them from an Open3D `points` (an error otherwise).
    path : str or Path
        Output file, ending in ``.png``; written atomically (temporary file + rename).
    confidence : (n,) array_like of float in [0, 1], optional
        Per-point orientation confidence (``orient(..., return_confidence=True)``); points
        below `threshold` are drawn in magenta.
    threshold : float, optional
        Confidence below which a point is marked (0.5).
    views : sequence of str or of (3,) float, optional
        ``"panorama"`` (with `viewpoint`: azimuth and elevation around it, z up, as a levelled
        scanner sees; facing there is facing the viewpoint), names from `VIEWS` (``"front"`` +z,
        ``"side"`` +x, ``"top"`` +y, ``"oblique"``, ``"back"``,
        ...), directions from the cloud towards the camera, or ``(label, direction)`` pairs or
        ``(label, direction, screen up)`` triples (`sensor_views` gives the views from a
        frame's or scan's sensor). Default: front,
        side, top, oblique, in a 2 x 2 grid.
    size : (int, int), optional
        Image width and height in pixels (200-8000 each).
    max_points : int, optional
        Draw at most this many points (a deterministic subsample; low-confidence points are
        kept first).
    title : str, optional
        First title line (default: ``"dipole-rs orientation preview"``); counts follow.
    viewpoint : (3,) array_like of float, optional
        The sensor's position: each view leaves out the points nearer its camera than the
        viewpoint, so that a room scanned from inside is seen from inside, in section (its near
        walls would hide the rest, seen from behind). A frame's camera lies in front of the
        whole frame, and nothing is left out.
    vertical : (3,) array_like of float, optional
        The panorama's up: the scanner's vertical axis (a scan pose's z axis; the CLI takes it
        from a PTX or E57 scan's pose). Default +z, a levelled scanner's own coordinates.

    Returns
    -------
    Preview
        The path, size, each panel's pixel box and the counts drawn.

    Raises
    ------
    ImportError
        matplotlib is not installed (``pip install "dipole-rs[preview]"``).
    TypeError, ValueError
        Bad points, normals, confidence or options (the message names the argument).
    OSError
        The file cannot be written (no partial file is left behind).

    Examples
    --------
    >>> import numpy as np, tempfile, os, dipole_rs
    >>> i = np.arange(3000) + 0.5
    >>> z = 1 - 2 * i / 3000
    >>> t = np.pi * (3 - 5 ** 0.5) * i
    >>> sphere = np.c_[np.sqrt(1 - z * z) * np.cos(t), np.sqrt(1 - z * z) * np.sin(t), z]
    >>> confidence = np.where(sphere[:, 0] > 0.9, 0.2, 1.0)   # a cap the pipeline doubts
    >>> out = os.path.join(tempfile.mkdtemp(), "sphere.png")
    >>> info = dipole_rs.render_preview(sphere, sphere, out, confidence=confidence)
    >>> info.size, len(info.panels), info.low_confidence
    ((1200, 1000), 4, 150)
    """
    points, normals = as_points_and_normals(points, normals)
    if normals is None:
        raise ValueError("render_preview needs normals: pass the oriented normals (e.g. from dipole_rs.orient)")
    n = len(points)
    if n == 0:
        raise ValueError("render_preview needs at least one point, got an empty cloud")
    path = Path(os.fspath(path))
    if path.suffix.lower() != ".png":
        raise ValueError(f"preview path must end in .png, got {str(path)!r}")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"preview directory does not exist: {path.parent}")
    threshold = non_negative_float(threshold, "threshold")
    if threshold > 1:
        raise ValueError(f"threshold must be in [0, 1], got {threshold}")
    if confidence is not None:
        confidence = as_vector(confidence, "confidence", n)
        outside = (confidence < 0) | (confidence > 1)
        if outside.any():
            raise ValueError(f"confidence must lie in [0, 1]: {int(outside.sum())} value(s) do not, "
                             f"the first is index {int(np.argmax(outside))} ({confidence[np.argmax(outside)]:g})")
        low = confidence < threshold
    else:
        low = np.zeros(n, dtype=bool)
    if isinstance(views, (str, bytes)) or not hasattr(views, "__len__") or len(views) == 0:
        raise TypeError(f"views must be a non-empty sequence of view names or directions, got {views!r:.60}")
    if len(views) > 12:
        raise ValueError(f"views: at most 12 panels, got {len(views)}")
    if viewpoint is not None:
        viewpoint = as_vector(viewpoint, "viewpoint", 3)
    level = None if vertical is None else _vertical_frame(vertical)
    if any(isinstance(v, str) and v == PANORAMA for v in views) and viewpoint is None:
        raise ValueError(f"the {PANORAMA!r} view looks from the sensor: pass viewpoint=")
    parsed_views = [(PANORAMA, None, None, None) if isinstance(v, str) and v == PANORAMA else _view(v) for v in views]
    try:
        width, height = (positive_int(s, "size", minimum=200, maximum=8000) for s in size)
    except TypeError:
        raise TypeError(f"size must be (width, height) in pixels, got {size!r:.40}") from None
    except ValueError as exc:
        raise ValueError(f"size must be (width, height), each 200-8000 pixels: {exc}") from None
    max_points = positive_int(max_points, "max_points")
    if title is not None and not isinstance(title, str):
        raise TypeError(f"title must be a string, got {type(title).__name__}")
    Figure, FigureCanvasAgg, Patch = _matplotlib()

    chosen = _subsample(n, max_points, low)
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    xyz = points[chosen] - centre  # float64: large offsets are fine
    # Every view is scale-free: drawn in units of the farthest coordinate, so that neither
    # 1e200 nor 1e-200 over- or underflows.
    scale = float(np.abs(xyz).max())
    scale = scale if scale > 0 and np.isfinite(scale) else 1.0
    xyz = xyz / scale
    sensor = None if viewpoint is None else (viewpoint - centre) / scale
    nrm = normals[chosen]
    length = np.linalg.norm(nrm, axis=1)
    has_normal = length > 0
    nrm = nrm / np.where(has_normal, length, 1)[:, None]
    marked = low[chosen]
    base_colour = LIT_BASE + LIT_SPREAD * nrm
    # An isolated point (an outlier, a stray return) would get a splat as wide as its gap to
    # the others: a few typical spacings at most.
    spacing = _local_spacing(xyz)
    spacing = np.minimum(spacing, SPLAT_SPACING_CAP * np.median(spacing))

    columns = 1 if len(parsed_views) == 1 else (2 if len(parsed_views) <= 4 else 3)
    rows = -(-len(parsed_views) // columns)
    dpi = 100
    figure = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor=BACKGROUND)
    canvas = FigureCanvasAgg(figure)
    # Room for two title lines at the top and a legend row at the bottom.
    top_margin, bottom_margin = min(0.12, 70 / height), min(0.1, 50 / height)
    grid = figure.add_gridspec(rows, columns, left=0.02, right=0.98, top=1 - top_margin, bottom=bottom_margin,
                               wspace=0.04, hspace=0.08)
    panel_px = min((width * 0.96) / columns, (height * (1 - top_margin - bottom_margin)) / rows)
    axes_list = []
    for index, (label, direction, right, screen_up) in enumerate(parsed_views):
        axes = figure.add_subplot(grid[index // columns, index % columns])
        if direction is None:  # the panorama: what the sensor saw, all round
            xy, depth, lambert, radius, keep = _panorama(xyz, nrm, sensor, spacing, level)
        else:
            xy = np.stack([xyz @ right, xyz @ screen_up], axis=1)
            depth = xyz @ direction
            lambert = nrm @ direction
            radius = SPLAT_RADIUS * spacing
            keep = None if sensor is None else depth <= sensor @ direction
        colours = np.where((lambert > 0)[:, None], base_colour * (LIT_FLOOR + (1 - LIT_FLOOR) * lambert)[:, None],
                           np.asarray(FACING_AWAY))
        colours[~has_normal] = NO_NORMAL
        pad = 0.04 * max(float(np.ptp(xy[:, 0])), float(np.ptp(xy[:, 1])), 1e-12)
        span = max(float(np.ptp(xy[:, 0])), float(np.ptp(xy[:, 1]))) + 2 * pad
        points_per_unit = panel_px / max(span, 1e-12) * 72 / dpi
        sizes = (np.clip(2 * radius * points_per_unit, 0.8, 40.0)) ** 2
        colours[marked] = LOW_CONFIDENCE
        sizes[marked] *= 2.5
        if keep is None:
            shown = _visible(xy, depth, radius)
        else:
            shown = np.zeros(len(xyz), dtype=bool)
            if keep.any():
                shown[keep] = _visible(xy[keep], depth[keep], radius[keep])
        order = np.flatnonzero(shown)[np.argsort(depth[shown], kind="stable")]  # far first
        axes.scatter(xy[order, 0], xy[order, 1], s=sizes[order], c=colours[order], marker="o",
                     linewidths=0, rasterized=True)
        axes.set_aspect("equal")
        axes.set_xticks([])
        axes.set_yticks([])
        for spine in axes.spines.values():
            spine.set_color((0.85, 0.85, 0.85))
        axes.set_title(label, fontsize=11, pad=3)
        axes.set_xlim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
        axes.set_ylim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
        axes_list.append((label, axes))

    heading = title if title is not None else "dipole-rs orientation preview"
    counts = f"{n:,} points" + (f" ({len(chosen):,} drawn)" if len(chosen) < n else "")
    if confidence is not None:
        counts += f", {int(low.sum()):,} with confidence < {threshold:g} ({100 * low.mean():.1f}%)"
    figure.suptitle(f"{heading}\n{counts}", fontsize=13, y=1 - 0.1 * top_margin, va="top")
    legend = [Patch(color=(0.55, 0.85, 0.95), label="faces the camera (colour: normal direction; brightness: Lambert)"),
              Patch(color=FACING_AWAY, label="faces away from the camera (inward if seen from outside)")]
    if confidence is not None:
        legend.append(Patch(color=LOW_CONFIDENCE, label=f"confidence < {threshold:g}"))
    figure.legend(handles=legend, loc="lower center", ncol=len(legend), fontsize=9, frameon=False,
                  bbox_to_anchor=(0.5, 0.0))

    canvas.draw()
    panels = []
    for label, axes in axes_list:
        box = axes.get_window_extent()  # display pixels, origin at the bottom left
        panels.append((label, (int(round(box.x0)), int(round(height - box.y1)),
                               int(round(box.x1)), int(round(height - box.y0)))))
    from .io import _atomic_write

    _atomic_write(path, lambda f: figure.savefig(f, format="png", dpi=dpi, facecolor=BACKGROUND))
    return Preview(path=path, size=(width, height), panels=panels, drawn=int(len(chosen)),
                   low_confidence=int(low.sum()))

"""Simulated sensor captures with ground truth, and the judged scores for real captures.

Real scanners do not sample surfaces uniformly. An RGB-D camera sees one side of everything
from one point, quantises depth more coarsely the farther away it is, adds noise along its view
rays and mixes foreground and background depths at silhouettes. An airborne LiDAR sweeps a fan
of pulses across its flight line, so points are far denser along each scanline than between
scanlines, and every record carries a scan angle, a scan direction and a GPS time. The
simulators here produce such clouds with the true outward normal of every point (from the
surface each ray hit) and the sensor position(s), so that orientation can be scored exactly:

- `depth_frame`: one Kinect-style frame of a mesh or a `tabletop_scene` (objects from
  ``data/meshes`` on a table, a floor and a wall), from a `Camera`.
- `airborne_scan`: one flight strip over an `airborne_scene` (procedural terrain, boxy
  buildings with flat or gabled roofs, trees).
- `terrestrial_scan`: one panoramic scan from a tripod inside a `room_scene`, or of a
  `street_scene` (rays on a lattice of azimuth and elevation, noise along them; a narrow band
  of elevations is a rotating LiDAR's frame), in the scanner's coordinates.

`judged_score` scores normals the way ``/work/shared/real/README.md`` scores real captures
(only where the capture implies the side), and `truth_score` against the true normals.
Everything is deterministic given the seed.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

__all__ = [
    "Capture",
    "Camera",
    "TabletopScene",
    "AirborneScene",
    "tabletop_scene",
    "airborne_scene",
    "depth_frame",
    "airborne_scan",
    "RoomScene",
    "room_scene",
    "street_scene",
    "terrestrial_scan",
    "judged_mask",
    "judged_score",
    "truth_score",
    "LAS_GROUND",
    "LAS_VEGETATION",
    "LAS_BUILDING",
]

#: ASPRS LAS classification codes used for `airborne_scan` labels.
LAS_GROUND, LAS_VEGETATION, LAS_BUILDING = 2, 5, 6

_MESH_DIR = Path(__file__).resolve().parents[2] / "data" / "meshes"


# --------------------------------------------------------------------------------------------
# Results


@dataclass
class Capture:
    """A simulated capture.

    Attributes
    ----------
    points : (n, 3) float64
        Measured positions (with the sensor's noise, quantisation and outliers).
    normals : (n, 3) float64
        True outward unit normals of the surfaces the rays hit (for an outlier: the surface its
        ray hit before the outlier was made).
    sensor : (3,) or (n, 3) float64
        The sensor position: one camera centre (`depth_frame`) or one per point
        (`airborne_scan`).
    kind : {"rgbd", "aerial"}
        What `judged_score` should judge it as.
    outlier : (n,) bool
        Points whose position is not on the surface (mixed pixels at depth jumps).
    labels : (n,) int64
        `depth_frame`: index of the scene object hit (-1 for a bare mesh); `airborne_scan`:
        LAS class (`LAS_GROUND`, `LAS_VEGETATION`, `LAS_BUILDING`).
    pixel : (n, 2) int64 or None
        Row and column of each point in the depth image (`depth_frame`).
    gps_time, scan_angle : (n,) float64 or None
        Pulse time in seconds and scan angle in degrees, positive towards +y of the flight
        direction (`airborne_scan`).
    scan_direction : (n,) uint8 or None
        1 for sweeps towards positive scan angles, 0 for the return sweeps (LAS flag).
    line : (n,) int64 or None
        Index of the sweep (scanline) each point belongs to (`airborne_scan`).
    """

    points: np.ndarray
    normals: np.ndarray
    sensor: np.ndarray
    kind: str
    outlier: np.ndarray
    labels: np.ndarray
    pixel: Optional[np.ndarray] = None
    gps_time: Optional[np.ndarray] = None
    scan_angle: Optional[np.ndarray] = None
    scan_direction: Optional[np.ndarray] = None
    line: Optional[np.ndarray] = None

    def __len__(self):
        return len(self.points)


# --------------------------------------------------------------------------------------------
# Depth frames


@dataclass(frozen=True)
class Camera:
    """A pinhole depth camera (Kinect v1 intrinsics by default).

    Parameters
    ----------
    position : (3,) float
        Optical centre in world coordinates.
    look_at : (3,) float
        A point on the optical axis.
    up : (3,) float, optional
        World direction that appears upwards in the image (must not be parallel to the axis).
    width, height : int, optional
        Image size in pixels.
    focal : float, optional
        Focal length in pixels (the same for both axes); the principal point is the image centre.
    """

    position: tuple
    look_at: tuple
    up: tuple = (0.0, 0.0, 1.0)
    width: int = 640
    height: int = 480
    focal: float = 525.0

    def rotation(self):
        """(3, 3) float64 whose rows are the camera's right, down and forward axes in world
        coordinates (world -> camera is ``R @ (x - position)``)."""
        position = np.asarray(self.position, dtype=np.float64)
        forward = np.asarray(self.look_at, dtype=np.float64) - position
        if not np.all(np.isfinite(forward)) or np.linalg.norm(forward) == 0:
            raise ValueError("camera look_at must differ from its position")
        forward /= np.linalg.norm(forward)
        up = np.asarray(self.up, dtype=np.float64)
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("camera up must not be parallel to the viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return np.stack([right, down, forward])

    def _check(self):
        if int(self.width) < 2 or int(self.height) < 2:
            raise ValueError(f"camera image must be at least 2x2 pixels, got {self.width}x{self.height}")
        if not float(self.focal) > 0:
            raise ValueError(f"camera focal must be positive, got {self.focal}")


@dataclass
class TabletopScene:
    """Objects standing on a table, with a floor and a back wall.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        Every surface in one mesh (face normals outward / towards the room).
    face_object : (F,) int64
        Object index of every face (0 floor, 1 wall, 2 table, 3... the objects).
    names : list of str
        Name of each object index.
    table_top : float
        Height of the table top.
    table_centre : (3,) float64
        Centre of the table top.
    """

    mesh: object
    face_object: np.ndarray
    names: list
    table_top: float
    table_centre: np.ndarray

    def camera(self, distance=1.3, elevation=0.55, azimuth_deg=-90.0, **kwargs):
        """A camera looking at the table centre.

        Parameters
        ----------
        distance : float, optional
            Horizontal distance from the table centre in metres.
        elevation : float, optional
            Height of the camera above the table top in metres.
        azimuth_deg : float, optional
            Direction of the camera from the table centre, in degrees from +x (-90: from -y,
            facing the wall).
        **kwargs
            Passed to `Camera` (width, height, focal).

        Returns
        -------
        Camera
        """
        a = np.radians(azimuth_deg)
        c = self.table_centre
        position = (c[0] + distance * np.cos(a), c[1] + distance * np.sin(a), self.table_top + elevation)
        return Camera(position=tuple(position), look_at=tuple(c + [0, 0, 0.05]), **kwargs)


def _grid_quad(origin, u, v, nu, nv):
    """A planar rectangle ``origin + s u + t v`` (s, t in [0, 1]) as nu x nv tiles: vertices,
    faces with normal ``u x v``. Tiled so that a camera near it clips only nearby tiles."""
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    vertices = origin + s.reshape(-1, 1) * u + t.reshape(-1, 1) * v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, faces


def _box(lo, hi):
    import trimesh

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    box = trimesh.creation.box(extents=hi - lo)
    box.apply_translation((lo + hi) / 2)
    return np.asarray(box.vertices), np.asarray(box.faces)


#: Which axis of each repo mesh is "up" (the rest stand on their smallest extent's side).
_MESH_UP = {"spot": 1, "cow": 1, "homer": 1, "cheburashka": 1, "arm": 1, "decimated-knight": 1, "fandisk": 1}


def tabletop_scene(objects=("spot", "bumpy-cube", "fandisk", "cow"), *, seed=0, mesh_dir=None,
                   object_size=(0.18, 0.32), table_size=(1.2, 0.8), table_height=0.75, wall_distance=0.6):
    """Repo meshes, scaled and placed on a table in a room corner.

    Parameters
    ----------
    objects : sequence of str or trimesh.Trimesh
        Mesh names in ``data/meshes`` (closed ones: their face normals are outward) or meshes.
    seed : int, optional
        Seed of sizes, rotations and positions.
    mesh_dir : str or Path, optional
        Where the named meshes are (default: the ``data/meshes`` of a source checkout, when the
        package runs from one; an installed package has none, so give it).
    object_size : (2,) float, optional
        Range of each object's largest extent in metres.
    table_size : (2,) float, optional
        Table top extent in x and y (metres).
    table_height : float, optional
        Height of the table top.
    wall_distance : float, optional
        Gap between the far edge of the table and the wall behind it (metres).

    Returns
    -------
    TabletopScene
    """
    import trimesh

    from .sampling import load_mesh

    rng = np.random.default_rng(seed)
    mesh_dir = Path(mesh_dir) if mesh_dir is not None else _MESH_DIR
    tx, ty = (float(v) for v in table_size)
    if tx <= 0 or ty <= 0 or table_height <= 0:
        raise ValueError("table_size and table_height must be positive")
    parts, names = [], []
    # floor (faces +z), wall behind the table (faces -y), table: top slab and four legs.
    parts.append(_grid_quad(np.array([-3.0, -3.0, 0.0]), np.array([6.0, 0, 0]), np.array([0, 6.0, 0]), 24, 24))
    names.append("floor")
    wall_y = ty / 2 + wall_distance
    parts.append(_grid_quad(np.array([-3.0, wall_y, 0.0]), np.array([6.0, 0, 0]), np.array([0, 0, 2.6]), 24, 10))
    names.append("wall")
    table_v, table_f = [], []
    offset = 0
    for lo, hi in [((-tx / 2, -ty / 2, table_height - 0.04), (tx / 2, ty / 2, table_height))] + [
        ((sx * tx / 2 - 0.06 * (sx > 0), sy * ty / 2 - 0.06 * (sy > 0), 0.0),
         (sx * tx / 2 + 0.06 * (sx < 0), sy * ty / 2 + 0.06 * (sy < 0), table_height - 0.04))
        for sx in (-1, 1) for sy in (-1, 1)
    ]:
        v, f = _box(lo, hi)
        table_v.append(v)
        table_f.append(f + offset)
        offset += len(v)
    parts.append((np.concatenate(table_v), np.concatenate(table_f)))
    names.append("table")

    n = len(objects)
    slots = np.linspace(-tx / 2 + tx / (2 * n), tx / 2 - tx / (2 * n), n) if n else []
    for i, obj in enumerate(objects):
        if isinstance(obj, str):
            path = next((p for p in sorted(mesh_dir.glob(obj + ".*")) if p.suffix.lower() in (".obj", ".off", ".ply", ".stl")), None)
            if path is None:
                raise ValueError(f"no mesh named {obj!r} in {mesh_dir}")
            mesh = load_mesh(path)
            name = obj
            up_axis = _MESH_UP.get(obj, 2)
        elif isinstance(obj, trimesh.Trimesh):
            mesh, name, up_axis = obj, f"mesh{i}", 2
        else:
            raise TypeError(f"objects must be mesh names or trimesh.Trimesh, got {type(obj).__name__}")
        v = np.asarray(mesh.vertices, dtype=np.float64).copy()
        f = np.asarray(mesh.faces, dtype=np.int64)
        if up_axis != 2:  # rotate the mesh's up axis onto +z (a proper rotation keeps normals outward)
            perm = {1: [0, 2, 1], 0: [2, 1, 0]}[up_axis]
            v = v[:, perm]
            v[:, 0] *= -1  # the axis swap is a reflection; undo it
        v -= (v.min(0) + v.max(0)) / 2
        v *= rng.uniform(*object_size) / np.ptp(v, axis=0).max()
        angle = rng.uniform(0, 2 * np.pi)
        c, s = np.cos(angle), np.sin(angle)
        v = v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        v[:, 2] += table_height - v[:, 2].min()
        v[:, 0] += slots[i] + rng.uniform(-0.03, 0.03)
        v[:, 1] += rng.uniform(-ty / 4, ty / 4)
        parts.append((v, f))
        names.append(name)

    vertices, faces, face_object = [], [], []
    offset = 0
    for index, (v, f) in enumerate(parts):
        vertices.append(v)
        faces.append(f + offset)
        face_object.append(np.full(len(f), index, dtype=np.int64))
        offset += len(v)
    mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
    return TabletopScene(mesh, np.concatenate(face_object), names, float(table_height),
                         np.array([0.0, 0.0, float(table_height)]))


def _rasterize(vertices_cam, faces, width, height, focal, near=0.05, chunk=4_000_000):
    """Nearest hit per pixel of a pinhole camera at the origin looking along +z.

    Returns depth (h, w) float64 (inf: no hit) and face index (h, w) int64 (-1). The depth is
    the exact ray-plane intersection of the pixel centre's ray (z component), so it does not
    depend on how the triangle is projected.
    """
    cx, cy = (width - 1) / 2, (height - 1) / 2
    tri = vertices_cam[faces]
    in_front = (tri[:, :, 2] > near).all(axis=1)  # scenes are tiled, so dropping a crossing tile is harmless
    face_ids = np.flatnonzero(in_front)
    tri = tri[face_ids]
    u = focal * tri[:, :, 0] / tri[:, :, 2] + cx
    v = focal * tri[:, :, 1] / tri[:, :, 2] + cy
    j0 = np.maximum(np.ceil(u.min(1)), 0).astype(np.int64)
    j1 = np.minimum(np.floor(u.max(1)), width - 1).astype(np.int64)
    i0 = np.maximum(np.ceil(v.min(1)), 0).astype(np.int64)
    i1 = np.minimum(np.floor(v.max(1)), height - 1).astype(np.int64)
    bw, bh = j1 - j0 + 1, i1 - i0 + 1
    visible = (bw > 0) & (bh > 0)
    face_ids, tri, u, v, j0, i0, bw, bh = (a[visible] for a in (face_ids, tri, u, v, j0, i0, bw, bh))
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    offset = np.einsum("ij,ij->i", normal, tri[:, 0])
    counts = bw * bh
    depth = np.full(width * height, np.inf)
    hit = np.full(width * height, -1, dtype=np.int64)
    ends = np.cumsum(counts)
    start = 0
    while start < len(counts):
        stop = max(int(np.searchsorted(ends, (ends[start - 1] if start else 0) + chunk, side="right")), start + 1)
        sl = slice(start, stop)
        c = counts[sl]
        t_idx = np.repeat(np.arange(start, stop), c)
        local = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
        jj = j0[t_idx] + local % bw[t_idx]
        ii = i0[t_idx] + local // bw[t_idx]
        uu, vv = u[t_idx], v[t_idx]
        # edge functions in the image plane; inside when all three share the triangle's sign
        e0 = (uu[:, 1] - uu[:, 0]) * (ii - vv[:, 0]) - (vv[:, 1] - vv[:, 0]) * (jj - uu[:, 0])
        e1 = (uu[:, 2] - uu[:, 1]) * (ii - vv[:, 1]) - (vv[:, 2] - vv[:, 1]) * (jj - uu[:, 1])
        e2 = (uu[:, 0] - uu[:, 2]) * (ii - vv[:, 2]) - (vv[:, 0] - vv[:, 2]) * (jj - uu[:, 2])
        inside = ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
        t_idx, jj, ii = t_idx[inside], jj[inside], ii[inside]
        ray = np.stack([(jj - cx) / focal, (ii - cy) / focal, np.ones(len(jj))], axis=1)
        denom = np.einsum("ij,ij->i", normal[t_idx], ray)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = offset[t_idx] / denom
        good = np.isfinite(z) & (z > near)
        t_idx, z, pix = t_idx[good], z[good], (ii * width + jj)[good]
        order = np.lexsort((z, pix))
        pix, z, t_idx = pix[order], z[order], t_idx[order]
        first = np.ones(len(pix), dtype=bool)
        first[1:] = pix[1:] != pix[:-1]
        pix, z, t_idx = pix[first], z[first], t_idx[first]
        nearer = z < depth[pix]
        depth[pix[nearer]] = z[nearer]
        hit[pix[nearer]] = face_ids[t_idx[nearer]]
        start = stop
    return depth.reshape(height, width), hit.reshape(height, width)


def depth_frame(mesh_or_scene, camera=None, *, seed=0, quantization=0.0028, noise=(0.0012, 0.0019),
                mixed_pixel_rate=0.5, jump_threshold=0.04, max_range=4.0, max_incidence_deg=85.0):
    """Render one RGB-D (Kinect-style) frame with the sensor's artefacts.

    Parameters
    ----------
    mesh_or_scene : trimesh.Trimesh or TabletopScene
        What the camera sees. A bare mesh should be closed with outward face normals.
    camera : Camera, optional
        Default: the scene's `TabletopScene.camera`, or for a mesh a camera at 2.5 bounding
        radii from its centre, looking at it from -y and slightly above.
    seed : int, optional
        Seed of the noise and of the mixed pixels.
    quantization : float, optional
        Step of the quantised inverse depth in 1/m, so that the depth step is about
        ``quantization * z**2`` (Kinect v1: 0.0028, i.e. 2.8 mm at 1 m, 25 mm at 3 m). 0: none.
    noise : (2,) float, optional
        ``(a, b)``: standard deviation ``a + b * z**2`` (metres) of Gaussian noise along each
        view ray, applied before quantisation.
    mixed_pixel_rate : float, optional
        Share of the pixels next to a depth jump whose depth becomes a random blend of the
        foreground and background depths (jump-edge outliers, flagged in `Capture.outlier`).
    jump_threshold : float, optional
        A 4-neighbour depth difference above ``jump_threshold * z`` is a depth jump.
    max_range : float, optional
        Pixels farther than this (metres) give no point.
    max_incidence_deg : float, optional
        Pixels whose ray meets the surface more obliquely than this give no point.

    Returns
    -------
    Capture
        ``kind="rgbd"``, points in row-major pixel order, ``sensor`` the camera centre (3,),
        ``labels`` the scene object of each point (-1 for a bare mesh), ``pixel`` (row, col).
    """
    import trimesh

    if isinstance(mesh_or_scene, TabletopScene):
        mesh, face_object = mesh_or_scene.mesh, mesh_or_scene.face_object
        if camera is None:
            camera = mesh_or_scene.camera()
    elif isinstance(mesh_or_scene, trimesh.Trimesh):
        mesh, face_object = mesh_or_scene, None
        if camera is None:
            centre = mesh.bounds.mean(axis=0)
            radius = float(np.linalg.norm(mesh.extents)) / 2
            camera = Camera(position=tuple(centre + radius * np.array([0.3, -2.5, 0.8])), look_at=tuple(centre))
    else:
        raise TypeError(f"mesh_or_scene must be a trimesh.Trimesh or TabletopScene, got {type(mesh_or_scene).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a Camera, got {type(camera).__name__}")
    camera._check()
    a, b = (float(x) for x in noise)
    if quantization < 0 or a < 0 or b < 0 or not 0 <= mixed_pixel_rate <= 1 or jump_threshold <= 0 or max_range <= 0:
        raise ValueError("quantization and noise must be >= 0, mixed_pixel_rate in [0, 1], jump_threshold and max_range > 0")
    rng = np.random.default_rng(seed)
    width, height, focal = int(camera.width), int(camera.height), float(camera.focal)
    rotation = camera.rotation()
    position = np.asarray(camera.position, dtype=np.float64)
    vertices_cam = (np.asarray(mesh.vertices, dtype=np.float64) - position) @ rotation.T
    depth, face = _rasterize(vertices_cam, np.asarray(mesh.faces), width, height, focal)

    cx, cy = (width - 1) / 2, (height - 1) / 2
    jj, ii = np.meshgrid(np.arange(width), np.arange(height))
    ray = np.stack([(jj - cx) / focal, (ii - cy) / focal, np.ones_like(jj, dtype=np.float64)], axis=-1)
    face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
    normal_world = np.where((face >= 0)[..., None], face_normals[np.maximum(face, 0)], 0.0)
    ray_world = ray @ rotation
    cos_incidence = np.abs(np.einsum("hwc,hwc->hw", normal_world, ray_world)) / np.linalg.norm(ray_world, axis=-1)
    valid = np.isfinite(depth) & (depth <= max_range) & (cos_incidence >= np.cos(np.radians(max_incidence_deg)))

    # jump edges on the true depth: a 4-neighbour far behind or in front
    padded = np.pad(np.where(valid, depth, np.nan), 1, constant_values=np.nan)
    neighbours = np.stack([padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]])
    with np.errstate(invalid="ignore"):
        jump = np.abs(neighbours - depth) > jump_threshold * depth
    near_edge = valid & jump.any(axis=0)
    mixed = near_edge & (rng.random(depth.shape) < mixed_pixel_rate)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: pixels with no jump
        far = np.nanmax(np.where(jump, neighbours, np.nan), axis=0)
        close = np.nanmin(np.where(jump, neighbours, np.nan), axis=0)
    # a mixed pixel blends its own depth with the other side of the jump
    other = np.where(far > depth, far, close)
    alpha = rng.uniform(0.1, 0.9, size=depth.shape)
    measured = np.where(mixed, alpha * depth + (1 - alpha) * np.nan_to_num(other, nan=0.0), depth)

    measured = measured + rng.normal(size=depth.shape) * (a + b * np.where(valid, depth, 0.0) ** 2)
    if quantization > 0:
        with np.errstate(divide="ignore", invalid="ignore"):
            steps = np.maximum(np.round(1.0 / (measured * quantization)), 1.0)
            measured = np.where(valid, 1.0 / (steps * quantization), measured)
    valid &= np.isfinite(measured) & (measured > 0)

    rows, cols = np.nonzero(valid)
    points_cam = ray[rows, cols] * measured[rows, cols, None]
    points = points_cam @ rotation + position
    normals = normal_world[rows, cols]
    faces_hit = face[rows, cols]
    labels = face_object[faces_hit] if face_object is not None else np.full(len(rows), -1, dtype=np.int64)
    return Capture(points=points, normals=normals, sensor=position.copy(), kind="rgbd",
                   outlier=mixed[rows, cols].copy(), labels=np.asarray(labels, dtype=np.int64),
                   pixel=np.stack([rows, cols], axis=1).astype(np.int64))


# --------------------------------------------------------------------------------------------
# Airborne strips


@dataclass
class AirborneScene:
    """Procedural terrain with buildings and trees (metres, z up).

    Attributes
    ----------
    bounds : (4,) float64
        ``x0, x1, y0, y1`` of the scene.
    wave_vectors : (m, 2) float64, amplitudes, phases : (m,) float64
        Terrain height ``h(x, y) = slope . (x, y) + sum a cos(k . (x, y) + phase)``.
    slope : (2,) float64
    buildings : (b, 8) float64
        Per building: centre x, y, half length, half width, rotation (rad), base z, eave height,
        ridge height above the eaves (0: flat roof).
    trees : (t, 6) float64
        Per tree: crown centre x, y, z, horizontal radius, vertical semi-axis, and the ground
        height under it.
    """

    bounds: np.ndarray
    wave_vectors: np.ndarray
    amplitudes: np.ndarray
    phases: np.ndarray
    slope: np.ndarray
    buildings: np.ndarray
    trees: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))

    def height(self, xy):
        """Terrain height at ``xy`` (..., 2) float -> (...) float64."""
        xy = np.asarray(xy, dtype=np.float64)
        return xy @ self.slope + np.cos(xy @ self.wave_vectors.T + self.phases) @ self.amplitudes

    def gradient(self, xy):
        """Terrain gradient at ``xy`` (..., 2) float -> (..., 2) float64."""
        xy = np.asarray(xy, dtype=np.float64)
        s = -np.sin(xy @ self.wave_vectors.T + self.phases) * self.amplitudes
        return self.slope + s @ self.wave_vectors


def airborne_scene(*, seed=0, size=(160.0, 100.0), relief=6.0, n_buildings=8, n_trees=40):
    """Rolling terrain with boxy buildings (flat and gabled roofs) and trees.

    Parameters
    ----------
    seed : int, optional
    size : (2,) float, optional
        Extent in x (along the default flight line) and y, metres.
    relief : float, optional
        Peak-to-peak scale of the terrain's undulation, metres.
    n_buildings, n_trees : int, optional
        How many of each (fewer buildings when they do not fit without overlapping).

    Returns
    -------
    AirborneScene
    """
    rng = np.random.default_rng(seed)
    sx, sy = (float(v) for v in size)
    if sx <= 0 or sy <= 0 or relief < 0 or n_buildings < 0 or n_trees < 0:
        raise ValueError("size must be positive, relief and counts >= 0")
    bounds = np.array([0.0, sx, 0.0, sy])
    m = 8
    wavelength = rng.uniform(25, 120, size=m)
    heading = rng.uniform(0, 2 * np.pi, size=m)
    wave_vectors = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(heading), np.sin(heading)], 1)
    amplitudes = relief / 2 * rng.uniform(0.2, 1.0, size=m) / np.sqrt(m)
    phases = rng.uniform(0, 2 * np.pi, size=m)
    slope = rng.uniform(-0.03, 0.03, size=2)
    scene = AirborneScene(bounds, wave_vectors, amplitudes, phases, slope, np.zeros((0, 8)))

    buildings = []
    for _ in range(n_buildings * 20):
        if len(buildings) == n_buildings:
            break
        half = rng.uniform([5, 4], [14, 9]) * min(1.0, min(sx, sy) / 100.0)  # small scenes: smaller houses
        centre = rng.uniform([half.max() + 2, half.max() + 2], [sx - half.max() - 2, sy - half.max() - 2])
        if any(np.hypot(*(centre - b[:2])) < half.max() + max(b[2], b[3]) + 3 for b in buildings):
            continue
        angle = rng.uniform(0, np.pi)
        # the walls start below the lowest terrain under the footprint so they meet the ground
        corners = centre + np.array([[i * half[0], j * half[1]] for i in (-1, 1) for j in (-1, 1)]) @ np.array(
            [[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])
        base = float(scene.height(corners).min()) - 0.5
        eave = float(scene.height(centre)) - base + rng.uniform(4, 12)
        ridge = rng.uniform(2, 5) if rng.random() < 0.5 else 0.0
        buildings.append([centre[0], centre[1], half[0], half[1], angle, base, eave, ridge])
    scene.buildings = np.array(buildings, dtype=np.float64).reshape(-1, 8)

    trees = []
    for _ in range(n_trees * 20):
        if len(trees) == n_trees:
            break
        xy = rng.uniform([3, 3], [sx - 3, sy - 3])
        radius = rng.uniform(2, 4.5)
        if any(np.hypot(*(xy - b[:2])) < np.hypot(b[2], b[3]) + radius + 1 for b in scene.buildings):
            continue
        ground = float(scene.height(xy))
        semi = radius * rng.uniform(0.8, 1.6)
        trunk = rng.uniform(1.5, 4.0)
        trees.append([xy[0], xy[1], ground + trunk + semi, radius, semi, ground])
    scene.trees = np.array(trees, dtype=np.float64).reshape(-1, 6)
    return scene


def _terrain_hits(scene, origin, direction, step=0.25, iterations=30):
    """Ray parameter of the first terrain crossing (inf where a ray misses), by marching
    between the terrain's height bounds and bisection."""
    bound = float(np.abs(scene.amplitudes).sum())
    x0, x1, y0, y1 = scene.bounds
    corners = np.array([[x0, y0], [x0, y1], [x1, y0], [x1, y1]])
    lin = corners @ scene.slope
    z_hi, z_lo = lin.max() + bound + 0.1, lin.min() - bound - 0.1
    dz = direction[:, 2]
    t_start = (origin[:, 2] - z_hi) / -dz
    t_end = (origin[:, 2] - z_lo) / -dz
    n_steps = int(np.ceil(((z_hi - z_lo) / np.abs(dz).min()) / step)) + 1
    t_hit = np.full(len(origin), np.inf)
    lo = t_start.copy()
    pending = np.ones(len(origin), dtype=bool)

    def gap(t, idx):
        p = origin[idx] + t[:, None] * direction[idx]
        return p[:, 2] - scene.height(p[:, :2])

    prev = gap(lo, np.arange(len(origin)))
    bracket_lo = np.full(len(origin), np.nan)
    for s in range(1, n_steps + 1):
        idx = np.flatnonzero(pending)
        if len(idx) == 0:
            break
        t = np.minimum(t_start[idx] + s * step, t_end[idx])
        g = gap(t, idx)
        crossed = g <= 0
        bracket_lo[idx[crossed]] = t[crossed] - step
        t_hit[idx[crossed]] = t[crossed]
        pending[idx[crossed]] = False
        prev[idx] = g
    idx = np.flatnonzero(np.isfinite(t_hit))
    lo, hi = np.maximum(bracket_lo[idx], t_start[idx]), t_hit[idx]
    for _ in range(iterations):
        mid = (lo + hi) / 2
        below = gap(mid, idx) <= 0
        hi = np.where(below, mid, hi)
        lo = np.where(below, lo, mid)
    t_hit[idx] = hi
    return t_hit


def _building_hits(b, origin, direction):
    """Nearest hit of each ray with one building: t (inf: miss) and outward normal."""
    cx, cy, hu, hv, angle, base, eave, ridge = b
    c, s = np.cos(angle), np.sin(angle)
    axes = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # rows: local u, v, z in world
    o = (origin - [cx, cy, 0.0]) @ axes.T
    d = direction @ axes.T
    best_t = np.full(len(o), np.inf)
    best_n = np.zeros((len(o), 3))
    top = eave + base

    def roof_z(v):
        return top + ridge * (1 - np.abs(v) / hv)

    def consider(t, normal_local, ok):
        ok = ok & (t > 0) & (t < best_t)
        best_t[ok] = t[ok]
        best_n[ok] = normal_local if np.ndim(normal_local) == 1 else normal_local[ok]

    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, half in ((0, hu), (1, hv)):
            for sign in (-1.0, 1.0):
                t = (sign * half - o[:, axis]) / d[:, axis]
                p = o + t[:, None] * d
                other = 1 - axis
                ok = (np.abs(p[:, other]) <= (hv if other == 1 else hu)) & (p[:, 2] >= base)
                ok &= p[:, 2] <= (roof_z(p[:, 1]) if axis == 0 else top)
                n = np.zeros(3)
                n[axis] = sign
                consider(t, n, ok)
        if ridge == 0:
            t = (top - o[:, 2]) / d[:, 2]
            p = o + t[:, None] * d
            consider(t, np.array([0.0, 0.0, 1.0]), (np.abs(p[:, 0]) <= hu) & (np.abs(p[:, 1]) <= hv))
        else:
            for sign in (-1.0, 1.0):  # plane z = top + ridge - sign * ridge / hv * v, on the side sign * v >= 0
                normal = np.array([0.0, sign * ridge / hv, 1.0])
                normal /= np.linalg.norm(normal)
                t = (top + ridge - o[:, 2] - sign * ridge / hv * o[:, 1]) / (d[:, 2] + sign * ridge / hv * d[:, 1])
                p = o + t[:, None] * d
                consider(t, normal, (np.abs(p[:, 0]) <= hu) & (sign * p[:, 1] >= 0) & (np.abs(p[:, 1]) <= hv))
    return best_t, best_n @ axes


def _tree_hits(trees, origin, direction, rng, penetration, gap_probability):
    """Crown returns: entry into an ellipsoidal crown plus a random penetration depth, unless
    the pulse passes through a gap. Returns t, normal (at the entry point), hit tree."""
    best_t = np.full(len(origin), np.inf)
    best_n = np.zeros((len(origin), 3))
    for tx, ty, tz, radius, semi, _ in trees:
        scale = np.array([1 / radius, 1 / radius, 1 / semi])
        o = (origin - [tx, ty, tz]) * scale
        d = direction * scale
        a = np.einsum("ij,ij->i", d, d)
        b = np.einsum("ij,ij->i", o, d)
        c = np.einsum("ij,ij->i", o, o) - 1
        disc = b * b - a * c
        idx = np.flatnonzero(disc > 0)
        if len(idx) == 0:
            continue
        root = np.sqrt(disc[idx])
        t_in, t_out = (-b[idx] - root) / a[idx], (-b[idx] + root) / a[idx]
        depth = np.minimum(rng.exponential(penetration * radius, size=len(idx)), t_out - t_in)
        through = rng.random(len(idx)) < gap_probability
        t = np.where(through, np.inf, t_in + depth)
        closer = t < best_t[idx]
        sel = idx[closer]
        best_t[sel] = t[closer]
        entry = o[sel] + t_in[closer, None] * d[sel]
        n = entry * scale
        best_n[sel] = n / np.linalg.norm(n, axis=1, keepdims=True)
    return best_t


def airborne_scan(scene, *, seed=0, altitude=140.0, max_scan_angle=20.0, line_spacing=1.0, anisotropy=4.0,
                  speed=60.0, flight_y=None, range_noise=0.03, penetration=0.25, gap_probability=0.3):
    """One airborne LiDAR strip with an oscillating mirror (zigzag scanlines).

    The aircraft flies along +x at ``flight_y`` and ``altitude`` above the terrain's mean level.
    Each sweep moves the pulse across track from ``-max_scan_angle`` to ``+max_scan_angle`` or
    back (alternating scan directions), at uniform time steps; the ray stays in the plane across
    track through the sensor's position at that instant, so consecutive sweeps zigzag.

    Parameters
    ----------
    scene : AirborneScene
    seed : int, optional
        Seed of range noise and vegetation returns.
    altitude : float, optional
        Flying height in metres.
    max_scan_angle : float, optional
        Half the field of view, degrees (0 < angle < 60).
    line_spacing : float, optional
        Distance the aircraft moves during one sweep (metres): twice the mean along-track
        spacing between neighbouring scanlines is reached at the swath edges.
    anisotropy : float, optional
        Ratio of the distance between sweeps to the spacing of the points along a sweep at nadir.
    speed : float, optional
        Ground speed in m/s (sets the GPS times).
    flight_y : float, optional
        Cross-track position of the flight line (default: the middle of the scene).
    range_noise : float, optional
        Standard deviation of Gaussian noise along each ray, metres.
    penetration : float, optional
        Mean penetration of a pulse into a crown, in crown radii.
    gap_probability : float, optional
        Probability that a pulse passes through a crown to what is below it.

    Returns
    -------
    Capture
        ``kind="aerial"``, points in pulse order, ``sensor`` (n, 3) positions, ``labels`` the LAS
        class (`LAS_GROUND`, `LAS_BUILDING`, `LAS_VEGETATION`), and ``gps_time``,
        ``scan_angle``, ``scan_direction``, ``line`` per point. Pulses that leave the scene's
        bounds are dropped.
    """
    if not isinstance(scene, AirborneScene):
        raise TypeError(f"scene must be an AirborneScene, got {type(scene).__name__}")
    if not 0 < max_scan_angle < 60 or altitude <= 0 or line_spacing <= 0 or anisotropy <= 0 or speed <= 0:
        raise ValueError("need 0 < max_scan_angle < 60 and positive altitude, line_spacing, anisotropy, speed")
    if range_noise < 0 or penetration < 0 or not 0 <= gap_probability <= 1:
        raise ValueError("range_noise and penetration must be >= 0, gap_probability in [0, 1]")
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = scene.bounds
    fly_y = (y0 + y1) / 2 if flight_y is None else float(flight_y)
    theta_max = np.radians(max_scan_angle)
    nadir_spacing = line_spacing / anisotropy
    per_line = int(np.ceil(2 * altitude * np.tan(theta_max) / nadir_spacing)) + 1
    sweep_time = line_spacing / speed
    margin = altitude * np.tan(theta_max) * 0  # the flight covers the scene in x
    n_lines = int(np.ceil((x1 - x0 + 2 * margin) / line_spacing)) + 1
    line = np.repeat(np.arange(n_lines), per_line)
    fraction = np.tile(np.arange(per_line) / (per_line - 1), n_lines)
    forward = line % 2 == 0
    angle = np.where(forward, -theta_max + 2 * theta_max * fraction, theta_max - 2 * theta_max * fraction)
    gps_time = (line + fraction) * sweep_time
    sensor = np.stack([x0 - margin + speed * gps_time, np.full(len(line), fly_y),
                       np.full(len(line), altitude + float(scene.height(np.array([(x0 + x1) / 2, fly_y]))))], axis=1)
    direction = np.stack([np.zeros(len(line)), np.sin(angle), -np.cos(angle)], axis=1)

    t_ground = _terrain_hits(scene, sensor, direction)
    t_best, labels = t_ground.copy(), np.full(len(line), LAS_GROUND, dtype=np.int64)
    normals = np.zeros((len(line), 3))
    for b in scene.buildings:
        t, n = _building_hits(b, sensor, direction)
        closer = t < t_best
        t_best[closer], normals[closer], labels[closer] = t[closer], n[closer], LAS_BUILDING
    if len(scene.trees):
        # normals of crown returns: recomputed below from the entry point of the same pulse
        t_tree = _tree_hits(scene.trees, sensor, direction, np.random.default_rng([seed, 1]), penetration, gap_probability)
        closer = t_tree < t_best
        t_best[closer], labels[closer] = t_tree[closer], LAS_VEGETATION
    hit = np.isfinite(t_best)
    points = sensor + t_best[:, None] * direction
    ground = labels == LAS_GROUND
    grad = scene.gradient(points[ground, :2])
    g = np.concatenate([-grad, np.ones((len(grad), 1))], axis=1)
    normals[ground] = g / np.linalg.norm(g, axis=1, keepdims=True)
    veg = np.flatnonzero(labels == LAS_VEGETATION)
    if len(veg):
        # outward normal of the crown ellipsoid nearest to the return (its gradient there)
        trees = scene.trees
        rel = points[veg, None, :] - trees[None, :, :3]
        scaled = rel / np.stack([trees[:, 3], trees[:, 3], trees[:, 4]], axis=1)[None]
        which = np.argmin(np.einsum("ijk,ijk->ij", scaled, scaled), axis=1)
        n = scaled[np.arange(len(veg)), which] / np.stack([trees[which, 3], trees[which, 3], trees[which, 4]], axis=1)
        normals[veg] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    points = points + rng.normal(scale=range_noise, size=len(line))[:, None] * direction
    inside = hit & (points[:, 0] >= x0) & (points[:, 0] <= x1) & (points[:, 1] >= y0) & (points[:, 1] <= y1)
    return Capture(points=points[inside], normals=normals[inside], sensor=sensor[inside], kind="aerial",
                   outlier=np.zeros(int(inside.sum()), dtype=bool), labels=labels[inside],
                   gps_time=gps_time[inside], scan_angle=np.degrees(angle[inside]),
                   scan_direction=forward[inside].astype(np.uint8), line=line[inside].astype(np.int64))


# --------------------------------------------------------------------------------------------
# Terrestrial scans


@dataclass
class RoomScene:
    """A furnished room (or a street, `street_scene`), to be scanned from inside.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        Every surface in one mesh, face normals towards the room's air (the walls, floor and
        ceiling inward, the furniture outward).
    face_object : (F,) int64
        Object index of every face (0 the room's shell, then the furniture).
    names : list of str
        Name of each object index.
    size : (3,) float64
        The room's extent; its floor is at z = 0, centred on x = y = 0.
    """

    mesh: object
    face_object: np.ndarray
    names: list
    size: np.ndarray


def _placed_box(extent, centre):
    """A closed axis-aligned box (trimesh), outward, of `extent` around `centre`."""
    import trimesh

    part = trimesh.creation.box(extents=extent)
    part.apply_translation(centre)
    return part


def room_scene(*, seed=0, size=(7.0, 5.0, 2.8)):
    """A room with a table, a cupboard, a pillar, a chair and a ball, placed by `seed`.

    Parameters
    ----------
    seed : int, optional
        Seed of the furniture's positions.
    size : (3,) float, optional
        Room extent in metres (x, y, height).

    Returns
    -------
    RoomScene
    """
    import trimesh

    sx, sy, sz = (float(v) for v in size)
    if not (sx > 2 and sy > 2 and sz > 1.5):
        raise ValueError(f"size must be at least (2, 2, 1.5) metres, got {tuple(size)}")
    rng = np.random.default_rng(seed)

    shell = _placed_box((sx, sy, sz), (0.0, 0.0, sz / 2))
    shell.invert()  # faces into the room
    tx, ty = rng.uniform(0.2, 0.35) * sx, rng.uniform(0.2, 0.35) * sy
    table = trimesh.util.concatenate([_placed_box((1.6, 0.9, 0.05), (tx, ty, 0.75))] + [
        _placed_box((0.06, 0.06, 0.72), (tx + dx * 0.72, ty + dy * 0.4, 0.36)) for dx in (-1, 1) for dy in (-1, 1)])
    chair = trimesh.util.concatenate([_placed_box((0.45, 0.45, 0.05), (tx, ty - 0.8, 0.45)),
                                      _placed_box((0.45, 0.05, 0.5), (tx, ty - 1.0, 0.72))] + [
        _placed_box((0.04, 0.04, 0.43), (tx + dx * 0.2, ty - 0.8 + dy * 0.2, 0.215)) for dx in (-1, 1) for dy in (-1, 1)])
    cupboard = _placed_box((0.6, 2.0, 2.0), (-sx / 2 + 0.32, rng.uniform(-0.2, 0.2) * sy, 1.0))
    pillar = trimesh.creation.cylinder(radius=0.25, height=sz, sections=32)
    pillar.apply_translation((-rng.uniform(0.15, 0.25) * sx, -rng.uniform(0.2, 0.3) * sy, sz / 2))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.35)
    ball.apply_translation((rng.uniform(0.25, 0.35) * sx, -rng.uniform(0.25, 0.35) * sy, 0.35))
    parts = [shell, table, chair, cupboard, pillar, ball]
    names = ["room", "table", "chair", "cupboard", "pillar", "ball"]
    mesh = trimesh.util.concatenate(parts)
    face_object = np.concatenate([np.full(len(part.faces), i, dtype=np.int64) for i, part in enumerate(parts)])
    return RoomScene(mesh, face_object, names, np.array([sx, sy, sz]))


def street_scene(*, seed=0, length=120.0, width=24.0):
    """A street: the road and pavements, buildings along both sides, parked cars and poles,
    placed by `seed` (the scene of a rotating LiDAR on a car, or a tripod on the pavement).

    Parameters
    ----------
    seed : int, optional
    length, width : float, optional
        Extent of the street along x and the distance between the building fronts, metres.

    Returns
    -------
    RoomScene
        Its ``names`` are ``ground``, ``buildings``, ``cars``, ``poles``; ``size`` the extent
        (length, width between the fronts, the tallest building); the ground's top is z = 0.
    """
    import trimesh

    if not (length > 10 and width > 6):
        raise ValueError(f"length and width must be above 10 and 6 metres, got {length}, {width}")
    rng = np.random.default_rng(seed)

    ground = _placed_box((length, width + 20.0, 0.2), (0.0, 0.0, -0.1))
    buildings, tallest = [], 0.0
    for side in (-1, 1):
        x = -length / 2
        while x < length / 2 - 4:
            frontage, height = rng.uniform(8, 16), rng.uniform(6, 18)
            frontage = min(frontage, length / 2 - x)
            buildings.append(_placed_box((frontage - 1.0, 10.0, height), (x + frontage / 2, side * (width / 2 + 5.0), height / 2)))
            tallest = max(tallest, height)
            x += frontage
    cars = [_placed_box((4.2, 1.8, 1.5), (rng.uniform(-0.35, 0.35) * length, rng.choice([-1, 1]) * (width / 2 - 2.5), 0.75))
            for _ in range(6)]
    poles = []
    for i in range(8):
        pole = trimesh.creation.cylinder(radius=0.15, height=6.0, sections=16)
        pole.apply_translation((-0.38 * length + i * 0.1 * length, rng.choice([-1, 1]) * (width / 2 - 0.8), 3.0))
        poles.append(pole)
    groups = [[ground], buildings, cars, poles]
    parts = [part for group in groups for part in group]
    face_object = np.concatenate([np.full(len(part.faces), g, dtype=np.int64)
                                  for g, group in enumerate(groups) for part in group])
    return RoomScene(trimesh.util.concatenate(parts), face_object, ["ground", "buildings", "cars", "poles"],
                     np.array([length, width, tallest]))


def _cast_rays(origin, directions, vertices, faces, budget=4_000_000):
    """Nearest hit of each ray from `origin` along `directions` (m, 3): ``(distance (m,),
    face (m,))``, face -1 where nothing is hit. Moller-Trumbore against every triangle, in
    chunks of rays of about `budget` ray-triangle pairs (the scenes here have hundreds)."""
    v0 = vertices[faces[:, 0]]
    e1, e2 = vertices[faces[:, 1]] - v0, vertices[faces[:, 2]] - v0
    s = origin - v0
    q = np.cross(s, e1)
    e2q = np.einsum("tk,tk->t", e2, q)
    distance = np.full(len(directions), np.inf)
    face = np.full(len(directions), -1, dtype=np.int64)
    step = max(1, budget // max(len(faces), 1))
    for start in range(0, len(directions), step):
        d = directions[start:start + step]
        p = np.cross(d[:, None, :], e2[None, :, :])
        det = np.einsum("ctk,tk->ct", p, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inverse = np.where(np.abs(det) > 1e-12, 1.0 / det, np.nan)
            u = np.einsum("ctk,tk->ct", p, s) * inverse
            v = (d @ q.T) * inverse
            t = e2q[None, :] * inverse
            hit = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
        t = np.where(hit, t, np.inf)
        nearest = np.argmin(t, axis=1)
        best = t[np.arange(len(d)), nearest]
        distance[start:start + step] = best
        face[start:start + step] = np.where(np.isfinite(best), nearest, -1)
    return distance, face


def terrestrial_scan(scene, station, *, step_deg=0.4, elevation_deg=(-60.0, 80.0), range_noise=0.002, seed=0,
                     scanner_coordinates=True):
    """One panoramic scan from a tripod: rays on a lattice of azimuth and elevation.

    A terrestrial scanner turns through 360 degrees of azimuth and sweeps its beam over a
    range of elevations in equal steps, measuring the range along each ray (noise along the
    ray); the points are in its own coordinates (scanner at the origin) unless asked otherwise.

    Parameters
    ----------
    scene : RoomScene or trimesh.Trimesh
        What is scanned (face normals towards the air, as `room_scene` has them).
    station : (3,) float
        Scanner position in the scene.
    step_deg : float, optional
        Angular step in azimuth and elevation, degrees.
    elevation_deg : (2,) float, optional
        Lowest and highest elevation, degrees (the tripod hides the floor below it).
    range_noise : float, optional
        Standard deviation of the range, metres.
    seed : int, optional
    scanner_coordinates : bool, optional
        Points relative to the scanner (True, as a scanner writes them) or in the scene.

    Returns
    -------
    Capture
        ``kind`` ``"rgbd"`` (judged as facing the sensor), ``sensor`` the scanner position in the
        returned coordinates, ``labels`` the object hit (`RoomScene.face_object`; -1 for a bare
        mesh), ``pixel`` each point's (elevation row, azimuth column) in the lattice.
    """
    mesh = getattr(scene, "mesh", scene)
    station = np.asarray(station, dtype=np.float64)
    if station.shape != (3,) or not np.all(np.isfinite(station)):
        raise ValueError(f"station must be a finite (3,) position, got {station!r}")
    low, high = (float(v) for v in elevation_deg)
    if not (float(step_deg) > 0 and -90.0 <= low < high <= 90.0):
        raise ValueError("step_deg must be positive and elevation_deg an increasing pair within [-90, 90]")
    rng = np.random.default_rng(seed)
    azimuth = np.radians(np.arange(0.0, 360.0, float(step_deg)))
    elevation = np.radians(np.arange(low, high + 1e-9, float(step_deg)))
    column, row = np.meshgrid(np.arange(len(azimuth)), np.arange(len(elevation)))
    a, e = azimuth[column.ravel()], elevation[row.ravel()]
    directions = np.c_[np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]
    distance, face = _cast_rays(station, directions, np.asarray(mesh.vertices, dtype=np.float64),
                                np.asarray(mesh.faces, dtype=np.int64))
    hit = face >= 0
    ranges = distance[hit] + rng.normal(0.0, float(range_noise), int(hit.sum()))
    points = directions[hit] * ranges[:, None] + (0.0 if scanner_coordinates else station)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[face[hit]]
    face_object = getattr(scene, "face_object", None)
    labels = face_object[face[hit]] if face_object is not None else np.full(int(hit.sum()), -1, dtype=np.int64)
    return Capture(points=points, normals=normals, sensor=np.zeros(3) if scanner_coordinates else station.copy(),
                   kind="rgbd", outlier=np.zeros(len(points), dtype=bool), labels=labels,
                   pixel=np.c_[row.ravel()[hit], column.ravel()[hit]].astype(np.int64))


# --------------------------------------------------------------------------------------------
# Scores


def _rows(value, name):
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {array.shape}")
    return array


def judged_mask(reference_normals, points, kind, sensor=None, *, aerial_deg=45.0, rgbd_deg=70.0):
    """Points whose side the capture implies (the README's judged set).

    Parameters
    ----------
    reference_normals : (n, 3) float
        Unoriented normals (or the truth) that decide which points are judged; give every
        method the same ones so that all are judged on the same points.
    points : (n, 3) float
    kind : {"aerial", "rgbd"}
    sensor : (3,) or (n, 3) float, optional
        The camera position(s); required for ``"rgbd"``.
    aerial_deg, rgbd_deg : float, optional
        Aerial: judged within this angle of vertical; RGB-D: within this angle of the view ray.

    Returns
    -------
    judged : (n,) bool
    truth : (n, 3) float64
        Unit direction each judged point should face: +z (aerial) or towards the sensor.
    """
    ref = _rows(reference_normals, "reference_normals")
    points = _rows(points, "points")
    if len(ref) != len(points):
        raise ValueError(f"reference_normals has {len(ref)} rows but points has {len(points)}")
    ref = ref / np.maximum(np.linalg.norm(ref, axis=1, keepdims=True), 1e-300)
    if kind == "aerial":
        truth = np.tile([0.0, 0.0, 1.0], (len(points), 1))
        limit = np.cos(np.radians(aerial_deg))
    elif kind == "rgbd":
        if sensor is None:
            raise ValueError("an rgbd capture needs the sensor (camera) position")
        sensor = np.asarray(sensor, dtype=np.float64)
        if sensor.shape not in ((3,), (len(points), 3)):
            raise ValueError(f"sensor must have shape (3,) or ({len(points)}, 3), got {sensor.shape}")
        truth = sensor - points
        truth /= np.maximum(np.linalg.norm(truth, axis=1, keepdims=True), 1e-300)
        limit = np.cos(np.radians(rgbd_deg))
    else:
        raise ValueError(f"kind must be 'aerial' or 'rgbd', got {kind!r}")
    judged = np.abs(np.einsum("ij,ij->i", ref, truth)) >= limit
    return judged, truth


def judged_score(normals, reference_normals, sensor, points, kind):
    """Score oriented normals on the points whose side a real capture implies.

    Follows ``/work/shared/real/README.md``: on an aerial capture, points whose reference
    normal is within 45 degrees of vertical must face +z; on an RGB-D frame, points whose
    reference normal is at most 70 degrees off the view ray must face the camera.

    Parameters
    ----------
    normals : (n, 3) float
        The oriented normals to score.
    reference_normals : (n, 3) float
        Unoriented normals or the truth: which points are judged (see `judged_mask`).
    sensor : (3,) or (n, 3) float or None
        Camera position(s) for ``"rgbd"``; ignored for ``"aerial"``.
    points : (n, 3) float
    kind : {"aerial", "rgbd"}

    Returns
    -------
    dict
        ``outward``: share of judged points facing the implied side; ``sign_free``:
        ``max(outward, 1 - outward)`` (for methods that cannot know the side); ``judged``:
        how many points were judged.
    """
    normals = _rows(normals, "normals")
    judged, truth = judged_mask(reference_normals, points, kind, sensor)
    if len(normals) != len(judged):
        raise ValueError(f"normals has {len(normals)} rows but points has {len(judged)}")
    if not judged.any():
        raise ValueError("no point is judged: no surface faces the sensor clearly")
    outward = float(np.mean(np.einsum("ij,ij->i", normals[judged], truth[judged]) > 0))
    return {"outward": outward, "sign_free": max(outward, 1 - outward), "judged": int(judged.sum())}


def truth_score(normals, capture, *, include_outliers=False):
    """Share of points whose normal agrees in sign with the capture's true normals.

    Parameters
    ----------
    normals : (n, 3) float
    capture : Capture
    include_outliers : bool, optional
        Score the mixed-pixel outliers too (their truth is the surface behind them).

    Returns
    -------
    dict
        ``outward`` and ``sign_free`` shares, and ``scored`` (how many points).
    """
    normals = _rows(normals, "normals")
    if len(normals) != len(capture.points):
        raise ValueError(f"normals has {len(normals)} rows but the capture has {len(capture.points)}")
    keep = np.ones(len(normals), dtype=bool) if include_outliers else ~capture.outlier
    outward = float(np.mean(np.einsum("ij,ij->i", normals[keep], capture.normals[keep]) > 0))
    return {"outward": outward, "sign_free": max(outward, 1 - outward), "scored": int(keep.sum())}

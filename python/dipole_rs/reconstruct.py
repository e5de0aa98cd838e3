"""Surface reconstruction from an oriented cloud: screened Poisson through PyMeshLab.

PyMeshLab (``pip install "dipole-rs[mesh]"``) runs Kazhdan and Hoppe's screened Poisson
reconstruction (2013). Poisson always returns a closed surface, so where the cloud is open (a
scan of one side, a missing bottom) it adds a smooth, unsupported shell. Each output vertex
carries Poisson's sampling-density estimate, in octree levels (log base 4 of the samples per
unit area, roughly); the shell lies far from the samples, where that density is low, and is
trimmed away.

How far below the typical density to cut was measured on clouds sampled from the repository's
meshes (Chamfer distance to the true mesh, 15k points, clean and 0.3%/0.6% noise with tenfold
density changes): a fixed quantile, as in Open3D's tutorial, cannot serve both kinds of cloud
(a quantile that removes the shell of an open cloud, 5-10% of the vertices, cuts holes in a
closed one, where every vertex is supported), while a cut at a fixed number of levels below
the median vertex density does: 1.25 levels (about 5.6 times sparser than the median) removed
the shells of the open clouds and left the closed ones nearly whole.
"""

from __future__ import annotations

import math

import numpy as np

from ._interop import as_points_and_normals
from ._validate import non_negative_float, positive_int

__all__ = ["reconstruct", "default_depth"]

#: Octree depths accepted by `reconstruct` (PoissonRecon's memory grows about 4x a level).
MIN_DEPTH, MAX_DEPTH = 2, 14

_INSTALL_HINT = 'pip install "dipole-rs[mesh]"'


def _pymeshlab():
    try:
        import pymeshlab
    except ImportError as exc:
        raise ImportError(
            f"dipole_rs.reconstruct needs PyMeshLab for screened Poisson reconstruction: {_INSTALL_HINT} "
            f"({exc})"
        ) from exc
    return pymeshlab


def default_depth(n_points):
    """Octree depth `reconstruct` uses for a cloud of ``n_points`` points.

    ``clip(round(log4(n)) + 1, 6, 10)``: a surface sampled by n points has about n / 4^d
    points a leaf at depth d when the octree is fitted to it, so ``log4(n)`` gives about one
    point a leaf and one more level resolves detail finer than the spacing (Poisson's
    screening keeps it from overfitting noise). 10k-20k points -> 8, 100k -> 9, 1M -> 10.

    Parameters
    ----------
    n_points : int

    Returns
    -------
    int
    """
    n_points = max(int(n_points), 1)
    return int(np.clip(round(math.log(n_points, 4)) + 1, 6, 10))


def reconstruct(
    points,
    normals=None,
    *,
    depth=None,
    trim=1.25,
    point_weight=4.0,
    samples_per_node=1.5,
    threads=None,
    orient_options=None,
):
    """A triangle mesh of the surface the cloud samples (screened Poisson, trimmed).

    Parameters
    ----------
    points : (n, 3) array_like of float, Open3D PointCloud, trimesh PointCloud or Trimesh
        The cloud (see `dipole_rs.orient` for what is accepted). An Open3D cloud's normals are
        used when it has them and `normals` is not given (they must then be oriented).
    normals : (n, 3) array_like of float, optional
        Oriented normals (outward). None orients the cloud first with `dipole_rs.orient`.
        Their lengths are ignored (they are normalised); zero-length normals are an error.
    depth : int, optional
        Octree depth, 2-14; each level halves the smallest feature resolved and roughly
        quadruples time and memory. None (default) picks it from the point count
        (`default_depth`: 8 for 10k-20k points, 10 at most).
    trim : float or None, optional
        Remove the unsupported shell: vertices whose Poisson density is more than `trim`
        octree levels below the median vertex density are dropped, with the faces that use
        them (1.25, the default, is about 5.6 times sparser than the median; see the module
        notes). 0 or None keeps the closed Poisson surface.
    point_weight : float, optional
        Screening weight (PoissonRecon's ``--pointWeight``, 4 by default): how strongly the
        surface is pulled through the points rather than smoothed.
    samples_per_node : float, optional
        Minimum samples per octree leaf (``--samplesPerNode``); raise it (5-20) for noisy
        clouds to smooth more.
    threads : int, optional
        Worker threads for PoissonRecon (OpenMP). None (default) uses one: its workers
        spin-wait, and on a machine whose CPUs are busy with other work two threads were
        measured ten times slower than one (73 s against 7.5 s for 15k points); pass more on
        a machine of your own.
    orient_options : dict, optional
        Keyword arguments for `dipole_rs.orient` when `normals` is None (``k``, ``network``).

    Returns
    -------
    trimesh.Trimesh
        Vertices ``(m, 3)`` float64 in the input's coordinates, faces ``(f, 3)`` int64 wound
        so that face normals point the way the input normals do (outward). The Poisson
        density of each vertex is in ``mesh.vertex_attributes["poisson_density"]``
        (``(m,)`` float64) and the depth used in ``mesh.metadata["poisson_depth"]``.

    Raises
    ------
    ImportError
        PyMeshLab is not installed (``pip install "dipole-rs[mesh]"``).
    TypeError, ValueError
        Bad points, normals or options (the message names the argument).
    DipoleRsError
        Fewer than 3 points, all points coincide, or Poisson produced no surface.

    Examples
    --------
    A sphere of 3000 points; the mesh is closed, outward and close to the unit sphere:

    >>> import numpy as np, dipole_rs
    >>> i = np.arange(3000) + 0.5
    >>> z = 1 - 2 * i / 3000
    >>> t = np.pi * (3 - 5 ** 0.5) * i
    >>> points = np.c_[np.sqrt(1 - z * z) * np.cos(t), np.sqrt(1 - z * z) * np.sin(t), z]
    >>> mesh = dipole_rs.reconstruct(points, points, depth=6)  # normals given: no orient call
    >>> bool(mesh.is_watertight), bool(mesh.volume > 0)
    (True, True)
    >>> radius = np.linalg.norm(mesh.vertices, axis=1)
    >>> bool(np.all(np.abs(radius - 1) < 0.02))
    True

    Without normals the cloud is oriented first (here: the network-free rule, for speed):

    >>> mesh = dipole_rs.reconstruct(points, orient_options={"network": False})
    >>> bool(mesh.volume > 0)
    True
    """
    from ._core import DipoleRsError

    points, normals = as_points_and_normals(points, normals)
    if depth is not None:
        depth = positive_int(depth, "depth", minimum=MIN_DEPTH, maximum=MAX_DEPTH)
    trim = 0.0 if trim is None else non_negative_float(trim, "trim")
    point_weight = non_negative_float(point_weight, "point_weight")
    samples_per_node = non_negative_float(samples_per_node, "samples_per_node")
    if samples_per_node < 1:
        raise ValueError(f"samples_per_node must be >= 1, got {samples_per_node}")
    threads = 1 if threads is None else positive_int(threads, "threads", maximum=1024)
    if orient_options is not None and not isinstance(orient_options, dict):
        raise TypeError(f"orient_options must be a dict of dipole_rs.orient arguments, got {orient_options!r:.60}")
    if orient_options and normals is not None:
        raise ValueError("orient_options is only used when normals is None (the cloud is oriented first)")
    if len(points) < 3:
        raise DipoleRsError(f"reconstruct needs at least 3 points, got {len(points)}")
    pymeshlab = _pymeshlab()  # before the (slower) orientation, so a missing extra fails fast

    if normals is None:
        from .pipeline import orient

        normals = orient(points, **(orient_options or {}))
    normals = np.asarray(normals, dtype=np.float64)
    length = np.linalg.norm(normals, axis=1)
    zero = ~(length > 0)
    if zero.any():
        raise ValueError(
            f"normals: {int(zero.sum())} row(s) have zero length; the first is index {int(np.argmax(zero))}"
        )
    normals = normals / length[:, None]

    # MeshLab stores coordinates in float32: work in a centred unit frame so that a scan far
    # from the origin (say at 1e6 m) keeps its detail, and map the result back in float64.
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = (lo + hi) / 2
    scale = float(np.max(hi - lo)) / 2
    if not scale > 0:
        raise DipoleRsError("reconstruct: all points coincide")
    local = (points - centre) / scale
    if depth is None:
        depth = default_depth(len(points))

    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(vertex_matrix=local, v_normals_matrix=normals))
    try:
        mesh_set.generate_surface_reconstruction_screened_poisson(
            depth=depth, pointweight=point_weight, samplespernode=samples_per_node,
            threads=threads, preclean=True,
        )
    except pymeshlab.PyMeshLabException as exc:
        raise DipoleRsError(f"screened Poisson reconstruction failed: {exc}") from None
    result = mesh_set.current_mesh()
    vertices = np.asarray(result.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(result.face_matrix(), dtype=np.int64)
    density = (np.asarray(result.vertex_scalar_array(), dtype=np.float64)
               if result.has_vertex_scalar() else np.zeros(len(vertices)))
    if len(faces) == 0:
        raise DipoleRsError(f"screened Poisson produced no surface from {len(points)} points (depth {depth})")
    if trim > 0:
        vertices, faces, density = _trim(vertices, faces, density, trim)
        if len(faces) == 0:
            raise DipoleRsError(
                f"trimming at {trim} levels below the median density removed the whole surface; "
                "lower trim or pass trim=0"
            )

    import trimesh

    mesh = trimesh.Trimesh(vertices * scale + centre, faces, process=False)
    mesh.vertex_attributes["poisson_density"] = density
    mesh.metadata["poisson_depth"] = depth
    return mesh


def _trim(vertices, faces, density, levels):
    """Drop vertices more than ``levels`` below the median density, the faces that use them
    and any vertex left unreferenced; indices are renumbered in order."""
    keep_vertex = density >= np.median(density) - levels
    faces = faces[keep_vertex[faces].all(axis=1)]
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    new_index = np.cumsum(used) - 1
    return vertices[used], new_index[faces], density[used]

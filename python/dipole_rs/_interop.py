"""Point clouds as people have them: numpy arrays, lists, Open3D and trimesh objects.

Nothing here imports Open3D or trimesh: objects are recognised by what they offer (duck
typing), so an Open3D cloud is accepted even on a machine where ``import open3d`` would fail,
and tests can use small stand-ins.

* Open3D ``geometry.PointCloud``: ``.points`` (and ``.normals`` when ``has_normals()``).
* Open3D tensor ``t.geometry.PointCloud``: ``.point["positions"]`` (and ``["normals"]``).
* trimesh ``PointCloud`` / ``Trimesh`` (or anything with ``.vertices``): the vertices only.
  A mesh's vertex normals are derived from its faces, so they are not taken as input normals;
  pass them explicitly to orient those instead.
* Anything else (arrays, lists, ...) is passed through unchanged to the usual checks.
"""

from __future__ import annotations

import numpy as np

from ._validate import as_rows

__all__ = ["as_points_and_normals", "orient_open3d"]


def _type_name(obj):
    kind = type(obj)
    return f"{kind.__module__}.{kind.__qualname__}" if kind.__module__ != "builtins" else kind.__qualname__


def _to_numpy(value, what, obj):
    """``np.asarray`` of an attribute of ``obj``, or a TypeError that names both."""
    if hasattr(value, "numpy") and callable(value.numpy):  # Open3D core.Tensor, torch tensors
        try:
            value = value.numpy()
        except Exception as exc:  # noqa: BLE001 - e.g. a tensor on a GPU
            raise TypeError(f"cannot read {what} of {_type_name(obj)} as a numpy array: {exc}") from None
    try:
        return np.asarray(value)
    except Exception as exc:  # noqa: BLE001 - a broken __array__ or a ragged container
        raise TypeError(f"cannot read {what} of {_type_name(obj)} as a numpy array: {exc}") from None


def _has_normals(obj):
    """Whether an Open3D-like cloud carries normals (``has_normals()``, else a non-empty
    ``.normals``)."""
    test = getattr(obj, "has_normals", None)
    if callable(test):
        try:
            return bool(test())
        except Exception:  # noqa: BLE001 - fall back to looking at the attribute
            pass
    normals = getattr(obj, "normals", None)
    try:
        return normals is not None and len(normals) > 0
    except TypeError:
        return False


def _split(obj):
    """``(points, normals or None, what)`` from a known cloud object, or None for plain data."""
    if isinstance(obj, (np.ndarray, list, tuple, str, bytes)) or obj is None:
        return None
    # Open3D legacy geometry.PointCloud (also trimesh.PointCloud has no `.points`).
    if hasattr(obj, "points") and not hasattr(obj, "vertices"):
        points = _to_numpy(obj.points, ".points", obj)
        normals = _to_numpy(obj.normals, ".normals", obj) if _has_normals(obj) else None
        return points, normals, f"{_type_name(obj)}.points"
    # Open3D tensor t.geometry.PointCloud: attributes live in a TensorMap `.point`.
    point_map = _tensor_point_map(obj)
    if point_map is not None:
        points = _to_numpy(point_map["positions"], '.point["positions"]', obj)
        normals = None
        if "normals" in point_map:
            normals = _to_numpy(point_map["normals"], '.point["normals"]', obj)
        return points, normals, f'{_type_name(obj)}.point["positions"]'
    # trimesh PointCloud / Trimesh (and other mesh types with vertices).
    if hasattr(obj, "vertices"):
        return _to_numpy(obj.vertices, ".vertices", obj), None, f"{_type_name(obj)}.vertices"
    return None


def _tensor_point_map(obj):
    """The TensorMap ``.point`` of an Open3D tensor cloud that holds ``"positions"``, else None."""
    point_map = getattr(obj, "point", None)
    if point_map is None or hasattr(obj, "vertices") or not (
            hasattr(point_map, "__contains__") and hasattr(point_map, "__getitem__")):
        return None
    try:
        return point_map if "positions" in point_map else None
    except Exception:  # noqa: BLE001
        return None


def as_points_and_normals(obj, normals=None):
    """The points (and normals) of any supported cloud, checked.

    Parameters
    ----------
    obj : (n, 3) array_like of float, Open3D PointCloud, trimesh PointCloud or Trimesh
        The cloud. Arrays and nested lists of any real dtype are accepted as for `orient`;
        an Open3D cloud gives its ``points`` (and its ``normals`` when it has them), a trimesh
        object its ``vertices`` (never its face-derived vertex normals).
    normals : (n, 3) array_like of float, optional
        Normals to use; they take precedence over any normals the object carries.

    Returns
    -------
    points : (n, 3) float64
        C-contiguous, finite.
    normals : (n, 3) float64 or None
        The given normals, else the object's own, else None.

    Raises
    ------
    TypeError
        Not a numeric array or a recognised cloud object, or its data cannot be read.
    ValueError
        Wrong shapes, NaN/inf values, or normals whose row count differs from the points'.

    Examples
    --------
    >>> import numpy as np
    >>> class FakeOpen3DCloud:  # what open3d.geometry.PointCloud offers
    ...     points = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    ...     normals = []
    ...     def has_normals(self):
    ...         return len(self.normals) > 0
    >>> points, normals = as_points_and_normals(FakeOpen3DCloud())
    >>> points.shape, points.dtype, normals
    ((3, 3), dtype('float64'), None)
    """
    split = _split(obj)
    if split is None:
        points = as_rows(obj, "points")
        own_normals, what = None, "points"
    else:
        raw_points, own_normals, what = split
        points = as_rows(raw_points, what)
    if normals is None and own_normals is not None and len(own_normals) == 0:
        own_normals = None
    chosen, normals_name = (normals, "normals") if normals is not None else (own_normals, f"normals of {what}")
    if chosen is None:
        return points, None
    chosen = as_rows(chosen, normals_name)
    if len(chosen) != len(points):
        raise ValueError(f"{normals_name} has {len(chosen)} rows but {what} has {len(points)}")
    return points, chosen


def orient_open3d(pcd, **kwargs):
    """Orient an Open3D point cloud's normals in place and return the cloud.

    The cloud's existing normals (from ``estimate_normals``, say) are oriented when it has
    them (their sign is ignored); otherwise `dipole_rs.orient` estimates them. Open3D is not
    imported: the new normals are stored in the container type of ``pcd.points``
    (``open3d.utility.Vector3dVector``), or for a tensor cloud as ``pcd.point["normals"]``, a
    tensor of the type and dtype of ``pcd.point["positions"]``.

    Parameters
    ----------
    pcd : open3d.geometry.PointCloud or open3d.t.geometry.PointCloud
        The cloud; its normals are replaced by ``(n, 3)`` unit normals, outward (float64; a
        tensor cloud's float32 unless its positions are float64).
    **kwargs
        Passed to `dipole_rs.orient` (``k``, ``network``, ...).

    Returns
    -------
    open3d.geometry.PointCloud
        ``pcd`` itself.

    Raises
    ------
    TypeError
        `pcd` is not an Open3D-style cloud (no ``points`` / ``normals`` attributes, nor a
        ``point`` map with ``"positions"``).
    ValueError, DipoleRsError
        As for `dipole_rs.orient`.

    Examples
    --------
    A stand-in with the two attributes this function uses (a real
    ``open3d.geometry.PointCloud`` works the same way):

    >>> import numpy as np, dipole_rs
    >>> class Vector3dVector(list):  # open3d.utility.Vector3dVector stores rows of 3 floats
    ...     def __init__(self, rows=()):
    ...         super().__init__(map(tuple, np.asarray(rows, dtype=float).reshape(-1, 3)))
    >>> class PointCloud:
    ...     def __init__(self, points):
    ...         self.points, self.normals = Vector3dVector(points), Vector3dVector()
    ...     def has_normals(self):
    ...         return len(self.normals) > 0
    >>> i = np.arange(2000) + 0.5
    >>> z = 1 - 2 * i / 2000
    >>> t = np.pi * (3 - 5 ** 0.5) * i
    >>> sphere = np.c_[np.sqrt(1 - z * z) * np.cos(t), np.sqrt(1 - z * z) * np.sin(t), z]
    >>> pcd = dipole_rs.orient_open3d(PointCloud(sphere), network=False)
    >>> normals = np.asarray(pcd.normals)
    >>> normals.shape, bool(np.all(np.sum(normals * sphere, axis=1) > 0))  # all outward
    ((2000, 3), True)
    """
    tensor_map = None if hasattr(pcd, "points") else _tensor_point_map(pcd)
    if tensor_map is None and not (hasattr(pcd, "points") and hasattr(pcd, "normals")):
        raise TypeError(
            "orient_open3d needs an open3d.geometry.PointCloud (with .points and .normals) or an "
            f'open3d.t.geometry.PointCloud (with .point["positions"]), got {_type_name(pcd)}'
        )
    from .pipeline import orient

    points, normals = as_points_and_normals(pcd)
    oriented = orient(points, normals, **kwargs)
    if tensor_map is not None:
        # A tensor cloud: normals of the positions' tensor type and dtype (float32 or float64).
        positions = tensor_map["positions"]
        dtype = np.float64 if _to_numpy(positions, '.point["positions"]', pcd).dtype == np.float64 else np.float32
        try:
            tensor_map["normals"] = type(positions)(np.ascontiguousarray(oriented, dtype=dtype))
        except Exception as exc:  # noqa: BLE001 - a tensor type that cannot be built from numpy
            raise TypeError(f"cannot store normals on {_type_name(pcd)}: {exc}") from None
        return pcd
    values = np.ascontiguousarray(oriented, dtype=np.float64)
    container = type(pcd.points)
    try:
        pcd.normals = container(values)
    except Exception:  # noqa: BLE001 - .points is not a Vector3dVector: ask Open3D itself
        try:
            import open3d
        except ImportError as exc:
            raise TypeError(
                f"cannot store normals on {_type_name(pcd)}: its .points container {_type_name(pcd.points)} "
                f"does not accept an (n, 3) array and open3d is not importable ({exc})"
            ) from None
        pcd.normals = open3d.utility.Vector3dVector(values)
    return pcd

"""NumPy files: NPY, an (n, 3) or (n, 6) array (x y z [nx ny nz]); NPZ, named arrays.

An NPZ cloud holds ``points`` (n, 3), optionally ``normals`` (n, 3), and any other array:
1-D arrays of length n are per-point properties, the rest are kept in ``meta["npz"]`` and
written back with ``like=``. Pickled object arrays are refused (``allow_pickle=False``).
"""

from __future__ import annotations

import math
import os
import zipfile
import zlib

import numpy as np

from ._common import NORMAL_NAMES, PointCloud, PointCloudFormatError, first_line

_RESERVED = ("points", "normals")


def _numeric(path, what, array, shape_text):
    if array.dtype.kind not in "iuf":
        raise PointCloudFormatError(path, f"{what} must be a numeric {shape_text} array, got "
                                          f"dtype {array.dtype}")


def _cloud(path, array, fmt, what):
    """(points, properties, coord dtype) from an (n, 3) or (n, 6) array."""
    if array.ndim != 2 or array.shape[1] not in (3, 6):
        raise PointCloudFormatError(path, f"{what} must have shape (n, 3) or (n, 6), got "
                                          f"{array.shape}")
    _numeric(path, what, array, "(n, 3) or (n, 6)")
    points = np.ascontiguousarray(array[:, :3], dtype=np.float64)
    properties = {}
    if array.shape[1] == 6:
        properties = {name: np.ascontiguousarray(array[:, 3 + j])
                      for j, name in enumerate(NORMAL_NAMES)}
    return points, properties, array.dtype.newbyteorder("=")


def read_npy(path):
    """Read an NPY file holding an (n, 3) or (n, 6) numeric array.

    Returns
    -------
    PointCloud
        ``points`` (n, 3) float64; columns 3-5, when present, as properties nx, ny, nz.
    """
    _check_npy_size(path)
    try:
        with open(path, "rb") as f:  # numpy leaves its own handle open when a load fails
            array = np.load(f, allow_pickle=False)
    except (OSError, MemoryError) as error:
        if isinstance(error, OSError) and error.errno is None:  # numpy's "failed to interpret"
            raise PointCloudFormatError(path, f"not a readable NPY file: {first_line(error)}") \
                from error
        raise
    except Exception as error:  # ValueError: bad header, truncated data, pickled objects
        raise PointCloudFormatError(path, f"not a readable NPY file: {first_line(error)}") \
            from error
    points, properties, dtype = _cloud(path, array, "npy", "the array")
    _check_finite(path, points)
    return PointCloud(points, properties, "npy", np.dtype(dtype))


def _check_npy_size(path):
    """Reject a header whose shape needs more bytes than the file has (before numpy allocates)."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                return  # a newer header: numpy checks it itself
        except Exception as error:  # ValueError: bad magic, unparsable header dictionary
            raise PointCloudFormatError(path, f"not a readable NPY file: {first_line(error)}") \
                from error
        offset = f.tell()
    if dtype.hasobject:
        raise PointCloudFormatError(path, "NPY array holds Python objects (pickled), not "
                                          "numbers")
    needed = math.prod(shape) * dtype.itemsize
    if offset + needed > size:
        raise PointCloudFormatError(path, f"file is truncated: an array of shape {shape} "
                                          f"({dtype}) needs {needed} bytes from byte {offset} "
                                          f"but only {size - offset} remain", byte=offset)


def _check_finite(path, points):
    if not np.all(np.isfinite(points)):
        row = int(np.flatnonzero(~np.all(np.isfinite(points), axis=1))[0])
        raise PointCloudFormatError(path, "non-finite coordinates", vertex=row)


def read_npz(path):
    """Read an NPZ file with a ``points`` (n, 3) array and optional ``normals`` (n, 3).

    Returns
    -------
    PointCloud
        ``points`` (n, 3) float64; ``normals`` as properties nx, ny, nz; every other 1-D array
        of length n as a property; other arrays in ``meta["npz"]["extra"]``.
    """
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (MemoryError, PermissionError, FileNotFoundError, IsADirectoryError):
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error,
            NotImplementedError, RuntimeError) as error:
        raise PointCloudFormatError(path, f"not a readable NPZ file: {first_line(error)}") \
            from error
    if "points" not in arrays:
        raise PointCloudFormatError(path, "NPZ file has no 'points' array (arrays: "
                                          f"{', '.join(sorted(arrays)) or 'none'})")
    array = arrays["points"]
    if array.ndim != 2 or array.shape[1] != 3:
        raise PointCloudFormatError(path, f"'points' must have shape (n, 3), got {array.shape}")
    _numeric(path, "'points'", array, "(n, 3)")
    points = np.ascontiguousarray(array, dtype=np.float64)
    _check_finite(path, points)
    n = len(points)
    properties, extra = {}, {}
    if "normals" in arrays:
        normals = arrays["normals"]
        if normals.shape != (n, 3):
            raise PointCloudFormatError(path, f"'normals' must have shape ({n}, 3), got "
                                              f"{normals.shape}")
        _numeric(path, "'normals'", normals, "(n, 3)")
        properties = {name: np.ascontiguousarray(normals[:, j])
                      for j, name in enumerate(NORMAL_NAMES)}
    for name, values in arrays.items():
        if name in _RESERVED:
            continue
        if values.shape == (n,):
            properties[name] = values
        else:
            extra[name] = values
    return PointCloud(points, properties, "npz", np.dtype(array.dtype.newbyteorder("=")),
                      meta={"npz": {"extra": extra}})


def writer_npy(points, normals, coord_dtype):
    """A ``write(file)`` function for NPY: (n, 6) ``x y z nx ny nz`` or (n, 3) in `coord_dtype`.

    NPY holds one array, so properties are not written (use NPZ for them).
    """
    dtype = np.dtype(coord_dtype)
    array = points.astype(dtype) if normals is None else \
        np.column_stack([points, normals]).astype(dtype)

    def write(f):
        np.save(f, array, allow_pickle=False)
    return write


def writer_npz(points, normals, properties, like, coord_dtype):
    """A ``write(file)`` function for NPZ: ``points``, ``normals`` (float32), properties.

    Arrays `like` kept in ``meta["npz"]`` that are not per-point are written back too.
    """
    arrays = {}
    if like is not None and "npz" in like.meta:
        arrays.update(like.meta["npz"]["extra"])
    for name, values in properties.items():
        if name in _RESERVED or name in NORMAL_NAMES:
            continue
        arrays[name] = values
    arrays["points"] = points.astype(np.dtype(coord_dtype))
    if normals is not None:
        with np.errstate(over="ignore"):
            arrays["normals"] = np.asarray(normals, dtype=np.float32)

    def write(f):
        np.savez(f, **arrays)
    return write

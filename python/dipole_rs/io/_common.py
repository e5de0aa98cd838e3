"""Shared pieces of `dipole_rs.io`: the `PointCloud` record, the format error, atomic writes.

Every reader returns a `PointCloud`; every malformed input raises `PointCloudFormatError` (a
`ValueError`) whose message names the file and the problem. Every writer goes through
`_atomic_write`: a temporary file beside the target is written, flushed, synced and renamed over
it, so a failed or interrupted write never leaves a partial file behind.
"""

from __future__ import annotations

import importlib
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np

NORMAL_NAMES = ("nx", "ny", "nz")
XYZ_NAMES = ("x", "y", "z")


class PointCloudFormatError(ValueError):
    """A point-cloud file is malformed.

    Parameters
    ----------
    path : str or Path
        The file.
    problem : str
        What is wrong.
    line, byte, vertex : int, optional
        Where: 1-based line number, 0-based byte offset, 0-based vertex index.

    Attributes
    ----------
    path, problem, line, byte, vertex
        As given.
    """

    def __init__(self, path, problem, *, line=None, byte=None, vertex=None):
        self.path = os.fspath(path)
        self.problem = problem
        self.line = line
        self.byte = byte
        self.vertex = vertex
        where = []
        if line is not None:
            where.append(f"line {line}")
        if byte is not None:
            where.append(f"byte {byte}")
        if vertex is not None:
            where.append(f"vertex {vertex}")
        location = f" ({', '.join(where)})" if where else ""
        super().__init__(f"{self.path}{location}: {problem}")

    def __reduce__(self):
        return (_rebuild_error, (self.path, self.problem, self.line, self.byte, self.vertex))


def _rebuild_error(path, problem, line, byte, vertex):
    return PointCloudFormatError(path, problem, line=line, byte=byte, vertex=vertex)


@dataclass
class PointCloud:
    """A point cloud read from a file, with the capture's context where the file has one.

    Attributes
    ----------
    points : (n, 3) float64
        Coordinates (the file's x, y, z converted to float64; LAS scaled integers at full
        precision).
    properties : dict of str to ndarray
        Every other per-point attribute in file order, each (n,) in its original dtype (native
        byte order), including the normals when the file has them.
    format : str
        ``"ply-ascii"``, ``"ply-binary_little_endian"``, ``"ply-binary_big_endian"``, ``"xyz"``,
        ``"las"``, ``"laz"``, ``"pcd-ascii"``, ``"pcd-binary"``, ``"pcd-binary_compressed"``,
        ``"e57"``, ``"npy"`` or ``"npz"``.
    coord_dtype : numpy.dtype
        The dtype the coordinates had in the file (float64 for XYZ text and LAS).
    viewpoint : (3,) float64 or None
        The one sensor position every point was seen from: a PCD file's VIEWPOINT translation,
        or the origin of an E57 file's only scan.
    viewpoints : (n, 3) float64 or None
        Per-point sensor positions (the origin of each point's scan in a multi-scan E57 file).
    up : (3,) float64 or None
        A direction the captured surfaces face from far away: ``(0, 0, 1)`` for LAS/LAZ (airborne
        data is seen from above, as PDAL's ``always_up`` assumes).
    meta : dict
        What a writer needs to write the same file type back (``"las"``: the laspy header and
        point record; ``"pcd"``: header fields, viewpoint, organised-frame rows; ``"e57"``: scan
        poses; ``"npz"``: arrays that are not per-point). Pass the cloud as ``like=`` to
        `write_point_cloud`.
    normal_names : tuple of 3 str
        The property names that hold normals in this format (``nx ny nz``; ``normal_x ...`` in
        PCD; ``NormalX ...`` in LAS, as PDAL names them).
    """

    points: np.ndarray
    properties: dict = field(default_factory=dict)
    format: str = "xyz"
    coord_dtype: np.dtype = field(default_factory=lambda: np.dtype(np.float64))
    viewpoint: np.ndarray | None = None
    viewpoints: np.ndarray | None = None
    up: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    normal_names: tuple = NORMAL_NAMES

    def __len__(self):
        return len(self.points)

    @property
    def normals(self):
        """(n, 3) float64 normals from the `normal_names` properties, or None if any is missing."""
        if not all(name in self.properties for name in self.normal_names):
            return None
        return np.column_stack([np.asarray(self.properties[name], dtype=np.float64)
                                for name in self.normal_names])

    def select(self, keep):
        """The cloud of the points `keep` picks, with the file's context kept for writing back.

        Parameters
        ----------
        keep : (n,) array_like of bool, or (m,) array_like of int
            A mask over the points, or the indices of the points to keep (each at most once;
            their order is the new order).

        Returns
        -------
        PointCloud
            The picked points, their properties and viewpoints, and a `meta` from which
            `write_point_cloud(..., like=)` writes the same kind of file: LAS/LAZ keeps its
            header and VLRs (the CRS) with the picked point records; an organised PCD frame
            (HEIGHT > 1) keeps its WIDTH and HEIGHT, the points left out becoming invalid
            pixels (NaN x, y, z, as PCL marks them); an unorganised PCD keeps the picked rows;
            E57 keeps its scans' names and poses (a scan left with no point is dropped).

        Raises
        ------
        TypeError
            `keep` is neither booleans nor integers.
        ValueError
            A mask of another length, an index out of range or given twice.

        Examples
        --------
        >>> import numpy as np
        >>> from dipole_rs.io import PointCloud
        >>> cloud = PointCloud(np.eye(3), {"intensity": np.array([5, 6, 7])})
        >>> cloud.select(np.array([True, False, True])).properties["intensity"]
        array([5, 7])
        """
        index = _selection(keep, len(self.points))
        properties = {name: np.asarray(values)[index] for name, values in self.properties.items()}
        meta = dict(self.meta)
        if "las" in meta:
            from . import las
            meta["las"] = las.select_meta(meta["las"], index)
        if "pcd" in meta:
            from . import pcd
            meta["pcd"] = pcd.select_meta(meta["pcd"], index)
        if "e57" in meta:
            from . import e57
            meta["e57"], properties = e57.select_meta(meta["e57"], properties, len(index))
        if "ptx" in meta:
            from . import ptx
            meta["ptx"] = ptx.select_meta(meta["ptx"], properties, len(index))
        viewpoints = None if self.viewpoints is None else np.asarray(self.viewpoints)[index]
        return PointCloud(self.points[index], properties, self.format, self.coord_dtype,
                          viewpoint=self.viewpoint, viewpoints=viewpoints, up=self.up, meta=meta,
                          normal_names=self.normal_names)


def _selection(keep, n):
    """`PointCloud.select`'s `keep` as (m,) int64 indices into n points."""
    keep = np.asarray(keep)
    if keep.dtype == bool:
        if keep.shape != (n,):
            raise ValueError(f"a mask must have one value per point ({n},), got shape {keep.shape}")
        return np.flatnonzero(keep)
    if keep.size == 0:
        return np.zeros(0, np.int64)
    if not np.issubdtype(keep.dtype, np.integer):
        raise TypeError(f"keep must be a boolean mask or integer indices, got dtype {keep.dtype}")
    if keep.ndim != 1:
        raise ValueError(f"indices must be one-dimensional, got shape {keep.shape}")
    if keep.min() < 0 or keep.max() >= n:
        raise ValueError(f"indices must lie in [0, {n}), got {int(keep.min())} to {int(keep.max())}")
    index = keep.astype(np.int64)
    if len(np.unique(index)) != len(index):
        raise ValueError("indices must be distinct (a point cannot be kept twice)")
    return index


def require(module, extra, what):
    """Import an optional dependency, or raise ImportError naming the extra that installs it.

    Parameters
    ----------
    module : str
        Module to import (``"laspy"``).
    extra : str
        The dipole-rs extra that installs it (``"las"``).
    what : str
        What needs it, for the message (``"reading LAS"``).
    """
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ImportError(f"{what} needs the {module!r} package: "
                          f'pip install "dipole-rs[{extra}]"') from error


def first_line(error):
    """The first line of an exception's message (library messages can span many lines)."""
    text = str(error).strip()
    return " ".join(text.splitlines()[0].split()) if text else type(error).__name__


def check_points(points):
    """Validate points for writing; return them as an ndarray (n, 3)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}")
    if not (np.issubdtype(points.dtype, np.number) or points.dtype == bool):
        raise TypeError(f"points must be numeric, got dtype {points.dtype}")
    return points


def check_normals(normals, n):
    """Validate normals for writing; return them as an (n, 3) ndarray or None."""
    if normals is None:
        return None
    normals = np.asarray(normals)
    if normals.shape != (n, 3):
        raise ValueError(f"normals must have shape ({n}, 3), got {normals.shape}")
    if not np.issubdtype(normals.dtype, np.number):
        raise TypeError(f"normals must be numeric, got dtype {normals.dtype}")
    return normals


def check_properties(properties, n):
    """Validate extra properties for writing; return {name: (n,) ndarray} in order."""
    checked = {}
    for name, values in (properties or {}).items():
        if not isinstance(name, str) or not name or not name.isascii() or \
                any(c.isspace() for c in name) or not name.isprintable():
            raise ValueError(f"property name {name!r} must be non-empty printable ASCII "
                             "without whitespace")
        column = np.asarray(values)
        if column.shape != (n,):
            raise ValueError(f"property {name!r} must have shape ({n},), got {column.shape}")
        checked[name] = column
    return checked


def unit_floats(arrays):
    """Whether `arrays` (one quantity: an intensity, or the channels of a colour) are non-empty,
    finite floats within [0, 1] together: normalised values, which an integer field gets scaled
    to its range."""
    arrays = [np.asarray(a) for a in arrays]
    return bool(arrays) and all(a.dtype.kind == "f" and a.size and np.all(np.isfinite(a)) for a in arrays) \
        and min(float(a.min()) for a in arrays) >= 0.0 and max(float(a.max()) for a in arrays) <= 1.0


def fit_integer(name, values, dtype, what):
    """`values` of property `name` for an integer field of `dtype` in `what` (``"LAS
    dimension 'intensity'"``): floats rounded; ValueError for non-finite values or values
    outside the dtype's range, TypeError for non-numbers (never wrapped or cut silently)."""
    values = np.asarray(values)
    info = np.iinfo(dtype)
    if values.dtype.kind == "f":
        if not np.all(np.isfinite(values)):
            raise ValueError(f"property {name!r} has non-finite values; {what} holds integers")
        values = np.round(values)
    elif values.dtype.kind not in "iub":
        raise TypeError(f"property {name!r} has dtype {values.dtype}; {what} holds integers")
    if len(values) and (values.min() < info.min or values.max() > info.max):
        raise ValueError(f"property {name!r} has values outside the range of {what} ({np.dtype(dtype)}: "
                         f"{info.min} to {info.max})")
    return values


def _new_file_mode(path):
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        pass
    umask = 0o022
    try:
        with open("/proc/self/status", "rb") as status:
            for line in status:
                if line.startswith(b"Umask:"):
                    umask = int(line.split()[1], 8)
                    break
    except (OSError, ValueError, IndexError):
        pass
    return 0o666 & ~umask


def _atomic_write(path, write):
    """Run `write(file)` on a temporary file beside `path`, then rename it over `path`."""
    directory = path.parent
    mode = _new_file_mode(path)
    try:
        tmp = tempfile.NamedTemporaryFile(dir=directory, prefix=f".{path.name}.", suffix=".tmp",
                                          delete=False)
    except OSError as error:  # name the target, not the temporary file
        raise type(error)(error.errno, error.strerror, os.fspath(path)) from error
    try:
        with tmp:
            write(tmp)
            tmp.flush()
            os.fsync(tmp.fileno())
        try:
            os.chmod(tmp.name, mode)
        except OSError:
            pass
        os.replace(tmp.name, path)
    except BaseException:
        try:
            os.unlink(tmp.name)
        except OSError:
            pass
        raise
    try:  # make the rename durable; not possible everywhere (Windows, some filesystems)
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)

"""Read and write point clouds: PLY, XYZ, LAS/LAZ, PCD, E57, NPY/NPZ; read PTX and PTS.

`read_point_cloud` chooses the format by content first (``ply``, ``LASF``, a PCD header, ``ASTM-
E57``, ``\\x93NUMPY``, a zip archive), then by extension; anything else is read as XYZ text.
`write_point_cloud` chooses by the target's extension (PLY when it is none of the others) and,
given ``like=`` a cloud read before, writes that file's header, fields and context back.

PLY, XYZ, PTX, PTS and NPY/NPZ need NumPy only; LAS/LAZ need the ``las`` extra (laspy, lazrs), PCD the
``pcd`` extra (pypcd4), E57 the ``e57`` extra (pye57): a missing one raises ImportError naming
it. Every malformed input raises `PointCloudFormatError` (a `ValueError`) whose message names
the file, the problem and, where it applies, the line, byte offset or point index. Writes are
atomic: a temporary file beside the target is written, synced and renamed over it, so a failed
or interrupted write never leaves a partial file behind.

PTX and PTS (Leica Cyclone's terrestrial scan exports) are read only: they have no field for
normals.

One module per format: `ply`, `xyz`, `las`, `pcd`, `e57`, `npy`, `ptx`, `pts`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from . import e57, las, npy, pcd, ply, pts, ptx, xyz
from ._common import (PointCloud, PointCloudFormatError, _atomic_write, check_normals,
                      check_points, check_properties)

__all__ = ["PointCloud", "PointCloudFormatError", "read_point_cloud", "write_point_cloud",
           "FORMATS", "READ_ONLY_FORMATS", "detect_format", "output_format", "check_output"]

_CHUNK_BYTES = 1 << 24  # text is tokenised in chunks of about this many bytes
_CHUNK_ROWS = 1 << 20  # rows per write call

#: Format name -> file extensions, the first one canonical.
FORMATS = {"ply": (".ply",), "xyz": (".xyz", ".txt", ".asc"), "las": (".las",),
           "laz": (".laz",), "pcd": (".pcd",), "e57": (".e57",), "npy": (".npy",),
           "npz": (".npz",), "ptx": (".ptx",), "pts": (".pts",)}
#: Mesh file extensions `read_point_cloud` refuses by name (without a point-cloud signature).
MESH_EXTENSIONS = (".obj", ".off", ".stl", ".glb", ".gltf", ".3mf", ".dae")
#: Formats that are read but not written (PTX and PTS have no field for normals).
READ_ONLY_FORMATS = ("ptx", "pts")
_BY_EXTENSION = {ext: name for name, exts in FORMATS.items() for ext in exts}
_MISSING_SIGNATURE = {
    "ply": "not a PLY file: missing 'ply' magic number",
    "las": "not a LAS file: missing 'LASF' signature",
    "laz": "not a LAZ file: missing 'LASF' signature",
    "pcd": "not a PCD file: no VERSION or FIELDS header line",
    "e57": "not an E57 file: missing 'ASTM-E57' signature",
    "npy": "not an NPY file: missing '\\x93NUMPY' magic",
    "npz": "not an NPZ file: not a zip archive",
}


def _sniff(head):
    """The format `head` (a file's first bytes) announces, or None."""
    if head.startswith(b"ply"):
        return "ply"
    if head.startswith(b"LASF"):
        return "las"
    if head.startswith(b"ASTM-E57"):
        return "e57"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "npz"
    if pcd.looks_like_pcd(head):
        return "pcd"
    if ptx.looks_like_ptx(head):
        return "ptx"
    if pts.looks_like_pts(head):
        return "pts"
    return None


def detect_format(path):
    """The format `read_point_cloud` would read `path` as.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    str
        ``"ply"``, ``"xyz"``, ``"las"`` (LAS and LAZ alike), ``"pcd"``, ``"e57"``, ``"npy"``,
        ``"npz"``, ``"ptx"`` or ``"pts"``: the content's signature when it has one (a scan
        header for PTX, a point count then a point line for PTS), else the extension's format.
    """
    path = Path(os.fspath(path))
    with open(path, "rb") as f:
        head = f.read(4096)
    found = _sniff(head)
    if found is not None:
        return found
    by_extension = _BY_EXTENSION.get(path.suffix.lower(), "xyz")
    return "las" if by_extension == "laz" else by_extension


def read_point_cloud(path):
    """Read a point cloud: PLY, XYZ, LAS/LAZ, PCD, E57, NPY, NPZ, PTX or PTS.

    The content's signature decides (``ply``, ``LASF``, a PCD header, ``ASTM-E57``,
    ``\\x93NUMPY``, a zip archive for NPZ, a PTX scan header, a PTS count line); without one, a binary format's extension is an
    error naming the missing signature and anything else is read as XYZ text.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    PointCloud
        ``points`` is (n, 3) float64 in file order; ``properties`` maps every other per-point
        attribute to its (n,) array; ``viewpoint``, ``viewpoints`` and ``up`` carry the
        capture's context where the format has one (PCD VIEWPOINT, E57 scan poses and PTX
        scanner positions, +z for LAS); ``meta`` what writing the same file type back needs.

    Raises
    ------
    PointCloudFormatError
        The file is malformed (the message names the file, the problem and its location).
    ImportError
        The format's optional extra is not installed (the message names it).
    OSError
        The file cannot be read.
    """
    path = Path(os.fspath(path))
    with open(path, "rb") as f:
        head = f.read(4096)
        f.seek(0)
        found = _sniff(head)
        if found is None and path.suffix.lower() in MESH_EXTENSIONS:
            # Read as XYZ text, an OBJ failed on its first "v" with "bad number 'v'".
            kind = path.suffix.lower()[1:].upper()
            raise PointCloudFormatError(
                path, f"{kind} is a mesh format, which dipole-rs does not read as a cloud; write its vertices "
                      "as PLY first (trimesh: trimesh.load(path).export('cloud.ply'))")
        if found is None:
            expected = _BY_EXTENSION.get(path.suffix.lower())
            if expected in _MISSING_SIGNATURE:
                raise PointCloudFormatError(path, _MISSING_SIGNATURE[expected], line=1)
            if expected in READ_ONLY_FORMATS:  # a malformed PTX/PTS start: said as such
                found = expected
            else:
                found = "xyz"
        if found in ("ply", "xyz"):
            try:
                if found == "ply":
                    return ply.read(f, path)
                return xyz.read(f.read(), path)
            except (PointCloudFormatError, OSError, MemoryError):
                raise
            except Exception as e:  # struct.error, IndexError, UnicodeError, numpy errors...
                raise PointCloudFormatError(path, f"malformed file ({type(e).__name__}: {e})") \
                    from e
    readers = {"las": las.read, "pcd": pcd.read, "e57": e57.read, "npy": npy.read_npy,
               "npz": npy.read_npz, "ptx": ptx.read, "pts": pts.read}
    return readers[found](path)


#: Formats `write_point_cloud` writes no per-point properties to (beyond coordinates and
#: normals; E57 keeps intensity, colour and row/column only).
NO_PROPERTY_FORMATS = ("xyz", "npy", "e57")


def check_output(path, properties, like=None):
    """Raise now what `write_point_cloud` would raise for these properties in `path`'s format
    (a value that does not fit the LAS dimension of its name), where that can be told without
    writing: callers check before a long computation whose result they will write.

    Parameters
    ----------
    path : str or Path
    properties : dict of str to (n,) array_like
    like : PointCloud, optional
    """
    if output_format(path) in ("las", "laz"):
        las.check_properties(properties, like)


def output_format(path):
    """The format `write_point_cloud` writes to `path`: the key of `FORMATS` its extension
    names, ``"ply"`` for any other.

    >>> output_format("scan.LAZ"), output_format("cloud.txt"), output_format("out.bin")
    ('laz', 'xyz', 'ply')
    """
    return _BY_EXTENSION.get(Path(os.fspath(path)).suffix.lower(), "ply")


def write_point_cloud(path, points, normals, properties=None, *, binary=True, coord_dtype=None,
                      like=None, format=None, encoding=None):
    """Write a point cloud atomically, in the format the extension of `path` names.

    ``.ply`` (and any unknown extension): binary little-endian PLY (ascii with
    ``binary=False``): ``x y z`` (in `coord_dtype`), then `properties` in their order (any
    x, y, z, nx, ny, nz among them are dropped), then ``nx ny nz`` as float32.
    ``.xyz`` (and ``.txt``, ``.asc``, CloudCompare's ASCII names): lines ``x y z nx ny nz`` (``x y z``
    without normals); properties are not written.
    ``.las``/``.laz``: every dimension and the header of `like` (when it was read from LAS/LAZ
    with as many points), the normals as float32 extra dimensions NormalX NormalY NormalZ,
    other new properties as extra dimensions.
    ``.pcd``: `like`'s fields, VIEWPOINT and organised frame, plus float32 fields normal_x
    normal_y normal_z and new properties as fields.
    ``.npy``: one (n, 6) or (n, 3) array (properties are not written). ``.npz``: ``points``,
    ``normals`` and every property as named arrays.
    ``.e57``: `like`'s scans in their poses (else one scan per scanner position of `like`'s
    per-point viewpoints, or one scan at its viewpoint if it has one), double-precision
    coordinates, normals as the ``nor`` extension, intensity, colour and row/column (other
    properties have no E57 field).
    ``.ptx`` and ``.pts`` are refused (`READ_ONLY_FORMATS`: no field for normals).

    Parameters
    ----------
    path : str or Path
        Target file; replaced atomically if it exists.
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float or None
        None writes no normal properties.
    properties : dict of str to (n,) array_like, optional
        Extra per-point properties. For PLY: integer and float dtypes up to 32 bits, float64,
        and bool (written as uchar) are kept; int64/uint64 are narrowed to int/uint when the
        values fit.
    binary : bool, optional
        PLY: binary_little_endian (default) or ascii. PCD: False means ascii.
    coord_dtype : {None, numpy.float32, numpy.float64}, optional
        Type of x, y, z in PLY, PCD and NPY/NPZ. None keeps float32 for float32 points,
        float64 otherwise (PCD: `like`'s type, else float32 as PCL's point types expect).
    like : PointCloud, optional
        The cloud these points came from: for LAS/LAZ, PCD and NPZ its header, fields and
        context are written back.
    format : str, optional
        Overrides the extension: one of the keys of `FORMATS`.
    encoding : {None, "ascii", "binary", "binary_compressed"}, optional
        PCD data encoding (None: `like`'s, else binary).

    Raises
    ------
    ValueError, TypeError
        Bad shapes, lengths, property names or dtypes (raised before any file is touched).
    ImportError
        The format's optional extra is not installed.
    OSError
        The file cannot be written; no partial file is left behind.
    """
    path = Path(os.fspath(path))
    if format is None:
        format = output_format(path)
    elif format not in FORMATS:
        raise ValueError(f"unknown format {format!r} (expected one of {', '.join(FORMATS)})")
    if format in READ_ONLY_FORMATS:
        raise ValueError(f"{format.upper()} is read only (it has no field for normals): write E57 (scans and "
                         "scanner positions kept), PLY, LAS/LAZ, PCD, XYZ or NPY/NPZ")
    if format in ("ply", "xyz"):
        columns = ply.columns(points, normals, properties, coord_dtype)
        if format == "xyz":
            writer = xyz.writer(columns, coord_dtype, normals is not None)
        else:
            writer = ply.writer(columns, binary)
        _atomic_write(path, writer)
        return
    points = check_points(points)
    n = len(points)
    normals = check_normals(normals, n)
    properties = check_properties(properties, n)
    if coord_dtype is not None and np.dtype(coord_dtype) not in (np.dtype(np.float32),
                                                                 np.dtype(np.float64)):
        raise ValueError(f"coord_dtype must be float32 or float64, got {coord_dtype}")
    if format == "e57":
        writer = e57.writer(points, normals, properties, like)
    elif format in ("las", "laz"):
        writer = las.writer(points, normals, properties, like, compress=format == "laz")
    elif format == "pcd":
        if encoding is None and not binary:
            encoding = "ascii"
        if coord_dtype is None and like is not None and like.format.startswith("pcd"):
            coord_dtype = like.coord_dtype
        writer = pcd.writer(points, normals, properties, like, encoding, coord_dtype)
    else:
        if coord_dtype is None:
            coord_dtype = np.float32 if points.dtype == np.float32 else np.float64
        if format == "npy":
            writer = npy.writer_npy(points, normals, coord_dtype)
        else:
            writer = npy.writer_npz(points, normals, properties, like, coord_dtype)
    _atomic_write(path, writer)

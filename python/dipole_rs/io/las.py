"""LAS and LAZ through laspy (LAZ through its lazrs backend): the ``las`` extra.

Reading keeps every dimension: x, y, z become float64 from the scaled integers (full precision),
every other dimension (standard and extra bytes) is a property in its own dtype, and the header,
its VLRs (CRS included) and the packed point record are kept in ``meta["las"]`` so that writing
back with ``like=`` reproduces the file exactly, plus the normals as extra dimensions ``NormalX
NormalY NormalZ`` (float32, as PDAL names them) and any new property as an extra dimension.
"""

from __future__ import annotations

import copy
import math
import os
import struct

import numpy as np

from ._common import PointCloud, PointCloudFormatError, first_line, fit_integer, require, unit_floats

NORMAL_NAMES = ("NormalX", "NormalY", "NormalZ")
_COORDINATES = ("X", "Y", "Z")
_HEADER_MIN = 227  # bytes of a LAS 1.0-1.2 public header block
_EXTRA_TYPES = {"u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f4", "f8"}
# A LAZ file shrinks point records about 5-10x; far beyond this the point count is corrupt.
_MAX_LAZ_RATIO = 200


def _laspy(what):
    return require("laspy", "las", what)


def _check_laz_backend(laspy, what):
    if not laspy.LazBackend.detect_available():
        raise ImportError(f'{what} LAZ needs the \'lazrs\' package: pip install "dipole-rs[las]"')


#: Bytes of a variable-length record's own header (LAS 1.0-1.4), its smallest possible size.
_VLR_HEADER = 54


def _check_header_bytes(path, data_size, head):
    """Reject headers laspy would misread or over-allocate for, before laspy sees them."""
    if len(head) < _HEADER_MIN:
        raise PointCloudFormatError(path, f"file is truncated: a LAS header needs {_HEADER_MIN} "
                                          f"bytes, the file has {len(head)}")
    major, minor = head[24], head[25]
    if major != 1 or minor > 4:
        raise PointCloudFormatError(path, f"unsupported LAS version {major}.{minor}")
    header_size, offset = struct.unpack_from("<HI", head, 94)
    format_byte, record_length, legacy_count = struct.unpack_from("<BHI", head, 104)
    compressed = bool(format_byte & 0xC0)
    count = legacy_count
    if minor >= 4 and len(head) >= 255:
        count = struct.unpack_from("<Q", head, 247)[0] or legacy_count
    if offset < header_size or offset > data_size:
        raise PointCloudFormatError(path, f"offset to point data {offset} lies outside the "
                                          f"file ({data_size} bytes) or inside its header")
    (vlr_count,) = struct.unpack_from("<I", head, 100)
    if vlr_count * _VLR_HEADER > offset - header_size:
        # laspy would loop over (and allocate for) every claimed record past the end
        raise PointCloudFormatError(path, f"{vlr_count} variable-length records cannot fit in the "
                                          f"{offset - header_size} bytes between the header and "
                                          "the point data (corrupt header?)")
    needed = count * record_length
    if not compressed and offset + needed > data_size:
        raise PointCloudFormatError(
            path, f"file is truncated: {count} points of {record_length} bytes need "
                  f"{needed} bytes from byte {offset} but only {data_size - offset} remain",
            byte=offset)
    if compressed and needed > _MAX_LAZ_RATIO * max(data_size - offset, 1):
        raise PointCloudFormatError(
            path, f"point count {count} is implausible for {data_size - offset} bytes of LAZ "
                  "data (corrupt header?)")
    return compressed


def _check_chunk_table(path, data_size, head):
    """Reject a LAZ chunk table that claims more chunks than there are points: lazrs allocates
    for the claimed count before reading it, and aborts the process when that fails."""
    offset = struct.unpack_from("<I", head, 96)[0]
    count = struct.unpack_from("<I", head, 107)[0]
    if head[25] >= 4 and len(head) >= 255:
        count = struct.unpack_from("<Q", head, 247)[0] or count
    with open(path, "rb") as f:
        f.seek(offset)
        start = f.read(8)
        if len(start) < 8:
            return
        (table,) = struct.unpack("<q", start)
        if not offset + 8 <= table <= data_size - 8:
            return  # no table (-1: an unfinished writer): lazrs handles that itself
        f.seek(table)
        _version, chunks = struct.unpack("<II", f.read(8))
    if chunks > count + 1:
        raise PointCloudFormatError(path, f"the LAZ chunk table claims {chunks} chunks for {count} "
                                          "points (corrupt file?)", byte=table)


def read(path):
    """Read a LAS or LAZ file.

    Parameters
    ----------
    path : Path

    Returns
    -------
    PointCloud
        ``points`` (n, 3) float64 (scale and offset applied), ``properties`` every other
        dimension by laspy's name (``intensity``, ``classification``, ``gps_time``, extra bytes
        ...), ``up`` = (0, 0, 1), ``format`` ``"las"`` or ``"laz"``.

    Raises
    ------
    PointCloudFormatError
        Malformed or truncated file.
    ImportError
        laspy (or, for LAZ, lazrs) is missing: ``pip install "dipole-rs[las]"``.
    """
    laspy = _laspy("reading LAS")
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(375)  # the LAS 1.4 header size
    compressed = _check_header_bytes(path, size, head)
    if compressed:
        _check_laz_backend(laspy, "reading")
        _check_chunk_table(path, size, head)
    try:
        las = laspy.read(os.fspath(path))
        n = int(las.header.point_count)
        if len(las.points) != n:
            raise PointCloudFormatError(path, f"header declares {n} points but "
                                              f"{len(las.points)} could be read")
        points = np.empty((n, 3), dtype=np.float64)
        points[:, 0], points[:, 1], points[:, 2] = las.x, las.y, las.z
        properties = {}
        for name in las.point_format.dimension_names:
            if name in _COORDINATES:
                continue
            values = np.array(las[name])
            if values.ndim == 1:
                properties[name] = values
            else:  # an extra-bytes array dimension: one property per element
                for k in range(values.shape[1]):
                    properties[f"{name}_{k}"] = np.ascontiguousarray(values[:, k])
    except PointCloudFormatError:
        raise
    except (OSError, MemoryError):
        raise
    except BaseException as error:  # laspy / lazrs / numpy errors on a corrupt file
        # lazrs is Rust: a panic reaches Python as pyo3's PanicException, a BaseException.
        if not isinstance(error, Exception) and type(error).__name__ != "PanicException":
            raise
        raise PointCloudFormatError(path, f"not a readable {'LAZ' if compressed else 'LAS'} "
                                          f"file: {first_line(error)}") from error
    if not np.all(np.isfinite(points)):
        raise PointCloudFormatError(path, "non-finite coordinates (corrupt scale or offset "
                                          "in the header)")
    return PointCloud(points, properties, "laz" if compressed else "las",
                      np.dtype(np.float64), up=np.array([0.0, 0.0, 1.0]),
                      meta={"las": {"header": las.header, "points": las.points}},
                      normal_names=NORMAL_NAMES)


def _unit_scaled(properties):
    """The names of the properties that fill their integer LAS dimension's range: an intensity,
    or the colour channels (together), given as floats within [0, 1] (E57 and PTX store
    intensity so, some PLY writers colour)."""
    colours = [c for c in ("red", "green", "blue") if c in properties]
    scaled = {"intensity"} if "intensity" in properties and unit_floats([properties["intensity"]]) else set()
    if colours and unit_floats([properties[c] for c in colours]):
        scaled.update(colours)
    return scaled


def _integer_values(name, values, target, scaled):
    """`values` for the integer LAS dimension `name` of dtype `target`: scaled to its range where
    `name` is in `scaled` (`_unit_scaled`), floats rounded; ValueError for non-finite values or
    values outside the range (never wrapped or cut to 0)."""
    values = np.asarray(values)
    if name in scaled:
        values = values * float(np.iinfo(target).max)
    return fit_integer(name, values, target, f"LAS dimension {name!r}")


def check_properties(properties, like=None):
    """Raise now the ValueError or TypeError that `writer` would raise for a property that does
    not fit the integer LAS dimension of its name (a PTS intensity of -2048, say), without
    building the point records: so that a long orientation does not end in it.

    Parameters
    ----------
    properties : dict of str to (n,) array_like
    like : PointCloud, optional
        A cloud read from LAS/LAZ: its point format's dimensions; else those of the format
        `writer` gives a new file (7 with colour, else 6).
    """
    laspy = _laspy("writing LAS")
    source = like.meta.get("las") if like is not None else None
    if source is not None:
        point_format = source["header"].point_format
    else:
        point_format = laspy.PointFormat(7 if all(c in properties for c in ("red", "green", "blue")) else 6)
    integer = {d.name: np.dtype(d.dtype) for d in point_format.dimensions
               if d.dtype is not None and np.dtype(d.dtype).kind in "iu" and d.name not in _COORDINATES}
    scaled = _unit_scaled(properties)
    for name, values in properties.items():
        if name in integer:
            _integer_values(name, np.asarray(values), integer[name], scaled)


def select_meta(source, index):
    """``meta["las"]`` of `PointCloud.select`: the header as it is (the writer updates its
    counts and bounds), the point records at `index`."""
    return {"header": source["header"], "points": source["points"][index]}


def _extra_dtype(name, values):
    if values.dtype == bool:
        return np.dtype(np.uint8)
    if values.dtype == np.float16:
        return np.dtype(np.float32)
    code = values.dtype.newbyteorder("=").str[1:] if values.dtype.kind in "iuf" else None
    if code not in _EXTRA_TYPES:
        raise TypeError(f"property {name!r} has dtype {values.dtype}, which LAS extra bytes "
                        "cannot store")
    return np.dtype(code)


def _new_header(laspy, points, properties):
    """A LAS 1.4 header for a cloud that did not come from LAS: format 7 with colour, else 6."""
    rgb = all(name in properties for name in ("red", "green", "blue"))
    header = laspy.LasHeader(point_format=7 if rgb else 6, version="1.4")
    if len(points):
        low, high = points.min(axis=0), points.max(axis=0)
    else:
        low = high = np.zeros(3)
    offsets = np.floor((low + high) / 2)
    half_span = np.maximum(np.maximum(np.abs(high - offsets), np.abs(low - offsets)), 1e-300)
    # The finest power-of-ten scale whose 32-bit integers still span the cloud.
    scales = np.array([10.0 ** math.ceil(math.log10(max(s / 2.0e9, 1e-12))) for s in half_span])
    header.offsets = offsets
    header.scales = scales
    return header


def _without_copc(header):
    """`header` without its COPC records (the info VLR and the hierarchy EVLR, user id
    "copc"): the points are written as a plain LAS/LAZ file, whose octree laspy cannot write
    (a COPC file read in is written back as LAZ with its other VLRs, the CRS among them)."""
    header.vlrs = type(header.vlrs)([v for v in header.vlrs if v.user_id != "copc"])
    if header.evlrs is not None:
        header.evlrs = type(header.evlrs)([v for v in header.evlrs if v.user_id != "copc"])
    return header


def writer(points, normals, properties, like, compress):
    """A ``write(file)`` function for LAS (or LAZ when `compress`).

    Parameters
    ----------
    points : (n, 3) ndarray of float
    normals : (n, 3) ndarray of float or None
        Written as float32 extra dimensions NormalX, NormalY, NormalZ.
    properties : dict of str to (n,) ndarray
        A name that is a dimension of the point format sets it; any other becomes an extra
        dimension of its own dtype.
    like : PointCloud or None
        A cloud read from LAS/LAZ with as many points: its header (VLRs, CRS, point format,
        scale and offset) and point record (every dimension) are written back.
    compress : bool
        LAZ (needs lazrs) rather than LAS.

    Raises
    ------
    ValueError, TypeError
        Non-finite coordinates, coordinates outside the header's integer range, property
        dtypes LAS cannot store.
    ImportError
        laspy or lazrs is missing.
    """
    laspy = _laspy("writing LAS")
    if compress:
        _check_laz_backend(laspy, "writing")
    n = len(points)
    points = np.asarray(points, dtype=np.float64)
    if not np.all(np.isfinite(points)):
        raise ValueError("LAS cannot store non-finite coordinates")
    source = like.meta.get("las") if like is not None else None
    if source is not None and len(source["points"]) == n:
        header = _without_copc(copy.deepcopy(source["header"]))
        las = laspy.LasData(header=header, points=source["points"].copy())
    else:
        las = laspy.LasData(header=_new_header(laspy, points, properties))
        las.points = laspy.ScaleAwarePointRecord.zeros(n, header=las.header)
    scales, offsets = las.header.scales, las.header.offsets
    quantised = np.round((points - offsets) / scales)
    if n and (quantised.min() < -2**31 or quantised.max() > 2**31 - 1):
        raise ValueError("coordinates do not fit the LAS header's scale and offset (32-bit "
                         "integers)")
    for axis, name in enumerate(_COORDINATES):
        las[name] = quantised[:, axis].astype(np.int32)

    columns = dict(properties)
    if normals is not None:
        with np.errstate(over="ignore"):
            for axis, name in enumerate(NORMAL_NAMES):
                columns[name] = np.asarray(normals[:, axis], dtype=np.float32)
    existing = set(las.point_format.dimension_names)
    scaled = _unit_scaled(columns)
    # Array extra dimensions come back as name_0, name_1 ...; those set the array's elements.
    split = {}
    for dimension in las.point_format.extra_dimension_names:
        width = np.asarray(las[dimension]).shape[1:]
        for k in range(width[0] if width else 0):
            split[f"{dimension}_{k}"] = (dimension, k)
    new = []
    for name, values in columns.items():
        if name in _COORDINATES or name in ("x", "y", "z"):
            continue
        if name not in existing and name not in split:
            if len(name.encode()) > 32:
                raise ValueError(f"property name {name!r} is longer than the 32 bytes a LAS "
                                 "extra dimension name can hold")
            new.append(laspy.ExtraBytesParams(name=name, type=_extra_dtype(name, values)))
    if new:
        las.add_extra_dims(new)
    for name, values in columns.items():
        if name in _COORDINATES or name in ("x", "y", "z"):
            continue
        if name in split:
            dimension, k = split[name]
            array = np.array(las[dimension])
            array[:, k] = values
            las[dimension] = array
            continue
        target = np.asarray(las[name]).dtype
        values = np.asarray(values)
        if target.kind in "iu":
            values = _integer_values(name, values, target, scaled)
        las[name] = values.astype(target)
    las.update_header()

    def write(f):
        las.write(f, do_compress=compress)
    return write

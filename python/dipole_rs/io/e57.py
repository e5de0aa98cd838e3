"""E57 (ASTM E2807) through pye57 (libE57Format): the ``e57`` extra.

Every scan is read in the file's order and put into the file's global frame by its pose; each
point's viewpoint is the origin of its scan (the scanner position). Attributes kept: intensity,
colour (``red green blue``), the row/column grid index and surface normals (the E57 ``nor``
extension, CloudCompare's) where every scan has them, plus ``scan_index`` when there are several
scans. Writing goes through libE57Format's node API (pye57's own writer stores float32
coordinates and no normals): double-precision coordinates and ``nor:normalX/Y/Z`` per scan, each
scan in its pose again when written ``like=`` the cloud it was read as.
"""

from __future__ import annotations

import os
import uuid

import numpy as np

from ._common import PointCloud, PointCloudFormatError, first_line, fit_integer, require, unit_floats

_ATTRIBUTES = {"intensity": "intensity", "colorRed": "red", "colorGreen": "green",
               "colorBlue": "blue", "rowIndex": "row", "columnIndex": "column"}
NORMAL_NAMES = ("normalX", "normalY", "normalZ")
_NOR_FIELDS = ("nor:normalX", "nor:normalY", "nor:normalZ")
_NOR_URI = "http://www.libe57.org/E57_NOR_surface_normals.txt"


def _rotation_matrix(q):
    """The rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _quaternion(rotation):
    """The unit quaternion (w, x, y, z) of the rotation nearest `rotation` (3, 3), or None
    when that is a reflection or far from any rotation (a scaled or sheared matrix)."""
    u, _, vt = np.linalg.svd(np.asarray(rotation, dtype=np.float64))
    nearest = u @ vt
    if np.linalg.det(nearest) < 0 or not np.allclose(nearest, rotation, atol=1e-3):
        return None
    m = nearest
    trace = np.trace(m)
    if trace > 0:  # Shepperd's choice of the largest term, for precision
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.zeros(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q) * (1.0 if q[0] >= 0 else -1.0)


def _read_normals(pye57, e57, header, fields):
    """The scan's nor:normal* values for its valid points (as read_scan keeps them), (m, 3)."""
    libe57 = pye57.libe57
    n = header.point_count
    names = list(_NOR_FIELDS)
    if "cartesianInvalidState" in fields:
        names.append("cartesianInvalidState")
    arrays, buffers = {}, libe57.VectorSourceDestBuffer()
    for name in names:
        arrays[name] = np.empty(n, np.int8 if name.endswith("InvalidState") else np.float64)
        buffers.append(libe57.SourceDestBuffer(e57.image_file, name, arrays[name], n, True, True))
    reader = header.points.reader(buffers)
    try:
        reader.read()
    finally:
        reader.close()
    normals = np.column_stack([arrays[name] for name in _NOR_FIELDS])
    if "cartesianInvalidState" in arrays:
        normals = normals[arrays["cartesianInvalidState"] == 0]
    if header.has_pose():
        normals = normals @ _rotation_matrix(header.rotation).T
    return normals


def read(path):
    """Read every scan of an E57 file.

    Parameters
    ----------
    path : Path

    Returns
    -------
    PointCloud
        ``points`` (n, 3) float64 in the global frame, scans concatenated in file order;
        ``viewpoint`` (3,) the scan origin when there is one scan, else ``viewpoints`` (n, 3)
        each point's scan origin; ``meta["e57"]["scans"]`` each scan's name, point count,
        rotation (w, x, y, z) and translation.

    Raises
    ------
    PointCloudFormatError
        Malformed or truncated file, or a scan with neither cartesian nor spherical
        coordinates.
    ImportError
        pye57 is missing: ``pip install "dipole-rs[e57]"``.
    """
    pye57 = require("pye57", "e57", "reading E57")
    try:
        e57 = pye57.E57(os.fspath(path), mode="r")
    except Exception as error:  # libE57Format's checksum, page and XML errors
        raise PointCloudFormatError(path, f"not a readable E57 file: {first_line(error)}") \
            from error
    try:
        parts, origins, scans = [], [], []
        for index in range(e57.scan_count):
            header = e57.get_header(index)
            fields = set(header.point_fields)
            data = e57.read_scan(index, intensity="intensity" in fields,
                                 colors={"colorRed", "colorGreen", "colorBlue"} <= fields,
                                 row_column={"rowIndex", "columnIndex"} <= fields,
                                 transform=True, ignore_missing_fields=True)
            xyz = np.column_stack([np.asarray(data[f"cartesian{a}"], dtype=np.float64)
                                   for a in "XYZ"]) if len(data["cartesianX"]) else \
                np.zeros((0, 3))
            translation = np.asarray(header.translation, dtype=np.float64).reshape(3)
            rotation = np.asarray(header.rotation, dtype=np.float64).reshape(4)
            attributes = {name: np.asarray(data[key]) for key, name in _ATTRIBUTES.items()
                          if key in data}
            if set(_NOR_FIELDS) <= fields and "sphericalRange" not in fields:
                normals = _read_normals(pye57, e57, header, fields)
                if len(normals) != len(xyz):
                    raise PointCloudFormatError(path, f"scan {index}: {len(normals)} normals "
                                                      f"for {len(xyz)} points")
                for axis, name in enumerate(NORMAL_NAMES):
                    attributes[name] = normals[:, axis]
            parts.append((xyz, attributes))
            origins.append(translation)
            try:
                name = header["name"].value()
            except Exception:  # a scan without a name
                name = f"scan {index}"
            scans.append({"name": name, "points": len(xyz), "rotation": rotation,
                          "translation": translation})
    except PointCloudFormatError:
        raise
    except (OSError, MemoryError):
        raise
    except Exception as error:
        raise PointCloudFormatError(path, f"not a readable E57 file: {first_line(error)}") \
            from error
    finally:
        e57.close()
    if not parts:
        raise PointCloudFormatError(path, "E57 file holds no scan (data3D is empty)")
    points = np.concatenate([xyz for xyz, _ in parts])
    if not np.all(np.isfinite(points)):
        raise PointCloudFormatError(path, "non-finite coordinates in a valid point")
    names = [name for name in (*_ATTRIBUTES.values(), *NORMAL_NAMES)
             if all(name in a for _, a in parts)]
    properties = {name: np.concatenate([a[name] for _, a in parts]) for name in names}
    counts = [len(xyz) for xyz, _ in parts]
    viewpoint = viewpoints = None
    if len(parts) == 1:
        viewpoint = origins[0]
    else:
        properties["scan_index"] = np.repeat(np.arange(len(parts), dtype=np.uint32), counts)
        viewpoints = np.repeat(np.array(origins), counts, axis=0)
    return PointCloud(points, properties, "e57", np.dtype(np.float64), viewpoint=viewpoint,
                      viewpoints=viewpoints, meta={"e57": {"scans": scans}},
                      normal_names=NORMAL_NAMES)


def _scan_rows(scans, index, n):
    """Each of `scans`' rows among n points, by ``scan_index`` `index` (all of them for one
    scan), or None where their point counts do not match (the cloud is not those scans')."""
    if not scans or sum(s["points"] for s in scans) != n:
        return None
    if len(scans) == 1:
        return [np.arange(n)]
    if index is None:
        return None
    index = np.asarray(index, dtype=np.int64)
    if not np.array_equal(np.bincount(index, minlength=len(scans)), [s["points"] for s in scans]):
        return None
    return [np.flatnonzero(index == i) for i in range(len(scans))]


def _scans_to_write(points, properties, like):
    """[(rows, rotation (w, x, y, z), translation, name)]: `like`'s scans, else one scan."""
    n = len(points)
    meta = like.meta if like is not None else {}
    index = properties.get("scan_index")
    scans = meta.get("e57", {}).get("scans")
    rows = _scan_rows(scans, index, n)
    if rows is not None:
        return [(r, s["rotation"], s["translation"], s["name"]) for r, s in zip(rows, scans)]
    scans = meta.get("ptx", {}).get("scans")
    rows = _scan_rows(scans, index, n)
    if rows is not None:
        # A PTX cloud: each scan in its registration's pose (``[x y z 1] @ transform`` is
        # ``R @ local + t`` with R the transposed 3x3 block), or at its position alone when the
        # block is no rotation; a scan left with no point is not written.
        written = []
        for i, (r, s) in enumerate(zip(rows, scans)):
            if len(r):
                rotation = _quaternion(s["transform"][:3, :3].T)
                written.append((r, np.array([1.0, 0.0, 0.0, 0.0]) if rotation is None else rotation,
                                s["transform"][3, :3], f"scan {i}"))
        return written
    if like is not None and like.viewpoints is not None and len(like.viewpoints) == n and n:
        # Per-point sensor positions (a merged cloud, several stations): one scan per position,
        # in file order of first appearance, at that position (the points are in the global
        # frame, so the rotation is the identity).
        positions, first, station = np.unique(np.asarray(like.viewpoints, dtype=np.float64), axis=0,
                                              return_index=True, return_inverse=True)
        order = np.argsort(first)
        station = station.reshape(-1)
        return [(np.flatnonzero(station == s), np.array([1.0, 0.0, 0.0, 0.0]), positions[s], f"scan {i}")
                for i, s in enumerate(order)]
    # One scan; a cloud with a single sensor position keeps it as the scan's origin.
    origin = np.zeros(3)
    if like is not None and like.viewpoint is not None:
        origin = np.asarray(like.viewpoint, dtype=np.float64)
    return [(np.arange(n), np.array([1.0, 0.0, 0.0, 0.0]), origin, "scan 0")]


def select_meta(source, properties, n):
    """``meta["e57"]`` and the properties of `PointCloud.select` (`properties` already picked,
    `n` points): each scan's point count from the picked ``scan_index``; a scan left with no
    point is dropped, and the indices of the later ones move down."""
    scans = source["scans"]
    index = properties.get("scan_index")
    if index is None or len(scans) == 1:
        return dict(source, scans=[dict(s, points=n) for s in scans[:1]]), properties
    counts = np.bincount(np.asarray(index, dtype=np.int64), minlength=len(scans))
    present = np.flatnonzero(counts)
    renumber = np.zeros(len(scans), dtype=np.asarray(index).dtype)
    renumber[present] = np.arange(len(present))
    properties = dict(properties, scan_index=renumber[np.asarray(index, dtype=np.int64)])
    return dict(source, scans=[dict(scans[i], points=int(counts[i])) for i in present]), properties


def writer(points, normals, properties, like):
    """A ``write(file)`` function for E57 (libE57Format writes to the file's path).

    Parameters
    ----------
    points : (n, 3) ndarray of float
        Global coordinates, written in double precision in each scan's local frame.
    normals : (n, 3) ndarray of float or None
        Written as the ``nor`` extension's normalX, normalY, normalZ (float32).
    properties : dict of str to (n,) ndarray
        ``intensity``, ``red green blue`` (0-255) and ``row column`` are written; other
        properties have no E57 field and are left out.
    like : PointCloud or None
        A cloud read from E57 with as many points (and its ``scan_index``): each scan is
        written back with its name and pose. A cloud read from PTX: each scan in its
        registration's pose. Else, where `like` has per-point ``viewpoints``
        (several scanner positions, as a multi-scan PTX file), one scan per position, at it.
        Otherwise one scan, at `like`'s viewpoint if it has one.
    """
    pye57 = require("pye57", "e57", "writing E57")
    libe57 = pye57.libe57
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:  # libE57Format writes a scan of no points that it cannot read back
        raise ValueError("E57 cannot store an empty cloud (a scan needs at least one point)")
    if not np.all(np.isfinite(points)):
        raise ValueError("E57 cannot store non-finite coordinates")
    # Colour is 8-bit and row/column 16-bit, as pye57 reads them back; 16-bit colour (LAS)
    # keeps its high byte.
    properties = dict(properties)
    colours = [c for c in ("red", "green", "blue") if c in properties]
    if len(colours) == 3 and len(points) and any(np.asarray(properties[c]).dtype.kind == "f" for c in colours):
        # Float colour: 0-1 (as some PLY writers store it) scaled to 8 bits, else rounded.
        floats = [np.asarray(properties[c], dtype=np.float64) for c in colours]
        if not all(np.all(np.isfinite(v)) for v in floats):
            raise ValueError("E57 colour cannot be non-finite")
        unit = unit_floats(floats)
        for c, v in zip(colours, floats):
            properties[c] = np.round(v * 255.0 if unit else v).astype(np.int64)
    if len(colours) == 3 and len(points) and max(
            np.asarray(properties[c]).max() for c in colours) > 255:
        for c in colours:
            values = np.asarray(properties[c])
            if values.min() < 0 or values.max() > 65535:
                raise ValueError(f"property {c!r} must lie in 0-65535 for E57 colour")
            properties[c] = values.astype(np.int64) >> 8
    for name, high in (("red", 255), ("green", 255), ("blue", 255), ("row", 65535),
                       ("column", 65535)):
        if name in properties:
            values = np.asarray(properties[name])
            if len(values) and (values.min() < 0 or values.max() > high):
                raise ValueError(f"property {name!r} must lie in 0-{high} for E57")
    scans = _scans_to_write(points, properties, like)

    def write(f):
        e57 = pye57.E57(f.name, mode="w")
        try:
            imf = e57.image_file
            if normals is not None:
                imf.extensionsAdd("nor", _NOR_URI)
            for rows, rotation, translation, name in scans:
                _write_scan(libe57, e57, imf, points, normals, properties, rows, rotation,
                            translation, name)
        finally:
            e57.close()
    return write


def _float_node(libe57, imf, values, precision):
    low = float(values.min()) if len(values) else 0.0
    high = float(values.max()) if len(values) else 0.0
    return libe57.FloatNode(imf, low, precision, low, high)


def _write_scan(libe57, e57, imf, points, normals, properties, rows, rotation, translation,
                name):
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    rotation_matrix = _rotation_matrix(rotation)  # local -> global: R @ local + translation
    local = (points[rows] - translation) @ rotation_matrix  # rows of R^T (p - t)
    columns = {f"cartesian{a}": np.ascontiguousarray(local[:, j]) for j, a in enumerate("XYZ")}
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, "{%s}" % uuid.uuid4()))
    scan.set("name", libe57.StringNode(imf, str(name)))
    scan.set("description", libe57.StringNode(imf, "written by dipole-rs"))
    pose = libe57.StructureNode(imf)
    quaternion = libe57.StructureNode(imf)
    for key, value in zip("wxyz", rotation):
        quaternion.set(key, libe57.FloatNode(imf, float(value)))
    offset = libe57.StructureNode(imf)
    for key, value in zip("xyz", translation):
        offset.set(key, libe57.FloatNode(imf, float(value)))
    pose.set("rotation", quaternion)
    pose.set("translation", offset)
    scan.set("pose", pose)
    prototype = libe57.StructureNode(imf)
    for key, values in columns.items():
        prototype.set(key, _float_node(libe57, imf, values, libe57.E57_DOUBLE))
    if "intensity" in properties:
        values = np.asarray(properties["intensity"], dtype=np.float64)[rows]
        columns["intensity"] = values
        prototype.set("intensity", _float_node(libe57, imf, values, libe57.E57_SINGLE))
    if all(c in properties for c in ("red", "green", "blue")):
        for key, c in (("colorRed", "red"), ("colorGreen", "green"), ("colorBlue", "blue")):
            columns[key] = np.asarray(properties[c], dtype=np.uint8)[rows]
            prototype.set(key, libe57.IntegerNode(imf, 0, 0, 255))
    if "row" in properties and "column" in properties:
        for key, c in (("rowIndex", "row"), ("columnIndex", "column")):
            values = fit_integer(c, np.asarray(properties[c]), np.uint16, f"E57 {key}").astype(np.uint16)[rows]
            low = int(values.min()) if len(values) else 0
            high = int(values.max()) if len(values) else 0
            columns[key] = values
            prototype.set(key, libe57.IntegerNode(imf, low, low, high))
    if normals is not None:
        local_normals = np.asarray(normals, dtype=np.float64)[rows] @ rotation_matrix
        for j, key in enumerate(_NOR_FIELDS):
            columns[key] = np.ascontiguousarray(local_normals[:, j])
            prototype.set(key, libe57.FloatNode(imf, 0.0, libe57.E57_SINGLE, -1.0, 1.0))
    points_node = libe57.CompressedVectorNode(imf, prototype, libe57.VectorNode(imf, True))
    scan.set("points", points_node)
    e57.data3d.append(scan)
    count = len(rows)
    buffers = libe57.VectorSourceDestBuffer()
    for key, values in columns.items():
        columns[key] = np.ascontiguousarray(values)
        buffers.append(libe57.SourceDestBuffer(imf, key, columns[key], max(count, 1), True,
                                               True))
    writer = points_node.writer(buffers)
    try:
        if count:
            writer.write(count)
    finally:
        writer.close()

"""E57 (ASTM E2807) reading through pye57 (libE57Format): the ``e57`` extra.

Every scan is read in the file's order and put into the file's global frame by its pose; each
point's viewpoint is the origin of its scan (the scanner position). Attributes kept: intensity,
colour (``red green blue``) and the row/column grid index where the scan has them, plus
``scan_index`` when there are several scans. Writing E57 is not supported: pye57 stores
coordinates as float32 and has no normal fields, so an oriented E57 cloud would lose both.
"""

from __future__ import annotations

import os

import numpy as np

from ._common import PointCloud, PointCloudFormatError, first_line, require

_ATTRIBUTES = {"intensity": "intensity", "colorRed": "red", "colorGreen": "green",
               "colorBlue": "blue", "rowIndex": "row", "columnIndex": "column"}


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
    names = [name for name in _ATTRIBUTES.values() if all(name in a for _, a in parts)]
    properties = {name: np.concatenate([a[name] for _, a in parts]) for name in names}
    counts = [len(xyz) for xyz, _ in parts]
    viewpoint = viewpoints = None
    if len(parts) == 1:
        viewpoint = origins[0]
    else:
        properties["scan_index"] = np.repeat(np.arange(len(parts), dtype=np.uint32), counts)
        viewpoints = np.repeat(np.array(origins), counts, axis=0)
    return PointCloud(points, properties, "e57", np.dtype(np.float64), viewpoint=viewpoint,
                      viewpoints=viewpoints, meta={"e57": {"scans": scans}})


def writer(*_):
    """Writing E57 is not supported (see the module docstring); always raises ValueError."""
    raise ValueError("writing E57 is not supported: pye57 stores coordinates as float32 and "
                     "cannot store normals; write .ply, .las/.laz, .pcd or .npz instead")

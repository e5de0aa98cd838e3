"""PTX: Leica Cyclone's ASCII format for terrestrial scans (read only; NumPy only).

A PTX file holds one or more scans. Each starts with a 10-line header: the number of columns,
the number of rows, the scanner's registered position and its three axes (three numbers a
line), and a 4x4 transformation matrix (four numbers a line, row-vector convention: a point's
coordinates are ``[x y z 1] @ M``, the last line the translation). Then come columns x rows
lines, one per cell of the scan's grid, column by column: ``x y z intensity`` or ``x y z
intensity red green blue`` in the scanner's own coordinates, a cell without a return written
as ``0 0 0`` (as PDAL's ``readers.ptx`` and CloudCompare read it).

Reading drops the empty cells and applies each scan's matrix. Each point's viewpoint is its
scanner: the scanner's origin mapped by the same matrix, i.e. the matrix's translation (the
header's "registered position" lines are in the registration's frame, which differs from the
points' when the export applied a user coordinate system; they are kept in ``meta["ptx"]``).
A matrix written the other way round (translation in the last column, last row ``0 0 0 1``) is
read as such. PTX has no field for normals, so an oriented PTX scan is written as another
format (E57 keeps the scans and their positions, PLY every property).
"""

from __future__ import annotations

import numpy as np

from ._common import PointCloud, PointCloudFormatError
from ._text import colour_column, numbers, parse_lines, read_lines

HEADER_LINES = 10
#: How far the matrix's affine column or row may stray from (0, 0, 0, 1).
_AFFINE_TOLERANCE = 1e-6


def _header_numbers(lines):
    """The 10 header lines' numbers ``(columns, rows, position (3,), axes (3, 3), matrix
    (4, 4))``, or a str saying what is wrong."""
    if len(lines) < HEADER_LINES:
        return f"a scan header has {HEADER_LINES} lines, found {len(lines)}"
    sizes = []
    for line in lines[:2]:
        tokens = line.split()
        if len(tokens) != 1 or not tokens[0].isdigit() or int(tokens[0]) == 0:
            return f"expected a positive number of columns or rows, got {line.strip()[:40]!r}"
        sizes.append(int(tokens[0]))
    rows3 = [numbers(line) for line in lines[2:6]]
    rows4 = [numbers(line) for line in lines[6:10]]
    if any(r is None or len(r) != 3 for r in rows3):
        return "the scanner position and axes must be 4 lines of 3 numbers"
    if any(r is None or len(r) != 4 for r in rows4):
        return "the transformation matrix must be 4 lines of 4 numbers"
    position, axes, matrix = np.array(rows3[0]), np.array(rows3[1:]), np.array(rows4)
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(axes)) and np.all(np.isfinite(matrix))):
        return "non-finite numbers in the header"
    return sizes[0], sizes[1], position, axes, matrix


def looks_like_ptx(head):
    """Whether `head` (the file's first bytes) starts like a PTX scan header."""
    lines = head.split(b"\n")
    if len(lines) <= HEADER_LINES:  # the header and at least the start of a point line
        return False
    try:
        text = [line.decode("ascii") for line in lines[:HEADER_LINES]]
    except UnicodeDecodeError:
        return False
    return not isinstance(_header_numbers(text), str)


def _row_vector_matrix(matrix):
    """`matrix` as ``[x y z 1] @ M`` (transposed when its translation is in the last column),
    or None when it is not affine either way."""
    affine = np.array([0.0, 0.0, 0.0, 1.0])
    if np.allclose(matrix[:, 3], affine, atol=_AFFINE_TOLERANCE):
        return matrix
    if np.allclose(matrix[3], affine, atol=_AFFINE_TOLERANCE):
        return matrix.T
    return None


def read(path):
    """Read every scan of a PTX file.

    Parameters
    ----------
    path : Path

    Returns
    -------
    PointCloud
        ``points`` (n, 3) float64 in the matrices' frame, scans in file order, empty cells left
        out; ``properties`` ``intensity`` (float32, as written: usually 0-1), ``red green
        blue`` (uint8, where every scan has them), ``row`` and ``column`` (the cell in the scan's
        grid) and, for several scans, ``scan_index``; ``viewpoint`` (3,) the scanner's position
        when there is one scan, else ``viewpoints`` (n, 3) each point's; ``meta["ptx"]["scans"]``
        each scan's columns, rows, registered position and axes, matrix as written and as
        ``[x y z 1] @ transform``.

    Raises
    ------
    PointCloudFormatError
        A malformed header, a point line with the wrong number of values, a non-number, or a
        scan cut short (the message names the line).
    """
    data, starts, ends, n_lines = read_lines(path)
    scans, parts = [], []
    line = 0
    while line < n_lines and not data[starts[line]:ends[line]].strip():
        line += 1
    while line < n_lines:
        header_end = min(line + HEADER_LINES, n_lines)
        header = _header_numbers([data[starts[i]:ends[i]].decode("ascii", "replace")
                                  for i in range(line, header_end)])
        if isinstance(header, str):
            raise PointCloudFormatError(path, f"scan {len(scans)}: {header}", line=line + 1)
        columns, rows, position, axes, matrix = header
        transform = _row_vector_matrix(matrix)
        if transform is None:
            raise PointCloudFormatError(path, f"scan {len(scans)}: the transformation matrix is not "
                                              "affine (no 0 0 0 1 column or row)", line=line + 7)
        first, cells = line + HEADER_LINES, columns * rows
        if first + cells > n_lines:
            raise PointCloudFormatError(path, f"scan {len(scans)}: {columns} x {rows} = {cells} point lines "
                                              f"expected, the file ends after {n_lines - first}",
                                        line=n_lines)
        values, width = parse_lines(data, starts, ends, first, cells, (4, 7), path,
                                    what="point line (x y z intensity [red green blue])")
        local = values[:, :3]
        filled = np.any(local != 0.0, axis=1)
        kept = np.flatnonzero(filled)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported below
            xyz = local[kept] @ transform[:3, :3] + transform[3, :3]
        attributes = {"intensity": values[kept, 3].astype(np.float32)}
        if width == 7:
            for k, name in enumerate(("red", "green", "blue")):
                attributes[name] = colour_column(values[kept, 4 + k], path, first + 1)
        attributes["row"] = (kept % rows).astype(np.uint32)
        attributes["column"] = (kept // rows).astype(np.uint32)
        parts.append((xyz, attributes))
        scans.append({"columns": columns, "rows": rows, "points": len(kept), "position": position, "axes": axes,
                      "matrix": matrix, "transform": transform, "viewpoint": transform[3, :3].copy()})
        line = first + cells
        while line < n_lines and not data[starts[line]:ends[line]].strip():
            line += 1
    if not scans:
        raise PointCloudFormatError(path, "no scan (the file is empty)", line=1)
    points = np.concatenate([xyz for xyz, _ in parts])
    if not np.all(np.isfinite(points)):
        raise PointCloudFormatError(path, "non-finite coordinates")
    names = [name for name in parts[0][1] if all(name in a for _, a in parts)]
    properties = {name: np.concatenate([a[name] for _, a in parts]) for name in names}
    counts = [len(xyz) for xyz, _ in parts]
    viewpoint = viewpoints = None
    if len(scans) == 1:
        viewpoint = scans[0]["viewpoint"]
    else:
        properties["scan_index"] = np.repeat(np.arange(len(scans), dtype=np.uint32), counts)
        viewpoints = np.repeat(np.array([s["viewpoint"] for s in scans]), counts, axis=0)
    return PointCloud(points, properties, "ptx", np.dtype(np.float64), viewpoint=viewpoint,
                      viewpoints=viewpoints, meta={"ptx": {"scans": scans}})


def select_meta(source, properties, n):
    """``meta["ptx"]`` of `PointCloud.select` (`properties` already picked, `n` points): each
    scan's count of the points kept, from the picked ``scan_index`` (a scan may be left with
    none; its pose is kept)."""
    scans, index = source["scans"], properties.get("scan_index")
    counts = [n] if index is None else np.bincount(np.asarray(index, dtype=np.int64), minlength=len(scans))
    return dict(source, scans=[dict(s, points=int(c)) for s, c in zip(scans, counts)])

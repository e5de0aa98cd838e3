"""XYZ text: ``x y z [nx ny nz]`` per line (whitespace or comma separated, ``#`` comments).

Six values a line are ``x y z nx ny nz``, or ``x y z red green blue`` where the last three are
0-255 integers (not all 0 or 1): no normal is.
"""

from __future__ import annotations

import numpy as np

from ._common import NORMAL_NAMES, XYZ_NAMES, PointCloud, PointCloudFormatError
from ._text import _chunks, _line_token_counts, _parse_floats, _show, _token_float, is_colour, \
    _write_text_rows


def _strip_comments(chunk):
    if b"," in chunk:
        chunk = chunk.replace(b",", b" ")
    if b"#" in chunk:
        chunk = b"\n".join(line.split(b"#", 1)[0] for line in chunk.split(b"\n"))
    return chunk


def read(data, path):
    """XYZ text: ``x y z [extra...]`` per line, whitespace or comma separated."""
    if b"\r" in data and b"\n" not in data:  # classic Mac OS line endings
        data = data.replace(b"\r", b"\n")
    xyz_parts, normal_parts = [], []
    six = True  # every data line has exactly six numeric columns so far
    line_base = 1
    for _, raw in _chunks(data):
        chunk = _strip_comments(raw)
        counts, starts = _line_token_counts(chunk)
        lines_here = len(counts) if raw.endswith(b"\n") else len(counts) - 1
        nonblank = np.flatnonzero(counts)
        widths = counts[nonblank]
        short = np.flatnonzero(widths < 3)
        if short.size:
            i = int(nonblank[short[0]])
            raise PointCloudFormatError(
                path, f"expected at least 3 columns (x y z), found {int(counts[i])}",
                line=line_base + i)
        values = _parse_floats(chunk, int(widths.sum()))
        if not len(widths):
            pass
        elif values is not None:
            first = np.concatenate([[0], np.cumsum(widths)[:-1]]).astype(np.int64)
            xyz_parts.append(values[first[:, None] + np.arange(3)])
            if six and np.all(widths == 6):
                normal_parts.append(values[first[:, None] + np.arange(3, 6)])
            else:
                six = False
        else:
            xyz, normals = _parse_xyz_lines(chunk, path, line_base)
            xyz_parts.append(xyz)
            if six and normals is not None:
                normal_parts.append(normals)
            else:
                six = False
        line_base += lines_here
    points = np.concatenate(xyz_parts) if xyz_parts else np.zeros((0, 3))
    points = points.reshape(-1, 3)
    properties = {}
    if six and len(points):
        normals = np.concatenate(normal_parts)
        # x y z r g b (CloudCompare's ASCII export with colour): integers of 0-255, which no
        # normal is.
        names = ("red", "green", "blue") if is_colour(normals) else NORMAL_NAMES
        properties = {name: np.ascontiguousarray(normals[:, j].astype(np.uint8) if names[0] == "red"
                                                 else normals[:, j])
                      for j, name in enumerate(names)}
    return PointCloud(points, properties, "xyz", np.dtype(np.float64))


def _parse_xyz_lines(chunk, path, line_base):
    """Slow path for a chunk the fast parser rejected: find the bad token or ignore extras."""
    xyz, extras, six = [], [], True
    for i, line in enumerate(chunk.split(b"\n")):
        tokens = line.split()
        if not tokens:
            continue
        row = []
        for column, token in enumerate(tokens[:3]):
            value = _token_float(token)
            if value is None:
                raise PointCloudFormatError(
                    path, f"bad number {_show(token)} in column {column + 1}",
                    line=line_base + i)
            row.append(value)
        xyz.append(row)
        if six:
            rest = [_token_float(t) for t in tokens[3:]] if len(tokens) == 6 else [None]
            if any(v is None for v in rest):
                six = False
            else:
                extras.append(rest)
    xyz = np.array(xyz, dtype=np.float64).reshape(-1, 3)
    normals = np.array(extras, dtype=np.float64).reshape(-1, 3) if six else None
    return xyz, normals


def writer(columns, coord_dtype, with_normals):
    names = list(XYZ_NAMES) + (list(NORMAL_NAMES) if with_normals else [])
    kept = [(name, c) for name, c in columns if name in names]
    n = len(kept[0][1])

    def write(f):
        _write_text_rows(f, kept, n)
    return write

"""XYZ text: ``x y z [nx ny nz]`` per line (whitespace or comma separated, ``#`` comments).

Six values a line are ``x y z nx ny nz``, or ``x y z red green blue`` where the last three are
0-255 integers (not all 0 or 1): no normal is. Other extra columns are kept by position
(``column_3`` ...) where every line has as many. CloudCompare's ASCII export may start with a
header of column names (``//X Y Z R G B intensity Nx Ny Nz``) and a point count: the names then
say what each column is.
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
    """XYZ text: ``x y z [extra...]`` per line, whitespace or comma separated.

    Where every line has the same number of values, the extra columns are kept: three as
    normals ``nx ny nz`` (or colour ``red green blue`` where they are 0-255 integers), a
    trailing colour triple after one more value as ``column_3`` and colour, any other as
    ``column_3``, ``column_4`` ... (which column means what is the writer's, not the file's,
    to say). Lines of different widths keep ``x y z`` only.
    """
    if b"\r" in data and b"\n" not in data:  # classic Mac OS line endings
        data = data.replace(b"\r", b"\n")
    names, count, start, skipped = _cloudcompare_header(data)
    xyz_parts, extra_parts = [], []
    width = None  # the one number of values on every data line so far; -1 once they differ
    line_base = 1 + skipped
    for _, raw in _chunks(data, start):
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
        if len(widths):
            if values is not None:
                first = np.concatenate([[0], np.cumsum(widths)[:-1]]).astype(np.int64)
                xyz = values[first[:, None] + np.arange(3)]
                here = int(widths[0]) if np.all(widths == widths[0]) else -1
                extras = values.reshape(-1, here)[:, 3:] if here > 3 else None
            else:
                xyz, extras = _parse_xyz_lines(chunk, path, line_base)
                here = -1 if extras is None else 3 + extras.shape[1]
            xyz_parts.append(xyz)
            width = here if width in (None, here) else -1
            if width > 3:
                extra_parts.append(extras)
        line_base += lines_here
    points = np.concatenate(xyz_parts) if xyz_parts else np.zeros((0, 3))
    points = points.reshape(-1, 3)
    if count is not None and count != len(points):
        raise PointCloudFormatError(path, f"the count line says {count} points but {len(points)} follow", line=skipped)
    properties = {}
    if width is not None and width > 3 and len(points):
        extras = np.concatenate(extra_parts)
        named = names is not None and len(names) == width and [n.lower() for n in names[:3]] == list(XYZ_NAMES)
        properties = _named_columns(names[3:], extras) if named else _extra_columns(extras)
    return PointCloud(points, properties, "xyz", np.dtype(np.float64))


#: CloudCompare's ASCII header names for the columns dipole-rs reads by meaning.
_CLOUDCOMPARE_NAMES = {"nx": "nx", "ny": "ny", "nz": "nz", "r": "red", "g": "green", "b": "blue", "a": "alpha"}


def _cloudcompare_header(data):
    """``(names, count, offset, lines)`` of what precedes the points: CloudCompare's header
    line of column names (``//X Y Z ...``, spaces or commas; None where there is none), then a
    line holding just the point count (its ``-ADD_PTS_COUNT``; None where there is none), and
    the byte offset and number of lines after them."""
    names = count = None
    start = lines = 0

    def line_at(pos):
        end = data.find(b"\n", pos)
        return (data[pos:], len(data)) if end == -1 else (data[pos:end], end + 1)

    line, after = line_at(0)
    if line.lstrip().startswith(b"//"):
        names = [n.decode("utf-8", "replace") for n in line.lstrip()[2:].replace(b",", b" ").split()]
        start, lines = after, 1
        line, after = line_at(start)
    tokens = _strip_comments(line).split()
    if len(tokens) == 1 and tokens[0].isdigit():
        count, start, lines = int(tokens[0]), after, lines + 1
    return names, count, start, lines


def _named_columns(names, extras):
    """The properties of the columns after x y z by their names in CloudCompare's header:
    normals, colour (0-255 integers as uint8) and the scalar fields under their own names."""
    properties = {}
    for j, name in enumerate(names):
        key = _CLOUDCOMPARE_NAMES.get(name.lower(), "".join(c if c.isalnum() else "_" for c in name))
        while key in properties or key in XYZ_NAMES:
            key += "_"
        column = np.ascontiguousarray(extras[:, j])
        colour = key in ("red", "green", "blue", "alpha") and np.all((column >= 0) & (column <= 255)
                                                                       & (column == np.round(column)))
        properties[key] = column.astype(np.uint8) if colour else column
    if not all(name in properties for name in NORMAL_NAMES):
        for name in NORMAL_NAMES:  # a lone nx is no normal
            if name in properties:
                properties[f"column_{name}"] = properties.pop(name)
    return properties


def _extra_columns(extras):
    """The properties of the columns after x y z (see `read`)."""
    if extras.shape[1] == 3:
        if is_colour(extras):  # x y z r g b, CloudCompare's ASCII export with colour
            return {name: extras[:, j].astype(np.uint8) for j, name in enumerate(("red", "green", "blue"))}
        return {name: np.ascontiguousarray(extras[:, j]) for j, name in enumerate(NORMAL_NAMES)}
    if extras.shape[1] == 4 and is_colour(extras[:, 1:]):  # x y z value r g b (PTS without its count)
        return {"column_3": np.ascontiguousarray(extras[:, 0]),
                **{name: extras[:, 1 + j].astype(np.uint8) for j, name in enumerate(("red", "green", "blue"))}}
    return {f"column_{3 + j}": np.ascontiguousarray(extras[:, j]) for j in range(extras.shape[1])}


def _parse_xyz_lines(chunk, path, line_base):
    """Slow path for a chunk the fast parser rejected: find the bad token in x y z; the extra
    columns as (m, w) where every line has the same number w of numbers after x y z, else None."""
    xyz, extras, same = [], [], True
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
        if same:
            rest = [_token_float(t) for t in tokens[3:]]
            if any(v is None for v in rest) or (extras and len(rest) != len(extras[0])):
                same = False
            else:
                extras.append(rest)
    xyz = np.array(xyz, dtype=np.float64).reshape(-1, 3)
    if not same or not extras or not extras[0]:
        return xyz, (np.zeros((len(xyz), 0)) if same else None)
    return xyz, np.array(extras, dtype=np.float64)


def writer(columns, coord_dtype, with_normals):
    names = list(XYZ_NAMES) + (list(NORMAL_NAMES) if with_normals else [])
    kept = [(name, c) for name, c in columns if name in names]
    n = len(kept[0][1])

    def write(f):
        _write_text_rows(f, kept, n)
    return write

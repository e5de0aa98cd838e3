"""PTS: Leica Cyclone's plain point export (read only; NumPy only).

A line with the number of points, then one line per point: ``x y z``, ``x y z intensity``,
``x y z red green blue`` or ``x y z intensity red green blue`` (as PDAL's ``readers.pts`` and
CloudCompare read it); several such blocks may follow one another (one per scan). Unlike PTX,
PTS keeps no scanner position, so the cloud gets no viewpoint. Six values whose last three are
not 0-255 integers are read as ``x y z nx ny nz``, as XYZ text is.
"""

from __future__ import annotations

import numpy as np

from ._common import NORMAL_NAMES, PointCloud, PointCloudFormatError
from ._text import colour_column, is_colour, numbers, parse_lines, read_lines

#: Values per point line that PTS files hold.
WIDTHS = (3, 4, 6, 7)


def _count(line):
    tokens = line.split()
    return int(tokens[0]) if len(tokens) == 1 and tokens[0].isdigit() else None


def looks_like_pts(head):
    """Whether `head` (the file's first bytes) starts like a PTS file: a point count, then a
    line of 3, 4, 6 or 7 numbers."""
    lines = head.split(b"\n")
    if len(lines) < 3 or _count(lines[0]) is None:
        return False
    values = numbers(lines[1])
    return values is not None and len(values) in WIDTHS


def read(path):
    """Read every block of a PTS file.

    Parameters
    ----------
    path : Path

    Returns
    -------
    PointCloud
        ``points`` (n, 3) float64; ``properties`` ``intensity`` (float32, as written: Leica's
        -2048 to 2047), ``red green blue`` (uint8) or ``nx ny nz`` where the lines hold them,
        and ``scan_index`` when there are several blocks.

    Raises
    ------
    PointCloudFormatError
        A missing or wrong count, a line with another number of values, a non-number.
    """
    data, starts, ends, n_lines = read_lines(path)
    blocks, line, width = [], 0, None
    while line < n_lines:
        text = data[starts[line]:ends[line]]
        if not text.strip():
            line += 1
            continue
        count = _count(text)
        if count is None:
            raise PointCloudFormatError(path, f"expected a point count, got {text.strip()[:40].decode('ascii', 'replace')!r}",
                                        line=line + 1)
        if line + 1 + count > n_lines:
            raise PointCloudFormatError(path, f"the count says {count} points, the file ends after "
                                              f"{n_lines - line - 1}", line=n_lines)
        if count:
            values, found = parse_lines(data, starts, ends, line + 1, count, WIDTHS if width is None else (width,),
                                        path)
            width = found
            blocks.append((values, line + 2))
        line += 1 + count
    if not blocks:
        return PointCloud(np.zeros((0, 3)), {}, "pts", np.dtype(np.float64))
    values = np.concatenate([v for v, _ in blocks])
    points = np.ascontiguousarray(values[:, :3])
    if not np.all(np.isfinite(points)):
        raise PointCloudFormatError(path, "non-finite coordinates")
    properties = {}
    if width in (4, 7):
        properties["intensity"] = values[:, 3].astype(np.float32)
    if width == 6 and not is_colour(values[:, 3:6]):
        for k, name in enumerate(NORMAL_NAMES):
            properties[name] = np.ascontiguousarray(values[:, 3 + k])
    elif width in (6, 7):
        for k, name in enumerate(("red", "green", "blue")):
            properties[name] = colour_column(values[:, width - 3 + k], path, blocks[0][1])
    if len(blocks) > 1:
        properties["scan_index"] = np.repeat(np.arange(len(blocks), dtype=np.uint32), [len(v) for v, _ in blocks])
    return PointCloud(points, properties, "pts", np.dtype(np.float64))

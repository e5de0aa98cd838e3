"""Read and write point clouds: PLY (ascii and binary) and XYZ text.

Pure Python and NumPy. Binary PLY is read with structured dtypes and `numpy.frombuffer`,
text with vectorised tokenisation and `numpy.fromstring`, so clouds of millions of points load
in seconds. Every malformed input raises `PointCloudFormatError` (a `ValueError`) whose message
names the file, the problem and, where it applies, the line, byte offset or vertex index.
Writes are atomic: a temporary file beside the target is written, flushed, synced and renamed
over it, so a failed or interrupted write never leaves a partial file behind.
"""

from __future__ import annotations

import os
import struct
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["PointCloud", "PointCloudFormatError", "read_point_cloud", "write_point_cloud"]

# PLY scalar type names -> NumPy type codes (byte order is added per file).
_PLY_TYPES = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}
# NumPy type codes -> the PLY names we write.
_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
              "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}
_STRUCT_CODES = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}
_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_NORMAL_NAMES = ("nx", "ny", "nz")
_XYZ_NAMES = ("x", "y", "z")

_MAX_HEADER_LINE = 1 << 16  # bytes; a longer header line means this is no PLY header
_CHUNK_BYTES = 1 << 24  # text is tokenised in chunks of about this many bytes
_CHUNK_ROWS = 1 << 20  # rows per write call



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
    """A point cloud read from a file.

    Attributes
    ----------
    points : (n, 3) float64
        Coordinates (the file's x, y, z converted to float64).
    properties : dict of str to (n,) ndarray
        Every other per-vertex property in file order, each in its original dtype (native byte
        order), including nx, ny, nz when the file has them.
    format : str
        ``"ply-ascii"``, ``"ply-binary_little_endian"``, ``"ply-binary_big_endian"`` or ``"xyz"``.
    coord_dtype : numpy.dtype
        The dtype the coordinates had in the file (float64 for XYZ text).
    """

    points: np.ndarray
    properties: dict = field(default_factory=dict)
    format: str = "xyz"
    coord_dtype: np.dtype = field(default_factory=lambda: np.dtype(np.float64))

    def __len__(self):
        return len(self.points)

    @property
    def normals(self):
        """(n, 3) float64 normals from the nx, ny, nz properties, or None if any is missing."""
        if not all(name in self.properties for name in _NORMAL_NAMES):
            return None
        return np.column_stack([np.asarray(self.properties[name], dtype=np.float64)
                                for name in _NORMAL_NAMES])


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def read_point_cloud(path):
    """Read a PLY or XYZ point cloud.

    A file whose content starts with ``ply`` is read as PLY; otherwise the extension decides
    (``.ply`` without the magic number is an error, anything else is read as XYZ text).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    PointCloud
        ``points`` is (n, 3) float64; ``properties`` maps every other vertex property to its
        (n,) array.

    Raises
    ------
    PointCloudFormatError
        The file is malformed (the message names the file, the problem and its location).
    OSError
        The file cannot be read.
    """
    path = Path(os.fspath(path))
    with open(path, "rb") as f:
        magic = f.read(3)
        f.seek(0)
        try:
            if magic == b"ply":
                return _read_ply(f, path)
            if path.suffix.lower() == ".ply":
                raise PointCloudFormatError(path, "not a PLY file: missing 'ply' magic number",
                                            line=1)
            return _read_xyz(f.read(), path)
        except (PointCloudFormatError, OSError, MemoryError):
            raise
        except Exception as e:  # struct.error, IndexError, UnicodeError, numpy errors...
            raise PointCloudFormatError(path, f"malformed file ({type(e).__name__}: {e})") from e


@dataclass
class _Property:
    name: str
    code: str  # NumPy type code without byte order ("f4")
    count_code: str | None = None  # list count type, None for scalars

    @property
    def is_list(self):
        return self.count_code is not None


@dataclass
class _Element:
    name: str
    count: int
    line: int
    properties: list = field(default_factory=list)

    @property
    def has_list(self):
        return any(p.is_list for p in self.properties)

    def dtype(self, order):
        return np.dtype([(p.name, order + p.code) for p in self.properties])


def _parse_count(text, path, line):
    if text.isascii() and text.isdigit():
        return int(text)
    if text.startswith("-") and text[1:].isascii() and text[1:].isdigit():
        raise PointCloudFormatError(path, f"negative element count {text}", line=line)
    raise PointCloudFormatError(path, f"element count {text!r} is not a non-negative integer",
                                line=line)


def _read_header(f, path):
    """Parse a PLY header; return (format, elements, number of header lines, data offset)."""
    first = f.readline(_MAX_HEADER_LINE)
    if first.rstrip(b"\r\n").strip() != b"ply":
        raise PointCloudFormatError(path, "not a PLY file: first line must be 'ply'", line=1)
    fmt = None
    elements = []
    lineno = 1
    while True:
        raw = f.readline(_MAX_HEADER_LINE)
        lineno += 1
        if not raw:
            raise PointCloudFormatError(path, "header has no end_header line", line=lineno)
        if not raw.endswith(b"\n") and len(raw) >= _MAX_HEADER_LINE:
            raise PointCloudFormatError(
                path, f"header line longer than {_MAX_HEADER_LINE} bytes (no end_header?)",
                line=lineno)
        tokens = raw.decode("utf-8", "replace").split()
        if not tokens:
            continue
        keyword = tokens[0]
        if keyword in ("comment", "obj_info"):
            continue
        if keyword == "end_header":
            if len(tokens) != 1:
                raise PointCloudFormatError(path, "malformed end_header line", line=lineno)
            break
        if keyword == "format":
            if fmt is not None:
                raise PointCloudFormatError(path, "duplicate format line", line=lineno)
            if len(tokens) != 3:
                raise PointCloudFormatError(
                    path, "malformed format line (expected 'format <type> <version>')",
                    line=lineno)
            if tokens[1] not in _PLY_FORMATS:
                raise PointCloudFormatError(
                    path, f"unknown PLY format {tokens[1]!r} (expected one of "
                          f"{', '.join(_PLY_FORMATS)})", line=lineno)
            fmt = tokens[1]
        elif keyword == "element":
            if len(tokens) != 3:
                raise PointCloudFormatError(
                    path, "malformed element line (expected 'element <name> <count>')",
                    line=lineno)
            if tokens[1] == "vertex" and any(e.name == "vertex" for e in elements):
                raise PointCloudFormatError(path, "duplicate vertex element", line=lineno)
            elements.append(_Element(tokens[1], _parse_count(tokens[2], path, lineno), lineno))
        elif keyword == "property":
            if not elements:
                raise PointCloudFormatError(path, "property line before any element line",
                                            line=lineno)
            element = elements[-1]
            if len(tokens) >= 2 and tokens[1] == "list":
                if len(tokens) != 5:
                    raise PointCloudFormatError(
                        path, "malformed list property (expected "
                              "'property list <count type> <item type> <name>')", line=lineno)
                count_type, item_type, name = tokens[2], tokens[3], tokens[4]
                for t in (count_type, item_type):
                    if t not in _PLY_TYPES:
                        raise PointCloudFormatError(path, f"unknown property type {t!r}",
                                                    line=lineno)
                if _PLY_TYPES[count_type] not in _STRUCT_CODES:
                    raise PointCloudFormatError(
                        path, f"list count type {count_type!r} is not an integer type",
                        line=lineno)
                prop = _Property(name, _PLY_TYPES[item_type], _PLY_TYPES[count_type])
            else:
                if len(tokens) != 3:
                    raise PointCloudFormatError(
                        path, "malformed property line (expected 'property <type> <name>')",
                        line=lineno)
                if tokens[1] not in _PLY_TYPES:
                    raise PointCloudFormatError(path, f"unknown property type {tokens[1]!r}",
                                                line=lineno)
                prop = _Property(tokens[2], _PLY_TYPES[tokens[1]])
            if any(p.name == prop.name for p in element.properties):
                raise PointCloudFormatError(
                    path, f"duplicate property {prop.name!r} in element {element.name!r}",
                    line=lineno)
            element.properties.append(prop)
        else:
            raise PointCloudFormatError(path, f"unknown header keyword {keyword!r}",
                                        line=lineno)
    if fmt is None:
        raise PointCloudFormatError(path, "header has no format line")
    return fmt, elements, lineno, f.tell()


def _read_ply(f, path):
    fmt, elements, header_lines, data_offset = _read_header(f, path)
    vertex_index = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if vertex_index is None:
        raise PointCloudFormatError(path, "no vertex element in header")
    vertex = elements[vertex_index]
    for p in vertex.properties:
        if p.is_list:
            raise PointCloudFormatError(
                path, f"list property {p.name!r} on the vertex element is not supported",
                line=vertex.line)
    present = {p.name for p in vertex.properties}
    for name in _XYZ_NAMES:
        if name not in present:
            raise PointCloudFormatError(path, f"vertex element has no {name!r} property",
                                        line=vertex.line)
    before = elements[:vertex_index]
    if fmt == "ascii":
        columns = _read_ascii_vertices(f.read(), path, before, vertex, header_lines + 1)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        columns = _read_binary_vertices(f, path, before, vertex, order, data_offset)
    coord_dtype = np.result_type(*(np.dtype(_code(vertex, n)) for n in _XYZ_NAMES))
    points = np.empty((vertex.count, 3), dtype=np.float64)
    for axis, name in enumerate(_XYZ_NAMES):
        points[:, axis] = columns[name]
    properties = {p.name: columns[p.name] for p in vertex.properties if p.name not in _XYZ_NAMES}
    return PointCloud(points, properties, f"ply-{fmt}", coord_dtype)


def _code(element, name):
    return next(p.code for p in element.properties if p.name == name)


def _truncated(path, what, needed, offset, available, vertex=None):
    return PointCloudFormatError(
        path, f"file is truncated: {what} needs {needed} bytes from byte {offset} but only "
              f"{max(available, 0)} remain", byte=offset, vertex=vertex)


def _read_binary_vertices(f, path, before, vertex, order, data_offset):
    size = os.fstat(f.fileno()).st_size
    offset = data_offset
    buffer, buffer_offset = None, 0
    for element in before:
        if not element.has_list:
            needed = element.count * element.dtype(order).itemsize
            if offset + needed > size:
                raise _truncated(path, f"element {element.name!r} ({element.count} rows)",
                                 needed, offset, size - offset)
            offset += needed
            continue
        if buffer is None:
            f.seek(offset)
            buffer, buffer_offset = f.read(), offset
        offset = buffer_offset + _skip_list_element(
            buffer, offset - buffer_offset, element, order, path, buffer_offset)

    dtype = vertex.dtype(order)
    needed = vertex.count * dtype.itemsize
    if buffer is None:  # read just the vertex bytes (checking the size first)
        available = size - offset
        if available >= needed:
            f.seek(offset)
            buffer, buffer_offset = f.read(needed), offset
            available = len(buffer)  # the file may have shrunk meanwhile
    else:
        available = len(buffer) - (offset - buffer_offset)
    if available < needed:
        raise _truncated(path, f"vertex data ({vertex.count} vertices of {dtype.itemsize} bytes)",
                         needed, offset, available, vertex=available // max(dtype.itemsize, 1))
    rows = np.frombuffer(buffer, dtype=dtype, count=vertex.count, offset=offset - buffer_offset)
    return {p.name: rows[p.name].astype(np.dtype(p.code)) for p in vertex.properties}


def _skip_list_element(buffer, pos, element, order, path, base):
    """Return the offset just past `element` (which has list properties) in `buffer`."""
    n = element.count
    if n == 0:
        return pos
    # Fast path: every row has the list lengths of the first row (triangle meshes...).
    lengths, p = [], pos
    for prop in element.properties:
        if prop.is_list:
            count_size = np.dtype(prop.count_code).itemsize
            if p + count_size > len(buffer):
                break
            c = struct.unpack_from(order + _STRUCT_CODES[prop.count_code], buffer, p)[0]
            if c < 0:
                break
            lengths.append(c)
            p += count_size + c * np.dtype(prop.code).itemsize
        else:
            p += np.dtype(prop.code).itemsize
        if p > len(buffer):
            break
    else:
        fields, it = [], iter(lengths)
        for j, prop in enumerate(element.properties):
            if prop.is_list:
                fields.append((f"c{j}", order + prop.count_code))
                c = next(it)
                if c:
                    fields.append((f"v{j}", order + prop.code, (c,)))
            else:
                fields.append((f"s{j}", order + prop.code))
        row = np.dtype(fields)
        if pos + n * row.itemsize <= len(buffer):
            rows = np.frombuffer(buffer, dtype=row, count=n, offset=pos)
            it = iter(lengths)
            if all(np.all(rows[f"c{j}"] == next(it))
                   for j, prop in enumerate(element.properties) if prop.is_list):
                return pos + n * row.itemsize
    # General path: walk row by row.
    steps = []
    for prop in element.properties:
        if prop.is_list:
            steps.append((order + _STRUCT_CODES[prop.count_code],
                          np.dtype(prop.count_code).itemsize, np.dtype(prop.code).itemsize))
        else:
            steps.append((None, np.dtype(prop.code).itemsize, 0))
    end = len(buffer)
    for i in range(n):
        for code, size, item in steps:
            if pos + size > end:
                raise _truncated(path, f"row {i} of element {element.name!r}", size, base + pos,
                                 end - pos)
            if code is None:
                pos += size
                continue
            c = struct.unpack_from(code, buffer, pos)[0]
            if c < 0:
                raise PointCloudFormatError(
                    path, f"negative list length {c} in row {i} of element {element.name!r}",
                    byte=base + pos)
            pos += size + c * item
        if pos > end:
            raise _truncated(path, f"row {i} of element {element.name!r}", pos - end,
                             base + end, 0)
    return pos


def _line_token_counts(chunk):
    """Whitespace-separated tokens per line of `chunk` (bytes) and the byte where each starts."""
    buf = np.frombuffer(chunk, dtype=np.uint8)
    if buf.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ws = buf <= 32  # ASCII whitespace, as bytes.split() and C isspace() see it
    ws &= (buf == 32) | ((buf >= 9) & (buf <= 13))
    starts = ~ws
    starts[1:] &= ws[:-1]
    token_starts = np.flatnonzero(starts)
    newlines = np.flatnonzero(buf == 10)
    n_lines = len(newlines) + (0 if buf[-1] == 10 else 1)
    bounds = np.empty(n_lines + 1, dtype=np.int64)
    bounds[0] = 0
    bounds[1:len(newlines) + 1] = newlines + 1
    bounds[n_lines] = len(buf)
    counts = np.diff(np.searchsorted(token_starts, bounds))
    return counts, bounds[:n_lines]


def _chunks(data, start=0):
    """Yield (offset, piece) of `data` from `start`, cut just after newlines."""
    pos, n, size = start, len(data), max(int(_CHUNK_BYTES), 1)
    while pos < n:
        end = pos + size
        if end < n:
            cut = data.rfind(b"\n", pos, end)
            if cut == -1:
                cut = data.find(b"\n", end)
            end = n if cut == -1 else cut + 1
        else:
            end = n
        yield pos, data[pos:end]
        pos = end


def _parse_floats(text, expected):
    """All whitespace-separated numbers in `text`, or None unless there are exactly `expected`."""
    if expected == 0:
        return np.zeros(0, dtype=np.float64)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = np.fromstring(text, dtype=np.float64, sep=" ")
    except ValueError:
        return None
    return values if values.size == expected else None


def _token_float(token):
    """float(token) or None, accepting what `numpy.fromstring` accepts."""
    if b"_" in token:
        return None
    try:
        return float(token)
    except ValueError:
        return None


def _show(token):
    text = token.decode("utf-8", "replace")
    return repr(text if len(text) <= 40 else text[:40] + "...")


def _read_ascii_vertices(data, path, before, vertex, first_line):
    """Vertex columns of an ascii PLY body `data` whose first line is number `first_line`."""
    skip = sum(e.count for e in before)
    n, names = vertex.count, [p.name for p in vertex.properties]
    width = len(names)
    seen = 0  # non-blank lines so far
    line_numbers, line_counts, line_starts = [], [], []
    line_base = first_line
    for offset, chunk in _chunks(data):
        if seen >= skip + n:
            break
        counts, starts = _line_token_counts(chunk)
        nonblank = np.flatnonzero(counts)
        ordinal = seen + np.arange(len(nonblank))
        take = nonblank[(ordinal >= skip) & (ordinal < skip + n)]
        line_numbers.append(line_base + take)
        line_counts.append(counts[take])
        line_starts.append(offset + starts[take])
        seen += len(nonblank)
        line_base += len(counts) if chunk.endswith(b"\n") else len(counts) - 1
    if seen < skip:
        element = before[-1]
        for e in before:
            skip_e = e.count
            if seen < skip_e:
                element = e
                break
            seen -= skip_e
        raise PointCloudFormatError(
            path, f"file is truncated: element {element.name!r} declares {element.count} rows "
                  f"but the file ends after {seen}", line=line_base)
    got = seen - skip
    if got < n:
        raise PointCloudFormatError(
            path, f"file is truncated: {n} vertices declared but the file ends after {got}",
            line=line_base, vertex=got)
    numbers = np.concatenate(line_numbers) if line_numbers else np.zeros(0, np.int64)
    counts = np.concatenate(line_counts) if line_counts else np.zeros(0, np.int64)
    starts = np.concatenate(line_starts) if line_starts else np.zeros(0, np.int64)
    wrong = np.flatnonzero(counts != width)
    if wrong.size:
        i = int(wrong[0])
        raise PointCloudFormatError(
            path, f"expected {width} values per vertex ({' '.join(names)}), found "
                  f"{int(counts[i])}", line=int(numbers[i]), vertex=i)
    if n:
        end = data.find(b"\n", int(starts[-1]))
        end = len(data) if end == -1 else end
        values = _parse_floats(data[int(starts[0]):end], n * width)
        if values is None:
            _raise_bad_ascii_token(data, path, starts, numbers, names)
        values = values.reshape(n, width)
    else:
        values = np.zeros((0, width))
    columns = {}
    for j, prop in enumerate(vertex.properties):
        columns[prop.name] = _cast_column(values[:, j], prop, path, numbers)
    return columns


def _raise_bad_ascii_token(data, path, starts, numbers, names):
    """Locate (by bisection over lines) and report the first token the parser rejects."""

    def end_of(i):
        end = data.find(b"\n", int(starts[i]))
        return len(data) if end == -1 else end

    def parses(lo, hi):
        return _parse_floats(data[int(starts[lo]):end_of(hi - 1)], (hi - lo) * len(names)) \
            is not None

    lo, hi = 0, len(starts)  # invariant: lines lo..hi-1 hold the first bad token
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if parses(lo, mid):
            lo = mid
        else:
            hi = mid
    tokens = data[int(starts[lo]):end_of(lo)].split()
    for name, token in zip(names, tokens):
        if _token_float(token) is None or _parse_floats(token, 1) is None:
            raise PointCloudFormatError(path, f"bad number {_show(token)} for property {name!r}",
                                        line=int(numbers[lo]), vertex=lo)
    raise PointCloudFormatError(path, "vertex data could not be parsed as numbers",
                                line=int(numbers[lo]), vertex=lo)


def _cast_column(column, prop, path, numbers):
    dtype = np.dtype(prop.code)
    if dtype.kind == "f":
        with np.errstate(over="ignore", invalid="ignore"):
            return column.astype(dtype)
    info = np.iinfo(dtype)
    with np.errstate(invalid="ignore"):
        bad = ~((column >= info.min) & (column <= info.max) & (column == np.floor(column)))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PointCloudFormatError(
            path, f"value {float(column[i])!r} of property {prop.name!r} is not a valid "
                  f"{_PLY_NAMES[prop.code]}", line=int(numbers[i]), vertex=i)
    return column.astype(dtype)


def _strip_comments(chunk):
    if b"," in chunk:
        chunk = chunk.replace(b",", b" ")
    if b"#" in chunk:
        chunk = b"\n".join(line.split(b"#", 1)[0] for line in chunk.split(b"\n"))
    return chunk


def _read_xyz(data, path):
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
        properties = {name: np.ascontiguousarray(normals[:, j])
                      for j, name in enumerate(_NORMAL_NAMES)}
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


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def write_point_cloud(path, points, normals, properties=None, *, binary=True, coord_dtype=None):
    """Write a point cloud atomically as PLY, or as XYZ text when `path` ends in ``.xyz``.

    PLY vertices carry ``x y z`` (in `coord_dtype`), then `properties` in their order (any
    x, y, z, nx, ny, nz among them are dropped), then ``nx ny nz`` as float32. XYZ lines are
    ``x y z nx ny nz`` (``x y z`` without normals); `properties` are not written there.

    Parameters
    ----------
    path : str or Path
        Target file; replaced atomically if it exists.
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float or None
        None writes no normal properties.
    properties : dict of str to (n,) array_like, optional
        Extra per-vertex properties. Integer and float dtypes up to 32 bits, float64, and bool
        (written as uchar) are kept; int64/uint64 are narrowed to int/uint when the values fit.
    binary : bool, optional
        binary_little_endian PLY (default) or ascii PLY.
    coord_dtype : {None, numpy.float32, numpy.float64}, optional
        Type of x, y, z in PLY. None keeps float32 for float32 points, float64 otherwise.

    Raises
    ------
    ValueError, TypeError
        Bad shapes, lengths, property names or dtypes (raised before any file is touched).
    OSError
        The file cannot be written; no partial file is left behind.
    """
    path = Path(os.fspath(path))
    points_in = np.asarray(points)
    if points_in.ndim != 2 or points_in.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points_in.shape}")
    if not (np.issubdtype(points_in.dtype, np.number) or points_in.dtype == bool):
        raise TypeError(f"points must be numeric, got dtype {points_in.dtype}")
    n = len(points_in)
    if coord_dtype is None:
        coord_dtype = np.float32 if points_in.dtype == np.float32 else np.float64
    coord_dtype = np.dtype(coord_dtype)
    if coord_dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"coord_dtype must be float32 or float64, got {coord_dtype}")
    columns = [(name, points_in[:, j].astype(coord_dtype)) for j, name in enumerate(_XYZ_NAMES)]
    reserved = set(_XYZ_NAMES) | set(_NORMAL_NAMES)
    for name, values in (properties or {}).items():
        if not isinstance(name, str) or not name or not name.isascii() or \
                any(c.isspace() for c in name) or not name.isprintable():
            raise ValueError(f"property name {name!r} must be non-empty printable ASCII "
                             "without whitespace")
        if name in reserved:
            continue
        columns.append((name, _property_column(name, values, n)))
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != (n, 3):
            raise ValueError(f"normals must have shape ({n}, 3), got {normals.shape}")
        with np.errstate(over="ignore"):
            columns += [(name, normals[:, j].astype(np.float32))
                        for j, name in enumerate(_NORMAL_NAMES)]

    if path.suffix.lower() == ".xyz":
        writer = _writer_xyz(columns, coord_dtype, normals is not None)
    elif binary:
        writer = _writer_binary(columns, n)
    else:
        writer = _writer_ascii(columns, n)
    _atomic_write(path, writer)


def _property_column(name, values, n):
    column = np.asarray(values)
    if column.shape != (n,):
        raise ValueError(f"property {name!r} must have shape ({n},), got {column.shape}")
    if column.dtype == bool:
        return column.astype(np.uint8)
    if column.dtype.kind in "iu" and column.dtype.itemsize > 4:
        target = np.dtype(np.int32 if column.dtype.kind == "i" else np.uint32)
        info = np.iinfo(target)
        if n and (column.min() < info.min or column.max() > info.max):
            raise ValueError(f"property {name!r} has values outside the {target} range")
        return column.astype(target)
    if column.dtype == np.float16:
        return column.astype(np.float32)
    code = column.dtype.newbyteorder("=").str[1:] if column.dtype.kind in "iuf" else None
    if code not in _PLY_NAMES:
        raise TypeError(f"property {name!r} has dtype {column.dtype}, which PLY cannot store")
    return column.astype(np.dtype(code))


def _ply_header(columns, n, fmt):
    lines = ["ply", f"format {fmt} 1.0", "comment written by dipole-rs", f"element vertex {n}"]
    lines += [f"property {_PLY_NAMES[c.dtype.str[1:]]} {name}" for name, c in columns]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def _writer_binary(columns, n):
    dtype = np.dtype([(name, "<" + c.dtype.str[1:]) for name, c in columns])

    def write(f):
        f.write(_ply_header(columns, n, "binary_little_endian"))
        for start in range(0, n, _CHUNK_ROWS):
            stop = min(start + _CHUNK_ROWS, n)
            rows = np.empty(stop - start, dtype=dtype)
            for name, c in columns:
                rows[name] = c[start:stop]
            f.write(rows.tobytes())
    return write


def _text_formats(columns):
    formats = []
    for _, c in columns:
        if c.dtype.kind in "iu":
            formats.append("%d")
        elif c.dtype == np.float64:
            formats.append("%.17g")
        else:
            formats.append("%.9g")
    return " ".join(formats)


def _write_text_rows(f, columns, n):
    template = _text_formats(columns)
    for start in range(0, n, _CHUNK_ROWS):
        stop = min(start + _CHUNK_ROWS, n)
        block = [c[start:stop].tolist() for _, c in columns]
        text = "".join(template % row + "\n" for row in zip(*block))
        f.write(text.encode("ascii"))


def _writer_ascii(columns, n):
    def write(f):
        f.write(_ply_header(columns, n, "ascii"))
        _write_text_rows(f, columns, n)
    return write


def _writer_xyz(columns, coord_dtype, with_normals):
    names = list(_XYZ_NAMES) + (list(_NORMAL_NAMES) if with_normals else [])
    kept = [(name, c) for name, c in columns if name in names]
    n = len(kept[0][1])

    def write(f):
        _write_text_rows(f, kept, n)
    return write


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

"""PLY (ascii, binary little- and big-endian): reading and writing.

Binary vertices are read with structured dtypes and `numpy.frombuffer`, ascii with vectorised
tokenisation, so clouds of millions of points load in seconds. Errors name the line, byte
offset or vertex index where they apply.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field

import numpy as np

from ._common import (NORMAL_NAMES, XYZ_NAMES, PointCloud, PointCloudFormatError, check_normals,
                      check_points, check_properties)
from ._text import _chunks, _line_token_counts, _parse_floats, _show, _token_float, \
    _write_text_rows, tunable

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
_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
              "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}
_STRUCT_CODES = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}
_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_MAX_HEADER_LINE = 1 << 16  # bytes; a longer header line means this is no PLY header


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


def read(f, path):
    """Read a PLY file open at its start; return a PointCloud."""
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
    for name in XYZ_NAMES:
        if name not in present:
            raise PointCloudFormatError(path, f"vertex element has no {name!r} property",
                                        line=vertex.line)
    before = elements[:vertex_index]
    if fmt == "ascii":
        columns = _read_ascii_vertices(f.read(), path, before, vertex, header_lines + 1)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        columns = _read_binary_vertices(f, path, before, vertex, order, data_offset)
    coord_dtype = np.result_type(*(np.dtype(_code(vertex, n)) for n in XYZ_NAMES))
    points = np.empty((vertex.count, 3), dtype=np.float64)
    for axis, name in enumerate(XYZ_NAMES):
        points[:, axis] = columns[name]
    properties = {p.name: columns[p.name] for p in vertex.properties if p.name not in XYZ_NAMES}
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


def columns(points, normals, properties, coord_dtype):
    """The (name, column) list a PLY or XYZ writer writes, validated before any file is touched.

    ``x y z`` (in `coord_dtype`), then `properties` in their order (any x, y, z, nx, ny, nz
    among them are dropped), then ``nx ny nz`` as float32.

    Parameters
    ----------
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float or None
    properties : dict of str to (n,) array_like or None
    coord_dtype : {None, numpy.float32, numpy.float64}
        None keeps float32 for float32 points, float64 otherwise.

    Returns
    -------
    list of (str, ndarray)
    """
    points_in = check_points(points)
    n = len(points_in)
    if coord_dtype is None:
        coord_dtype = np.float32 if points_in.dtype == np.float32 else np.float64
    coord_dtype = np.dtype(coord_dtype)
    if coord_dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"coord_dtype must be float32 or float64, got {coord_dtype}")
    result = [(name, points_in[:, j].astype(coord_dtype)) for j, name in enumerate(XYZ_NAMES)]
    reserved = set(XYZ_NAMES) | set(NORMAL_NAMES)
    for name, values in check_properties(properties, n).items():
        if name in reserved:
            continue
        result.append((name, _property_column(name, values, n)))
    normals = check_normals(normals, n)
    if normals is not None:
        with np.errstate(over="ignore"):
            result += [(name, normals[:, j].astype(np.float32))
                       for j, name in enumerate(NORMAL_NAMES)]
    return result


def writer(columns, binary=True):
    """A ``write(file)`` function that writes `columns` as binary little-endian or ascii PLY."""
    n = len(columns[0][1])
    return _writer_binary(columns, n) if binary else _writer_ascii(columns, n)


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
        chunk_rows = max(int(tunable("_CHUNK_ROWS")), 1)
        for start in range(0, n, chunk_rows):
            stop = min(start + chunk_rows, n)
            rows = np.empty(stop - start, dtype=dtype)
            for name, c in columns:
                rows[name] = c[start:stop]
            f.write(rows.tobytes())
    return write


def _writer_ascii(columns, n):
    def write(f):
        f.write(_ply_header(columns, n, "ascii"))
        _write_text_rows(f, columns, n)
    return write

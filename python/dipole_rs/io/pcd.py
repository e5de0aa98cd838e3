"""PCD (PCL's format): ascii, binary and binary_compressed, the ``pcd`` extra (pypcd4).

The header is parsed and checked here (so that a corrupt file gets one clear message); pypcd4
decodes binary and binary_compressed data (its LZF codec) and writes those encodings. ASCII is
tokenised with NumPy here: pypcd4's ascii path splits on single spaces only and prints floats
with ``%.10f``, which breaks PCL's packed ``rgb`` floats.

Organised frames (HEIGHT > 1) mark missing pixels with NaN coordinates. Reading keeps only the
points with finite x, y, z (so orientation never sees a NaN), in file order, and remembers the
full frame in ``meta["pcd"]``: writing back with ``like=`` restores the organised frame, the
dropped rows as they were with NaN normals.
"""

from __future__ import annotations

import io
import struct

import numpy as np

from ._common import PointCloud, PointCloudFormatError, first_line, fit_integer, require

NORMAL_NAMES = ("normal_x", "normal_y", "normal_z")
ENCODINGS = ("ascii", "binary", "binary_compressed")
_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4",
          ("U", 8): "u8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}
_CODES = {code: key for key, code in _TYPES.items()}
_KEYWORDS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
             "POINTS", "DATA")
_MAX_HEADER = 1 << 20  # bytes; no real PCD header comes close
_MAX_LZF_RATIO = 100  # LZF expands at most about 90x (a 3-byte back-reference of 264 bytes)
_PACKED_COLOUR = ("rgb", "rgba")  # float32 fields that hold packed 8-bit colour bits
DEFAULT_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def _pypcd4(what):
    return require("pypcd4", "pcd", what)


def looks_like_pcd(head):
    """Whether `head` (the file's first bytes) starts like a PCD header."""
    for line in head.split(b"\n"):
        line = line.strip()
        if line.startswith(b"# .PCD"):
            return True
        if not line or line.startswith(b"#"):
            continue
        return line.startswith((b"VERSION", b"FIELDS"))
    return False


def _int(path, key, text, line, minimum=0):
    if not (text.isascii() and text.isdigit()) or int(text) < minimum:
        raise PointCloudFormatError(path, f"{key} value {text!r} is not an integer >= {minimum}",
                                    line=line)
    return int(text)


def _parse_header(data, path):
    """Return (header dict, offset of the data) from the file's bytes."""
    header, pos, lineno = {}, 0, 0
    while True:
        end = data.find(b"\n", pos, pos + _MAX_HEADER)
        lineno += 1
        if end == -1:
            raise PointCloudFormatError(path, "header has no DATA line", line=lineno)
        raw = data[pos:end]
        pos = end + 1
        try:
            text = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise PointCloudFormatError(path, "header line is not ASCII text", line=lineno) \
                from None
        if not text or text.startswith("#"):
            continue
        tokens = text.split()
        key = tokens[0].upper()
        if key not in _KEYWORDS:
            raise PointCloudFormatError(path, f"unknown header keyword {tokens[0]!r}",
                                        line=lineno)
        if key in header:
            raise PointCloudFormatError(path, f"duplicate {key} line", line=lineno)
        header[key] = (tokens[1:], lineno)
        if key == "DATA":
            return header, pos


def _fields(header, path):
    """[(name, numpy code, count)] from FIELDS/SIZE/TYPE/COUNT, checked."""
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "DATA"):
        if key not in header:
            raise PointCloudFormatError(path, f"header has no {key} line")
    names, line = header["FIELDS"]
    sizes, size_line = header["SIZE"]
    types, type_line = header["TYPE"]
    counts, count_line = header.get("COUNT", (["1"] * len(names), header["FIELDS"][1]))
    if not names:
        raise PointCloudFormatError(path, "FIELDS line names no field", line=line)
    for key, values, at in (("SIZE", sizes, size_line), ("TYPE", types, type_line),
                            ("COUNT", counts, count_line)):
        if len(values) != len(names):
            raise PointCloudFormatError(path, f"{key} has {len(values)} entries for "
                                              f"{len(names)} fields", line=at)
    fields, seen = [], set()
    for name, size, kind, count in zip(names, sizes, types, counts):
        size = _int(path, "SIZE", size, size_line, 1)
        count = _int(path, "COUNT", count, count_line, 1)
        code = _TYPES.get((kind.upper(), size))
        if code is None:
            raise PointCloudFormatError(path, f"field {name!r} has unsupported TYPE {kind} "
                                              f"with SIZE {size}", line=type_line)
        if name == "_":  # padding, kept as bytes but never a property
            name = f"_{len(fields)}"
        elif not (name.isascii() and name.replace("_", "a").isalnum()) or name[0] == "_":
            raise PointCloudFormatError(path, f"field name {name!r} is not an identifier",
                                        line=line)
        elif name in seen:
            raise PointCloudFormatError(path, f"duplicate field {name!r}", line=line)
        seen.add(name)
        fields.append((name, code, count))
    for axis in ("x", "y", "z"):
        match = [f for f in fields if f[0] == axis]
        if not match:
            raise PointCloudFormatError(path, f"no {axis!r} field", line=line)
        if match[0][2] != 1 or match[0][1][0] != "f":
            raise PointCloudFormatError(path, f"field {axis!r} must be one float", line=line)
    return fields


def _dtype(fields):
    return np.dtype([(name, "<" + code) if count == 1 else (name, "<" + code, (count,))
                     for name, code, count in fields])


def _read_ascii(body, path, fields, n, first_line):
    widths = [count for _, _, count in fields]
    lines = [line for line in body.split(b"\n") if line.strip()]
    if len(lines) < n:
        raise PointCloudFormatError(path, f"file is truncated: {n} points declared but the "
                                          f"file ends after {len(lines)}", vertex=len(lines))
    if len(lines) > n:
        raise PointCloudFormatError(path, f"{len(lines)} data lines for {n} declared points")
    expected = sum(widths)
    counts = np.fromiter((len(line.split()) for line in lines), dtype=np.int64, count=n)
    wrong = np.flatnonzero(counts != expected)
    if wrong.size:
        i = int(wrong[0])
        raise PointCloudFormatError(path, f"expected {expected} values per point, found "
                                          f"{int(counts[i])}", line=first_line + i, vertex=i)
    tokens = np.array(b" ".join(lines).split()).reshape(n, expected) if n else \
        np.zeros((0, expected), dtype="S1")
    rows = np.zeros(n, dtype=_dtype(fields))
    column = 0
    for name, code, count in fields:
        for k in range(count):
            text = tokens[:, column]
            target = rows[name] if count == 1 else rows[name][:, k]
            # PCL writes packed colour as the integer of its bits.
            packed = name in _PACKED_COLOUR and code == "f4" and n and \
                all(t.isdigit() for t in text)
            parse = np.dtype(np.uint32 if packed else code)
            try:
                values = text.astype(parse)
            except (ValueError, OverflowError):
                for i, token in enumerate(text):
                    try:
                        np.array([token]).astype(parse)
                    except (ValueError, OverflowError):
                        raise PointCloudFormatError(
                            path, f"bad value {token.decode('ascii', 'replace')!r} for field "
                                  f"{name!r} ({code})", line=first_line + i, vertex=i) from None
                raise PointCloudFormatError(path, f"bad values for field {name!r}") from None
            target[...] = values.view(np.float32) if packed else values
            column += 1
    return rows


def _read_binary(body, path, fields, n, encoding, data_offset):
    pypcd4 = _pypcd4("reading PCD")
    dtype = _dtype(fields)
    needed = n * dtype.itemsize
    if encoding == "binary":
        if len(body) < needed:
            raise PointCloudFormatError(
                path, f"file is truncated: {n} points of {dtype.itemsize} bytes need {needed} "
                      f"bytes from byte {data_offset} but only {len(body)} remain",
                byte=data_offset, vertex=len(body) // dtype.itemsize)
    elif n:
        if len(body) < 8:
            raise PointCloudFormatError(path, "file is truncated: no compressed-data sizes",
                                        byte=data_offset)
        packed, unpacked = struct.unpack_from("<II", body, 0)
        if unpacked != needed:
            raise PointCloudFormatError(
                path, f"compressed data unpacks to {unpacked} bytes, but {n} points of "
                      f"{dtype.itemsize} bytes need {needed}", byte=data_offset + 4)
        if unpacked > _MAX_LZF_RATIO * packed + 1024:
            raise PointCloudFormatError(
                path, f"{packed} bytes of LZF data cannot unpack to {unpacked} bytes (corrupt "
                      "sizes?)", byte=data_offset)
        if len(body) - 8 < packed:
            raise PointCloudFormatError(
                path, f"file is truncated: {packed} bytes of compressed data declared but "
                      f"only {len(body) - 8} remain", byte=data_offset + 8)
    # pypcd4 gets names of its own (f0, f1 ...): its header regex and its name__0000 naming of
    # COUNT > 1 fields could otherwise mangle or collide with the file's names.
    meta = pypcd4.MetaData(
        fields=tuple(f"f{i}" for i in range(len(fields))),
        size=tuple(np.dtype(code).itemsize for _, code, _ in fields),
        type=tuple(_CODES[code][0] for _, code, _ in fields),
        count=tuple(count for _, _, count in fields),
        points=n, width=n, height=1, data=encoding)
    try:
        cloud = pypcd4.PointCloud.from_fileobj(io.BytesIO(
            meta.compose_header().encode("ascii") + body))
        flat = cloud.pc_data
    except Exception as error:  # lzf's "error in compressed data", size mismatches
        raise PointCloudFormatError(path, f"{encoding} data cannot be decoded: "
                                          f"{first_line(error)}", byte=data_offset) from error
    if len(flat) != n:
        raise PointCloudFormatError(path, f"{encoding} data holds {len(flat)} points, "
                                          f"{n} declared", byte=data_offset)
    # pypcd4 splits COUNT > 1 fields into name__0000...; gather them back into one field.
    rows = np.zeros(n, dtype=dtype)
    for (name, code, count), pypcd_name in zip(fields, meta.fields):
        if count == 1:
            rows[name] = flat[pypcd_name]
        else:
            for k in range(count):
                rows[name][:, k] = flat[f"{pypcd_name}__{k:04d}"]
    return rows


def read(path):
    """Read a PCD file (ascii, binary or binary_compressed).

    Parameters
    ----------
    path : Path

    Returns
    -------
    PointCloud
        ``points`` (n, 3) float64 of the points with finite x, y, z, in file order;
        ``properties`` every other field (a field with COUNT k > 1 as k properties
        ``name_0 ... name_{k-1}``; padding fields ``_`` dropped); ``viewpoint`` the VIEWPOINT
        translation when the header has one; ``meta["pcd"]`` the header and full frame.

    Raises
    ------
    PointCloudFormatError
        Malformed or truncated file.
    ImportError
        pypcd4 is missing (binary encodings): ``pip install "dipole-rs[pcd]"``.
    """
    data = path.read_bytes()
    header, data_offset = _parse_header(data, path)
    fields = _fields(header, path)
    width = _int(path, "WIDTH", (header["WIDTH"][0] or [""])[0], header["WIDTH"][1])
    height = 1
    if "HEIGHT" in header:
        height = _int(path, "HEIGHT", (header["HEIGHT"][0] or [""])[0], header["HEIGHT"][1])
    n = width * height
    if "POINTS" in header:
        points_count = _int(path, "POINTS", (header["POINTS"][0] or [""])[0],
                            header["POINTS"][1])
        if points_count != n:
            raise PointCloudFormatError(path, f"POINTS {points_count} is not WIDTH x HEIGHT "
                                              f"= {width} x {height}",
                                        line=header["POINTS"][1])
    viewpoint_pose = None
    if "VIEWPOINT" in header:
        values, at = header["VIEWPOINT"]
        try:
            viewpoint_pose = tuple(float(v) for v in values)
        except ValueError:
            viewpoint_pose = ()
        if len(viewpoint_pose) != 7 or not np.all(np.isfinite(viewpoint_pose)):
            raise PointCloudFormatError(path, "VIEWPOINT must be 7 finite numbers (tx ty tz "
                                              "qw qx qy qz)", line=at)
    encoding_words, data_line = header["DATA"]
    encoding = encoding_words[0].lower() if len(encoding_words) == 1 else None
    if encoding not in ENCODINGS:
        raise PointCloudFormatError(path, f"unknown DATA encoding {' '.join(encoding_words)!r} "
                                          f"(expected one of {', '.join(ENCODINGS)})",
                                    line=data_line)
    body = data[data_offset:]
    if encoding == "ascii":
        rows = _read_ascii(body, path, fields, n, data_line + 1)
    else:
        rows = _read_binary(body, path, fields, n, encoding, data_offset)

    xyz = np.column_stack([rows[a].astype(np.float64) for a in ("x", "y", "z")]) if n else \
        np.zeros((0, 3))
    valid = np.all(np.isfinite(xyz), axis=1)
    kept = None if valid.all() else np.flatnonzero(valid)
    points = xyz if kept is None else xyz[kept]
    properties = {}
    for name, code, count in fields:
        if name in ("x", "y", "z") or name.startswith("_"):
            continue
        column = rows[name] if kept is None else rows[name][kept]
        if count == 1:
            properties[name] = np.ascontiguousarray(column)
        else:
            for k in range(count):
                properties[f"{name}_{k}"] = np.ascontiguousarray(column[:, k])
    coord_dtype = np.result_type(*(np.dtype(code) for name, code, _ in fields
                                   if name in ("x", "y", "z")))
    meta = {"pcd": {"fields": fields, "width": width, "height": height, "rows": rows,
                    "kept": kept, "viewpoint": viewpoint_pose, "encoding": encoding}}
    viewpoint = None if viewpoint_pose is None else np.array(viewpoint_pose[:3], np.float64)
    return PointCloud(points, properties, f"pcd-{encoding}", coord_dtype, viewpoint=viewpoint,
                      meta=meta, normal_names=NORMAL_NAMES)


def select_meta(source, index):
    """``meta["pcd"]`` of `PointCloud.select` (`index` into the finite points read).

    An organised frame (HEIGHT > 1) keeps its size: the points left out become invalid pixels,
    NaN x, y, z (and normals), as PCL marks them. An unorganised cloud keeps the picked rows
    only (WIDTH their number), as does a frame whose coordinates are not floats (no NaN)."""
    rows, kept = source["rows"], source["kept"]
    in_frame = np.asarray(index) if kept is None else kept[index]
    floats = all(code[0] == "f" for name, code, _ in source["fields"] if name in ("x", "y", "z"))
    if source["height"] == 1 or not floats:
        return dict(source, rows=rows[in_frame], kept=None, width=len(in_frame), height=1)
    rows = rows.copy()
    left_out = np.ones(len(rows), dtype=bool)
    left_out[in_frame] = False
    for name, code, _ in source["fields"]:
        if name in ("x", "y", "z", *NORMAL_NAMES) and code[0] == "f":
            rows[name][left_out] = np.nan
    return dict(source, rows=rows, kept=in_frame)


def _fitted(name, values, dtype):
    """`values` for a field of `dtype`: an integer field gets integers in its range (floats
    rounded; ValueError otherwise, never a silent wrap), a float field anything numeric."""
    if np.dtype(dtype).kind in "iu":
        return fit_integer(name, values, dtype, f"PCD field {name!r}")
    return values


def _field_code(name, values):
    if values.dtype == bool:
        return "u1"
    if values.dtype == np.float16:
        return "f4"
    code = values.dtype.newbyteorder("=").str[1:] if values.dtype.kind in "iuf" else None
    if code not in _CODES:
        raise TypeError(f"property {name!r} has dtype {values.dtype}, which PCD cannot store")
    return code


def writer(points, normals, properties, like, encoding, coord_dtype):
    """A ``write(file)`` function for PCD.

    Parameters
    ----------
    points : (n, 3) ndarray of float
    normals : (n, 3) ndarray of float or None
        Written as float32 fields normal_x, normal_y, normal_z.
    properties : dict of str to (n,) ndarray
        A name that is a field of `like` sets it; any other becomes a new field (``curvature``
        among them when given).
    like : PointCloud or None
        A cloud read from PCD with as many points: its fields, VIEWPOINT and organised frame
        (WIDTH, HEIGHT, the NaN rows it dropped) are written back.
    encoding : {"ascii", "binary", "binary_compressed"} or None
        None: `like`'s encoding, else binary.
    coord_dtype : numpy.dtype or None
        Type of x, y, z for a new file (None: float32, as PCL's point types expect).
    """
    n = len(points)
    source = like.meta.get("pcd") if like is not None else None
    if source is not None and (len(source["rows"]) if source["kept"] is None
                               else len(source["kept"])) != n:
        source = None
    if encoding is None:
        encoding = source["encoding"] if source is not None else "binary"
    if encoding not in ENCODINGS:
        raise ValueError(f"PCD encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    if encoding != "ascii":
        _pypcd4("writing PCD")
    # New fields in PCL's PointNormal order: normals, curvature, then the rest.
    columns = {}
    if normals is not None:
        for axis, name in enumerate(NORMAL_NAMES):
            columns[name] = np.asarray(normals[:, axis], dtype=np.float32)
    if "curvature" in properties:
        columns["curvature"] = properties["curvature"]
    columns.update((k, v) for k, v in properties.items() if k not in NORMAL_NAMES or
                   normals is None)
    if source is not None:
        fields = list(source["fields"])
        base, kept = source["rows"], source["kept"]
        width, height, viewpoint = source["width"], source["height"], source["viewpoint"]
    else:
        code = np.dtype(coord_dtype or np.float32).str[1:]
        if code not in ("f4", "f8"):
            raise ValueError(f"coord_dtype must be float32 or float64, got {coord_dtype}")
        fields = [(axis, code, 1) for axis in ("x", "y", "z")]
        base, kept, width, height = None, None, n, 1
        viewpoint = DEFAULT_VIEWPOINT
        if like is not None and like.viewpoint is not None:
            viewpoint = tuple(float(v) for v in like.viewpoint) + DEFAULT_VIEWPOINT[3:]
    names = {name for name, _, _ in fields}
    # k-vector fields come back as name_0..name_{k-1}; they set the field, not new ones.
    split = {f"{name}_{k}": (name, k) for name, _, count in fields if count > 1
             for k in range(count)}
    for name, values in columns.items():
        if name in ("x", "y", "z") or name in names or name in split:
            continue
        fields.append((name, _field_code(name, values), 1))
        names.add(name)
    rows = np.zeros(width * height, dtype=_dtype(fields))
    if base is not None:
        for name in base.dtype.names:
            rows[name] = base[name]
        if kept is not None:  # the frame's dropped pixels: NaN for every new float field
            dropped = np.ones(len(rows), dtype=bool)
            dropped[kept] = False
            for name, code, _ in fields:
                if name not in base.dtype.names and code[0] == "f":
                    rows[name][dropped] = np.nan
    at = slice(None) if kept is None else kept
    for axis, name in enumerate(("x", "y", "z")):
        rows[name][at] = points[:, axis]
    for name, values in columns.items():
        if name in ("x", "y", "z"):
            continue
        if name in split:
            field_name, k = split[name]
            rows[field_name][at, k] = _fitted(name, values, rows.dtype[field_name].base)
        else:
            rows[name][at] = _fitted(name, values, rows.dtype[name].base)
    header = {"fields": fields, "width": width, "height": height, "viewpoint": viewpoint}

    def write(f):
        if encoding == "ascii":
            _write_ascii(f, rows, header)
        else:
            _write_binary(f, rows, header, encoding)
    return write


def _header_text(header, encoding):
    fields = header["fields"]
    lines = [
        "# .PCD v0.7 - Point Cloud Data file format (written by dipole-rs)",
        "VERSION 0.7",
        "FIELDS " + " ".join("_" if name.startswith("_") else name for name, _, _ in fields),
        "SIZE " + " ".join(str(np.dtype(code).itemsize) for _, code, _ in fields),
        "TYPE " + " ".join(_CODES[code][0] for _, code, _ in fields),
        "COUNT " + " ".join(str(count) for _, _, count in fields),
        f"WIDTH {header['width']}",
        f"HEIGHT {header['height']}",
        "VIEWPOINT " + " ".join(f"{v:.17g}" for v in header["viewpoint"]),
        f"POINTS {header['width'] * header['height']}",
        f"DATA {encoding}",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def _write_binary(f, rows, header, encoding):
    pypcd4 = _pypcd4("writing PCD")
    fields = header["fields"]
    flat_names, flat_columns = [], []
    for name, code, count in fields:
        for k in range(count):
            flat_names.append(f"{name}__{k:04d}" if count > 1 else name)
            flat_columns.append((rows[name] if count == 1 else rows[name][:, k]).astype("<" + code))
    flat = np.zeros(len(rows), dtype=[(name, c.dtype) for name, c in zip(flat_names, flat_columns)])
    for name, column in zip(flat_names, flat_columns):
        flat[name] = column
    meta = pypcd4.MetaData(
        fields=tuple(flat_names), size=tuple(c.dtype.itemsize for c in flat_columns),
        type=tuple(_CODES[c.dtype.str[1:]][0] for c in flat_columns),
        count=(1,) * len(flat_names), points=len(rows), width=header["width"],
        height=header["height"], viewpoint=tuple(header["viewpoint"]), data=encoding)
    # pypcd4 writes the data; the header is ours, so COUNT > 1 fields and padding stay as read.
    buffer = io.BytesIO()
    pypcd4.PointCloud(meta, flat).save(buffer, encoding=pypcd4.Encoding(encoding))
    written = buffer.getvalue()
    # pypcd4 rewrites the file as plain binary when LZF cannot shrink the data.
    for used in (encoding, "binary"):
        head = meta.compose_header(data=pypcd4.Encoding(used)).encode()
        if written.startswith(head):
            break
    else:
        raise RuntimeError("pypcd4 wrote an unexpected PCD header")
    f.write(_header_text(header, used))
    f.write(written[len(head):])


def _write_ascii(f, rows, header):
    f.write(_header_text(header, "ascii"))
    columns = []
    for name, code, count in header["fields"]:
        for k in range(count):
            values = rows[name] if count == 1 else rows[name][:, k]
            if name in _PACKED_COLOUR and code == "f4":
                columns.append(np.char.mod("%d", values.view(np.uint32)))
            elif code == "f8":
                columns.append(np.char.mod("%.17g", values))
            elif code == "f4":
                columns.append(np.char.mod("%.9g", values))
            else:
                columns.append(np.char.mod("%d", values))
    if len(rows):
        lines = columns[0]
        for column in columns[1:]:
            lines = np.char.add(np.char.add(lines, " "), column)
        f.write(("\n".join(lines.tolist()) + "\n").encode("ascii"))

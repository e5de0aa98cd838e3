"""Tests of dipole_rs.io: PLY/XYZ reading, malformed files, atomic writing."""

from __future__ import annotations

import os
import pickle
import struct
import tempfile
import time

import numpy as np
import pytest

from dipole_rs import io
from dipole_rs.io import PointCloud, PointCloudFormatError, read_point_cloud, write_point_cloud

STRUCT = {"char": "b", "uchar": "B", "short": "h", "ushort": "H", "int": "i", "uint": "I",
          "float": "f", "double": "d", "int8": "b", "uint8": "B", "int16": "h", "uint16": "H",
          "int32": "i", "uint32": "I", "float32": "f", "float64": "d"}
NUMPY = {"char": np.int8, "uchar": np.uint8, "short": np.int16, "ushort": np.uint16,
         "int": np.int32, "uint": np.uint32, "float": np.float32, "double": np.float64,
         "int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16,
         "int32": np.int32, "uint32": np.uint32, "float32": np.float32, "float64": np.float64}
FORMATS = ["ascii", "binary_little_endian", "binary_big_endian"]


def make_ply(fmt, elements, comments=(), newline=b"\n", trailer=b""):
    """PLY bytes. `elements`: [(name, props, rows)] with props entries ``(type, name)`` or
    ``("list", count_type, item_type, name)`` and rows tuples (lists for list properties)."""
    header = [b"ply", f"format {fmt} 1.0".encode()]
    header += [c.encode() for c in comments]
    for name, props, rows in elements:
        header.append(f"element {name} {len(rows)}".encode())
        for p in props:
            header.append(("property " + " ".join(p)).encode())
    header.append(b"end_header")
    body = []
    order = "<" if fmt == "binary_little_endian" else ">"
    for name, props, rows in elements:
        for row in rows:
            if fmt == "ascii":
                tokens = []
                for p, v in zip(props, row):
                    if p[0] == "list":
                        tokens += [str(len(v))] + [str(x) for x in v]
                    else:
                        tokens.append(repr(float(v)) if p[0] in ("float", "double") else str(v))
                body.append((" ".join(tokens)).encode() + newline)
            else:
                for p, v in zip(props, row):
                    if p[0] == "list":
                        body.append(struct.pack(order + STRUCT[p[1]], len(v)))
                        body.append(struct.pack(order + STRUCT[p[2]] * len(v), *v))
                    else:
                        body.append(struct.pack(order + STRUCT[p[0]], v))
    return newline.join(header) + newline + b"".join(body) + trailer


XYZ_FLOAT = [("float", "x"), ("float", "y"), ("float", "z")]
FACE = ("face", [("list", "uchar", "int", "vertex_indices")], [([0, 1, 2],), ([2, 1, 0],)])


def vertex_rows(n=4, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)).astype(np.float32).astype(np.float64)
    return pts, [tuple(p) for p in pts]


def write(tmp_path, data, name="cloud.ply"):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def raises_format(path, *fragments):
    with pytest.raises(PointCloudFormatError) as info:
        read_point_cloud(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, message
    assert "\n" not in message
    return info.value


# ------------------------------------------------------------------ round trips (writer)


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("coord_dtype", [np.float32, np.float64])
def test_round_trip_with_properties(tmp_path, binary, coord_dtype):
    rng = np.random.default_rng(1)
    n = 50
    points = rng.normal(size=(n, 3)).astype(coord_dtype)
    normals = rng.normal(size=(n, 3))
    props = {
        "red": rng.integers(0, 256, n).astype(np.uint8),
        "green": rng.integers(0, 256, n).astype(np.uint8),
        "blue": rng.integers(0, 256, n).astype(np.uint8),
        "label": rng.integers(-1000, 1000, n).astype(np.int32),
        "intensity": rng.random(n).astype(np.float32),
        "weight": rng.random(n),
    }
    path = tmp_path / "out.ply"
    write_point_cloud(path, points, normals, props, binary=binary)
    cloud = read_point_cloud(path)
    assert isinstance(cloud, PointCloud)
    assert cloud.format == ("ply-binary_little_endian" if binary else "ply-ascii")
    assert cloud.points.dtype == np.float64 and cloud.points.shape == (n, 3)
    assert np.array_equal(cloud.points, points.astype(np.float64))
    assert cloud.coord_dtype == np.dtype(coord_dtype)
    assert list(cloud.properties) == list(props) + ["nx", "ny", "nz"]
    for name, values in props.items():
        assert cloud.properties[name].dtype == values.dtype
        assert np.array_equal(cloud.properties[name], values)
    assert cloud.properties["nx"].dtype == np.float32
    assert np.array_equal(cloud.normals, normals.astype(np.float32).astype(np.float64))
    assert len(cloud) == n


def test_default_coord_dtype_follows_points(tmp_path):
    path = tmp_path / "a.ply"
    write_point_cloud(path, np.zeros((2, 3), np.float32), None)
    assert b"property float x" in path.read_bytes()
    write_point_cloud(path, np.zeros((2, 3)), None)
    assert b"property double x" in path.read_bytes()
    write_point_cloud(path, np.zeros((2, 3)), None, coord_dtype=np.float32)
    assert b"property float x" in path.read_bytes()
    cloud = read_point_cloud(path)
    assert cloud.normals is None and cloud.properties == {}


def test_writer_replaces_old_normals_and_orders_properties(tmp_path):
    n = 3
    props = {"nx": np.ones(n), "x": np.ones(n), "label": np.arange(n, dtype=np.int32),
             "ny": np.ones(n), "nz": np.ones(n)}
    normals = np.tile([0.0, 0.0, -1.0], (n, 1))
    path = tmp_path / "a.ply"
    write_point_cloud(path, np.zeros((n, 3)), normals, props)
    cloud = read_point_cloud(path)
    assert list(cloud.properties) == ["label", "nx", "ny", "nz"]
    assert np.array_equal(cloud.normals, normals)


def test_writer_narrows_and_converts_dtypes(tmp_path):
    n = 4
    path = tmp_path / "a.ply"
    write_point_cloud(path, np.zeros((n, 3)), None,
                      {"i64": np.arange(n, dtype=np.int64), "flag": np.array([1, 0, 1, 0], bool),
                       "half": np.ones(n, np.float16), "be": np.arange(n, dtype=">u2")})
    cloud = read_point_cloud(path)
    assert cloud.properties["i64"].dtype == np.int32
    assert cloud.properties["flag"].dtype == np.uint8
    assert cloud.properties["half"].dtype == np.float32
    assert cloud.properties["be"].dtype == np.uint16
    assert np.array_equal(cloud.properties["be"], np.arange(n))


@pytest.mark.parametrize("kwargs, error", [
    (dict(points=np.zeros((3, 2))), ValueError),
    (dict(normals=np.zeros((2, 3))), ValueError),
    (dict(properties={"a": np.zeros(2)}), ValueError),
    (dict(properties={"bad name": np.zeros(3)}), ValueError),
    (dict(properties={"": np.zeros(3)}), ValueError),
    (dict(properties={"c": np.zeros(3, complex)}), TypeError),
    (dict(properties={"s": np.array(["a", "b", "c"])}), TypeError),
    (dict(properties={"big": np.array([0, 1, 2**40])}), ValueError),
    (dict(coord_dtype=np.int32), ValueError),
])
def test_writer_rejects_bad_input_without_touching_disk(tmp_path, kwargs, error):
    args = dict(points=np.zeros((3, 3)), normals=np.zeros((3, 3)), properties=None)
    args.update(kwargs)
    coord = args.pop("coord_dtype", None)
    with pytest.raises(error):
        write_point_cloud(tmp_path / "a.ply", args["points"], args["normals"], args["properties"],
                          coord_dtype=coord)
    assert os.listdir(tmp_path) == []


def test_xyz_write_and_read(tmp_path):
    rng = np.random.default_rng(2)
    points, normals = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    path = tmp_path / "a.xyz"
    write_point_cloud(path, points, normals, {"label": np.arange(20)})
    assert len(path.read_text().splitlines()[0].split()) == 6
    cloud = read_point_cloud(path)
    assert cloud.format == "xyz"
    assert np.array_equal(cloud.points, points)
    assert np.array_equal(cloud.normals.astype(np.float32), normals.astype(np.float32))
    write_point_cloud(path, points, None)
    assert len(path.read_text().splitlines()[0].split()) == 3


def test_empty_clouds(tmp_path):
    for binary in (True, False):
        path = tmp_path / "e.ply"
        write_point_cloud(path, np.zeros((0, 3)), np.zeros((0, 3)), binary=binary)
        cloud = read_point_cloud(path)
        assert cloud.points.shape == (0, 3) and cloud.points.dtype == np.float64
        assert cloud.properties["nx"].shape == (0,)
    empty = write(tmp_path, b"# nothing here\n\n", "e.xyz")
    assert read_point_cloud(empty).points.shape == (0, 3)


# ------------------------------------------------------------------ PLY reading


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("coord", ["float", "double", "float32", "float64"])
def test_hand_made_ply_with_extra_properties(tmp_path, fmt, coord):
    pts, _ = vertex_rows(5)
    props = [(coord, "x"), (coord, "y"), (coord, "z"), ("uchar", "red"), ("uchar", "green"),
             ("uchar", "blue"), ("int", "label")]
    rows = [tuple(p) + (255, i * 10, 0, -i) for i, p in enumerate(pts)]
    path = write(tmp_path, make_ply(fmt, [("vertex", props, rows)]))
    cloud = read_point_cloud(path)
    assert cloud.format == f"ply-{fmt}"
    assert np.array_equal(cloud.points, pts)
    assert list(cloud.properties) == ["red", "green", "blue", "label"]
    assert cloud.properties["red"].dtype == np.uint8
    assert cloud.properties["label"].dtype == np.int32
    assert np.array_equal(cloud.properties["green"], np.arange(5) * 10)
    assert np.array_equal(cloud.properties["label"], -np.arange(5))
    assert cloud.coord_dtype == np.dtype(NUMPY[coord])
    for values in cloud.properties.values():
        assert values.dtype.isnative


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_scalar_type(tmp_path, fmt):
    names = list(STRUCT)
    props = [("short", "x"), ("int", "y"), ("uchar", "z")] + [(t, f"p_{t}") for t in names]
    values = {"char": -3, "uchar": 200, "short": -30000, "ushort": 60000, "int": -2**31,
              "uint": 2**32 - 1, "float": 1.5, "double": -2.25}
    values.update({"int8": -3, "uint8": 200, "int16": -30000, "uint16": 60000, "int32": 7,
                   "uint32": 4000000000, "float32": 0.5, "float64": 1e300})
    rows = [(1, -2, 3) + tuple(values[t] for t in names)] * 2
    cloud = read_point_cloud(write(tmp_path, make_ply(fmt, [("vertex", props, rows)])))
    assert np.array_equal(cloud.points, [[1, -2, 3]] * 2)
    for t in names:
        column = cloud.properties[f"p_{t}"]
        assert column.dtype == np.dtype(NUMPY[t]), t
        assert column[0] == values[t], t


@pytest.mark.parametrize("fmt", FORMATS)
def test_faces_after_vertices(tmp_path, fmt):
    pts, rows = vertex_rows(3)
    edge = ("edge", [("int", "vertex1"), ("int", "vertex2"), ("uchar", "red")], [(0, 1, 5)])
    data = make_ply(fmt, [("vertex", XYZ_FLOAT, rows), FACE, edge])
    cloud = read_point_cloud(write(tmp_path, data))
    assert np.array_equal(cloud.points, pts)
    assert cloud.properties == {}


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("faces", [
    [[0, 1, 2], [2, 1, 0], [1, 1, 1]],  # uniform (fast path in binary)
    [[0, 1, 2], [0, 1, 2, 3], [], [4]],  # mixed lengths (row by row)
])
def test_elements_before_vertices_are_skipped(tmp_path, fmt, faces):
    pts, rows = vertex_rows(4)
    material = ("material", [("float", "shine"), ("uchar", "id")], [(0.5, 1), (0.25, 2)])
    face = ("face", [("uchar", "flags"), ("list", "uchar", "int", "vertex_indices"),
                     ("list", "int", "float", "uv"), ("short", "tail")],
            [(1, f, [0.5] * len(f), -1) for f in faces])
    data = make_ply(fmt, [material, face, ("vertex", XYZ_FLOAT, rows), FACE])
    cloud = read_point_cloud(write(tmp_path, data))
    assert np.array_equal(cloud.points, pts)


@pytest.mark.parametrize("fmt", FORMATS)
def test_comments_obj_info_and_crlf(tmp_path, fmt):
    pts, rows = vertex_rows(3)
    data = make_ply(fmt, [("vertex", XYZ_FLOAT, rows), FACE],
                    comments=["comment made by hand", "obj_info scanner 3", "comment end_header"],
                    newline=b"\r\n")
    assert b"\r\n" in data
    cloud = read_point_cloud(write(tmp_path, data))
    assert np.array_equal(cloud.points, pts)


def test_ascii_blank_lines_extra_whitespace_and_trailing_data(tmp_path):
    data = (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            b"property float z\nproperty uchar red\nend_header\n"
            b"\n  1 2 3   4\n\n\t5 6 7 8 \n9 10 11 12\nthis is trailing junk\n")
    cloud = read_point_cloud(write(tmp_path, data))
    assert np.array_equal(cloud.points, [[1, 2, 3], [5, 6, 7], [9, 10, 11]])
    assert np.array_equal(cloud.properties["red"], [4, 8, 12])


def test_binary_trailing_data_is_ignored(tmp_path):
    pts, rows = vertex_rows(3)
    data = make_ply("binary_little_endian", [("vertex", XYZ_FLOAT, rows)], trailer=b"\x00junk")
    assert np.array_equal(read_point_cloud(write(tmp_path, data)).points, pts)


def test_content_decides_the_format(tmp_path):
    pts, rows = vertex_rows(3)
    data = make_ply("binary_big_endian", [("vertex", XYZ_FLOAT, rows)])
    for name in ("cloud.xyz", "cloud.bin", "noext"):
        cloud = read_point_cloud(write(tmp_path, data, name))
        assert cloud.format == "ply-binary_big_endian"
    text = write(tmp_path, b"1 2 3\n", "cloud.txt")
    assert read_point_cloud(text).format == "xyz"


def test_ascii_chunk_boundaries(tmp_path, monkeypatch):
    monkeypatch.setattr(io, "_CHUNK_BYTES", 16)
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(40, 3))
    path = tmp_path / "a.ply"
    write_point_cloud(path, pts, None, {"label": np.arange(40, dtype=np.int32)}, binary=False)
    cloud = read_point_cloud(path)
    assert np.array_equal(cloud.points, pts)
    lines = path.read_bytes().split(b"\n")
    lines[30] = lines[30].replace(b" ", b" oops ", 1)
    path.write_bytes(b"\n".join(lines))
    error = raises_format(path)
    assert error.line == 31


def test_large_binary_read_is_vectorised(tmp_path):
    n = 1_000_000
    points = np.random.default_rng(4).normal(size=(n, 3)).astype(np.float32)
    path = tmp_path / "big.ply"
    write_point_cloud(path, points, points, {"red": np.zeros(n, np.uint8)})
    start = time.perf_counter()
    cloud = read_point_cloud(path)
    assert time.perf_counter() - start < 5
    assert np.array_equal(cloud.points, points)


# ------------------------------------------------------------------ malformed PLY

HEAD = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n" \
       b"property float z\nend_header\n"


@pytest.mark.parametrize("data, fragments", [
    (b"", ["magic"]),
    (b"plx\nformat ascii 1.0\n", ["magic"]),
    (b"plyfoo\nformat ascii 1.0\nend_header\n", ["'ply'"]),
    (b"hello world\n", ["magic"]),
    (b"ply\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
     b"end_header\n1 2 3\n", ["no format line"]),
    (b"ply\nformat binary_middle_endian 1.0\nelement vertex 0\nend_header\n",
     ["unknown PLY format 'binary_middle_endian'"]),
    (b"ply\nformat ascii\nend_header\n", ["malformed format line"]),
    (b"ply\nformat ascii 1.0\nformat ascii 1.0\nend_header\n", ["duplicate format"]),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n",
     ["unknown property type 'float128'"]),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar quad x\nend_header\n",
     ["unknown property type 'quad'"]),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list float int x\nend_header\n",
     ["not an integer type"]),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     b"end_header\n1 2\n", ["no 'z' property"]),
    (b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\n"
     b"end_header\n", ["no vertex element"]),
    (b"ply\nformat ascii 1.0\nend_header\n", ["no vertex element"]),
    (b"ply\nformat ascii 1.0\nelement vertex -2\nend_header\n", ["negative element count"]),
    (b"ply\nformat ascii 1.0\nelement vertex 2.5\nend_header\n", ["'2.5'", "integer"]),
    (b"ply\nformat ascii 1.0\nelement vertex many\nend_header\n", ["'many'"]),
    (b"ply\nformat ascii 1.0\nelement vertex\nend_header\n", ["malformed element line"]),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nelement vertex 1\nend_header\n",
     ["duplicate vertex element"]),
    (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", ["before any element"]),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x\n"
     b"end_header\n", ["duplicate property 'x'"]),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float\nend_header\n",
     ["malformed property line"]),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
     b"property float z\nproperty list uchar float w\nend_header\n1 2 3 1 4\n",
     ["list property 'w' on the vertex element"]),
    (b"ply\nformat ascii 1.0\nbanana split\nend_header\n", ["unknown header keyword 'banana'"]),
    (HEAD.replace(b"end_header\n", b""), ["no end_header"]),
    (HEAD.replace(b"end_header\n", b"end_header extra\n"), ["malformed end_header"]),
    (HEAD + b"1 2 3\n", ["truncated", "2 vertices declared", "ends after 1"]),
    (HEAD, ["truncated"]),
    (HEAD + b"1 2 3\n4 5\n", ["expected 3 values", "found 2"]),
    (HEAD + b"1 2 3\n4 5 6 7\n", ["expected 3 values", "found 4"]),
    (HEAD + b"1 2 3\n4 abc 6\n", ["bad number 'abc'", "'y'"]),
    (HEAD + b"1 2 3\n4 0x10 6\n", ["bad number '0x10'"]),
    (HEAD + b"1 2 3\n4 1_0 6\n", ["bad number '1_0'"]),
    (HEAD + b"1 2 3\n4 \xff\xfe 6\n", ["bad number"]),
    (HEAD.replace(b"property float z", b"property uchar z") + b"1 2 3\n4 5 256\n",
     ["not a valid uchar"]),
    (HEAD.replace(b"property float z", b"property int z") + b"1 2 3\n4 5 1.5\n",
     ["not a valid int"]),
    (HEAD.replace(b"element vertex 2", b"element junk 1\nelement vertex 2") + b"\n",
     ["element 'junk'", "truncated"]),
])
def test_malformed_ply(tmp_path, data, fragments):
    raises_format(write(tmp_path, data), *fragments)


def test_malformed_ascii_reports_line_and_vertex(tmp_path):
    error = raises_format(write(tmp_path, HEAD + b"1 2 3\n4 nope 6\n"), "line 9", "vertex 1")
    assert (error.line, error.vertex) == (9, 1)
    # Too few vertices declared data-wise: the face line is read where vertex 2 should be.
    data = HEAD.replace(b"vertex 2", b"vertex 3").replace(
        b"end_header", b"element face 1\nproperty list uchar int vertex_indices\nend_header")
    error = raises_format(write(tmp_path, data + b"1 2 3\n4 5 6\n3 0 1 2\n"), "found 4")
    assert error.vertex == 2


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian"])
def test_truncated_binary(tmp_path, fmt):
    pts, rows = vertex_rows(10)
    data = make_ply(fmt, [("vertex", XYZ_FLOAT, rows)])
    for cut in (1, 12, 13, 100):
        error = raises_format(write(tmp_path, data[:-cut]), "truncated", "vertex data")
        assert error.byte is not None and error.vertex is not None
    # Too many vertices declared.
    error = raises_format(write(tmp_path, data.replace(b"vertex 10", b"vertex 11")), "truncated")
    assert error.vertex == 10
    huge = data.replace(b"vertex 10", b"vertex 99999999999999999999")
    raises_format(write(tmp_path, huge), "truncated")


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian"])
def test_truncated_or_bad_elements_before_vertex(tmp_path, fmt):
    _, rows = vertex_rows(2)
    face = ("face", [("list", "char", "int", "vertex_indices")], [([0, 1, 2],), ([0, 1],)])
    data = make_ply(fmt, [face, ("vertex", XYZ_FLOAT, rows)])
    start = data.index(b"end_header\n") + len(b"end_header\n")
    raises_format(write(tmp_path, data[:start + 10]), "truncated", "element 'face'")
    bad = bytearray(data)
    bad[start + 13] = 0xFF  # second face's count: -1 as a char
    raises_format(write(tmp_path, bytes(bad)), "negative list length")
    fixed = ("material", [("double", "a")], [(1.0,), (2.0,)])
    data = make_ply(fmt, [fixed, ("vertex", XYZ_FLOAT, rows)])
    start = data.index(b"end_header\n") + len(b"end_header\n")
    raises_format(write(tmp_path, data[:start + 9]), "truncated", "element 'material'")


def test_header_too_long_without_newline(tmp_path):
    raises_format(write(tmp_path, b"ply\n" + b"x" * (1 << 17)), "header line longer")


def test_error_pickles_and_is_value_error(tmp_path):
    error = raises_format(write(tmp_path, HEAD + b"1 2 3\n"))
    assert isinstance(error, ValueError)
    again = pickle.loads(pickle.dumps(error))
    assert str(again) == str(error) and again.vertex == error.vertex


def test_missing_file_is_os_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_point_cloud(tmp_path / "missing.ply")


# ------------------------------------------------------------------ XYZ reading


def test_xyz_blank_lines_comments_crlf(tmp_path):
    data = b"# header comment\r\n\r\n1 2 3\r\n  # indented comment\n4 5 6 # trailing\n\n7\t8\t9"
    cloud = read_point_cloud(write(tmp_path, data, "a.xyz"))
    assert cloud.format == "xyz"
    assert np.array_equal(cloud.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert cloud.properties == {}


def test_xyz_cr_line_endings(tmp_path):
    cloud = read_point_cloud(write(tmp_path, b"1 2 3\r4 5 6\r", "a.xyz"))
    assert np.array_equal(cloud.points, [[1, 2, 3], [4, 5, 6]])


def test_xyz_commas(tmp_path):
    cloud = read_point_cloud(write(tmp_path, b"1,2,3\n4, 5, 6\n7 ,8,9,\n", "a.csv"))
    assert np.array_equal(cloud.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])


def test_xyz_six_columns_are_normals(tmp_path):
    cloud = read_point_cloud(write(tmp_path, b"1 2 3 0 0 1\n4 5 6 1 0 0\n", "a.xyz"))
    assert list(cloud.properties) == ["nx", "ny", "nz"]
    assert np.array_equal(cloud.normals, [[0, 0, 1], [1, 0, 0]])
    assert cloud.properties["nx"].dtype == np.float64


@pytest.mark.parametrize("data, expected", [
    (b"1 2 3 9\n4 5 6 9.5\n", {"column_3": [9, 9.5]}),  # four columns
    (b"1 2 3 0.6 0 0.8 9\n4 5 6 1 0 0 7\n",  # seven columns
     {"column_3": [0.6, 1], "column_4": [0, 0], "column_5": [0.8, 0], "column_6": [9, 7]}),
    (b"1 2 3 -20 10 20 30\n4 5 6 5 200 0 255\n",  # x y z intensity r g b
     {"column_3": [-20, 5], "red": [10, 200], "green": [20, 0], "blue": [30, 255]}),
    (b"1 2 3 0 0 1\n4 5 6 1\n", {}),  # mixed widths: x y z only
    (b"1 2 3 red green blue\n4 5 6 a b c\n", {}),  # non-numeric extras
])
def test_xyz_other_extra_columns_are_kept_by_position(tmp_path, data, expected):
    cloud = read_point_cloud(write(tmp_path, data, "a.xyz"))
    assert np.array_equal(cloud.points, [[1, 2, 3], [4, 5, 6]])
    assert list(cloud.properties) == list(expected)
    for name, values in expected.items():
        np.testing.assert_array_equal(cloud.properties[name], values)
    if "red" in expected:
        assert cloud.properties["red"].dtype == np.uint8


@pytest.mark.parametrize("data", [
    # CloudCompare's ASCII export with -ADD_HEADER (space or comma separator), and -ADD_PTS_COUNT
    b"//X Y Z R G B intensity Nx Ny Nz\n1 2 3 29 43 135 0.5 0 0 1\n4 5 6 0 255 7 0.25 1 0 0\n",
    b"//X,Y,Z,R,G,B,intensity,Nx,Ny,Nz\n1,2,3,29,43,135,0.5,0,0,1\n4,5,6,0,255,7,0.25,1,0,0\n",
    b"//X Y Z R G B intensity Nx Ny Nz\n2\n1 2 3 29 43 135 0.5 0 0 1\n4 5 6 0 255 7 0.25 1 0 0\n",
])
def test_xyz_cloudcompare_header_names_the_columns(tmp_path, data):
    cloud = read_point_cloud(write(tmp_path, data, "cc.asc"))
    assert cloud.format == "xyz" and np.array_equal(cloud.points, [[1, 2, 3], [4, 5, 6]])
    assert sorted(cloud.properties) == ["blue", "green", "intensity", "nx", "ny", "nz", "red"]
    np.testing.assert_array_equal(cloud.normals, [[0, 0, 1], [1, 0, 0]])
    assert cloud.properties["red"].dtype == np.uint8 and cloud.properties["green"].tolist() == [43, 255]
    np.testing.assert_array_equal(cloud.properties["intensity"], [0.5, 0.25])


@pytest.mark.parametrize("name", ["mesh.obj", "mesh.OFF", "mesh.stl"])
def test_mesh_files_are_refused_by_name(tmp_path, name):
    path = write(tmp_path, b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", name)
    raises_format(path, f"{name.split('.')[1].upper()} is a mesh format, which dipole-rs does not read as a cloud")
    # A point-cloud file under such a name is read by its content.
    ply_named_obj = tmp_path / "cloud.obj"
    write_point_cloud(ply_named_obj.with_suffix(".ply"), np.eye(3), None)
    ply_named_obj.write_bytes(ply_named_obj.with_suffix(".ply").read_bytes())
    assert len(read_point_cloud(ply_named_obj)) == 3


@pytest.mark.parametrize("name", ["header_space.asc", "header_comma.asc", "header_count.asc"])
def test_cloudcompare_ascii_exports_read_as_their_source(name):
    from pathlib import Path

    folder = Path(__file__).parent / "data" / "cloudcompare"
    source, cloud = read_point_cloud(folder / "source.ply"), read_point_cloud(folder / name)
    np.testing.assert_allclose(cloud.points, source.points, atol=1e-6)  # 12 decimals of float32 values
    np.testing.assert_allclose(cloud.normals, source.normals, atol=2e-3)  # CloudCompare quantises normals
    for colour in ("red", "green", "blue"):
        np.testing.assert_array_equal(cloud.properties[colour], source.properties[colour])
    np.testing.assert_allclose(cloud.properties["intensity"], source.properties["intensity"], atol=1e-6)


def test_xyz_cloudcompare_header_that_does_not_fit_is_skipped(tmp_path):
    # A scalar field named with a space ("Scalar field") splits into two names: by position then.
    data = b"//X Y Z Scalar field Nx Ny Nz\n1 2 3 7 0 0 1\n4 5 6 8 1 0 0\n"
    cloud = read_point_cloud(write(tmp_path, data, "cc.asc"))
    assert np.array_equal(cloud.points, [[1, 2, 3], [4, 5, 6]]) and "column_3" in cloud.properties
    only = read_point_cloud(write(tmp_path, b"//X Y Z\n1 2 3\n4 5 6\n", "plain.txt"))
    assert np.array_equal(only.points, [[1, 2, 3], [4, 5, 6]]) and only.properties == {}
    error = raises_format(write(tmp_path, b"//X Y Z\n5\n1 2 3\n4 5 6\n", "count.xyz"),
                          "the count line says 5 points but 2 follow", "line 2")
    assert error.line == 2


@pytest.mark.parametrize("data, line, fragment", [
    (b"1 2 3\n\n4 x 6\n", 3, "bad number 'x' in column 2"),
    (b"# c\n1 2 3\n1 2\n", 3, "at least 3 columns"),
    (b"1 2 3\n4 5 6\n7\n", 3, "found 1"),
    (b"1 2 3\n4 5 0x6\n", 2, "'0x6'"),
    (b"1 2 3\n4 5 nan6\n", 2, "'nan6'"),
    (b"\x00\x01\x02 \x03\x04\n", 1, "at least 3 columns"),
    (b"1\xff 2 3\n", 1, "bad number"),
])
def test_xyz_errors_name_the_line(tmp_path, data, line, fragment):
    error = raises_format(write(tmp_path, data, "a.xyz"), fragment, f"line {line}")
    assert error.line == line


def test_xyz_special_values(tmp_path):
    cloud = read_point_cloud(write(tmp_path, b"nan inf -inf\n1e3 -2.5E-1 +.5\n", "a.xyz"))
    assert np.isnan(cloud.points[0, 0]) and np.isinf(cloud.points[0, 1:]).all()
    assert np.array_equal(cloud.points[1], [1000, -0.25, 0.5])


def test_xyz_chunk_boundaries(tmp_path, monkeypatch):
    monkeypatch.setattr(io, "_CHUNK_BYTES", 10)
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(30, 3))
    lines = ["# comment"] + [" ".join(repr(float(v)) for v in p) + " 0 0 1" for p in pts]
    lines.insert(10, "")
    path = write(tmp_path, ("\n".join(lines) + "\n").encode(), "a.xyz")
    cloud = read_point_cloud(path)
    assert np.array_equal(cloud.points, pts)
    assert np.array_equal(cloud.normals, np.tile([0, 0, 1.0], (30, 1)))
    lines[25] = lines[25].replace(" ", " ? ", 1)
    path.write_text("\n".join(lines))
    assert raises_format(path, "'?'").line == 26


# ------------------------------------------------------------------ atomic writes


class FailingFile:
    """Wraps a real temporary file; the `fail_at`-th write raises `error`."""

    def __init__(self, real, fail_at, error):
        self._real, self._fail_at, self._error, self.writes = real, fail_at, error, 0

    def write(self, data):
        self.writes += 1
        if self.writes >= self._fail_at:
            self._real.write(bytes(data)[: len(data) // 2])
            raise self._error
        return self._real.write(data)

    def __getattr__(self, name):
        return getattr(self._real, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._real.close()
        return False


@pytest.mark.parametrize("error", [OSError(28, "No space left on device"), KeyboardInterrupt()])
@pytest.mark.parametrize("suffix, binary", [(".ply", True), (".ply", False), (".xyz", True)])
def test_failed_write_leaves_nothing_behind(tmp_path, monkeypatch, error, suffix, binary):
    target = tmp_path / f"out{suffix}"
    target.write_bytes(b"previous content")
    real = tempfile.NamedTemporaryFile
    monkeypatch.setattr(io, "_CHUNK_ROWS", 3)
    monkeypatch.setattr(tempfile, "NamedTemporaryFile",
                        lambda *a, **k: FailingFile(real(*a, **k), 3, error))
    points = np.random.default_rng(6).normal(size=(20, 3))
    with pytest.raises(type(error)):
        write_point_cloud(target, points, points, binary=binary)
    assert os.listdir(tmp_path) == [target.name]
    assert target.read_bytes() == b"previous content"


def test_failed_rename_leaves_nothing_behind(tmp_path, monkeypatch):
    def broken_replace(src, dst):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(io.os, "replace", broken_replace)
    with pytest.raises(PermissionError):
        write_point_cloud(tmp_path / "out.ply", np.zeros((3, 3)), None)
    assert os.listdir(tmp_path) == []


def test_write_into_missing_directory(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_point_cloud(tmp_path / "nope" / "out.ply", np.zeros((3, 3)), None)
    assert os.listdir(tmp_path) == []


def test_write_replaces_existing_file_with_normal_permissions(tmp_path):
    target = tmp_path / "out.ply"
    write_point_cloud(target, np.zeros((3, 3)), None)
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask
    target.chmod(0o640)
    write_point_cloud(target, np.ones((4, 3)), None)
    assert target.stat().st_mode & 0o777 == 0o640
    assert len(read_point_cloud(target)) == 4
    assert os.listdir(tmp_path) == ["out.ply"]

"""Tests of dipole_rs.io beyond PLY/XYZ: LAS/LAZ, PCD, E57, NPY/NPZ, sniffing, context."""

from __future__ import annotations

import os
import struct
import sys
from io import BytesIO
from pathlib import Path

import laspy
import lzf
import numpy as np
import pye57
import pytest

from dipole_rs import io
from dipole_rs.io import PointCloudFormatError, detect_format, read_point_cloud, write_point_cloud

REAL = Path(__file__).resolve().parents[1] / "data" / "real"


# ------------------------------------------------------------------------------ LAS / LAZ


def make_las(path, n=200, seed=0, compress=False):
    """A LAS 1.2 point format 3 file with colour, GPS time, a VLR and an extra dimension."""
    rng = np.random.default_rng(seed)
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets = [636000.0, 849000.0, 400.0]
    header.scales = [0.01, 0.01, 0.001]
    header.vlrs.append(laspy.VLR(user_id="dipole-test", record_id=42, description="kept",
                                 record_data=b"payload bytes"))
    header.add_extra_dim(laspy.ExtraBytesParams(name="reflectance", type=np.float64))
    las = laspy.LasData(header)
    las.x = 636000 + rng.uniform(0, 100, n)
    las.y = 849000 + rng.uniform(0, 100, n)
    las.z = 400 + rng.uniform(0, 10, n)
    las.intensity = rng.integers(0, 65535, n)
    las.classification = rng.integers(1, 3, n)
    las.return_number = rng.integers(1, 4, n)
    las.number_of_returns = np.full(n, 3)
    las.scan_angle_rank = rng.integers(-20, 20, n)
    las.gps_time = np.sort(rng.uniform(0, 1000, n))
    las.red, las.green, las.blue = (rng.integers(0, 65535, n) for _ in range(3))
    las.reflectance = rng.normal(size=n)
    las.write(path, do_compress=compress)
    return laspy.read(path)


@pytest.mark.parametrize("compress", [False, True])
def test_las_read_keeps_every_dimension_at_full_precision(tmp_path, compress):
    path = tmp_path / ("tile.laz" if compress else "tile.las")
    original = make_las(path, compress=compress)
    cloud = read_point_cloud(path)
    assert cloud.format == ("laz" if compress else "las")
    assert cloud.points.dtype == np.float64
    # scaled integers -> float64 exactly as laspy computes them
    np.testing.assert_array_equal(cloud.points, np.column_stack([original.x, original.y,
                                                                 original.z]))
    names = [d for d in original.point_format.dimension_names if d not in ("X", "Y", "Z")]
    assert list(cloud.properties) == names
    for name in names:
        np.testing.assert_array_equal(cloud.properties[name], np.asarray(original[name]))
    np.testing.assert_array_equal(cloud.up, [0, 0, 1])
    assert cloud.viewpoint is None and cloud.viewpoints is None
    assert cloud.normals is None
    assert cloud.normal_names == ("NormalX", "NormalY", "NormalZ")


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_round_trip_keeps_header_dimensions_and_adds_normals(tmp_path, suffix):
    source = tmp_path / ("in" + suffix)
    original = make_las(source, compress=suffix == ".laz")
    cloud = read_point_cloud(source)
    n = len(cloud)
    rng = np.random.default_rng(1)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    confidence = rng.random(n).astype(np.float32)
    target = tmp_path / ("out" + suffix)
    write_point_cloud(target, cloud.points, normals,
                      {**cloud.properties, "orientation_confidence": confidence}, like=cloud)
    back = laspy.read(target)
    assert back.header.point_count == n
    assert back.header.are_points_compressed == (suffix == ".laz")
    assert back.header.version == original.header.version
    assert back.header.point_format.id == original.header.point_format.id
    np.testing.assert_array_equal(back.header.scales, original.header.scales)
    np.testing.assert_array_equal(back.header.offsets, original.header.offsets)
    for name in original.point_format.dimension_names:  # X, Y, Z (the integers) included
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(original[name]))
    assert any(v.user_id == "dipole-test" and v.record_id == 42 and v.record_data ==
               b"payload bytes" for v in back.header.vlrs)
    for axis, name in enumerate(("NormalX", "NormalY", "NormalZ")):
        assert back[name].dtype == np.float32
        np.testing.assert_array_equal(back[name], normals[:, axis].astype(np.float32))
    np.testing.assert_array_equal(back["orientation_confidence"], confidence)
    # ... and our reader sees the normals under the PDAL names
    again = read_point_cloud(target)
    np.testing.assert_allclose(again.normals, normals, atol=1e-7)


def test_las_rewrite_replaces_existing_normals(tmp_path):
    source = tmp_path / "in.las"
    make_las(source, n=50)
    cloud = read_point_cloud(source)
    first = tmp_path / "first.las"
    write_point_cloud(first, cloud.points, np.tile([0.0, 0.0, 1.0], (50, 1)), cloud.properties,
                      like=cloud)
    again = read_point_cloud(first)
    write_point_cloud(tmp_path / "second.las", again.points, np.tile([1.0, 0.0, 0.0], (50, 1)),
                      {k: v for k, v in again.properties.items() if k not in again.normal_names},
                      like=again)
    back = laspy.read(tmp_path / "second.las")
    assert list(back.point_format.extra_dimension_names).count("NormalX") == 1
    np.testing.assert_array_equal(back.NormalX, np.ones(50, np.float32))


def test_las_array_extra_dimension_round_trip(tmp_path):
    header = laspy.LasHeader(point_format=1, version="1.4")
    header.add_extra_dim(laspy.ExtraBytesParams(name="triple", type="3f8"))
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(5.0), np.arange(5.0), np.arange(5.0)
    las.triple = np.arange(15.0).reshape(5, 3)
    las.write(tmp_path / "in.las")
    cloud = read_point_cloud(tmp_path / "in.las")
    np.testing.assert_array_equal(cloud.properties["triple_2"], [2, 5, 8, 11, 14])
    write_point_cloud(tmp_path / "out.las", cloud.points, np.ones((5, 3)), cloud.properties,
                      like=cloud)
    back = laspy.read(tmp_path / "out.las")
    np.testing.assert_array_equal(back.triple, np.arange(15.0).reshape(5, 3))
    assert "triple_0" not in back.point_format.dimension_names


def test_las_written_from_a_cloud_of_another_format(tmp_path):
    rng = np.random.default_rng(2)
    points = rng.uniform(-50, 50, (100, 3)) + [1e5, 2e5, 30]
    normals = np.tile([0.0, 0.0, 1.0], (100, 1))
    props = {"label": rng.integers(0, 9, 100).astype(np.int32),
             "red": np.full(100, 7, np.uint16), "green": np.full(100, 8, np.uint16),
             "blue": np.full(100, 9, np.uint16)}
    write_point_cloud(tmp_path / "new.las", points, normals, props)
    back = laspy.read(tmp_path / "new.las")
    assert back.header.point_count == 100 and back.header.point_format.id == 7
    scale = np.asarray(back.header.scales)
    assert np.all(scale <= 1e-6)  # the finest decimal scale that still spans the cloud
    np.testing.assert_allclose(np.column_stack([back.x, back.y, back.z]), points,
                               atol=scale.max())
    np.testing.assert_array_equal(back.label, props["label"])
    np.testing.assert_array_equal(back.red, props["red"])
    np.testing.assert_array_equal(back.NormalZ, np.ones(100, np.float32))


def test_las_write_rejects_bad_values_before_touching_the_file(tmp_path):
    target = tmp_path / "out.las"
    with pytest.raises(ValueError, match="non-finite"):
        write_point_cloud(target, np.full((3, 3), np.nan), None)
    with pytest.raises(TypeError, match="cannot store"):
        write_point_cloud(target, np.zeros((3, 3)), None, {"name": np.array(["a", "b", "c"])})
    with pytest.raises(ValueError, match="32 bytes"):
        write_point_cloud(target, np.zeros((3, 3)), None, {"n" * 40: np.zeros(3)})
    assert os.listdir(tmp_path) == []


def test_las_named_xyz_is_read_as_las(tmp_path):
    """The bug behind issue 9: a LAS file was parsed as XYZ text ("line 5: expected ...")."""
    path = tmp_path / "tile.xyz"
    make_las(path, n=30)
    assert detect_format(path) == "las"
    cloud = read_point_cloud(path)
    assert cloud.format == "las" and len(cloud) == 30


@pytest.mark.parametrize("suffix,name", [(".las", "LAS"), (".laz", "LAZ"), (".pcd", "PCD"),
                                         (".e57", "E57"), (".npy", "NPY"), (".npz", "NPZ")])
def test_binary_extension_without_signature_is_a_clear_error(tmp_path, suffix, name):
    path = tmp_path / ("cloud" + suffix)
    path.write_bytes(b"0 0 0\n1 1 1\n2 2 2\n")
    with pytest.raises(PointCloudFormatError, match=f"not an? {name} file") as info:
        read_point_cloud(path)
    assert str(path) in str(info.value)


def test_las_truncated_and_corrupt_headers(tmp_path):
    source = tmp_path / "good.las"
    make_las(source, n=100)
    data = source.read_bytes()
    cut = tmp_path / "cut.las"
    cut.write_bytes(data[:-50])
    with pytest.raises(PointCloudFormatError, match="truncated: 100 points of 42 bytes"):
        read_point_cloud(cut)
    short = tmp_path / "short.las"
    short.write_bytes(data[:100])
    with pytest.raises(PointCloudFormatError, match="LAS header needs 227 bytes"):
        read_point_cloud(short)
    version = bytearray(data)
    version[24] = 7
    (tmp_path / "version.las").write_bytes(bytes(version))
    with pytest.raises(PointCloudFormatError, match="unsupported LAS version 7"):
        read_point_cloud(tmp_path / "version.las")


def test_missing_extra_names_it(tmp_path, monkeypatch):
    las_path = tmp_path / "t.las"
    make_las(las_path, n=10)
    monkeypatch.setitem(sys.modules, "laspy", None)  # import laspy now raises ImportError
    with pytest.raises(ImportError, match=r'pip install "dipole-rs\[las\]"'):
        read_point_cloud(las_path)
    with pytest.raises(ImportError, match=r"dipole-rs\[las\]"):
        write_point_cloud(tmp_path / "o.las", np.zeros((3, 3)), None)
    monkeypatch.setitem(sys.modules, "pypcd4", None)
    pcd_path = tmp_path / "t.pcd"
    pcd_path.write_bytes(pcd_bytes(FIELDS, "binary"))
    with pytest.raises(ImportError, match=r"dipole-rs\[pcd\]"):
        read_point_cloud(pcd_path)
    monkeypatch.setitem(sys.modules, "pye57", None)
    (tmp_path / "t.e57").write_bytes(b"ASTM-E57" + bytes(100))
    with pytest.raises(ImportError, match=r"dipole-rs\[e57\]"):
        read_point_cloud(tmp_path / "t.e57")
    assert not (tmp_path / "o.las").exists()


def test_real_autzen_crop():
    cloud = read_point_cloud(REAL / "autzen_crop.las")
    assert len(cloud) == 5946 and cloud.format == "las"
    assert set(np.unique(cloud.properties["classification"])) == {1, 2}
    assert {"gps_time", "scan_angle_rank", "scan_direction_flag", "red"} <= set(cloud.properties)
    np.testing.assert_array_equal(cloud.up, [0, 0, 1])
    # the CRS VLRs travel with the header
    assert any("GeoKey" in type(v).__name__ for v in cloud.meta["las"]["header"].vlrs)


# ------------------------------------------------------------------------------------- PCD

# name, PCD type, size, count, values for 4 points (count > 1: rows of `count`)
RGB_BITS = np.array([0xFF102030, 0xFF405060, 0x00000000, 0xFFFFFFFF], dtype=np.uint32)
FIELDS = [
    ("x", "F", 4, 1, np.array([0.0, 1.0, 2.0, 3.5], np.float32)),
    ("y", "F", 4, 1, np.array([0.0, -1.0, 0.25, 1e-3], np.float32)),
    ("z", "F", 4, 1, np.array([1.0, 2.0, 3.0, 4.0], np.float32)),
    ("rgb", "F", 4, 1, RGB_BITS.view(np.float32)),
    ("_", "U", 1, 1, np.array([9, 9, 9, 9], np.uint8)),
    ("intensity", "U", 2, 1, np.array([1, 2, 65535, 0], np.uint16)),
    ("hist", "F", 8, 2, np.array([[1.5, 2.5], [3.5, 4.5], [5.5, 6.5], [7.5, 8.5]])),
    ("label", "I", 4, 1, np.array([-1, 0, 7, 2**31 - 1], np.int32)),
]


def pcd_bytes(fields, encoding, width=None, height=1, viewpoint="1 2 3 1 0 0 0"):
    """A PCD file built by hand (independently of the reader), PCL's layout."""
    n = len(fields[0][4])
    width = n // height if width is None else width
    header = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7",
              "FIELDS " + " ".join(f[0] for f in fields),
              "SIZE " + " ".join(str(f[2]) for f in fields),
              "TYPE " + " ".join(f[1] for f in fields),
              "COUNT " + " ".join(str(f[3]) for f in fields),
              f"WIDTH {width}", f"HEIGHT {height}"]
    if viewpoint is not None:
        header.append(f"VIEWPOINT {viewpoint}")
    header += [f"POINTS {n}", f"DATA {encoding}"]
    text = ("\n".join(header) + "\n").encode()
    columns = [np.asarray(f[4]).reshape(n, f[3]) for f in fields]
    if encoding == "ascii":
        lines = []
        for i in range(n):
            tokens = []
            for (name, kind, _, _, _), column in zip(fields, columns):
                for v in column[i]:
                    if name == "rgb":
                        tokens.append(str(int(np.float32(v).view(np.uint32))))
                    elif kind == "F":
                        tokens.append(repr(float(v)))
                    else:
                        tokens.append(str(int(v)))
            lines.append(" ".join(tokens))
        return text + ("\n".join(lines) + "\n").encode()
    if encoding == "binary":
        return text + b"".join(b"".join(c[i].tobytes() for c in columns) for i in range(n))
    raw = b"".join(np.ascontiguousarray(c[:, k]).tobytes() for c in columns
                   for k in range(c.shape[1]))
    packed = lzf.compress(raw)
    return text + struct.pack("<II", len(packed), len(raw)) + packed


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_reads_every_encoding(tmp_path, encoding):
    path = tmp_path / "frame.pcd"
    path.write_bytes(pcd_bytes(FIELDS, encoding))
    cloud = read_point_cloud(path)
    assert cloud.format == f"pcd-{encoding}"
    np.testing.assert_array_equal(cloud.points, np.column_stack([f[4] for f in FIELDS[:3]]))
    assert cloud.coord_dtype == np.float32
    assert list(cloud.properties) == ["rgb", "intensity", "hist_0", "hist_1", "label"]
    np.testing.assert_array_equal(cloud.properties["rgb"].view(np.uint32), RGB_BITS)
    np.testing.assert_array_equal(cloud.properties["intensity"], FIELDS[5][4])
    assert cloud.properties["intensity"].dtype == np.uint16
    np.testing.assert_array_equal(cloud.properties["hist_1"], FIELDS[6][4][:, 1])
    np.testing.assert_array_equal(cloud.properties["label"], FIELDS[7][4])
    np.testing.assert_array_equal(cloud.viewpoint, [1, 2, 3])
    assert cloud.normal_names == ("normal_x", "normal_y", "normal_z")


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip_keeps_fields_bits_and_viewpoint(tmp_path, encoding):
    source = tmp_path / "in.pcd"
    source.write_bytes(pcd_bytes(FIELDS, encoding))
    cloud = read_point_cloud(source)
    normals = np.eye(3)[[0, 1, 2, 0]] * -1.0
    props = {**cloud.properties, "curvature": np.array([0.1, 0.2, 0.3, 0.4], np.float32)}
    target = tmp_path / "out.pcd"
    write_point_cloud(target, cloud.points, normals, props, like=cloud)
    text = target.read_bytes()
    assert b"FIELDS x y z rgb _ intensity hist label normal_x normal_y normal_z curvature\n" \
        in text
    assert b"COUNT 1 1 1 1 1 1 2 1 1 1 1 1\n" in text and b"VIEWPOINT 1 2 3 1 0 0 0\n" in text
    back = read_point_cloud(target)
    assert back.format == f"pcd-{encoding}"
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.normals, normals)
    for name, values in props.items():
        np.testing.assert_array_equal(back.properties[name].view(np.uint8),
                                      np.asarray(values).view(np.uint8))
    # padding is kept byte for byte in binary encodings
    if encoding == "binary":
        assert back.meta["pcd"]["rows"]["_4"].tolist() == [9, 9, 9, 9]


def organised_fields():
    """A 4x2 organised frame with three NaN pixels."""
    x = np.array([0, 1, np.nan, 3, 4, np.nan, 6, np.nan], np.float32)
    return [("x", "F", 4, 1, x), ("y", "F", 4, 1, np.arange(8, dtype=np.float32)),
            ("z", "F", 4, 1, np.where(np.isnan(x), np.nan, 2.0).astype(np.float32)),
            ("rgba", "U", 4, 1, np.arange(8, dtype=np.uint32) * 1000)]


def test_pcd_organised_frame_drops_nan_points_and_writes_the_frame_back(tmp_path):
    source = tmp_path / "frame.pcd"
    source.write_bytes(pcd_bytes(organised_fields(), "binary_compressed", height=2))
    cloud = read_point_cloud(source)
    assert len(cloud) == 5 and np.all(np.isfinite(cloud.points))
    np.testing.assert_array_equal(cloud.points[:, 1], [0, 1, 3, 4, 6])  # file order
    np.testing.assert_array_equal(cloud.properties["rgba"], [0, 1000, 3000, 4000, 6000])
    np.testing.assert_array_equal(cloud.meta["pcd"]["kept"], [0, 1, 3, 4, 6])
    normals = np.tile([0.0, 0.0, -1.0], (5, 1))
    target = tmp_path / "out.pcd"
    write_point_cloud(target, cloud.points, normals, cloud.properties, like=cloud)
    text = target.read_bytes()
    assert b"WIDTH 4\nHEIGHT 2\n" in text and b"POINTS 8\n" in text
    rows = read_point_cloud(target).meta["pcd"]["rows"]
    assert len(rows) == 8
    np.testing.assert_array_equal(rows["rgba"], np.arange(8) * 1000)
    dropped = [2, 5, 7]
    assert np.all(np.isnan(rows["x"][dropped])) and np.all(np.isnan(rows["normal_z"][dropped]))
    np.testing.assert_array_equal(np.delete(rows["normal_z"], dropped), -np.ones(5))


def test_pcd_fresh_file_and_encodings(tmp_path):
    rng = np.random.default_rng(3)
    points = rng.normal(size=(50, 3))
    for encoding in ("ascii", "binary", "binary_compressed"):
        target = tmp_path / f"{encoding}.pcd"
        write_point_cloud(target, points, points, {"curvature": rng.random(50)},
                          encoding=encoding)
        back = read_point_cloud(target)
        assert back.format == f"pcd-{encoding}" and back.coord_dtype == np.float32
        np.testing.assert_allclose(back.points, points, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(back.normals, points, rtol=1e-6, atol=1e-7)
        assert b"VIEWPOINT 0 0 0 1 0 0 0" in target.read_bytes()
    write_point_cloud(tmp_path / "ascii2.pcd", points, None, binary=False,
                      coord_dtype=np.float64)
    back = read_point_cloud(tmp_path / "ascii2.pcd")
    assert back.format == "pcd-ascii" and back.coord_dtype == np.float64
    np.testing.assert_array_equal(back.points, points)


def test_pcd_from_another_format_keeps_its_viewpoint(tmp_path):
    cloud = read_point_cloud(REAL / "table_crop.pcd")
    write_point_cloud(tmp_path / "c.npz", cloud.points, None, cloud.properties)
    npz = read_point_cloud(tmp_path / "c.npz")
    npz.viewpoint = np.array([1.0, 2.0, 3.0])
    write_point_cloud(tmp_path / "v.pcd", npz.points, None, like=npz)
    assert read_point_cloud(tmp_path / "v.pcd").viewpoint.tolist() == [1, 2, 3]


@pytest.mark.parametrize("mutate,message", [
    (lambda b: b.replace(b"POINTS 4", b"POINTS 5"), "POINTS 5 is not WIDTH x HEIGHT"),
    (lambda b: b.replace(b"DATA binary", b"DATA zipped"), "unknown DATA encoding 'zipped'"),
    (lambda b: b.replace(b"FIELDS x", b"FIELDS q"), "no 'x' field"),
    (lambda b: b.replace(b"SIZE 4 4 4 4 1", b"SIZE 4 4 4 3 1"), "unsupported TYPE F with SIZE 3"),
    (lambda b: b.replace(b"COUNT 1 1 1 1 1 1 2 1", b"COUNT 1 1 1 1 1 2 1"), "COUNT has 7 entries"),
    (lambda b: b.replace(b"VIEWPOINT 1 2 3 1 0 0 0", b"VIEWPOINT 1 2 3"), "VIEWPOINT must be 7"),
    (lambda b: b.replace(b"WIDTH 4", b"WIDTH -4"), "WIDTH value '-4'"),
    (lambda b: b.replace(b"HEIGHT 1\n", b"HEIGHT 1\nCOLOUR 3\n"), "unknown header keyword"),
    (lambda b: b.split(b"DATA")[0], "header has no DATA line"),
    (lambda b: b[:-10], "file is truncated"),
])
def test_pcd_binary_errors(tmp_path, mutate, message):
    path = tmp_path / "bad.pcd"
    path.write_bytes(mutate(pcd_bytes(FIELDS, "binary")))
    with pytest.raises(PointCloudFormatError, match=message) as info:
        read_point_cloud(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_pcd_compressed_and_ascii_errors(tmp_path):
    path = tmp_path / "bad.pcd"
    good = pcd_bytes(FIELDS, "binary_compressed")
    head, body = good.split(b"DATA binary_compressed\n")
    head += b"DATA binary_compressed\n"
    path.write_bytes(head + body[:8] + bytes(len(body) - 8))
    with pytest.raises(PointCloudFormatError, match="cannot be decoded"):
        read_point_cloud(path)
    path.write_bytes(head + struct.pack("<II", 10, 999) + body[8:])
    with pytest.raises(PointCloudFormatError, match="unpacks to 999 bytes"):
        read_point_cloud(path)
    path.write_bytes(good[:-5])
    with pytest.raises(PointCloudFormatError, match="truncated"):
        read_point_cloud(path)
    ascii_ = pcd_bytes(FIELDS, "ascii")
    path.write_bytes(ascii_.replace(b" 65535 ", b" 65536 "))
    with pytest.raises(PointCloudFormatError, match=r"bad value '65536' for field 'intensity'"):
        read_point_cloud(path)
    path.write_bytes(ascii_.rsplit(b"\n", 2)[0] + b"\n")
    with pytest.raises(PointCloudFormatError, match="4 points declared but the file ends "
                                                    "after 3"):
        read_point_cloud(path)
    path.write_bytes(ascii_ + b"1 2\n")
    with pytest.raises(PointCloudFormatError, match="5 data lines for 4"):
        read_point_cloud(path)


def test_pcd_sniffed_whatever_the_extension(tmp_path):
    path = tmp_path / "frame.txt"
    path.write_bytes(pcd_bytes(FIELDS, "ascii"))
    assert detect_format(path) == "pcd"
    assert read_point_cloud(path).format == "pcd-ascii"
    bare = tmp_path / "bare.xyz"  # no "# .PCD" comment, starts with FIELDS
    bare.write_bytes(pcd_bytes(FIELDS, "binary").split(b"VERSION 0.7\n", 1)[1])
    assert read_point_cloud(bare).format == "pcd-binary"


@pytest.mark.parametrize("name,valid", [("table_crop.pcd", 17453), ("milk_crop.pcd", 19185)])
def test_real_pcd_crops(name, valid):
    cloud = read_point_cloud(REAL / name)
    assert len(cloud) == valid and cloud.format == "pcd-binary_compressed"
    assert np.all(np.isfinite(cloud.points))
    np.testing.assert_array_equal(cloud.viewpoint, [0, 0, 0])
    assert cloud.meta["pcd"]["width"] == 160 and cloud.meta["pcd"]["height"] == 120
    # a camera frame: every point is in front of the sensor
    assert np.all(cloud.points[:, 2] > 0)


# ------------------------------------------------------------------------------------- E57


def make_e57(path, scans, seed=0):
    """An E57 file with one scan per (translation, rotation quaternion w x y z)."""
    rng = np.random.default_rng(seed)
    e57 = pye57.E57(str(path), mode="w")
    local = []
    for index, (translation, rotation) in enumerate(scans):
        xyz = rng.normal(size=(40 + index, 3))
        local.append(xyz)
        e57.write_scan_raw({"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1],
                            "cartesianZ": xyz[:, 2],
                            "intensity": rng.random(len(xyz)).astype(np.float32),
                            "colorRed": np.full(len(xyz), 10 + index, np.uint8),
                            "colorGreen": np.full(len(xyz), 20, np.uint8),
                            "colorBlue": np.full(len(xyz), 30, np.uint8)},
                           name=f"station {index}", rotation=np.asarray(rotation, float),
                           translation=np.asarray(translation, float))
    e57.close()
    return local


def test_e57_every_scan_with_its_pose(tmp_path):
    path = tmp_path / "site.e57"
    quarter_turn = (np.sqrt(0.5), 0, 0, np.sqrt(0.5))  # 90 degrees about z
    local = make_e57(path, [((1, 2, 3), (1, 0, 0, 0)), ((-5, 0, 2), quarter_turn)])
    cloud = read_point_cloud(path)
    assert cloud.format == "e57" and len(cloud) == 40 + 41
    assert cloud.viewpoint is None
    np.testing.assert_array_equal(cloud.viewpoints[:40], np.tile([1, 2, 3], (40, 1)))
    np.testing.assert_array_equal(cloud.viewpoints[40:], np.tile([-5, 0, 2], (41, 1)))
    np.testing.assert_array_equal(cloud.properties["scan_index"], [0] * 40 + [1] * 41)
    np.testing.assert_array_equal(cloud.properties["red"], [10] * 40 + [11] * 41)
    # pye57 stores float32; the pose puts each scan in the global frame
    np.testing.assert_allclose(cloud.points[:40], local[0].astype(np.float32) + [1, 2, 3],
                               atol=1e-5)
    rotated = local[1].astype(np.float32) @ np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(cloud.points[40:], rotated + [-5, 0, 2], atol=1e-5)
    assert [s["name"] for s in cloud.meta["e57"]["scans"]] == ["station 0", "station 1"]


def test_e57_single_scan_viewpoint(tmp_path):
    path = tmp_path / "one.e57"
    make_e57(path, [((4, 5, 6), (1, 0, 0, 0))])
    cloud = read_point_cloud(path)
    np.testing.assert_array_equal(cloud.viewpoint, [4, 5, 6])
    assert cloud.viewpoints is None and "scan_index" not in cloud.properties
    assert cloud.normals is None


def test_e57_round_trip_keeps_scans_poses_and_writes_normals(tmp_path):
    source = tmp_path / "site.e57"
    tilted = np.array([np.cos(0.3), 0.2, -0.4, np.sin(0.3)])
    tilted /= np.linalg.norm(tilted)
    make_e57(source, [((1, 2, 3), (1, 0, 0, 0)), ((-5, 0, 2), tilted)])
    cloud = read_point_cloud(source)
    rng = np.random.default_rng(6)
    normals = rng.normal(size=(len(cloud), 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    props = {**cloud.properties, "row": np.arange(len(cloud)) * 700,
             "column": np.arange(len(cloud)), "label": np.ones(len(cloud))}
    target = tmp_path / "out.e57"
    write_point_cloud(target, cloud.points, normals, props, like=cloud)
    back = read_point_cloud(target)
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-12)  # double precision
    np.testing.assert_allclose(back.normals, normals, atol=1e-6)  # float32 nor:normal*
    np.testing.assert_array_equal(back.viewpoints, cloud.viewpoints)
    for name in ("intensity", "red", "green", "blue", "scan_index", "row", "column"):
        np.testing.assert_array_equal(back.properties[name], props[name])
    assert "label" not in back.properties  # E57 has no field for it
    scans = back.meta["e57"]["scans"]
    assert [s["name"] for s in scans] == ["station 0", "station 1"]
    np.testing.assert_allclose(scans[1]["rotation"], tilted)
    # the file holds each scan in its own frame, as other E57 readers expect
    e57 = pye57.E57(str(target))
    header = e57.get_header(1)
    assert {"nor:normalX", "nor:normalY", "nor:normalZ"} <= set(header.point_fields)
    raw = e57.read_scan_raw(1, ignore_unsupported_fields=True)
    rotation = header.rotation_matrix
    e57.close()
    np.testing.assert_allclose(raw["cartesianX"], (
        (cloud.points[40:] - [-5, 0, 2]) @ rotation)[:, 0], atol=1e-12)


def test_e57_written_from_another_format_keeps_the_viewpoint(tmp_path):
    source = tmp_path / "frame.pcd"
    source.write_bytes(pcd_bytes(FIELDS, "binary"))
    cloud = read_point_cloud(source)
    write_point_cloud(tmp_path / "frame.e57", cloud.points, np.tile([0, 0, 1.0], (4, 1)),
                      like=cloud)
    back = read_point_cloud(tmp_path / "frame.e57")
    np.testing.assert_array_equal(back.viewpoint, [1, 2, 3])
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-12)
    # 16-bit colour (as LAS has it) keeps its high byte; beyond 16 bits is an error
    write_point_cloud(tmp_path / "deep.e57", cloud.points, None,
                      {"red": np.full(4, 0x1234), "green": np.zeros(4), "blue": np.zeros(4)})
    assert read_point_cloud(tmp_path / "deep.e57").properties["red"].tolist() == [0x12] * 4
    with pytest.raises(ValueError, match="'red' must lie in 0-65535"):
        write_point_cloud(tmp_path / "bad.e57", cloud.points, None,
                          {"red": np.full(4, 70000), "green": np.zeros(4), "blue": np.zeros(4)})
    assert not (tmp_path / "bad.e57").exists()


def test_e57_corrupt(tmp_path):
    path = tmp_path / "site.e57"
    make_e57(path, [((0, 0, 0), (1, 0, 0, 0))])
    data = path.read_bytes()
    bad = tmp_path / "bad.e57"
    bad.write_bytes(data[:len(data) // 2])
    with pytest.raises(PointCloudFormatError, match="not a readable E57 file") as info:
        read_point_cloud(bad)
    assert str(bad) in str(info.value)
    flipped = bytearray(data)
    flipped[300] ^= 0x10  # inside the first checksummed page
    bad.write_bytes(bytes(flipped))
    with pytest.raises(PointCloudFormatError, match="not a readable E57 file"):
        read_point_cloud(bad)
    assert bad.exists()  # a failed read never deletes the file


# --------------------------------------------------------------------------------- NPY/NPZ


@pytest.mark.parametrize("width", [3, 6])
def test_npy_round_trip(tmp_path, width):
    array = np.random.default_rng(4).normal(size=(30, width)).astype(np.float32)
    np.save(tmp_path / "a.npy", array)
    cloud = read_point_cloud(tmp_path / "a.npy")
    assert cloud.format == "npy" and cloud.coord_dtype == np.float32
    np.testing.assert_array_equal(cloud.points, array[:, :3])
    if width == 6:
        np.testing.assert_array_equal(cloud.normals, array[:, 3:])
    else:
        assert cloud.normals is None
    write_point_cloud(tmp_path / "b.npy", cloud.points, cloud.normals)
    np.testing.assert_array_equal(np.load(tmp_path / "b.npy"),
                                  array.astype(np.float64) if width == 6 else cloud.points)


def test_npz_keeps_properties_and_other_arrays(tmp_path):
    rng = np.random.default_rng(5)
    points = rng.normal(size=(20, 3))
    np.savez(tmp_path / "c.npz", points=points, normals=points, label=np.arange(20),
             transform=np.eye(4))
    cloud = read_point_cloud(tmp_path / "c.npz")
    assert cloud.format == "npz"
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_array_equal(cloud.normals, points)
    np.testing.assert_array_equal(cloud.properties["label"], np.arange(20))
    np.testing.assert_array_equal(cloud.meta["npz"]["extra"]["transform"], np.eye(4))
    write_point_cloud(tmp_path / "d.npz", cloud.points, -points,
                      {"label": cloud.properties["label"]}, like=cloud)
    with np.load(tmp_path / "d.npz") as back:
        assert sorted(back.files) == ["label", "normals", "points", "transform"]
        np.testing.assert_array_equal(back["normals"], (-points).astype(np.float32))
        np.testing.assert_array_equal(back["transform"], np.eye(4))


@pytest.mark.parametrize("make,message", [
    (lambda p: np.save(p.with_suffix(".npy"), np.zeros((5, 4))), r"shape \(n, 3\) or \(n, 6\)"),
    (lambda p: np.save(p.with_suffix(".npy"), np.array([[1, 2, 3]], dtype=object),
                       allow_pickle=True), "holds Python objects"),
    (lambda p: np.save(p.with_suffix(".npy"), np.full((2, 3), np.nan)), "non-finite"),
    (lambda p: np.savez(p.with_suffix(".npz"), xyz=np.zeros((3, 3))), "no 'points' array"),
    (lambda p: np.savez(p.with_suffix(".npz"), points=np.zeros((3, 3)), normals=np.zeros(3)),
     r"'normals' must have shape \(3, 3\)"),
    (lambda p: np.savez(p.with_suffix(".npz"), points=np.zeros((3, 2))),
     r"'points' must have shape \(n, 3\)"),
])
def test_npy_npz_errors(tmp_path, make, message):
    make(tmp_path / "bad")
    path = next(tmp_path.iterdir())
    with pytest.raises(PointCloudFormatError, match=message) as info:
        read_point_cloud(path)
    assert str(path) in str(info.value)


def test_npy_truncated(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((100, 3)))
    data = (tmp_path / "a.npy").read_bytes()
    for cut, message in ((5, "not an NPY file"), (60, "not a readable NPY file"),
                         (len(data) - 8, "truncated: an array of shape \\(100, 3\\)")):
        (tmp_path / "a.npy").write_bytes(data[:cut])
        with pytest.raises(PointCloudFormatError, match=message):
            read_point_cloud(tmp_path / "a.npy")
    # a header claiming a huge array is refused before numpy allocates it
    header = BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (10**12, 3)})
    (tmp_path / "a.npy").write_bytes(header.getvalue() + bytes(64))
    with pytest.raises(PointCloudFormatError, match=r"needs 24000000000000 bytes"):
        read_point_cloud(tmp_path / "a.npy")


# --------------------------------------------------------------------------- write plumbing


def test_every_writer_is_atomic(tmp_path, monkeypatch):
    source = tmp_path / "in.las"
    make_las(source, n=20)
    cloud = read_point_cloud(source)
    seen = []
    real = io._atomic_write

    def spying(path, write):
        seen.append(Path(path).suffix)
        real(path, write)

    monkeypatch.setattr(io, "_atomic_write", spying)
    for suffix in (".las", ".laz", ".pcd", ".e57", ".npy", ".npz", ".ply", ".xyz"):
        write_point_cloud(tmp_path / ("out" + suffix), cloud.points, None, cloud.properties,
                          like=cloud)
        assert len(read_point_cloud(tmp_path / ("out" + suffix))) == 20
    assert seen == [".las", ".laz", ".pcd", ".e57", ".npy", ".npz", ".ply", ".xyz"]


def test_failed_las_write_leaves_previous_file(tmp_path, monkeypatch):
    source = tmp_path / "in.las"
    make_las(source, n=20)
    cloud = read_point_cloud(source)
    target = tmp_path / "out.las"
    target.write_bytes(b"previous")

    def failing(self, *args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(laspy.LasData, "write", failing)
    with pytest.raises(OSError, match="No space"):
        write_point_cloud(target, cloud.points, None, like=cloud)
    assert target.read_bytes() == b"previous"
    assert sorted(os.listdir(tmp_path)) == ["in.las", "out.las"]


def test_format_override_and_unknown(tmp_path):
    write_point_cloud(tmp_path / "cloud.bin", np.zeros((3, 3)), None, format="npz")
    assert read_point_cloud(tmp_path / "cloud.bin").format == "npz"
    with pytest.raises(ValueError, match="unknown format 'obj'"):
        write_point_cloud(tmp_path / "x.obj", np.zeros((3, 3)), None, format="obj")

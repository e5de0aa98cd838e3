"""Property test: mutated PLY/XYZ files either read cleanly or raise PointCloudFormatError."""

from __future__ import annotations

import struct
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dipole_rs.io import PointCloud, PointCloudFormatError, read_point_cloud

ASCII_PLY = (
    b"ply\nformat ascii 1.0\ncomment fuzz base\nobj_info none\nelement vertex 4\n"
    b"property float x\nproperty float y\nproperty float z\nproperty uchar red\n"
    b"property int label\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
    b"0 0 0 255 1\n1 0 0 128 -2\n0 1 0 0 3\n0.5 0.5 1e-3 7 4\n3 0 1 2\n4 0 1 2 3\n"
)
ASCII_PLY_CRLF = ASCII_PLY.replace(b"\n", b"\r\n")


def _binary_ply(order, faces_first):
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    face_header = b"element face 2\nproperty list uchar int vertex_indices\nproperty uchar f\n"
    vertex_header = (b"element vertex 3\nproperty double x\nproperty double y\n"
                     b"property double z\nproperty ushort id\nproperty float nx\n")
    header = b"ply\n" + f"format {fmt} 1.0\n".encode() + b"comment fuzz\n"
    header += (face_header + vertex_header) if faces_first else (vertex_header + face_header)
    header += b"end_header\n"
    vertices = b"".join(struct.pack(order + "dddHf", *v) for v in
                        [(0, 0, 0, 1, 0.5), (1, 0, 0, 2, -0.5), (0, 1, 0.25, 3, 1.0)])
    faces = (struct.pack(order + "B3iB", 3, 0, 1, 2, 9)
             + struct.pack(order + "B4iB", 4, 0, 1, 2, 0, 8))
    return header + ((faces + vertices) if faces_first else (vertices + faces))


BASES = [
    ("cloud.ply", ASCII_PLY),
    ("cloud.ply", ASCII_PLY_CRLF),
    ("cloud.ply", _binary_ply("<", faces_first=True)),
    ("cloud.ply", _binary_ply(">", faces_first=False)),
    ("cloud.xyz", b"# comment\n0 0 0 0 0 1\n\n1 0 0 1 0 0\n0 1 0 0 1 0 # n\n"),
    ("cloud.xyz", b"0,0,0,7\r\n1.5,0,0,8\r\n0,-1e2,0,9\r\n"),
]
INTERESTING = b"0123456789-+.eE \t\r\n#,x"

mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 1 << 16), st.integers(0, 7)),
    st.tuples(st.just("insert"), st.integers(0, 1 << 16), st.integers(0, 255)),
    st.tuples(st.just("delete"), st.integers(0, 1 << 16), st.integers(1, 8)),
    st.tuples(st.just("truncate"), st.integers(0, 1 << 16), st.just(0)),
    st.tuples(st.just("replace"), st.integers(0, 1 << 16),
              st.integers(0, len(INTERESTING) - 1)),
)


def mutate(data, mutations):
    data = bytearray(data)
    for kind, position, value in mutations:
        pos = position % (len(data) + 1)
        if kind == "flip" and pos < len(data):
            data[pos] ^= 1 << value
        elif kind == "insert":
            data[pos:pos] = bytes([value])
        elif kind == "delete":
            del data[pos:pos + value]
        elif kind == "truncate":
            del data[pos:]
        elif kind == "replace" and pos < len(data):
            data[pos] = INTERESTING[value]
    return bytes(data)


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def test_bases_are_valid(fuzz_dir):
    for name, data in BASES:
        path = fuzz_dir / name
        path.write_bytes(data)
        cloud = read_point_cloud(path)
        assert len(cloud) >= 3


@settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(base=st.sampled_from(range(len(BASES))), mutations=st.lists(mutation, min_size=1,
                                                                   max_size=4))
def test_mutated_files_read_or_raise_format_error(fuzz_dir, base, mutations):
    name, data = BASES[base]
    path = fuzz_dir / name
    path.write_bytes(mutate(data, mutations))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy warnings must not leak either
        try:
            cloud = read_point_cloud(path)
        except PointCloudFormatError as error:
            assert str(path) in str(error)
            return
    assert isinstance(cloud, PointCloud)
    assert cloud.points.dtype == np.float64
    assert cloud.points.ndim == 2 and cloud.points.shape[1] == 3
    for values in cloud.properties.values():
        assert isinstance(values, np.ndarray) and values.shape == (len(cloud.points),)
    assert cloud.format in ("ply-ascii", "ply-binary_little_endian", "ply-binary_big_endian",
                            "xyz")

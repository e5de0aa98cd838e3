"""Property test: mutated LAS/LAZ, PCD, E57, NPY, NPZ, PTX and PTS files read cleanly or raise one line.

As tests/test_io_fuzz.py does for PLY/XYZ: byte flips, insertions, deletions, truncations and
header edits must end in a clean `PointCloud` or a `PointCloudFormatError` naming the file,
never a laspy/lazrs/pypcd4/libE57/numpy exception or warning.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_io_formats import FIELDS, make_e57, make_las, organised_fields, pcd_bytes
from test_io_fuzz import mutate, mutation
from test_io_pts import pts_block
from test_io_ptx import affine, ptx_scan, rotation_z

from dipole_rs.io import PointCloud, PointCloudFormatError, read_point_cloud, write_point_cloud

BASE_NAMES = ["tile.las", "tile.laz", "ascii.pcd", "binary.pcd", "compressed.pcd",
              "organised.pcd", "site.e57", "normals.e57", "cloud.npy", "cloud.npz", "site.ptx",
              "scan.pts"]
HEADER_EDITS = [  # (base, old, new): header fields a corrupt writer might get wrong
    ("ascii.pcd", b"POINTS 4", b"POINTS 40"), ("binary.pcd", b"WIDTH 4", b"WIDTH 400000000"),
    ("compressed.pcd", b"SIZE 4 4 4 4 1 2", b"SIZE 4 4 4 4 1 8"),
    ("binary.pcd", b"TYPE F F F F U U", b"TYPE F F F F U F"),
    ("binary.pcd", b"FIELDS x y z", b"FIELDS x x z"), ("binary.pcd", b"DATA binary", b"DATA ascii"),
    ("organised.pcd", b"HEIGHT 2", b"HEIGHT 3"),
    ("site.ptx", b"3\n4\n", b"3\n400000000\n"), ("site.ptx", b"3\n4\n", b"3\n-4\n"),
]


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bases")
    make_las(folder / "tile.las", n=30)
    make_las(folder / "tile.laz", n=30, compress=True)
    make_e57(folder / "site.e57", [((1, 2, 3), (1, 0, 0, 0)), ((0, 0, 1), (0, 1, 0, 0))])
    site = read_point_cloud(folder / "site.e57")  # written back with normals, by our writer
    write_point_cloud(folder / "normals.e57", site.points, np.tile([0.0, 0.6, 0.8], (len(site), 1)),
                      site.properties, like=site)
    for name, encoding in (("ascii.pcd", "ascii"), ("binary.pcd", "binary"),
                           ("compressed.pcd", "binary_compressed")):
        (folder / name).write_bytes(pcd_bytes(FIELDS, encoding))
    (folder / "organised.pcd").write_bytes(pcd_bytes(organised_fields(), "binary_compressed",
                                                     height=2))
    np.save(folder / "cloud.npy", np.random.default_rng(0).normal(size=(8, 6)))
    np.savez(folder / "cloud.npz", points=np.zeros((8, 3)), normals=np.ones((8, 3)),
             label=np.arange(8), transform=np.eye(4))
    rng = np.random.default_rng(0)
    filled = np.arange(12) % 5 != 2
    (folder / "site.ptx").write_text(
        ptx_scan(rng.normal(size=(12, 3)) + 3, filled, 3, 4, affine(rotation_z(30), (1.0, 2.0, 3.0)),
                 colours=rng.integers(0, 256, (12, 3)))
        + ptx_scan(rng.normal(size=(4, 3)) + 3, np.ones(4, bool), 2, 2, np.eye(4)))
    (folder / "scan.pts").write_text(pts_block(np.c_[rng.normal(size=(10, 3)), rng.integers(-2048, 2048, 10),
                                                     rng.integers(0, 256, (10, 3))]) + pts_block(np.c_[rng.normal(size=(3, 4)), rng.integers(0, 256, (3, 3))]))
    return {name: (folder / name).read_bytes() for name in BASE_NAMES}


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz_formats")


def check(path):
    """Read `path`: a well-formed PointCloud or one PointCloudFormatError line naming it."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # library warnings must not leak either
        try:
            cloud = read_point_cloud(path)
        except PointCloudFormatError as error:
            assert str(path) in str(error)
            assert "\n" not in str(error)
            return None
    assert isinstance(cloud, PointCloud)
    assert cloud.points.dtype == np.float64
    assert cloud.points.ndim == 2 and cloud.points.shape[1] == 3
    assert np.all(np.isfinite(cloud.points))  # orientation must never see a NaN
    for values in cloud.properties.values():
        assert isinstance(values, np.ndarray) and values.shape == (len(cloud),)
    if cloud.viewpoints is not None:
        assert cloud.viewpoints.shape == (len(cloud), 3)
    return cloud


def test_bases_are_valid(bases, fuzz_dir):
    for name, data in bases.items():
        path = fuzz_dir / name
        path.write_bytes(data)
        cloud = check(path)
        assert cloud is not None and len(cloud) >= 4, name


@pytest.mark.parametrize("base,old,new", HEADER_EDITS)
def test_header_edits_are_clear_errors(bases, fuzz_dir, base, old, new):
    assert old in bases[base]
    path = fuzz_dir / ("edit_" + base)
    path.write_bytes(bases[base].replace(old, new, 1))
    assert check(path) is None


def test_a_las_vlr_count_beyond_the_header_is_refused(bases, fuzz_dir):
    # A random CI run found it: laspy loops over (and allocates for) every claimed record.
    import struct

    data = bytearray(bases["tile.las"])
    struct.pack_into("<I", data, 100, 0xFFFFFF00)
    path = fuzz_dir / "vlrs.las"
    path.write_bytes(bytes(data))
    with pytest.raises(PointCloudFormatError, match="variable-length records cannot fit"):
        read_point_cloud(path)


def test_a_laz_chunk_table_with_more_chunks_than_points_is_refused(bases, fuzz_dir):
    # lazrs allocates for the claimed chunk count first and aborts the process when it cannot.
    import struct

    data = bytearray(bases["tile.laz"])
    offset = struct.unpack_from("<I", data, 96)[0]
    (table,) = struct.unpack_from("<q", data, offset)
    struct.pack_into("<I", data, table + 4, 620756993)
    path = fuzz_dir / "chunks.laz"
    path.write_bytes(bytes(data))
    with pytest.raises(PointCloudFormatError, match="chunk table claims 620756993 chunks"):
        read_point_cloud(path)


@pytest.mark.parametrize("name", BASE_NAMES)
def test_every_truncation_point_of_the_header(bases, fuzz_dir, name):
    data = bases[name]
    path = fuzz_dir / ("cut_" + name)
    for cut in list(range(0, min(len(data), 400), 7)) + [len(data) - 1]:
        path.write_bytes(data[:cut])
        check(path)


@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.function_scoped_fixture])
@given(base=st.sampled_from(BASE_NAMES), mutations=st.lists(mutation, min_size=1, max_size=4))
def test_mutated_files_read_or_raise_format_error(bases, fuzz_dir, base, mutations):
    path = fuzz_dir / base
    path.write_bytes(mutate(bases[base], mutations))
    check(path)

"""Tests of `PointCloud.select`: a subset of a cloud written back as the same kind of file."""

from __future__ import annotations

import laspy
import numpy as np
import pytest

from dipole_rs.io import PointCloud, read_point_cloud, write_point_cloud
from test_io_formats import REAL, make_e57, make_las, organised_fields, pcd_bytes, FIELDS


def test_select_by_mask_and_by_indices_agree():
    rng = np.random.default_rng(0)
    cloud = PointCloud(rng.normal(size=(10, 3)), {"intensity": np.arange(10, dtype=np.uint16)},
                       viewpoints=rng.normal(size=(10, 3)))
    mask = np.arange(10) % 3 == 0
    by_mask, by_index = cloud.select(mask), cloud.select(np.flatnonzero(mask))
    for picked in (by_mask, by_index):
        np.testing.assert_array_equal(picked.points, cloud.points[mask])
        np.testing.assert_array_equal(picked.properties["intensity"], [0, 3, 6, 9])
        assert picked.properties["intensity"].dtype == np.uint16
        np.testing.assert_array_equal(picked.viewpoints, cloud.viewpoints[mask])
    reordered = cloud.select([9, 0])
    np.testing.assert_array_equal(reordered.properties["intensity"], [9, 0])
    assert len(cloud.select(np.zeros(10, bool))) == 0
    assert len(cloud) == 10  # the original is untouched


@pytest.mark.parametrize("keep, error, message", [
    (np.ones(9, bool), ValueError, "one value per point"),
    ([0, 10], ValueError, r"\[0, 10\)"),
    ([-1], ValueError, r"\[0, 10\)"),
    ([1, 1], ValueError, "distinct"),
    ([[0, 1]], ValueError, "one-dimensional"),
    ([0.5], TypeError, "boolean mask or integer"),
    (["a"], TypeError, "boolean mask or integer"),
])
def test_select_rejects_bad_selections(keep, error, message):
    cloud = PointCloud(np.zeros((10, 3)))
    with pytest.raises(error, match=message):
        cloud.select(keep)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_subset_keeps_the_header_vlrs_and_records(tmp_path, suffix):
    source = tmp_path / f"in{suffix}"
    original = make_las(source, compress=suffix == ".laz")
    cloud = read_point_cloud(source)
    keep = np.flatnonzero(np.arange(len(cloud)) % 4 != 1)
    picked = cloud.select(keep)
    normals = np.tile([0.0, 0.0, 1.0], (len(keep), 1))
    target = tmp_path / f"out{suffix}"
    write_point_cloud(target, picked.points, normals, picked.properties, like=picked)
    back = laspy.read(target)
    assert back.header.point_count == len(keep)
    assert any(v.user_id == "dipole-test" for v in back.header.vlrs)
    np.testing.assert_array_equal(back.header.scales, original.header.scales)
    for name in ("X", "Y", "Z", "intensity", "gps_time", "red", "return_number", "classification"):
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(original[name])[keep])
    np.testing.assert_array_equal(back.reflectance, original.reflectance[keep])
    np.testing.assert_allclose(back.header.maxs, np.max(np.c_[back.x, back.y, back.z], axis=0))
    np.testing.assert_array_equal(back.NormalZ, np.ones(len(keep), np.float32))


def test_real_las_subset_keeps_its_crs(tmp_path):
    cloud = read_point_cloud(REAL / "autzen_crop.las")
    picked = cloud.select(cloud.properties["classification"] == 2)
    target = tmp_path / "ground.las"
    write_point_cloud(target, picked.points, None, picked.properties, like=picked)
    back = read_point_cloud(target)
    assert len(back) == int((cloud.properties["classification"] == 2).sum())
    assert set(np.unique(back.properties["classification"])) == {2}
    assert any("GeoKey" in type(v).__name__ for v in back.meta["las"]["header"].vlrs)


def test_pcd_organised_subset_keeps_the_frame_with_invalid_pixels(tmp_path):
    source = tmp_path / "frame.pcd"
    source.write_bytes(pcd_bytes(organised_fields(), "binary", height=2))
    cloud = read_point_cloud(source)  # pixels 0, 1, 3, 4, 6 are valid
    normals = np.tile([0.0, 0.0, -1.0], (5, 1))
    with_normals = tmp_path / "with-normals.pcd"
    write_point_cloud(with_normals, cloud.points, normals, cloud.properties, like=cloud)
    cloud = read_point_cloud(with_normals)  # the frame now has normal fields of its own
    picked = cloud.select(np.array([True, False, True, True, False]))  # pixels 0, 3, 4
    target = tmp_path / "out.pcd"
    write_point_cloud(target, picked.points, picked.normals, picked.properties, like=picked)
    assert b"WIDTH 4\nHEIGHT 2\n" in target.read_bytes()
    back = read_point_cloud(target)
    np.testing.assert_array_equal(back.meta["pcd"]["kept"], [0, 3, 4])
    np.testing.assert_array_equal(back.points[:, 1], [0, 3, 4])
    rows = back.meta["pcd"]["rows"]
    left_out = [1, 2, 5, 6, 7]
    assert np.all(np.isnan(rows["x"][left_out])) and np.all(np.isnan(rows["normal_z"][left_out]))
    np.testing.assert_array_equal(rows["rgba"], np.arange(8) * 1000)  # other fields as they were
    np.testing.assert_array_equal(back.normals[:, 2], [-1, -1, -1])


@pytest.mark.parametrize("encoding", ["ascii", "binary_compressed"])
def test_pcd_unorganised_subset_keeps_the_picked_rows(tmp_path, encoding):
    source = tmp_path / "in.pcd"
    source.write_bytes(pcd_bytes(FIELDS, encoding))
    cloud = read_point_cloud(source)
    picked = cloud.select([3, 1])
    target = tmp_path / "out.pcd"
    write_point_cloud(target, picked.points, None, picked.properties, like=picked)
    text = target.read_bytes()
    assert b"WIDTH 2\nHEIGHT 1\n" in text and b"VIEWPOINT 1 2 3 1 0 0 0\n" in text
    back = read_point_cloud(target)
    assert back.format == f"pcd-{encoding}"
    np.testing.assert_array_equal(back.points, cloud.points[[3, 1]])
    for name in ("rgb", "intensity", "hist_1", "label"):
        np.testing.assert_array_equal(back.properties[name].view(np.uint8),
                                      cloud.properties[name][[3, 1]].view(np.uint8))


def test_e57_subset_keeps_scans_and_poses_and_drops_an_empty_scan(tmp_path):
    source = tmp_path / "site.e57"
    make_e57(source, [((1, 2, 3), (1, 0, 0, 0)), ((-5, 0, 2), (1, 0, 0, 0)),
                      ((0, 7, 1), (np.sqrt(0.5), 0, 0, np.sqrt(0.5)))])
    cloud = read_point_cloud(source)  # 40 + 41 + 42 points
    keep = (cloud.properties["scan_index"] != 1) & (np.arange(len(cloud)) % 2 == 0)
    picked = cloud.select(keep)
    assert [s["points"] for s in picked.meta["e57"]["scans"]] == [20, 21]
    np.testing.assert_array_equal(np.unique(picked.properties["scan_index"]), [0, 1])
    target = tmp_path / "out.e57"
    write_point_cloud(target, picked.points, None, picked.properties, like=picked)
    back = read_point_cloud(target)
    assert [s["name"] for s in back.meta["e57"]["scans"]] == ["station 0", "station 2"]
    np.testing.assert_allclose(back.points, cloud.points[keep], atol=1e-12)
    np.testing.assert_array_equal(back.viewpoints, cloud.viewpoints[keep])
    np.testing.assert_allclose(back.meta["e57"]["scans"][1]["rotation"], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    np.testing.assert_array_equal(back.properties["red"], cloud.properties["red"][keep])
    # one scan left: written as that scan, with its pose
    only = cloud.select(cloud.properties["scan_index"] == 2)
    write_point_cloud(target, only.points, None, only.properties, like=only)
    back = read_point_cloud(target)
    np.testing.assert_array_equal(back.viewpoint, [0, 7, 1])
    assert [s["name"] for s in back.meta["e57"]["scans"]] == ["station 2"]


def test_an_empty_e57_is_refused_before_writing(tmp_path):
    # libE57Format writes a scan of no points that it cannot read back.
    source = tmp_path / "one.e57"
    make_e57(source, [((0, 0, 0), (1, 0, 0, 0))])
    cloud = read_point_cloud(source)
    empty = cloud.select(np.zeros(len(cloud), bool))
    target = tmp_path / "out.e57"
    with pytest.raises(ValueError, match="E57 cannot store an empty cloud"):
        write_point_cloud(target, empty.points, None, empty.properties, like=empty)
    assert not target.exists()


def test_float_intensities_reach_las_scaled_or_refused(tmp_path):
    # E57 and PTX intensities are 0-1 floats: LAS's 16-bit intensity gets them scaled, not cut to 0.
    points = np.random.default_rng(0).normal(size=(4, 3))
    target = tmp_path / "out.las"
    write_point_cloud(target, points, None, {"intensity": np.array([0.0, 0.25, 0.5, 1.0], np.float32)})
    np.testing.assert_array_equal(read_point_cloud(target).properties["intensity"], [0, 16384, 32768, 65535])
    write_point_cloud(target, points, None, {"intensity": np.array([0.4, 300.6, 5e4, 3.0])})
    np.testing.assert_array_equal(read_point_cloud(target).properties["intensity"], [0, 301, 50000, 3])
    for bad in ([0.0, 1.0, 7e4, 2.0], [0.0, -3.0, 5.0, 2.0], [0.0, np.nan, 5.0, 2.0]):
        with pytest.raises(ValueError, match="LAS dimension 'intensity'"):
            write_point_cloud(tmp_path / "bad.las", points, None, {"intensity": np.array(bad)})
    assert not (tmp_path / "bad.las").exists()


def test_a_ptx_scan_written_as_las_keeps_its_intensity(tmp_path):
    from test_io_ptx import two_scans

    path, _, _ = two_scans(tmp_path)
    cloud = read_point_cloud(path)
    target = tmp_path / "site.las"
    write_point_cloud(target, cloud.points, None, cloud.properties, like=cloud)
    back = read_point_cloud(target)
    np.testing.assert_allclose(back.properties["intensity"] / 65535, cloud.properties["intensity"], atol=1e-5)


def test_float_colour_reaches_e57_scaled_or_rounded(tmp_path):
    points = np.random.default_rng(0).normal(size=(3, 3))
    target = tmp_path / "out.e57"
    write_point_cloud(target, points, None, {"red": np.array([0.0, 0.5, 1.0]), "green": np.array([0.2, 0.4, 0.6]),
                                             "blue": np.array([1.0, 0.0, 0.25])})
    np.testing.assert_array_equal(read_point_cloud(target).properties["red"], [0, 128, 255])
    write_point_cloud(target, points, None, {c: np.array([3.0, 200.4, 255.0]) for c in ("red", "green", "blue")})
    np.testing.assert_array_equal(read_point_cloud(target).properties["blue"], [3, 200, 255])


def test_float_colour_reaches_las_scaled(tmp_path):
    points = np.random.default_rng(0).normal(size=(3, 3))
    target = tmp_path / "out.las"
    colour = {c: np.array([0.0, 0.5, 1.0]) for c in ("red", "green", "blue")}
    write_point_cloud(target, points, None, colour)
    np.testing.assert_array_equal(read_point_cloud(target).properties["green"], [0, 32768, 65535])


def test_a_pcd_field_of_integers_gets_rounded_values_or_a_clear_error(tmp_path):
    from test_io_formats import FIELDS, pcd_bytes

    source = tmp_path / "in.pcd"
    source.write_bytes(pcd_bytes(FIELDS, "binary"))
    cloud = read_point_cloud(source)  # intensity is a U2 field
    target = tmp_path / "out.pcd"
    props = {**cloud.properties, "intensity": np.array([1.4, 2.6, 65535.0, 0.0])}
    write_point_cloud(target, cloud.points, None, props, like=cloud)
    np.testing.assert_array_equal(read_point_cloud(target).properties["intensity"], [1, 3, 65535, 0])
    for bad in ([1.0, 2.0, 70000.0, 0.0], [1.0, -1.0, 2.0, 0.0], [1.0, np.inf, 2.0, 0.0]):
        with pytest.raises(ValueError, match="PCD field 'intensity'"):
            write_point_cloud(tmp_path / "bad.pcd", cloud.points, None, {**props, "intensity": np.array(bad)},
                              like=cloud)
    assert not (tmp_path / "bad.pcd").exists()


def test_las_colour_channels_are_scaled_together(tmp_path):
    # One colour: a channel that happens to lie within 0-1 is not scaled when the others do not.
    points = np.random.default_rng(0).normal(size=(3, 3))
    target = tmp_path / "out.las"
    write_point_cloud(target, points, None, {"red": np.array([0.0, 1.0, 1.0]), "green": np.array([3.0, 200.0, 255.0]),
                                             "blue": np.array([0.0, 0.4, 1.0])})
    back = read_point_cloud(target).properties
    np.testing.assert_array_equal(back["red"], [0, 1, 1])
    np.testing.assert_array_equal(back["blue"], [0, 0, 1])

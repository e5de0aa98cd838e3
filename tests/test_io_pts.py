"""Tests of reading PTS (Leica Cyclone's plain point export)."""

from __future__ import annotations

import numpy as np
import pytest

from dipole_rs import cli
from dipole_rs.io import PointCloudFormatError, detect_format, read_point_cloud, write_point_cloud


def pts_block(rows):
    return f"{len(rows)}\n" + "".join(" ".join(f"{v:.10g}" for v in row) + "\n" for row in rows)


@pytest.fixture
def values():
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(20, 3)) * 10
    intensity = rng.integers(-2048, 2048, 20)
    colour = rng.integers(0, 256, (20, 3))
    return xyz, intensity, colour


def test_seven_values_give_intensity_and_colour(tmp_path, values):
    xyz, intensity, colour = values
    path = tmp_path / "scan.pts"
    path.write_text(pts_block(np.c_[xyz, intensity, colour]))
    cloud = read_point_cloud(path)
    assert cloud.format == "pts" and detect_format(path) == "pts"
    np.testing.assert_allclose(cloud.points, xyz, rtol=1e-9)
    np.testing.assert_array_equal(cloud.properties["intensity"], intensity.astype(np.float32))
    for k, name in enumerate(("red", "green", "blue")):
        assert cloud.properties[name].dtype == np.uint8
        np.testing.assert_array_equal(cloud.properties[name], colour[:, k])
    assert cloud.viewpoint is None and cloud.viewpoints is None and cloud.normals is None


@pytest.mark.parametrize("width, names", [(3, set()), (4, {"intensity"}), (6, {"red", "green", "blue"})])
def test_three_four_and_six_values(tmp_path, values, width, names):
    xyz, intensity, colour = values
    columns = {3: xyz, 4: np.c_[xyz, intensity], 6: np.c_[xyz, colour]}[width]
    path = tmp_path / "scan.txt"  # sniffed: a count line, then a point line
    path.write_text(pts_block(columns))
    cloud = read_point_cloud(path)
    assert cloud.format == "pts" and set(cloud.properties) == names
    np.testing.assert_allclose(cloud.points, xyz, rtol=1e-9)


def test_six_values_that_are_not_colour_are_normals(tmp_path, values):
    xyz = values[0]
    normals = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    path = tmp_path / "with-normals.pts"
    path.write_text(pts_block(np.c_[xyz, normals]))
    np.testing.assert_allclose(read_point_cloud(path).normals, normals, rtol=1e-8)


def test_several_blocks_are_scans(tmp_path, values):
    xyz, intensity, colour = values
    rows = np.c_[xyz, intensity, colour]
    path = tmp_path / "two.pts"
    path.write_bytes((pts_block(rows[:12]) + "\n" + pts_block(rows[12:])).replace("\n", "\r\n").encode())
    cloud = read_point_cloud(path)
    np.testing.assert_allclose(cloud.points, xyz, rtol=1e-9)
    np.testing.assert_array_equal(cloud.properties["scan_index"], [0] * 12 + [1] * 8)


@pytest.mark.parametrize("text, message, line", [
    ("3\n1 2 3\n4 5 6\n", "the count says 3 points, the file ends after 2", 3),
    ("2\n1 2 3 4\n5 6 7\n", "expected 4 values on every point line, found 3", 3),
    ("2\n1 2 3\n4 five 6\n", "not a number", 3),
    ("1\n1 2\n", "a point line has 3 or 4 or 6 or 7 values, found 2", 2),
    ("1\n1 2 3 4\n1\n1 2 3\n", "a point line has 4 values, found 3", 4),
    ("1\n1 2 3\nabc\n", "expected a point count", 3),
    ("1\n1 2 3 0 300 0 0\n", "colour values must lie in 0-255", 2),
])
def test_malformed_files_name_the_line(tmp_path, text, message, line):
    path = tmp_path / "bad.pts"
    path.write_text(text)
    with pytest.raises(PointCloudFormatError, match=message) as error:
        read_point_cloud(path)
    assert error.value.line == line


def test_pts_is_read_only_and_the_cli_writes_ply(tmp_path, values, capsys):
    with pytest.raises(ValueError, match="PTS is read only"):
        write_point_cloud(tmp_path / "out.pts", np.zeros((3, 3)), None)
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    path = tmp_path / "ball.pts"
    path.write_text(pts_block(np.c_[directions * 2, np.zeros(2000)]))
    assert cli.main([str(path), "--no-network", "-q"]) == 0
    out = read_point_cloud(tmp_path / "ball.oriented.ply")
    assert np.mean(np.einsum("ij,ij->i", out.normals, directions) > 0) > 0.99
    assert "intensity" in out.properties
    assert cli.main([str(path), "-o", str(tmp_path / "ball2.pts")]) == 2
    assert "PTS, which is read only" in capsys.readouterr().err


def test_an_intensity_las_cannot_hold_is_said_before_the_orientation(tmp_path, values, monkeypatch, capsys):
    import dipole_rs

    def orient_detailed(*args, **kwargs):
        raise AssertionError("the orientation ran")

    monkeypatch.setattr(dipole_rs, "orient_detailed", orient_detailed)
    xyz, intensity, colour = values  # Leica's -2048..2047
    path = tmp_path / "scan.pts"
    path.write_text(pts_block(np.c_[xyz, intensity, colour]))
    out = tmp_path / "scan.las"
    assert cli.main([str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "property 'intensity' has values outside the range of LAS dimension 'intensity'" in err
    assert not out.exists()


def test_xyz_text_with_colour_keeps_it_as_colour(tmp_path, values):
    # CloudCompare's ASCII export "x y z r g b": 0-255 integers are colour, not normals.
    xyz, _, colour = values
    path = tmp_path / "coloured.xyz"
    path.write_text("".join(f"{a:.6f} {b:.6f} {c:.6f} {r} {g} {bl}\n" for (a, b, c), (r, g, bl) in zip(xyz, colour)))
    cloud = read_point_cloud(path)
    assert cloud.normals is None
    np.testing.assert_array_equal(cloud.properties["green"], colour[:, 1])
    assert cloud.properties["green"].dtype == np.uint8
    axis_normals = tmp_path / "axes.xyz"  # integers of 0 and 1 are still normals
    axis_normals.write_text("".join(f"{a} {b} {c} 0 0 1\n" for a, b, c in xyz))
    np.testing.assert_array_equal(read_point_cloud(axis_normals).normals, np.tile([0, 0, 1], (20, 1)))

"""CLI with the capture formats: LAS/LAZ, PCD, E57, NPZ in and out, the file's sensor hints."""

from __future__ import annotations

import inspect
import os
import re
from pathlib import Path

import laspy

import numpy as np
import pytest
from test_io_formats import FIELDS, make_e57, make_las, organised_fields, pcd_bytes

import dipole_rs
from dipole_rs import cli
from dipole_rs.io import read_point_cloud, write_point_cloud

REAL = Path(__file__).resolve().parents[1] / "data" / "real"


@pytest.fixture
def fake_orient(monkeypatch):
    """Replace dipole_rs.orient_detailed (what the CLI calls); record its keyword arguments;
    every normal is (0, 0, 1)."""
    calls = []

    def orient_detailed(points, normals=None, **kwargs):
        calls.append({key: value for key, value in kwargs.items() if key != "confidence"})
        normals = np.zeros((len(points), 3), dtype=np.float32)
        normals[:, 2] = 1
        return dipole_rs.Orientation(normals, np.ones(len(points), dtype=np.float32), k=20)

    monkeypatch.setattr(dipole_rs, "orient_detailed", orient_detailed)
    return calls


def hint_lines(err):
    return [line for line in err.splitlines() if "hint:" in line]


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_default_output_keeps_every_dimension_and_uses_up(tmp_path, fake_orient, capsys,
                                                              suffix):
    source = tmp_path / ("tile" + suffix)
    original = make_las(source, n=120, compress=suffix == ".laz")
    assert cli.main([str(source), "--no-network"]) == 0
    (kwargs,) = fake_orient
    np.testing.assert_array_equal(kwargs["up"], [0, 0, 1])
    assert "viewpoint" not in kwargs
    (line,) = hint_lines(capsys.readouterr().err)
    assert "up (0, 0, 1)" in line and "--no-hints" in line
    target = tmp_path / ("tile.oriented" + suffix)
    assert sorted(os.listdir(tmp_path)) == sorted([source.name, target.name])
    back = laspy.read(target)
    assert back.header.point_count == 120
    assert back.header.are_points_compressed == (suffix == ".laz")
    for name in original.point_format.dimension_names:
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(original[name]))
    np.testing.assert_array_equal(back.NormalZ, np.ones(120, np.float32))
    np.testing.assert_array_equal(back.NormalX, np.zeros(120, np.float32))


def test_pcd_viewpoint_is_the_hint_and_the_frame_is_written_back(tmp_path, fake_orient, capsys):
    source = tmp_path / "frame.pcd"
    source.write_bytes(pcd_bytes(organised_fields(), "binary_compressed", height=2,
                                 viewpoint="0.5 -1 2 1 0 0 0"))
    assert cli.main([str(source), "--no-network"]) == 0
    (kwargs,) = fake_orient
    np.testing.assert_array_equal(kwargs["viewpoint"], [0.5, -1, 2])
    assert "up" not in kwargs
    (line,) = hint_lines(capsys.readouterr().err)
    assert "viewpoint (0.5, -1, 2) from the file's VIEWPOINT" in line
    target = tmp_path / "frame.oriented.pcd"
    text = target.read_bytes()
    assert b"WIDTH 4\nHEIGHT 2\n" in text and b"VIEWPOINT 0.5 -1 2 1 0 0 0\n" in text
    back = read_point_cloud(target)
    assert back.format == "pcd-binary_compressed" and len(back) == 5
    np.testing.assert_array_equal(back.normals, np.tile([0, 0, 1], (5, 1)))
    np.testing.assert_array_equal(back.properties["rgba"], [0, 1000, 3000, 4000, 6000])


def test_no_hints_and_quiet(tmp_path, fake_orient, capsys):
    source = tmp_path / "frame.pcd"
    source.write_bytes(pcd_bytes(FIELDS, "ascii"))
    assert cli.main([str(source), "--no-network", "--no-hints"]) == 0
    assert "viewpoint" not in fake_orient[0] and "up" not in fake_orient[0]
    assert hint_lines(capsys.readouterr().err) == ["[dipole-rs] hint: none (--no-hints)"]
    assert cli.main([str(source), "--no-network", "--quiet", "-o", str(tmp_path / "q.pcd")]) == 0
    np.testing.assert_array_equal(fake_orient[1]["viewpoint"], [1, 2, 3])
    assert capsys.readouterr().err == ""
    assert read_point_cloud(tmp_path / "q.pcd").format == "pcd-ascii"


def test_flags_give_and_replace_hints(tmp_path, fake_orient, capsys):
    source = tmp_path / "tile.las"
    make_las(source, n=40)
    assert cli.main([str(source), "--no-network", "--viewpoint", "1", "2", "300",
                     "--up", "0", "1", "0"]) == 0
    np.testing.assert_array_equal(fake_orient[0]["viewpoint"], [1, 2, 300])
    np.testing.assert_array_equal(fake_orient[0]["up"], [0, 1, 0])
    (line,) = hint_lines(capsys.readouterr().err)
    assert "from --viewpoint" in line and "from --up" in line and "--no-hints" not in line
    # a flag with --no-hints: the flag is used, the file's up is not
    assert cli.main([str(source), "--no-network", "--no-hints", "--viewpoint", "0", "0", "9",
                     "--overwrite", "-o", str(tmp_path / "tile.oriented.las")]) == 0
    assert "up" not in fake_orient[1]
    np.testing.assert_array_equal(fake_orient[1]["viewpoint"], [0, 0, 9])


@pytest.mark.parametrize("args,message", [
    (["--up", "0", "0", "0"], "--up must not be the zero vector"),
    (["--viewpoint", "nan", "0", "0"], "must be finite"),
])
def test_bad_hint_flags(tmp_path, fake_orient, capsys, args, message):
    source = tmp_path / "c.xyz"
    source.write_text("0 0 0\n1 0 0\n0 1 0\n1 1 1\n")
    assert cli.main([str(source), "--no-network", *args]) == 2
    assert message in capsys.readouterr().err
    assert not fake_orient
    assert os.listdir(tmp_path) == ["c.xyz"]


def test_e57_scan_origins_per_point_and_e57_output(tmp_path, fake_orient, capsys):
    source = tmp_path / "site.e57"
    make_e57(source, [((1, 2, 3), (1, 0, 0, 0)), ((-5, 0, 2), (1, 0, 0, 0))])
    assert cli.main([str(source), "--no-network"]) == 0
    viewpoints = fake_orient[0]["viewpoint"]
    assert viewpoints.shape == (81, 3)
    np.testing.assert_array_equal(viewpoints[0], [1, 2, 3])
    np.testing.assert_array_equal(viewpoints[-1], [-5, 0, 2])
    assert "per-point viewpoints from the file's 2 scan origins" in capsys.readouterr().err
    back = read_point_cloud(tmp_path / "site.oriented.e57")
    assert len(back) == 81 and {"intensity", "red", "scan_index"} <= set(back.properties)
    np.testing.assert_array_equal(back.viewpoints, viewpoints)
    np.testing.assert_allclose(back.normals, np.tile([0, 0, 1], (81, 1)), atol=1e-7)


def test_output_extension_chooses_the_format(tmp_path, fake_orient):
    source = tmp_path / "tile.las"
    make_las(source, n=50)
    for name, fmt in (("o.pcd", "pcd-binary"), ("o.npz", "npz"), ("o.ply",
                                                                  "ply-binary_little_endian"),
                      ("o.laz", "laz"), ("o.e57", "e57")):
        assert cli.main([str(source), "--no-network", "-q", "-o", str(tmp_path / name)]) == 0
        back = read_point_cloud(tmp_path / name)
        assert back.format == fmt and len(back) == 50
        np.testing.assert_array_equal(back.normals, np.tile([0, 0, 1], (50, 1)))
        assert ("gps_time" in back.properties) == (fmt != "e57")  # E57 has no such field
        # the normals are written once, under the target format's names
        assert ("NormalX" in back.properties) == (fmt == "laz")
    # LAS coordinates survive a PCD detour at float64
    np.testing.assert_array_equal(read_point_cloud(tmp_path / "o.pcd").points,
                                  read_point_cloud(source).points)


@pytest.mark.parametrize(("name", "message"), [
    ("o.foo", "output .*o.foo has extension '.foo', which names no format: end it in .ply, .xyz"),
    ("o", "output .*o has no extension, which names no format"),
    ("o.ptx", "would be PTX, which is read only"),
])
def test_an_output_name_that_names_no_format_is_refused(tmp_path, fake_orient, capsys, name, message):
    # A mistyped extension had been written as binary PLY under that name.
    source = tmp_path / "ball.ply"
    write_point_cloud(source, np.random.default_rng(0).normal(size=(20, 3)), None)
    assert cli.main([str(source), "--no-network", "-q", "-o", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(message, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ball.ply"]


@pytest.mark.parametrize("suffix", [".xyz", ".txt", ".asc"])
def test_text_output_names_give_xyz_text(tmp_path, fake_orient, suffix):
    # CloudCompare exports ASCII clouds as .txt or .asc: those names get text, not binary PLY.
    source = tmp_path / "ball.ply"
    write_point_cloud(source, np.random.default_rng(0).normal(size=(20, 3)), None)
    target = tmp_path / f"o{suffix}"
    assert cli.main([str(source), "--no-network", "-q", "-o", str(target)]) == 0
    rows = np.loadtxt(target)
    assert rows.shape == (20, 6)
    np.testing.assert_allclose(rows[:, :3], read_point_cloud(source).points, rtol=1e-6)
    np.testing.assert_array_equal(rows[:, 3:], np.tile([0, 0, 1], (20, 1)))
    assert read_point_cloud(target).format == "xyz"


def test_las_named_xyz_and_ply_input_unchanged(tmp_path, fake_orient, capsys):
    source = tmp_path / "tile.xyz"
    make_las(source, n=30)
    assert cli.main([str(source), "--no-network"]) == 0
    assert laspy.read(tmp_path / "tile.oriented.las").header.point_count == 30
    capsys.readouterr()
    ply = tmp_path / "ball.ply"
    write_point_cloud(ply, np.random.default_rng(0).normal(size=(20, 3)), None)
    assert cli.main([str(ply), "--no-network"]) == 0
    assert hint_lines(capsys.readouterr().err) == []  # no context, no hint line
    assert "viewpoint" not in fake_orient[-1] and "up" not in fake_orient[-1]
    assert (tmp_path / "ball.oriented.ply").exists()


def test_keep_normals_from_a_las_file(tmp_path, fake_orient, capsys):
    source = tmp_path / "tile.las"
    make_las(source, n=20)
    assert cli.main([str(source), "--no-network", "--normals", "keep"]) == 2
    assert "has no NormalX, NormalY, NormalZ properties" in capsys.readouterr().err


# ---------------------------------------------------------------- end to end, the real orient

needs_hints = pytest.mark.skipif(
    "viewpoint" not in inspect.signature(dipole_rs.orient).parameters,
    reason="dipole_rs.orient takes no viewpoint/up yet")


@needs_hints
def test_real_las_end_to_end_faces_up(tmp_path):
    source = tmp_path / "autzen_crop.las"
    source.write_bytes((REAL / "autzen_crop.las").read_bytes())
    assert cli.main([str(source), "--no-network", "-q"]) == 0
    original = laspy.read(source)
    back = laspy.read(tmp_path / "autzen_crop.oriented.las")
    assert back.header.point_count == original.header.point_count
    for name in original.point_format.dimension_names:
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(original[name]))
    normals = np.column_stack([back.NormalX, back.NormalY, back.NormalZ])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    flat = np.abs(normals[:, 2]) > np.cos(np.radians(45))  # judged: near-vertical normals
    assert flat.mean() > 0.5
    assert (normals[flat, 2] > 0).mean() >= 0.99


@needs_hints
def test_real_pcd_end_to_end_faces_the_camera(tmp_path):
    source = tmp_path / "table_crop.pcd"
    source.write_bytes((REAL / "table_crop.pcd").read_bytes())
    assert cli.main([str(source), "--no-network", "-q"]) == 0
    back = read_point_cloud(tmp_path / "table_crop.oriented.pcd")
    assert len(back) == 17453 and back.meta["pcd"]["height"] == 120
    rays = back.viewpoint - back.points
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cosine = np.sum(back.normals * rays, axis=1)
    judged = np.abs(cosine) > np.cos(np.radians(70))
    assert judged.mean() > 0.5
    assert (cosine[judged] > 0).mean() >= 0.99

"""CLI --min-confidence: the points whose sign is doubtful are left out of the written cloud."""

from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pytest
from test_io_formats import make_las

import dipole_rs
from dipole_rs import cli
from dipole_rs.io import read_point_cloud, write_point_cloud

REAL = Path(__file__).resolve().parents[1] / "data" / "real"


@pytest.fixture
def graded_orient(monkeypatch):
    """dipole_rs.orient_detailed replaced: every normal +z, confidence rising from 0 to 1 over
    the points in input order (so which points a threshold keeps is known)."""
    def orient_detailed(points, normals=None, **kwargs):
        normals = np.tile(np.float32([0, 0, 1]), (len(points), 1))
        confidence = np.linspace(0.0, 1.0, len(points)).astype(np.float32)
        return dipole_rs.Orientation(normals, confidence, k=20)

    monkeypatch.setattr(dipole_rs, "orient_detailed", orient_detailed)


def cloud_file(tmp_path, n=101):
    rng = np.random.default_rng(4)
    points = rng.normal(size=(n, 3))
    properties = {"intensity": np.arange(n, dtype=np.uint16), "label": rng.integers(-5, 5, n).astype(np.int32)}
    path = tmp_path / "in.ply"
    write_point_cloud(path, points, None, properties)
    return path, points, properties


def test_the_points_below_the_threshold_are_left_out(tmp_path, graded_orient, capsys):
    path, points, properties = cloud_file(tmp_path)
    out, report_path = tmp_path / "out.ply", tmp_path / "report.json"
    assert cli.main([str(path), "-o", str(out), "--min-confidence", "0.75", "--confidence",
                     "--json", str(report_path)]) == 0
    keep = np.linspace(0.0, 1.0, 101).astype(np.float32) >= 0.75
    back = read_point_cloud(out)
    assert len(back) == keep.sum() == 26
    np.testing.assert_array_equal(back.points, points[keep])
    for name, values in properties.items():
        np.testing.assert_array_equal(back.properties[name], values[keep])
    assert back.properties["orientation_confidence"].min() >= 0.75
    np.testing.assert_array_equal(back.normals, np.tile([0.0, 0.0, 1.0], (26, 1)))
    assert "wrote 26 points of 101 (75 below confidence 0.75 left out)" in capsys.readouterr().err
    report = json.loads(report_path.read_text())
    assert report["output"]["min_confidence"] == 0.75 and report["output"]["points"] == 26
    assert report["input"]["points"] == 101
    assert report["confidence"]["min"] == 0.0  # the summary is of every point


def test_without_the_flag_every_point_is_written(tmp_path, graded_orient):
    path, _, _ = cloud_file(tmp_path)
    report_path = tmp_path / "report.json"
    assert cli.main([str(path), "-o", str(tmp_path / "out.ply"), "--json", str(report_path), "-q"]) == 0
    assert len(read_point_cloud(tmp_path / "out.ply")) == 101
    report = json.loads(report_path.read_text())
    assert report["output"]["min_confidence"] is None and report["output"]["points"] == 101


def test_a_las_subset_keeps_its_header(tmp_path, graded_orient):
    source = tmp_path / "in.las"
    original = make_las(source, n=200)
    out = tmp_path / "out.las"
    assert cli.main([str(source), "-o", str(out), "--min-confidence", "0.5", "-q"]) == 0
    keep = np.linspace(0.0, 1.0, 200).astype(np.float32) >= 0.5
    back = laspy.read(out)
    assert back.header.point_count == keep.sum()
    assert any(v.user_id == "dipole-test" for v in back.header.vlrs)
    for name in ("X", "Y", "Z", "gps_time", "intensity", "red"):
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(original[name])[keep])
    np.testing.assert_array_equal(back.reflectance, original.reflectance[keep])


def test_the_mesh_and_preview_inputs_are_every_point(tmp_path, graded_orient, monkeypatch):
    seen = {}

    def extras(args, points, normals, progress, confidence=None, hints=None, vertical=None):
        seen.update(points=len(points), confidence=len(confidence))
        return {}

    monkeypatch.setattr(cli, "_write_extras", extras)
    path, _, _ = cloud_file(tmp_path)
    assert cli.main([str(path), "-o", str(tmp_path / "out.ply"), "--min-confidence", "0.9", "-q"]) == 0
    assert seen == {"points": 101, "confidence": 101}


@pytest.mark.parametrize("value", ["1.5", "-0.1", "nan"])
def test_a_threshold_outside_0_1_is_refused(tmp_path, graded_orient, capsys, value):
    path, _, _ = cloud_file(tmp_path)
    out = tmp_path / "out.ply"
    assert cli.main([str(path), "-o", str(out), f"--min-confidence={value}"]) == 2
    assert "--min-confidence must be in 0-1" in capsys.readouterr().err
    assert not out.exists()


def test_a_threshold_that_leaves_nothing_writes_nothing(tmp_path, monkeypatch, capsys):
    def orient_detailed(points, normals=None, **kwargs):
        return dipole_rs.Orientation(np.tile(np.float32([0, 0, 1]), (len(points), 1)),
                                     np.full(len(points), 0.4, np.float32), k=20)

    monkeypatch.setattr(dipole_rs, "orient_detailed", orient_detailed)
    path, _, _ = cloud_file(tmp_path)
    out = tmp_path / "out.ply"
    assert cli.main([str(path), "-o", str(out), "--min-confidence", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "leaves no point" in err and "0.400" in err and "nothing was written" in err
    assert not out.exists()


def test_an_organised_frame_keeps_its_size_and_the_doubtful_points_become_nan(tmp_path):
    source = tmp_path / "table_crop.pcd"
    source.write_bytes((REAL / "table_crop.pcd").read_bytes())
    everything, kept = tmp_path / "all.pcd", tmp_path / "sure.pcd"
    assert cli.main([str(source), "-o", str(everything), "--no-network", "--confidence", "-q"]) == 0
    assert cli.main([str(source), "-o", str(kept), "--no-network", "--min-confidence", "0.9", "-q"]) == 0
    full, sure = read_point_cloud(everything), read_point_cloud(kept)
    assert sure.meta["pcd"]["height"] == full.meta["pcd"]["height"] == 120
    assert sure.meta["pcd"]["width"] == full.meta["pcd"]["width"]
    confidence = full.properties["orientation_confidence"]
    chosen = confidence >= 0.9
    assert 0 < chosen.sum() < len(full) and len(sure) == chosen.sum()
    # the same pixels, points and normals as the full run's confident ones (deterministic)
    np.testing.assert_array_equal(sure.meta["pcd"]["kept"], full.meta["pcd"]["kept"][chosen])
    np.testing.assert_array_equal(sure.points, full.points[chosen])
    np.testing.assert_array_equal(sure.normals, full.normals[chosen])
    rows = sure.meta["pcd"]["rows"]
    assert np.isnan(rows["x"]).sum() == len(rows) - chosen.sum()

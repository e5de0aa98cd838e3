"""CLI: --json report, --confidence property, --reference."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import dipole_rs
from dipole_rs import cli
from dipole_rs.io import read_point_cloud, write_point_cloud
from conftest import fibonacci_sphere


@pytest.fixture
def ball(tmp_path):
    points, _ = fibonacci_sphere(1500, radius=2.0)
    path = tmp_path / "ball.ply"
    write_point_cloud(path, points, None)
    return path


def test_json_report(ball, tmp_path):
    report_path = tmp_path / "report.json"
    assert cli.main([str(ball), "--no-network", "--json", str(report_path), "-q"]) == 0
    report = json.loads(report_path.read_text())
    assert report["version"] == dipole_rs.__version__
    assert report["model_version"]
    assert report["input"] == {"path": str(ball), "format": "ply-binary_little_endian", "points": 1500}
    assert report["k"] == 15 and report["options"]["network"] is False  # auto_k: 1500 points / 100
    assert report["options"]["refine"] is True
    assert report["hints"] == {}
    assert report["counts"]["points"] == 1500 and report["counts"]["patches"] > 1
    assert {"prepare", "coherence", "propagation", "refine", "confidence"} <= set(report["timings"]["stages"])
    assert {"read", "write"} <= set(report["timings"]["cli"])
    summary = report["confidence"]
    assert 0.5 < summary["mean"] <= 1 and summary["share_at_least_0.9"] > 0.9
    assert report["output"]["confidence_property"] is None
    # The file itself has no confidence column unless asked.
    assert "orientation_confidence" not in read_point_cloud(ball.with_name("ball.oriented.ply")).properties


def test_json_report_describes_the_mesh_and_the_preview(ball, tmp_path):
    pytest.importorskip("pymeshlab")
    pytest.importorskip("matplotlib")
    import trimesh

    report_path, mesh_path, preview_path = tmp_path / "r.json", tmp_path / "ball.mesh.ply", tmp_path / "ball.png"
    assert cli.main([str(ball), "--no-network", "--mesh", str(mesh_path), "--preview", str(preview_path),
                     "--json", str(report_path), "-q"]) == 0
    report = json.loads(report_path.read_text())
    mesh = trimesh.load(mesh_path, process=False)
    assert report["mesh"]["path"] == str(mesh_path)
    assert (report["mesh"]["vertices"], report["mesh"]["faces"]) == (len(mesh.vertices), len(mesh.faces))
    assert report["mesh"]["poisson_depth"] >= 2 and report["mesh"]["poisson_point_weight"] > 0
    assert set(cli.MESH_REPORT) <= set(report["mesh"])
    # No hint: the default views along the axes.
    assert report["preview"] == {"path": str(preview_path), "views": ["front", "side", "top", "oblique"],
                                 "cut_at": None, "drawn": 1500, "low_confidence": report["preview"]["low_confidence"]}
    # A viewpoint oriented it, inside: the axis views, cut at it (the frame test of
    # test_preview.py has the views from a camera).
    assert cli.main([str(ball), "--no-network", "--viewpoint", "0", "0", "0", "--preview", str(preview_path),
                     "--json", str(report_path), "-q"]) == 0
    report = json.loads(report_path.read_text())
    assert report["preview"]["views"] == ["panorama", "front", "back", "side"]
    assert report["preview"]["cut_at"] == [0.0, 0.0, 0.0]
    assert "mesh" not in report


def test_json_report_names_the_hints(tmp_path):
    points, truth = fibonacci_sphere(1500)
    path = tmp_path / "ball.ply"
    write_point_cloud(path, points, None)
    report_path = tmp_path / "r.json"
    assert cli.main([str(path), "--no-network", "--viewpoint", "0", "0", "0", "--json", str(report_path), "-q"]) == 0
    report = json.loads(report_path.read_text())
    assert report["hints"] == {"viewpoint": [0.0, 0.0, 0.0]}
    assert report["counts"]["anchored_patches"] > 0
    oriented = read_point_cloud(path.with_name("ball.oriented.ply"))
    assert np.mean(np.einsum("ij,ij->i", oriented.normals, truth) < 0) > 0.99  # faces the inside scanner


def test_confidence_property_is_written(ball, tmp_path):
    out = tmp_path / "out.ply"
    assert cli.main([str(ball), "-o", str(out), "--no-network", "--confidence", "-q"]) == 0
    cloud = read_point_cloud(out)
    confidence = cloud.properties["orientation_confidence"]
    assert confidence.dtype == np.float32 and confidence.shape == (1500,)
    assert np.all((confidence >= 0) & (confidence <= 1)) and confidence.mean() > 0.9


@pytest.mark.parametrize("name", ["out.xyz", "out.txt", "out.npy", "out.e57"])
def test_confidence_into_a_format_without_properties_is_refused(ball, tmp_path, capsys, name):
    # XYZ text, NPY and E57 have nowhere to put it: said before any work, nothing written.
    out = tmp_path / name
    assert cli.main([str(ball), "-o", str(out), "--no-network", "--confidence", "-q"]) == 2
    err = capsys.readouterr().err
    assert "--confidence" in err and "PLY, LAS/LAZ, PCD or NPZ" in err
    assert not out.exists()


def test_reference_orients_like_it(ball, tmp_path):
    points, truth = fibonacci_sphere(3000, radius=2.0)
    reference = tmp_path / "ref.ply"
    write_point_cloud(reference, points, -truth)  # an inward reference
    out = tmp_path / "out.ply"
    assert cli.main([str(ball), "-o", str(out), "--no-network", "--reference", str(reference), "-q"]) == 0
    cloud = read_point_cloud(out)
    assert np.mean(np.einsum("ij,ij->i", cloud.normals, cloud.points) < 0) > 0.99


def test_reference_errors(ball, tmp_path, capsys):
    no_normals = tmp_path / "bare.ply"
    write_point_cloud(no_normals, fibonacci_sphere(100)[0], None)
    assert cli.main([str(ball), "--no-network", "--reference", str(no_normals)]) == 2
    assert "has no normals" in capsys.readouterr().err
    assert cli.main([str(ball), "--no-network", "--reference", str(tmp_path / "missing.ply")]) == 2
    assert "--reference file not found" in capsys.readouterr().err
    assert cli.main([str(ball), "--no-network", "--json", str(tmp_path / "no" / "r.json")]) == 2
    err = capsys.readouterr().err
    assert "--json directory does not exist" in err and "prepare" not in err
    assert sorted(os.listdir(tmp_path)) == ["ball.ply", "bare.ply"]


def write_strip_las(path, with_records=True):
    import laspy

    from dipole_rs import captures

    scene = captures.airborne_scene(seed=5, size=(50.0, 30.0), n_buildings=2, n_trees=4)
    cap = captures.airborne_scan(scene, seed=5, altitude=60.0, anisotropy=3.0)
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales = [0.001, 0.001, 0.001]
    header.offsets = cap.points.min(axis=0)
    las = laspy.LasData(header)
    las.x, las.y, las.z = cap.points.T
    if with_records:
        las.gps_time = cap.gps_time
        las.scan_angle_rank = np.round(cap.scan_angle).astype(np.int8)
        las.scan_direction_flag = cap.scan_direction.astype(np.uint8)
    las.write(str(path))
    return cap


def test_las_scan_records_give_per_point_viewpoints(tmp_path, capsys):
    from dipole_rs import captures

    source = tmp_path / "strip.las"
    cap = write_strip_las(source)
    report = tmp_path / "r.json"
    assert cli.main([str(source), "--no-network", "--json", str(report)]) == 0
    err = capsys.readouterr().err
    assert "sensor positions from the scan records of 1 flight line" in err
    assert json.loads(report.read_text())["hints"] == {"viewpoint": "per point", "up": [0.0, 0.0, 1.0]}
    oriented = read_point_cloud(tmp_path / "strip.oriented.las")
    assert captures.judged_score(oriented.normals, cap.normals, None, oriented.points, "aerial")["outward"] > 0.99


def test_las_without_scan_records_uses_up_only(tmp_path, capsys):
    source = tmp_path / "strip.las"
    write_strip_las(source, with_records=False)
    assert cli.main([str(source), "--no-network", "-q", "--json", str(tmp_path / "r.json")]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["hints"] == {"up": [0.0, 0.0, 1.0]}


def test_a_default_pcd_viewpoint_that_saw_nothing_is_ignored(tmp_path, capsys):
    # PCL writes VIEWPOINT 0 0 0 into every cloud; a closed object away from the origin was not
    # seen from there, and orienting it towards the origin would turn its far side inward.
    points, truth = fibonacci_sphere(3000)
    source = tmp_path / "ball.pcd"
    write_point_cloud(source, points + [0.0, 0.0, 3.0], None)
    assert read_point_cloud(source).viewpoint is not None
    assert cli.main([str(source), "--no-network"]) == 0
    err = capsys.readouterr().err
    assert "hint: viewpoint" in err and "hint ignored: viewpoint" in err
    oriented = read_point_cloud(tmp_path / "ball.oriented.pcd")
    assert np.mean(np.einsum("ij,ij->i", oriented.normals, truth) > 0) > 0.99


def test_an_implied_hint_is_said_and_a_given_one_overrules_it(tmp_path, capsys):
    from dipole_rs import captures

    scan = captures.terrestrial_scan(captures.room_scene(seed=3), (0.3, -0.2, 1.5), step_deg=2.0, seed=3)
    path = tmp_path / "room.ply"
    write_point_cloud(path, scan.points, None)
    out = tmp_path / "out.ply"
    assert cli.main([str(path), "-o", str(out), "--no-network"]) == 0
    err = capsys.readouterr().err
    assert "hint implied by the cloud's geometry: viewpoint (0, 0, 0)" in err
    oriented = read_point_cloud(out).normals
    assert np.mean(np.einsum("ij,ij->i", oriented, scan.normals) > 0) > 0.99  # facing the scanner
    # a viewpoint given: nothing is implied, and the given one decides
    assert cli.main([str(path), "-o", str(out), "--no-network", "--viewpoint", "0", "0", "0"]) == 0
    assert "hint implied" not in capsys.readouterr().err
    # --no-hints: none from the file, none implied either
    assert cli.main([str(path), "-o", str(out), "--no-network", "--no-hints"]) == 0
    assert "hint implied" not in capsys.readouterr().err
    assert np.mean(np.einsum("ij,ij->i", read_point_cloud(out).normals, scan.normals) > 0) < 0.1  # inside out

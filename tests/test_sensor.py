"""Sensor positions recovered from the data: a frame's camera, an airborne strip's trajectory."""

import numpy as np
import pytest

from dipole_rs import captures as C
from dipole_rs import estimate_normals
from dipole_rs.sensor import estimate_viewpoint, orient_towards, viewpoints_from_scanlines
from conftest import MESHES


@pytest.fixture(scope="module")
def frame():
    scene = C.tabletop_scene(objects=("spot", "bumpy-cube", "fandisk"), mesh_dir=MESHES, seed=1)
    camera = scene.camera(width=120, height=90, focal=100.0)
    return C.depth_frame(scene, camera, seed=1)


def test_estimate_viewpoint_recovers_the_camera(frame):
    normals = estimate_normals(frame.points, k=20, method="pca")
    centre = estimate_viewpoint(frame.points, normals)
    distance = np.linalg.norm(frame.points - frame.sensor, axis=1).mean()
    assert np.linalg.norm(centre - frame.sensor) < 0.25 * distance
    # as a hint it orients the frame as well as the true camera does
    by_estimate = C.truth_score(orient_towards(frame.points, normals, centre), frame)["outward"]
    by_truth = C.truth_score(orient_towards(frame.points, normals, frame.sensor), frame)["outward"]
    assert by_estimate > by_truth - 0.01 and by_estimate > 0.9


def test_estimate_viewpoint_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 50"):
        estimate_viewpoint(np.zeros((10, 3)), np.ones((10, 3)))
    with pytest.raises(ValueError, match="rows"):
        estimate_viewpoint(np.zeros((100, 3)), np.ones((90, 3)))


def test_orient_towards_faces_the_viewpoint():
    rng = np.random.default_rng(0)
    points, normals = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    out = orient_towards(points, normals, (0.0, 0.0, 10.0))
    assert np.all(np.einsum("ij,ij->i", out, np.array([0, 0, 10.0]) - points) >= 0)
    assert np.allclose(np.abs(out), np.abs(normals))
    with pytest.raises(ValueError, match="viewpoints"):
        orient_towards(points, normals, np.zeros((3, 3)))


@pytest.mark.parametrize("anisotropy", [2.0, 5.0])
def test_scanline_trajectory_is_recovered(anisotropy):
    scene = C.airborne_scene(seed=4, size=(60.0, 40.0), n_buildings=3, n_trees=6)
    cap = C.airborne_scan(scene, seed=4, altitude=80.0, anisotropy=anisotropy)
    # LAS 1.2 stores whole degrees
    recovered = viewpoints_from_scanlines(cap.points, cap.gps_time, np.round(cap.scan_angle), cap.scan_direction)
    error = np.linalg.norm(recovered - cap.sensor, axis=1)
    assert np.median(error) < 0.01 * 80.0 and error.max() < 0.05 * 80.0
    # shuffled input: same positions, input order
    perm = np.random.default_rng(0).permutation(len(cap))
    again = viewpoints_from_scanlines(cap.points[perm], cap.gps_time[perm], np.round(cap.scan_angle[perm]),
                                      cap.scan_direction[perm])
    assert np.allclose(again, recovered[perm])


def test_scanlines_need_records_of_a_strip():
    points = np.random.default_rng(0).random((100, 3))
    with pytest.raises(ValueError, match="usable sweeps"):
        viewpoints_from_scanlines(points, np.arange(100.0), np.zeros(100), np.zeros(100))
    with pytest.raises(ValueError, match="gps_time"):
        viewpoints_from_scanlines(points, np.arange(99.0), np.zeros(100), np.zeros(100))


def test_scanline_normals_survive_anisotropic_scanlines():
    from dipole_rs.sensor import scanline_normals

    scene = C.airborne_scene(seed=5, size=(50.0, 30.0), n_buildings=2, n_trees=0)
    cap = C.airborne_scan(scene, seed=5, altitude=50.0, anisotropy=8.0)
    off = lambda n: np.mean(np.abs(np.einsum("ij,ij->i", n, cap.normals)) < np.cos(np.radians(30)))  # noqa: E731
    plain = estimate_normals(cap.points, k=20, method="pca")
    fixed = scanline_normals(cap.points)
    # where the 20 nearest neighbours lie on one scanline, a plain fit is ill-posed
    assert off(fixed) < 0.015
    assert off(fixed) < off(plain) / 2
    with pytest.raises(ValueError, match="k_wide"):
        scanline_normals(cap.points, k=20, k_wide=10)

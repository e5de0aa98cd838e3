"""Single-view frames in world coordinates imply their camera (`hints.implied`, case 3); clouds
sampled from meshes do not."""

from pathlib import Path

import numpy as np
import pytest

import dipole_rs
from dipole_rs import _core, captures, hints
from dipole_rs.sampling import load_mesh, sample_cloud
from dipole_rs.sensor import estimate_viewpoint

MESHES = Path(__file__).resolve().parent.parent / "data" / "meshes"


@pytest.fixture(scope="module")
def world_frame():
    """A 320x240 table-top frame, in the scene's coordinates (the origin inside the cloud)."""
    scene = captures.tabletop_scene(objects=("3holes", "decimated-knight", "screwdriver", "spot", "cow"), seed=2,
                                    mesh_dir=MESHES)
    camera = scene.camera(width=320, height=240, focal=262.5, azimuth_deg=-65.0)
    return captures.depth_frame(scene, camera, seed=0)


def implied_inputs(points):
    """What the pipeline hands `hints.implied`: the network-free patch normals, labels, areas."""
    cloud = _core.prepare(points, None, k=dipole_rs.auto_k(points), method="jet", grid=0, min_patch_size=15,
                          patch_size=30)
    return cloud.coherent_patches(), cloud.labels, cloud.areas


def test_a_world_frame_implies_its_camera(world_frame):
    points = world_frame.points
    lower, upper = points.min(axis=0), points.max(axis=0)
    assert np.all(lower < 0) and np.all(upper > 0)  # the origin test cannot decide it
    normals, labels, areas = implied_inputs(points)
    # without the capture's density (a sample of the whole cloud) no centre is fitted
    assert hints.implied(points, normals, labels, areas) is None
    implied = hints.implied(points, normals, labels, areas, sample=(points, normals))
    assert implied is not None and implied[0] == "viewpoint"
    distance = np.linalg.norm(points - world_frame.sensor, axis=1).mean()
    assert np.linalg.norm(implied[1] - world_frame.sensor) <= 0.15 * distance
    again = hints.implied(points, normals, labels, areas, sample=(points, normals))
    np.testing.assert_array_equal(again[1], implied[1])  # deterministic
    stats = hints.frame_statistics(points, normals, labels, areas)
    assert stats["irregularity"] <= hints.FRAME_IRREGULARITY and stats["hidden"] <= hints.FRAME_HIDDEN


def test_a_world_frame_faces_its_camera_without_hints(world_frame):
    result = dipole_rs.orient_detailed(world_frame.points, network=False)
    assert "viewpoint" in result.stats["implied_hint"]
    score = captures.judged_score(np.asarray(result.normals, dtype=np.float64), world_frame.normals,
                                  world_frame.sensor, world_frame.points, "rgbd")
    assert score["outward"] >= 0.97


@pytest.mark.parametrize("mesh, noise, density_ratio", [("spot", 0.0, 1.0), ("face", 0.003, 10.0)])
def test_mesh_clouds_imply_no_viewpoint(mesh, noise, density_ratio, monkeypatch):
    # A closed mesh and an open one (noisy, tenfold density change: the density fit explains
    # part of that): random samples are no lattice of rays, whatever centre is fitted.
    points, _ = sample_cloud(load_mesh(MESHES / f"{mesh}.obj"), 6000, noise=noise, density_ratio=density_ratio, seed=3)
    centred = points - points.mean(axis=0)  # the origin inside: only a fitted centre could decide
    normals, labels, areas = implied_inputs(centred)
    implied = hints.implied(centred, normals, labels, areas, sample=(centred, normals))
    assert implied is None or implied[0] == "up"
    # both lattice tests reject them: the cheap one in space, and the one in angle at the
    # fitted centre (run here with the first one off)
    assert hints.frame_statistics(centred, normals, labels, areas)["spatial_irregularity"] > hints.FRAME_PRETEST_IRREGULARITY
    monkeypatch.setattr(hints, "FRAME_PRETEST_IRREGULARITY", np.inf)
    stats = hints.frame_statistics(centred, normals, labels, areas)
    assert stats["half_angle"] > hints.FRAME_HALF_ANGLE or stats["irregularity"] > hints.FRAME_IRREGULARITY


def test_estimate_viewpoint_checks_max_points():
    points = np.random.default_rng(0).normal(size=(100, 3))
    with pytest.raises(ValueError, match="max_points"):
        estimate_viewpoint(points, points, max_points=10)


def test_a_height_field_seen_from_below_faces_its_camera_not_up(world_frame):
    # The table of the frame, turned upside down (180 degrees about x): a height field whose
    # camera looks up at it, where the height-field rule (up = +z) would turn every normal
    # away from the camera.
    keep = (world_frame.labels == 2) & ~world_frame.outlier
    turn = np.diag([1.0, -1.0, -1.0])
    points, truth, sensor = world_frame.points[keep] @ turn, world_frame.normals[keep] @ turn, world_frame.sensor @ turn
    normals, labels, areas = implied_inputs(points)
    agreement, coverage = hints._patch_agreement(normals[:, 2], labels, areas)
    assert coverage >= hints.IMPLIED_COVERAGE and agreement >= hints.IMPLIED_AGREEMENT  # it is a height field
    assert hints.implied(points, normals, labels, areas)[0] == "up"  # what the rule alone says
    name, centre = hints.implied(points, normals, labels, areas, sample=(points, normals))
    assert name == "viewpoint"
    result = dipole_rs.orient(points, network=False, viewpoint=centre)
    score = captures.judged_score(np.asarray(result, dtype=np.float64), truth, sensor, points, "rgbd")
    assert score["outward"] >= 0.97


def latlong_ellipsoid(axes=(2.0, 1.0, 0.5), n_azimuth=120, n_elevation=60):
    """An ellipsoid centred on the origin, sampled on a latitude-longitude grid: rays on a
    lattice from the origin, spaced wider where the surface is farther, as a scan's."""
    azimuth, elevation = np.meshgrid(np.linspace(0, 2 * np.pi, n_azimuth, endpoint=False),
                                     np.linspace(-np.pi / 2, np.pi / 2, n_elevation + 2)[1:-1])
    unit = np.c_[(np.cos(elevation) * np.cos(azimuth)).ravel(), (np.cos(elevation) * np.sin(azimuth)).ravel(),
                 np.sin(elevation).ravel()]
    normals = unit / np.asarray(axes)
    return unit * np.asarray(axes), normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_a_room_scanned_from_inside_faces_its_scanner():
    # In the scanner's coordinates a room scan is closed (its surfaces would face away from the
    # scanner, outward of the room's air), but its rays, spacing and occlusion edges show it.
    scan = captures.terrestrial_scan(captures.room_scene(seed=1), (-1.5, 1.0, 1.2), step_deg=2.0, seed=1)
    result = dipole_rs.orient_detailed(scan.points)
    assert result.stats["implied_hint"] == {"viewpoint": [0.0, 0.0, 0.0]}
    assert captures.judged_score(result.normals, scan.normals, scan.sensor, scan.points, "rgbd")["outward"] > 0.99
    stats = hints.scan_statistics(scan.points, scan.normals, np.zeros(len(scan), int), np.ones(len(scan)))
    assert stats["irregularity"] < hints.FRAME_IRREGULARITY and stats["density_slope"] > 1.0
    assert stats["occlusion_edges"] > 5 * hints.SCAN_MIN_EDGES
    # The tests are scale-free (millimetres, or coordinates near the float limits).
    for scale in (1e3, 1e200, 1e-200):
        assert dipole_rs.orient_detailed(scan.points * scale).stats["implied_hint"] == {"viewpoint": [0.0, 0.0, 0.0]}
    # implied_hints=False: the winding number alone (the room's air is the enclosed volume).
    refused = dipole_rs.orient_detailed(scan.points, implied_hints=False)
    assert "implied_hint" not in refused.stats
    assert captures.judged_score(refused.normals, scan.normals, scan.sensor, scan.points, "rgbd")["outward"] < 0.01
    with pytest.raises(TypeError, match="implied_hints"):
        dipole_rs.orient(scan.points, implied_hints="no")
    # Where the scanner is not the origin (the room's coordinates) nothing is implied.
    world = captures.terrestrial_scan(captures.room_scene(seed=1), (-1.5, 1.0, 1.2), step_deg=2.0, seed=1,
                                      scanner_coordinates=False)
    assert "implied_hint" not in dipole_rs.orient_detailed(world.points).stats


@pytest.mark.parametrize("axes", [(2.0, 1.0, 0.5), (1.3, 1.0, 1.0)])
def test_an_ellipsoid_on_a_grid_of_rays_is_not_taken_for_a_scan(axes):
    # It passes the lattice and spacing tests, but nothing in it hides anything else: it stays
    # a closed object, facing outward.
    points, truth = latlong_ellipsoid(axes)
    stats = hints.scan_statistics(points, truth, np.zeros(len(points), int), np.ones(len(points)))
    assert stats["irregularity"] < hints.FRAME_IRREGULARITY and stats["occlusion_edges"] == 0.0
    result = dipole_rs.orient_detailed(points)
    assert "implied_hint" not in result.stats
    assert np.all(np.einsum("ij,ij->i", result.normals, truth) > 0)


def test_mesh_clouds_centred_on_the_origin_are_not_scans():
    for name in ("spot", "cow", "bumpy-cube"):
        points, normals = sample_cloud(load_mesh(MESHES / f"{name}.obj" if (MESHES / f"{name}.obj").exists()
                                                 else next(MESHES.glob(f"{name}.*"))), 5000, seed=3)
        points -= (points.min(axis=0) + points.max(axis=0)) / 2
        stats = hints.scan_statistics(points, normals, np.zeros(len(points), int), np.ones(len(points)))
        assert stats["irregularity"] > hints.FRAME_IRREGULARITY


def test_a_street_scanned_by_a_rotating_lidar_faces_its_sensor():
    # Open, but no height field (the facades hold much of it) and no frame: without the scan
    # test its surfaces faced away from the sensor (0.8% of the judged points faced it).
    scan = captures.terrestrial_scan(captures.street_scene(seed=0), (0.0, 0.0, 1.8), step_deg=1.0,
                                     elevation_deg=(-25.0, 15.0), range_noise=0.02, seed=0)
    result = dipole_rs.orient_detailed(scan.points)
    assert result.stats["implied_hint"] == {"viewpoint": [0.0, 0.0, 0.0]}
    assert captures.judged_score(result.normals, scan.normals, scan.sensor, scan.points, "rgbd")["outward"] > 0.99
    # Missing returns written as zeros (as LiDAR drivers do) are no rays: the scan still shows.
    with_zeros = np.concatenate([scan.points, np.zeros((50, 3))])
    assert dipole_rs.orient_detailed(with_zeros).stats["implied_hint"] == {"viewpoint": [0.0, 0.0, 0.0]}

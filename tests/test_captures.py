"""Simulated captures: the artefacts they promise are there, and the scores score."""

import numpy as np
import pytest

from dipole_rs import captures as C
from conftest import MESHES


@pytest.fixture(scope="module")
def frame():
    scene = C.tabletop_scene(objects=("spot", "bumpy-cube"), mesh_dir=MESHES, seed=3)
    camera = scene.camera(width=96, height=72, focal=80.0)
    return C.depth_frame(scene, camera, seed=3, mixed_pixel_rate=0.5), camera


@pytest.fixture(scope="module")
def strip():
    scene = C.airborne_scene(seed=2, size=(40.0, 30.0), n_buildings=2, n_trees=4)
    return C.airborne_scan(scene, seed=2, altitude=60.0, line_spacing=1.0, anisotropy=4.0)


def test_frame_points_lie_in_front_of_the_camera_and_face_it(frame):
    cap, camera = frame
    assert 2000 < len(cap) <= 96 * 72
    forward = camera.rotation()[2]
    depth = (cap.points - cap.sensor) @ forward
    assert depth.min() > 0
    to_camera = cap.sensor - cap.points
    assert np.mean(np.einsum("ij,ij->i", cap.normals, to_camera) > 0) > 0.999
    assert np.allclose(np.linalg.norm(cap.normals, axis=1), 1)
    assert set(np.unique(cap.labels)) <= set(range(5))


def test_frame_depth_is_quantised_in_inverse_depth():
    scene = C.tabletop_scene(objects=("spot",), mesh_dir=MESHES, seed=0)
    camera = scene.camera(width=64, height=48, focal=55.0)
    cap = C.depth_frame(scene, camera, quantization=0.01, noise=(0.0, 0.0), mixed_pixel_rate=0.0)
    depth = (cap.points - cap.sensor) @ camera.rotation()[2]
    steps = 1.0 / (depth * 0.01)
    assert np.allclose(steps, np.round(steps), atol=1e-6)
    plain = C.depth_frame(scene, camera, quantization=0.0, noise=(0.0, 0.0), mixed_pixel_rate=0.0)
    plain_steps = 1.0 / (((plain.points - plain.sensor) @ camera.rotation()[2]) * 0.01)
    assert not np.allclose(plain_steps, np.round(plain_steps), atol=1e-3)


def test_frame_has_jump_edge_outliers_between_the_surfaces(frame):
    cap, _ = frame
    assert 0 < cap.outlier.sum() < 0.2 * len(cap)
    clean = C.depth_frame(C.tabletop_scene(objects=("spot", "bumpy-cube"), mesh_dir=MESHES, seed=3),
                          frame[1], seed=3, mixed_pixel_rate=0.0)
    assert clean.outlier.sum() == 0
    # an outlier sits off its surface along the ray: farther from its clean position than the noise
    same = {tuple(p): i for i, p in enumerate(clean.pixel)}
    idx = [same[tuple(p)] for p in cap.pixel[cap.outlier] if tuple(p) in same]
    moved = np.linalg.norm(cap.points[cap.outlier][: len(idx)] - clean.points[idx], axis=1)
    assert np.median(moved) > 0.02


def test_frame_is_deterministic(frame):
    cap, camera = frame
    again = C.depth_frame(C.tabletop_scene(objects=("spot", "bumpy-cube"), mesh_dir=MESHES, seed=3), camera, seed=3)
    assert np.array_equal(cap.points, again.points)


def test_strip_scanlines_are_denser_along_than_across(strip):
    cap = strip
    lines = np.unique(cap.line)
    assert len(lines) > 20
    along = []
    for line in lines:
        q = cap.points[cap.line == line]
        along.append(np.median(np.linalg.norm(np.diff(q[:, :2], axis=0), axis=1)))
    along = float(np.median(along))
    # mean spacing between sweeps is the line spacing (1 m); along a sweep about a quarter of it
    assert 0.15 < along < 0.4
    assert 1.0 / along > 3.0


def test_strip_records_and_labels(strip):
    cap = strip
    assert cap.kind == "aerial" and cap.sensor.shape == cap.points.shape
    assert np.all(np.diff(cap.gps_time) >= 0)
    assert np.abs(cap.scan_angle).max() <= 20.0 + 1e-9
    assert set(np.unique(cap.scan_direction)) == {0, 1}
    assert set(np.unique(cap.labels)) == {C.LAS_GROUND, C.LAS_BUILDING, C.LAS_VEGETATION}
    ground = cap.labels == C.LAS_GROUND
    assert np.all(cap.normals[ground, 2] > 0.5)
    walls = (cap.labels == C.LAS_BUILDING) & (np.abs(cap.normals[:, 2]) < 0.1)
    assert walls.any()
    # a wall is seen from the side it faces
    to_sensor = cap.sensor[walls] - cap.points[walls]
    assert np.all(np.einsum("ij,ij->i", cap.normals[walls], to_sensor) > 0)


def test_judged_score_follows_the_readme(strip, frame):
    cap = strip
    solid = cap.labels != C.LAS_VEGETATION  # crown returns can face down (the underside of a crown)
    s = C.judged_score(cap.normals[solid], cap.normals[solid], None, cap.points[solid], "aerial")
    assert s["outward"] == 1.0 and s["judged"] < solid.sum()
    s = C.judged_score(-cap.normals[solid], cap.normals[solid], None, cap.points[solid], "aerial")
    assert s["outward"] == 0.0 and s["sign_free"] == 1.0
    fcap, _ = frame
    s = C.judged_score(fcap.normals, fcap.normals, fcap.sensor, fcap.points, "rgbd")
    assert s["outward"] == 1.0
    assert C.truth_score(-fcap.normals, fcap)["outward"] == 0.0
    with pytest.raises(ValueError, match="kind"):
        C.judged_score(cap.normals, cap.normals, None, cap.points, "lidar")
    with pytest.raises(ValueError, match="sensor"):
        C.judged_score(fcap.normals, fcap.normals, None, fcap.points, "rgbd")


def test_bad_arguments_are_named():
    with pytest.raises(TypeError, match="mesh_or_scene"):
        C.depth_frame("spot")
    with pytest.raises(TypeError, match="AirborneScene"):
        C.airborne_scan(None)
    with pytest.raises(ValueError, match="max_scan_angle"):
        C.airborne_scan(C.airborne_scene(seed=0, n_buildings=0, n_trees=0), max_scan_angle=90)
    with pytest.raises(ValueError, match="no mesh named"):
        C.tabletop_scene(objects=("no-such-mesh",), mesh_dir=MESHES)


@pytest.fixture(scope="module")
def room_scan():
    return C.terrestrial_scan(C.room_scene(seed=0), (0.3, -0.2, 1.5), step_deg=2.0, seed=0)


def test_room_scan_lies_on_a_lattice_of_rays_and_faces_the_scanner(room_scan):
    scan = room_scan
    assert len(scan) > 10_000 and np.array_equal(scan.sensor, np.zeros(3)) and scan.kind == "rgbd"
    # every ray of the lattice hits something (the room is closed), each once
    rows, columns = scan.pixel.T
    assert len(np.unique(rows * 1000 + columns)) == len(scan) == 180 * 71
    direction = scan.points / np.linalg.norm(scan.points, axis=1, keepdims=True)
    azimuth = np.degrees(np.arctan2(direction[:, 1], direction[:, 0])) % 360
    np.testing.assert_allclose(azimuth, columns * 2.0, atol=1e-6)  # the noise is along the rays
    # the true normals face the scanner, the furniture is hit as well as the room
    assert np.all(np.einsum("ij,ij->i", scan.normals, -scan.points) > 0)
    assert set(np.unique(scan.labels)) >= {0, 1, 3, 4}
    world = C.terrestrial_scan(C.room_scene(seed=0), (0.3, -0.2, 1.5), step_deg=2.0, seed=0, scanner_coordinates=False)
    np.testing.assert_allclose(world.points - [0.3, -0.2, 1.5], scan.points, atol=1e-12)
    np.testing.assert_array_equal(world.sensor, [0.3, -0.2, 1.5])


def test_room_scan_is_deterministic_and_checks_its_arguments(room_scan):
    again = C.terrestrial_scan(C.room_scene(seed=0), (0.3, -0.2, 1.5), step_deg=2.0, seed=0)
    np.testing.assert_array_equal(again.points, room_scan.points)
    with pytest.raises(ValueError, match="station"):
        C.terrestrial_scan(C.room_scene(), (0.0, 0.0))
    with pytest.raises(ValueError, match="step_deg"):
        C.terrestrial_scan(C.room_scene(), (0.0, 0.0, 1.5), step_deg=0)
    with pytest.raises(ValueError, match="size"):
        C.room_scene(size=(1.0, 5.0, 2.8))
    with pytest.raises(ValueError, match="length and width"):
        C.street_scene(width=2.0)


def test_street_scene_has_its_parts_and_faces_the_air():
    street = C.street_scene(seed=0)
    assert street.names == ["ground", "buildings", "cars", "poles"]
    assert set(np.unique(street.face_object)) == {0, 1, 2, 3}
    scan = C.terrestrial_scan(street, (0.0, 0.0, 1.8), step_deg=2.0, elevation_deg=(-25.0, 15.0), seed=0)
    assert set(np.unique(scan.labels)) == {0, 1, 2, 3}  # everything seen from the road
    assert np.all(np.einsum("ij,ij->i", scan.normals, -scan.points) > 0)

"""Sensor hints (viewpoint, up) and trusted normals (known) as evidence for propagation."""

from __future__ import annotations

import numpy as np
import pytest

import dipole_rs
from dipole_rs import hints
from conftest import fibonacci_sphere


def single_view_scene(seed=0, n_sphere=6000, n_ground=4000, noise=0.003):
    """Two spheres on a ground plane, seen from one camera above: only the visible halves."""
    rng = np.random.default_rng(seed)
    camera = np.array([0.3, -0.5, 5.0])
    points, truth = [], []
    for centre in ([0.0, 0.0, 0.0], [1.6, 0.2, -0.9]):
        unit = rng.normal(size=(n_sphere, 3))
        unit /= np.linalg.norm(unit, axis=1, keepdims=True)
        surface = 0.7 * unit + centre
        seen = np.einsum("ij,ij->i", unit, camera - surface) > 0
        points.append(surface[seen])
        truth.append(unit[seen])
    ground = np.c_[rng.uniform(-2.5, 2.5, (n_ground, 2)), np.full(n_ground, -1.7)]
    points.append(ground)
    truth.append(np.tile([0.0, 0.0, 1.0], (n_ground, 1)))
    points = np.concatenate(points)
    return points + rng.normal(scale=noise, size=points.shape), np.concatenate(truth), camera


def terrain_with_building(seed=0, n=12000):
    """A gently rolling terrain with a box building on it (roof, four walls), as seen from above.

    Returns points, true outward normals and a mask of the wall points.
    """
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n, 2))
    height = 0.05 * np.sin(2 * xy[:, 0]) * np.cos(3 * xy[:, 1])
    gx = 0.1 * np.cos(2 * xy[:, 0]) * np.cos(3 * xy[:, 1])
    gy = -0.15 * np.sin(2 * xy[:, 0]) * np.sin(3 * xy[:, 1])
    inside = (np.abs(xy[:, 0]) < 0.3) & (np.abs(xy[:, 1]) < 0.3)
    ground = np.c_[xy[~inside], height[~inside]]
    ground_n = np.c_[-gx[~inside], -gy[~inside], np.ones((~inside).sum())]
    roof = np.c_[xy[inside], np.full(inside.sum(), 0.4)]
    roof_n = np.tile([0.0, 0.0, 1.0], (inside.sum(), 1))
    walls, walls_n = [], []
    per_wall = 500
    for axis in (0, 1):
        for side in (-0.3, 0.3):
            along = rng.uniform(-0.3, 0.3, per_wall)
            z = rng.uniform(0.0, 0.4, per_wall)
            p = np.zeros((per_wall, 3))
            p[:, axis], p[:, 1 - axis], p[:, 2] = side, along, z
            m = np.zeros((per_wall, 3))
            m[:, axis] = np.sign(side)
            walls.append(p)
            walls_n.append(m)
    points = np.concatenate([ground, roof, *walls])
    truth = np.concatenate([ground_n, roof_n, *walls_n])
    truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    wall = np.zeros(len(points), dtype=bool)
    wall[len(ground) + len(roof):] = True
    return points, truth, wall


def facing(normals, directions):
    return np.einsum("ij,ij->i", normals, directions) > 0


def test_viewpoint_turns_a_single_view_scene_to_the_camera():
    points, truth, camera = single_view_scene()
    normals = dipole_rs.orient(points, viewpoint=camera, network=False)
    assert facing(normals, truth).mean() >= 0.995
    # Certain points (view ray at most 84 degrees off the normal) always face the camera.
    ray = camera - points
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    clear = np.abs(np.einsum("ij,ij->i", normals, ray)) >= hints.VIEW_RAMP[1]
    assert facing(normals[clear], ray[clear]).all()


def test_viewpoint_per_point_for_merged_scans():
    points, truth = fibonacci_sphere(6000)
    # Two scanners on opposite sides, each keeping what it sees: merged, one origin a point.
    scanners = np.array([[0.0, 0.0, 4.0], [0.0, 0.0, -4.0]])
    origin = np.where(points[:, 2:3] >= 0, scanners[0], scanners[1])
    seen = np.einsum("ij,ij->i", truth, origin - points) > 0
    points, truth, origin = points[seen], truth[seen], origin[seen]
    normals = dipole_rs.orient(points, viewpoint=origin, network=False)
    assert facing(normals, truth).mean() >= 0.995


def test_an_inside_viewpoint_orients_a_room_inward():
    # A scanner inside a closed room sees its walls from inside: they face the scanner, which
    # is the opposite of "outward", and the hint must win over the winding-number rule.
    points, truth = fibonacci_sphere(5000)
    normals = dipole_rs.orient(points, viewpoint=(0.0, 0.0, 0.0), network=False)
    assert facing(normals, -truth).mean() >= 0.995


def test_up_faces_terrain_and_roofs_up_and_propagates_to_walls():
    points, truth, wall = terrain_with_building()
    normals = dipole_rs.orient(points, up=(0, 0, 1), network=False)
    judged = np.abs(truth[:, 2]) >= np.cos(np.radians(45))
    assert facing(normals[judged], truth[judged]).mean() >= 0.995
    # Walls are ambiguous for `up`: their sign comes from propagation, outward of the building.
    assert facing(normals[wall], truth[wall]).mean() >= 0.9


def test_up_downward_is_followed():
    points, truth, wall = terrain_with_building(seed=1)
    normals = dipole_rs.orient(points, up=(0, 0, -1), network=False)
    judged = np.abs(truth[:, 2]) >= 0.7
    assert facing(normals[judged], -truth[judged]).mean() >= 0.995


def test_known_signs_are_kept_and_anchor_the_rest():
    points, truth = fibonacci_sphere(5000)
    rng = np.random.default_rng(3)
    given = truth * rng.choice([-1.0, 1.0], size=(len(points), 1))
    known = np.zeros(len(points), dtype=bool)
    known[rng.choice(len(points), 200, replace=False)] = True
    given[known] = -truth[known]  # trusted inward normals, on purpose
    normals = dipole_rs.orient(points, given, known=known, network=False)
    assert (np.einsum("ij,ij->i", normals[known], given[known]) > 0).all()
    assert facing(normals, -truth).mean() >= 0.99  # the rest follows the anchors inward


def test_hints_report_and_determinism():
    points, _, camera = single_view_scene(n_sphere=3000, n_ground=2000)
    first = dipole_rs.orient_detailed(points, viewpoint=camera, network=False)
    second = dipole_rs.orient_detailed(points, viewpoint=camera, network=False)
    np.testing.assert_array_equal(first.normals, second.normals)
    np.testing.assert_array_equal(first.confidence, second.confidence)
    assert first.hints == {"viewpoint": [0.3, -0.5, 5.0]}
    assert 0 < first.stats["anchored_patches"] <= first.stats["patches"]
    assert first.stats["global_flip"] is False


def test_hints_on_large_clouds_go_through_representatives():
    points, truth, camera = single_view_scene(n_sphere=6000, n_ground=4000)
    result = dipole_rs.orient_detailed(points, viewpoint=camera, network=False, max_points=3000)
    assert result.stats["oriented_points"] < len(points)
    assert facing(result.normals, truth).mean() >= 0.99
    ray = camera - points
    clear = np.abs(np.einsum("ij,ij->i", result.normals, ray / np.linalg.norm(ray, axis=1, keepdims=True))) >= hints.VIEW_RAMP[1]
    assert facing(result.normals[clear], ray[clear]).all()


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"viewpoint": (1.0, 2.0)}, ValueError, "viewpoint"),
        ({"viewpoint": np.zeros((7, 3))}, ValueError, "one per point"),
        ({"viewpoint": (np.nan, 0.0, 1.0)}, ValueError, "viewpoint"),
        ({"viewpoint": "camera"}, TypeError, "viewpoint"),
        ({"up": (0.0, 0.0, 0.0)}, ValueError, "non-zero"),
        ({"up": (0.0, 1.0)}, ValueError, "up"),
        ({"up": (0.0, np.inf, 1.0)}, ValueError, "up"),
        ({"known": np.ones(100, dtype=bool)}, ValueError, "needs normals"),
        ({"known": np.ones(100)}, TypeError, "boolean"),
        ({"known": np.ones(99, dtype=bool)}, ValueError, "shape"),
    ],
)
def test_bad_hints_are_named(kwargs, error, match):
    points, _ = fibonacci_sphere(100)
    with pytest.raises(error, match=match):
        dipole_rs.orient(points, network=False, **kwargs)


def test_prior_ramps():
    points = np.zeros((4, 3))
    normals = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [np.sqrt(0.5), 0, np.sqrt(0.5)]])
    up = hints.prior(points, normals, up=np.array([0, 0, 1.0]))
    np.testing.assert_allclose(up, [1.0, -1.0, 0.0, 1.0])
    view = hints.prior(points, normals, viewpoint=np.array([0, 0, 10.0]))
    np.testing.assert_allclose(view, [1.0, -1.0, 0.0, 1.0])
    assert hints.prior(points, normals) is None


def test_a_frame_in_camera_coordinates_faces_its_camera_without_hints():
    # The scene as an RGB-D frame stores it: camera at the origin, looking along +z.
    points, truth, camera = single_view_scene(n_sphere=4000, n_ground=3000)
    frame, frame_truth = points - camera, truth
    result = dipole_rs.orient_detailed(frame, network=False)
    assert result.stats["implied_hint"] == {"viewpoint": [0.0, 0.0, 0.0]}
    ray = -frame / np.linalg.norm(frame, axis=1, keepdims=True)
    judged = np.abs(np.einsum("ij,ij->i", frame_truth, ray)) >= np.cos(np.radians(70))
    assert facing(result.normals[judged], frame_truth[judged]).mean() >= 0.99


def test_terrain_faces_up_without_hints():
    points, truth, wall = terrain_with_building(seed=2)
    result = dipole_rs.orient_detailed(points + [500.0, 300.0, 20.0], network=False)
    assert result.stats["implied_hint"] == {"up": [0.0, 0.0, 1.0]}
    judged = np.abs(truth[:, 2]) >= np.cos(np.radians(45))
    assert facing(result.normals[judged], truth[judged]).mean() >= 0.99


def test_closed_clouds_imply_no_hint(sphere):
    points, truth = sphere
    result = dipole_rs.orient_detailed(points + 5.0, network=False)  # the origin outside it
    assert "implied_hint" not in result.stats
    assert facing(result.normals, truth).mean() > 0.99


def test_a_viewpoint_that_cannot_be_the_sensor_is_ignored():
    # A closed sphere seen from outside: its far side is hidden behind its near side, so no
    # single sensor there saw all of it (PCL writes VIEWPOINT 0 0 0 into every cloud).
    points, truth = fibonacci_sphere(6000)
    with pytest.warns(UserWarning, match="viewpoint ignored: .* hidden behind others"):
        result = dipole_rs.orient_detailed(points + [0.0, 0.0, 3.0], viewpoint=(0.0, 0.0, 0.0), network=False)
    assert "viewpoint" in result.stats["ignored_hints"] and result.hints == {}
    assert facing(result.normals, truth).mean() > 0.99  # outward, as without the hint


def test_hidden_share_tells_single_views_from_closed_objects():
    points, _, camera = single_view_scene(n_sphere=3000, n_ground=2000)
    assert hints.hidden_share(points, camera) < hints.OCCLUDED_MAX
    sphere_points, _ = fibonacci_sphere(6000)
    assert hints.hidden_share(sphere_points, np.array([0.0, 0.0, 4.0])) > 2 * hints.OCCLUDED_MAX
    assert hints.hidden_share(sphere_points, np.zeros(3)) == 0.0  # a room seen from inside


def test_directions_along_one_ray_are_no_error():
    # Points on one ray: each one deeper than a quarter past the nearest is hidden by it.
    ray = np.c_[np.zeros(50), np.zeros(50), np.linspace(1.0, 2.0, 50)]
    assert hints.hidden_share(ray, np.zeros(3)) == pytest.approx(np.mean(ray[:, 2] > 1.25))
    # A tiny cloud seen from far away: its directions are one to the core's kNN, which had
    # raised "all points coincide"; the viewpoint is taken, as from any distance its depth
    # cannot tell.
    points, truth = fibonacci_sphere(800)
    for scale in (1e-3, 1e-12):
        normals = dipole_rs.orient(points * scale, viewpoint=[0.0, 0.0, 5.0], network=False)
        assert np.mean(normals[:, 2] > 0) > 0.9  # facing the viewpoint (but the grazing rim)
    assert hints._lattice_irregularity(np.tile([0.0, 0.0, 1.0], (20, 1)), np.ones(20, bool)) == (np.inf, None)


def test_weak_tests_off_leaves_height_fields_alone():
    from dipole_rs import _core

    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 60, (5000, 2))
    terrain = np.c_[xy, 2.0 * np.sin(xy[:, 0] / 9.0) + rng.normal(0, 0.02, 5000)] + [100.0, 200.0, 10.0]
    cloud = _core.prepare(terrain, None, k=0, method="jet", grid=0, min_patch_size=15, patch_size=30)
    rule = cloud.coherent_patches()
    args = (terrain, rule, cloud.labels, cloud.areas)
    assert hints.implied(*args, sample=(terrain, rule))[0] == "up"
    assert hints.implied(*args, sample=(terrain, rule), weak_tests=False) is None

"""The public field API: winding numbers and dipole fields, tree against direct summation."""

import numpy as np
import pytest
import trimesh

import dipole_rs
from dipole_rs.field import point_areas
from dipole_rs.sampling import outward_score, sample_cloud

from conftest import fibonacci_sphere


@pytest.fixture(scope="module")
def sphere_cloud():
    return fibonacci_sphere(6000, radius=0.5)


def test_winding_number_is_one_inside_and_zero_outside(sphere_cloud):
    points, normals = sphere_cloud
    inside = np.array([[0.0, 0.0, 0.0], [0.2, -0.1, 0.1], [0.0, 0.3, 0.0]])
    outside = np.array([[2.0, 0.0, 0.0], [0.0, -0.9, 0.4], [1.0, 1.0, 1.0]])
    w = dipole_rs.winding_number(np.vstack([inside, outside]), points, normals)
    # Estimated areas (pi r_k^2 / k) are a few per cent off; exact ones give 1 to 1e-3.
    assert np.allclose(w[:3], 1.0, atol=0.06) and np.allclose(w[3:], 0.0, atol=1e-2)
    exact_areas = np.full(len(points), 4 * np.pi * 0.25 / len(points))
    w = dipole_rs.winding_number(np.vstack([inside, outside]), points, normals, areas=exact_areas)
    assert np.allclose(w[:3], 1.0, atol=2e-3) and np.allclose(w[3:], 0.0, atol=2e-3)
    # Inverted normals invert the winding number.
    w_inv = dipole_rs.winding_number(inside, points, -normals, areas=exact_areas)
    assert np.allclose(w_inv, -1.0, atol=2e-3)


def test_tree_matches_direct_summation(sphere_cloud):
    points, normals = sphere_cloud
    rng = np.random.default_rng(0)
    queries = rng.uniform(-0.8, 0.8, size=(500, 3))
    weights = point_areas(points)
    exact = dipole_rs.dipole_field(queries, points, normals, weights, theta=0.0, softening=1e-3)
    tree = dipole_rs.dipole_field(queries, points, normals, weights, softening=1e-3)
    # Off the surface the field of a closed surface nearly cancels, so errors are measured
    # against the field's typical size on the surface.
    on_surface = dipole_rs.dipole_field(points[::10], points, normals, weights, theta=0.0, softening=1e-3)
    scale = np.median(np.linalg.norm(on_surface, axis=1))
    err = np.linalg.norm(tree - exact, axis=1) / scale
    assert np.median(err) < 1e-3 and err.max() < 1e-2
    surface_tree = dipole_rs.dipole_field(points[::10], points, normals, weights, softening=1e-3)
    rel = np.linalg.norm(surface_tree - on_surface, axis=1) / np.linalg.norm(on_surface, axis=1)
    assert np.median(rel) < 1e-3
    w_exact = dipole_rs.winding_number(queries, points, normals, areas=weights, theta=0.0)
    w_tree = dipole_rs.winding_number(queries, points, normals, areas=weights)
    assert np.abs(w_tree - w_exact).max() < 1e-3


def test_field_of_one_dipole_by_hand():
    # E = (n - 3 (n.r) r) / (4 pi |r|^3) for a unit dipole: on the axis -2n/(4 pi r^3).
    e = dipole_rs.dipole_field([[0.0, 0.0, 2.0], [2.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]], theta=0.0)
    assert np.allclose(e[0], [0, 0, -2 / (4 * np.pi * 8)]) and np.allclose(e[1], [0, 0, 1 / (4 * np.pi * 8)])


def test_field_rejects_bad_parameters(sphere_cloud):
    points, normals = sphere_cloud
    with pytest.raises(ValueError, match="theta"):
        dipole_rs.winding_number(points[:3], points, normals, theta=1.0)
    with pytest.raises(ValueError, match="softening"):
        dipole_rs.dipole_field(points[:3], points, normals, softening=-1.0)
    with pytest.raises(ValueError, match="weights"):
        dipole_rs.dipole_field(points[:3], points, normals, weights=np.ones(5))
    with pytest.raises(ValueError, match="rows"):
        dipole_rs.dipole_field(points[:3], points, normals[:-1])


def test_large_cloud_path_uses_representatives():
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=96, minor_sections=48)
    points, truth = sample_cloud(mesh, 30_000, noise=0.0005, seed=11)
    stages = []
    normals = dipole_rs.orient(points, network=False, max_points=5000, progress=lambda s, f: stages.append(s))
    assert "transfer" in stages
    assert outward_score(normals, truth) > 0.995
    full = dipole_rs.orient(points, network=False, max_points=0)
    assert outward_score(full, truth) > 0.995


def test_hollow_solid_inner_wall_faces_the_cavity():
    outer = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    inner = trimesh.creation.icosphere(subdivisions=4, radius=0.7)
    inner.invert()  # the cavity's wall faces inward, into the cavity
    points, truth = sample_cloud(trimesh.util.concatenate([outer, inner]), 12_000, seed=5)
    assert outward_score(dipole_rs.orient(points, network=False), truth) > 0.99


def test_separate_objects_are_each_outward():
    a, ta = fibonacci_sphere(3000, radius=0.4, centre=(0, 0, 0))
    b, tb = fibonacci_sphere(3000, radius=0.3, centre=(2.0, 0.5, 0))
    normals = dipole_rs.orient(np.vstack([a, b]), network=False)
    assert outward_score(normals, np.vstack([ta, tb])) == 1.0

"""dipole_rs.refine: winding-number refinement after propagation."""

import numpy as np
import pytest

from dipole_rs.refine import refine

from conftest import raises_naming_the_argument


def torus(n_around=120, n_tube=40, major=1.0, minor=0.35):
    """A grid of points on a torus, with outward normals and each point's angle around it."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n_around, endpoint=False),
                       np.linspace(0, 2 * np.pi, n_tube, endpoint=False))
    u, v = u.ravel(), v.ravel()
    outward = np.stack([np.cos(u) * np.cos(v), np.sin(u) * np.cos(v), np.sin(v)], axis=1)
    points = major * np.stack([np.cos(u), np.sin(u), np.zeros_like(u)], axis=1) + minor * outward
    return points, outward, u


def sphere(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    return points, points.copy()


def dumbbell(n=6000, seed=0):
    """Two unit spheres joined by a thin cylinder along x: the bar is a protrusion, like a leg."""
    rng = np.random.default_rng(seed)
    parts, normals = [], []
    for centre in (-2.0, 2.0):
        p = rng.normal(size=(n // 3, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        keep = (p[:, 0] * np.sign(-centre)) < 0.95  # a hole where the bar joins
        parts.append(p[keep] + [centre, 0, 0])
        normals.append(p[keep])
    t = rng.uniform(-1.05, 1.05, n // 3)
    a = rng.uniform(0, 2 * np.pi, n // 3)
    radial = np.stack([np.zeros_like(a), np.cos(a), np.sin(a)], axis=1)
    parts.append(np.stack([t, 0.3 * np.cos(a), 0.3 * np.sin(a)], axis=1))
    normals.append(radial)
    return np.vstack(parts), np.vstack(normals)


def outward_share(normals, truth):
    return float(np.mean(np.einsum("ij,ij->i", normals, truth) > 0))


def test_fixes_flipped_torus_segments():
    points, outward, u = torus()
    planted = (u < 1.0) | ((u > 3.0) & (u < 3.5))
    normals = np.where(planted[:, None], -outward, outward)
    fixed, flips = refine(points, normals)
    assert outward_share(fixed, outward) > 0.995
    assert flips.dtype == bool and flips.shape == (len(points),)
    # Only planted points were flipped, and the output is the input with those negated.
    assert not np.any(flips & ~planted)
    np.testing.assert_allclose(fixed, np.where(flips[:, None], -normals, normals), atol=1e-6)


def test_fixes_a_flipped_protrusion():
    points, truth = dumbbell()
    bar = np.abs(points[:, 0]) < 0.8
    normals = np.where(bar[:, None], -truth, truth)
    before = outward_share(normals, truth)
    fixed, flips = refine(points, normals)
    assert before < 0.8
    assert outward_share(fixed, truth) > 0.98
    assert np.mean(flips[bar]) > 0.9 and np.mean(flips[~bar]) < 0.01


@pytest.mark.parametrize("make", [torus, sphere])
def test_leaves_a_correct_cloud_alone(make):
    points, truth = make()[:2]
    fixed, flips = refine(points, truth)
    assert not flips.any()
    np.testing.assert_allclose(fixed, truth, atol=1e-6)


def test_open_surface_is_left_alone():
    # A hemisphere: its on-surface winding number is far from 1/2, so refine must not act.
    points, truth = sphere(3000)
    keep = points[:, 2] > 0
    points, truth = points[keep], truth[keep]
    inverted = truth.copy()
    inverted[points[:, 0] > 0.5] *= -1
    fixed, flips = refine(points, inverted)
    assert not flips.any()


@pytest.mark.parametrize("seed", [0, 1])
def test_rims_of_an_open_scan_are_left_alone(seed):
    # The face mesh is open at the neck: near that rim the winding number falls well under
    # the level, yet the normals there agree with their neighbours, so nothing may flip
    # (before the seam rule, 15-112 of these correct points were flipped).
    from conftest import mesh_path
    from dipole_rs.sampling import load_mesh, sample_cloud

    points, truth = sample_cloud(load_mesh(mesh_path("face")), 10000, noise=0.006, density_ratio=10, seed=seed)
    fixed, flips = refine(points, truth)
    assert not flips.any()


def test_confidence_protects_points():
    points, outward, u = torus()
    planted = u < 1.0
    normals = np.where(planted[:, None], -outward, outward)
    confidence = np.where(planted, 1.0, 0.5)
    fixed, flips = refine(points, normals, confidence=confidence, protect=0.9)
    assert not flips.any()


def test_iterations_zero_returns_the_input_normalised():
    points, outward, u = torus()
    normals = 3.0 * np.where((u < 1.0)[:, None], -outward, outward)
    fixed, flips = refine(points, normals, iterations=0)
    assert not flips.any()
    np.testing.assert_allclose(fixed, normals / 3.0, atol=1e-6)
    assert fixed.dtype == np.float32


def test_deterministic():
    points, outward, u = torus()
    rng = np.random.default_rng(3)
    points = points + rng.normal(scale=0.005, size=points.shape)
    normals = np.where((u < 1.2)[:, None], -outward, outward)
    first = refine(points, normals)
    second = refine(points.copy(), normals.copy())
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])


def test_given_areas_are_used():
    points, outward, u = torus()
    normals = np.where((u < 1.0)[:, None], -outward, outward)
    # The grid's true area per point (the torus's area density varies with the tube angle).
    v = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]) - 1.0)
    areas = (2 * np.pi / 120) * (2 * np.pi / 40) * 0.35 * (1.0 + 0.35 * np.cos(v))
    fixed, flips = refine(points, normals, areas=areas)
    assert outward_share(fixed, outward) > 0.995


def test_a_given_graph_is_used_like_the_built_one():
    from dipole_rs import _core

    points, outward, u = torus()
    normals = np.where((u < 1.0)[:, None], -outward, outward)
    graph = _core.knn(points, 20).astype(np.uint32)  # the dtype `_core.prepare` returns
    built = refine(points, normals, k=20)
    given = refine(points, normals, neighbours=graph)
    np.testing.assert_array_equal(built[0], given[0])
    np.testing.assert_array_equal(built[1], given[1])


def test_tiny_clouds_pass_through():
    points = np.eye(3)
    fixed, flips = refine(points, points)
    assert fixed.shape == (3, 3) and not flips.any()


@pytest.mark.parametrize(
    "kwargs, error, name",
    [
        (dict(points="abc"), TypeError, "points"),
        (dict(points=np.zeros((10, 2))), ValueError, "points"),
        (dict(normals=np.zeros((9, 3)) + 1), ValueError, "normals"),
        (dict(normals=np.zeros((10, 3))), ValueError, "normals"),
        (dict(normals=np.full((10, 3), np.nan)), ValueError, "normals"),
        (dict(areas=-np.ones(10)), ValueError, "areas"),
        (dict(areas=np.ones(9)), ValueError, "areas"),
        (dict(confidence=np.ones(4)), ValueError, "confidence"),
        (dict(k=2.5), TypeError, "k"),
        (dict(neighbours=np.zeros((10, 3))), TypeError, "neighbours"),
        (dict(neighbours=np.zeros((9, 3), dtype=int)), ValueError, "neighbours"),
        (dict(neighbours=np.full((10, 3), 10)), ValueError, "neighbours"),
        (dict(k=1), ValueError, "k"),
        (dict(iterations=-1), ValueError, "iterations"),
        (dict(threshold="big"), TypeError, "threshold"),
        (dict(upper_band=-0.5), ValueError, "upper_band"),
        (dict(level_band=(0.1, 0.2)), TypeError, "level_band"),
        (dict(level_band=-0.1), ValueError, "level_band"),
        (dict(acceptance=1.0), ValueError, "acceptance"),
        (dict(theta=1.0), ValueError, "theta"),
        (dict(softening=-1.0), ValueError, "softening"),
    ],
)
def test_bad_input_names_the_argument(kwargs, error, name):
    raises_naming_the_argument(refine, kwargs, error, name)

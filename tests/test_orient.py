"""End-to-end orientation on analytic shapes and on clouds sampled from real meshes."""

import numpy as np
import pytest
import trimesh

import dipole_rs
from dipole_rs.sampling import load_mesh, outward_score, sample_cloud

from conftest import fibonacci_sphere, mesh_path


def scrambled(normals, seed=0):
    """Unoriented input: every normal gets a random sign."""
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=len(normals))
    return normals * signs[:, None]


def test_sphere_is_fully_outward(sphere):
    points, truth = sphere
    normals = dipole_rs.orient(points, network=False)
    assert normals.shape == points.shape and normals.dtype == np.float32
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    assert outward_score(normals, truth) == 1.0


def test_given_unoriented_normals_are_oriented_not_replaced(sphere):
    points, truth = sphere
    normals = dipole_rs.orient(points, scrambled(truth), network=False)
    assert outward_score(normals, truth) == 1.0
    assert np.allclose(np.abs(np.einsum("ij,ij->i", normals, truth)), 1, atol=1e-5)


@pytest.mark.parametrize(
    "make",
    [
        lambda: trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=96, minor_sections=48),
        lambda: trimesh.creation.box(extents=(1.0, 0.6, 0.3)),
        lambda: trimesh.creation.capsule(height=1.0, radius=0.3),
    ],
    ids=["torus", "box", "capsule"],
)
def test_closed_primitives_are_fully_outward(make):
    mesh = make()
    points, truth = sample_cloud(mesh, 8000, seed=3)
    assert outward_score(dipole_rs.orient(points, network=False), truth) == 1.0


def test_far_from_origin_and_float32_input(sphere):
    points, truth = sphere
    shifted = (points * 0.01 + 1e6).astype(np.float64)
    assert outward_score(dipole_rs.orient(shifted, network=False), truth) > 0.99
    assert outward_score(dipole_rs.orient(points.astype(np.float32), network=False), truth) == 1.0


@pytest.mark.parametrize("name", ["cow", "fandisk", "spot", "3holes"])
@pytest.mark.parametrize("noise,density", [(0.0, 1.0), (0.003, 10.0)], ids=["clean", "noisy"])
def test_mesh_clouds_score_well(name, noise, density):
    points, truth = sample_cloud(load_mesh(mesh_path(name)), 10_000, noise=noise, density_ratio=density, seed=7)
    score = outward_score(dipole_rs.orient(points, network=False), truth)
    assert score > 0.9, f"{name}: outward {score:.3f}"


@pytest.mark.parametrize("network", [True, False])
def test_a_wide_softening_does_not_make_a_closed_cloud_look_open(network):
    # The open-cloud probe's thresholds hold at the default softening: probed at 10 spacings a
    # closed sphere looked open and got an implied "up" hint, which turned half of it inward.
    points, truth = fibonacci_sphere(3000)
    result = dipole_rs.orient_detailed(points, softening=10.0, network=network)
    assert "implied_hint" not in result.stats
    assert outward_score(result.normals, truth) == 1.0


def test_pca_and_jet_both_work(sphere):
    points, truth = sphere
    for method in ("jet", "pca"):
        assert outward_score(dipole_rs.orient(points, method=method, network=False), truth) == 1.0


def test_estimate_normals_are_unit_and_radial(sphere):
    points, truth = sphere
    normals = dipole_rs.estimate_normals(points, k=20)
    assert normals.dtype == np.float32
    assert np.abs(np.einsum("ij,ij->i", normals, truth)).min() > 0.999


def test_progress_reports_each_stage(sphere):
    seen = []
    dipole_rs.orient(sphere[0], network=False, progress=lambda stage, f: seen.append((stage, f)))
    stages = [s for s, f in seen if f == 1.0]
    assert stages == ["prepare", "coherence", "probe", "propagation", "refine", "thin walls", "stacks", "winding slope",
                      "winding islands", "winding gradient", "global sign"]
    seen.clear()
    known = np.zeros(len(sphere[0]), dtype=bool)
    known[:10] = True
    dipole_rs.orient(sphere[0], normals=sphere[1], known=known, network=False,
                     progress=lambda stage, f: seen.append((stage, f)))
    # Trusted normals are a given hint: no probe for an implied one, no thin-wall stage.
    assert [s for s, f in seen if f == 1.0] == ["prepare", "coherence", "propagation", "refine"]
    assert all(0.0 <= f <= 1.0 for _, f in seen)


def test_outward_is_decided_by_the_winding_number_not_by_chance():
    # Two shapes with inverted inputs must still come out outward.
    for seed in range(3):
        points, truth = fibonacci_sphere(3000, radius=2.0, centre=(5.0, -3.0, 1.0))
        normals = dipole_rs.orient(points, -truth, network=False)
        assert outward_score(normals, truth) == 1.0
        points, truth = sample_cloud(trimesh.creation.icosphere(3), 3000, seed=seed)
        assert outward_score(dipole_rs.orient(points, network=False), truth) == 1.0


def _thin_cup(n, spacings=2.5):
    """A cup (radius 0.5, height 1) whose wall and bottom are `spacings` point spacings thick."""
    t = 0.05
    for _ in range(10):
        profile = np.array([[0, 0], [0.5, 0], [0.5, 1], [0.5 - t, 1], [0.5 - t, t], [0, t]], dtype=float)
        mesh = trimesh.creation.revolve(profile, sections=128)
        t = spacings * np.sqrt(mesh.area / n)
    return mesh


def test_thin_cup_inside_faces_the_cavity():
    # The inner wall sees almost no field through the 2.5-spacing wall; only the nesting pass
    # (winding number ~1.3 on an inside turned outward) sets it right.
    mesh = _thin_cup(10_000)
    points, truth = sample_cloud(mesh, 10_000, seed=5)
    score = outward_score(dipole_rs.orient(points), truth)
    assert score > 0.9, f"thin cup: outward {score:.3f}"


def test_thin_slab_both_faces_outward():
    n, spacings = 10_000, 2.5
    t = spacings * np.sqrt(2.0 / n)
    points, truth = sample_cloud(trimesh.creation.box(extents=[1.0, 1.0, t]), n, seed=6)
    score = outward_score(dipole_rs.orient(points), truth)
    assert score > 0.97, f"thin slab: outward {score:.3f}"


def test_auto_k_follows_the_noise_not_the_scale():
    mesh = trimesh.creation.icosphere(subdivisions=4)
    clean, _ = sample_cloud(mesh, 10_000, seed=8)
    noisy, truth = sample_cloud(mesh, 10_000, noise=0.006, density_ratio=10.0, seed=8)
    assert dipole_rs.auto_k(clean) == 20
    k = dipole_rs.auto_k(noisy)
    assert 20 < k <= 60
    assert dipole_rs.auto_k(noisy * 250.0 - 7.0) == k
    # orient uses it unless k is given: explicit k=20 is a different (worse) run here.
    auto = dipole_rs.orient(noisy, network=False)
    np.testing.assert_array_equal(auto, dipole_rs.orient(noisy, network=False, k=k))
    assert outward_score(auto, truth) >= outward_score(dipole_rs.orient(noisy, network=False, k=20), truth) - 0.002
    assert dipole_rs.auto_k(clean[:3]) == 3


def test_patch_size_follows_the_cloud_size():
    from dipole_rs.pipeline import auto_patch_size

    assert auto_patch_size(1000) == auto_patch_size(9999) == 20
    assert auto_patch_size(10_000) == auto_patch_size(5_000_000) == 30
    rng = np.random.default_rng(3)
    points = rng.normal(size=(1500, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    default = dipole_rs.orient(points, network=False)
    assert np.array_equal(default, dipole_rs.orient(points, network=False, patch_size=20, min_patch_size=10))
    assert not np.array_equal(
        dipole_rs.orient_detailed(points, network=False).stats["patches"],
        dipole_rs.orient_detailed(points, network=False, patch_size=60).stats["patches"],
    )

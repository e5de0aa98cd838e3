"""Per-point confidence (orient(return_confidence=True), orient_detailed) and transfer."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import dipole_rs
from dipole_rs.sampling import load_mesh, sample_cloud
from conftest import fibonacci_sphere, mesh_path


def test_confidence_shape_dtype_and_range(sphere):
    points, _ = sphere
    normals, confidence = dipole_rs.orient(points, network=False, return_confidence=True)
    assert normals.shape == (len(points), 3) and normals.dtype == np.float32
    assert confidence.shape == (len(points),) and confidence.dtype == np.float32
    assert np.all((confidence >= 0) & (confidence <= 1))
    # A clean sphere is easy: nearly every point is sure.
    assert np.mean(confidence >= 0.9) > 0.95


def test_return_confidence_must_be_a_bool(sphere):
    with pytest.raises(TypeError, match="return_confidence"):
        dipole_rs.orient(sphere[0], return_confidence="yes")


def test_confidence_is_low_where_the_orientation_is_wrong():
    mesh = load_mesh(mesh_path("cow"))
    points, truth = sample_cloud(mesh, 8000, noise=0.004, density_ratio=10, seed=5)
    normals, confidence = dipole_rs.orient(points, network=False, return_confidence=True)
    wrong = np.einsum("ij,ij->i", normals, truth) <= 0
    assert 20 < wrong.sum() < 0.2 * len(points)  # a hard cloud, but not a failed one
    assert confidence[wrong].mean() < confidence[~wrong].mean() - 0.15
    sure = confidence >= 0.9
    assert np.mean(~wrong[sure]) >= 0.98
    bottom = confidence <= np.quantile(confidence, 0.1)
    assert wrong[bottom].sum() >= 0.3 * wrong.sum()


def test_orient_detailed_reports_stages_and_counts(sphere):
    result = dipole_rs.orient_detailed(sphere[0], network=False)
    assert isinstance(result, dipole_rs.Orientation)
    assert result.k == 20 and result.hints == {}
    assert {"prepare", "coherence", "propagation", "confidence"} <= set(result.timings)
    assert all(t >= 0 for t in result.timings.values())
    assert result.stats["points"] == result.stats["oriented_points"] == len(sphere[0])
    assert result.stats["patches"] > 1 and result.stats["anchored_patches"] == 0
    assert 0.4 < result.stats["mean_winding"] < 0.6
    no_conf = dipole_rs.orient_detailed(sphere[0], network=False, confidence=False)
    assert no_conf.confidence is None and "confidence" not in no_conf.timings
    np.testing.assert_array_equal(no_conf.normals, result.normals)


def test_confidence_through_representatives():
    points, truth = fibonacci_sphere(12000)
    result = dipole_rs.orient_detailed(points, network=False, max_points=3000)
    assert result.stats["oriented_points"] < len(points)
    assert "transfer" in result.timings
    assert result.confidence.shape == (len(points),)
    assert np.mean(result.confidence >= 0.9) > 0.9


def test_confidence_with_the_network(sphere):
    normals, confidence = dipole_rs.orient(sphere[0], return_confidence=True)
    assert np.all((confidence >= 0) & (confidence <= 1))
    assert np.mean(np.einsum("ij,ij->i", normals, sphere[1]) > 0) > 0.99


# --- transfer_orientation ------------------------------------------------------------------


def test_transfer_follows_an_inward_reference():
    reference, truth = fibonacci_sphere(3000)
    scan, scan_truth = fibonacci_sphere(2000, radius=1.002)
    normals = dipole_rs.transfer_orientation(scan, None, reference, -truth, network=False)
    assert np.mean(np.einsum("ij,ij->i", normals, scan_truth) < 0) > 0.99


def test_transfer_propagates_beyond_a_partial_reference():
    mesh = trimesh.creation.icosphere(subdivisions=4)
    scan, truth = sample_cloud(mesh, 6000, seed=1)
    reference, ref_truth = sample_cloud(mesh, 3000, seed=2)
    keep = reference[:, 0] > 0.3  # the reference covers one cap only
    normals, confidence = dipole_rs.transfer_orientation(
        scan, None, reference[keep], -ref_truth[keep], network=False, return_confidence=True
    )
    inward = np.einsum("ij,ij->i", normals, truth) < 0
    assert inward[scan[:, 0] > 0.4].mean() > 0.99  # covered: as the reference says
    assert inward.mean() > 0.97  # the uncovered rest follows by propagation
    assert confidence.shape == (len(scan),)


def test_transfer_accepts_given_normals_and_a_reach():
    reference, truth = fibonacci_sphere(2000)
    scan, scan_truth = fibonacci_sphere(1500)
    signs = np.where(np.arange(1500) % 2 == 0, 1.0, -1.0)[:, None]
    normals = dipole_rs.transfer_orientation(scan, scan_truth * signs, reference, truth, max_distance=0.2, network=False)
    assert np.mean(np.einsum("ij,ij->i", normals, scan_truth) > 0) > 0.99


@pytest.mark.parametrize(
    "change, error, match",
    [
        ({"reference_normals": None}, ValueError, "reference_normals is required"),
        ({"reference_normals": np.zeros((10, 3))}, ValueError, "zero length"),
        ({"reference_normals": np.ones((9, 3))}, ValueError, "rows"),
        ({"reference_points": np.zeros((0, 3)), "reference_normals": np.zeros((0, 3))}, ValueError, "empty"),
        ({"max_distance": 0.0}, ValueError, "max_distance"),
        ({"max_distance": -1.0}, ValueError, "max_distance"),
        ({"normals": np.ones((5, 3))}, ValueError, "rows"),
    ],
)
def test_transfer_bad_input(change, error, match):
    points, truth = fibonacci_sphere(200)
    kwargs = dict(points=points, normals=None, reference_points=points[:10], reference_normals=truth[:10])
    kwargs.update(change)
    with pytest.raises(error, match=match):
        dipole_rs.transfer_orientation(**kwargs, network=False)


# --- the shared kNN graph ------------------------------------------------------------------


def test_prepare_graph_is_shared_by_the_stages(sphere):
    from dipole_rs import _core

    points, _ = sphere
    prep = _core.prepare(points, None, k=0, min_patch_size=30, patch_size=60)
    assert prep["k"] == 20 and prep["knn"].shape == (len(points), 20) and prep["knn"].dtype == np.uint32
    np.testing.assert_array_equal(prep["knn"][:, 0], np.arange(len(points)))
    args = (prep["points"], prep["normals"], prep["labels"])
    built = _core.coherent_patches(*args, k=20)
    shared = _core.coherent_patches(*args, k=20, knn=prep["knn"])
    np.testing.assert_array_equal(built, shared)
    run = lambda **kw: _core.propagate(*args[:1], shared, prep["labels"], prep["areas"], softening=prep["spacing"], k=20, **kw)  # noqa: E731
    np.testing.assert_array_equal(run()["normals"], run(knn=prep["knn"])["normals"])
    bad = prep["knn"].copy()
    bad[5, 0] = 6
    with pytest.raises(ValueError, match="knn row 5"):
        _core.coherent_patches(*args, k=20, knn=bad)
    with pytest.raises(ValueError, match="shape"):
        run(knn=prep["knn"][:-1])

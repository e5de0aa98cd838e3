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


def test_wall_and_stack_evidence_move_the_confidence():
    from dipole_rs.pipeline import _by_thin_walls

    conf = np.array([0.47, 0.47, 0.9, 0.9, 0.9])
    # A face the field had wrong but the side rule backs; a stack's middle face the side rule
    # misreads but its relations hold; a face both say is wrong; a point near a noisy wall's
    # mid-surface; one far from it.
    side = np.array([0.9, -0.4, -0.9, 0.1, 0.9])
    agreement = np.array([0.0, 1.0, -1.0, 0.0, 0.0])
    weight = np.array([0.0, 24.0, 24.0, 0.0, 0.0])
    clean = _by_thin_walls(conf, side, agreement, weight, noisy=False)
    assert np.allclose(clean, [0.95, 1.0, 0.0, 0.9, 0.95])
    # Noisy: where the side rule is the evidence, its distance from the mid-surface caps it.
    noisy = _by_thin_walls(conf, side, agreement, weight, noisy=True)
    assert np.allclose(noisy, [0.95, 1.0, 0.0, 0.5 + 0.5 * 0.1 / 0.9, 0.95])
    # Few relations: the side rule speaks.
    assert np.isclose(_by_thin_walls(conf[1:2], side[1:2], agreement[1:2], np.array([2.0]), noisy=False)[0], 0.47 * 0.6)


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


def test_prepared_cloud_shares_its_graph_with_the_stages(sphere):
    from dipole_rs import _core

    points, _ = sphere
    cloud = _core.prepare(points, None, k=0, min_patch_size=30, patch_size=60)
    assert len(cloud) == len(points) and cloud.k == 20 and "PreparedCloud" in repr(cloud)
    assert cloud.knn.shape == (len(points), 20) and cloud.knn.dtype == np.uint32
    np.testing.assert_array_equal(cloud.knn[:, 0], np.arange(len(points)))
    assert cloud.points.shape == cloud.normals.shape == (len(points), 3)
    assert cloud.labels.shape == cloud.areas.shape == (len(points),) and cloud.planar.dtype == bool
    # The object's stages give what the array-level functions give on the same graph.
    args = (cloud.points, cloud.normals, cloud.labels)
    rule = cloud.coherent_patches()
    np.testing.assert_array_equal(rule, _core.coherent_patches(*args, k=20))
    np.testing.assert_array_equal(rule, _core.coherent_patches(*args, k=20, knn=cloud.knn))
    free = _core.propagate(cloud.points, rule, cloud.labels, cloud.areas, softening=cloud.spacing, k=20, knn=cloud.knn)
    probe = cloud.probe_enclosure(rule, softening=cloud.spacing)
    first = cloud.propagate(rule, softening=cloud.spacing)
    again = cloud.propagate(rule, softening=cloud.spacing)  # reuses the probe's interactions
    np.testing.assert_array_equal(first["normals"], free["normals"])
    np.testing.assert_array_equal(first["normals"], again["normals"])
    assert 0.4 < probe < 0.6 and first["mean_winding"] == pytest.approx(free["mean_winding"])
    bad = cloud.knn.copy()
    bad[5, 0] = 6
    with pytest.raises(ValueError, match="knn row 5"):
        _core.coherent_patches(*args, k=20, knn=bad)
    with pytest.raises(ValueError, match="shape"):
        _core.propagate(cloud.points, rule, cloud.labels, cloud.areas, softening=cloud.spacing, knn=cloud.knn[:-1])


def test_prepared_cloud_checks_stage_inputs(sphere):
    from dipole_rs import _core

    points, _ = sphere
    cloud = _core.prepare(points, None, k=0, min_patch_size=30, patch_size=60)
    rule = cloud.coherent_patches()
    n = len(points)
    with pytest.raises(ValueError, match="normals has 10 rows"):
        cloud.propagate(rule[:10], softening=cloud.spacing)
    with pytest.raises(ValueError, match="confidence 3 is outside"):
        cloud.propagate(rule, np.where(np.arange(n) == 3, 1.5, 1.0), softening=cloud.spacing)
    with pytest.raises(ValueError, match="prior 7 is outside"):
        cloud.propagate(rule, None, np.where(np.arange(n) == 7, np.nan, 0.0), softening=cloud.spacing)
    with pytest.raises(ValueError, match="softening"):
        cloud.probe_enclosure(rule, softening=-1.0)
    with pytest.raises(ValueError, match="nesting_band"):
        cloud.propagate(rule, softening=cloud.spacing, nesting_band=(1.0, 0.0))


def test_certain_prior_skips_work_but_keeps_its_signs(sphere):
    """Where a certain prior decides, diffusion and agreement are not evaluated: those points
    keep the prior's sign and count as fully backed; the rest are measured as before."""
    from dipole_rs import _core

    points, _ = sphere
    cloud = _core.prepare(points, None, k=0, min_patch_size=30, patch_size=60)
    rule = cloud.coherent_patches()
    outward = np.sign(np.einsum("ij,ij->i", rule, cloud.points - cloud.points.mean(axis=0)))
    certain = np.arange(len(points)) % 2 == 0
    prior = np.where(certain, outward, 0.0)
    result = cloud.propagate(rule, None, prior, softening=cloud.spacing, measure_agreement=True)
    signs = np.sign(np.einsum("ij,ij->i", result["normals"], rule))
    np.testing.assert_array_equal(signs[certain], outward[certain])
    np.testing.assert_array_equal(result["field_cos"][certain], 1.0)
    np.testing.assert_array_equal(result["field_strength"][certain], 1.0)
    assert np.all(np.isfinite(result["field_cos"])) and np.median(result["field_cos"][~certain]) > 0.5
    assert np.mean(signs[~certain] == outward[~certain]) > 0.99
    assert 0.4 < result["mean_winding"] < 0.6

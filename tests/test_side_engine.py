"""The Rust side evidence (`_core.side_evidence`) against thin.py's numpy reference."""

import numpy as np
import pytest

import dipole_rs
from dipole_rs import _core, thin


def _wall(n=3000, thickness=1.0, noise=0.05, seed=0):
    """Two noisy faces of a flat wall `thickness` spacings apart, and a bent single sheet."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 40, (n, 2))
    z = np.where(np.arange(n) < n // 2, 0.5, -0.5) * thickness + rng.normal(0, noise, n)
    wall = np.c_[xy, z]
    sheet = np.c_[xy, 3.0 * np.sin(xy[:, 0] / 8.0) + rng.normal(0, noise, n)]
    return wall, sheet


def _both(points, normals):
    knn = _core.knn(np.ascontiguousarray(points), thin.DEFAULT_K)
    rust = thin.side_evidence(points, normals, knn)
    original = thin._side_votes
    try:
        thin._side_votes = lambda *a, **kw: original(*a, **{**kw, "engine": "numpy"})
        reference = thin.side_evidence(points, normals, knn)
    finally:
        thin._side_votes = original
    return rust, reference


@pytest.mark.parametrize("thickness", [1.0, 2.0])
def test_rust_matches_the_numpy_reference_on_a_wall(thickness):
    wall, _ = _wall(thickness=thickness)
    normals = np.tile([0.0, 0.0, 1.0], (len(wall), 1))
    rust, reference = _both(wall, normals)
    assert np.mean(rust != 0) > 0.5  # the wall is seen
    assert np.array_equal(np.sign(rust), np.sign(reference))
    assert np.abs(rust - reference).max() < 1e-4
    # Top face points away from the bottom one: positive; the bottom face negative.
    half = len(wall) // 2
    assert np.mean(rust[:half] > 0) > 0.9 and np.mean(rust[half:] < 0) > 0.9


def test_rust_matches_on_a_single_sheet_and_with_missing_normals():
    _, sheet = _wall()
    normals = np.tile([0.0, 0.0, 1.0], (len(sheet), 1))
    normals[::50] = 0.0  # no normal: neither votes nor gets evidence
    rust, reference = _both(sheet, normals)
    assert np.array_equal(rust, reference) or np.abs(rust - reference).max() < 1e-4
    assert np.all(rust[::50] == 0.0)
    assert np.mean(rust != 0) < 0.05  # one sheet: (almost) no evidence


def test_core_side_evidence_rejects_bad_graphs():
    points = np.random.default_rng(0).normal(size=(50, 3))
    unit = np.tile([0.0, 0.0, 1.0], (50, 1))
    valid = np.ones(50, dtype=bool)
    knn = _core.knn(points, 20).astype(np.uint32)
    params = dict(min_separation=4.5, min_gap=0.5, min_share=0.2, max_lateral=0.4, full_margin=2.0, min_voters=4,
                  full_voters=8, loose_separation=3.0, max_kurtosis=2.0, min_support=0.5)
    bad = knn.copy()
    bad[3, 5] = 50
    with pytest.raises(ValueError, match="out of range"):
        _core.side_evidence(points, unit, valid, bad, k=20, **params)
    with pytest.raises(ValueError, match="k must be"):
        _core.side_evidence(points, unit, valid, knn, k=21, **params)
    with pytest.raises(ValueError, match="rows"):
        _core.side_evidence(points, unit, valid, knn[:10], k=20, **params)
    with pytest.raises(ValueError):
        thin._side_votes(points, unit, valid, knn, k=20, engine="gpu", **params)


def _terrain(n=6000, seed=1):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 60, (n, 2))
    z = 2.0 * np.sin(xy[:, 0] / 9.0) * np.cos(xy[:, 1] / 13.0) + rng.normal(0, 0.02, n)
    return np.c_[xy, z]


def test_two_sheet_share_tells_a_plate_from_a_terrain():
    from dipole_rs import pipeline

    wall, _ = _wall(n=6000, noise=0.02)
    up = np.tile([0.0, 0.0, 1.0], (len(wall), 1))
    terrain = _terrain()
    normals = dipole_rs.estimate_normals(terrain).astype(np.float64)
    assert thin.two_sheet_share(wall, up) > 5 * pipeline.HEIGHT_FIELD_WALL_SHARE
    assert thin.two_sheet_share(terrain, normals) < pipeline.HEIGHT_FIELD_WALL_SHARE / 2


def test_a_terrain_skips_the_thin_wall_stage_and_faces_up():
    result = dipole_rs.orient_detailed(_terrain(), network=False)
    assert result.stats.get("implied_hint") == {"up": [0.0, 0.0, 1.0]}
    assert "thin walls" not in result.timings
    assert np.mean(result.normals[:, 2] > 0) > 0.99

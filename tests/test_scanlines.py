"""Airborne scan lines (much denser along track than across): normals and orientation."""

from __future__ import annotations

import numpy as np
import pytest

import dipole_rs
from dipole_rs import _core, captures


@pytest.fixture(scope="module")
def strip():
    scene = captures.airborne_scene(seed=3, size=(60.0, 40.0), n_buildings=3, n_trees=8)
    return captures.airborne_scan(scene, seed=3, altitude=60.0, anisotropy=5.0)


def judged_error_share(normals, truth):
    judged = np.abs(truth[:, 2]) >= np.cos(np.radians(45))
    err = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", normals, truth)), 0, 1)))
    return np.mean(err[judged] > 45)


def test_jets_do_not_fit_wild_slopes_across_scan_lines(strip):
    # Two or three scan lines in a neighbourhood leave the quadratic across them undetermined;
    # such fits fall back to PCA (without that, most of these normals were off by > 45 deg).
    jets = _core.estimate_normals(strip.points, 20, "jet")
    pca = _core.estimate_normals(strip.points, 20, "pca")
    assert judged_error_share(jets, strip.normals) <= judged_error_share(pca, strip.normals) + 0.01
    assert judged_error_share(jets, strip.normals) < 0.05


def test_auto_k_widens_neighbourhoods_on_scan_lines(strip):
    k = dipole_rs.auto_k(strip.points)
    assert k > 30
    wide = _core.estimate_normals(strip.points, k, "jet")
    assert judged_error_share(wide, strip.normals) < judged_error_share(_core.estimate_normals(strip.points, 20, "jet"), strip.normals)


def test_a_strip_faces_up_without_hints(strip):
    result = dipole_rs.orient_detailed(strip.points, network=False)
    score = captures.judged_score(result.normals, strip.normals, None, strip.points, "aerial")
    assert score["outward"] >= 0.98

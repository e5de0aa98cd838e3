"""The full-resolution pass of large clouds (`pipeline._full_resolution`)."""

import numpy as np

import dipole_rs
from dipole_rs import _core, hints, pipeline


def _sphere(n=20_000, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v.copy(), v


def _options(**changes):
    options = dict(network=False, k=pipeline.AUTO_K, method="jet", grid=0, patch_size=30, min_patch_size=15,
                   softening=1.0, diffusion_passes=1, refine=False, thin_walls=False, confidence=True)
    return {**options, **changes}


def _evidence(points):
    def evidence(rows, subset=slice(None), trusted=None):
        if trusted is None:
            return None
        return hints.prior(points[subset], rows, known=trusted[0], known_normals=trusted[1])

    return evidence


def test_cell_keys_and_their_neighbours():
    points = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.5], [2.5, 0.1, 0.0], [0.9, 0.9, 0.9], [1.5, 1.2, 0.3]])
    lower = points.min(axis=0)
    keys = pipeline._cell_keys(points, 1.0, lower)
    assert keys[0] == keys[1] == keys[3] != keys[2]
    around = pipeline._dilated_cells(keys[:1])
    assert len(around) == 8  # the cell at the corner and its in-range neighbours (no negative index)
    assert keys[4] in around and keys[2] not in around and np.all(np.diff(around) > 0)
    for chunk in (1, 2, 10):
        assert list(pipeline._in_cells(points, 1.0, lower, around, chunk=chunk)) == [0, 1, 3, 4]
    assert list(pipeline._in_cells(points, 1.0, lower, np.sort(keys[2:3]), chunk=2)) == [2]


def test_unsure_flipped_cluster_is_put_right_and_sure_points_keep_their_sign():
    points, truth = _sphere()
    out = truth.copy()
    cluster = np.argsort(np.linalg.norm(points - points[0], axis=1))[:60]
    out[cluster] *= -1  # a wrong piece, as a coarse orientation may leave it
    conf = np.ones(len(points))
    conf[cluster] = 0.4
    decoy = np.argsort(np.linalg.norm(points - points[5000], axis=1))[:40]
    out[decoy] *= -1  # wrong but trusted: the pass must keep it
    reps = _core.representatives(points, 4000)
    stats = pipeline._full_resolution(points, out, conf, reps, 4000, _evidence(points), _options())
    right = np.einsum("ij,ij->i", out, truth) > 0
    assert right[cluster].all()
    assert not right[decoy].any()
    assert 60 <= stats["full_resolution_points"] < len(points) // 2
    assert stats["full_resolution_flips"] == 60
    assert np.all(conf[cluster] > 0.4)


def test_nothing_unsure_nothing_done():
    points, truth = _sphere(2000)
    out, conf = truth.copy(), np.ones(len(points))
    stats = pipeline._full_resolution(points, out, conf, np.arange(0, 2000, 4), 500, _evidence(points), _options())
    assert stats == {"full_resolution_points": 0, "full_resolution_flips": 0}
    assert np.array_equal(out, truth)
    # Unsure points, but representatives nearly as dense as the cloud: nothing to gain.
    out[:50] *= -1
    conf[:50] = 0.3
    stats = pipeline._full_resolution(points, out, conf, np.arange(1200),
                                      1000, _evidence(points), _options())
    assert stats["full_resolution_points"] == 0 and np.array_equal(out[:50], -truth[:50])


def test_large_path_reports_the_pass_and_stays_right():
    points, truth = _sphere(30_000, seed=1)
    result = dipole_rs.orient_detailed(points, network=False, max_points=5000, confidence=False)
    assert result.confidence is None and "full resolution" in result.timings
    assert {"full_resolution_points", "full_resolution_flips"} <= set(result.stats)
    assert np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0) == 1.0


def test_too_few_points_around_the_unsure_ones_are_left_alone():
    points, truth = _sphere()
    points = np.vstack([points, [[5.0, 5.0, 5.0]]])  # a lone unsure point far from the rest
    out = np.vstack([truth, [[0.0, 0.0, 1.0]]])
    conf = np.ones(len(points))
    conf[-1] = 0.3
    reps = _core.representatives(points, 4000)
    stats = pipeline._full_resolution(points, out, conf, reps, 4000, _evidence(points), _options())
    assert stats["full_resolution_points"] == 0 and conf[-1] == 0.3

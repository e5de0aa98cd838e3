"""dipole_rs.refine.winding_slope: the pointwise test against the winding number's slope."""

import numpy as np
import pytest

import dipole_rs
from dipole_rs import refine as refine_module
from dipole_rs.refine import winding_slope

from conftest import fibonacci_sphere, raises_naming_the_argument


def slab(gap_spacings=1.5, side=40, seed=0):
    """Two square sheets of a box ``gap_spacings`` point spacings thick, each facing away from
    the other (a wall; the rim is left open), with a little jitter."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(side, dtype=float), np.arange(side, dtype=float)), axis=-1).reshape(-1, 2)
    top = np.c_[g, np.full(len(g), gap_spacings / 2)]
    bottom = np.c_[g, np.full(len(g), -gap_spacings / 2)]
    points = np.vstack([top, bottom]) + rng.normal(0, 0.02, (2 * len(g), 3))
    normals = np.vstack([np.tile([0.0, 0, 1], (len(g), 1)), np.tile([0.0, 0, -1], (len(g), 1))])
    return points, normals


def test_scattered_wrong_points_on_a_sphere_are_flipped():
    points, outward = fibonacci_sphere(3000)
    wrong = np.zeros(len(points), dtype=bool)
    wrong[::37] = True
    fixed, flips = winding_slope(points, np.where(wrong[:, None], -outward, outward))
    assert np.array_equal(flips, wrong)
    assert np.allclose(fixed, outward)


def test_right_normals_are_left_alone():
    points, outward = fibonacci_sphere(3000)
    fixed, flips = winding_slope(points, outward * 3.0)  # lengths are ignored
    assert not flips.any() and np.allclose(fixed, outward)


def test_works_on_an_open_sheet():
    # A single open sheet: the winding number is about 1/2 on it and falls along the normal.
    rng = np.random.default_rng(1)
    points = np.c_[rng.uniform(0, 40, (3000, 2)), rng.normal(0, 0.02, 3000)]
    up = np.tile([0.0, 0, 1], (3000, 1))
    wrong = rng.random(3000) < 0.03
    interior = np.all((points[:, :2] > 3) & (points[:, :2] < 37), axis=1)
    fixed, flips = winding_slope(points, np.where(wrong[:, None], -up, up))
    assert np.array_equal(flips[interior], wrong[interior])


def test_the_step_stays_inside_a_thin_wall():
    # Faces 1.5 spacings apart: a fixed step of a spacing would reach past the mid-surface
    # from points whose normals are right; the step shortened by the other sheet does not.
    points, normals = slab(1.5)
    wrong = np.zeros(len(points), dtype=bool)
    wrong[::29] = True
    _, flips = winding_slope(points, np.where(wrong[:, None], -normals, normals))
    inner = np.all((points[:, :2] > 4) & (points[:, :2] < 35), axis=1)
    assert np.array_equal(flips[inner], wrong[inner])


def two_slabs():
    """Two slabs one spacing thick, one spacing apart (four sheets at z = 0, 1, 2, 3)."""
    lower, lower_normals = slab(1.0, seed=1)
    upper, upper_normals = slab(1.0, seed=2)
    return np.vstack([lower + [0, 0, 0.5], upper + [0, 0, 2.5]]), np.vstack([lower_normals, upper_normals])


@pytest.mark.parametrize("fixed_step", [False, True])
def test_the_step_stays_inside_a_stack(monkeypatch, fixed_step):
    # A face of the lower slab facing the gap: a step of 1.5 spacings ahead lands inside the
    # upper slab (winding number about 1), one behind lands above the lower slab's other face
    # (about 0), so right points would be flipped. The step shortened by the nearest other
    # sheet (one spacing away) stays in the gap and in the slab.
    points, normals = two_slabs()
    if fixed_step:
        monkeypatch.setattr(refine_module, "SLOPE_GAP_SHARE", 100.0)
        monkeypatch.setattr(refine_module, "SLOPE_STEP", 1.5)
    _, flips = winding_slope(points, normals)
    inner = np.all((points[:, :2] > 4) & (points[:, :2] < 35), axis=1)
    if fixed_step:
        assert flips[inner].mean() > 0.2
    else:
        assert not flips[inner].any()


def test_protected_points_keep_their_sign():
    points, outward = fibonacci_sphere(3000)
    wrong = np.zeros(len(points), dtype=bool)
    wrong[::37] = True
    protect = wrong.copy()
    protect[::74] = False
    fixed, flips = winding_slope(points, np.where(wrong[:, None], -outward, outward), protect=protect)
    assert np.array_equal(flips, wrong & ~protect)


def test_a_given_graph_and_areas_are_used_like_the_built_ones():
    points, outward = fibonacci_sphere(2000)
    normals = outward.copy()
    normals[::41] *= -1
    from dipole_rs import _core

    graph = _core.knn(points, 20)
    far = points[graph[:, -1]]
    areas = np.pi * np.sum((far - points) ** 2, axis=1) / 20
    a = winding_slope(points, normals)
    b = winding_slope(points, normals, neighbours=graph, areas=areas)
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[0], b[0])


def test_tiny_clouds_pass_through():
    fixed, flips = winding_slope(np.eye(3), np.eye(3))
    assert not flips.any() and np.allclose(fixed, np.eye(3))


def test_orient_runs_it_without_hints_and_not_with_one():
    points, outward = fibonacci_sphere(3000)
    result = dipole_rs.orient_detailed(points, network=False)
    assert "winding slope" in result.timings and result.stats["slope_flips"] >= 0
    hinted = dipole_rs.orient_detailed(points, network=False, viewpoint=[0.0, 0.0, 0.0])
    assert "winding slope" not in hinted.timings and hinted.stats["slope_flips"] == 0
    unrefined = dipole_rs.orient_detailed(points, network=False, refine=False)
    assert "winding slope" not in unrefined.timings


@pytest.mark.parametrize(
    "kwargs, error, name",
    [
        (dict(points="abc"), TypeError, "points"),
        (dict(points=np.zeros((10, 2))), ValueError, "points"),
        (dict(normals=np.zeros((10, 3))), ValueError, "normals"),
        (dict(normals=np.full((10, 3), np.nan)), ValueError, "normals"),
        (dict(areas=-np.ones(10)), ValueError, "areas"),
        (dict(areas=np.ones(9)), ValueError, "areas"),
        (dict(k=1), ValueError, "k"),
        (dict(k=2.5), TypeError, "k"),
        (dict(neighbours=np.zeros((9, 3), dtype=int)), ValueError, "neighbours"),
        (dict(softening=-1.0), ValueError, "softening"),
        (dict(theta=1.0), ValueError, "theta"),
        (dict(protect=np.ones(9, dtype=bool)), ValueError, "protect"),
        (dict(protect=np.ones(10)), ValueError, "protect"),
    ],
)
def test_bad_input_names_the_argument(kwargs, error, name):
    raises_naming_the_argument(winding_slope, kwargs, error, name)


def test_margin_is_that_of_the_returned_signs():
    points, outward = fibonacci_sphere(3000)
    wrong = np.zeros(len(points), dtype=bool)
    wrong[::37] = True
    fixed, flips, margin = winding_slope(points, np.where(wrong[:, None], -outward, outward), return_margin=True)
    assert margin.shape == (len(points),) and margin.dtype == np.float64
    assert np.all(margin > 0)  # every returned sign is backed by the slope
    # Only the points beside a sign change are tested; the smooth rest is not (inf).
    tested = np.isfinite(margin)
    assert tested[wrong].all() and 0.1 < tested.mean() < 0.9
    # Taken in the field of the given signs: with the wrong points mended, nothing is left to test.
    again, no_flips, after = winding_slope(points, fixed, return_margin=True)
    assert not no_flips.any() and np.allclose(again, fixed) and np.isinf(after).all()
    with pytest.raises(TypeError, match="return_margin"):
        winding_slope(points, outward, return_margin=1)


def test_smooth_points_are_not_tested():
    # A region of 40 points turned inward: its inner points agree with all their neighbours,
    # so only its rim (and the points beside it) are tested.
    points, outward = fibonacci_sphere(3000)
    wrong = np.argsort(np.linalg.norm(points - outward[0], axis=1))[:40]
    normals = outward.copy()
    normals[wrong] *= -1
    _, flips, margin = winding_slope(points, normals, return_margin=True)
    assert np.isinf(margin[wrong]).any() and np.isfinite(margin[wrong]).any()
    assert flips[wrong].any() and not flips[np.setdiff1d(np.arange(len(points)), wrong)].any()


def test_the_slope_margin_caps_the_confidence(monkeypatch):
    from dipole_rs import pipeline
    import trimesh

    # A box: the points along its edges (neighbours' normals 90 degrees apart) are tested.
    points, _ = trimesh.sample.sample_surface(trimesh.creation.box(), 4000, seed=0)
    _, confidence = dipole_rs.orient(points, network=False, return_confidence=True)
    # A margin no sign reaches: every tested point's confidence drops to 1/2, the rest keep theirs.
    monkeypatch.setattr(pipeline, "SLOPE_SURE_MARGIN", 1e6)
    _, capped = dipole_rs.orient(points, network=False, return_confidence=True)
    assert np.all(capped <= confidence + 1e-6)
    lowered = capped < confidence - 1e-6
    assert 0.01 < lowered.mean() < 0.9 and capped[lowered].max() <= 0.5 + 1e-3


def test_the_neighbour_tests_are_the_numpy_rule():
    # `_core.slope_rows` against the rule it replaced, written out in numpy: rough where some
    # neighbour's normal has a cosine of at most SLOPE_SMOOTH (NaN counts as rough), and the
    # nearest neighbour at least SLOPE_SHEET_GAP spacings off the tangent plane with |cos| >=
    # SLOPE_PARALLEL. A slab with random normals on a few points gives every case.
    from dipole_rs import _core

    points, normals = slab(2.5)
    rng = np.random.default_rng(4)
    normals = normals.copy()
    noisy = rng.choice(len(points), 300, replace=False)
    normals[noisy] = rng.normal(size=(300, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    neighbours = _core.knn(points, 21)
    spacing = 1.0
    rough, nearest = _core.slope_rows(points, normals, neighbours, spacing=spacing, smooth=refine_module.SLOPE_SMOOTH,
                                      parallel=refine_module.SLOPE_PARALLEL, sheet_gap=refine_module.SLOPE_SHEET_GAP)
    near = neighbours[:, 1:]
    dots = np.einsum("ij,ikj->ik", normals, normals[near])
    height = np.abs(np.einsum("ij,ikj->ik", normals, points[near] - points[:, None, :])) / spacing
    expected_nearest = np.where((np.abs(dots) >= refine_module.SLOPE_PARALLEL) & (height > refine_module.SLOPE_SHEET_GAP),
                                height, np.inf).min(axis=1)
    np.testing.assert_array_equal(rough, ~(dots > refine_module.SLOPE_SMOOTH).all(axis=1))
    np.testing.assert_allclose(nearest, expected_nearest, rtol=1e-12)
    assert 0 < rough.mean() < 1 and 0 < np.isfinite(nearest).mean() < 1
    nan = normals.copy()
    nan[0] = np.nan
    assert _core.slope_rows(points, nan, neighbours, spacing=1.0, smooth=0.5, parallel=0.8, sheet_gap=0.7)[0][0]
    with pytest.raises(ValueError, match="spacing"):
        _core.slope_rows(points, normals, neighbours, spacing=0.0, smooth=0.5, parallel=0.8, sheet_gap=0.7)
    with pytest.raises(ValueError, match="neighbours"):
        _core.slope_rows(points, normals, neighbours[:-1], spacing=1.0, smooth=0.5, parallel=0.8, sheet_gap=0.7)


def test_surface_level_tells_a_closed_cloud_from_itself_inside_out():
    from dipole_rs.refine import surface_level
    from conftest import fibonacci_sphere

    points, normals = fibonacci_sphere(3000)
    assert 0.4 < surface_level(points, normals) < 0.6
    assert -0.6 < surface_level(points, -normals) < -0.4
    # An open cap encloses little either way.
    cap = points[:, 2] > 0.7
    assert abs(surface_level(points[cap], normals[cap])) < 0.2
    # Pairs 1e-12 apart: read off the points, the level stays finite and the same.
    twins = np.vstack([points, points + 1e-12])
    assert 0.4 < surface_level(twins, np.vstack([normals, normals])) < 0.6

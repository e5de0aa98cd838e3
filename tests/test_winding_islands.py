"""dipole_rs.refine.winding_islands: small regions tested against the winding number of the rest."""

import numpy as np
import pytest

import dipole_rs
from dipole_rs import _core
from dipole_rs.refine import ISLAND_MARGIN, winding_islands, winding_slope

from conftest import fibonacci_sphere, raises_naming_the_argument


def caps(points, centres, radius):
    """(n,) bool: the points within `radius` of any of the unit `centres` (caps of a unit sphere)."""
    return np.any(points @ np.asarray(centres, dtype=float).T > np.cos(radius), axis=1)


def test_inward_caps_that_the_slope_test_keeps_are_flipped():
    # Caps of 10-60 points turned inward: their inner points agree with all their neighbours
    # and go untested by `winding_slope`, whose rim points also see the cap's own dipoles.
    points, outward = fibonacci_sphere(6000)
    wrong = caps(points, [[0, 0, 1], [1, 0, 0], [0, -0.6, -0.8]], 0.2) | caps(points, [[0, 1, 0]], 0.08)
    sizes = [int(c.sum()) for c in (caps(points, [[0, 0, 1]], 0.2), caps(points, [[0, 1, 0]], 0.08))]
    assert sizes[0] > 50 and 5 <= sizes[1] <= 15
    normals = np.where(wrong[:, None], -outward, outward)
    _, slope_flips = winding_slope(points, normals)
    assert slope_flips.sum() < wrong.sum() / 2  # the pointwise test leaves most of them
    fixed, flips, margin = winding_islands(points, normals, return_margin=True)
    assert np.array_equal(flips, wrong)
    assert np.all(np.einsum("ij,ij->i", fixed, outward) > 0.999)
    assert np.all(margin[flips] > ISLAND_MARGIN)
    # The rest is one piece, larger than an island: untested.
    assert np.all(np.isinf(margin[~wrong]))


def test_right_islands_are_kept():
    # A thin rod: each end cap is a piece of its own (its normals turn 90 degrees from the
    # side's) and under 2% of the points; both are right and stay so, and turned inward both
    # flip back.
    rng = np.random.default_rng(3)
    side_count, cap_count = 9000, 120
    t = rng.uniform(0, 2 * np.pi, side_count)
    side = np.c_[0.05 * np.cos(t), 0.05 * np.sin(t), rng.uniform(-1, 1, side_count)]
    side_normals = np.c_[np.cos(t), np.sin(t), np.zeros(side_count)]
    r = 0.05 * np.sqrt(rng.uniform(0, 1, (2, cap_count)))
    a = rng.uniform(0, 2 * np.pi, (2, cap_count))
    top = np.c_[r[0] * np.cos(a[0]), r[0] * np.sin(a[0]), np.ones(cap_count)]
    bottom = np.c_[r[1] * np.cos(a[1]), r[1] * np.sin(a[1]), -np.ones(cap_count)]
    points = np.vstack([side, top, bottom])
    outward = np.vstack([side_normals, np.tile([0, 0, 1.0], (cap_count, 1)), np.tile([0, 0, -1.0], (cap_count, 1))])
    _, flips, margin = winding_islands(points, outward, return_margin=True)
    assert not flips.any()
    assert np.all(margin[side_count:] > ISLAND_MARGIN)  # the caps were tested and passed clearly
    turned = outward.copy()
    turned[side_count:] *= -1
    fixed, flips = winding_islands(points, turned)
    # A cap point at the rim whose neighbours are the side's is a piece of its own, beside a
    # cap still turned inward: the rest's field is no clear guide there.
    assert not flips[:side_count].any() and flips[side_count:].mean() > 0.98
    assert np.allclose(fixed[flips], outward[flips])


def test_right_normals_are_left_alone():
    points, outward = fibonacci_sphere(3000)
    fixed, flips = winding_islands(points, outward * 2.0)  # lengths are ignored
    assert not flips.any() and np.allclose(fixed, outward)


def test_an_island_holding_a_protected_point_keeps_its_sign():
    points, outward = fibonacci_sphere(6000)
    first, second = caps(points, [[0, 0, 1]], 0.2), caps(points, [[1, 0, 0]], 0.2)
    normals = np.where((first | second)[:, None], -outward, outward)
    protect = np.zeros(len(points), dtype=bool)
    protect[np.flatnonzero(first)[0]] = True
    _, flips = winding_islands(points, normals, protect=protect)
    assert np.array_equal(flips, second)


def test_a_given_graph_and_areas_are_used_like_the_built_ones():
    points, outward = fibonacci_sphere(4000)
    normals = np.where(caps(points, [[0, 0, 1]], 0.2)[:, None], -outward, outward)
    graph = _core.knn(points, 20)
    far = points[graph[:, -1]]
    areas = np.pi * np.sum((far - points) ** 2, axis=1) / 20
    a = winding_islands(points, normals)
    b = winding_islands(points, normals, neighbours=graph, areas=areas)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_tiny_clouds_pass_through():
    fixed, flips, margin = winding_islands(np.eye(3), np.eye(3), return_margin=True)
    assert not flips.any() and np.allclose(fixed, np.eye(3)) and np.all(np.isinf(margin))


@pytest.mark.parametrize("kwargs, error, name", [
    (dict(neighbours=np.zeros((10, 5), dtype=np.int64)), ValueError, "neighbours"),
    (dict(neighbours=np.zeros((10, 12))), TypeError, "neighbours"),
    (dict(k=5), ValueError, "k"),
    (dict(theta=1.0), ValueError, "theta"),
    (dict(softening=-1.0), ValueError, "softening"),
    (dict(protect=np.zeros(3, dtype=bool)), ValueError, "protect"),
    (dict(return_margin="yes"), TypeError, "return_margin"),
    (dict(normals=np.zeros((10, 3))), ValueError, "normals"),
    (dict(areas=-np.ones(10)), ValueError, "areas"),
])
def test_bad_arguments_are_named(kwargs, error, name):
    raises_naming_the_argument(winding_islands, kwargs, error, name)


def test_orient_runs_it_without_hints_and_not_with_one():
    points, outward = fibonacci_sphere(3000)
    result = dipole_rs.orient_detailed(points, network=False)
    assert "winding islands" in result.timings and result.stats["island_flips"] >= 0
    hinted = dipole_rs.orient_detailed(points, network=False, viewpoint=[0.0, 0.0, 0.0])
    assert "winding islands" not in hinted.timings and hinted.stats["island_flips"] == 0


def _box_faces(lower, upper, h):
    """Points on the six faces of the box [lower, upper] on a grid of spacing ~h (cell centres,
    so no two faces share a point) and their outward normals."""
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    points, normals = [], []
    for axis in range(3):
        a, b = [c for c in range(3) if c != axis]
        ua = np.linspace(lower[a], upper[a], max(int(round((upper[a] - lower[a]) / h)), 1) + 1)
        ub = np.linspace(lower[b], upper[b], max(int(round((upper[b] - lower[b]) / h)), 1) + 1)
        ga, gb = np.meshgrid((ua[:-1] + ua[1:]) / 2, (ub[:-1] + ub[1:]) / 2, indexing="ij")
        for side, level in ((-1.0, lower[axis]), (1.0, upper[axis])):
            face = np.zeros((ga.size, 3))
            face[:, a], face[:, b], face[:, axis] = ga.ravel(), gb.ravel(), level
            normal = np.zeros(3)
            normal[axis] = side
            points.append(face)
            normals.append(np.tile(normal, (ga.size, 1)))
    return np.vstack(points), np.vstack(normals)


def _boxes_across_a_gap(h=0.04, gap=1.5):
    """Two boxes whose facing sides are `gap` spacings apart, and a disc of their left box's
    facing side (normal +x) turned: it then agrees with the right box's side across the gap."""
    half = gap * h / 2
    left, left_normals = _box_faces([-1.0, -0.5, -0.5], [-half, 0.5, 0.5], h)
    right, right_normals = _box_faces([half, -0.5, -0.5], [1.0, 0.5, 0.5], h)
    points, outward = np.vstack([left, right]), np.vstack([left_normals, right_normals])
    facing = np.isclose(points[:, 0], -half) & (outward[:, 0] > 0)
    disc = facing & (np.hypot(points[:, 1] - 0.1, points[:, 2] - 0.05) < 0.1)
    return points, outward, disc


def test_a_region_that_agrees_with_the_sheet_across_a_gap_is_flipped():
    # The disc's points have the right box's facing side 1.5 spacings away among their 10
    # nearest, with the same normals: only the tangent-plane cut parts them from it.
    points, outward, disc = _boxes_across_a_gap()
    assert 15 <= disc.sum() <= 40
    normals = np.where(disc[:, None], -outward, outward)
    fixed, flips = winding_islands(points, normals)
    assert np.array_equal(flips, disc)
    assert np.allclose(fixed, outward)


def test_without_the_tangent_cut_the_region_joins_the_sheet_across(monkeypatch):
    import dipole_rs.refine as refine

    points, outward, disc = _boxes_across_a_gap()
    normals = np.where(disc[:, None], -outward, outward)
    monkeypatch.setattr(refine, "ISLAND_TANGENT", 1.0)
    _, flips, margin = winding_islands(points, normals, return_margin=True)
    assert not flips.any() and np.all(np.isinf(margin[disc]))  # one piece with the right box: untested


def test_noisy_clouds_keep_every_agreeing_edge(monkeypatch):
    # With the points scattered off their planes by a quarter of their spacing or more, the
    # offsets along the normal are the noise's: the cut is off, as if its share were 1.
    import dipole_rs.refine as refine

    points, outward, disc = _boxes_across_a_gap()
    noisy = points + 0.012 * np.random.default_rng(5).standard_normal(points.shape)
    normals = np.where(disc[:, None], -outward, outward)
    assert refine._noise(noisy, normals, _core.knn(noisy, 11)) >= refine.ISLAND_TANGENT_MAX_NOISE
    with_cut = winding_islands(noisy, normals, return_margin=True)
    monkeypatch.setattr(refine, "ISLAND_TANGENT", 1.0)
    without = winding_islands(noisy, normals, return_margin=True)
    assert all(np.array_equal(a, b) for a, b in zip(with_cut, without))

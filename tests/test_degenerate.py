"""Degenerate clouds: each gets a correct answer or a clear error, never a crash, never NaN.

"Clear error" means `ValueError` (a `DipoleRsError` is one) with a message, and not a Rust
panic that the bindings turned into "internal error". Whatever comes back is (n, 3) float32,
finite and of unit length.
"""

import numpy as np
import pytest

from dipole_rs import DipoleRsError, dipole_field, estimate_normals, orient, winding_number

from conftest import fibonacci_sphere


def outward(normals, truth):
    return float(np.mean(np.einsum("ij,ij->i", normals, truth) > 0))


def assert_unit_normals(normals, n):
    assert isinstance(normals, np.ndarray)
    assert normals.shape == (n, 3) and normals.dtype == np.float32
    assert np.all(np.isfinite(normals)), "NaN/inf normals"
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5), "normals are not unit length"


def result_or_clear_error(fn, points, **kwargs):
    """The normals, or None after checking that the refusal is a deliberate ValueError."""
    try:
        normals = fn(points, **kwargs)
    except ValueError as e:
        text = str(e)
        assert text and "internal error" not in text, f"{type(e).__name__}: {text}"
        return None
    assert_unit_normals(normals, len(points))
    return normals


def orient_nn(points, **kwargs):
    return orient(points, network=False, **kwargs)


BOTH = pytest.mark.parametrize("fn", [orient_nn, estimate_normals], ids=["orient", "estimate_normals"])


# ------------------------------------------------------------------------------------------
# Tiny and empty clouds


@BOTH
def test_empty_cloud_is_a_clear_error(fn):
    with pytest.raises(DipoleRsError, match="empty"):
        fn(np.zeros((0, 3)))


@BOTH
@pytest.mark.parametrize("n", [1, 2])
def test_one_or_two_points(fn, n):
    points = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])[:n]
    with pytest.raises(DipoleRsError, match="at least 3|coincide|one line"):
        fn(points)


@BOTH
@pytest.mark.parametrize("copies", [0, 7])
@pytest.mark.parametrize("offset", [0.0, 1e6])
def test_points_on_one_line_are_a_clear_error(fn, copies, offset):
    """A line has no surface normal: refused by name, not given arbitrary perpendiculars
    (which the fits once returned, all alike)."""
    t = np.linspace(0.0, 1.0, 60)
    points = np.c_[t, 2.0 * t + 1.0, -3.0 * t] + offset
    points = np.vstack([points, points[:copies]])
    with pytest.raises(DipoleRsError, match="the points lie on one line"):
        fn(points)


def test_a_line_beside_far_junk_is_refused_and_far_junk_on_a_line_is_not():
    """The test is of the bulk: far records neither hide a line nor make a sphere one (at
    their scale a sphere of radius 1 is below the coordinates' precision)."""
    t = np.linspace(0.0, 1.0, 1000)
    far = np.array([[1e12, 0.0, 0.0], [-1e12, 0.0, 0.0], [0.0, 1e12, 0.0]])
    with pytest.raises(DipoleRsError, match=r"lie on one line \(1000 distinct, apart from 3 far away\)"):
        orient_nn(np.vstack([np.c_[t, t, t], far]))
    points, truth = fibonacci_sphere(3000)
    normals = orient_nn(np.vstack([points, far * 1e296]))  # near the float range: no line test of theirs
    assert outward(normals[:3000], truth) >= 0.99


def test_a_line_with_given_normals_is_oriented():
    """With normals given only their signs are chosen, which a line allows."""
    t = np.linspace(0.0, 1.0, 60)
    points = np.c_[t, t, np.zeros_like(t)]
    given = np.tile([0.0, 0.0, 1.0], (60, 1)) * np.where(np.arange(60) % 2, -1.0, 1.0)[:, None]
    out = orient_nn(points, normals=given)
    assert np.allclose(np.abs(out[:, 2]), 1.0)


@BOTH
def test_near_a_line_is_oriented(fn):
    """Points off a line by more than rounding are a (very thin) surface, not refused."""
    t = np.linspace(0.0, 1.0, 200)
    wiggle = np.random.default_rng(0).normal(0.0, 1e-6, 200)
    assert_unit_normals(fn(np.c_[t, wiggle, np.zeros_like(t)]), 200)


@BOTH
@pytest.mark.parametrize("n", [3, 4, 5, 6, 7, 10, 19, 20, 21])
def test_fewer_points_than_k(fn, n):
    points, truth = fibonacci_sphere(n)
    normals = result_or_clear_error(fn, points, k=20)
    assert normals is not None, f"{n} points on a sphere should be accepted"


@pytest.mark.parametrize("k", [3, 5, 8])
def test_k_larger_than_the_cloud_and_minimal_k(k):
    points, truth = fibonacci_sphere(6)
    assert_unit_normals(orient_nn(points, k=k), 6)
    assert_unit_normals(estimate_normals(points, k=k), 6)


def test_three_points_normal_is_the_triangle_normal():
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for normals in (orient_nn(points), estimate_normals(points, k=3)):
        assert np.allclose(np.abs(normals[:, 2]), 1.0, atol=1e-6)


@BOTH
@pytest.mark.parametrize("n", [1, 2, 50, 5000])
def test_all_points_identical(fn, n):
    points = np.tile([[3.0, -1.0, 2.5]], (n, 1))
    with pytest.raises(DipoleRsError, match=f"all {n} points coincide"):  # every row counted, not the one distinct
        fn(points)


@BOTH
def test_two_distinct_positions_many_copies(fn):
    points = np.repeat([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], 40, axis=0)
    result_or_clear_error(fn, points)


# ------------------------------------------------------------------------------------------
# Duplicates


@pytest.mark.parametrize("method", ["jet", "pca"])
def test_every_point_repeated_five_times(method):
    points, truth = fibonacci_sphere(1000)
    points, truth = np.repeat(points, 5, axis=0), np.repeat(truth, 5, axis=0)
    normals = orient_nn(points, method=method)
    assert_unit_normals(normals, len(points))
    assert outward(normals, truth) >= 0.99


@pytest.mark.parametrize("where", ["on-surface", "centre"])
def test_half_the_cloud_is_one_point(where):
    points, truth = fibonacci_sphere(1500)
    blob = points[:1] if where == "on-surface" else np.zeros((1, 3))
    cloud = np.vstack([points, np.repeat(blob, 1500, axis=0)])
    normals = orient_nn(cloud)
    assert_unit_normals(normals, len(cloud))
    assert outward(normals[:1500], truth) >= 0.99
    assert_unit_normals(estimate_normals(cloud), len(cloud))


def test_near_duplicates_far_below_the_spacing():
    """Pairs 1e-12 (relative) apart: zero-length kNN edges and tiny areas, still oriented."""
    points, truth = fibonacci_sphere(1500)
    cloud = np.vstack([points, points + 1e-12])
    for softening in (0.0, 1.0):
        normals = orient_nn(cloud, softening=softening)
        assert_unit_normals(normals, len(cloud))
        assert outward(normals, np.vstack([truth, truth])) >= 0.99


# ------------------------------------------------------------------------------------------
# Lines and planes


@BOTH
@pytest.mark.parametrize("n", [3, 10, 300])
def test_collinear_points(fn, n):
    direction = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    points = np.linspace(-1, 1, n)[:, None] * direction + np.array([5.0, 0.0, -2.0])
    normals = result_or_clear_error(fn, points)
    if normals is not None:
        # Any normal of a line is perpendicular to it.
        assert np.max(np.abs(normals @ direction)) < 1e-5


def test_collinear_with_duplicates_and_two_lines():
    t = np.linspace(0, 1, 100)[:, None]
    line = np.hstack([t, 0 * t, 0 * t])
    cloud = np.vstack([line, line, line + [0.0, 0.0, 1e-9]])
    result_or_clear_error(orient_nn, cloud)
    result_or_clear_error(estimate_normals, cloud)


@pytest.mark.parametrize("layout", ["grid", "random", "random-tilted", "far-offset"])
def test_planar_cloud_is_consistent(layout):
    rng = np.random.default_rng(3)
    if layout == "grid":
        u, v = np.meshgrid(np.linspace(0, 1, 40), np.linspace(0, 2, 40))
        points = np.stack([u.ravel(), v.ravel(), np.full(u.size, 3.0)], axis=1)
    else:
        points = np.hstack([rng.random((3000, 2)) * 10, np.zeros((3000, 1))])
    axis = np.array([0.0, 0.0, 1.0])
    if layout == "random-tilted":
        rotation = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        points, axis = points @ rotation, rotation.T @ axis
    if layout == "far-offset":
        points = points + 1e6
    normals = orient_nn(points)
    assert_unit_normals(normals, len(points))
    along = normals.astype(np.float64) @ axis
    assert np.allclose(np.abs(along), 1.0, atol=1e-5), "normals are not perpendicular to the plane"
    assert np.all(along > 0) or np.all(along < 0), "a plane's normals must all point to one side"


def test_two_parallel_planes_each_consistent():
    rng = np.random.default_rng(4)
    a = np.hstack([rng.random((1500, 2)), np.zeros((1500, 1))])
    b = np.hstack([rng.random((1500, 2)), np.full((1500, 1), 0.5)])
    normals = orient_nn(np.vstack([a, b]))
    assert_unit_normals(normals, 3000)
    for part in (normals[:1500, 2], normals[1500:, 2]):
        assert np.all(part > 0.999) or np.all(part < -0.999)


# ------------------------------------------------------------------------------------------
# Several objects, extreme scales and offsets


@pytest.mark.parametrize("count, n", [(2, 1500), (3, 1500), (2, 500), (3, 300), (3, 1000)])
def test_disconnected_spheres_are_all_outward(count, n):
    """Spheres of radius 1, 0.5 and 2, n points each, well apart: each must be outward.

    A regression test: the greedy patch signs are only meaningful inside one connected
    object, and a separate object once came out entirely inverted (0% outward) before a
    per-object outward decision followed; with diffusion on, a small sphere that is a single
    patch was also flipped point by point by the field of the far-away other sphere (about
    300 of 500 points flipped, 60-74% outward).
    """
    specs = [((0.0, 0.0, 0.0), 1.0), ((5.0, 0.0, 0.0), 0.5), ((0.0, 7.0, 3.0), 2.0)][:count]
    parts = [fibonacci_sphere(n, r, c) for c, r in specs]
    points = np.vstack([p for p, _ in parts])
    truth = np.vstack([t for _, t in parts])
    normals = orient_nn(points)
    assert_unit_normals(normals, len(points))
    scores = [outward(normals[n * i : n * (i + 1)], truth[n * i : n * (i + 1)]) for i in range(count)]
    assert min(scores) >= 0.99, f"outward share per sphere: {scores}"


def test_nested_spheres_are_not_crashes():
    """A sphere inside a sphere (a thick shell): outer normals outward."""
    outer, t_outer = fibonacci_sphere(2000, 1.0)
    inner, _ = fibonacci_sphere(800, 0.3)
    normals = orient_nn(np.vstack([outer, inner]))
    assert_unit_normals(normals, 2800)
    assert outward(normals[:2000], t_outer) >= 0.99


@pytest.mark.parametrize(
    "radius, centre",
    [
        (5e6, (0.0, 0.0, 0.0)),  # 1e7 extent
        (0.01, (1e6, 1e6, 1e6)),  # millimetre detail at 1e6
        (0.01, (1e6, -1e6, 3e5)),
        (1e-3, (1e9, 0.0, 0.0)),
        (1e-7, (0.0, 0.0, 0.0)),
        (1e-200, (0.0, 0.0, 0.0)),
        (1e200, (0.0, 0.0, 0.0)),
        (1e300, (0.0, 0.0, 0.0)),
    ],
    ids=["extent-1e7", "0.01-at-1e6", "0.01-at-mixed-1e6", "1e-3-at-1e9", "radius-1e-7", "radius-1e-200", "radius-1e200", "radius-1e300"],
)
def test_extreme_scales_and_offsets_are_outward(radius, centre):
    points, truth = fibonacci_sphere(2000, radius, centre)
    normals = orient_nn(points)
    assert_unit_normals(normals, len(points))
    assert outward(normals, truth) >= 0.99


def test_float32_input_far_from_origin():
    points, truth = fibonacci_sphere(2000, 10.0, (1e4, 1e4, -1e4))
    normals = orient_nn(points.astype(np.float32))
    assert_unit_normals(normals, len(points))
    assert outward(normals, truth) >= 0.99


def test_subnormal_coordinates():
    """Coordinates ~1e-310 (subnormal): the unit-cube scale 1/extent overflows to inf. This
    used to give NaN coordinates and a kNN panic ('index out of bounds')."""
    points, truth = fibonacci_sphere(500, 1e-310)
    normals = result_or_clear_error(orient_nn, points)
    assert normals is not None
    assert outward(normals, truth) >= 0.99
    assert result_or_clear_error(estimate_normals, points) is not None


def test_span_beyond_the_largest_float_is_a_clear_error():
    points = np.array([[-1e308, 0, 0], [1e308, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    for fn in (orient_nn, estimate_normals):
        with pytest.raises(ValueError, match="span|large") as e:
            fn(points)
        assert "coincide" not in str(e.value)


def test_below_the_relative_precision_is_coincident():
    """Millimetre 'detail' at 1e15 is rounding noise: refused as coincident, not oriented."""
    points = np.full((100, 3), 1e15) + np.random.default_rng(0).random((100, 3)) * 1e-4
    with pytest.raises(DipoleRsError, match="coincide"):
        orient_nn(points)


def test_one_outlier_far_away():
    """A unit sphere plus one point 1e5 away: the sphere must still be outward.

    A regression test: the outlier's kNN area (pi r_k^2 / k with r_k ~ 1 unit cube) is ~1e11
    times a sphere point's, and it once dominated every area-weighted statistic (the spacing
    10^4 times too large, the mean winding number the outlier's ~0), so that the global sign
    fell back to the open/flat rule and inverted the sphere (0% outward). Far points are now
    oriented apart from the bulk (`dipole_rs.artefacts.far_apart`).
    """
    points, truth = fibonacci_sphere(2000)
    cloud = np.vstack([points, [[1e5, 0.0, 0.0]]])
    normals = orient_nn(cloud)
    assert_unit_normals(normals, len(cloud))
    assert outward(normals[:2000], truth) >= 0.99


@pytest.mark.parametrize("kind", ["sphere", "sphere-x5", "half-one-point", "collinear", "plane", "two-positions"])
def test_the_subsampled_path_on_degenerate_clouds(kind):
    """`max_points` below the cloud size: representatives, then orientation transfer."""
    points, truth = fibonacci_sphere(1200)
    if kind == "sphere-x5":
        points, truth = np.repeat(points, 5, axis=0), np.repeat(truth, 5, axis=0)
    elif kind == "half-one-point":
        points = np.vstack([points, np.repeat(points[:1], 1200, axis=0)])
        truth = np.vstack([truth, np.repeat(truth[:1], 1200, axis=0)])
    elif kind == "collinear":
        points, truth = np.linspace(0, 1, 1200)[:, None] * [[1.0, 1.0, 0.0]], None
    elif kind == "plane":
        g = np.random.default_rng(5).random((1200, 2))
        points, truth = np.hstack([g, np.zeros((1200, 1))]), None
    elif kind == "two-positions":
        points, truth = np.repeat([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 600, axis=0), None
    normals = result_or_clear_error(orient_nn, points, max_points=300)
    if kind.startswith("sphere") or kind == "half-one-point":
        assert normals is not None
        assert outward(normals[:1200], truth[:1200]) >= 0.99
    if kind == "plane" and normals is not None:
        assert np.all(normals[:, 2] > 0.999) or np.all(normals[:, 2] < -0.999)


# ------------------------------------------------------------------------------------------
# Field evaluation: empty, single, coincident, near and far


P, N = fibonacci_sphere(600)


@pytest.mark.parametrize("theta", [0.0, 0.5])
def test_fields_with_empty_queries(theta):
    w = winding_number(np.zeros((0, 3)), P, N, theta=theta)
    assert w.shape == (0,) and w.dtype == np.float64
    f = dipole_field(np.zeros((0, 3)), P, N, theta=theta)
    assert f.shape == (0, 3) and f.dtype == np.float64


@pytest.mark.parametrize("theta", [0.0, 0.5])
def test_fields_with_no_sources_are_zero(theta):
    q = P[:5] * 0.5
    empty = np.zeros((0, 3))
    assert np.array_equal(winding_number(q, empty, empty, theta=theta), np.zeros(5))
    assert np.array_equal(dipole_field(q, empty, empty, theta=theta), np.zeros((5, 3)))
    assert dipole_field(empty, empty, empty, theta=theta).shape == (0, 3)


@pytest.mark.parametrize("theta", [0.0, 0.5])
def test_single_source_matches_the_dipole_formula(theta):
    x = np.array([[0.1, -0.2, 0.3]])
    n = np.array([[0.0, 0.6, 0.8]])
    q = np.array([[1.0, 2.0, -0.5], [0.1, -0.2, 1.3], [-3.0, 0.0, 0.0]])
    d = q - x
    r = np.linalg.norm(d, axis=1, keepdims=True)
    nd = d @ n[0]
    u_exact = -0.7 * nd / (4 * np.pi * r[:, 0] ** 3)
    e_exact = 0.7 / (4 * np.pi) * (n / r**3 - 3 * nd[:, None] * d / r**5)
    assert np.allclose(winding_number(q, x, n, areas=[0.7], theta=theta), u_exact, rtol=1e-12)
    assert np.allclose(dipole_field(q, x, n, [0.7], theta=theta), e_exact, rtol=1e-12)
    # Without areas a single point stands for no area at all.
    assert np.all(np.isfinite(winding_number(q, x, n, theta=theta)))


@pytest.mark.parametrize("theta", [0.0, 0.5])
def test_queries_on_the_sources_are_finite(theta):
    for softening in (0.0, 0.01):
        w = winding_number(P, P, N, theta=theta, softening=softening)
        f = dipole_field(P, P, N, theta=theta, softening=softening)
        assert np.all(np.isfinite(w)) and np.all(np.isfinite(f))
        # On a closed surface the winding number is about 1/2 (0.44 at 600 points: the
        # missing self-cell and the kNN area estimate).
        assert abs(np.median(w) - 0.5) < 0.1


@pytest.mark.parametrize("theta", [0.0, 0.5])
def test_coincident_and_duplicate_sources(theta):
    q = P[:7] * 0.5
    same = np.ones((100, 3))
    w = winding_number(q, same, N[:100], areas=np.full(100, 0.01), theta=theta)
    f = dipole_field(q, same, N[:100], theta=theta)
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(f))
    # Default areas of coincident sources: a clear refusal or a finite answer.
    try:
        w = winding_number(q, same, N[:100], theta=theta)
        assert np.all(np.isfinite(w))
    except ValueError as e:
        assert "internal error" not in str(e)
    dup = winding_number(q, np.repeat(P, 4, axis=0), np.repeat(N, 4, axis=0), theta=theta)
    assert np.all(np.isfinite(dup))


@pytest.mark.parametrize("theta", [0.0, 0.5])
@pytest.mark.parametrize("gap", [1e-60, 1e-110, 1e-140, 1e-160])
def test_queries_extremely_close_to_a_source_are_finite(theta, gap):
    """A query `gap` away from a source, with the default softening 0.

    The exact value is finite (|u| ~ 1/gap^2 < 1e308 for gap > 1e-154, and the tangential
    query sees 0 from that source). A regression test (rust/field/kernel.rs and the source
    lanes in rust/field/tree.rs): `s * s.sqrt()` underflowed to 0 / `1 / s` overflowed to inf
    once s = gap^2 < ~1e-205, giving -inf (radial) and NaN (tangential, 0 / 0 or 0 * inf).
    """
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    normals = np.tile([[1.0, 0.0, 0.0]], (4, 1))
    q = np.array([[gap, 0.0, 0.0], [0.0, gap, 0.0]])
    w = winding_number(q, points, normals, areas=np.ones(4), theta=theta)
    f = dipole_field(q, points, normals, theta=theta)
    assert np.all(np.isfinite(w[1])) and np.all(np.isfinite(f[1])), f"tangential query: {w[1]}, {f[1]}"
    if gap > 1e-150:
        assert np.isfinite(w[0]), f"radial query: {w[0]}"


@pytest.mark.parametrize("theta", [0.0, 0.5, 0.9])
@pytest.mark.parametrize("distance", [1e3, 1e50, 1e120, 1e200, 1e300])
def test_queries_very_far_away_are_finite_and_tiny(theta, distance):
    """Far from a unit sphere the field decays like distance^-3 (0 once that underflows).

    A regression test (rust/field/tree.rs, `apply_field` / `apply_potential`, octupole
    terms): for theta > 0 and a distance above ~1e102, `orrr = O(r,r,r)` overflowed to inf
    while `a^(9/2)` underflowed to 0, and `105 * orrr * a92` was NaN (the potential's
    `a52 * a` likewise).
    """
    q = np.array([[distance, 0.0, 0.0], [0.0, -distance, distance]])
    w = winding_number(q, P, N, theta=theta)
    f = dipole_field(q, P, N, theta=theta)
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(f)), (w, f)
    assert np.all(np.abs(w) < 1e-6) and np.all(np.abs(f) < 1e-6)


def test_winding_number_of_a_huge_cloud_with_default_areas():
    """Default areas of a 1e200-sized cloud: pi r_k^2 overflows to inf.

    A regression test (python/dipole_rs/field.py `point_areas`): the areas were computed in
    the input units, so for coordinates beyond ~1e154 they overflowed and the user got
    "areas: ... non-finite values" for an argument they never passed (the winding number is
    scale invariant; the answer must match the unit-scale one).
    """
    q = 0.5 * P[:5]
    expected = winding_number(q, P, N)
    got = winding_number(q * 1e200, P * 1e200, N)
    assert np.allclose(got, expected, rtol=1e-9)

"""Property tests (hypothesis): whatever the cloud, the API answers or refuses cleanly.

For random shapes, dtypes, sizes (0..300 points) and degenerate configurations (duplicates,
planes, lines, tiny extents, huge offsets, raw IEEE values): the only exceptions allowed are
TypeError, ValueError and DipoleRsError, never a panic turned into "internal error"; whatever
is returned is (n, 3) float32, finite and of unit length.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dipole_rs import DipoleRsError, dipole_field, estimate_normals, orient, winding_number

SETTINGS = settings(
    max_examples=100,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
FAST = settings(SETTINGS, max_examples=60)


# ------------------------------------------------------------------------------------------
# Clouds

KINDS = ["uniform", "sphere", "plane", "tilted-plane", "line", "duplicates", "one-point", "two-points", "clusters", "grid"]


def _unit(v):
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def make_cloud(kind, n, seed, extent, offset, dup_share):
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        p = rng.random((n, 3)) - 0.5
    elif kind == "sphere":
        p = 0.5 * _unit(rng.normal(size=(n, 3)) + 1e-12)
    elif kind == "plane":
        p = np.hstack([rng.random((n, 2)) - 0.5, np.zeros((n, 1))])
    elif kind == "tilted-plane":
        q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        p = np.hstack([rng.random((n, 2)) - 0.5, np.zeros((n, 1))]) @ q
    elif kind == "line":
        p = (rng.random((n, 1)) - 0.5) * _unit(rng.normal(size=(1, 3)))
    elif kind == "duplicates":
        base = rng.random((max(1, n // 5), 3)) - 0.5
        p = base[rng.integers(0, len(base), n)]
    elif kind == "one-point":
        p = np.zeros((n, 3))
    elif kind == "two-points":
        p = np.where(rng.random((n, 1)) < 0.5, 0.0, 1.0) * np.array([[0.3, -0.2, 0.1]])
    elif kind == "clusters":
        centres = rng.normal(size=(3, 3)) * 10
        p = centres[rng.integers(0, 3, n)] + rng.normal(size=(n, 3)) * 0.01
    else:  # grid: exact integer coordinates, many ties in the kNN
        side = max(1, int(round(n ** (1 / 3))) + 1)
        g = np.stack(np.meshgrid(*[np.arange(side)] * 3), -1).reshape(-1, 3)[:n]
        p = g / side - 0.5
    p = np.asarray(p, dtype=np.float64).reshape(n, 3)
    if n and dup_share > 0:
        m = int(dup_share * n)
        p[:m] = p[0]
    return p * extent + offset


@st.composite
def clouds(draw, max_n=300):
    kind = draw(st.sampled_from(KINDS))
    n = draw(st.integers(0, max_n))
    seed = draw(st.integers(0, 2**32 - 1))
    extent = draw(st.sampled_from([1.0, 1e-6, 1e-3, 1e3, 1e7, 2.5]))
    offset = draw(st.sampled_from([0.0, 1.0, -7.5, 1e3, 1e6, 1e9]))
    dup = draw(st.sampled_from([0.0, 0.0, 0.1, 0.5, 0.95]))
    dtype = draw(st.sampled_from(["float64", "float64", "float32", "float16", "int64", "int32", "list", "fortran"]))
    points = make_cloud(kind, n, seed, extent, offset, dup)
    if dtype in ("int64", "int32"):
        points = np.round(points * (1000 / max(extent, 1e-300)) if extent < 1 else points)
        points = np.clip(points, -2e9, 2e9).astype(dtype)
    elif dtype in ("float32", "float16"):
        with np.errstate(over="ignore"):  # float16 overflows to inf beyond 65504: refused later
            points = points.astype(dtype)
    elif dtype == "list":
        points = points.tolist()
    elif dtype == "fortran":
        points = np.asfortranarray(points)
    meta = dict(kind=kind, n=n, extent=extent, offset=offset, dup=dup, dtype=dtype)
    return meta, points


def raw_floats():
    """Arbitrary IEEE doubles: subnormals, huge magnitudes, signed zeros, NaN, inf."""
    return st.floats(allow_nan=True, allow_infinity=True, width=64)


raw_clouds = st.integers(0, 40).flatmap(lambda n: hnp.arrays(np.float64, (n, 3), elements=raw_floats()))
bounded_raw_clouds = st.integers(0, 40).flatmap(
    lambda n: hnp.arrays(np.float64, (n, 3), elements=st.floats(-1e6, 1e6, allow_subnormal=True))
)


# ------------------------------------------------------------------------------------------
# Checks

ALLOWED = (TypeError, ValueError)  # DipoleRsError is a ValueError


def answer_or_clean_error(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except ALLOWED as e:
        text = str(e)
        assert text and "internal error" not in text, f"{type(e).__name__}: {text}"
        return None


def check_normals(out, n):
    assert isinstance(out, np.ndarray)
    assert out.shape == (n, 3) and out.dtype == np.float32
    assert np.all(np.isfinite(out)), "non-finite normals"
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5), "normals are not unit length"


def count(points):
    return len(points)


def is_finite_cloud(points):
    return bool(np.all(np.isfinite(np.asarray(points, dtype=np.float64))))


# ------------------------------------------------------------------------------------------
# orient / estimate_normals


@SETTINGS
@given(
    clouds(),
    st.sampled_from([3, 5, 20]),
    st.sampled_from(["jet", "pca"]),
    st.sampled_from([0, 0, 1, 3]),
    st.sampled_from([5, 60, 200]),
    st.sampled_from([0, 40, 200_000]),
)
def test_orient_never_crashes(cloud, k, method, grid, patch_size, max_points):
    meta, points = cloud
    out = answer_or_clean_error(
        orient, points, network=False, k=k, method=method, grid=grid, patch_size=patch_size, max_points=max_points
    )
    if out is not None:
        check_normals(out, count(points))
    elif (
        meta["kind"] in ("uniform", "sphere", "clusters")
        and meta["n"] >= 10
        and meta["dup"] < 0.9
        and meta["dtype"] in ("float64", "list", "fortran")
        and abs(meta["offset"]) <= 1e6 * meta["extent"]
    ):
        # A well-conditioned cloud with a surface or volume must be oriented, not refused.
        raise AssertionError(f"{meta} was refused")


@SETTINGS
@given(clouds(), st.sampled_from([3, 8, 20]), st.sampled_from(["jet", "pca"]))
def test_estimate_normals_never_crashes(cloud, k, method):
    _, points = cloud
    out = answer_or_clean_error(estimate_normals, points, k=k, method=method)
    if out is not None:
        check_normals(out, count(points))


@FAST
@given(raw_clouds)
def test_orient_on_raw_ieee_values(points):
    out = answer_or_clean_error(orient, points, network=False)
    if out is not None:
        check_normals(out, len(points))
    if not is_finite_cloud(points):
        assert out is None, "non-finite coordinates must be refused"


@FAST
@given(raw_clouds)
def test_estimate_normals_on_raw_ieee_values(points):
    out = answer_or_clean_error(estimate_normals, points, k=5)
    if out is not None:
        check_normals(out, len(points))
    if not is_finite_cloud(points):
        assert out is None


@FAST
@given(clouds(max_n=120), st.integers(0, 2**32 - 1))
def test_orient_with_given_normals(cloud, seed):
    _, points = cloud
    n = count(points)
    normals = np.random.default_rng(seed).normal(size=(n, 3))
    out = answer_or_clean_error(orient, points, normals, network=False, min_patch_size=10)
    if out is not None:
        check_normals(out, n)
        # Orientation only flips: each output is +-(the given normal, normalised).
        given_unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
        assert np.allclose(np.abs(np.einsum("ij,ij->i", out, given_unit)), 1.0, atol=1e-5)


# ------------------------------------------------------------------------------------------
# Fields


@SETTINGS
@given(
    clouds(max_n=150),
    st.integers(0, 60),
    st.sampled_from([0.0, 0.3, 0.7]),
    st.sampled_from([0.0, 1e-3]),
    st.integers(0, 2**32 - 1),
    st.booleans(),
)
def test_fields_never_crash_and_are_finite(cloud, m, theta, softening, seed, with_areas):
    _, points = cloud
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    with np.errstate(invalid="ignore", over="ignore"):
        scale = float(np.ptp(points)) if n else 1.0
        scale = scale if np.isfinite(scale) and scale > 0 else 1.0
        centre = points.mean(axis=0) if n else np.zeros(3)
    centre = np.where(np.isfinite(centre), centre, 0.0)
    # Queries: on sources, near them, and around the cloud (never absurdly close or far).
    queries = centre + scale * (rng.random((m, 3)) * 3 - 1.5)
    if n and m:
        on = rng.integers(0, n, m // 3)
        queries[: len(on)] = points[on]
    areas = rng.random(n) * scale**2 / max(n, 1) if with_areas else None
    w = answer_or_clean_error(winding_number, queries, points, normals, areas=areas, theta=theta, softening=softening * scale)
    if w is not None:
        assert w.shape == (m,) and w.dtype == np.float64
        assert np.all(np.isfinite(w)), "non-finite winding number"
    f = answer_or_clean_error(dipole_field, queries, points, normals, areas, theta=theta, softening=softening * scale)
    if f is not None:
        assert f.shape == (m, 3) and f.dtype == np.float64
        assert np.all(np.isfinite(f)), "non-finite field"
    # Only the default areas of a degenerate cloud may be refused; explicit ones always work
    # (unless float16 turned a 1e6 offset into inf).
    if with_areas and is_finite_cloud(points):
        assert w is not None and f is not None


@FAST
@given(bounded_raw_clouds, st.sampled_from([0.0, 0.5]))
def test_fields_on_raw_bounded_values(points, theta):
    n = len(points)
    normals = np.ones((n, 3))
    queries = np.array([[0.0, 0.0, 0.0], [1e7, -1e7, 3.0]])
    w = answer_or_clean_error(winding_number, queries, points, normals, areas=np.ones(n), theta=theta, softening=1e-3)
    assert w is not None and np.all(np.isfinite(w))
    f = answer_or_clean_error(dipole_field, queries, points, normals, theta=theta, softening=1e-3)
    assert f is not None and np.all(np.isfinite(f))


@FAST
@given(st.integers(0, 200), st.integers(0, 2**32 - 1), st.sampled_from([0.2, 0.5, 0.8]))
def test_tree_matches_direct_sum(n, seed, theta):
    """The Barnes-Hut answer stays close to the exact sum (relative to the field's scale)."""
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    normals = rng.normal(size=(n, 3))
    queries = rng.normal(size=(20, 3)) * 2
    exact = winding_number(queries, points, normals, areas=np.full(n, 0.01), theta=0.0, softening=0.05)
    approx = winding_number(queries, points, normals, areas=np.full(n, 0.01), theta=theta, softening=0.05)
    scale = 0.01 * n / (4 * np.pi * 0.05**2) + 1e-300
    assert np.max(np.abs(exact - approx), initial=0.0) <= 0.05 * scale


# ------------------------------------------------------------------------------------------
# Options


@FAST
@given(
    st.one_of(st.integers(-5, 40), st.floats(allow_nan=True), st.none(), st.text(max_size=3), st.booleans()),
    st.one_of(st.sampled_from(["jet", "pca", "JET", ""]), st.none(), st.integers()),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-3, 3), st.none()),
)
def test_random_options_are_accepted_or_refused_cleanly(k, method, softening):
    rng = np.random.default_rng(0)
    points = 0.5 * _unit(rng.normal(size=(60, 3)))
    out = answer_or_clean_error(orient, points, network=False, k=k, method=method, softening=softening)
    valid = (
        (k is None or (isinstance(k, int) and not isinstance(k, bool) and k >= 3))  # None: auto_k
        and method in ("jet", "pca")
        and isinstance(softening, (int, float)) and not isinstance(softening, bool)
        and np.isfinite(softening) and softening >= 0
    )
    assert (out is not None) == valid, (k, method, softening)
    if out is not None:
        check_normals(out, 60)

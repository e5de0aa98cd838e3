"""Input handling at the public edge: shapes, dtypes, memory layouts, NaN/inf, option values.

Every public function must either work (lists, tuples, views, read-only and non-float64
arrays give the same answer as the equivalent C-contiguous float64 array) or refuse the input
with `TypeError` (wrong kind of value) / `ValueError` (right kind, bad value) *before any work*,
with a message that names the argument.
"""

import time

import numpy as np
import pytest

import dipole_rs
from dipole_rs import DipoleRsError, dipole_field, estimate_normals, orient, winding_number


def fibonacci_sphere(n, radius=1.0):
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    t = np.pi * (3 - np.sqrt(5)) * i
    unit = np.stack([r * np.cos(t), r * np.sin(t), z], axis=1)
    return radius * unit, unit


P, N = fibonacci_sphere(400)
Q = 0.5 * P[::9]  # queries inside the sphere

# Each public array argument, as a function of that one array (the others held valid), and a
# valid value for it. `orient.normals` and the fields' `normals` take unoriented normals.
ROLES = {
    "orient.points": (lambda a: orient(a, network=False), P),
    "orient.normals": (lambda a: orient(P, a, network=False), N),
    "estimate_normals.points": (lambda a: estimate_normals(a), P),
    "winding_number.queries": (lambda a: winding_number(a, P, N), Q),
    "winding_number.points": (lambda a: winding_number(Q, a, N), P),
    "winding_number.normals": (lambda a: winding_number(Q, P, a), N),
    "dipole_field.queries": (lambda a: dipole_field(a, P, N), Q),
    "dipole_field.points": (lambda a: dipole_field(Q, a, N), P),
    "dipole_field.normals": (lambda a: dipole_field(Q, P, a), N),
}
ROLE_IDS = list(ROLES)
# Roles whose value is integer-friendly: points and queries (normals must not be zero).
COORD_ROLES = [r for r in ROLE_IDS if not r.endswith("normals")]


def call(role, value):
    return ROLES[role][0](value)


def good(role):
    return ROLES[role][1].copy()


@pytest.fixture(scope="module")
def reference():
    """The answer of each role for its valid C-contiguous float64 value."""
    return {role: np.asarray(call(role, good(role))) for role in ROLE_IDS}


def assert_same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes()


def assert_clean(excinfo):
    """The error is a deliberate one, not a Rust panic turned into DipoleRsError."""
    text = str(excinfo.value)
    assert text, "empty error message"
    assert "internal error" not in text, text


# ------------------------------------------------------------------------------------------
# Shapes


@pytest.mark.parametrize("role", ROLE_IDS)
@pytest.mark.parametrize(
    "shape",
    [(12,), (12, 2), (12, 4), (12, 3, 1), (1, 12, 3), (), (3, 12), (0, 2), (0, 3, 1)],
    ids=str,
)
def test_wrong_shape_is_a_value_error(role, shape):
    with pytest.raises(ValueError, match="shape") as e:
        call(role, np.ones(shape))
    assert not isinstance(e.value, DipoleRsError)
    assert_clean(e)


@pytest.mark.parametrize("role", ["orient.normals", "winding_number.normals", "dipole_field.normals", "winding_number.points"])
def test_mismatched_lengths_are_value_errors(role):
    with pytest.raises(ValueError, match="rows|shape|entries") as e:
        call(role, good(role)[:-1])
    assert_clean(e)


def test_mismatched_areas_and_weights():
    with pytest.raises(ValueError, match="areas") as e:
        winding_number(Q, P, N, areas=np.ones(len(P) - 1))
    assert_clean(e)
    with pytest.raises(ValueError, match="weights") as e:
        dipole_field(Q, P, N, np.ones((len(P), 1)))
    assert_clean(e)


def test_an_empty_list_is_an_empty_cloud():
    empty = np.zeros((0, 3))
    assert winding_number([], P, N).shape == (0,)
    assert dipole_field([], P, N).shape == (0, 3)
    assert np.array_equal(winding_number(Q, [], [], areas=[]), np.zeros(len(Q)))
    assert np.array_equal(dipole_field(Q, [], []), np.zeros((len(Q), 3)))
    for fn in (lambda a: orient(a, network=False), estimate_normals):
        with pytest.raises(DipoleRsError, match="empty"):
            fn([])
        with pytest.raises(DipoleRsError, match="empty"):
            fn(empty)


def test_ragged_lists_are_value_errors():
    with pytest.raises(ValueError, match="points"):
        orient([[0.0, 0.0, 0.0], [1.0, 2.0]], network=False)
    with pytest.raises(ValueError, match="queries"):
        winding_number([[0.0, 0.0], [1.0, 2.0, 3.0]], P, N)


# ------------------------------------------------------------------------------------------
# Dtypes that are refused


NON_NUMERIC = {
    "str": lambda a: a.astype(str),
    "bytes": lambda a: a.astype("S8"),
    "object-str": lambda a: a.astype(str).astype(object),
    "object-None": lambda a: np.full(a.shape, None, dtype=object),
    "object-bool": lambda a: (a > 0).astype(object),
    "object-complex": lambda a: a.astype(complex).astype(object),
    "complex": lambda a: a.astype(np.complex128),
    "complex-real-valued": lambda a: a.astype(np.complex64),
    "bool": lambda a: a > 0,
    "datetime": lambda a: np.zeros(a.shape, dtype="datetime64[s]"),
    "timedelta": lambda a: np.zeros(a.shape, dtype="timedelta64[s]"),
    "structured": lambda a: np.zeros(a.shape, dtype=[("x", "f8")]),
    "list-of-str": lambda a: a.astype(str).tolist(),
    "list-of-bool": lambda a: (a > 0).tolist(),
    "str-scalar": lambda a: "points.ply",
    "None": lambda a: None,
}


@pytest.mark.parametrize(
    "role,kind",
    # normals=None is not bad input: it means "estimate them".
    [(r, k) for k in NON_NUMERIC for r in ROLE_IDS if not (k == "None" and r == "orient.normals")],
)
def test_non_numeric_input_is_a_type_error(role, kind):
    value = NON_NUMERIC[kind](good(role))
    with pytest.raises(TypeError) as e:
        call(role, value)
    assert role.split(".")[1] in str(e.value), f"message does not name the argument: {e.value}"


def test_huge_python_ints_are_value_errors_not_overflow():
    big = [[10**400, 0, 0]] + [[0, 1, 2]] * 5
    for fn in (lambda a: orient(a, network=False), estimate_normals, lambda a: winding_number(a, P, N)):
        with pytest.raises(ValueError) as e:
            fn(big)
        assert_clean(e)


# ------------------------------------------------------------------------------------------
# Inputs that work and must give the same answer as contiguous float64


LAYOUTS = {
    "list": lambda a: a.tolist(),
    "tuple": lambda a: tuple(tuple(row) for row in a.tolist()),
    "list-of-arrays": lambda a: list(a),
    "object-array": lambda a: a.astype(object),
    "fortran": lambda a: np.asfortranarray(a),
    "transposed-view": lambda a: np.ascontiguousarray(a.T).T,
    "row-slice": lambda a: np.repeat(a, 2, axis=0)[::2],
    "column-slice": lambda a: np.repeat(a, 2, axis=1)[:, ::2],
    "negative-stride": lambda a: a[::-1].copy()[::-1],
    "big-endian": lambda a: a.astype(">f8"),
    "read-only": lambda a: _read_only(a),
    "read-only-fortran": lambda a: _read_only(np.asfortranarray(a)),
}


def _read_only(a):
    a = a.copy()
    a.flags.writeable = False
    return a


@pytest.mark.parametrize("role", ROLE_IDS)
@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_layouts_give_the_contiguous_answer(role, layout, reference):
    value = LAYOUTS[layout](good(role))
    assert_same(call(role, value), reference[role])


@pytest.mark.parametrize("role", ROLE_IDS)
def test_input_is_not_modified(role):
    value = good(role)
    before = value.copy()
    call(role, value)
    assert value.tobytes() == before.tobytes()


@pytest.mark.parametrize("role", ROLE_IDS)
@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.longdouble])
def test_float_dtypes_work_like_their_float64_value(role, dtype):
    value = good(role).astype(dtype)
    expected = call(role, value.astype(np.float64))
    assert_same(call(role, value), expected)


@pytest.mark.parametrize("role", COORD_ROLES)
@pytest.mark.parametrize("dtype", [np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64])
def test_integer_dtypes_work_like_their_float64_value(role, dtype):
    scale = 50 if np.iinfo(dtype).max < 1000 else 1000
    offset = 0 if np.iinfo(dtype).min < 0 else scale + 1
    value = (good(role) * scale + offset).round().astype(dtype)
    expected = call(role, value.astype(np.float64))
    out = call(role, value)
    assert_same(out, expected)
    assert np.all(np.isfinite(out))


def test_output_types():
    n = orient(P, network=False)
    assert n.dtype == np.float32 and n.shape == P.shape and n.flags.c_contiguous
    e = estimate_normals(P)
    assert e.dtype == np.float32 and e.shape == P.shape
    w = winding_number(Q, P, N)
    assert w.dtype == np.float64 and w.shape == (len(Q),)
    f = dipole_field(Q, P, N)
    assert f.dtype == np.float64 and f.shape == (len(Q), 3)


# ------------------------------------------------------------------------------------------
# NaN / inf


@pytest.mark.parametrize("role", ROLE_IDS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
def test_non_finite_values_name_count_and_first_index(role, bad):
    value = good(role)
    value[7, 1] = bad
    value[30, 0] = bad
    value[30, 2] = np.nan
    with pytest.raises(ValueError, match=r"(?s)\b2\b.*non-finite.*\b7\b") as e:
        call(role, value)
    assert role.split(".")[1] in str(e.value)
    assert_clean(e)


@pytest.mark.parametrize("role", COORD_ROLES)
def test_float16_overflow_and_longdouble_overflow_are_reported(role):
    value = good(role).astype(np.longdouble)
    value[3, 0] = np.longdouble(1e308) * 10  # finite in long double (on x86), inf in float64
    if np.isfinite(float(value[3, 0])):
        pytest.skip("long double is float64 here")
    with pytest.raises(ValueError, match=r"non-finite.*\b3\b"):
        call(role, value)


@pytest.mark.parametrize(
    "call_vector",
    [
        lambda v: winding_number(Q, P, N, areas=v),
        lambda v: dipole_field(Q, P, N, v),
    ],
    ids=["areas", "weights"],
)
def test_non_finite_areas_and_weights(call_vector):
    v = np.ones(len(P))
    v[11] = np.nan
    v[12] = np.inf
    with pytest.raises(ValueError, match=r"(?s)\b2\b.*non-finite.*\b11\b"):
        call_vector(v)
    with pytest.raises(TypeError):
        call_vector(np.ones(len(P), dtype=complex))
    with pytest.raises(TypeError):
        call_vector(np.ones(len(P), dtype=bool))


def test_zero_length_normals_are_value_errors():
    normals = N.copy()
    normals[5] = 0
    for fn in (lambda: orient(P, normals, network=False), lambda: winding_number(Q, P, normals), lambda: dipole_field(Q, P, normals)):
        with pytest.raises(ValueError, match="5") as e:
            fn()
        assert_clean(e)


# ------------------------------------------------------------------------------------------
# Options


BAD_OPTIONS = [
    # (function, kwargs, exception)
    ("orient", dict(k=0), ValueError),
    ("orient", dict(k=-3), ValueError),
    ("orient", dict(k=2), ValueError),
    ("orient", dict(k=10**30), ValueError),
    ("orient", dict(k=20.0), TypeError),
    ("orient", dict(k=2.5), TypeError),
    ("orient", dict(k="20"), TypeError),
    ("orient", dict(k=[20]), TypeError),
    ("orient", dict(k=True), TypeError),
    ("orient", dict(grid=-1), ValueError),
    ("orient", dict(grid=1.5), TypeError),
    ("orient", dict(grid=10**30), ValueError),
    ("orient", dict(patch_size=0), ValueError),
    ("orient", dict(patch_size=-10), ValueError),
    ("orient", dict(patch_size=60.0), TypeError),
    ("orient", dict(max_points=-1), ValueError),
    ("orient", dict(max_points=1), ValueError),  # one representative "coincides" with itself
    ("orient", dict(max_points=2), ValueError),
    ("orient", dict(max_points="all"), TypeError),
    ("orient", dict(max_points=1e6), TypeError),
    ("orient", dict(min_patch_size=0), ValueError),
    ("orient", dict(min_patch_size=-5), ValueError),
    ("orient", dict(min_patch_size="big"), TypeError),
    ("orient", dict(softening=-1.0), ValueError),
    ("orient", dict(softening=float("nan")), ValueError),
    ("orient", dict(softening=float("inf")), ValueError),
    ("orient", dict(softening=10**400), ValueError),
    ("orient", dict(softening="1"), TypeError),
    ("orient", dict(softening=None), TypeError),
    ("orient", dict(softening=1j), TypeError),
    ("orient", dict(diffusion_passes=-1), ValueError),
    ("orient", dict(diffusion_passes=1.0), TypeError),
    ("orient", dict(method="foo"), ValueError),
    ("orient", dict(method="JET"), ValueError),
    ("orient", dict(method=""), ValueError),
    ("orient", dict(method=None), TypeError),
    ("orient", dict(method=3), TypeError),
    ("orient", dict(network=1), TypeError),
    ("orient", dict(network="yes"), TypeError),
    ("orient", dict(network=None), TypeError),
    ("orient", dict(progress=3), TypeError),
    ("estimate_normals", dict(k=0), ValueError),
    ("estimate_normals", dict(k=2), ValueError),
    ("estimate_normals", dict(k=-1), ValueError),
    ("estimate_normals", dict(k=3.0), TypeError),
    ("estimate_normals", dict(k=False), TypeError),
    ("estimate_normals", dict(method="svd"), ValueError),
    ("estimate_normals", dict(method=b"jet"), TypeError),
    ("winding_number", dict(theta=-0.1), ValueError),
    ("winding_number", dict(theta=float("nan")), ValueError),
    ("winding_number", dict(theta=float("inf")), ValueError),
    ("winding_number", dict(theta=1.5), ValueError),
    ("winding_number", dict(theta="0.5"), TypeError),
    ("winding_number", dict(theta=None), TypeError),
    ("winding_number", dict(softening=-1.0), ValueError),
    ("winding_number", dict(softening=float("inf")), ValueError),
    ("winding_number", dict(softening="0"), TypeError),
    ("dipole_field", dict(theta=-1.0), ValueError),
    ("dipole_field", dict(theta=2.0), ValueError),
    ("dipole_field", dict(theta=[0.5]), TypeError),
    ("dipole_field", dict(softening=float("nan")), ValueError),
    ("dipole_field", dict(softening=True), TypeError),
]

FUNCTIONS = {
    "orient": lambda pts, **kw: orient(pts, **({"network": False} | kw)),
    "estimate_normals": lambda pts, **kw: estimate_normals(pts, **kw),
    "winding_number": lambda pts, **kw: winding_number(pts[:50], pts, np.ones_like(pts), **kw),
    "dipole_field": lambda pts, **kw: dipole_field(pts[:50], pts, np.ones_like(pts), **kw),
}


class Tripwire:
    """Stands in for the native module: any use of it means work started."""

    def __getattr__(self, name):
        def tripped(*args, **kwargs):
            raise AssertionError(f"_core.{name} was called before the arguments were validated")

        return tripped


def _option_id(case):
    fn, kwargs, exc = case
    return f"{fn}-{','.join(f'{k}={v!r:.12}' for k, v in kwargs.items())}"


@pytest.mark.parametrize("case", BAD_OPTIONS, ids=[_option_id(c) for c in BAD_OPTIONS])
def test_bad_options_raise_before_any_work(case, monkeypatch):
    """Every option is checked before any work (a regression test: `winding_number` once
    computed its default areas, a kNN over all points, before it checked `theta` and
    `softening`)."""
    fn, kwargs, exc = case
    # With the native module replaced by a tripwire, the error can only come from validation.
    monkeypatch.setattr(dipole_rs.pipeline, "_core", Tripwire())
    monkeypatch.setattr(dipole_rs.field, "_core", Tripwire())
    with pytest.raises(exc) as e:
        FUNCTIONS[fn](P, **kwargs)
    assert not isinstance(e.value, AssertionError)
    assert_clean(e)
    assert next(iter(kwargs)) in str(e.value) or fn == "orient" and "progress" in kwargs


@pytest.mark.parametrize("case", BAD_OPTIONS, ids=[_option_id(c) for c in BAD_OPTIONS])
def test_bad_options_raise_the_documented_error(case):
    """The same cases against the real module (catches checks that exist only in Rust)."""
    fn, kwargs, exc = case
    with pytest.raises(exc) as e:
        FUNCTIONS[fn](P, **kwargs)
    assert_clean(e)


def test_good_option_types_are_accepted():
    """numpy scalars count as ints and floats."""
    out = orient(P, network=False, k=np.int64(12), grid=np.uint8(0), min_patch_size=np.int32(50), softening=np.float32(1.0), diffusion_passes=np.int16(1))
    assert out.shape == P.shape
    out = estimate_normals(P, k=np.int8(10), method="pca")
    assert out.shape == P.shape
    assert winding_number(Q, P, N, theta=np.float64(0.3), softening=0).shape == (len(Q),)
    assert dipole_field(Q, P, N, theta=0, softening=np.float16(0.01)).shape == (len(Q), 3)


def test_dipole_rs_error_is_a_value_error():
    assert issubclass(DipoleRsError, ValueError)
    assert dipole_rs.DipoleRsError is dipole_rs._core.DipoleRsError


# ------------------------------------------------------------------------------------------
# Big inputs are refused fast


@pytest.fixture(scope="module")
def million_nan():
    return np.full((1_000_000, 3), np.nan)


@pytest.mark.parametrize("role", ["orient.points", "estimate_normals.points", "winding_number.queries", "dipole_field.queries"])
def test_a_million_nan_points_fail_fast(role, million_nan):
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"1000000.*non-finite.*\b0\b"):
        call(role, million_nan)
    assert time.perf_counter() - start < 1.0


def test_a_bad_option_with_a_million_valid_points_fails_fast():
    points = np.random.default_rng(0).random((1_000_000, 3))
    start = time.perf_counter()
    with pytest.raises(ValueError, match="k"):
        orient(points, k=2, network=False)
    with pytest.raises(ValueError, match="method"):
        estimate_normals(points, method="nope")
    with pytest.raises(ValueError, match="theta"):
        dipole_field(points[:10], points, points + 1.0, theta=-1.0)
    assert time.perf_counter() - start < 2.0

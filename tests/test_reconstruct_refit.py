"""dipole_rs.reconstruct.refit_directions and denoise_points: jets over the neighbours whose
normals agree."""

import importlib

import numpy as np
import pytest

import dipole_rs

from conftest import fibonacci_sphere

reconstruct_module = importlib.import_module("dipole_rs.reconstruct")
refit_directions = reconstruct_module.refit_directions
denoise_points = reconstruct_module.denoise_points


def _angles(a, b):
    cos = np.abs(np.einsum("ij,ij->i", a, b)) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def _noisy_cube(n=6000, sigma=0.01, seed=0):
    """Points on the surface of the cube [-1, 1]^3 (sharp 90-degree edges), Gaussian noise,
    and the true (face) normals."""
    rng = np.random.default_rng(seed)
    face = rng.integers(0, 6, n)
    axis, side = face // 2, np.where(face % 2 == 0, -1.0, 1.0)
    points = rng.uniform(-1, 1, (n, 3))
    points[np.arange(n), axis] = side
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = side
    return points + rng.normal(scale=sigma, size=points.shape), normals


def test_sharp_edges_stay_sharp():
    points, truth = _noisy_cube()
    k = 60
    plain = dipole_rs.estimate_normals(points, k=k).astype(np.float64)
    plain *= np.where(np.einsum("ij,ij->i", plain, truth) < 0, -1.0, 1.0)[:, None]  # outward
    refitted = refit_directions(points, plain, k)
    assert refitted.dtype == np.float64 and refitted.shape == points.shape
    np.testing.assert_allclose(np.linalg.norm(refitted, axis=1), 1.0, atol=1e-12)
    assert np.all(np.einsum("ij,ij->i", refitted, plain) > 0)  # the given sides
    # near an edge (within 0.15 of two faces) a plain fit over 60 neighbours rounds the edge;
    # one over the agreeing neighbours keeps to its face
    near_edge = (np.sort(1 - np.abs(points), axis=1)[:, 1] < 0.15)
    assert near_edge.sum() > 500
    assert np.median(_angles(plain, truth)[near_edge]) > 10
    assert np.median(_angles(refitted, truth)[near_edge]) < 0.5 * np.median(_angles(plain, truth)[near_edge])
    # with every neighbour allowed it is a plain jet again (centred on the point): rounded
    everything = refit_directions(points, plain, k, agreement=-1)
    assert np.median(_angles(everything, truth)[near_edge]) > 0.8 * np.median(_angles(plain, truth)[near_edge])


def test_thin_part_sides_are_fitted_apart():
    # two sheets 0.02 apart (facing away from each other), sampled 0.03 apart: the nearest
    # neighbours of a point hold both sheets
    g = np.arange(-1, 1, 0.03)
    x, y = np.meshgrid(g, g)
    sheet = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    rng = np.random.default_rng(1)
    sheet[:, 2] = 0.2 * np.sin(2 * sheet[:, 0])  # curved, so that a plane fit is not exact either
    bottom = sheet - [0, 0, 0.02]
    points = np.r_[sheet, bottom] + rng.normal(scale=0.002, size=(2 * len(sheet), 3))
    up = np.c_[-0.4 * np.cos(2 * sheet[:, 0]), np.zeros(len(sheet)), np.ones(len(sheet))]
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    truth = np.r_[up, -up]
    tilted = truth + rng.normal(scale=0.2, size=truth.shape)  # rough but oriented estimates
    refitted = refit_directions(points, tilted, 40)
    assert np.all(np.einsum("ij,ij->i", refitted, truth) > 0)  # each sheet keeps its side
    assert np.median(_angles(refitted, truth)) < 2.0
    assert np.median(_angles(refitted, truth)) < 0.25 * np.median(_angles(tilted, truth))


def test_sphere_and_small_inputs():
    points, normals = fibonacci_sphere(2000)
    refitted = refit_directions(points * 50 + 1e4, normals * 3, 20)  # scale, offset, lengths ignored
    assert _angles(refitted, normals).max() < 0.5
    # fewer points than the fewest agreeing neighbours of a fit: the given directions, unit
    few = refit_directions(points[:5], normals[:5] * 2, 5)
    np.testing.assert_allclose(few, normals[:5])
    # points on a line: no fit is determined, the given normals are kept
    line = np.c_[np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)]
    up = np.tile([0.0, 0.0, 1.0], (50, 1))
    np.testing.assert_array_equal(refit_directions(line, up, 20), up)


def _clean_waves(n=4000, seed=2):
    """A clean height field whose curvature changes within a neighbourhood, and its normals."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-1, 1, (2, n))
    z = 0.15 * np.sin(4 * x) * np.cos(3 * y)
    dzdx, dzdy = 0.6 * np.cos(4 * x) * np.cos(3 * y), -0.45 * np.sin(4 * x) * np.sin(3 * y)
    normals = np.c_[-dzdx, -dzdy, np.ones(n)]
    return np.c_[x, y, z], normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_cubic_jets_follow_changing_curvature():
    points, truth = _clean_waves()
    inner = np.all(np.abs(points[:, :2]) < 0.8, axis=1)  # away from the border
    quadratic = refit_directions(points, truth, 25)
    cubic = refit_directions(points, truth, 25, degree=3)
    np.testing.assert_allclose(np.linalg.norm(cubic, axis=1), 1.0, atol=1e-12)
    assert np.all(np.einsum("ij,ij->i", cubic, truth) > 0)
    assert np.median(_angles(cubic, truth)[inner]) < 0.5 * np.median(_angles(quadratic, truth)[inner])
    # with fewer than 15 agreeing neighbours a cubic fit is the quadratic one (without the
    # plane test, which degree 3 does not take)
    np.testing.assert_array_equal(refit_directions(points, truth, 14, degree=3),
                                  refit_directions(points, truth, 14, plane_test=None))


def _reference_jets(points, normals, k, agreement, degree, feet, angle_scale=None, plane_test=None):
    """The fits written out in numpy, point by point (the implementation before the core's):
    weighted PCA frame, weighted least-squares jet over the agreeing neighbours (the plane's
    where an F test of a quadratic's curvature terms stays under ``plane_test``), its normal at
    the point or the point moved onto it."""
    from dipole_rs import _core

    lo, hi = points.min(axis=0), points.max(axis=0)
    scale, centre = float(np.max(hi - lo)), (lo + hi) / 2
    local = (points - centre) / scale
    out = (local if feet else normals).copy()
    for i, row in enumerate(_core.knn(local, k)):
        cosines = normals[row] @ normals[i]
        mask = cosines >= agreement
        mask[0] = True
        weight = mask.astype(float)
        if angle_scale is not None:
            weight *= np.exp(-(np.arccos(np.clip(cosines, -1, 1)) / np.radians(angle_scale)) ** 2)
            weight[0] = 1.0
        near = local[row]
        centroid = weight @ near / weight.sum()
        spread = (near - centroid) * np.sqrt(weight)[:, None]
        _, frame = np.linalg.eigh(spread.T @ spread)
        offset = near - local[i]
        x, y, z = offset @ frame[:, 2], offset @ frame[:, 1], offset @ frame[:, 0]
        radius = np.sqrt(np.max((x * x + y * y) * mask))
        if weight.sum() < 10 or radius == 0:
            continue
        x, y = x / radius, y / radius
        columns = [np.ones_like(x), x, y, x * x, x * y, y * y]
        if degree == 3 and weight.sum() >= 15:
            columns += [x ** 3, x * x * y, x * y * y, y ** 3]
        basis = np.stack(columns, axis=1)
        gram = basis.T @ (weight[:, None] * basis)
        eigenvalues = np.linalg.eigvalsh(gram)
        if not eigenvalues[0] > 1e-6 * eigenvalues[-1]:
            continue
        coefficients = np.linalg.solve(gram, basis.T @ (weight * z))
        if plane_test is not None and degree == 2:
            plane = np.linalg.solve(gram[:3, :3], basis[:, :3].T @ (weight * z))
            rss_quadratic = weight @ (z - basis @ coefficients) ** 2
            rss_plane = weight @ (z - basis[:, :3] @ plane) ** 2
            if (rss_plane - rss_quadratic) / 3 < plane_test * rss_quadratic / (weight.sum() - 6):
                coefficients = plane
        if feet:
            out[i] = local[i] + coefficients[0] * frame[:, 0]
        else:
            fitted = frame[:, 0] - coefficients[1] / radius * frame[:, 2] - coefficients[2] / radius * frame[:, 1]
            fitted /= np.linalg.norm(fitted)
            out[i] = fitted if fitted @ normals[i] >= 0 else -fitted
    return out * scale + centre if feet else out


@pytest.mark.parametrize("degree, feet, angle_scale", [(2, False, None), (3, False, None), (2, True, 25.0)])
def test_core_fits_are_the_written_out_ones(degree, feet, angle_scale):
    points, truth = _noisy_cube(n=1500, sigma=0.02)
    rng = np.random.default_rng(1)
    tilted = truth + rng.normal(scale=0.1, size=truth.shape)  # normals that disagree a little
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    agreement = 0.0 if feet else reconstruct_module.REFIT_AGREEMENT
    plane_test = None if feet else reconstruct_module.REFIT_PLANE_F
    expected = _reference_jets(points, tilted, 40, agreement, degree, feet, angle_scale, plane_test)
    if feet:
        got = denoise_points(points, tilted, 40, agreement=agreement, angle_scale=angle_scale)
        assert np.abs(got - points).max() > 1e-3  # they moved
    else:
        got = refit_directions(points, tilted, 40, agreement=agreement, degree=degree)
        assert np.median(_angles(got, truth)) < 0.75 * np.median(_angles(tilted, truth))
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_flat_noisy_stretches_get_the_planes_normal():
    rng = np.random.default_rng(3)
    flat = np.c_[rng.uniform(-1, 1, (4000, 2)), rng.normal(scale=0.01, size=4000)]
    up = np.tile([0.0, 0.0, 1.0], (4000, 1))
    tested = refit_directions(flat, up, 60)
    quadratic = refit_directions(flat, up, 60, plane_test=None)
    border = np.any(np.abs(flat[:, :2]) > 0.9, axis=1)  # one-sided neighbourhoods
    # most fits fall back to the plane; where the neighbourhood is one-sided the quadratic's
    # slope at the point bends to the noise (2.6 degrees off against 1.5)
    assert np.mean(np.abs(tested - quadratic).max(axis=1) > 1e-12) > 0.8
    assert np.median(_angles(tested, up)[border]) < 0.7 * np.median(_angles(quadratic, up)[border])
    assert np.median(_angles(tested, up)[~border]) <= np.median(_angles(quadratic, up)[~border])
    # on a curved surface the curvature terms are significant and the quadratic mostly stays
    # (where the curvature vanishes, along the waves' inflections, the plane serves as well)
    points, truth = _clean_waves()
    noisy = points + np.random.default_rng(4).normal(scale=0.002, size=points.shape)
    kept, bent = refit_directions(noisy, truth, 40), refit_directions(noisy, truth, 40, plane_test=None)
    assert np.mean(np.abs(kept - bent).max(axis=1) > 1e-12) < 0.1
    assert np.median(_angles(kept, truth)) < 1.02 * np.median(_angles(bent, truth))
    with pytest.raises(ValueError, match="plane_test"):
        refit_directions(flat, up, 60, plane_test=-1.0)


def test_fits_are_deterministic_and_keep_unfitted_points_exactly():
    points, truth = _noisy_cube(n=3000)
    first = denoise_points(points, truth, 30)
    np.testing.assert_array_equal(denoise_points(points, truth, 30), first)
    np.testing.assert_array_equal(refit_directions(points, truth, 30, degree=3),
                                  refit_directions(points, truth, 30, degree=3))
    line = np.c_[np.linspace(0, 1, 40), np.zeros(40), np.zeros(40)]  # no plane: no fit
    up = np.tile([0.0, 0.0, 1.0], (40, 1))
    np.testing.assert_array_equal(denoise_points(line, up, 20), line)
    np.testing.assert_array_equal(refit_directions(line, up, 20), up)


def test_denoised_points_keep_to_their_faces():
    points, truth = _noisy_cube(sigma=0.02)
    k = 60

    def off_surface(p):  # distance to the cube's surface (the points lie near it)
        return np.abs(np.max(np.abs(p), axis=1) - 1)

    moved = denoise_points(points, truth, k)
    assert moved.dtype == np.float64 and moved.shape == points.shape
    # each point moves along its face's normal, onto the face
    step = moved - points
    along = np.abs(np.einsum("ij,ij->i", step, truth))
    assert np.median(np.linalg.norm(step, axis=1) - along) < 1e-3
    assert off_surface(moved).mean() < 0.35 * off_surface(points).mean()
    # near an edge too (the other face's points disagree); every neighbour rounds it
    near_edge = (np.sort(1 - np.abs(np.clip(points, -1, 1)), axis=1)[:, 1] < 0.1)
    assert near_edge.sum() > 300
    rounded = denoise_points(points, truth, k, agreement=-1, angle_scale=None)
    assert off_surface(moved)[near_edge].mean() < 0.5 * off_surface(rounded)[near_edge].mean()
    # only the directions choose the neighbours: a flipped normal keeps the point's own fit
    np.testing.assert_allclose(denoise_points(points, -truth, k), moved, atol=1e-12)
    small, small_normals = fibonacci_sphere(8)  # fewer than 10 points: left as they are
    np.testing.assert_array_equal(denoise_points(small, small_normals, 5), small)
    # the former hard cut at 32 degrees, unweighted, is still there on request
    hard = denoise_points(points, truth, k, agreement=0.85, angle_scale=None)
    assert off_surface(hard).mean() < 0.35 * off_surface(points).mean()


def _noisy_torus(n=8000, tube=0.25, sigma=0.025, seed=0):
    """Points on a torus (axis z, centre circle of radius 1, tube radius ``tube``), spread by
    area, Gaussian noise, the true normals, and a function giving points' distance to it."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, (2, 4 * n))
    keep = rng.uniform(0, 1 + tube, 4 * n) < 1 + tube * np.cos(v)  # area element
    u, v = u[keep][:n], v[keep][:n]
    normals = np.c_[np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)]
    points = np.c_[np.cos(u), np.sin(u), np.zeros(n)] + tube * normals

    def off_surface(p):
        around = np.arctan2(p[:, 1], p[:, 0])
        return np.abs(np.linalg.norm(p - np.c_[np.cos(around), np.sin(around), np.zeros(len(p))], axis=1) - tube)

    return points + rng.normal(scale=sigma, size=points.shape), normals, off_surface


def test_denoising_weights_neighbours_by_their_normals_angle():
    # a thin tube: 120 neighbours span about 50 degrees of it, so which neighbours a fit takes
    # matters. Normals estimated from the noisy points carry their noise: a hard cut at 32
    # degrees by them keeps more of it than the angle weighting does
    points, truth, off_surface = _noisy_torus()
    k = 120
    estimated = refit_directions(points, truth, k)  # directions from the points, sides from the truth
    weighted = off_surface(denoise_points(points, estimated, k)).mean()
    hard = off_surface(denoise_points(points, estimated, k, agreement=0.85, angle_scale=None)).mean()
    assert weighted < 0.25 * off_surface(points).mean()
    assert weighted < 0.9 * hard
    # and nearly as well as with the true normals
    assert weighted < 1.15 * off_surface(denoise_points(points, truth, k)).mean()


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"normals": None}, TypeError, "needs normals"),
        ({"k": 2}, ValueError, "k must be >= 3"),
        ({"agreement": -2.0}, ValueError, "agreement must be a cosine"),
        ({"agreement": True}, TypeError, "agreement must be a number"),
        ({"angle_scale": 0.0}, ValueError, "angle_scale must be positive"),
        ({"angle_scale": -5.0}, ValueError, "angle_scale must be a finite number >= 0"),
        ({"angle_scale": "25"}, TypeError, "angle_scale must be a number"),
    ],
)
def test_denoise_bad_arguments(kwargs, error, message):
    points, normals = fibonacci_sphere(2000)
    arguments = {"normals": normals, "k": 20, **kwargs}
    with pytest.raises(error, match=message):
        denoise_points(points, arguments.pop("normals"), arguments.pop("k"), **arguments)


@pytest.mark.parametrize(
    ("args", "kwargs", "error", "message"),
    [
        ((None, 20), {}, TypeError, "needs normals"),
        ((np.zeros((2000, 3)), 20), {}, ValueError, "zero length"),
        ((None, 2), {}, ValueError, "k must be >= 3"),
        ((None, 20), {"agreement": 2.0}, ValueError, "agreement must be a cosine"),
        ((None, 20), {"agreement": "high"}, TypeError, "agreement must be a number"),
        ((None, 20), {"degree": 4}, ValueError, "degree must be one of"),
        ((None, 20), {"degree": 2.0}, TypeError, "degree must be an integer"),
        ((None, 20), {"degree": True}, TypeError, "degree must be an integer"),
    ],
)
def test_bad_arguments(args, kwargs, error, message):
    points, normals = fibonacci_sphere(2000)
    given = normals if args[0] is None and message != "needs normals" else args[0]
    with pytest.raises(error, match=message):
        refit_directions(points, given, args[1], **kwargs)

"""Raw captures: exact copies of points, points far from the rest, coarsely quantised coordinates.

Copies (quantised LiDAR, merged overlapping scans) are oriented once, and every copy gets the
same normal and confidence; points far apart (junk records at a tile's origin, stray returns)
are oriented on their own, so that they cannot stretch the layout of the rest; axes quantised
to a coarse grid are dithered within its cells, so that terraces do not read as sheets.
"""

from pathlib import Path

import numpy as np
import pytest

import dipole_rs
import dipole_rs.artefacts as artefacts
from dipole_rs import io, orient, orient_detailed

from conftest import fibonacci_sphere

DATA = Path(__file__).resolve().parents[1] / "data"


def quantised_tile(seed=0, n=18_000, copies=10_000, step=0.01):
    """A gently curved, slightly noisy ground patch in UTM-like coordinates, quantised to
    `step` as a LAS file stores it (scale 0.01), with `copies` extra exact copies of its points."""
    rng = np.random.default_rng(seed)
    xy = rng.random((n, 2)) * [2.2, 2.0]
    z = 0.02 * np.sin(2 * xy[:, 0]) + 0.004 * rng.standard_normal(n)
    points = np.round(np.c_[xy, z] / step) * step + [1.4e6, 4.2e6, 68.0]
    points = np.vstack([points, points[rng.integers(0, n, copies)]])
    return points[rng.permutation(len(points))]


# ------------------------------------------------------------------------------------------
# Copies


def test_distinct_rows_first_occurrences_and_inverse():
    points = np.array([[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 1, 0], [-0.0, 0, 0], [1, 0, 0]])
    first, inverse = artefacts.distinct_rows(points)
    assert first.tolist() == [0, 1, 3] and inverse.tolist() == [0, 1, 0, 2, 0, 1]
    assert np.array_equal(points[first][inverse], points)
    assert artefacts.distinct_rows(points[[0, 1, 3]]) is None  # all distinct
    first, inverse = artefacts.distinct_rows(np.repeat(points[:2], 5, axis=0))  # too few to orient: said below
    assert first.tolist() == [0, 5] and inverse.tolist() == [0] * 5 + [1] * 5


def test_copies_of_fewer_than_three_points_are_an_error_that_says_so():
    # 500 copies of one point and one other point are two points, as for a cloud of two rows.
    points = np.vstack([np.ones((500, 3)), [[2.0, 2.0, 2.0]]])
    for call in (lambda: orient(points), lambda: orient(points, up=[0, 0, 1]),
                 lambda: orient(points, viewpoint=[0, 0, 5]), lambda: dipole_rs.transfer_orientation(
                     points, np.tile([0.0, 0, 1], (501, 1)), *fibonacci_sphere(300))):
        with pytest.raises(dipole_rs.DipoleRsError, match=r"at least 3 distinct points are needed, got 2 \(the other 499"):
            call()
    from dipole_rs.reconstruct import poisson_inputs

    with pytest.raises(dipole_rs.DipoleRsError, match="at least 3 distinct points near each other, got 2"):
        poisson_inputs(points, np.tile([0.0, 0, 1], (501, 1)))


def test_rows_differ_by_normal_trust_or_viewpoint():
    points = np.zeros((4, 3)) + [[0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0]]
    normals = np.array([[0, 0, 1.0], [0, 1.0, 0], [0, 0, 1], [0, 0, 1]])
    assert artefacts.distinct_rows(points) is not None
    assert artefacts.distinct_rows(points, normals) is None
    assert artefacts.distinct_rows(points, None, None, np.eye(4, 3)) is None
    same = normals.copy()
    same[1] = same[0]
    assert artefacts.distinct_rows(points, same, np.array([True, False, True, True])) is None
    assert artefacts.distinct_rows(points, same, np.array([True, True, False, False])) is not None


def test_copies_get_their_rows_orientation_exactly():
    points, truth = fibonacci_sphere(2000)
    rng = np.random.default_rng(3)
    picked = rng.integers(0, 2000, 700)
    cloud = np.vstack([points, points[picked]])
    once = orient_detailed(points)
    twice = orient_detailed(cloud)
    # The distinct rows come first here, in order: the same cloud as `points` alone.
    assert np.array_equal(twice.normals[:2000], once.normals)
    assert np.array_equal(twice.normals[2000:], once.normals[picked])
    assert np.array_equal(twice.confidence[2000:], once.confidence[picked])
    assert twice.stats["points"] == 2700 and twice.stats["duplicate_points"] == 700
    assert once.stats["duplicate_points"] == 0
    # Shuffled, copies still agree bit for bit.
    order = rng.permutation(len(cloud))
    shuffled = orient(cloud[order])
    back = np.empty_like(shuffled)
    back[order] = shuffled
    assert np.array_equal(back[2000:], back[picked])
    assert np.mean(np.einsum("ij,ij->i", back[:2000], truth) > 0) >= 0.99


@pytest.mark.parametrize("method", ["jet", "pca"])
def test_estimate_normals_counts_copies_once(method):
    points, _ = fibonacci_sphere(1000)
    cloud = np.vstack([points, points[::3], points[::7]])
    normals = dipole_rs.estimate_normals(cloud, k=12, method=method)
    assert np.array_equal(normals[:1000], dipole_rs.estimate_normals(points, k=12, method=method))
    assert np.array_equal(normals[1000:1334], normals[:1000:3])


def test_quantised_tile_with_copies_faces_up():
    """60% of a 1 cm-quantised tile's rows are copies: before, `auto_k` took 60 and the stacked-
    sheet test read the coincident points as sheets (29 of 28k facing down, 2636 more than 60
    degrees off vertical with the up hint); the distinct rows give none."""
    points = quantised_tile()
    result = orient_detailed(points, up=(0, 0, 1))
    assert result.stats["duplicate_points"] == len(points) - len(np.unique(points, axis=0))
    assert np.count_nonzero(result.normals[:, 2] < 0.5) == 0
    assert result.hints == {"up": [0.0, 0.0, 1.0]}


def test_known_counts_every_given_row():
    points, truth = fibonacci_sphere(1500)
    cloud = np.vstack([points, points[:300]])
    normals = np.vstack([truth, truth[:300]])
    known = np.zeros(len(cloud), dtype=bool)
    known[:50] = known[1500:1550] = True
    result = orient_detailed(cloud, normals, known=known)
    assert result.stats["duplicate_points"] == 300
    assert result.hints["known"] == 100
    assert np.array_equal(result.normals[1500:], result.normals[:300])
    assert np.all(np.einsum("ij,ij->i", result.normals[known], normals[known]) > 0.999)


# ------------------------------------------------------------------------------------------
# Far points


def autzen_crop():
    return io.read_point_cloud(DATA / "real" / "autzen_crop.las").points


def test_far_apart_finds_only_outlying_points():
    tile = autzen_crop()
    assert artefacts.far_apart(tile) is None
    side = np.ptp(tile, axis=0).max()
    junk = np.vstack([tile, [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], tile[:1] + [0, 0, 3 * side]])
    far = artefacts.far_apart(junk)
    assert far is not None and np.flatnonzero(far).tolist() == [len(tile), len(tile) + 1, len(tile) + 2]
    assert artefacts.far_apart(np.zeros((1, 3))) is None
    assert artefacts.far_apart(np.zeros((50, 3))) is None
    with np.errstate(all="raise"):
        assert artefacts.far_apart(np.array([[-1e308, 0, 0], [1e308, 0, 0], [0, 1, 0]])) is None


@pytest.mark.parametrize("distance", [10.0, 300.0, 1e5])
def test_junk_points_far_away_leave_the_tile_as_it_was(distance):
    """Two records far from the tile (junk at a LAS file's origin: laspy's append-bug-cpy.laz
    has two at 0, 0, 0, six million units off): before, two points 10 or 20 tile widths away
    left autzen's tile facing down and took 4-6 times as long."""
    tile = autzen_crop()
    alone = orient_detailed(tile)
    side = np.ptp(tile, axis=0).max()
    junk = tile.min(axis=0) - distance * side * np.array([[1.0, 1.0, 0.0], [1.0, 0.99, 0.0]])
    both = orient_detailed(np.vstack([tile, junk]))
    assert np.array_equal(both.normals[:len(tile)], alone.normals)
    assert np.array_equal(both.confidence[:len(tile)], alone.confidence)
    assert both.stats["far_points"] == 2 and alone.stats["far_points"] == 0
    assert both.stats["points"] == len(tile) + 2
    # Too few to fit: facing the up the tile implied, with no confidence.
    assert np.allclose(both.normals[len(tile):], [0, 0, 1]) and np.all(both.confidence[len(tile):] == 0)
    assert "far points" in both.timings


def test_a_far_cluster_is_oriented_as_a_cloud_of_its_own(monkeypatch):
    # A cluster below the quantile (0.1% of the points) is a few points: a larger quantile
    # lets one of 400 points (12%) count as far, to orient it on its own.
    monkeypatch.setattr(artefacts, "FAR_QUANTILE", 0.15)
    sphere, truth = fibonacci_sphere(3000)
    small, small_truth = fibonacci_sphere(400)
    far = 0.2 * small + [80.0, 0.0, 0.0]
    result = orient_detailed(np.vstack([sphere, far]))
    assert result.stats["far_points"] == 400
    normals = result.normals
    assert np.mean(np.einsum("ij,ij->i", normals[:3000], truth) > 0) >= 0.99
    assert np.mean(np.einsum("ij,ij->i", normals[3000:], small_truth) > 0) >= 0.99


def test_isolated_far_points_follow_the_hints():
    points, _ = fibonacci_sphere(1500)
    cloud = np.vstack([points, [[500.0, 0, 0]]])
    normals = orient(cloud, viewpoint=(0.0, 0.0, 0.0))  # a room scanned from its centre
    assert np.allclose(normals[-1], [-1, 0, 0])
    normals, confidence = orient(cloud, return_confidence=True)
    assert np.allclose(normals[-1], [1, 0, 0]) and confidence[-1] == 0  # away from the bulk
    normals = orient(cloud, up=(0, 1, 0))
    assert np.allclose(normals[-1], [0, 1, 0])
    given = np.vstack([points, [[0.0, 0.0, 1.0]]])
    known = np.zeros(len(cloud), dtype=bool)
    known[-1] = True
    given[-1] = [0, 0, -1]
    normals, confidence = orient(cloud, given, known=known, return_confidence=True)
    assert np.allclose(normals[-1], [0, 0, -1]) and confidence[-1] == 1


def test_far_junk_that_no_fit_holds_gets_the_isolated_normals():
    points, truth = fibonacci_sphere(3000)
    junk = np.array([[1e308, 0.0, 0.0], [-1e308, 0.0, 0.0], [0.0, 1e308, 0.0]])
    alone = orient(points)
    normals, confidence = orient(np.vstack([points, junk]), return_confidence=True)
    assert np.array_equal(normals[:3000], alone)
    assert np.allclose(normals[3000:], [[1, 0, 0], [-1, 0, 0], [0, 1, 0]]) and np.all(confidence[3000:] == 0)


def test_far_points_in_a_large_cloud_and_without_confidence():
    sphere, truth = fibonacci_sphere(6000)
    cloud = np.vstack([sphere, [[1e6, 1e6, 1e6]]])
    normals = orient(cloud, max_points=2000)
    assert np.mean(np.einsum("ij,ij->i", normals[:6000], truth) > 0) >= 0.99
    result = orient_detailed(cloud, confidence=False)
    assert result.confidence is None and result.stats["far_points"] == 1
    assert np.all(np.isfinite(result.normals))


def test_copies_and_far_points_through_the_cli(tmp_path, capsys):
    tile = autzen_crop()
    cloud = np.vstack([tile, tile[:100], [[0.0, 0.0, 0.0]] * 2])
    path = tmp_path / "junk.xyz"
    np.savetxt(path, cloud, fmt="%.3f")
    report = tmp_path / "report.json"
    from dipole_rs.cli import main

    assert main([str(path), "-o", str(tmp_path / "out.ply"), "--json", str(report)]) == 0
    import json

    counts = json.loads(report.read_text())["counts"]
    assert counts["duplicate_points"] == 101 and counts["far_points"] == 1
    said = capsys.readouterr().err
    assert "101 points are exact copies of others" in said and "1 point lies far from the rest" in said
    out = io.read_point_cloud(tmp_path / "out.ply")
    assert len(out.points) == len(cloud)
    assert np.array_equal(out.normals[len(tile):len(tile) + 100], out.normals[:100])


# ------------------------------------------------------------------------------------------
# Surfaces


def test_a_far_point_stays_out_of_the_surface():
    """One point 1000 radii from a 5000-point sphere stretched Poisson's octree over itself:
    the mesh had 6 vertices. Left out, the sphere's mesh is as without it."""
    from dipole_rs.reconstruct import poisson_inputs

    points, truth = fibonacci_sphere(5000)
    alone = dipole_rs.reconstruct(points, truth)
    cloud = np.vstack([points, [[1e3, 0.0, 0.0]]])
    normals = np.vstack([truth, [[1.0, 0.0, 0.0]]])
    mesh = dipole_rs.reconstruct(cloud, normals)
    assert len(mesh.vertices) == len(alone.vertices) and mesh.metadata["poisson_depth"] == alone.metadata["poisson_depth"]
    assert np.allclose(mesh.vertices, alone.vertices)
    samples, _, info = poisson_inputs(cloud, normals)
    assert np.array_equal(info["rows"], np.arange(5000)) and len(samples) == 5000


def test_copies_are_one_sample_of_the_surface():
    from dipole_rs.reconstruct import poisson_inputs

    points, truth = fibonacci_sphere(3000)
    cloud, normals = np.vstack([points, points[:1000]]), np.vstack([truth, truth[:1000]])
    samples, _, info = poisson_inputs(cloud, normals)
    assert np.array_equal(info["rows"], np.arange(3000))
    assert np.allclose(samples, poisson_inputs(points, truth)[0])
    # The same point with another normal is another sample.
    flipped = normals.copy()
    flipped[3000:] = -flipped[3000:]
    assert len(poisson_inputs(cloud, flipped)[2]["rows"]) == 4000


# ------------------------------------------------------------------------------------------
# Real files: a dense tile at its scale, and COPC


def test_dense_laz_tile_at_its_scale_faces_up(tmp_path):
    """laspy's plane.laz: 60% of its records copy another's (1 cm scale, 1.2 cm spacing).
    With the copies in its neighbourhoods 257 of its 28,185 normals faced down under the LAS
    up hint; oriented once, 11."""
    from dipole_rs.cli import main

    out = tmp_path / "plane.laz"
    assert main([str(DATA / "real" / "plane.laz"), "-o", str(out)]) == 0
    normals = io.read_point_cloud(out).normals
    assert len(normals) == 28_185
    assert np.count_nonzero(normals[:, 2] < 0) <= 28


def test_copc_input_is_written_as_plain_laz_with_its_crs(tmp_path):
    laspy = pytest.importorskip("laspy")
    from dipole_rs.cli import main

    source = DATA / "real" / "simple.copc.laz"
    out = tmp_path / "simple.laz"
    assert main([str(source), "-o", str(out), "--min-confidence", "0"]) == 0
    written, original = laspy.read(out), laspy.read(source)
    assert not any(v.user_id == "copc" for v in [*written.header.vlrs, *(written.header.evlrs or [])])
    def wkt(header):
        return [v.string for v in header.vlrs if v.record_id == 2112]

    assert wkt(written.header) == wkt(original.header) and wkt(original.header)
    assert np.array_equal(written.x, original.x) and np.array_equal(written.classification, original.classification)
    normals = io.read_point_cloud(out).normals
    assert np.mean(normals[:, 2] > 0) > 0.99  # aerial: up
    cloud = io.read_point_cloud(source)
    io.write_point_cloud(tmp_path / "again.laz", cloud.points, normals, like=cloud)
    assert len(laspy.read(tmp_path / "again.laz").points) == len(original.points)


# ------------------------------------------------------------------------------------------
# Coarsely quantised coordinates


def ground_patch(step, noise, seed=0, n=18_000):
    """A gently curved ground patch (1.56 cm spacing), `noise` Gaussian, quantised to `step`
    and shifted to UTM-like coordinates, copies removed (as `orient` would)."""
    rng = np.random.default_rng(seed)
    xy = rng.random((n, 2)) * [2.2, 2.0]
    z = 0.02 * np.sin(2 * xy[:, 0]) + noise * rng.standard_normal(n)
    points = np.round(np.c_[xy, z] / step) * step
    return np.unique(points, axis=0) + [1.4e6, 4.2e6, 68.0]


def test_coordinate_steps_find_the_grid_of_each_axis():
    points = ground_patch(0.01, 0.004)
    np.testing.assert_allclose(artefacts.coordinate_steps(points), 0.01, rtol=1e-6)
    rng = np.random.default_rng(1)
    assert np.all(artefacts.coordinate_steps(rng.random((5000, 3))) == 0)
    flat = np.c_[np.round(rng.random((5000, 2)) * 100) / 100, np.zeros(5000)]
    np.testing.assert_allclose(artefacts.coordinate_steps(flat), [0.01, 0.01, 0.0], rtol=1e-6)
    tile = autzen_crop()  # scale 1 cm, spacing about a metre: nothing to dither
    assert artefacts.dequantised(tile) is tile


def test_dither_stays_in_the_cell_and_follows_the_point_not_its_row():
    points = ground_patch(0.015, 0.004)
    moved = artefacts.dequantised(points)
    assert moved is not points
    offset = moved - points
    assert np.all(np.abs(offset) <= 0.0075 + 1e-9)
    assert np.abs(offset.mean(axis=0)).max() < 0.0005 and offset.std(axis=0).min() > 0.003  # uniform over the cell
    order = np.random.default_rng(2).permutation(len(points))
    np.testing.assert_array_equal(artefacts.dequantised(points[order]), moved[order])


@pytest.mark.parametrize("step, noise", [(0.01, 0.002), (0.015, 0.002), (0.015, 0.004), (0.015, 0.008)])
def test_coarsely_quantised_ground_faces_up_without_hints(step, noise):
    """Quantised to 0.64-0.96 spacings, the terraces read as stacked sheets: 41-75% of these
    patches faced down with no hint before the dither; none do now."""
    points = ground_patch(step, noise)
    result = orient_detailed(points)
    assert result.stats.get("implied_hint") == {"up": [0.0, 0.0, 1.0]}
    assert np.mean(result.normals[:, 2] > 0) >= 0.999


# ------------------------------------------------------------------------------------------
# Objects far apart in one cloud


@pytest.mark.parametrize("apart", [30.0, 300.0])
def test_objects_far_apart_keep_their_patches(apart):
    """Two copies of a cow, `apart` of its sizes from each other: the patch grid's first trial
    saw each within a few cells, and the cloud got 22 (30 apart) or 2 (300 apart) patches
    instead of about twice the 238 of one cow alone, each cow 0.9874-0.9897 outward instead of
    0.9913. Both objects as one cloud now orient as each alone."""
    from dipole_rs.sampling import load_mesh, sample_cloud

    points, truth = sample_cloud(load_mesh(DATA / "meshes" / "cow.obj"), 10_000, seed=0)
    alone = orient_detailed(points)
    shift = [apart * np.ptp(points, axis=0).max(), 0.0, 0.0]
    both = orient_detailed(np.vstack([points, points + shift]))
    assert both.stats["far_points"] == 0
    assert both.stats["patches"] >= 1.5 * alone.stats["patches"]
    for half in (both.normals[:10_000], both.normals[10_000:]):
        assert np.mean(np.einsum("ij,ij->i", half, truth) > 0) >= np.mean(np.einsum("ij,ij->i", alone.normals, truth) > 0) - 0.002


# ------------------------------------------------------------------------------------------
# Scattered points off the surface


def _with_scattered_points(name, share):
    from dipole_rs.sampling import load_mesh, sample_cloud

    points, truth = sample_cloud(load_mesh(DATA / "meshes" / f"{name}.obj"), 10_000, seed=0)
    lo, hi = points.min(axis=0), points.max(axis=0)
    scattered = lo + (hi - lo) * np.random.default_rng(1).random((int(share * 10_000), 3))
    return points, np.vstack([points, scattered]), truth


@pytest.mark.parametrize("name, share", [("spot", 0.1), ("fandisk", 0.2), ("cow", 0.2)])
def test_scattered_points_do_not_turn_a_closed_cloud_inside_out(name, share):
    """Points uniform in the box (10-20% as many as the surface's): the stack pass read them as
    sheets across the surface and flipped all of it (0.00-0.06 outward). Few points have a face
    across here, so the rounds no longer run (`stacks.MIN_ACROSS_SHARE`)."""
    _, cloud, truth = _with_scattered_points(name, share)
    result = orient_detailed(cloud)
    assert result.stats["stack_flips"] == 0
    assert np.mean(np.einsum("ij,ij->i", result.normals[:10_000], truth) > 0) >= 0.98


@pytest.mark.parametrize("name, share", [("spot", 0.1), ("cow", 0.2)])
def test_a_cloud_turned_inside_out_is_turned_back_by_its_winding_number(name, share, monkeypatch):
    """With the stack rounds forced on (every cloud, however few faces across), the scattered
    points turn the whole surface inside out; the winding number of the final normals, about
    -1/2 at most points, turns it back."""
    import dipole_rs.stacks

    rounds = dipole_rs.stacks.stack_consistency
    monkeypatch.setattr(dipole_rs.stacks, "stack_consistency", lambda *a, **kw: rounds(*a, **{**kw, "min_across": 0.0}))
    points, cloud, truth = _with_scattered_points(name, share)
    result = orient_detailed(cloud)
    assert result.stats["final_flip"] and result.stats["stack_flips"] > 5000
    assert np.mean(np.einsum("ij,ij->i", result.normals[:10_000], truth) > 0) >= 0.94
    clean = orient_detailed(points)
    assert not clean.stats["final_flip"]

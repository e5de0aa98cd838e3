"""dipole_rs.refine.winding_gradient: normals far off the winding number's slope turn to follow it."""

import numpy as np
import pytest

import dipole_rs
from dipole_rs.refine import winding_gradient

from conftest import fibonacci_sphere, raises_naming_the_argument


def plate_with_sides(thickness=0.1, step=0.05, side_signs=None):
    """A plate 2 x 2 x `thickness` sampled every `step`: its two faces with their outward
    normals, and two of its narrow sides (x = -1, x = 1) with normals along the faces, signs
    alternating (as fits over the faces give them). Returns points, normals, the sides' mask."""
    g = np.arange(-1.0, 1.0 + step / 2, step)
    x, y = [a.ravel() for a in np.meshgrid(g, g)]
    faces = [np.c_[x, y, np.full_like(x, z)] for z in (thickness / 2, -thickness / 2)]
    t = g[1:-1]
    sides = np.vstack([np.c_[np.full_like(t, s), t, np.zeros_like(t)] for s in (-1.0, 1.0)])
    signs = np.where(np.arange(len(sides)) % 2 == 0, 1.0, -1.0) if side_signs is None else side_signs
    normals = np.vstack([np.tile([0, 0, 1.0], (len(x), 1)), np.tile([0, 0, -1.0], (len(x), 1)),
                         np.c_[np.zeros((len(sides), 2)), signs]])
    mask = np.r_[np.zeros(2 * len(x), dtype=bool), np.ones(len(sides), dtype=bool)]
    return np.vstack(faces + [sides]), normals, mask


def test_the_sides_of_a_plate_turn_outward_and_the_faces_stay():
    points, normals, sides = plate_with_sides()
    fixed, turned = winding_gradient(points, normals)
    assert turned[sides].all() and not turned[~sides].any()
    outward_x = np.sign(points[sides, 0])
    assert np.all(fixed[sides, 0] * outward_x > 0.5)  # mostly along the side's normal, signed right
    np.testing.assert_array_equal(fixed[~sides], normals[~sides])
    np.testing.assert_allclose(np.linalg.norm(fixed, axis=1), 1.0)


def test_right_normals_and_smooth_surfaces_are_left_alone():
    points, outward = fibonacci_sphere(3000)
    fixed, turned = winding_gradient(points, 2.0 * outward)
    assert not turned.any() and np.allclose(fixed, outward)
    # Scattered wrong signs are the slope's business (the field is along their normal line).
    wrong = np.zeros(len(points), dtype=bool)
    wrong[::37] = True
    _, turned = winding_gradient(points, np.where(wrong[:, None], -outward, outward))
    assert not turned.any()


def test_agreement_decides_how_far_off_a_normal_may_lie():
    points, outward = fibonacci_sphere(3000)
    # Tilt every 50th normal by 45 degrees (and break the smoothness so that it is tested).
    tilted = outward.copy()
    pick = np.arange(0, len(points), 50)
    tangent = np.cross(outward[pick], [0.0, 0.0, 1.0])
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    tilted[pick] = (outward[pick] + tangent) / np.sqrt(2)
    from dipole_rs import _core

    tilted[_core.knn(points, 2)[pick, 1]] *= -1.0  # a wrong neighbour: the region is not smooth
    _, strict = winding_gradient(points, tilted, agreement=0.95)
    _, loose = winding_gradient(points, tilted, agreement=0.5)
    assert strict[pick].mean() > 0.9 and not loose[pick].any()


def test_protected_points_keep_their_normal():
    points, normals, sides = plate_with_sides()
    protect = sides.copy()
    protect[np.flatnonzero(sides)[::2]] = False
    fixed, turned = winding_gradient(points, normals, protect=protect)
    assert not turned[protect].any() and turned[sides & ~protect].all()
    np.testing.assert_array_equal(fixed[protect], normals[protect])


def test_the_field_is_returned_where_points_were_tested():
    points, normals, sides = plate_with_sides()
    fixed, turned, strength, cosine = winding_gradient(points, normals, return_field=True)
    assert strength.shape == cosine.shape == (len(points),)
    tested = np.isfinite(strength)
    assert tested[sides].all() and np.array_equal(tested, np.isfinite(cosine))
    assert np.all(strength[tested] >= 0)
    assert np.all(np.abs(cosine[turned]) < 0.85) and np.all(np.abs(cosine[tested & ~turned]) >= 0.85)
    with pytest.raises(TypeError, match="return_field"):
        winding_gradient(points, normals, return_field=1)


def test_a_given_graph_and_areas_are_used_like_the_built_ones():
    from dipole_rs import _core
    from dipole_rs.refine import _knn_areas

    points, normals, _ = plate_with_sides()
    graph = _core.knn(points, 20)
    a = winding_gradient(points, normals)
    b = winding_gradient(points, normals, neighbours=graph, areas=_knn_areas(points, graph))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_tiny_clouds_pass_through():
    fixed, turned = winding_gradient(np.eye(3), np.eye(3))
    assert not turned.any() and np.allclose(fixed, np.eye(3))


def test_orient_runs_it_without_hints_and_not_with_one():
    points, _ = fibonacci_sphere(3000)
    result = dipole_rs.orient_detailed(points, network=False)
    assert "winding gradient" in result.timings and result.stats["gradient_turns"] >= 0
    hinted = dipole_rs.orient_detailed(points, network=False, viewpoint=[0.0, 0.0, 0.0])
    assert "winding gradient" not in hinted.timings and hinted.stats["gradient_turns"] == 0
    unrefined = dipole_rs.orient_detailed(points, network=False, refine=False)
    assert "winding gradient" not in unrefined.timings


def test_orient_turns_the_sides_of_a_thin_solid():
    # A board 4 x 1 x 0.06, about 1.8 spacings thick at 8000 points: its long sides are a strip
    # or two of points whose fits see mostly the faces. The gradient stage turns them (a
    # control run without it gets fewer of them outward).
    import unittest.mock

    import trimesh

    from dipole_rs import refine

    mesh = trimesh.creation.box(extents=[4.0, 1.0, 0.06])
    points, faces = trimesh.sample.sample_surface(mesh, 8000, seed=3)
    truth = mesh.face_normals[faces]
    side = np.abs(truth[:, 1]) > 0.9

    def unchanged(points, normals, **kwargs):
        n = len(points)
        unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
        return unit, np.zeros(n, dtype=bool), np.full(n, np.nan), np.full(n, np.nan)

    result = dipole_rs.orient_detailed(points, network=False)
    with unittest.mock.patch.object(refine, "winding_gradient", unchanged):
        without = dipole_rs.orient(points, network=False)
    right = lambda n: float(np.mean(np.einsum("ij,ij->i", n[side], truth[side]) > 0))  # noqa: E731
    assert result.stats["gradient_turns"] > 50
    assert right(result.normals) > right(without) + 0.005
    assert float(np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0)) > 0.99


@pytest.mark.parametrize(
    "kwargs, error, name",
    [
        (dict(points="abc"), TypeError, "points"),
        (dict(points=np.zeros((10, 2))), ValueError, "points"),
        (dict(normals=np.zeros((10, 3))), ValueError, "normals"),
        (dict(areas=-np.ones(10)), ValueError, "areas"),
        (dict(k=1), ValueError, "k"),
        (dict(neighbours=np.zeros((9, 3), dtype=int)), ValueError, "neighbours"),
        (dict(softening=-1.0), ValueError, "softening"),
        (dict(theta=1.0), ValueError, "theta"),
        (dict(protect=np.ones(9, dtype=bool)), ValueError, "protect"),
        (dict(agreement=1.5), ValueError, "agreement"),
        (dict(agreement=-0.1), ValueError, "agreement"),
    ],
)
def test_bad_input_names_the_argument(kwargs, error, name):
    raises_naming_the_argument(winding_gradient, kwargs, error, name)


def test_turn_normals_false_keeps_every_estimated_direction():
    # The board of the test above: with turn_normals=False no stage turns a normal, and each
    # output is +-(the normal orient estimates), as with the stage on where it turned nothing.
    import trimesh

    mesh = trimesh.creation.box(extents=[4.0, 1.0, 0.06])
    points, _ = trimesh.sample.sample_surface(mesh, 8000, seed=3)
    kept = dipole_rs.orient_detailed(points, network=False, turn_normals=False)
    turned = dipole_rs.orient_detailed(points, network=False)
    assert "winding gradient" not in kept.timings and kept.stats["gradient_turns"] == 0
    assert turned.stats["gradient_turns"] > 0
    same_line = np.abs(np.einsum("ij,ij->i", kept.normals, turned.normals)) > 1 - 1e-5
    assert (~same_line).sum() == turned.stats["gradient_turns"]
    with pytest.raises(TypeError, match="turn_normals"):
        dipole_rs.orient(points, turn_normals="no")


def test_the_cli_and_reconstruct_pass_turn_normals(tmp_path, monkeypatch):
    from dipole_rs import cli, pipeline
    from dipole_rs.io import write_point_cloud

    points, outward = fibonacci_sphere(2000)
    path = tmp_path / "sphere.ply"
    write_point_cloud(path, points, None)
    seen = []
    real = pipeline.orient_detailed

    def spy(*args, **kwargs):
        seen.append(kwargs.get("turn_normals"))
        return real(*args, **kwargs)

    monkeypatch.setattr(dipole_rs, "orient_detailed", spy)
    monkeypatch.setattr(pipeline, "orient_detailed", spy)
    assert cli.main([str(path), "--no-network", "--keep-directions", "--quiet"]) == 0
    assert cli.main([str(path), "--no-network", "-o", str(tmp_path / "b.ply"), "--quiet"]) == 0
    assert seen[:2] == [False, True]
    pytest.importorskip("pymeshlab")
    dipole_rs.reconstruct(points, depth=5, orient_options={"network": False})
    assert seen[-1] is False
    dipole_rs.reconstruct(points, depth=5, orient_options={"network": False, "turn_normals": True})
    assert seen[-1] is True

"""dipole_rs.reconstruct: screened Poisson (PyMeshLab) with density trimming, and CLI --mesh."""

import builtins
import importlib
import os
import re

import numpy as np
import pytest
import trimesh

import dipole_rs
from dipole_rs import DipoleRsError
from dipole_rs.cli import main

from conftest import fibonacci_sphere

reconstruct_module = importlib.import_module("dipole_rs.reconstruct")  # the attribute is the function


@pytest.fixture(scope="module")
def sphere():
    return fibonacci_sphere(3000)


@pytest.fixture(scope="module")
def hemisphere():
    points, normals = fibonacci_sphere(4000)
    upper = points[:, 2] > 0
    return points[upper], normals[upper]


@pytest.fixture(scope="module")
def sphere_mesh(sphere):
    points, normals = sphere
    return dipole_rs.reconstruct(points, normals, depth=6)


def test_sphere_is_closed_outward_and_on_the_surface(sphere_mesh):
    mesh = sphere_mesh
    assert isinstance(mesh, trimesh.Trimesh)
    assert mesh.is_watertight
    assert mesh.volume > 0  # faces wound outward, like the normals
    assert mesh.volume == pytest.approx(4 / 3 * np.pi, rel=0.05)
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(radius - 1).max() < 0.03
    assert mesh.vertices.dtype == np.float64 and mesh.faces.shape[1] == 3
    density = mesh.vertex_attributes["poisson_density"]
    assert density.shape == (len(mesh.vertices),) and np.all(np.isfinite(density))
    assert mesh.metadata["poisson_depth"] == 6


def test_normals_decide_the_side(sphere):
    points, normals = sphere
    inward = dipole_rs.reconstruct(points, -normals, depth=6)
    assert inward.volume < 0  # the same surface, wound the other way


def test_without_normals_orients_first(sphere):
    points, _ = sphere
    mesh = dipole_rs.reconstruct(points, orient_options={"network": False}, depth=6)
    assert mesh.is_watertight and mesh.volume > 0


def test_trim_removes_the_unsupported_shell(hemisphere):
    points, normals = hemisphere
    closed = dipole_rs.reconstruct(points, normals, depth=6, trim=0)
    trimmed = dipole_rs.reconstruct(points, normals, depth=6)  # default trim
    # Poisson closes the open hemisphere with a shell far below the points ...
    assert (closed.vertices[:, 2] < -0.15).sum() > 100
    # ... which the density trim removes, keeping the supported part whole (the rim, at z = 0,
    # curls down by about a tenth of the radius: no samples hold it there)
    assert (trimmed.vertices[:, 2] < -0.15).sum() == 0
    assert np.abs(np.linalg.norm(trimmed.vertices, axis=1) - 1).max() < 0.06
    assert trimmed.area == pytest.approx(2 * np.pi, rel=0.08)
    assert not trimmed.is_watertight
    assert len(trimmed.vertex_attributes["poisson_density"]) == len(trimmed.vertices)
    assert trimmed.faces.max() < len(trimmed.vertices)  # renumbered, nothing dangling
    untrimmed = dipole_rs.reconstruct(points, normals, depth=6, trim=None)
    np.testing.assert_array_equal(untrimmed.faces, closed.faces)  # None is the same as 0


def test_far_from_origin_keeps_detail(hemisphere):
    points, normals = hemisphere
    near = dipole_rs.reconstruct(points, normals, depth=6)
    far = dipole_rs.reconstruct(points + 1e6, normals, depth=6)  # MeshLab works in float32
    np.testing.assert_allclose(far.vertices - 1e6, near.vertices, atol=1e-6)
    np.testing.assert_array_equal(far.faces, near.faces)


@pytest.mark.parametrize("scale", [1e200, 1e-200])
def test_extreme_scales_give_the_same_surface(scale):
    # The refit and the denoising work in the centred unit frame too: at 1e200 their squared
    # distances overflowed (numpy's eigensolver failed), at 1e-200 they vanished.
    points, normals = _noisy_sphere(0.03)
    unit = dipole_rs.reconstruct(points, normals, depth=6, refit_normals=True)
    assert unit.metadata["denoise_k"] is not None and unit.metadata["refit_k"] is not None
    scaled = dipole_rs.reconstruct(points * scale, normals, depth=6, refit_normals=True)
    np.testing.assert_array_equal(scaled.faces, unit.faces)
    np.testing.assert_allclose(scaled.vertices / scale, unit.vertices, atol=1e-9)


def test_deterministic_and_accepts_objects(sphere, sphere_mesh):
    points, normals = sphere

    class FakeOpen3DCloud:
        def __init__(self):
            self.points, self.normals = points.tolist(), normals.tolist()

        def has_normals(self):
            return True

    again = dipole_rs.reconstruct(FakeOpen3DCloud(), depth=6)  # its own (oriented) normals
    np.testing.assert_array_equal(again.vertices, sphere_mesh.vertices)
    np.testing.assert_array_equal(again.faces, sphere_mesh.faces)


def test_default_depth():
    depth = reconstruct_module.default_depth
    assert [depth(n) for n in (10, 1000, 10_000, 20_000, 100_000, 1_000_000, 10**8)] == [6, 6, 8, 8, 9, 10, 10]


def _noisy_sphere(sigma, n=3000, seed=0):
    points, normals = fibonacci_sphere(n)
    return points + np.random.default_rng(seed).normal(scale=sigma, size=points.shape), normals


def test_noise_in_spacings():
    noise = reconstruct_module.noise_in_spacings
    clean, _ = fibonacci_sphere(3000)
    levels = [noise(_noisy_sphere(sigma)[0]) for sigma in (0.0, 0.01, 0.03)]
    assert levels[0] < 0.05  # curvature alone
    assert levels[0] < levels[1] < levels[2]
    # the measure auto_k uses: 0.03 of a radius-1 sphere of 3000 points is ~0.33 spacings, k 29
    assert 0.28 < levels[2] < 0.38 and dipole_rs.auto_k(_noisy_sphere(0.03)[0]) > 20
    points = _noisy_sphere(0.01)[0]
    assert noise(points * 1000 + 5) == pytest.approx(noise(points), rel=1e-6)  # scale-free
    for scale in (1e200, 1e-200):  # its squared distances neither overflow nor vanish
        assert noise(points * scale) == pytest.approx(noise(points), rel=1e-9)
    assert noise(clean[:9]) == 0.0 and noise(np.ones((50, 3))) == 0.0
    with pytest.raises(ValueError, match=r"points.*shape \(n, 3\)"):
        noise(clean[:, :2])


def test_default_point_weight_follows_the_noise():
    weight_for = reconstruct_module._point_weight_for_noise
    unit = reconstruct_module.UNIT_WEIGHT_NOISE
    assert weight_for(0.0) == 64.0 and weight_for(unit / 8) == pytest.approx(64.0)
    assert weight_for(unit / 4) == pytest.approx(16.0) and weight_for(unit / 2) == pytest.approx(4.0)
    assert weight_for(unit) == pytest.approx(1.0)
    assert weight_for(2 * unit) == 1.0 and weight_for(0.01) == 64.0
    default = reconstruct_module.default_point_weight
    assert default(fibonacci_sphere(3000)[0]) == 64.0
    assert 1.0 <= default(_noisy_sphere(0.03)[0]) < 2.0


def test_point_weight_default_smooths_noise_and_keeps_detail(sphere_mesh):
    assert sphere_mesh.metadata["poisson_point_weight"] == 64.0  # a clean cloud: interpolated
    points, normals = _noisy_sphere(0.03)
    default = dipole_rs.reconstruct(points, normals, depth=6, denoise=False)  # the points as given
    # (to rounding: reconstruct measures the noise in a centred unit frame)
    assert default.metadata["poisson_point_weight"] == pytest.approx(reconstruct_module.default_point_weight(points), rel=1e-9)
    fixed = dipole_rs.reconstruct(points, normals, depth=6, point_weight=16, denoise=False)
    assert fixed.metadata["poisson_point_weight"] == 16.0

    def error(mesh):
        return np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).mean()

    # a noisy cloud gets a low weight: the surface is smoothed instead of following the noise
    assert error(default) < 0.7 * error(fixed)
    unscreened = dipole_rs.reconstruct(points, normals, depth=6, point_weight=0)
    assert unscreened.metadata["poisson_point_weight"] == 0.0 and unscreened.is_watertight


def test_noisy_clouds_are_denoised_before_poisson(sphere_mesh):
    assert sphere_mesh.metadata["denoise_k"] is None  # a clean cloud is not
    points, normals = _noisy_sphere(0.03)
    k = reconstruct_module.refit_k(points)
    default = dipole_rs.reconstruct(points, normals, depth=6)  # given (true) normals: denoised too
    assert default.metadata["denoise_k"] == k and default.metadata["refit_k"] is None
    samples = reconstruct_module.denoise_points(points, normals, k)
    # the screening weight follows the noise left in the points Poisson gets
    assert default.metadata["poisson_point_weight"] == pytest.approx(reconstruct_module.default_point_weight(samples), rel=1e-9)
    assert default.metadata["poisson_point_weight"] > 4 * reconstruct_module.default_point_weight(points)
    raw = dipole_rs.reconstruct(points, normals, depth=6, denoise=False)
    assert raw.metadata["denoise_k"] is None

    def error(mesh):
        return np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).mean()

    assert error(default) < 0.98 * error(raw)  # closer to the sphere (depth 6 limits the gain)
    refitted = dipole_rs.reconstruct(points, normals, depth=6, refit_normals=True)
    assert refitted.metadata["denoise_k"] == refitted.metadata["refit_k"] == k
    clean, clean_normals = fibonacci_sphere(3000)
    forced = dipole_rs.reconstruct(clean, clean_normals, depth=6, denoise=True)
    assert forced.metadata["denoise_k"] == reconstruct_module.refit_k(clean) and forced.volume > 0


def test_refit_k_and_degree():
    refit_k, refit_degree = reconstruct_module.refit_k, reconstruct_module.refit_degree
    clean = fibonacci_sphere(3000)[0]  # auto_k 20: a clean cloud's cubic fits over 1.25 times k
    assert dipole_rs.auto_k(clean) == 20 and refit_k(clean) == 25 and refit_degree(clean) == 3
    noisy = _noisy_sphere(0.03)[0]  # a noisy one's quadratic fits reach further
    assert refit_k(noisy) == round(2.5 * dipole_rs.auto_k(noisy)) > 60 and refit_degree(noisy) == 2
    small = _noisy_sphere(0.05, n=1500)[0]  # clean k is n / 100 = 15 below 2000 points
    assert dipole_rs.auto_k(small) > 15 and refit_k(small) == round(2.5 * dipole_rs.auto_k(small))
    assert refit_degree(small) == 2
    assert refit_k(fibonacci_sphere(500)[0]) == 12  # auto_k 10 -> 12.5, rounded to even
    assert refit_k(fibonacci_sphere(8)[0]) == 8  # at most the point count
    for function in (refit_k, refit_degree):
        with pytest.raises(ValueError, match="points"):
            function(noisy[:, :2])


def test_noise_below_auto_ks_growth_still_counts_as_noisy():
    # 0.018 of a radius-1 sphere of 3000 points is ~0.22 spacings: auto_k has not grown (it
    # does from ~0.27), but the noise decides the refit and the denoising.
    points, normals = _noisy_sphere(0.018)
    assert dipole_rs.auto_k(points) == 20
    assert reconstruct_module.noise_in_spacings(points) >= reconstruct_module.NOISY_NOISE
    assert reconstruct_module.refit_k(points) == 50 and reconstruct_module.refit_degree(points) == 2
    default = dipole_rs.reconstruct(points, normals, depth=6)
    assert default.metadata["denoise_k"] == 50
    raw = dipole_rs.reconstruct(points, normals, depth=6, denoise=False)

    def error(mesh):
        return np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).mean()

    assert error(default) < error(raw)
    barely, _ = _noisy_sphere(0.005)  # ~0.06 spacings: clean settings
    assert reconstruct_module.refit_degree(barely) == 3


def test_refit_normals_keeps_signs_and_smooths_directions():
    points, truth = _noisy_sphere(0.03)
    k = dipole_rs.auto_k(points)
    estimated = dipole_rs.estimate_normals(points, k=k).astype(np.float64)
    estimated *= np.where(np.einsum("ij,ij->i", estimated, truth) < 0, -1.0, 1.0)[:, None]  # outward
    given = dipole_rs.reconstruct(points, estimated, depth=6)
    assert given.metadata["refit_k"] is None  # given normals are used as they are by default
    refitted = dipole_rs.reconstruct(points, estimated, depth=6, refit_normals=True)
    assert refitted.metadata["refit_k"] == reconstruct_module.refit_k(points)
    assert refitted.volume > 0  # outward, as given
    inward = dipole_rs.reconstruct(points, -estimated, depth=6, refit_normals=True)
    assert inward.volume < 0 and inward.metadata["refit_k"] == refitted.metadata["refit_k"]

    def error(mesh):
        return np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).mean()

    assert error(refitted) < error(given)  # smoother directions, a smoother surface
    unchanged = dipole_rs.reconstruct(points, estimated, depth=6, refit_normals=False)
    np.testing.assert_array_equal(unchanged.vertices, given.vertices)
    assert refitted.metadata["refit_degree"] == 2 and given.metadata["refit_degree"] is None
    # a clean cloud is refitted with cubic jets over fewer neighbours
    clean, normals = fibonacci_sphere(3000)
    clean_mesh = dipole_rs.reconstruct(clean, normals, depth=6, refit_normals=True)
    assert clean_mesh.metadata["refit_k"] == 25 and clean_mesh.metadata["refit_degree"] == 3


def test_very_noisy_clouds_give_poisson_normals_refitted_over_a_wider_cut():
    R = reconstruct_module
    points, truth = _noisy_sphere(0.05)  # 0.40 spacings: as 0.6% noise on the bench's clouds
    assert R.noise_in_spacings(points) >= R.WIDE_REFIT_NOISE
    k = R.refit_k(points)
    estimated = dipole_rs.estimate_normals(points, k=dipole_rs.auto_k(points)).astype(np.float64)
    estimated *= np.where(np.einsum("ij,ij->i", estimated, truth) < 0, -1.0, 1.0)[:, None]
    mesh = dipole_rs.reconstruct(points, estimated, depth=6, refit_normals=True)
    assert mesh.metadata["refit_agreement"] == R.WIDE_REFIT_AGREEMENT
    # the points are denoised by the 32-degree refit, Poisson gets the 46-degree one
    narrow = R.refit_directions(points, estimated, k)
    wide = R.refit_directions(points, estimated, k, agreement=R.WIDE_REFIT_AGREEMENT)
    assert np.abs(wide - narrow).max() > 1e-3
    samples = R.denoise_points(points, narrow, k)
    by_hand = dipole_rs.reconstruct(samples, wide, depth=6, refit_normals=False, denoise=False)
    # (the same surface up to rounding: the unit frame follows the bounds of the points given)
    np.testing.assert_array_equal(mesh.faces, by_hand.faces)
    np.testing.assert_allclose(mesh.vertices, by_hand.vertices, atol=1e-9)
    assert mesh.metadata["poisson_point_weight"] == by_hand.metadata["poisson_point_weight"]
    # less noise, a clean cloud or normals used as given: the 32-degree refit alone
    milder, _ = _noisy_sphere(0.03)
    assert R.NOISY_NOISE <= R.noise_in_spacings(milder) < R.WIDE_REFIT_NOISE
    milder_mesh = dipole_rs.reconstruct(milder, truth, depth=6, refit_normals=True)
    assert milder_mesh.metadata["refit_agreement"] == R.REFIT_AGREEMENT
    clean, clean_normals = fibonacci_sphere(3000)
    assert dipole_rs.reconstruct(clean, clean_normals, depth=6, refit_normals=True).metadata[
        "refit_agreement"] == R.REFIT_AGREEMENT
    assert dipole_rs.reconstruct(points, estimated, depth=6).metadata["refit_agreement"] is None


def test_poisson_inputs_are_what_reconstruct_hands_poisson():
    R = reconstruct_module
    points, truth = _noisy_sphere(0.05)  # the wider cut's noise: two refits, one denoising
    k = R.refit_k(points)
    estimated = dipole_rs.estimate_normals(points, k=dipole_rs.auto_k(points)).astype(np.float64)
    estimated *= np.where(np.einsum("ij,ij->i", estimated, truth) < 0, -1.0, 1.0)[:, None]
    samples, normals, info = R.poisson_inputs(points, estimated, refit_normals=True)
    assert samples.shape == normals.shape == points.shape
    assert samples.dtype == normals.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-12)
    narrow = R.refit_directions(points, estimated, k)
    np.testing.assert_allclose(samples, R.denoise_points(points, narrow, k), atol=1e-9)
    np.testing.assert_allclose(normals, R.refit_directions(points, estimated, k, agreement=R.WIDE_REFIT_AGREEMENT),
                               atol=1e-9)
    mesh = dipole_rs.reconstruct(points, estimated, depth=6, refit_normals=True)
    np.testing.assert_array_equal(info.pop("rows"), np.arange(len(points)))
    assert [rows.tolist() for rows in info.pop("pieces")] == [list(range(len(points)))]
    assert mesh.metadata["poisson_pieces"] == 1
    assert info == {key: mesh.metadata[key] for key in ("refit_k", "refit_degree", "refit_agreement", "denoise_k")}
    by_hand = dipole_rs.reconstruct(samples, normals, depth=6, refit_normals=False, denoise=False)
    np.testing.assert_array_equal(mesh.faces, by_hand.faces)
    # given normals are kept as they are (only the points move); none: the cloud is oriented
    kept_samples, kept, kept_info = R.poisson_inputs(points, truth)
    np.testing.assert_allclose(kept, truth, atol=1e-12)
    assert kept_info["refit_k"] is None and kept_info["denoise_k"] == k
    _, oriented, oriented_info = R.poisson_inputs(points, orient_options={"network": False})
    assert oriented_info["refit_k"] == k and np.mean(np.einsum("ij,ij->i", oriented, truth) > 0) > 0.99
    with pytest.raises(ValueError, match="orient_options is only used"):
        R.poisson_inputs(points, truth, orient_options={"k": 20})
    with pytest.raises(TypeError, match="denoise must be"):
        R.poisson_inputs(points, truth, denoise="yes")
    with pytest.raises(DipoleRsError, match="at least 3 points"):
        R.poisson_inputs(points[:2], truth[:2])


def test_orienting_itself_refits_a_noisy_cloud():
    points, _ = _noisy_sphere(0.03)
    mesh = dipole_rs.reconstruct(points, depth=6, orient_options={"network": False})
    assert mesh.metadata["refit_k"] == reconstruct_module.refit_k(points) and mesh.volume > 0
    kept = dipole_rs.reconstruct(points, depth=6, orient_options={"network": False}, refit_normals=False)
    assert kept.metadata["refit_k"] is None


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"refit_normals": "yes"}, TypeError, "refit_normals must be True, False or None"),
        ({"refit_normals": 1}, TypeError, "refit_normals must be True, False or None"),
        ({"denoise": "yes"}, TypeError, "denoise must be True, False or None"),
        ({"denoise": 0}, TypeError, "denoise must be True, False or None"),
        ({"point_weight": -1}, ValueError, "point_weight must be a finite number >= 0"),
        ({"point_weight": float("nan")}, ValueError, "point_weight must be a finite number >= 0"),
        ({"point_weight": "high"}, TypeError, "point_weight must be a number"),
        ({"depth": 1}, ValueError, "depth must be >= 2"),
        ({"depth": 15}, ValueError, "depth must be <= 14"),
        ({"depth": 7.5}, TypeError, "depth must be an integer"),
        ({"trim": -1}, ValueError, "trim must be a finite number >= 0"),
        ({"trim": "high"}, TypeError, "trim must be a number"),
        ({"samples_per_node": 0.5}, ValueError, "samples_per_node must be >= 1"),
        ({"threads": 0}, ValueError, "threads must be >= 1"),
        ({"orient_options": {"k": 10}}, ValueError, "orient_options is only used when normals is None"),
    ],
)
def test_bad_options(sphere, kwargs, error, message):
    points, normals = sphere
    with pytest.raises(error, match=message):
        dipole_rs.reconstruct(points, normals, **kwargs)


def test_bad_inputs(sphere):
    points, normals = sphere
    with pytest.raises(ValueError, match=r"normals has 10 rows but points has 3000"):
        dipole_rs.reconstruct(points, normals[:10])
    zero = normals.copy()
    zero[[5, 9]] = 0
    with pytest.raises(ValueError, match="2 row.*zero length; the first is index 5"):
        dipole_rs.reconstruct(points, zero)
    bad = points.copy()
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="the first is index 3"):
        dipole_rs.reconstruct(bad, normals)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        dipole_rs.reconstruct(points[:, :2], normals)
    with pytest.raises(TypeError, match="complex"):
        dipole_rs.reconstruct(points.astype(complex), normals)
    with pytest.raises(DipoleRsError, match="at least 3 points"):
        dipole_rs.reconstruct(points[:2], normals[:2])
    with pytest.raises(DipoleRsError, match="coincide"):
        dipole_rs.reconstruct(np.ones((10, 3)), normals[:10])
    with pytest.raises(TypeError, match="orient_options must be a dict"):
        dipole_rs.reconstruct(points, orient_options=[("k", 10)])


@pytest.fixture
def no_pymeshlab(monkeypatch):
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "pymeshlab" or name.startswith("pymeshlab."):
            raise ImportError("No module named 'pymeshlab'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)


def test_missing_pymeshlab_names_the_extra(sphere, no_pymeshlab, monkeypatch):
    points, _ = sphere
    monkeypatch.setattr(dipole_rs.pipeline, "orient", lambda *a, **k: pytest.fail("oriented before the check"))
    with pytest.raises(ImportError, match=r'pip install "dipole-rs\[mesh\]"'):
        dipole_rs.reconstruct(points)


def _write_cloud(path, points):
    from dipole_rs.io import write_point_cloud

    write_point_cloud(path, points, None)
    return path


def test_cli_mesh(tmp_path, sphere, capsys):
    points, _ = sphere
    source = _write_cloud(tmp_path / "sphere.ply", points)
    out = tmp_path / "sphere.mesh.ply"
    assert main([str(source), "--no-network", "--mesh", str(out), "--mesh-depth", "6", "-q"]) == 0
    mesh = trimesh.load(out, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).max() < 0.03
    assert (tmp_path / "sphere.oriented.ply").exists()
    assert sorted(os.listdir(tmp_path)) == ["sphere.mesh.ply", "sphere.oriented.ply", "sphere.ply"]


@pytest.mark.parametrize(("extra", "refit"), [([], True), (["--normals", "keep"], False)])
def test_cli_mesh_refits_estimated_normals_only(tmp_path, monkeypatch, extra, refit):
    points, normals = _noisy_sphere(0.03)
    from dipole_rs.io import write_point_cloud

    source = tmp_path / "noisy.ply"
    write_point_cloud(source, points, normals)
    real, calls = dipole_rs.reconstruct, []

    def spy(*args, **kwargs):
        mesh = real(*args, **kwargs)
        calls.append((kwargs.get("refit_normals"), mesh.metadata["refit_k"]))
        return mesh

    monkeypatch.setattr(dipole_rs, "reconstruct", spy)
    out = tmp_path / "noisy.mesh.ply"
    assert main([str(source), "--no-network", "--mesh", str(out), "--mesh-depth", "6", "-q", *extra]) == 0
    assert len(calls) == 1 and calls[0][0] is refit
    assert (calls[0][1] is not None) is refit  # a noisy cloud: refitted unless the file's normals are kept
    assert trimesh.load(out, process=False).volume > 0


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--mesh", "{tmp}/out.txt"], "--mesh .*out.txt: the name must end in .ply, .obj, .off, .stl"),
        (["--mesh", "{tmp}/missing/out.ply"], "--mesh directory does not exist"),
        (["--mesh", "{tmp}/sphere.ply"], "is the input or the output file"),
        (["--mesh-depth", "6"], "--mesh-depth needs --mesh"),
        (["--mesh", "{tmp}/out.ply", "--mesh-depth", "20"], "--mesh-depth must be in 2-14, got 20"),
        (["--mesh-trim", "1"], "--mesh-trim needs --mesh"),
        (["--mesh", "{tmp}/out.ply", "--mesh-trim", "-1"], "--mesh-trim must be a number of levels >= 0, got -1"),
        (["--mesh", "{tmp}/out.ply", "--mesh-trim", "nan"], "--mesh-trim must be .* got nan"),
    ],
)
def test_cli_mesh_errors(tmp_path, sphere, capsys, extra, message):
    source = _write_cloud(tmp_path / "sphere.ply", sphere[0][:500])
    args = [str(source), "--no-network", "-q"] + [a.format(tmp=tmp_path) for a in extra]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(message, err), err
    assert sorted(os.listdir(tmp_path)) == ["sphere.ply"]  # nothing written


def test_cli_mesh_trim_and_a_surface_it_removes_whole(tmp_path, capsys):
    rng = np.random.default_rng(0)
    source = _write_cloud(tmp_path / "few.ply", rng.random((12, 3)))
    out = tmp_path / "few.mesh.ply"
    # Twelve points: the default trim leaves no surface, in the CLI's terms.
    assert main([str(source), "--no-network", "--mesh", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "removed the whole surface; lower --mesh-trim or pass --mesh-trim 0" in err
    assert "(the oriented cloud was written)" in err and not out.exists()
    assert (tmp_path / "few.oriented.ply").exists()
    report = tmp_path / "report.json"
    assert main([str(source), "--no-network", "--mesh", str(out), "--mesh-trim", "0", "--overwrite",
                 "--json", str(report), "-q"]) == 0
    import json

    mesh = json.loads(report.read_text())["mesh"]
    assert mesh["poisson_trim"] == 0.0 and mesh["poisson_pieces"] == 1 and mesh["faces"] > 0 and out.exists()


def test_cli_mesh_without_pymeshlab_fails_before_work(tmp_path, sphere, capsys, no_pymeshlab):
    source = _write_cloud(tmp_path / "sphere.ply", sphere[0][:500])
    assert main([str(source), "--no-network", "--mesh", str(tmp_path / "out.ply"), "-q"]) == 2
    err = capsys.readouterr().err
    assert 'pip install "dipole-rs[mesh]"' in err and err.count("\n") == 1
    assert sorted(os.listdir(tmp_path)) == ["sphere.ply"]  # not even the oriented cloud


def test_cli_mesh_write_failure_leaves_no_file(tmp_path, sphere, capsys, monkeypatch):
    source = _write_cloud(tmp_path / "sphere.ply", sphere[0][:800])

    def failing_export(self, file_obj=None, file_type=None, **kwargs):
        file_obj.write(b"ply\nformat binary_little_endian 1.0\n")  # a partial file ...
        raise OSError(28, "No space left on device")  # ... then the disk fills up

    monkeypatch.setattr(trimesh.Trimesh, "export", failing_export)
    out = tmp_path / "out.ply"
    assert main([str(source), "--no-network", "--mesh", str(out), "--mesh-depth", "5", "-q"]) == 2
    assert "No space left on device" in capsys.readouterr().err
    assert not out.exists()
    assert not [name for name in os.listdir(tmp_path) if name.endswith(".tmp")]


# ------------------------------------------------------------------------------------------
# Pieces far apart, each in an octree of its own


def test_separate_pieces_cuts_only_across_wide_empty_slabs():
    ball = np.random.default_rng(3).normal(size=(400, 3))
    pieces = reconstruct_module.separate_pieces
    assert [len(r) for r in pieces(np.vstack([ball, ball + [30.0, 0, 0], ball + [0, 0, 90.0]]))] == [400, 400, 400]
    assert len(pieces(np.vstack([ball, ball + [4.0, 0, 0]]))) == 1  # nearer than they are wide
    # Fewer than 20 points stay with it, however far (`far_apart` leaves such points out of the
    # surface where they are few enough); a small object of more is a piece of its own.
    assert len(pieces(np.vstack([ball, ball[:15] + [30.0, 0, 0]]))) == 1
    assert [len(r) for r in pieces(np.vstack([ball, ball[:40] * 0.1 + [30.0, 0, 0]]))] == [400, 40]
    sphere_points, _ = fibonacci_sphere(5000)
    assert len(pieces(sphere_points)) == 1
    # A flat sheet with a tenfold density change is one surface.
    rng = np.random.default_rng(4)
    sheet = np.c_[rng.random((6000, 2)) * [1.0, 1.0], np.zeros(6000)]
    sheet = sheet[(sheet[:, 0] < 0.5) | (rng.random(6000) < 0.1)]
    assert len(pieces(sheet)) == 1
    rows = pieces(np.vstack([ball, ball + [0, 50.0, 0]]))
    assert all(np.array_equal(r, np.sort(r)) for r in rows) and sorted(np.concatenate(rows)) == list(range(800))


def test_objects_far_apart_are_each_meshed_as_alone():
    points, normals = fibonacci_sphere(3000)
    alone = dipole_rs.reconstruct(points, normals)
    for distance in (30.0, 1e6):
        both = dipole_rs.reconstruct(np.vstack([points, points + [distance, 0, 0]]), np.vstack([normals, normals]))
        assert both.metadata["poisson_pieces"] == 2 and both.metadata["poisson_pieces_without_surface"] == []
        assert both.metadata["poisson_piece_depths"] == [alone.metadata["poisson_depth"]] * 2
        assert len(both.vertices) == 2 * len(alone.vertices)
        near = both.vertices[:, 0] < distance / 2
        for part, centre in ((near, 0.0), (~near, distance)):
            radius = np.linalg.norm(both.vertices[part] - [centre, 0, 0], axis=1)
            assert np.abs(radius - 1).max() < 0.03
        assert both.volume == pytest.approx(2 * alone.volume, rel=1e-3)
    assert alone.metadata["poisson_pieces"] == 1
    samples, _, info = reconstruct_module.poisson_inputs(np.vstack([points, points + [30.0, 0, 0]]),
                                                         np.vstack([normals, normals]))
    assert [r.tolist() for r in info["pieces"]] == [list(range(3000)), list(range(3000, 6000))]


def test_a_piece_without_a_surface_is_left_out_and_said(monkeypatch):
    points, normals = fibonacci_sphere(2000)
    cloud = np.vstack([points, points[:300] * 0.5 + [40.0, 0, 0]])
    inner = reconstruct_module._poisson

    def no_surface_for_the_small_piece(pymeshlab, samples, *args):
        if len(samples) == 300:
            raise DipoleRsError("screened Poisson produced no surface from 300 points (depth 6)")
        return inner(pymeshlab, samples, *args)

    monkeypatch.setattr(reconstruct_module, "_poisson", no_surface_for_the_small_piece)
    mesh = dipole_rs.reconstruct(cloud, np.vstack([normals, normals[:300]]))
    assert mesh.metadata["poisson_pieces"] == 2
    assert mesh.metadata["poisson_pieces_without_surface"] == [
        "300 points: screened Poisson produced no surface from 300 points (depth 6)"]
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).max() < 0.03  # the sphere alone
    monkeypatch.setattr(reconstruct_module, "_poisson", inner)
    # A piece at one position (its rows differ by their normals only) has no surface either.
    one_place = dipole_rs.reconstruct(np.vstack([points, np.full((300, 3), 40.0)]), np.vstack([normals, normals[:300]]))
    assert one_place.metadata["poisson_pieces_without_surface"] == ["300 points: all its points coincide"]
    monkeypatch.setattr(reconstruct_module, "_poisson", lambda *a: (_ for _ in ()).throw(DipoleRsError("none")))
    with pytest.raises(DipoleRsError, match="no surface from any of the 2 pieces"):
        dipole_rs.reconstruct(cloud, np.vstack([normals, normals[:300]]))

"""Stacked sheets (`dipole_rs.stacks`): adjacent parallel faces get opposite normals."""

import numpy as np
import pytest

import dipole_rs
import dipole_rs.stacks
from dipole_rs import _core
from dipole_rs.stacks import stack_consistency


def _slabs(spacing_ratio=1.5, n_side=30, seed=0):
    """Two unit slabs a gap apart (four jittered sheets `spacing_ratio` spacings apart) with
    their true outward normals (z only; the side faces are left out)."""
    rng = np.random.default_rng(seed)
    h = 1.0 / n_side
    g = (np.arange(n_side) + 0.5) * h
    x, y = [a.ravel() for a in np.meshgrid(g, g)]
    sheets = [(0.0, -1.0), (1.0, 1.0), (2.0, -1.0), (3.0, 1.0)]
    pts, nrm = [], []
    for level, sign in sheets:
        jitter = rng.uniform(-0.3 * h, 0.3 * h, (len(x), 2))
        pts.append(np.column_stack([x + jitter[:, 0], y + jitter[:, 1], np.full_like(x, level * spacing_ratio * h)]))
        nrm.append(np.tile([0.0, 0.0, sign], (len(x), 1)))
    return np.vstack(pts), np.vstack(nrm)


def test_a_wrong_sheet_in_a_stack_is_flipped():
    points, truth = _slabs()
    given = truth.copy()
    sheet = len(points) // 4
    given[2 * sheet:3 * sheet] *= -1  # the upper slab's bottom face has its neighbour's sign
    fixed, flips = stack_consistency(points, given)
    assert np.all(np.einsum("ij,ij->i", fixed, truth) > 0)
    assert np.array_equal(flips, np.arange(len(points)) // sheet == 2)


def test_a_wrong_patch_inside_a_sheet_is_flipped_and_a_right_stack_is_kept():
    points, truth = _slabs(seed=1)
    fixed, flips = stack_consistency(points, truth)
    assert not flips.any() and np.allclose(fixed, truth)
    given = truth.copy()
    patch = (np.abs(points[:, 0] - 0.5) < 0.2) & (np.abs(points[:, 1] - 0.5) < 0.2) & (points[:, 2] < 0.01)
    given[patch] *= -1
    fixed, flips = stack_consistency(points, given)
    assert np.array_equal(flips, patch)
    assert np.all(np.einsum("ij,ij->i", fixed, truth) > 0)


def test_a_closed_surface_without_stacks_is_unchanged():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(3000, 3))
    sphere = v / np.linalg.norm(v, axis=1, keepdims=True)
    fixed, flips = stack_consistency(sphere, sphere)
    assert not flips.any() and np.allclose(fixed, sphere)


def test_orient_runs_the_stage_and_reports_its_flips():
    points, _ = _slabs(n_side=25)
    result = dipole_rs.orient_detailed(points, network=False)
    assert "stacks" in result.timings and result.stats["stack_flips"] >= 0


def test_results_are_deterministic():
    points, truth = _slabs(seed=3)
    given = truth * np.where(np.random.default_rng(4).random(len(points)) < 0.1, -1, 1)[:, None]
    a = stack_consistency(points, given)
    b = stack_consistency(points, given)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(k=2), ValueError, "k"),
        (dict(k=3.0), TypeError, "k"),
        (dict(parallel=1.5), ValueError, "parallel"),
        (dict(same_sheet=0.7), ValueError, "same_sheet < gap < reach"),
        (dict(broken_share=0.4), ValueError, "broken_share"),
        (dict(per_round=0), ValueError, "per_round"),
    ],
)
def test_bad_options_are_named(kwargs, error, match):
    points, truth = _slabs(n_side=10)
    with pytest.raises(error, match=match):
        stack_consistency(points, truth, **kwargs)


def test_bad_arrays_are_named():
    points, truth = _slabs(n_side=10)
    with pytest.raises(ValueError, match="normals has"):
        stack_consistency(points, truth[:-1])
    zero = truth.copy()
    zero[5] = 0
    with pytest.raises(ValueError, match="1 row.*zero length; the first is index 5"):
        stack_consistency(points, zero)
    bad = points.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError):
        stack_consistency(bad, truth)


@pytest.mark.parametrize("noise", [0.01, 0.03])
def test_a_noisy_sphere_with_true_normals_is_left_alone(noise):
    # 1% noise: the pass runs with a sheet band widened to the noise and finds nothing to
    # mend; 3%: the noise spans any gap it could read and the pass is skipped.
    rng = np.random.default_rng(5)
    v = rng.normal(size=(6000, 3))
    sphere = v / np.linalg.norm(v, axis=1, keepdims=True)
    noisy = sphere * (1 + rng.normal(scale=noise, size=(6000, 1)))
    fixed, flips = stack_consistency(noisy, sphere)
    assert not flips.any()


def test_sheet_normals_follow_each_sheet_where_jets_mix_them():
    points, truth = _slabs(spacing_ratio=1.0, n_side=30, seed=6)
    normals, share = dipole_rs.stacks.sheet_normals(points)
    right = np.abs(np.einsum("ij,ij->i", normals, truth)) > np.cos(np.radians(25))
    jets = np.abs(np.einsum("ij,ij->i", dipole_rs.estimate_normals(points, k=30), truth)) > np.cos(np.radians(25))
    assert right.mean() > 0.95 > jets.mean()
    assert normals.shape == points.shape and share.shape == (len(points),)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0) and np.all((share >= 0) & (share <= 1))


def test_orient_uses_sheet_normals_on_a_clean_tight_stack_only():
    points, truth = _slabs(spacing_ratio=1.5, n_side=30, seed=7)
    result = dipole_rs.orient_detailed(points, network=False)
    assert result.stats["sheet_normals"] and "sheet normals" in result.timings
    rng = np.random.default_rng(8)
    v = rng.normal(size=(4000, 3))
    sphere = v / np.linalg.norm(v, axis=1, keepdims=True)
    assert not dipole_rs.orient_detailed(sphere, network=False).stats["sheet_normals"]
    off = dipole_rs.orient_detailed(points, network=False, thin_walls=False)
    assert not off.stats["sheet_normals"] and "sheet normals" not in off.timings


@pytest.mark.parametrize("kwargs, error, match", [(dict(k=5), ValueError, "k"), (dict(band=0.0), ValueError, "band"),
                                                  (dict(k=9.5), TypeError, "k"), (dict(passes=-1), ValueError, "passes"),
                                                  (dict(passes=1.5), TypeError, "passes"),
                                                  (dict(refit="no"), TypeError, "refit")])
def test_sheet_normals_names_bad_options(kwargs, error, match):
    points, _ = _slabs(n_side=10)
    with pytest.raises(error, match=match):
        dipole_rs.stacks.sheet_normals(points, **kwargs)
    with pytest.raises(ValueError, match="needs more than"):
        dipole_rs.stacks.sheet_normals(points[:20])


def test_sheet_normals_score_a_reference():
    points, truth = _slabs(spacing_ratio=1.5, n_side=30, seed=9)
    _, share, truth_share = dipole_rs.stacks.sheet_normals(points, reference=truth)
    _, _, jet_share = dipole_rs.stacks.sheet_normals(points, reference=dipole_rs.estimate_normals(points, k=40))
    assert truth_share.mean() >= 0.9 * share.mean() > jet_share.mean()
    # The shares alone (no PCA refit of the planes) are the same.
    planes, unrefitted, truth_again = dipole_rs.stacks.sheet_normals(points, reference=truth, passes=0, refit=False)
    first, refitted, _ = dipole_rs.stacks.sheet_normals(points, reference=truth, passes=0)
    assert np.array_equal(unrefitted, refitted) and np.array_equal(truth_again, truth_share)
    assert not np.array_equal(planes, first) and np.allclose(np.linalg.norm(planes, axis=1), 1.0)
    with pytest.raises(ValueError, match="reference has"):
        dipole_rs.stacks.sheet_normals(points, reference=truth[:-1])


def test_given_neighbours_give_the_same_result_and_bad_ones_are_named():
    points, truth = _slabs(seed=10)
    given = truth.copy()
    given[: len(points) // 4] *= -1
    knn = _core.knn(points, 31)
    a = stack_consistency(points, given)
    b = stack_consistency(points, given, neighbours=knn)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert np.array_equal(dipole_rs.stacks.sheet_normals(points)[0],
                          dipole_rs.stacks.sheet_normals(points, neighbours=knn)[0])
    with pytest.raises(ValueError, match="neighbours must be an integer array of shape"):
        stack_consistency(points, given, neighbours=knn[:, :5])
    with pytest.raises(ValueError, match="indices outside"):
        stack_consistency(points, given, neighbours=knn + len(points))


def _stack(sheets=8, per_sheet=900, seed=11):
    """`sheets` unit squares one spacing apart, uniformly random points (alternating true
    normals, -z first: plates and gaps one spacing thick)."""
    rng = np.random.default_rng(seed)
    h = 1.0 / np.sqrt(per_sheet)
    pts, nrm = [], []
    for s in range(sheets):
        xy = rng.uniform(0, 1, (per_sheet, 2))
        pts.append(np.column_stack([xy, np.full(per_sheet, s * h)]))
        nrm.append(np.tile([0.0, 0.0, -1.0 if s % 2 == 0 else 1.0], (per_sheet, 1)))
    return np.vstack(pts), np.vstack(nrm)


def test_consistency_passes_keep_sheet_normals_on_their_sheet():
    points, truth = _stack(sheets=4, seed=12)
    right = {}
    for passes in (0, 2):
        normals, _ = dipole_rs.stacks.sheet_normals(points, passes=passes)
        right[passes] = np.mean(np.abs(np.einsum("ij,ij->i", normals, truth)) > np.cos(np.radians(30)))
    assert right[2] > right[0] and right[2] > 0.93


def test_a_run_of_sheets_the_wrong_way_round_is_mended():
    # Sheets 5-7 of 8 have the alternation the wrong way round: at the run's end each face has
    # half its across relations broken, so no single flip mends it; the tree of ties does.
    points, truth = _stack(seed=13)
    given = truth.copy()
    given[5 * 900:] *= -1
    fixed, flips = stack_consistency(points, given)
    assert np.mean(np.einsum("ij,ij->i", fixed, truth) > 0) > 0.99
    assert flips[5 * 900:].mean() > 0.99 and flips[:5 * 900].mean() < 0.01


def test_a_tree_the_wrong_way_round_is_turned_by_the_winding_number():
    rng = np.random.default_rng(14)
    v = rng.normal(size=(4000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    points = np.vstack([v, v * 0.8 + [3.0, 0.0, 0.0]])  # two spheres apart
    truth = np.vstack([v, v])
    given = truth.copy()
    given[4000:] *= -1
    trees = np.repeat([0, 1], 4000)
    knn = dipole_rs.stacks._neighbours(points, 30, None)
    spacing = dipole_rs.stacks._spacing(points, knn[:, 1:])
    fixed, winding = dipole_rs.stacks._outward_trees(points, given, trees, knn, spacing)
    assert np.allclose(fixed, truth)
    assert abs(float(np.median(winding)) - 0.5) < 0.05  # the field of the turned normals
    kept, _ = dipole_rs.stacks._outward_trees(points, truth, trees, knn, spacing)
    assert np.allclose(kept, truth)


def _noisy_stack(sheets=6, per_sheet=1500, gap=1.5, noise=0.15, seed=15):
    """`sheets` unit squares `gap` spacings apart with Gaussian noise of `noise` spacings."""
    rng = np.random.default_rng(seed)
    h = 1.0 / np.sqrt(per_sheet)
    pts, nrm = [], []
    for s in range(sheets):
        z = s * gap * h + rng.normal(scale=noise * h, size=per_sheet)
        pts.append(np.column_stack([rng.uniform(0, 1, (per_sheet, 2)), z]))
        nrm.append(np.tile([0.0, 0.0, -1.0 if s % 2 == 0 else 1.0], (per_sheet, 1)))
    return np.vstack(pts), np.vstack(nrm)


def test_orient_finds_a_noisy_stack_and_gives_it_the_clean_pass(monkeypatch):
    points, truth = _noisy_stack()
    result = dipole_rs.orient_detailed(points, network=False)
    assert result.stats["noisy_stack"] and result.stats["sheet_normals"]
    outward = np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0)
    assert outward > 0.98
    import dipole_rs.pipeline as pipeline

    monkeypatch.setattr(pipeline, "NOISY_STACK_PROBE", 2.0)  # never looked for: the jets' directions
    jets = dipole_rs.orient_detailed(points, network=False)
    assert not jets.stats["noisy_stack"]
    assert np.mean(np.einsum("ij,ij->i", jets.normals, truth) > 0) < outward - 0.1
    rng = np.random.default_rng(16)
    v = rng.normal(size=(6000, 3))
    sphere = v / np.linalg.norm(v, axis=1, keepdims=True) * (1 + rng.normal(scale=0.006, size=(6000, 1)))
    assert not dipole_rs.orient_detailed(sphere, network=False).stats["noisy_stack"]


def test_across_share_tells_a_stack_from_a_surface_and_names_bad_input():
    points, truth = _stack(sheets=4, seed=17)
    assert dipole_rs.stacks.across_share(points, truth) > 0.9
    assert dipole_rs.stacks.across_share(points[:900], truth[:900]) < 0.05  # one sheet alone
    with pytest.raises(ValueError, match="needs more than"):
        dipole_rs.stacks.across_share(points[:20], truth[:20])
    with pytest.raises(ValueError):
        dipole_rs.stacks.across_share(points, truth[:-1])


def test_clean_forces_the_tree_signs_on_or_off():
    points, truth = _stack(seed=13)
    given = truth.copy()
    given[5 * 900:] *= -1
    kept, _ = stack_consistency(points, given, clean=False)  # the rounds alone leave the run
    assert np.mean(np.einsum("ij,ij->i", kept, truth) > 0) < 0.9
    fixed, _ = stack_consistency(points, given, clean=True)
    assert np.mean(np.einsum("ij,ij->i", fixed, truth) > 0) > 0.99
    with pytest.raises(TypeError, match="clean must be"):
        stack_consistency(points, given, clean="yes")


def test_smoothing_straightens_noisy_sheet_normals_and_names_bad_values():
    points, truth = _noisy_stack(sheets=4, per_sheet=2000, gap=1.0, noise=0.2, seed=21)

    def angles(normals):
        return np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", normals, truth)), 0, 1)))

    plain, _ = dipole_rs.stacks.sheet_normals(points, k=60, band=0.25)
    smooth, _ = dipole_rs.stacks.sheet_normals(points, k=60, band=0.25, smoothing=2)
    assert np.allclose(np.linalg.norm(smooth, axis=1), 1.0)
    assert np.median(angles(smooth)) < 0.8 * np.median(angles(plain))
    assert np.mean(angles(smooth) > 30) < np.mean(angles(plain) > 30)
    with pytest.raises(ValueError, match="smoothing"):
        dipole_rs.stacks.sheet_normals(points, smoothing=-1)
    with pytest.raises(TypeError, match="smoothing"):
        dipole_rs.stacks.sheet_normals(points, smoothing=1.5)


def test_evidence_sets_the_sign_of_the_trees_it_is_sure_about():
    # Three trees the wrong way round, right, and unsure: evidence (for the given signs) sums
    # to -9, +6 and 1 over them. The first is flipped, the first two are left out of the
    # winding-number turn, the third is left to it.
    unit = np.tile([0.0, 0.0, 1.0], (30, 1))
    trees = np.repeat([0, 1, 2], 10)
    evidence = np.concatenate([np.full(10, -0.9), np.full(10, 0.6), np.full(10, 0.1)])
    out, undecided = dipole_rs.stacks._trees_by_evidence(unit.copy(), unit, trees, evidence)
    assert np.all(out[:10, 2] == -1) and np.all(out[10:, 2] == 1)
    assert undecided.tolist() == [False, False, True]
    # Evidence is for the given signs: after the relations flipped a tree, it counts negated.
    flipped = unit.copy()
    flipped[:10] *= -1
    out, _ = dipole_rs.stacks._trees_by_evidence(flipped, unit, trees, evidence)
    assert np.all(out[:10, 2] == -1)


def test_stack_consistency_takes_evidence_and_names_bad_values():
    points, truth = _stack(seed=22)
    given = -truth
    given[3 * 900:4 * 900] *= -1
    evidence = np.zeros(len(points))
    evidence[:900] = evidence[-900:] = -0.9  # the outer faces say the given signs are wrong
    fixed, _ = stack_consistency(points, given, clean=True, evidence=evidence)
    assert np.mean(np.einsum("ij,ij->i", fixed, truth) > 0) > 0.99
    with pytest.raises(ValueError, match="evidence must lie in"):
        stack_consistency(points, given, evidence=evidence * 2)
    with pytest.raises(ValueError, match="evidence"):
        stack_consistency(points, given, evidence=evidence[:-1])


def test_orient_looks_for_noisy_stacks_at_a_small_k(monkeypatch):
    # Sheets two spacings apart at 0.2 spacings of noise: auto_k stays at 20, where the tight
    # test does not run; the jets' noise sends the cloud to the probe.
    points, truth = _noisy_stack(sheets=6, gap=2.0, noise=0.2)
    result = dipole_rs.orient_detailed(points, network=False)
    assert result.k == 20 and result.stats["noisy_stack"]
    outward = np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0)
    assert outward > 0.99
    import dipole_rs.pipeline as pipeline

    monkeypatch.setattr(pipeline, "NOISY_STACK_PROBE", 2.0)
    jets = dipole_rs.orient_detailed(points, network=False)
    assert not jets.stats["noisy_stack"]
    assert np.mean(np.einsum("ij,ij->i", jets.normals, truth) > 0) < outward - 0.02


def test_wide_sheet_normals_follow_a_flat_stack_deeper_than_a_neighbourhood():
    # Four noisy sheets one spacing apart: 60 neighbours are as deep as they are wide, 200 are not.
    points, truth = _noisy_stack(sheets=4, per_sheet=2500, gap=1.0, noise=0.2)

    def off(normals):
        return np.mean(np.abs(np.einsum("ij,ij->i", normals, truth)) < np.cos(np.radians(30)))

    wide = dipole_rs.stacks.wide_sheet_normals(points)
    sheet, _ = dipole_rs.stacks.sheet_normals(points, k=60, band=0.25, smoothing=2)
    assert off(wide) < 0.02 and off(sheet) > 0.1
    knn = _core.knn(points, 41)
    assert np.array_equal(dipole_rs.stacks.wide_sheet_normals(points, neighbours=knn), wide)
    # A plane per point (every=1) follows the stack as well as one every few points.
    assert off(dipole_rs.stacks.wide_sheet_normals(points, every=1)) < 0.02
    with pytest.raises(ValueError, match="every"):
        dipole_rs.stacks.wide_sheet_normals(points, every=0)
    with pytest.raises(ValueError, match="needs more than"):
        dipole_rs.stacks.wide_sheet_normals(points[:150])
    with pytest.raises(ValueError, match="neighbours"):
        dipole_rs.stacks.wide_sheet_normals(points, neighbours=knn[:, :10])


def test_the_network_is_not_run_on_own_sheet_normals(network_calls):
    # The ensemble learned jet normals of single surfaces: where sheet normals replace the
    # jets it is not run, and the result is the network-free one; elsewhere it runs.
    calls = network_calls
    points, _ = _noisy_stack()
    stacked = dipole_rs.orient_detailed(points)
    assert stacked.stats["sheet_normals"] and not stacked.stats["network"] and not calls
    assert "network" not in stacked.timings
    assert np.array_equal(stacked.normals, dipole_rs.orient_detailed(points, network=False).normals)
    rng = np.random.default_rng(16)
    v = rng.normal(size=(6000, 3))
    sphere = v / np.linalg.norm(v, axis=1, keepdims=True) * (1 + 0.3 * np.abs(v[:, :1]))
    single = dipole_rs.orient_detailed(sphere)
    assert not single.stats["sheet_normals"] and single.stats["network"] and calls
    assert not dipole_rs.orient_detailed(sphere, network=False).stats["network"]


def test_wide_normals_are_the_pca_normals_of_the_wide_neighbourhood():
    # The radius search (guided by a narrower table) finds each point's 200 nearest, as the
    # kd-tree's kNN search does: the same PCA normals (estimate_normals returns float32).
    points, _ = _noisy_stack(sheets=4, per_sheet=600, gap=1.0, noise=0.2)
    expected = dipole_rs.estimate_normals(points, k=200, method="pca").astype(np.float64)
    for columns in (11, 41, 81):
        wide = _core.wide_normals(points, _core.knn(points, columns), k=200)
        assert wide.shape == points.shape and wide.dtype == np.float64
        assert np.allclose(np.abs(np.einsum("ij,ij->i", wide, expected)), 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="guide"):
        _core.wide_normals(points, _core.knn(points, 41)[:-1], k=200)
    with pytest.raises(ValueError, match="guide"):
        _core.wide_normals(points, np.full((len(points), 3), len(points), dtype=np.int64), k=200)


def test_a_prepared_cloud_takes_other_normals_without_a_new_search():
    # The noisy-stack path re-prepares the cloud with its sheet normals: `with_normals` keeps
    # the graph and areas and redoes what depends on the normals, as `prepare` with them would.
    points, _ = _noisy_stack(sheets=3, per_sheet=700, gap=2.0, noise=0.1)
    sheet, _ = dipole_rs.stacks.sheet_normals(points, k=30)
    cloud = _core.prepare(points, None, k=0, method="jet", grid=0, min_patch_size=30, patch_size=60)
    direct = _core.prepare(points, sheet, k=cloud.k, method="jet", grid=0, min_patch_size=30, patch_size=60)
    again = cloud.with_normals(sheet, grid=0, min_patch_size=30, patch_size=60)
    for name in ("points", "normals", "labels", "planar", "areas", "knn"):
        assert np.array_equal(getattr(again, name), getattr(direct, name)), name
    assert again.spacing == direct.spacing and again.k == direct.k
    assert not np.array_equal(again.labels, cloud.labels) or not np.array_equal(again.normals, cloud.normals)
    with pytest.raises(ValueError, match="rows"):
        cloud.with_normals(sheet[:-1])
    with pytest.raises(ValueError, match="min_patch_size"):
        cloud.with_normals(sheet, min_patch_size=0)
    with pytest.raises(ValueError):
        cloud.with_normals(np.zeros_like(sheet))


def test_prepare_searches_the_wider_rows_the_thin_wall_stages_need(monkeypatch):
    # One search serves the graph (its first k columns) and the wall rule's 40 neighbours.
    points, _ = _noisy_stack(sheets=3, per_sheet=700, gap=2.0, noise=0.1)
    plain = _core.prepare(points, None, k=20, min_patch_size=30, patch_size=60)
    wide = _core.prepare(points, None, k=20, min_patch_size=30, patch_size=60, search_k=40)
    rows = wide.take_searched()
    assert plain.take_searched() is None and rows.shape == (len(points), 40) and rows.dtype == np.uint32
    assert wide.take_searched() is None  # handed over once
    assert np.array_equal(wide.knn, plain.knn) and np.array_equal(rows[:, :20], wide.knn)
    assert np.array_equal(wide.normals, plain.normals) and np.array_equal(wide.labels, plain.labels)
    assert np.array_equal(np.sort(rows, axis=1), np.sort(_core.knn(wide.points, 40), axis=1))
    assert _core.prepare(points, None, k=20, min_patch_size=30, patch_size=60, search_k=12).take_searched() is None
    # The thin-wall stages then make no search of their own where the graph is narrower.
    calls = []
    real = _core.knn
    monkeypatch.setattr(_core, "knn", lambda *a: calls.append(a[1]) or real(*a))
    dipole_rs.orient(points, network=False, k=20)
    assert 40 not in calls


def test_orient_gets_a_noisy_stack_one_spacing_apart(monkeypatch):
    # The slabs of bench/accuracy.py's walls-noisy set: the pass needs the wide normals and the
    # capped noise (measured, the next sheets' points make it 0.3-0.36: bands that lose the
    # faces across).
    import dipole_rs.pipeline as pipeline

    points, truth = _noisy_stack(sheets=4, per_sheet=2500, gap=1.0, noise=0.2)

    def outward():
        result = dipole_rs.orient_detailed(points, network=False)
        return np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0), result.stats

    right, stats = outward()
    assert right > 0.95 and stats["noisy_stack"] and stats["stack_flips"] > 0
    first = dipole_rs.orient(points, network=False)
    assert np.array_equal(first, dipole_rs.orient(points, network=False))  # deterministic
    monkeypatch.setattr(dipole_rs.stacks, "NOISY_STACK_NOISE", 10.0)  # the measured noise: the pass is skipped
    assert outward()[0] < right - 0.2
    monkeypatch.undo()
    monkeypatch.setattr(pipeline, "NOISY_STACK_SURE", 0.0)  # no wide normals
    assert outward()[0] < right - 0.05


def test_stack_consistency_takes_a_given_noise():
    points, truth = _stack(seed=13)
    given = truth.copy()
    given[5 * 900:] *= -1
    skipped, flips = stack_consistency(points, given, noise=0.5)  # over max_noise: skipped
    assert not flips.any() and np.array_equal(skipped, given)
    fixed, _ = stack_consistency(points, given, noise=0.01)
    assert np.mean(np.einsum("ij,ij->i", fixed, truth) > 0) > 0.99
    with pytest.raises(ValueError, match="noise"):
        stack_consistency(points, given, noise=-1.0)


def test_a_noisy_cloud_too_small_for_wide_normals_is_oriented():
    # 61-200 points of noise: the noisy-stack probe runs (more than 60 points), and the wide
    # normals (200 neighbours) must not be tried (found by tests/test_properties.py).
    points = np.random.default_rng(0).uniform(-0.5, 0.5, (82, 3))
    normals = dipole_rs.orient(points, network=False, k=5, patch_size=5, max_points=0)
    assert normals.shape == (82, 3) and np.all(np.isfinite(normals))


def test_own_sheet_smoothing_is_the_sum_over_each_points_own_sheet():
    # The Rust smoothing against its definition in numpy: each normal plus its sign-aligned
    # neighbours' within 0.6 4th-neighbour distances of its plane and |cos| >= 0.8, normalised.
    from dipole_rs import _core
    from dipole_rs.stacks import SMOOTHING_BAND, SMOOTHING_PARALLEL, _own_sheet_smoothing

    rng = np.random.default_rng(4)
    g = np.arange(0.0, 12.0)
    x, y = [a.ravel() for a in np.meshgrid(g, g)]
    points = np.vstack([np.c_[x, y, np.full_like(x, z)] for z in (0.0, 1.0)]) + rng.normal(0, 0.05, (288, 3))
    normals = np.c_[rng.normal(0, 0.3, (288, 2)), np.ones(288)] * rng.choice([-1.0, 1.0], (288, 1))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    knn = np.ascontiguousarray(_core.knn(points, 13), dtype=np.int64)
    expected = normals.copy()
    width = np.linalg.norm(points[knn[:, 4]] - points, axis=1) * SMOOTHING_BAND
    for _ in range(2):
        near = knn[:, 1:]
        height = np.abs(np.einsum("ijk,ik->ij", points[near] - points[:, None], expected))
        dots = np.einsum("ijk,ik->ij", expected[near], expected)
        same = (height < width[:, None]) & (np.abs(dots) >= SMOOTHING_PARALLEL)
        summed = expected + np.einsum("ij,ijk->ik", np.where(same, np.sign(dots), 0.0), expected[near])
        expected = summed / np.linalg.norm(summed, axis=1, keepdims=True)
    got = _own_sheet_smoothing(points, normals, knn, 2)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert np.mean(np.abs(got[:, 2])) > np.mean(np.abs(normals[:, 2]))  # smoother than the input


@pytest.mark.parametrize("seed", [3994052347, 3995052350])  # bench/accuracy.py's clean teapot, base seeds 2 and 3
def test_the_teapot_lid_keeps_its_sign(seed):
    """A regression test: on half the draws of the clean teapot the tree signs turned its lid
    (1400 of 10k points) inside out, 0.86 outward: the lid was tied to the body through a
    piece of 3 points, a tie now too weak for the tree it would join
    (`rust/stacks.rs` ``TREE_MIN_WEIGHT_PER_POINT``)."""
    from conftest import MESHES
    from dipole_rs.sampling import load_mesh, sample_cloud

    points, truth = sample_cloud(load_mesh(MESHES / "teapot.obj"), 10_000, seed=seed)
    result = dipole_rs.orient_detailed(points)
    assert np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0) >= 0.97
    assert result.stats["stack_flips"] < 200


def _two_slabs(n=10_000):
    """Two 1 x 1 slabs one point spacing thick, one spacing apart (boxes; the spacing is
    ``sqrt(area / n)``, found by a fixed point)."""
    import trimesh

    t = 0.02
    for _ in range(10):
        lower, upper = trimesh.creation.box(extents=[1, 1, t]), trimesh.creation.box(extents=[1, 1, t])
        lower.apply_translation([0, 0, t / 2])
        upper.apply_translation([0, 0, 2.5 * t])
        mesh = trimesh.util.concatenate([lower, upper])
        t = float(np.sqrt(mesh.area / n))
    return mesh


@pytest.mark.parametrize("seed", [24, 33])
def test_noisy_slabs_at_the_probe_s_low_end_are_a_stack(seed):
    """A regression test: on these draws the first planes give 0.073-0.075 of the points a face
    across, under the probe's former 0.08, so the noisy stack was never looked for; the cloud
    then read as a height field and every face was turned up (0.51 outward)."""
    from dipole_rs.sampling import sample_cloud

    points, truth = sample_cloud(_two_slabs(), 10_000, noise=0.003, seed=seed)
    result = dipole_rs.orient_detailed(points)
    assert result.stats["noisy_stack"]
    assert "implied_hint" not in result.stats
    assert np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0) >= 0.9


def test_a_noisy_single_surface_keeps_its_large_pieces():
    """A regression test (bench/accuracy.py's cow at 0.3% noise, draw 6): the noisy rounds
    flipped pieces of hundreds of points for the few broken relations at their rims (0.943
    outward); a flip now needs a gain of 0.1 a point (`rust/stacks.rs` ``MIN_GAIN_PER_POINT``)."""
    from conftest import MESHES
    from dipole_rs.sampling import load_mesh, sample_cloud

    points, truth = sample_cloud(load_mesh(MESHES / "cow.obj"), 10_000, noise=0.003, density_ratio=10.0, seed=1395175972)
    result = dipole_rs.orient_detailed(points)
    assert np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0) >= 0.97


@pytest.mark.parametrize("name, seed", [("cheburashka", 2180672854), ("decimated-knight", 3061308257)])
def test_a_sparse_single_surface_gets_no_stack_rounds(name, seed):
    """A regression test (bench/accuracy.py's 1k-point clouds, draws 7 and 2): on a single
    surface the faces across are few (under 0.1 of the points, at its thin parts), and the
    rounds and tree signs there turned hundreds of right signs (0.881 and 0.935 outward); they
    now need `stacks.MIN_ACROSS_SHARE` of the points with a face across."""
    from conftest import mesh_path
    from dipole_rs.sampling import load_mesh, sample_cloud

    points, truth = sample_cloud(load_mesh(mesh_path(name)), 1000, seed=seed)
    result = dipole_rs.orient_detailed(points)
    assert result.stats["stack_flips"] == 0
    assert np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0) >= 0.97


def test_min_across_gates_the_rounds_and_is_checked():
    slabs, truth = _slabs(seed=5)
    sheet = len(slabs) // 4
    # As many points again on a single sheet far above: half the points have no face across.
    rng = np.random.default_rng(6)
    alone = np.column_stack([rng.uniform(0, 2, (len(slabs), 2)), np.full(len(slabs), 5.0)])
    points = np.vstack([slabs, alone])
    truth = np.vstack([truth, np.tile([0.0, 0.0, 1.0], (len(alone), 1))])
    given = truth.copy()
    given[sheet:2 * sheet] *= -1
    share = dipole_rs.stacks.across_share(points, given)
    assert 0.4 < share < 0.6
    fixed, flips = stack_consistency(points, given, min_across=share)
    assert np.all(np.einsum("ij,ij->i", fixed, truth) > 0)
    fixed, flips, agreement, weight = stack_consistency(points, given, min_across=share + 0.01, return_agreement=True)
    assert not flips.any() and np.allclose(fixed, given)
    assert (agreement[:len(slabs)] < 1).any() and (weight[:len(slabs)] > 0).all()  # the relations are still read
    with pytest.raises(ValueError, match="min_across"):
        stack_consistency(points, given, min_across=1.5)
    with pytest.raises(ValueError, match="min_across"):
        stack_consistency(points, given, min_across=-0.1)

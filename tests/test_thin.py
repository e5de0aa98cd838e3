"""`dipole_rs.thin.side_evidence`: the side of the local medial surface on thin walls."""

import numpy as np
import pytest

import dipole_rs
from dipole_rs import _core, thin
from dipole_rs.sampling import sample_cloud


def _box(extents):
    import trimesh

    return trimesh.creation.box(extents=extents)


def _two_slabs(t):
    import trimesh

    a, b = _box([1.0, 1.0, t]), _box([1.0, 1.0, t])
    b.apply_translation([0.0, 0.0, 4 * t])  # a gap of 3t: each slab's neighbourhoods see only it
    return trimesh.util.concatenate([a, b])


def _cloud(mesh, n=6000, noise=0.0, seed=0):
    points, truth = sample_cloud(mesh, n, noise=noise, seed=seed)
    return points, truth


def _random_signs(truth, seed=1):
    """Unoriented normals: the truth with random signs (the rule must not depend on them)."""
    signs = np.where(np.random.default_rng(seed).random(len(truth)) < 0.5, -1.0, 1.0)
    return truth * signs[:, None]


def _score(evidence, normals, truth):
    """Coverage (share with evidence) and accuracy (share of those whose sign is right)."""
    said = evidence != 0
    right = np.sign(evidence) == np.sign(np.einsum("ij,ij->i", normals, truth))
    return said.mean(), right[said].mean() if said.any() else float("nan")


def _spacing(mesh, n):
    return float(np.sqrt(mesh.area / n))


@pytest.mark.parametrize("walls", [1.5, 2.0])
def test_side_is_right_on_a_thin_plate(walls):
    n = 6000
    t = walls * np.sqrt(2.0 / n)  # about `walls` spacings (the faces dominate the area)
    mesh = _box([1.0, 1.0, t])
    points, truth = _cloud(mesh, n)
    normals = _random_signs(truth)
    evidence = thin.side_evidence(points, normals)
    assert evidence.shape == (n,) and evidence.dtype == np.float64
    assert np.all(np.abs(evidence) <= 1.0)
    coverage, accuracy = _score(evidence, normals, truth)
    assert coverage > 0.7
    assert accuracy > 0.98
    # The sign follows the given normal: flipping every normal flips every evidence.
    np.testing.assert_allclose(thin.side_evidence(points, -normals), -evidence)


def test_side_is_right_on_two_slabs():
    n = 8000
    t = 1.5 * np.sqrt(4.0 / n)  # 1.5 spacings (four faces of about 1 x 1)
    mesh = _two_slabs(t)
    assert 0.95 < _spacing(mesh, n) / np.sqrt(4.0 / n) < 1.05
    points, truth = _cloud(mesh, n, seed=3)
    normals = _random_signs(truth, seed=4)
    coverage, accuracy = _score(thin.side_evidence(points, normals), normals, truth)
    assert coverage > 0.6
    assert accuracy > 0.98


def test_given_knn_gives_the_same_evidence():
    n = 4000
    mesh = _box([1.0, 1.0, 2.0 * np.sqrt(2.0 / n)])
    points, truth = _cloud(mesh, n)
    knn = _core.knn(points, 48)  # more columns than k: the first k are used
    np.testing.assert_array_equal(thin.side_evidence(points, truth, knn), thin.side_evidence(points, truth))


def test_noisy_thin_plate_is_mostly_right_where_it_speaks():
    n = 6000
    t = 2.0 * np.sqrt(2.0 / n)
    points, truth = _cloud(_box([1.0, 1.0, t]), n, noise=0.002)  # about 0.15 spacings of noise
    normals = _random_signs(truth)
    evidence = thin.side_evidence(points, normals)
    coverage, accuracy = _score(evidence, normals, truth)
    assert coverage > 0.5
    assert accuracy > 0.97
    strong = np.abs(evidence) >= 0.6
    assert strong.mean() > 0.2
    assert _score(np.where(strong, evidence, 0.0), normals, truth)[1] > 0.99


def _sphere(n, radius=0.5, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    return radius * points, points.copy()


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_silent_on_single_sheets(noise):
    """A sphere, a cube and a single flat sheet have one sheet in every neighbourhood: no
    evidence (noise given in point spacings)."""
    rng = np.random.default_rng(7)
    n = 5000
    sphere, sphere_normals = _sphere(n)
    cube, cube_normals = _cloud(_box([1.0, 1.0, 1.0]), n, seed=5)
    sheet = np.column_stack([rng.random(n), rng.random(n), np.zeros(n)])
    sheet_normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    for points, normals, area in ((sphere, sphere_normals, np.pi), (cube, cube_normals, 6.0), (sheet, sheet_normals, 1.0)):
        spacing = np.sqrt(area / n)
        noisy = points + rng.normal(scale=noise * spacing, size=points.shape)
        evidence = thin.side_evidence(noisy, _random_signs(normals))
        # (a few points at the noisy cube's edges split like a wall)
        assert np.mean(evidence != 0) < 0.01, np.mean(evidence != 0)
        assert np.mean(np.abs(evidence) >= 0.3) < 0.006


def test_zero_normals_and_tiny_clouds_get_no_evidence():
    n = 3000
    points, truth = _cloud(_box([1.0, 1.0, 2.0 * np.sqrt(2.0 / n)]), n)
    normals = truth.copy()
    normals[:10] = 0.0
    evidence = thin.side_evidence(points, normals)
    assert np.all(evidence[:10] == 0.0)
    assert thin.side_evidence(points[:5], truth[:5]).tolist() == [0.0] * 5
    assert thin.side_evidence(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0,)


def test_bad_input():
    points, truth = _cloud(_box([1.0, 1.0, 0.05]), 500)
    with pytest.raises(ValueError, match="normals must have one row per point"):
        thin.side_evidence(points, truth[:-1])
    with pytest.raises(ValueError, match=r"points must have shape \(n, 3\)"):
        thin.side_evidence(points[:, :2], truth)
    bad = points.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="points has 1 rows with NaN or inf .first at index 3"):
        thin.side_evidence(bad, truth)
    with pytest.raises(TypeError, match="normals must be an .n, 3. array of real numbers"):
        thin.side_evidence(points, np.full((500, 3), "a"))
    with pytest.raises(ValueError, match="knn has 8 columns, fewer than k = 40"):
        thin.side_evidence(points, truth, _core.knn(points, 8))
    with pytest.raises(ValueError, match=r"knn indices must lie in \[0, 500\)"):
        thin.side_evidence(points, truth, np.full((500, 40), 500))
    with pytest.raises(TypeError, match="knn must be an .n, k. array of integer indices"):
        thin.side_evidence(points, truth, np.zeros((500, 40)))
    with pytest.raises(ValueError, match="k must be at least 12"):
        thin.side_evidence(points, truth, k=5)
    with pytest.raises(ValueError, match="reliability must be a number in"):
        thin.side_evidence(points, truth, reliability=1.5)


# --- wall_faces: fixing the face that took its other face's sign ----------------------------


def _plate(walls=1.5, n=6000, noise=0.0, seed=0):
    t = walls * np.sqrt(2.0 / n)
    return _cloud(_box([1.0, 1.0, t]), n, noise=noise, seed=seed)


def test_wall_faces_flips_the_wrong_face_of_a_plate():
    points, truth = _plate()
    both_up = np.where(truth[:, 2:3] >= 0, truth, -truth)  # both faces up: the bottom one is wrong
    fixed, flipped, evidence = thin.wall_faces(points, both_up)
    assert fixed.shape == points.shape and flipped.dtype == bool and evidence.shape == (len(points),)
    outward = np.einsum("ij,ij->i", fixed, truth) > 0
    assert outward.mean() > 0.97
    assert np.mean(truth[flipped, 2] < 0) > 0.99  # (nearly) only the bottom face flipped
    # Evidence is relative to the returned normals: the flipped points it is sure about agree.
    sure = flipped & (np.abs(evidence) >= thin.WALL_EVIDENCE)
    assert sure.sum() > 0.8 * flipped.sum() and np.all(evidence[sure] > 0)
    assert np.array_equal(fixed[flipped], -both_up[flipped]) and np.array_equal(fixed[~flipped], both_up[~flipped])


def _outward(normals, truth):
    return np.mean(np.einsum("ij,ij->i", normals, truth) > 0)


def test_wall_faces_turns_a_wall_whose_faces_both_point_inward():
    # Both faces towards the mid-surface: locally that is a gap, and only the winding number
    # (the plate encloses its mid-surface) says it is a wall.
    points, truth = _plate()
    fixed, flipped, _ = thin.wall_faces(points, -truth)
    faces = np.abs(truth[:, 2]) > 0.9  # the rims (about 5% of the points) are one sheet each
    assert _outward(fixed[faces], truth[faces]) > 0.99 and not flipped[~faces].any()


def _gap(gap_spacings=1.5, n=8000, seed=0):
    """Two 0.5 x 1 x 1 boxes side by side, `gap_spacings` point spacings of air between them."""
    import trimesh

    area = 2 * (2 * 0.5 + 1.0) * 1.0 * 2  # two boxes of 0.5 x 1 x 1
    gap = gap_spacings * np.sqrt(area / n)
    a, b = _box([0.5, 1.0, 1.0]), _box([0.5, 1.0, 1.0])
    a.apply_translation([-0.25 - gap / 2, 0.0, 0.0])
    b.apply_translation([0.25 + gap / 2, 0.0, 0.0])
    mesh = trimesh.util.concatenate([a, b])
    points, truth = _cloud(mesh, n, seed=seed)
    facing = (np.abs(points[:, 0]) < gap) & (np.abs(truth[:, 0]) > 0.9)  # the two faces across the gap
    return points, truth, facing


def test_wall_faces_leaves_right_walls_gaps_and_single_sheets_alone():
    points, truth = _plate()
    fixed, flipped, _ = thin.wall_faces(points, truth)  # already right
    assert flipped.mean() < 0.005
    # Two sheets facing each other across air: the side rule calls both wrong, the winding
    # number says they are right.
    points, truth, facing = _gap()
    evidence = thin.side_evidence(points, truth)
    assert np.mean(evidence[facing] < 0) > 0.8  # the rule alone is wrong there
    fixed, flipped, _ = thin.wall_faces(points, truth)
    assert flipped[facing].mean() < 0.01 and _outward(fixed, truth) > 0.995
    sphere, radial = _sphere(4000)
    _, flipped, _ = thin.wall_faces(sphere, radial)
    assert not flipped.any()


def test_wall_faces_turns_a_gap_read_as_a_wall():
    # The faces across the gap turned into the boxes (as the side rule would have them): the
    # winding number inside the boxes says they belong the other way.
    points, truth, facing = _gap()
    wrong = np.where(facing[:, None], -truth, truth)
    said = facing & (np.abs(thin.side_evidence(points, wrong)) >= thin.REGION_EVIDENCE)
    assert said.sum() > 0.8 * facing.sum()
    fixed, flipped, _ = thin.wall_faces(points, wrong)
    assert _outward(fixed[said], truth[said]) > 0.99  # the rest has no evidence: left alone
    assert not flipped[~facing].any()


def test_wall_faces_grows_into_a_noisy_plate_one_spacing_thick():
    # 0.3 spacings of noise on a wall 1 spacing thick: the two-sheet split is unclear at most
    # points, so the side rule says nothing there; growth gives them their face by position.
    n = 8000
    points, truth = _plate(walls=1.0, n=n, noise=0.003, seed=3)  # 0.3% of the diagonal, as the bench
    both_up = np.where(truth[:, 2:3] >= 0, truth, -truth)
    evidence = thin.side_evidence(points, both_up)
    assert np.mean(evidence == 0) > 0.3
    grown, _, _ = thin.wall_faces(points, both_up)
    fixed, _, _ = thin.wall_faces(points, both_up, grow=False)
    assert _outward(grown, truth) > 0.85 and _outward(grown, truth) > _outward(fixed, truth) + 0.1
    # Deterministic.
    again, _, _ = thin.wall_faces(points, both_up)
    assert np.array_equal(grown, again)


def test_noisy_options_speak_on_most_of_a_noisy_plate_one_spacing_thick():
    # The same plate: over 80 neighbours, with the looser split where the region is bimodal,
    # the rule speaks on most points (the noise puts some past the mid-surface, where it is
    # wrong), and the faces come out better than with the clean defaults; a noisy sphere
    # stays (nearly) silent.
    n = 8000
    points, truth = _plate(walls=1.0, n=n, noise=0.003, seed=3)
    both_up = np.where(truth[:, 2:3] >= 0, truth, -truth)
    options = thin.NOISY_SIDE_OPTIONS
    default = _score(thin.side_evidence(points, both_up), both_up, truth)
    noisy = _score(thin.side_evidence(points, both_up, k=thin.NOISY_WALL_K, **options), both_up, truth)
    assert noisy[0] > 0.8 and noisy[0] > default[0] + 0.3 and noisy[1] > 0.9
    grown, _, _ = thin.wall_faces(points, both_up)
    wider, _, _ = thin.wall_faces(points, both_up, noisy=True)
    assert _outward(wider, truth) > _outward(grown, truth) + 0.005
    # A noisy sphere: the default rule is silent there, so noisy=True changes nothing.
    sphere, normals = _sphere(n)
    sphere = sphere + np.random.default_rng(4).normal(scale=0.3 * np.sqrt(np.pi / n), size=sphere.shape)
    assert np.mean(thin.side_evidence(sphere, normals) != 0) < thin.NOISY_WALL_SHARE
    plain = thin.wall_faces(sphere, normals)
    assert all(np.array_equal(a, b) for a, b in zip(plain, thin.wall_faces(sphere, normals, noisy=True)))
    with pytest.raises(TypeError, match="noisy"):
        thin.wall_faces(points, both_up, noisy="yes")


def test_a_clearly_two_sheet_noisy_cloud_skips_the_default_pass(monkeypatch):
    # A noisy plate 1.5 spacings thick: the sampled two-sheet share is clear, so wall_faces goes
    # straight to the noisy pass, with the result the default pass would have led to; the noisy
    # sphere's sample is not clear.
    n = 8000
    points, truth = _plate(walls=1.5, n=n, noise=0.003, seed=5)
    both_up = np.where(truth[:, 2:3] >= 0, truth, -truth)
    assert thin.two_sheet_share(points, both_up) >= thin.CLEAR_WALL_SHARE
    assert np.mean(thin.side_evidence(points, both_up) != 0) >= thin.NOISY_WALL_SHARE
    calls = []
    original = thin.side_evidence

    def counted(*args, **kwargs):
        calls.append(kwargs.get("k", thin.DEFAULT_K))
        return original(*args, **kwargs)

    monkeypatch.setattr(thin, "side_evidence", counted)
    fast = thin.wall_faces(points, both_up, noisy=True)
    assert calls == [thin.NOISY_WALL_K]
    monkeypatch.setattr(thin, "CLEAR_WALL_SHARE", 2.0)  # never clear: both passes
    slow = thin.wall_faces(points, both_up, noisy=True)
    assert calls[1:] == [thin.DEFAULT_K, thin.NOISY_WALL_K]
    assert all(np.array_equal(a, b) for a, b in zip(fast, slow))
    sphere, normals = _sphere(n)
    sphere = sphere + np.random.default_rng(4).normal(scale=0.3 * np.sqrt(np.pi / n), size=sphere.shape)
    assert thin.two_sheet_share(sphere, normals) < thin.CLEAR_WALL_SHARE
    with pytest.raises(ValueError, match="normals has"):
        thin.two_sheet_share(points, both_up[:10])
    with pytest.raises(ValueError, match="every"):
        thin.two_sheet_share(points, both_up, every=0)


def test_orient_uses_the_noisy_wall_steps(monkeypatch):
    # A noisy plate one spacing thick: the wider side rule and the flips of the points it puts
    # on the other face (`orient` on a noisy cloud whose walls the rule sees) against neither.
    import dipole_rs

    points, truth = _plate(walls=1.0, n=8000, noise=0.003, seed=3)

    def outward():
        return _outward(dipole_rs.orient(points, network=False), truth)

    both = outward()
    assert both > 0.93
    monkeypatch.setattr(thin, "NOISY_WALL_SHARE", 2.0)  # never seen as walls: neither step
    assert outward() < both - 0.01


def test_components_of_a_mask():
    # Two rows of points along x, far apart in y: two pieces; a piece under the minimum drops.
    x = np.arange(30.0)
    points = np.vstack([np.c_[x, np.zeros(30), np.zeros(30)], np.c_[x[:10], np.full(10, 100.0), np.zeros(10)]])
    normals = np.tile([0.0, 0.0, 1.0], (40, 1))
    normals[5] = (1.0, 0.0, 0.0)  # not parallel to its neighbours: cut off, and alone
    knn = _core.knn(points, 5)
    labels = thin._components(np.ones(40, bool), knn[:, 1:], normals, 0.7, 5)
    assert labels[5] == -1 and np.all(labels[30:] == labels[30]) and labels[30] >= 0
    assert len(set(labels[:5])) == 1 and len(set(labels[6:30])) == 1 and labels[0] != labels[30]
    mask = np.ones(40, bool)
    mask[30:] = False
    assert np.all(thin._components(mask, knn[:, 1:], normals, 0.7, 5)[30:] == -1)


def test_components_match_a_breadth_first_search():
    # Random points, normals and mask: the pieces (edges either way, |cos| >= 0.7), numbered
    # by their smallest index, those under the minimum dropped.
    rng = np.random.default_rng(3)
    points = rng.random((400, 3))
    normals = rng.normal(size=(400, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    mask = rng.random(400) < 0.8
    neighbours = _core.knn(points, 7)[:, 1:]
    adjacent = [set() for _ in range(400)]
    for i in np.flatnonzero(mask):
        for j in neighbours[i]:
            if mask[j] and abs(normals[i] @ normals[j]) >= 0.7:
                adjacent[i].add(j)
                adjacent[j].add(i)
    expected = np.full(400, -1)
    seen, label = set(), 0
    for start in np.flatnonzero(mask):
        if start in seen:
            continue
        piece, todo = {start}, [start]
        while todo:
            for j in adjacent[todo.pop()] - piece:
                piece.add(j)
                todo.append(j)
        seen |= piece
        if len(piece) >= 3:
            expected[list(piece)] = label
            label += 1
    np.testing.assert_array_equal(thin._components(mask, neighbours, normals, 0.7, 3), expected)
    assert label > 3 and np.any(mask & (expected < 0))


def test_wall_faces_bad_input():
    points, truth = _plate(n=2000)
    with pytest.raises(ValueError, match="strong"):
        thin.wall_faces(points, truth, strong=0.0)
    with pytest.raises(ValueError, match="share"):
        thin.wall_faces(points, truth, share=2)
    with pytest.raises(ValueError, match="rows"):
        thin.wall_faces(points, truth[:-1])
    with pytest.raises(TypeError, match="grow"):
        thin.wall_faces(points, truth, grow="yes")


def test_orient_gets_both_faces_of_a_thin_plate():
    import dipole_rs

    points, truth = _plate(walls=1.5, n=8000)
    result = dipole_rs.orient_detailed(points)
    assert np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0) > 0.95
    assert result.stats["wall_flips"] > 0 and "thin walls" in result.timings
    off = dipole_rs.orient_detailed(points, thin_walls=False)
    assert off.stats["wall_flips"] == 0 and "thin walls" not in off.timings
    with pytest.raises(TypeError, match="thin_walls"):
        dipole_rs.orient(points, thin_walls="yes")


def test_the_network_is_not_run_on_a_cloud_of_thin_walls(network_calls):
    # A plate two spacings thick keeps its jets (no sheet normals on a clean cloud at k = 20),
    # but most of its neighbourhoods are two-sheet: the wall stages decide its faces, and the
    # network is not run (the result is the network-free one); without the thin-wall stages,
    # or on a single surface, it runs.
    import dipole_rs

    calls = network_calls
    points, truth = _plate(walls=2.0, n=6000)
    normals = dipole_rs.estimate_normals(points).astype(np.float64)
    assert thin.two_sheet_share(points, normals) >= dipole_rs.pipeline.WALLED_SHARE
    walled = dipole_rs.orient_detailed(points)
    assert not walled.stats["sheet_normals"] and not walled.stats["network"] and not calls
    assert np.array_equal(walled.normals, dipole_rs.orient_detailed(points, network=False).normals)
    assert _outward(walled.normals, truth) > 0.97
    assert dipole_rs.orient_detailed(points, thin_walls=False).stats["network"] and calls
    sphere, _ = _sphere(6000)
    assert thin.two_sheet_share(sphere, sphere) < dipole_rs.pipeline.WALLED_SHARE


def test_growth_turns_the_points_the_numpy_rule_turned():
    # The growth step runs in Rust (`side::grow_signs`); the numpy rule it replaced, on a noisy
    # plate one spacing thick with both faces up, turns the same points.
    # The faces as the regions leave them (the truth), with half the points the side rule is
    # unsure of turned the wrong way.
    points, truth = _plate(walls=1.0, n=8000, noise=0.003, seed=3)
    neighbours = _core.knn(np.ascontiguousarray(points), thin.NOISY_WALL_K)
    evidence = thin.side_evidence(points, truth, neighbours, k=thin.NOISY_WALL_K, **thin.NOISY_SIDE_OPTIONS)
    unsure = np.abs(evidence) < thin.WALL_EVIDENCE
    wrong = unsure & (np.random.default_rng(1).random(len(points)) < 0.5)
    given = np.where(wrong[:, None], -truth, truth)
    evidence = np.where(wrong, -evidence, evidence)
    rows = neighbours[:, 1:thin.GROW_K + 1]
    expected = _grow_by_numpy(points, given, evidence, rows, thin.WALL_EVIDENCE)
    assert expected is not None and expected.sum() > 0.5 * wrong.sum()
    out, flipped = thin._grow(points, given.copy(), np.zeros(len(points), dtype=bool), evidence, rows,
                              thin.WALL_EVIDENCE)
    assert np.array_equal(flipped, expected)
    assert np.array_equal(out, np.where(expected[:, None], -given, given))
    both_up = given
    # Where no seed has an opposite face beside it, nothing turns.
    single = thin._grow(points[truth[:, 2] > 0], both_up[truth[:, 2] > 0], np.zeros(int((truth[:, 2] > 0).sum()), bool),
                        np.ones(int((truth[:, 2] > 0).sum())), _core.knn(np.ascontiguousarray(points[truth[:, 2] > 0]), 21)[:, 1:],
                        thin.WALL_EVIDENCE)
    assert not single[1].any()
    with pytest.raises(ValueError, match="trusted"):
        _core.grow_signs(points, both_up, np.ones(5, bool), np.ones(len(points), bool), rows, min_region=20, passes=1,
                         share=0.1, parallel=0.3)


def _grow_by_numpy(points, out, evidence, neighbours, strong):
    """The growth step of `thin.wall_faces` as it was written in numpy (the reference of the
    Rust one): the points it turns, or None."""
    from dipole_rs.thin import (GROW_PARALLEL, GROW_PASSES, GROW_SHARE, MIN_REGION, REGION_PARALLEL,
                                _components)

    trusted = evidence >= strong
    seeds = _components(trusted, neighbours, out, REGION_PARALLEL, MIN_REGION)
    trusted = seeds >= 0
    if trusted.sum() < MIN_REGION:
        return None
    t_idx = np.flatnonzero(trusted)
    t_nb = neighbours[t_idx]
    opposite = trusted[t_nb] & (np.einsum("ij,ikj->ik", out[t_idx], out[t_nb]) < -0.8)
    if opposite.sum() < MIN_REGION:
        return None
    # Thickness: how far behind a trusted point its trusted neighbours of opposite normal lie.
    behind = -np.einsum("ij,ikj->ik", out[t_idx], points[t_nb] - points[t_idx][:, None, :])
    thickness = float(np.median(behind[opposite]))
    if thickness <= 0:
        return None
    half = 0.5 * thickness
    # Heights of a point over its neighbours along their normals, and the normals' dot
    # products, for the signs as they are now (a flip only changes signs, `sign`): made for a
    # point when it first has trusted neighbours enough to vote (on a cloud without thin walls,
    # few do).
    height = np.empty(neighbours.shape)
    aligned = np.empty(neighbours.shape)
    measured = np.zeros(len(points), dtype=bool)
    sign = np.ones(len(points))
    open_ = np.abs(evidence) < strong
    cand = np.flatnonzero(open_)
    for _ in range(GROW_PASSES):
        nb = neighbours[cand]
        usable = trusted[nb]
        ok = usable.mean(axis=1) >= GROW_SHARE
        cand, nb, usable = cand[ok], nb[ok], usable[ok]
        if not len(cand):
            break
        new = cand[~measured[cand]]
        if len(new):
            near = neighbours[new]
            height[new] = np.einsum("ikj,ikj->ik", out[near], points[new][:, None, :] - points[near])
            aligned[new] = np.einsum("ij,ikj->ik", out[new], out[near])
            measured[new] = True
        d = height[cand] * sign[nb]
        dot = aligned[cand] * sign[nb] * sign[cand][:, None]
        same = d > -half
        other = (d <= -half) & (d > -3.0 * half)
        parallel = np.abs(aligned[cand]) >= GROW_PARALLEL
        weight = np.clip(np.abs(d + half) / half, 0.0, 1.0) * (usable & parallel & (same | other))
        total = weight.sum(axis=1)
        vote = (dot * np.where(same, 1.0, -1.0) * weight).sum(axis=1) / np.maximum((np.abs(dot) * weight).sum(axis=1), 1e-12)
        decided = (np.abs(vote) >= 0.5) & (total >= 2.0) & ((weight * other).sum(axis=1) >= 1.0) & ((weight * same).sum(axis=1) >= 1.0)
        if not decided.any():
            break
        turn = cand[decided & (vote < 0)]
        sign[turn] *= -1.0
        now = cand[decided]
        trusted[now] = True
        open_[now] = False
        # Only points beside the newly decided ones can change their vote.
        changed = np.zeros(len(points), dtype=bool)
        changed[now] = True
        rest = np.flatnonzero(open_)
        cand = rest[changed[neighbours[rest]].any(axis=1)]
    return sign < 0


@pytest.mark.parametrize("name, seed", [("bumpy-cube", 2264599718), ("fandisk", 194326510), ("face", 3582644208)])
def test_noisy_single_surfaces_get_no_wall_growth(name, seed):
    """A regression test (bench/accuracy.py's 0.6% noise clouds, draws 5, 5 and 6): on a noisy
    single surface the side rule speaks on under 1% of the points, about half of them right,
    and growth had spread a clump's flips over 230-430 points (0.966-0.978 outward); it now runs
    only where the rule speaks on `NOISY_WALL_SHARE` of the points."""
    from conftest import MESHES
    from dipole_rs.sampling import load_mesh, sample_cloud

    points, truth = sample_cloud(load_mesh(MESHES / f"{name}.obj"), 10_000, noise=0.006, density_ratio=10.0, seed=seed)
    result = dipole_rs.orient_detailed(points)
    assert result.stats["wall_flips"] < 100
    assert np.mean(np.einsum("ij,ij->i", result.normals, truth) > 0) >= 0.995

"""The shipped patch-coherence ensemble and its onnxruntime runner (dipole_rs.network)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from dipole_rs import network  # noqa: E402
from dipole_rs.network import PatchEnsemble, canonical_patch, coherent_patches, mst_hints, patch_features, patch_knn  # noqa: E402

PARITY = Path(__file__).parent / "data" / "network_parity.npz"


@pytest.fixture(scope="module")
def ensemble():
    return PatchEnsemble()


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _corner_patch(rng, count=400, noise=0.0):
    """Points near a corner of a box (three faces), with true outward normals, in the unit cube."""
    import trimesh

    from dipole_rs.sampling import sample_cloud

    mesh = trimesh.creation.box(extents=[1.0, 0.8, 0.6])
    pts, nrm = sample_cloud(mesh, 20000, noise=noise, seed=int(rng.integers(1 << 30)))
    corner = np.array([0.5, 0.4, 0.3])
    keep = np.argsort(np.linalg.norm(pts - corner, axis=1))[:count]
    return pts[keep], nrm[keep]


def _bent_sheet(rng, count=500):
    """A cylindrical sheet (120 degrees of arc), true normals outward."""
    theta = rng.uniform(-np.pi / 3, np.pi / 3, size=count)
    z = rng.uniform(-0.3, 0.3, size=count)
    r = 0.4
    pts = np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=1)
    nrm = np.stack([np.cos(theta), np.sin(theta), np.zeros(count)], axis=1)
    return pts, nrm


def _centroid_oriented_with_flips(pts, nrm, rng, share):
    n = nrm * np.sign(np.einsum("ij,ij->i", nrm, pts - pts.mean(axis=0)))[:, None]
    n[n[:, 0] == 0] = nrm[n[:, 0] == 0]
    flip = rng.random(len(n)) < share
    n[flip] *= -1
    return n


def _coherence(normals, true):
    agree = np.einsum("ij,ij->i", normals, true) > 0
    return max(agree.mean(), 1 - agree.mean())


# ------------------------------------------------------------------------------- shipped files


def test_card_lists_members_with_validation():
    card_path = network.default_models_dir() / "card.json"
    assert card_path.exists()
    card = json.loads(card_path.read_text())
    members = card["members"]
    assert len(members) >= 3
    files = {p.name for p in network.default_models_dir().glob("*.onnx")}
    for m in members:
        assert m["file"] in files
        for split in ("val_centroid", "test_centroid"):
            acc = m["validation"][split]["accuracy"]
            assert 0.5 <= acc <= 1.0
    assert "val_centroid" in card["ensemble_validation"]
    # Members differ (receptive field / seed / data).
    assert len({(m["k"], m["width"], m["depth"], m["seed"]) for m in members}) == len(members)


def test_onnx_matches_saved_torch_outputs():
    z = np.load(PARITY)
    feats, knn, mask = z["feats"], z["knn"], z["mask"]
    import onnxruntime as ort

    for name in z["members"]:
        path = network.default_models_dir() / str(name)
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        k = session.get_inputs()[1].shape[-1]
        out = session.run(["logits"], {"feats": feats, "knn": np.ascontiguousarray(knn[:, :, :k]), "mask": mask})[0]
        ref = z[f"logits__{name}"]
        valid = mask > 0
        assert np.abs(out - ref)[valid].max() <= 1e-4, name


def test_ensemble_loads_every_member(ensemble):
    assert len(ensemble) == len(list(network.default_models_dir().glob("*.onnx"))) >= 3
    assert all(k >= 4 for k in ensemble.k)


# ----------------------------------------------------------------------------- the runner


def test_canonical_patch_is_invariant_to_rigid_motion_and_scale():
    rng = np.random.default_rng(3)
    pts, nrm = _corner_patch(rng, count=300)
    a = canonical_patch(pts, nrm)
    rot = _rotation(rng)
    b = canonical_patch(3.7 * pts @ rot.T + np.array([1.0, -2.0, 0.5]), nrm @ rot.T)
    assert a.dtype == np.float32 and a.shape == (300, 6)
    np.testing.assert_allclose(a, b, atol=2e-4)
    assert abs(np.sqrt(np.mean(np.sum(a[:, :3].astype(np.float64) ** 2, axis=1))) - 1) < 1e-5
    np.testing.assert_allclose(np.linalg.norm(a[:, 3:], axis=1), 1, atol=1e-5)


def test_all_patches_at_once_are_each_patch_alone():
    # coherent_patches frames every patch in one pass: the same as one patch at a time (and
    # as the PCA frame's definition: axes by decreasing variance, a right-handed frame, the
    # first two signed by the third moment).
    from dipole_rs.network import _canonical_patches

    rng = np.random.default_rng(5)
    patches = [_corner_patch(rng, count=int(c)) for c in (30, 300, 57, 12)]
    points = np.concatenate([p for p, _ in patches])
    normals = np.concatenate([n for _, n in patches])
    bounds = np.concatenate([[0], np.cumsum([len(p) for p, _ in patches])])
    together = _canonical_patches(points, normals, bounds)
    for (p, n), a, b in zip(patches, bounds[:-1], bounds[1:]):
        alone = canonical_patch(p, n)
        np.testing.assert_allclose(together[a:b], alone, atol=1e-6)
        x = alone[:, :3].astype(np.float64)
        variance = np.var(x, axis=0)
        assert variance[0] >= variance[1] >= variance[2]
        assert np.sum(x[:, 0] ** 3) >= 0 and np.sum(x[:, 1] ** 3) >= 0
        np.testing.assert_allclose(np.abs(np.cov(x.T, bias=True) - np.diag(variance)).max(), 0, atol=1e-5)


def test_patch_knn_self_first_and_sorted():
    rng = np.random.default_rng(0)
    x = rng.random((200, 3))
    idx = patch_knn(x, 12)
    assert idx.shape == (200, 12) and idx.dtype == np.int64
    assert np.all(idx[:, 0] == np.arange(200))
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    brute = np.argsort(d, axis=1, kind="stable")[:, :12]
    np.testing.assert_array_equal(np.sort(idx, axis=1), np.sort(brute, axis=1))
    small = patch_knn(x[:5], 8)
    assert small.shape == (5, 8) and np.all(small[:, 0] == np.arange(5))


@pytest.mark.parametrize("shape", ["corner", "bent_sheet"])
def test_coherent_patches_makes_a_patch_coherent(shape):
    rng = np.random.default_rng(11 if shape == "corner" else 12)
    pts, true = _corner_patch(rng) if shape == "corner" else _bent_sheet(rng)
    normals = _centroid_oriented_with_flips(pts, true, rng, share=0.08)
    before = _coherence(normals, true)
    assert before < 0.95
    labels = np.zeros(len(pts), dtype=np.int64)
    out, conf = coherent_patches(pts, normals, labels, np.array([False]))
    assert out.shape == normals.shape and out.dtype == np.float64
    assert _coherence(out, true) >= 0.95
    # Flips only: every output normal is +-1 times its input.
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", out, normals)), 1.0, atol=1e-12)
    assert np.all((conf >= 0.5) & (conf <= 1.0))


def test_deterministic_and_planar_untouched():
    rng = np.random.default_rng(5)
    a_pts, a_true = _corner_patch(rng, count=300)
    b_pts, b_true = _bent_sheet(rng, count=250)
    flat = np.column_stack([rng.random(150), rng.random(150), np.zeros(150)])
    pts = np.concatenate([a_pts, b_pts + 2.0, flat - 2.0])
    true = np.concatenate([a_true, b_true, np.tile([0.0, 0.0, 1.0], (150, 1))])
    normals = np.concatenate([
        _centroid_oriented_with_flips(a_pts, a_true, rng, 0.05),
        _centroid_oriented_with_flips(b_pts, b_true, rng, 0.05),
        true[-150:],
    ])
    labels = np.repeat([0, 1, 2], [300, 250, 150]).astype(np.int64)
    planar = np.array([False, False, True])
    n1, c1 = coherent_patches(pts, normals, labels, planar)
    n2, c2 = coherent_patches(pts.copy(), normals.copy(), labels.copy(), planar.copy())
    fresh = PatchEnsemble(network.default_models_dir())
    np.testing.assert_array_equal(n1, n2)
    np.testing.assert_array_equal(c1, c2)
    assert np.all((c1 >= 0.5) & (c1 <= 1.0))
    np.testing.assert_array_equal(n1[-150:], normals[-150:])
    assert np.all(c1[-150:] == 1.0)
    # A patch's prediction does not depend on what else is in the batch.
    hints = mst_hints(pts, normals, labels)
    alone = fresh.predict([patch_features(pts[:300], normals[:300], hints[:300])])[0]
    _, pure = coherent_patches(pts, normals, labels, planar, trust=0.5)
    np.testing.assert_allclose(np.maximum(alone, 1 - alone), pure[:300], atol=1e-5)


def test_batches_keep_padding_bounded_and_predictions_unchanged(monkeypatch):
    # Patches of 12 to 400 points: padding all of them to 400 in one batch would run the
    # members on 3-4 times the real points; the runner splits them by size instead.
    rng = np.random.default_rng(11)
    patches = []
    for count in (12, 15, 40, 44, 90, 95, 180, 400, 13, 41):
        pts, true = _bent_sheet(rng, count=count)
        normals = _centroid_oriented_with_flips(pts, true, rng, 0.1)
        patches.append(patch_features(pts, normals, mst_hints(pts, normals, np.zeros(count, dtype=np.int64))))
    fresh = PatchEnsemble(network.default_models_dir())
    shapes = []
    run = PatchEnsemble.run_padded

    def spy(self, feats, knn, mask):
        shapes.append((feats.shape, float(mask.sum())))
        return run(self, feats, knn, mask)

    monkeypatch.setattr(PatchEnsemble, "run_padded", spy)
    together = fresh.predict(patches)
    assert len(shapes) > 1
    for (batch, width, _), real in shapes:
        assert batch * width <= 1.25 * real or batch == 1  # network._MAX_PADDING
    alone = [fresh.predict([patch])[0] for patch in patches]
    for a, b in zip(together, alone):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_large_patch_is_subsampled_and_transferred(ensemble):
    rng = np.random.default_rng(8)
    m = ensemble.patch_limit + 700
    pts, true = _bent_sheet(rng, count=m)
    normals = _centroid_oriented_with_flips(pts, true, rng, 0.05)
    patch = patch_features(pts, normals, mst_hints(pts, normals, np.zeros(m, dtype=np.int64)))
    p1 = ensemble.predict([patch])[0]
    p2 = ensemble.predict([patch])[0]
    assert p1.shape == (m,)
    np.testing.assert_array_equal(p1, p2)
    flipped = normals * np.where(p1 > 0.5, -1.0, 1.0)[:, None]
    assert _coherence(flipped, true) >= 0.95


def test_empty_and_all_planar():
    pts = np.zeros((0, 3))
    out, conf = coherent_patches(pts, pts, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool))
    assert out.shape == (0, 3) and conf.shape == (0,)
    rng = np.random.default_rng(1)
    pts = rng.random((50, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (50, 1))
    out, conf = coherent_patches(pts, nrm, np.zeros(50, dtype=np.int64), np.array([True]))
    np.testing.assert_array_equal(out, nrm)
    assert np.all(conf == 1.0)


def test_mst_hints_undo_random_flips_on_a_smooth_patch():
    rng = np.random.default_rng(21)
    pts, true = _bent_sheet(rng, count=400)
    normals = _centroid_oriented_with_flips(pts, true, rng, share=0.2)
    hints = mst_hints(pts, normals, np.zeros(len(pts), dtype=np.int64))
    assert hints.shape == (400,) and hints.dtype == np.float32
    assert set(np.unique(hints)) <= {-1.0, 1.0}
    assert _coherence(normals, true) < 0.85
    assert _coherence(normals * hints[:, None], true) == 1.0


def test_patch_features_appends_the_hint_column():
    rng = np.random.default_rng(22)
    pts, nrm = _bent_sheet(rng, count=50)
    hints = rng.choice([-1.0, 1.0], size=50)
    f = patch_features(pts, nrm, hints)
    assert f.shape == (50, 7) and f.dtype == np.float32
    np.testing.assert_array_equal(f[:, :6], canonical_patch(pts, nrm))
    np.testing.assert_array_equal(f[:, 6], hints.astype(np.float32))
    with pytest.raises(ValueError, match="hints has 49 entries"):
        patch_features(pts, nrm, hints[:49])


def test_members_take_seven_feature_columns(ensemble):
    for session in ensemble.sessions:
        assert session.get_inputs()[0].shape[-1] == network.N_FEATURES == 7


def test_the_network_counts_only_where_it_is_sure():
    rng = np.random.default_rng(23)
    pts, true = _corner_patch(rng, count=400, noise=0.004)
    normals = _centroid_oriented_with_flips(pts, true, rng, share=0.1)
    labels = np.zeros(len(pts), dtype=np.int64)
    planar = np.array([False])
    pure_n, pure_c = coherent_patches(pts, normals, labels, planar, trust=0.5)
    gated_n, gated_c = coherent_patches(pts, normals, labels, planar, trust=network.TRUST)
    rule_n, rule_c = coherent_patches(pts, normals, labels, planar, trust=1.01)
    sure = pure_c >= network.TRUST
    assert 0 < sure.sum() < len(pts)
    np.testing.assert_array_equal(gated_c[sure], pure_c[sure])
    assert np.all(gated_c[~sure] == 0.5) and np.all(rule_c == 0.5)
    np.testing.assert_array_equal(gated_n[sure], pure_n[sure])
    # Elsewhere the rule decides: up to the patch's sign, the rule alone's normals.
    rule = normals * mst_hints(pts, normals, labels)[:, None]
    sign = 1.0 if np.mean(np.einsum("ij,ij->i", rule_n, rule) > 0) >= 0.5 else -1.0
    np.testing.assert_array_equal(rule_n, sign * rule)
    rest = np.einsum("ij,ij->i", gated_n[~sure], rule[~sure])
    assert np.all(rest > 0) or np.all(rest < 0)
    with pytest.raises(ValueError, match="trust"):
        coherent_patches(pts, normals, labels, planar, trust=0.2)

"""training/data.py without torch: the data match what inference sees, and augmentation keeps
the hint column consistent with the normals it is given."""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "training"))

import data  # noqa: E402

import dipole_rs  # noqa: E402


def test_patch_sizes_and_k_are_orients_defaults():
    from dipole_rs.pipeline import auto_patch_size

    params = inspect.signature(dipole_rs.orient).parameters
    # orient picks the patch size from the cloud size (None); the training clouds are dense.
    assert params["patch_size"].default is None and params["min_patch_size"].default is None
    assert data.PATCH_SIZE == auto_patch_size(10_000)
    assert data.MIN_PATCH_SIZE == data.PATCH_SIZE // 2
    # orient picks k from the noise; on clean and mildly noisy clouds that is the training k.
    assert params["k"].default is None
    sphere = np.random.default_rng(0).normal(size=(4000, 3))
    assert dipole_rs.auto_k(sphere / np.linalg.norm(sphere, axis=1, keepdims=True)) == data.K


def test_prepare_returns_the_mst_hints_of_the_pipeline():
    import trimesh

    from dipole_rs import _core
    from dipole_rs.sampling import sample_cloud

    pts, _ = sample_cloud(trimesh.creation.icosphere(subdivisions=3), 3000, noise=0.002, seed=3)
    out = data.prepare(pts)
    hints = out["hints"]
    assert hints.shape == (3000,) and set(np.unique(hints)) <= {-1.0, 1.0}
    coherent = _core.coherent_patches(out["points"], out["normals"], out["labels"], k=out["k"])
    np.testing.assert_array_equal(coherent, out["normals"] * hints[:, None].astype(np.float64))


@pytest.mark.parametrize("seed", range(5))
def test_augment_hint_follows_the_input_normals(seed):
    rng = np.random.default_rng(seed)
    m = 80
    xyz = rng.normal(size=(m, 3)).astype(np.float32)
    xyz[:, 2] *= 0.1
    est = rng.normal(size=(m, 3)).astype(np.float32)
    est /= np.linalg.norm(est, axis=1, keepdims=True)
    hint = rng.choice([-1, 1], size=m).astype(np.int8)
    true = est * hint[:, None]  # the MST rule is right everywhere
    feats, labels = data.augment(xyz, est, hint, true, rng, reflect_prob=0.0)
    assert feats.shape == (m, 7) and labels.shape == (m,)
    # hint * input normal is the MST normal, whatever flips the augmentation drew ...
    np.testing.assert_allclose(feats[:, 3:6] * feats[:, 6:7], est * hint[:, None], atol=1e-6)
    # ... so with a correct rule the labels are exactly the points whose hint is in the minority.
    h = feats[:, 6] > 0
    np.testing.assert_array_equal(labels == 1, h != (h.mean() >= 0.5))

"""training/train.py --quick end to end: data, training, ONNX export, card, and the runner."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")

ROOT = Path(__file__).resolve().parents[1]


def test_quick_training_writes_a_runnable_ensemble(tmp_path):
    out = tmp_path / "models"
    env = dict(os.environ)
    t0 = time.time()
    proc = subprocess.run(
        [sys.executable, str(ROOT / "training" / "train.py"), "--quick", "--out", str(out), "--cache", str(tmp_path / "cache")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=180,
    )
    elapsed = time.time() - t0
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert elapsed < 120, f"--quick took {elapsed:.0f}s"

    members = sorted(out.glob("member_*.onnx"))
    assert len(members) >= 3
    import onnx

    for path in members:
        onnx.checker.check_model(onnx.load(str(path)))
    card = json.loads((out / "card.json").read_text())
    assert len(card["members"]) == len(members)
    assert all("accuracy" in m["validation"]["val_centroid"] for m in card["members"])
    assert card["versions"]["torch"] and card["hyper_parameters"]["quick"] is True

    from dipole_rs.network import PatchEnsemble, patch_features

    ensemble = PatchEnsemble(models_dir=out)
    assert len(ensemble) == len(members)
    rng = np.random.default_rng(0)
    patches = [patch_features(rng.random((m, 3)), rng.normal(size=(m, 3)), rng.choice([-1.0, 1.0], size=m)) for m in (120, 333, 57)]
    probs = ensemble.predict(patches)
    assert [p.shape for p in probs] == [(120,), (333,), (57,)]
    assert all(np.all((p >= 0) & (p <= 1)) for p in probs)

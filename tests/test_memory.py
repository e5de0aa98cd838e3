"""Memory: a request that cannot fit is refused up front, and the footprint is linear."""

import numpy as np
import pytest

import dipole_rs
from dipole_rs import pipeline


def test_a_cloud_that_cannot_fit_is_refused_before_any_work(monkeypatch):
    monkeypatch.setattr(pipeline, "available_memory", lambda: 64 * 2**20)
    called = []
    monkeypatch.setattr(pipeline._core, "prepare", lambda *a, **k: called.append(1))
    points = np.random.default_rng(0).normal(size=(10_000, 3))
    with pytest.raises(MemoryError, match="GiB"):
        dipole_rs.orient(points)
    assert not called


def test_estimate_is_linear_and_fits_ordinary_clouds():
    available = pipeline.available_memory()
    assert available is None or available > 0
    small = pipeline.BASE_BYTES + pipeline.BYTES_PER_POINT * 10**6
    big = pipeline.BASE_BYTES + pipeline.BYTES_PER_POINT * 10**7
    assert big - small == pipeline.BYTES_PER_POINT * 9 * 10**6
    assert big < 8 * 2**30  # 10M points in well under 8 GiB
    pipeline.check_memory(10_000)  # never refuses a small cloud on a working machine

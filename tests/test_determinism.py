"""Bit-identical results: repeated runs in one process, and runs with different thread counts.

The cloud (about 6000 points sampled from data/meshes/cow.obj) is larger than the direct
evaluator's limit, so the Barnes-Hut tree and the parallel reductions are exercised.
"""

import hashlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import dipole_rs
from dipole_rs.sampling import load_mesh, sample_cloud

COW = Path(__file__).resolve().parents[1] / "data" / "meshes" / "cow.obj"
N_POINTS = 6000


@pytest.fixture(scope="module")
def cloud(tmp_path_factory):
    points, normals = sample_cloud(load_mesh(COW), N_POINTS, noise=0.001, seed=7)
    path = tmp_path_factory.mktemp("determinism") / "cloud.npz"
    np.savez(path, points=points, normals=normals)
    return points, normals, path


def outputs(points, normals):
    """Every public computation on the cloud, in a fixed order."""
    oriented = dipole_rs.orient(points, network=False)
    queries = points[::13] + 0.003
    return {
        "orient": oriented,
        "orient(normals)": dipole_rs.orient(points, normals, network=False),
        "orient(pca, grid=6)": dipole_rs.orient(points, network=False, method="pca", grid=6),
        "estimate_normals": dipole_rs.estimate_normals(points),
        "estimate_normals(pca)": dipole_rs.estimate_normals(points, k=12, method="pca"),
        "winding_number": dipole_rs.winding_number(queries, points, oriented),
        "winding_number(theta=0)": dipole_rs.winding_number(queries, points, oriented, theta=0.0),
        "dipole_field": dipole_rs.dipole_field(queries, points, oriented, softening=0.01),
    }


def digests(results):
    return {name: hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest() for name, a in results.items()}


SCRIPT = textwrap.dedent(
    """
    import hashlib, json, sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_determinism import outputs, digests
    data = np.load(sys.argv[1])
    print(json.dumps(digests(outputs(data["points"], data["normals"]))))
    """
)


def run_with_threads(path, threads):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    script = SCRIPT.format(tests=str(Path(__file__).resolve().parent))
    done = subprocess.run(
        [sys.executable, "-c", script, str(path)], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-3000:]
    import json

    return json.loads(done.stdout.strip().splitlines()[-1])


def test_outputs_are_sane(cloud):
    points, normals, _ = cloud
    results = outputs(points, normals)
    for name in ("orient", "orient(normals)", "orient(pca, grid=6)", "estimate_normals", "estimate_normals(pca)"):
        out = results[name]
        assert out.shape == points.shape and out.dtype == np.float32, name
        assert np.all(np.isfinite(out)), name
    assert np.all(np.isfinite(results["winding_number"]))


def test_repeated_runs_are_bit_identical(cloud):
    points, normals, _ = cloud
    first = digests(outputs(points, normals))
    second = digests(outputs(points, normals))
    assert first == second


def test_input_copies_and_layouts_do_not_change_the_bits(cloud):
    points, normals, _ = cloud
    a = dipole_rs.orient(points, network=False)
    b = dipole_rs.orient(np.asfortranarray(points.copy()), network=False)
    c = dipole_rs.orient(points.astype(">f8"), network=False)
    assert a.tobytes() == b.tobytes() == c.tobytes()


def test_thread_counts_give_bit_identical_results(cloud):
    points, normals, path = cloud
    by_threads = {t: run_with_threads(path, t) for t in (1, 2, 3)}
    reference = by_threads[1]
    for threads, got in by_threads.items():
        differing = [name for name in reference if got[name] != reference[name]]
        assert not differing, f"RAYON_NUM_THREADS={threads} differs from 1 thread in: {differing}"
    # ...and the subprocesses agree with this process (whatever its thread count).
    here = digests(outputs(points, normals))
    assert here == reference

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT / "data" / "meshes"


def fibonacci_sphere(n, radius=1.0, centre=(0.0, 0.0, 0.0)):
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    t = np.pi * (3 - np.sqrt(5)) * i
    unit = np.stack([r * np.cos(t), r * np.sin(t), z], axis=1)
    return np.asarray(centre, dtype=np.float64) + radius * unit, unit


@pytest.fixture
def sphere():
    return fibonacci_sphere(4000)


@pytest.fixture
def network_calls(monkeypatch):
    """A list that gets an entry each time the pipeline runs the network
    (`dipole_rs.network.coherent_patches`, which still runs)."""
    import dipole_rs.network as network

    calls = []
    real = network.coherent_patches

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(network, "coherent_patches", counting)
    return calls


def raises_naming_the_argument(fn, kwargs, error, name):
    """``fn(points, normals, **options)`` on 10 random points and normals, with `kwargs` replacing
    any of them, raises `error` with a message that names `name`."""
    rng = np.random.default_rng(0)
    args = dict(points=rng.normal(size=(10, 3)), normals=rng.normal(size=(10, 3)))
    args.update(kwargs)
    points, normals = args.pop("points"), args.pop("normals")
    with pytest.raises(error, match=name):
        fn(points, normals, **args)


def mesh_path(name):
    matches = sorted(MESHES.glob(name + ".*"))
    assert matches, f"no mesh {name} in {MESHES}"
    return matches[0]

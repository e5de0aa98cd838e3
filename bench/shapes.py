"""Watertight thin-walled test shapes, made so that walls and gaps are a few point spacings thick.

Every shape is a closed, consistently wound `trimesh.Trimesh` with positive volume, so its face
normals point out of the solid (the inner surface of a hollow shape points into the cavity).
Thicknesses are given in *point spacings* at a reference cloud size ``n``: the spacing of a
cloud of ``n`` points on a surface of area ``A`` is ``sqrt(A / n)`` (the side of the square
each point stands for). The geometry is recalibrated for each ``n``, so a wall of "2.5
spacings" stays 2.5 spacings whatever the cloud size.

>>> from shapes import thin_shapes
>>> shapes = thin_shapes(10_000)          # {name: ThinShape}
>>> shapes["two-plates"].mesh.is_watertight
True
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass
class ThinShape:
    name: str
    mesh: object  # trimesh.Trimesh
    thickness: float  # thinnest wall or gap, in model units
    spacings: float  # the same in point spacings at the calibration size
    description: str


def _check(mesh, name):
    if not mesh.is_watertight or not mesh.is_winding_consistent:
        raise AssertionError(f"{name}: not a watertight, consistently wound mesh")
    if mesh.volume <= 0:
        raise AssertionError(f"{name}: negative volume (normals point inward)")
    return mesh


def _slab(t):
    import trimesh

    return trimesh.creation.box(extents=[1.0, 1.0, t])


def _hollow_box(t):
    """Unit cube with a cubic cavity: walls of thickness t (two nested closed surfaces)."""
    import trimesh

    outer = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    inner = trimesh.creation.box(extents=[1.0 - 2 * t] * 3)
    inner.invert()  # the cavity's surface faces into the cavity, i.e. out of the solid
    return trimesh.util.concatenate([outer, inner])


def _two_plates(t):
    """Two parallel 1 x 1 plates of thickness t, a gap t apart."""
    import trimesh

    a = trimesh.creation.box(extents=[1.0, 1.0, t])
    b = trimesh.creation.box(extents=[1.0, 1.0, t])
    a.apply_translation([0, 0, -t])
    b.apply_translation([0, 0, t])
    return trimesh.util.concatenate([a, b])


def _tube(t):
    """Open-ended pipe (annulus): radius 0.5, height 1, wall t."""
    import trimesh

    return trimesh.creation.annulus(r_min=0.5 - t, r_max=0.5, height=1.0, sections=128)


def _cup(t):
    """Cup: radius 0.5, height 1, side wall and bottom of thickness t (surface of revolution)."""
    import trimesh

    r, h = 0.5, 1.0
    profile = np.array([[0, 0], [r, 0], [r, h], [r - t, h], [r - t, t], [0, t]], dtype=float)
    return trimesh.creation.revolve(profile, sections=128)


def _hollow_sphere(t):
    """Sphere of radius 0.5 with a concentric spherical cavity: shell of thickness t."""
    import trimesh

    outer = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    inner = trimesh.creation.icosphere(subdivisions=4, radius=0.5 - t)
    inner.invert()
    return trimesh.util.concatenate([outer, inner])


#: name -> (builder(thickness), thickness in spacings, description)
SHAPES: dict[str, tuple[Callable, float, str]] = {
    "slab": (_slab, 2.5, "1 x 1 plate, 2.5 spacings thick"),
    "hollow-box": (_hollow_box, 3.0, "unit cube with a cubic cavity, walls 3 spacings"),
    "two-plates": (_two_plates, 2.0, "two plates 2 spacings thick, 2 spacings apart"),
    "tube": (_tube, 2.5, "open pipe r=0.5 h=1, wall 2.5 spacings"),
    "cup": (_cup, 2.5, "cup r=0.5 h=1, wall and bottom 2.5 spacings"),
    "hollow-sphere": (_hollow_sphere, 3.0, "spherical shell r=0.5, 3 spacings thick"),
}


def make_shape(name: str, n: int = 10_000) -> ThinShape:
    """One thin shape calibrated so that its thinnest feature is the listed number of spacings
    of an ``n``-point cloud on it."""
    builder, spacings, description = SHAPES[name]
    t = 0.05
    for _ in range(20):  # fixed point: the area depends (weakly) on the thickness
        mesh = builder(t)
        spacing = float(np.sqrt(mesh.area / n))
        new_t = spacings * spacing
        if abs(new_t - t) < 1e-6 * max(t, 1e-12):
            break
        t = new_t
    mesh = builder(t)
    return ThinShape(name, _check(mesh, name), t, spacings, description)


def thin_shapes(n: int = 10_000, names=None) -> dict[str, ThinShape]:
    names = list(SHAPES) if names is None else list(names)
    return {name: make_shape(name, n) for name in names}


if __name__ == "__main__":
    for shape in thin_shapes(10_000).values():
        m = shape.mesh
        print(f"{shape.name:14s} t={shape.thickness:.4f} ({shape.spacings} spacings) "
              f"area={m.area:.3f} volume={m.volume:.4f} faces={len(m.faces)} watertight={m.is_watertight}")

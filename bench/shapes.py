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


# --------------------------------------------------------------------------------------------
# The thin-wall set (issue #10): walls AND gaps of 1, 1.5 and 2 point spacings.


def _cell_solid(xs, ys, zs, filled):
    """Closed mesh of a union of grid cells: ``filled[i, j, k]`` marks the cell
    ``[xs[i], xs[i+1]] x [ys[j], ys[j+1]] x [zs[k], zs[k+1]]``.

    Every boundary face is one cell face with its corners on shared grid nodes, so the mesh is
    watertight by construction (no T-junctions) as long as no two filled cells meet along an
    edge only; faces are wound to face from filled to empty cells."""
    import trimesh

    xs, ys, zs = (np.asarray(a, dtype=float) for a in (xs, ys, zs))
    filled = np.asarray(filled, dtype=bool)
    nx, ny, nz = filled.shape
    node = lambda i, j, k: (i * (ny + 1) + j) * (nz + 1) + k  # noqa: E731
    padded = np.zeros((nx + 2, ny + 2, nz + 2), dtype=bool)
    padded[1:-1, 1:-1, 1:-1] = filled
    faces = []
    for axis in range(3):
        # A face on the grid plane between cells c-1 and c along `axis`: boundary where they differ.
        lo = [slice(1, -1)] * 3
        hi = [slice(1, -1)] * 3
        lo[axis] = slice(0, -1)
        hi[axis] = slice(1, None)
        before, after = padded[tuple(lo)], padded[tuple(hi)]
        for out_sign, mask in ((+1, before & ~after), (-1, ~before & after)):
            for idx in np.argwhere(mask):
                c = list(idx)  # grid-plane index along `axis`, cell indices along the others
                u, v = [a for a in range(3) if a != axis]
                corners = []
                for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                    p = list(c)
                    p[u] += du
                    p[v] += dv
                    corners.append(node(*p))
                # (u, v, axis) is a cyclic permutation of (x, y, z) for axis 0 and 2, not for 1.
                right_handed = (v - u) % 3 == 1
                a, b, cc, d = corners
                if (out_sign > 0) == right_handed:
                    faces += [(a, b, cc), (a, cc, d)]
                else:
                    faces += [(a, cc, b), (a, d, cc)]
    grid = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
    mesh = trimesh.Trimesh(grid, np.asarray(faces, dtype=np.int64), process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


def _stack(widths):
    """Breakpoints of consecutive intervals of the given widths, from 0."""
    return np.concatenate([[0.0], np.cumsum(widths)])


def _plate(t):
    """1 x 1 plate of thickness t."""
    return _cell_solid([0, 1], [0, 1], [0, t], np.ones((1, 1, 1), bool))


def _slabs(t):
    """Two parallel 1 x 1 slabs of thickness t, a gap t apart (four sheets in 3t)."""
    filled = np.array([True, False, True]).reshape(1, 1, 3)
    return _cell_solid([0, 1], [0, 1], _stack([t, t, t]), filled)


def _tray(t):
    """Shallow rectangular tray 1 x 0.7 x 0.15, bottom and walls t thick, open at the top."""
    xs, ys, zs = [0, t, 1 - t, 1], [0, t, 0.7 - t, 0.7], [0, t, 0.15]
    filled = np.ones((3, 3, 2), bool)
    filled[1, 1, 1] = False
    return _cell_solid(xs, ys, zs, filled)


def _comb(t, teeth=12):
    """Flat comb: a 0.15-wide spine and `teeth` teeth 0.6 long, 3t wide with gaps of t between
    them, the whole comb t thick."""
    widths = [3 * t, t] * (teeth - 1) + [3 * t]
    xs = _stack(widths)
    filled = np.zeros((len(widths), 2, 1), bool)
    filled[:, 0, 0] = True  # spine
    filled[0::2, 1, 0] = True  # teeth
    return _cell_solid(xs, [0, 0.15, 0.75], [0, t], filled)


def _fins(t, fins=8):
    """Heat sink: `fins` parallel fins t thick, t apart, 0.5 high, 1 long, on a base plate t thick."""
    widths = [t] * (2 * fins - 1)
    filled = np.zeros((len(widths), 1, 2), bool)
    filled[:, 0, 0] = True  # base
    filled[0::2, 0, 1] = True  # fins
    return _cell_solid(_stack(widths), [0, 1], [0, t, t + 0.5], filled)


def _hemishell(t, r=0.5, segments=64):
    """Open hemispherical shell: outer radius 0.5, t thick, open at the rim (a flat annulus t
    wide closes the wall there)."""
    import trimesh

    a = np.linspace(0.0, np.pi / 2, segments + 1)
    outer = np.column_stack([r * np.sin(a), -r * np.cos(a)])
    inner = np.column_stack([(r - t) * np.sin(a), -(r - t) * np.cos(a)])[::-1]
    return trimesh.creation.revolve(np.vstack([outer, inner]), sections=128)


def _bent_sheet(t, amplitude=0.08, wavelength=0.6, length=1.0, width=0.8, segments=400):
    """Sheet t thick bent into a sine wave (amplitude 0.08, wavelength 0.6: bends of radius
    0.11, about 5 spacings at 10k points) along x, 0.8 wide along y."""
    mesh = _cell_solid(np.linspace(0, length, segments + 1), [0, width], [-t / 2, t / 2],
                       np.ones((segments, 1, 1), bool))
    u, v, w = mesh.vertices.T
    k = 2 * np.pi / wavelength
    slope = amplitude * k * np.cos(k * u)
    norm = np.sqrt(1 + slope**2)
    nx, nz = -slope / norm, 1 / norm  # unit normal of the centre curve (u, A sin ku) in xz
    mesh.vertices = np.column_stack([u + w * nx, v, amplitude * np.sin(k * u) + w * nz])
    return mesh


#: name -> (builder(thickness), thickness in spacings, description)
SHAPES: dict[str, tuple[Callable, float, str]] = {
    "slab": (_slab, 2.5, "1 x 1 plate, 2.5 spacings thick"),
    "hollow-box": (_hollow_box, 3.0, "unit cube with a cubic cavity, walls 3 spacings"),
    "two-plates": (_two_plates, 2.0, "two plates 2 spacings thick, 2 spacings apart"),
    "tube": (_tube, 2.5, "open pipe r=0.5 h=1, wall 2.5 spacings"),
    "cup": (_cup, 2.5, "cup r=0.5 h=1, wall and bottom 2.5 spacings"),
    "hollow-sphere": (_hollow_sphere, 3.0, "spherical shell r=0.5, 3 spacings thick"),
}

#: The thin-wall set (issue #10): each family at walls (and gaps) of 1, 1.5 and 2 spacings.
WALL_SPACINGS = (1.0, 1.5, 2.0)
_WALL_FAMILIES: dict[str, tuple[Callable, str]] = {
    "plate": (_plate, "1 x 1 plate, {s} spacings thick"),
    "slabs": (_slabs, "two 1 x 1 slabs {s} spacings thick, {s} spacings apart"),
    "cup": (_cup, "cup r=0.5 h=1, wall and bottom {s} spacings"),
    "hemishell": (_hemishell, "open hemispherical shell r=0.5, {s} spacings thick"),
    "comb": (_comb, "flat comb {s} spacings thick, 12 teeth 3x{s} spacings wide, {s} spacings apart"),
    "tray": (_tray, "shallow tray 1 x 0.7 x 0.15, bottom and walls {s} spacings"),
    "fins": (_fins, "heat sink: 8 fins and base {s} spacings thick, fins {s} spacings apart"),
    "bent-sheet": (_bent_sheet, "sine-bent sheet {s} spacings thick (bend radius about 5 spacings)"),
}
WALL_SHAPES: dict[str, tuple[Callable, float, str]] = {
    f"{family}-{s:g}": (builder, s, text.format(s=f"{s:g}"))
    for family, (builder, text) in _WALL_FAMILIES.items()
    for s in WALL_SPACINGS
}
ALL_SHAPES = {**SHAPES, **WALL_SHAPES}


def make_shape(name: str, n: int = 10_000) -> ThinShape:
    """One thin shape calibrated so that its thinnest feature is the listed number of spacings
    of an ``n``-point cloud on it."""
    builder, spacings, description = ALL_SHAPES[name]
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
    """``{name: ThinShape}`` for `names` (default: the original thin set, `SHAPES`; the
    thin-wall set is `WALL_SHAPES`)."""
    names = list(SHAPES) if names is None else list(names)
    return {name: make_shape(name, n) for name in names}


if __name__ == "__main__":
    for shape in thin_shapes(10_000, ALL_SHAPES).values():
        m = shape.mesh
        print(f"{shape.name:14s} t={shape.thickness:.4f} ({shape.spacings} spacings) "
              f"area={m.area:.3f} volume={m.volume:.4f} faces={len(m.faces)} watertight={m.is_watertight}")

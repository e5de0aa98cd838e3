"""Sample oriented point clouds from meshes: ground truth for tests, benchmarks and training.

The clouds mimic scanner output: optional Gaussian noise and a smoothly varying, non-uniform
density. Everything is seeded, so the same arguments give the same cloud.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["load_mesh", "sample_cloud", "outward_score"]


def load_mesh(path):
    """Load a triangle mesh whose face normals point outward where it is closed.

    Textured OBJ files need Pillow (``pip install "dipole-rs[test]"`` brings it), because
    trimesh loads their materials.

    Parameters
    ----------
    path : str or Path
        Any format trimesh reads (OBJ, OFF, PLY, STL, ...).

    Returns
    -------
    trimesh.Trimesh
        Vertices merged across UV and normal seams; a closed mesh with negative volume is
        inverted so that its face normals point outward.
    """
    import trimesh

    mesh = trimesh.load(Path(path), force="mesh", process=False)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    mesh.remove_unreferenced_vertices()
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    return mesh


def sample_cloud(mesh, n, *, noise=0.0, density_ratio=1.0, seed=0):
    """Sample ``n`` points on a mesh with their true (face) normals.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Source surface (see `load_mesh`).
    n : int
        Number of points.
    noise : float, optional
        Standard deviation of isotropic Gaussian noise as a fraction of the bounding-box
        diagonal (0.003 is 0.3%).
    density_ratio : float, optional
        Ratio between the densest and the sparsest region. The density varies exponentially
        along a random direction, so ``10`` gives a tenfold non-uniform cloud.
    seed : int, optional
        Seed of every random choice.

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64
        Unit face normals of the sampled faces (outward on a closed, consistently wound mesh).
    """
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    if density_ratio < 1:
        raise ValueError(f"density_ratio must be >= 1, got {density_ratio}")
    rng = np.random.default_rng(seed)
    areas = np.asarray(mesh.area_faces, dtype=np.float64)
    faces = np.asarray(mesh.faces)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    diagonal = float(np.linalg.norm(hi - lo))

    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)

    # Log-density relative to the densest vertex: 0 there, -log(density_ratio) at the sparsest.
    heights = vertices @ direction
    span = float(np.ptp(heights)) or 1.0

    def log_acceptance(p):
        return np.log(density_ratio) * (p @ direction - heights.max()) / span

    chosen_points, chosen_faces = [], []
    needed = n
    while needed > 0:
        batch = max(2 * needed, 1024) if density_ratio == 1 else max(int(needed * density_ratio * 2), 1024)
        face = rng.choice(len(faces), size=batch, p=areas / areas.sum())
        u, v = rng.random(batch), rng.random(batch)
        outside = u + v > 1
        u[outside], v[outside] = 1 - u[outside], 1 - v[outside]
        a, b, c = (vertices[faces[face, i]] for i in range(3))
        p = a + u[:, None] * (b - a) + v[:, None] * (c - a)
        if density_ratio > 1:
            keep = rng.random(batch) < np.exp(log_acceptance(p))
            p, face = p[keep], face[keep]
        chosen_points.append(p[:needed])
        chosen_faces.append(face[:needed])
        needed -= len(p[:needed])
    points = np.concatenate(chosen_points)
    face_index = np.concatenate(chosen_faces)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[face_index]
    if noise > 0:
        points = points + rng.normal(scale=noise * diagonal, size=points.shape)
    return points, normals


def outward_score(normals, true_normals):
    """Share of points whose normal agrees in sign with the truth.

    Parameters
    ----------
    normals, true_normals : (n, 3) float

    Returns
    -------
    float
        Fraction of points with ``dot(normal, true_normal) > 0``.
    """
    normals = np.asarray(normals, dtype=np.float64)
    true_normals = np.asarray(true_normals, dtype=np.float64)
    return float(np.mean(np.einsum("ij,ij->i", normals, true_normals) > 0))

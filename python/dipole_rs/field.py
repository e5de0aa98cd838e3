"""Winding numbers and dipole fields of oriented point clouds at arbitrary query points."""

from __future__ import annotations

import numpy as np

from . import _core
from ._validate import as_rows, as_vector, non_negative_float, positive_int

DEFAULT_THETA = 0.5


def point_areas(points, *, k=20):
    """Area each point stands for, ``pi r_k^2 / k`` with ``r_k`` the distance to its k-th
    neighbour: the weights that turn dipole sums into a winding number.

    Parameters
    ----------
    points : (n, 3) array_like of float
    k : int, optional

    Returns
    -------
    (n,) float64
    """
    points = as_rows(points, "points")
    k = positive_int(k, "k", minimum=2)
    neighbours = _core.knn(points, k)
    far = points[neighbours[:, -1]]
    return np.pi * np.sum((far - points) ** 2, axis=1) / neighbours.shape[1]


def _theta(theta):
    theta = non_negative_float(theta, "theta")
    if theta >= 1:
        raise ValueError(f"theta (the opening angle) must be in [0, 1), got {theta}")
    return theta


def _sources(queries, points, normals, weights):
    queries = as_rows(queries, "queries")
    points = as_rows(points, "points")
    normals = as_rows(normals, "normals")
    if len(normals) != len(points):
        raise ValueError(f"normals has {len(normals)} rows but points has {len(points)}")
    return queries, points, normals, weights


def winding_number(queries, points, normals, *, areas=None, theta=DEFAULT_THETA, softening=0.0):
    """Generalised winding number of an oriented cloud at query points.

    About 1 inside and 0 outside a closed surface whose normals point outward (Barill et al.
    2018); evaluated with a Barnes-Hut octree, the GIL released.

    Parameters
    ----------
    queries : (m, 3) array_like of float
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float
        Oriented normals (normalised here).
    areas : (n,) array_like of float, optional
        Area per point; estimated from 20 nearest neighbours when omitted (as `point_areas`
        does, with isolated outliers capped at 100 times the median area).
    theta : float, optional
        Opening angle of the tree, in [0, 1): a node whose radius / distance is below it is
        replaced by its multipole expansion (dipole, quadrupole and octupole terms; median
        relative field error about 1e-4 at 0.5); 0 sums all pairs exactly.
    softening : float, optional
        Plummer softening length in the points' units (0: exact kernel).

    Returns
    -------
    (m,) float64
    """
    theta, softening = _theta(theta), non_negative_float(softening, "softening")
    queries, points, normals, _ = _sources(queries, points, normals, None)
    if areas is not None:
        areas = as_vector(areas, "areas", len(points))
        if (areas < 0).any():
            raise ValueError(f"areas must be >= 0; index {int(np.argmax(areas < 0))} is {areas[areas < 0][0]}")
    return _core.winding_number(queries, points, normals, areas, theta=theta, softening=softening)


def dipole_field(queries, points, normals, weights=None, *, theta=DEFAULT_THETA, softening=0.0):
    """Field ``E = -grad(u)`` of the dipoles ``weights * normals`` at query points (paper Eq. 2).

    Parameters
    ----------
    queries : (m, 3) array_like of float
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float
    weights : (n,) array_like of float, optional
        Dipole strengths (area times confidence); 1 when omitted.
    theta : float, optional
        Opening angle of the tree; 0 sums all pairs exactly.
    softening : float, optional
        Plummer softening length in the points' units.

    Returns
    -------
    (m, 3) float64
    """
    theta, softening = _theta(theta), non_negative_float(softening, "softening")
    queries, points, normals, _ = _sources(queries, points, normals, None)
    weights = np.ones(len(points)) if weights is None else as_vector(weights, "weights", len(points))
    return _core.dipole_field(queries, points, normals, weights, theta=theta, softening=softening)

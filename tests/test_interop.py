"""Inputs people have at hand: arrays, lists, Open3D-like and trimesh objects (no open3d import)."""

import numpy as np
import pytest
import trimesh

import dipole_rs
from dipole_rs._interop import as_points_and_normals, orient_open3d

from conftest import fibonacci_sphere


class Vector3dVector:
    """Mimics open3d.utility.Vector3dVector: built from an (n, 3) float64 array, read back
    with np.asarray; refuses anything else, as the real one does."""

    def __init__(self, rows=None):
        if rows is None:
            self._data = np.zeros((0, 3))
            return
        rows = np.asarray(rows)
        if rows.dtype != np.float64 or rows.ndim != 2 or rows.shape[1] != 3:
            raise TypeError("Vector3dVector needs an (n, 3) float64 array")
        self._data = rows.copy()

    def __len__(self):
        return len(self._data)

    def __array__(self, dtype=None, copy=None):
        return self._data if dtype is None else self._data.astype(dtype)


class FakePointCloud:
    """Mimics open3d.geometry.PointCloud: .points, .normals, has_normals()."""

    def __init__(self, points, normals=None):
        self.points = Vector3dVector(np.asarray(points, dtype=np.float64))
        self.normals = Vector3dVector(None if normals is None else np.asarray(normals, dtype=np.float64))

    def has_normals(self):
        return len(self.normals) > 0


class FakeTensor:
    def __init__(self, array):
        self._array = np.asarray(array)

    def numpy(self):
        return self._array


class FakeTensorPointCloud:
    """Mimics open3d.t.geometry.PointCloud: a TensorMap .point with "positions"/"normals"."""

    def __init__(self, points, normals=None):
        self.point = {"positions": FakeTensor(points)}
        if normals is not None:
            self.point["normals"] = FakeTensor(normals)


@pytest.fixture
def cloud():
    return fibonacci_sphere(1500)


def test_arrays_and_lists_pass_through(cloud):
    points, normals = cloud
    got_points, got_normals = as_points_and_normals(points.tolist(), normals.astype(np.float32))
    np.testing.assert_array_equal(got_points, points)
    assert got_points.dtype == np.float64 and got_points.flags.c_contiguous
    np.testing.assert_allclose(got_normals, normals, atol=1e-7)
    assert as_points_and_normals(points)[1] is None


def test_open3d_like_cloud_points_and_normals(cloud):
    points, normals = cloud
    got_points, got_normals = as_points_and_normals(FakePointCloud(points))
    np.testing.assert_array_equal(got_points, points)
    assert got_normals is None  # no normals yet: has_normals() is False
    _, got_normals = as_points_and_normals(FakePointCloud(points, -normals))
    np.testing.assert_array_equal(got_normals, -normals)
    _, explicit = as_points_and_normals(FakePointCloud(points, -normals), normals)
    np.testing.assert_array_equal(explicit, normals)  # explicit normals win


def test_open3d_tensor_cloud(cloud):
    points, normals = cloud
    got_points, got_normals = as_points_and_normals(FakeTensorPointCloud(points.astype(np.float32), normals))
    np.testing.assert_allclose(got_points, points, atol=1e-6)
    np.testing.assert_array_equal(got_normals, normals)


def test_trimesh_objects_give_vertices_only(cloud):
    points, _ = cloud
    got, normals = as_points_and_normals(trimesh.PointCloud(points))
    np.testing.assert_allclose(got, points)
    assert normals is None
    box = trimesh.creation.box()
    got, normals = as_points_and_normals(box)
    np.testing.assert_allclose(got, box.vertices)
    assert normals is None  # face-derived vertex normals are not taken as input


def test_orient_accepts_objects(cloud):
    points, truth = cloud
    from_array = dipole_rs.orient(points, network=False)
    for obj in (FakePointCloud(points), trimesh.PointCloud(points), FakeTensorPointCloud(points)):
        points_in, normals_in = as_points_and_normals(obj)
        np.testing.assert_array_equal(dipole_rs.orient(points_in, normals_in, network=False), from_array)
    assert np.all(np.einsum("ij,ij->i", from_array, truth) > 0)


def test_orient_and_reconstruct_take_objects_directly(cloud):
    points, truth = cloud
    from_array = dipole_rs.orient(points, network=False)
    for obj in (FakePointCloud(points), trimesh.PointCloud(points), FakeTensorPointCloud(points)):
        np.testing.assert_array_equal(dipole_rs.orient(obj, network=False), from_array)
    # An Open3D cloud's own normals are oriented (sign ignored), as with the normals argument.
    flipped = FakePointCloud(points, -truth)
    np.testing.assert_allclose(dipole_rs.orient(flipped, network=False), truth, atol=1e-5)
    mesh = dipole_rs.reconstruct(trimesh.PointCloud(points), depth=5, orient_options={"network": False})
    assert mesh.volume > 0  # oriented first, then reconstructed outward


def test_orient_open3d_in_place(cloud):
    points, truth = cloud
    pcd = FakePointCloud(points)
    assert orient_open3d(pcd, network=False) is pcd
    assert isinstance(pcd.normals, Vector3dVector)  # the container type of .points
    normals = np.asarray(pcd.normals)
    assert normals.shape == points.shape and normals.dtype == np.float64
    assert np.all(np.einsum("ij,ij->i", normals, truth) > 0)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)


def test_orient_open3d_orients_existing_normals(cloud):
    points, truth = cloud
    signs = np.where(np.arange(len(points)) % 2 == 0, 1.0, -1.0)
    pcd = FakePointCloud(points, truth * signs[:, None])  # right lines, random signs
    orient_open3d(pcd, network=False)
    normals = np.asarray(pcd.normals)
    np.testing.assert_allclose(normals, truth, atol=1e-5)  # the given lines, now all outward


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_orient_open3d_tensor_cloud_in_place(cloud, dtype):
    points, truth = cloud
    pcd = FakeTensorPointCloud(points.astype(dtype))
    assert orient_open3d(pcd, network=False) is pcd
    stored = pcd.point["normals"]
    assert isinstance(stored, FakeTensor)  # the positions' tensor type, in their dtype
    normals = stored.numpy()
    assert normals.shape == points.shape and normals.dtype == dtype
    assert np.all(np.einsum("ij,ij->i", normals, truth) > 0)
    # its own normals are oriented, not replaced
    pcd = FakeTensorPointCloud(points.astype(dtype), -truth.astype(dtype))
    orient_open3d(pcd, network=False)
    np.testing.assert_allclose(pcd.point["normals"].numpy(), truth, atol=1e-5)


def test_orient_open3d_refuses_other_objects(cloud):
    with pytest.raises(TypeError, match="open3d.geometry.PointCloud"):
        orient_open3d(cloud[0])
    with pytest.raises(TypeError, match="open3d.geometry.PointCloud"):
        orient_open3d(trimesh.PointCloud(cloud[0]))


class BrokenPoints:
    points = object()  # np.asarray gives a 0-d object array
    normals = []


class RaisingPoints:
    class _Bad:
        def __array__(self, dtype=None, copy=None):
            raise RuntimeError("device memory")

    points = _Bad()
    normals = []


def test_bad_objects_raise_clear_errors(cloud):
    points, normals = cloud
    with pytest.raises((TypeError, ValueError), match="BrokenPoints.points"):
        as_points_and_normals(BrokenPoints())
    with pytest.raises(TypeError, match="cannot read .points of .*RaisingPoints.*device memory"):
        as_points_and_normals(RaisingPoints())
    flat = type("FlatCloud", (), {"points": np.zeros((4, 2)), "normals": []})()
    with pytest.raises(ValueError, match=r"FlatCloud\.points must have shape \(n, 3\), got shape \(4, 2\)"):
        as_points_and_normals(flat)
    with pytest.raises(ValueError, match="normals has 3 rows but points has 1500"):
        as_points_and_normals(points, normals[:3])
    with pytest.raises(ValueError, match="normals of .*FakePointCloud.points has 3 rows"):
        as_points_and_normals(FakePointCloud(points, normals[:3]))
    bad = points.copy()
    bad[7] = np.nan
    with pytest.raises(ValueError, match="the first is index 7"):
        as_points_and_normals(FakePointCloud(bad))
    with pytest.raises(TypeError, match="got None"):
        as_points_and_normals(None)
    with pytest.raises(TypeError):
        as_points_and_normals("points.ply")

"""The network's voxel grid (numba) against open3d's ``voxel_down_sample``: the same cells and
centroids, in first-occurrence order."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from relato_core.geometry import voxel
from relato_core.geometry.voxel import voxel_means


def open3d_grid(xyz: np.ndarray, size: float) -> np.ndarray:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    return np.asarray(cloud.voxel_down_sample(size).points)


def by_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def street(n: int, seed: int, dtype: type = np.float32) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = rng.uniform(1.0, 70.0, n)
    a = np.sort(rng.uniform(-np.pi, np.pi, n))  # firing order: consecutive points are close
    return np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-2.0, 4.0, n)].astype(dtype)


@pytest.mark.skipif(not voxel.HAVE_NUMBA, reason='numba is not installed')
@pytest.mark.parametrize(
    ('size', 'dtype'), [(0.3, np.float32), (0.5, np.float64), (2.0, np.float32)]
)
def test_the_cells_and_centroids_are_open3ds(size: float, dtype: type) -> None:
    xyz = street(30000, 1, dtype)
    got, want = voxel_means(xyz, size), open3d_grid(xyz, size)
    assert got.dtype == np.float64 and got.shape == want.shape
    np.testing.assert_array_equal(by_rows(got), by_rows(want))


def test_a_real_scan_gives_open3ds_grid(kitti00_seq: Path) -> None:
    scan = np.fromfile(sorted((kitti00_seq / 'velodyne').glob('*.bin'))[0], np.float32)
    xyz = scan.reshape(-1, 4)[:, :3]
    np.testing.assert_array_equal(by_rows(voxel_means(xyz, 0.3)), by_rows(open3d_grid(xyz, 0.3)))


@pytest.mark.skipif(not voxel.HAVE_NUMBA, reason='numba is not installed')
def test_cells_come_in_the_order_they_first_occur() -> None:
    xyz = np.array(
        [[5.0, 0.0, 0.0], [0.0, 0.0, 0.0], [5.1, 0.1, 0.0], [9.0, 9.0, 9.0], [0.1, 0.0, 0.0]]
    )
    got = voxel_means(xyz, 1.0)
    np.testing.assert_allclose(got, [[5.05, 0.05, 0.0], [0.05, 0.0, 0.0], [9.0, 9.0, 9.0]])


def test_no_grid_or_no_points_returns_the_points() -> None:
    xyz = street(10, 2)
    np.testing.assert_array_equal(voxel_means(xyz, 0.0), xyz.astype(np.float64))
    assert voxel_means(np.zeros((0, 3), np.float32), 0.3).shape == (0, 3)


def test_a_grid_too_fine_for_the_keys_falls_back_to_open3d() -> None:
    xyz = np.array([[0.0, 0.0, 0.0], [3.0e6, 0.0, 0.0], [0.0, 0.05, 0.0]])
    got = voxel_means(xyz, 0.1)  # 30 M cells along x: more than 21 bits
    np.testing.assert_array_equal(by_rows(got), by_rows(open3d_grid(xyz, 0.1)))


def test_without_numba_open3d_serves(monkeypatch) -> None:
    monkeypatch.setattr(voxel, 'HAVE_NUMBA', False)
    xyz = street(5000, 3)
    np.testing.assert_array_equal(voxel_means(xyz, 0.3), open3d_grid(xyz, 0.3))


def small_gicp_grid(xyz: np.ndarray, size: float) -> np.ndarray:
    import small_gicp

    pts = np.ascontiguousarray(xyz, dtype=np.float64)
    return small_gicp.voxelgrid_sampling(pts, size, num_threads=1).points()[:, :3]


@pytest.mark.skipif(not voxel.HAVE_NUMBA, reason='numba is not installed')
@pytest.mark.parametrize('size', [0.5, 1.0])
def test_origin_cells_and_centroids_are_small_gicps(size: float) -> None:
    xyz = street(30000, 4, np.float64) + np.array([-3.3, 7.1, 0.2])  # cells on both sides of 0
    got, want = voxel_means(xyz, size, origin=True), small_gicp_grid(xyz, size)
    assert got.shape == want.shape  # the same cells; the centroids to the last bit or two
    np.testing.assert_allclose(by_rows(got), by_rows(want), rtol=0.0, atol=1e-12)


def test_without_numba_small_gicp_serves_the_origin_grid(monkeypatch) -> None:
    monkeypatch.setattr(voxel, 'HAVE_NUMBA', False)
    xyz = street(5000, 5, np.float64)
    np.testing.assert_array_equal(voxel_means(xyz, 0.5, origin=True), small_gicp_grid(xyz, 0.5))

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


def numpy_grid(xyz: np.ndarray, size: float, origin: bool = False) -> np.ndarray:
    """Cell centroids the plain numpy way, written from the two libraries' documented grids:
    open3d's cells start half a cell below the cloud's minimum, small_gicp's at 0 (``origin``).
    Independent of both and of relato's kernel; centroids in lexicographic cell order."""
    xyz = np.asarray(xyz, dtype=np.float64)
    corner = 0.0 if origin else xyz.min(axis=0) - 0.5 * size
    keys = np.floor((xyz - corner) / size).astype(np.int64)
    _, cell = np.unique(keys, axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    count = np.bincount(cell)
    return np.stack([np.bincount(cell, xyz[:, k]) / count for k in range(3)], axis=1)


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
    xyz = np.array([[0.0, 0.0, 0.0], [3.0e6, 0.0, 0.0], [0.0, 0.03, 0.0]])
    got = voxel_means(xyz, 0.1)  # 30 M cells along x: more than 21 bits
    # by hand: the two points near 0 share a cell (cells start at -0.05), the far one its own
    want = [[0.0, 0.015, 0.0], [3.0e6, 0.0, 0.0]]
    np.testing.assert_allclose(by_rows(got), want, rtol=0.0, atol=1e-12)


def test_without_numba_open3d_serves(monkeypatch) -> None:
    monkeypatch.setattr(voxel, 'HAVE_NUMBA', False)
    xyz = street(5000, 3)
    got = voxel_means(xyz, 0.3)
    want = numpy_grid(xyz, 0.3)
    assert got.shape == want.shape
    np.testing.assert_allclose(by_rows(got), by_rows(want), rtol=0.0, atol=1e-9)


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
    xyz = street(5000, 5, np.float64) + np.array([-3.3, 7.1, 0.2])  # cells on both sides of 0
    got = voxel_means(xyz, 0.5, origin=True)
    want = numpy_grid(xyz, 0.5, origin=True)
    assert got.shape == want.shape
    np.testing.assert_allclose(by_rows(got), by_rows(want), rtol=0.0, atol=1e-9)


def test_the_numpy_reference_is_a_grid_of_its_own() -> None:
    """The reference above against centroids worked out by hand (so that the fallbacks are not
    checked against a second copy of a mistake)."""
    xyz = np.array([[0.1, 0.1, 0.1], [0.3, 0.1, 0.1], [1.5, 0.0, 0.0], [-0.2, 0.0, 0.0]])
    np.testing.assert_allclose(
        numpy_grid(xyz, 1.0, origin=True), [[-0.2, 0.0, 0.0], [0.2, 0.1, 0.1], [1.5, 0.0, 0.0]]
    )
    # open3d's grid starts at min - size / 2 = -0.7: -0.2 and 0.1 share [-0.7, 0.3), 0.3 not
    np.testing.assert_allclose(
        numpy_grid(xyz, 1.0), [[-0.05, 0.05, 0.05], [0.3, 0.1, 0.1], [1.5, 0.0, 0.0]]
    )

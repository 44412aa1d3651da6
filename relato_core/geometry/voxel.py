"""Voxel grids: open3d's ``voxel_down_sample`` cells (the network's) and small_gicp's
``voxelgrid_sampling`` ones (the tracker's), computed in one pass.

``PointCloud.voxel_down_sample(size)`` (open3d) puts each point in the cell
``floor((p - (min_bound - size / 2)) / size)`` and returns each occupied cell's centroid (float64
sums) in the order of its hash map. :func:`voxel_means` computes the same cells and the same
centroids (bit for bit, tested) with an open-addressing table in numba, in the order the cells
first occur in the input: for a scan in firing order, about 2.6x faster than open3d on a KITTI
scan (120 k points -> 20 k cells; one thread), which also spends ~1 ms converting the points.
The order is the only difference, and nothing downstream depends on it but which cells a
seeded random subset picks (an equally random subset). small_gicp's cells are
``floor(p / size)`` (its centroids to the last bit or two: another summation order; tested); its
own call takes ~12 ms on one thread for a KITTI scan at 0.5 m. Without numba, or for a grid
whose cells do not fit the 21-bit keys, the library's function serves.
"""

from __future__ import annotations

import numpy as np

from relato_core.jit import HAVE_NUMBA, njit

__all__ = ['voxel_means', 'HAVE_NUMBA']

_KEY_BITS = 21  # per axis: 2 M cells, e.g. 630 km at 0.3 m


@njit()
def _cells(
    xyz: np.ndarray, size: float, origin: bool
) -> tuple[np.ndarray, bool]:  # pragma: no cover
    """Centroids of the occupied cells of ``xyz (N, 3)`` (float32 or float64), ``(M, 3)``
    float64, in first-occurrence order, and True; ``(0, 3)`` and False when the cells along an
    axis do not fit the keys' bits. Cells: open3d's, or with ``origin`` small_gicp's
    (``floor(p / size)``)."""
    n = xyz.shape[0]
    lo0, lo1, lo2 = np.float64(xyz[0, 0]), np.float64(xyz[0, 1]), np.float64(xyz[0, 2])
    hi0, hi1, hi2 = lo0, lo1, lo2
    for i in range(1, n):
        x, y, z = np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), np.float64(xyz[i, 2])
        lo0, hi0 = min(lo0, x), max(hi0, x)
        lo1, hi1 = min(lo1, y), max(hi1, y)
        lo2, hi2 = min(lo2, z), max(hi2, z)
    if not max(hi0 - lo0, hi1 - lo1, hi2 - lo2) / size < 2**_KEY_BITS - 4:
        return np.empty((0, 3), np.float64), False
    half = 0.5 * size
    b0, b1, b2 = lo0 - half, lo1 - half, lo2 - half
    # origin: the cell floor(p / size), minus the lowest one's so that keys stay >= 0
    c0, c1, c2 = np.floor(lo0 / size), np.floor(lo1 / size), np.floor(lo2 / size)
    cap = 1
    while cap < 2 * n:
        cap *= 2
    mask = cap - 1
    table = np.full(cap, -1, np.int32)
    keys = np.empty(n, np.int64)
    sums = np.zeros((n, 3), np.float64)
    counts = np.zeros(n, np.int64)
    m = 0
    last_key = np.int64(-1)
    last = 0
    for i in range(n):
        x, y, z = np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), np.float64(xyz[i, 2])
        if origin:
            ix = np.int64(np.floor(x / size) - c0)
            iy = np.int64(np.floor(y / size) - c1)
            iz = np.int64(np.floor(z / size) - c2)
        else:
            ix = np.int64(np.floor((x - b0) / size))
            iy = np.int64(np.floor((y - b1) / size))
            iz = np.int64(np.floor((z - b2) / size))
        key = ix | (iy << 21) | (iz << 42)
        if key != last_key:  # consecutive points of a scan often share a cell
            slot = ((key * np.int64(-7046029254386353131)) >> np.int64(20)) & mask
            while True:
                v = table[slot]
                if v < 0:
                    table[slot] = m
                    keys[m] = key
                    last = m
                    m += 1
                    break
                if keys[v] == key:
                    last = v
                    break
                slot = (slot + 1) & mask
            last_key = key
        sums[last, 0] += x
        sums[last, 1] += y
        sums[last, 2] += z
        counts[last] += 1
    out = np.empty((m, 3), np.float64)
    for v in range(m):
        c = np.float64(counts[v])
        out[v, 0] = sums[v, 0] / c
        out[v, 1] = sums[v, 1] / c
        out[v, 2] = sums[v, 2] / c
    return out, True


def _open3d(xyz: np.ndarray, size: float) -> np.ndarray:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    return np.asarray(cloud.voxel_down_sample(size).points)


def _small_gicp(xyz: np.ndarray, size: float, threads: int) -> np.ndarray:
    import small_gicp

    pts = np.ascontiguousarray(xyz, dtype=np.float64)
    return small_gicp.voxelgrid_sampling(pts, size, num_threads=threads).points()[:, :3]


def voxel_means(
    xyz: np.ndarray, size: float, *, origin: bool = False, threads: int = 1
) -> np.ndarray:
    """A voxel grid of finite points ``xyz (N, 3)``: ``(M, 3)`` float64 cell centroids.

    Cells are open3d's ``voxel_down_sample(size)`` ones, or with ``origin`` small_gicp's
    ``voxelgrid_sampling(size)`` ones (``floor(p / size)``: the same cells wherever the scan
    lies). With numba, in first-occurrence order; without it (or for cells past the keys' bits)
    the library computes them, in its order (``threads``: small_gicp's). ``size <= 0`` or no
    points: the points as float64."""
    pts = np.asarray(xyz)
    if size <= 0.0 or len(pts) == 0:
        return pts[:, :3].astype(np.float64)
    pts = pts[:, :3]
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    if HAVE_NUMBA:
        out, fits = _cells(np.ascontiguousarray(pts), float(size), bool(origin))
        if fits:
            return out
    return _small_gicp(pts, size, threads) if origin else _open3d(pts, size)

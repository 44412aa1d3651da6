"""A raw LiDAR scan -> the network's input cloud and the classical refiner's cloud.

Drop non-finite and all-zero points, crop to ``[min_range, max_range]`` (3D distance from the
sensor), voxel-grid the rest, sample ``num_random`` points at random, then FPS to
``num_points`` (``preprocess.fps``: ``exact`` starts at the first of the random points,
``quick`` at a point fpsample's kd-tree picks: the same kind of sample, ~10x faster). A denser
cloud on a ``refine_voxel_size`` grid is kept for the refiner. Deterministic for a given
``rng``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from relato_core.config import PreprocessConfig
from relato_core.errors import DataError
from relato_core.geometry import farthest_point_sampling

__all__ = ['PreparedCloud', 'preprocess', 'valid_points']


@dataclass
class PreparedCloud:
    """A pre-processed scan.

    Attributes:
        net_points: ``(num_points, 3)`` float32, metres, FPS order (padded by repetition
            when fewer valid points exist).
        refine_points: ``(M, 3)`` float64 on the refiner's voxel grid.
        num_valid: points left after the finite/zero/range filters.
    """

    net_points: np.ndarray
    refine_points: np.ndarray
    num_valid: int


def valid_points(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """The finite, non-zero xyz of ``points (N, 3+)`` within the range band -> ``(M, 3)``."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f'a cloud must be (N, 3+), got {pts.shape}')
    xyz = pts[:, :3].astype(np.float32, copy=False)
    r2 = np.einsum('ij,ij->i', xyz, xyz)
    keep = np.isfinite(r2) & (r2 > 0.0) & (r2 >= min_range**2) & (r2 <= max_range**2)
    return xyz[keep]


def _voxel(xyz: np.ndarray, size: float) -> np.ndarray:
    if size <= 0.0 or len(xyz) == 0:
        return xyz.astype(np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    return np.asarray(cloud.voxel_down_sample(size).points)


def preprocess(
    points: np.ndarray, cfg: PreprocessConfig, rng: np.random.Generator | int | None = None
) -> PreparedCloud:
    """Prepares one scan.

    Args:
        points: ``(N, 3+)`` metres (extra columns ignored).
        cfg: the preprocess section.
        rng: random generator or seed (default ``cfg.seed``).

    Returns:
        The prepared cloud.

    Raises:
        DataError: malformed input or fewer than 3 valid points.
    """
    rng = np.random.default_rng(cfg.seed if rng is None else rng)
    xyz = valid_points(points, cfg.min_range, cfg.max_range)
    if len(xyz) < 3:
        raise DataError(f'only {len(xyz)} valid points after the range filter')
    fine = _voxel(xyz, cfg.voxel_size)
    grid = fine.astype(np.float32)
    if len(grid) > cfg.num_random:
        grid = grid[rng.choice(len(grid), cfg.num_random, replace=False)]
    if len(grid) >= cfg.num_points:
        backend = 'quick' if cfg.fps == 'quick' else 'native'
        net = grid[farthest_point_sampling(grid, cfg.num_points, start=0, backend=backend)]
    else:
        extra = rng.choice(len(grid), cfg.num_points - len(grid), replace=True)
        net = np.concatenate([grid, grid[extra]], axis=0)
    # The refiner's grid is built from the (smaller) network grid when it is the coarser one.
    coarser = 0.0 < cfg.voxel_size <= cfg.refine_voxel_size
    refine = _voxel(fine if coarser else xyz, cfg.refine_voxel_size)
    return PreparedCloud(np.ascontiguousarray(net, np.float32), refine, int(len(xyz)))

"""The one fitness score: the share of source points near the target, and their RMSE.

The pipeline ranks and verifies hypotheses with it; the lab scores the peers with it, so that
``success`` means the same thing for every method.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import small_gicp

from relato_core.geometry import apply_transform

__all__ = ['SCORE_POINTS', 'kd_tree', 'inlier_fitness', 'stride']

SCORE_POINTS = 6000  # at most this many source points (evenly strided) enter a score


def kd_tree(points: np.ndarray, threads: int = 1) -> Any:
    """A small_gicp KD-tree over ``(M, 3)`` points."""
    return small_gicp.KdTree(np.ascontiguousarray(points[:, :3], np.float64), num_threads=threads)


def inlier_fitness(
    points: np.ndarray, tree: Any, T: np.ndarray, distance: float, threads: int = 1
) -> tuple[float, float]:
    """Fitness and inlier RMSE of ``points`` moved by ``T`` against a target tree.

    Args:
        points: ``(N, 3)`` source points.
        tree: :func:`kd_tree` (or any small_gicp KD-tree) over the target.
        T: ``(4, 4)`` ``T_target_source``.
        distance: inlier distance (m).
        threads: search threads (the answer does not depend on them).

    Returns:
        ``(fitness, rmse)``: the share of points within ``distance`` of a target point and the
        RMSE of those distances (``inf`` when there is none).
    """
    if len(points) == 0:
        return 0.0, float('inf')
    moved = apply_transform(np.asarray(points, np.float64), np.asarray(T, np.float64))
    _, sq = tree.batch_knn_search(np.ascontiguousarray(moved), 1, num_threads=threads)
    d2 = sq[:, 0]
    inl = d2 <= distance**2
    if not inl.any():
        return 0.0, float('inf')
    return float(inl.mean()), float(np.sqrt(d2[inl].mean()))


def stride(points: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` rows of ``points``, evenly strided."""
    if len(points) <= n:
        return points
    return points[:: int(np.ceil(len(points) / n))]

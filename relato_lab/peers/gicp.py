"""Generalized ICP from identity (``small_gicp``), the fast modern local method.

Settings (small_gicp's README defaults for outdoor LiDAR): 0.25 m voxel grid, covariances from
10 neighbours, correspondences within 1.0 m, at most 30 Gauss-Newton iterations, 2 threads,
started from the identity.
"""

from __future__ import annotations

import numpy as np
import small_gicp

from relato_core.config import VerifyConfig
from relato_lab.peers.base import PairRegistrar

__all__ = ['SmallGICP']


class SmallGICP(PairRegistrar):
    """small_gicp GICP started from the identity."""

    name = 'gicp'

    def __init__(
        self,
        voxel: float = 0.25,
        num_neighbors: int = 10,
        max_correspondence: float = 1.0,
        max_iterations: int = 30,
        threads: int = 2,
        **kwargs: VerifyConfig | None,
    ) -> None:
        super().__init__(**kwargs)
        self.voxel = voxel
        self.num_neighbors = num_neighbors
        self.max_correspondence = max_correspondence
        self.max_iterations = max_iterations
        self.threads = threads

    def _align(self, source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        src, _ = small_gicp.preprocess_points(
            source, self.voxel, num_neighbors=self.num_neighbors, num_threads=self.threads
        )
        tgt, tree = small_gicp.preprocess_points(
            target, self.voxel, num_neighbors=self.num_neighbors, num_threads=self.threads
        )
        res = small_gicp.align(
            tgt,
            src,
            tree,
            np.eye(4),
            'GICP',
            max_correspondence_distance=self.max_correspondence,
            num_threads=self.threads,
            max_iterations=self.max_iterations,
        )
        return np.asarray(res.T_target_source), bool(res.converged)

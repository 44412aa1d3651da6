"""FPFH features + RANSAC + point-to-plane ICP (open3d), the classical global method.

Settings (open3d's global-registration tutorial, scaled to KITTI): 0.5 m voxel grid; normals
from radius 2 x voxel (30 neighbours); FPFH radius 5 x voxel (100 neighbours); mutual-filtered
feature correspondences; RANSAC on 3 points with the edge-length (0.9) and distance
(1.5 x voxel) checkers, point-to-point estimation, at most 100,000 iterations at 0.999
confidence; then point-to-plane ICP at 2 x voxel and 1 x voxel (30 iterations each). The FPFH,
RANSAC and ICP code is :mod:`relato_core.classical`, the same the pipeline runs.
"""

from __future__ import annotations

import numpy as np

from relato_core.classical import fpfh_cloud, ransac_fpfh, refine_point_to_plane
from relato_core.config import VerifyConfig
from relato_lab.peers.base import PairRegistrar

__all__ = ['FpfhRansac']


class FpfhRansac(PairRegistrar):
    """FPFH + RANSAC, then point-to-plane ICP."""

    name = 'fpfh_ransac'

    def __init__(
        self,
        voxel: float = 0.5,
        max_iterations: int = 100_000,
        confidence: float = 0.999,
        refine: bool = True,
        seed: int = 0,
        **kwargs: VerifyConfig | None,
    ) -> None:
        super().__init__(**kwargs)
        self.voxel = voxel
        self.max_iterations = max_iterations
        self.confidence = confidence
        self.refine = refine
        self.seed = seed

    def _align(self, source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        src, src_f = fpfh_cloud(source, self.voxel)
        tgt, tgt_f = fpfh_cloud(target, self.voxel)
        T, fit = ransac_fpfh(
            src, src_f, tgt, tgt_f, self.voxel, self.max_iterations, self.confidence, self.seed
        )
        if self.refine and fit > 0.0:
            T = refine_point_to_plane(src, tgt, T, (2.0 * self.voxel, self.voxel))
        return T, fit > 0.0

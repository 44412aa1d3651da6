"""Point-to-plane ICP from identity (open3d), the classic local method.

Settings (KITTI-like, as open3d's ICP tutorial scales them): 0.3 m voxel grid on both clouds,
target normals from a hybrid search (radius 1.0 m, 30 neighbours), correspondences within
1.0 m, at most 50 iterations, started from the identity (no prior).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from relato_core.classical import to_o3d
from relato_core.config import VerifyConfig
from relato_lab.peers.base import PairRegistrar

__all__ = ['PointToPlaneICP']

_reg = o3d.pipelines.registration


class PointToPlaneICP(PairRegistrar):
    """open3d point-to-plane ICP started from the identity."""

    name = 'icp'

    def __init__(
        self,
        voxel: float = 0.3,
        normal_radius: float = 1.0,
        max_correspondence: float = 1.0,
        max_iterations: int = 50,
        **kwargs: VerifyConfig | None,
    ) -> None:
        super().__init__(**kwargs)
        self.voxel = voxel
        self.normal_radius = normal_radius
        self.max_correspondence = max_correspondence
        self.max_iterations = max_iterations

    def _align(self, source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        src = to_o3d(source, self.voxel)
        tgt = to_o3d(target, self.voxel)
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(self.normal_radius, 30))
        res = _reg.registration_icp(
            src,
            tgt,
            self.max_correspondence,
            np.eye(4),
            _reg.TransformationEstimationPointToPlane(),
            _reg.ICPConvergenceCriteria(max_iteration=self.max_iterations),
        )
        return np.asarray(res.transformation), res.fitness > 0.0

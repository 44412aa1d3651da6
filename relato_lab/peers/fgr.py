"""Fast Global Registration on FPFH correspondences (open3d), without ICP.

Settings (open3d's FGR tutorial, scaled to KITTI): the same 0.5 m voxel grid and FPFH features
as :mod:`fpfh_ransac` (normal radius 2 x voxel, FPFH radius 5 x voxel), FGR's maximum
correspondence distance 0.5 x voxel, its defaults otherwise (division factor 1.4, 64
iterations, tuple test on).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from relato_core.classical import fpfh_cloud
from relato_core.config import VerifyConfig
from relato_lab.peers.base import PairRegistrar

__all__ = ['FastGlobalRegistration']

_reg = o3d.pipelines.registration


class FastGlobalRegistration(PairRegistrar):
    """open3d FGR (Zhou et al. 2016) on FPFH features."""

    name = 'fgr'

    def __init__(self, voxel: float = 0.5, **kwargs: VerifyConfig | None) -> None:
        super().__init__(**kwargs)
        self.voxel = voxel

    def _align(self, source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        src, src_f = fpfh_cloud(source, self.voxel)
        tgt, tgt_f = fpfh_cloud(target, self.voxel)
        res = _reg.registration_fgr_based_on_feature_matching(
            src,
            tgt,
            src_f,
            tgt_f,
            _reg.FastGlobalRegistrationOption(maximum_correspondence_distance=0.5 * self.voxel),
        )
        return np.asarray(res.transformation), res.fitness > 0.0

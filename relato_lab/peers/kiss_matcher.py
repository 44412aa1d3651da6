"""KISS-Matcher (Lim et al. 2025), the fast global-registration peer (PyPI ``kiss-matcher``).

Faster-PFH features, graph-theoretic outlier pruning (ROBIN) and a GNC-TLS solver, from no
prior. Settings: the package's own defaults for outdoor LiDAR scaled to KITTI: a 0.3 m voxel
grid (normal radius 3 x voxel, FPFH radius 5 x voxel), at most 5,000 correspondences; no ICP
after it (it is a global method, like FGR here).
"""

from __future__ import annotations

import numpy as np

from relato_core.config import VerifyConfig
from relato_core.geometry import make_transform
from relato_lab.peers.base import PairRegistrar

__all__ = ['KissMatcher']


class KissMatcher(PairRegistrar):
    """KISS-Matcher's ``estimate`` on the two clouds."""

    name = 'kiss_matcher'

    def __init__(self, voxel: float = 0.3, **kwargs: VerifyConfig | None) -> None:
        super().__init__(**kwargs)
        self.voxel = voxel

    def _align(self, source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        import kiss_matcher

        matcher = kiss_matcher.KISSMatcher(kiss_matcher.KISSMatcherConfig(self.voxel))
        sol = matcher.estimate(source.astype(np.float32), target.astype(np.float32))
        R = np.asarray(sol.rotation, np.float64)
        t = np.asarray(sol.translation, np.float64).reshape(3)
        return make_transform(R, t), bool(sol.valid)

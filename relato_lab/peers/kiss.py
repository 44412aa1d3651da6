"""KISS-ICP (Vizzo et al. 2023) used as a pair registrar.

The target is registered as the first frame (it builds the local map at the identity), the
source as the second; the second pose is ``T_target_source``. Settings: KISS-ICP's own KITTI
defaults (max range 100 m, min range 0 m, voxel = max range / 100 = 1.0 m, 20 points per voxel,
adaptive threshold starting at 2.0 m, min motion 0.1 m), with ``deskew=False`` because a pair
carries no per-point timestamps.

Timestamps must be an EMPTY array: with all-zero timestamps KISS-ICP's deskewing aborts the
whole process, so :meth:`KissICPPair._align` always passes ``np.array([])``.
"""

from __future__ import annotations

import numpy as np

from relato_core.config import VerifyConfig
from relato_lab.peers.base import PairRegistrar

__all__ = ['KissICPPair']


class KissICPPair(PairRegistrar):
    """A fresh KISS-ICP odometry run over the two frames ``target, source``."""

    name = 'kiss_icp'

    def __init__(
        self,
        max_range: float = 100.0,
        min_range: float = 0.0,
        voxel: float | None = None,
        threads: int = 2,
        **kwargs: VerifyConfig | None,
    ) -> None:
        super().__init__(**kwargs)
        self.max_range = max_range
        self.min_range = min_range
        self.voxel = voxel
        self.threads = threads

    def _align(self, source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        cfg = KISSConfig()
        cfg.data.max_range = self.max_range
        cfg.data.min_range = self.min_range
        cfg.data.deskew = False
        cfg.mapping.voxel_size = self.voxel or self.max_range / 100.0
        cfg.registration.max_num_threads = self.threads
        odom = KissICP(cfg)
        empty = np.array([], dtype=np.float64)  # never zeros: that aborts the process
        odom.register_frame(np.ascontiguousarray(target), empty)
        odom.register_frame(np.ascontiguousarray(source), empty)
        return np.array(odom.last_pose, dtype=np.float64), True

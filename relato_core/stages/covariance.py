"""Stage 6, covariance: the chosen hypothesis's information matrix and 6x6 covariance.

Point-to-plane Hessian and residual variance over the inliers at ``inlier_distance``, from the
target's plane normals, the same for either refiner (:mod:`relato_core.covariance` holds the
mathematics), times ``verify.covariance_scale`` (NEES-calibrated by
``tools/calibrate_covariance.py``: the raw ``s^2 H^-1`` is over-confident).
"""

from __future__ import annotations

import numpy as np

from relato_core import covariance as cov
from relato_core.config import RelatoConfig, VerifyConfig
from relato_core.geometry import apply_transform
from relato_core.stage_registry import reads
from relato_core.stages.hypotheses import Hypothesis
from relato_core.stages.prepare import Cloud

__all__ = ['Covariance', 'get_covariance']


class Covariance:
    """Fills ``h.hessian``/``h.residual_variance`` and returns the ``(6, 6)`` covariance."""

    def __init__(self, config: VerifyConfig, threads: int) -> None:
        self.inlier_distance = config.inlier_distance
        self.scale = config.covariance_scale
        self.threads = threads

    def __call__(self, h: Hypothesis, src: Cloud, tgt: Cloud) -> np.ndarray:
        if tgt.usable:
            self._information(h, src, tgt)
        if h.hessian is None:
            return np.eye(6) * cov.UNKNOWN_COVARIANCE
        return cov.covariance_from_hessian(h.hessian, h.residual_variance * self.scale)

    def _information(self, h: Hypothesis, src: Cloud, tgt: Cloud) -> None:
        T = h.transform
        moved = np.ascontiguousarray(apply_transform(src.points, T))
        idx, sq = tgt.tree.batch_knn_search(moved, 1, num_threads=self.threads)
        inl = sq[:, 0] <= self.inlier_distance**2
        if inl.sum() <= 6:
            return
        j = idx[inl, 0].astype(np.int64)
        normals = tgt.gicp.normals()[j, :3]
        r = np.einsum('ij,ij->i', moved[inl] - tgt.points[j], normals)
        h.hessian = cov.point_to_plane_hessian(src.points[inl], normals, T)
        h.residual_variance = float(np.sum(r**2) / max(len(r) - 6, 1))


@reads('verify', 'pipeline')
def get_covariance(config: RelatoConfig) -> Covariance:
    """The covariance stage (``verify.inlier_distance``, ``covariance_scale``; its threads)."""
    return Covariance(config.verify, config.pipeline.threads)

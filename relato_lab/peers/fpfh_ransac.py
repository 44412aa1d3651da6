"""FPFH features + RANSAC + point-to-plane ICP (open3d), the classical global method.

Settings (open3d's global-registration tutorial, scaled to KITTI): 0.5 m voxel grid; normals
from radius 2 x voxel (30 neighbours); FPFH radius 5 x voxel (100 neighbours); mutual-filtered
feature correspondences; RANSAC on 3 points with the edge-length (0.9) and distance
(1.5 x voxel) checkers, point-to-point estimation, at most 100,000 iterations at 0.999
confidence; then point-to-plane ICP at 2 x voxel and 1 x voxel (30 iterations each).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from relato_core.baselines.base import PairRegistrar
from relato_core.baselines.icp import to_o3d

__all__ = ['FpfhRansac', 'fpfh_cloud', 'ransac_fpfh', 'refine_point_to_plane']

_reg = o3d.pipelines.registration


def fpfh_cloud(
    points: np.ndarray, voxel: float, downsample: bool = True
) -> tuple[o3d.geometry.PointCloud, o3d.pipelines.registration.Feature]:
    """Voxelised cloud with normals and its FPFH features.

    Args:
        points: ``(N, 3)`` cloud (m).
        voxel: voxel size (m); normal radius 2x, FPFH radius 5x.
        downsample: ``False`` when ``points`` already lie on that grid.

    Returns:
        ``(cloud, features)``.
    """
    cloud = to_o3d(points, voxel if downsample else 0.0)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel, max_nn=30))
    feats = _reg.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
    )
    return cloud, feats


def ransac_fpfh(
    src: o3d.geometry.PointCloud,
    src_feat: o3d.pipelines.registration.Feature,
    tgt: o3d.geometry.PointCloud,
    tgt_feat: o3d.pipelines.registration.Feature,
    voxel: float,
    max_iterations: int = 100_000,
    confidence: float = 0.999,
    seed: int = 0,
) -> tuple[np.ndarray, float]:
    """RANSAC over mutual FPFH correspondences: ``(T_target_source, RANSAC fitness)``."""
    o3d.utility.random.seed(seed)
    dist = 1.5 * voxel
    res = _reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        src_feat,
        tgt_feat,
        True,
        dist,
        _reg.TransformationEstimationPointToPoint(False),
        3,
        [
            _reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            _reg.CorrespondenceCheckerBasedOnDistance(dist),
        ],
        _reg.RANSACConvergenceCriteria(max_iterations, confidence),
    )
    return np.asarray(res.transformation), float(res.fitness)


def refine_point_to_plane(
    src: o3d.geometry.PointCloud,
    tgt: o3d.geometry.PointCloud,
    init: np.ndarray,
    distances: tuple[float, ...],
    max_iterations: int = 30,
) -> np.ndarray:
    """Point-to-plane ICP over a coarse-to-fine schedule of correspondence distances.

    ``tgt`` must carry normals.
    """
    T = np.asarray(init, dtype=np.float64)
    for d in distances:
        res = _reg.registration_icp(
            src,
            tgt,
            d,
            T,
            _reg.TransformationEstimationPointToPlane(),
            _reg.ICPConvergenceCriteria(max_iteration=max_iterations),
        )
        T = np.asarray(res.transformation)
    return T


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
        **kwargs: float,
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

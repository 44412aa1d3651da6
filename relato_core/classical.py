"""The classical building blocks on open3d, one implementation each, shared by the pipeline's
FPFH coarse and fallback stages, its point-to-plane refiner and the lab's peers.

FPFH settings (open3d's global-registration tutorial, scaled to KITTI): normals from radius
2 x voxel (30 neighbours); FPFH radius 5 x voxel (100 neighbours); mutual-filtered feature
correspondences; RANSAC on 3 points with the edge-length (0.9) and distance (1.5 x voxel)
checkers, point-to-point estimation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import open3d as o3d

__all__ = ['to_o3d', 'fpfh_cloud', 'ransac_fpfh', 'refine_point_to_plane']

_reg = o3d.pipelines.registration


def to_o3d(points: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    """An open3d cloud of ``(N, 3)`` points, voxelised when ``voxel > 0``."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3]))
    return cloud.voxel_down_sample(voxel) if voxel > 0 else cloud


def fpfh_cloud(
    points: np.ndarray, voxel: float, downsample: bool = True
) -> tuple[o3d.geometry.PointCloud, Any]:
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
    src_feat: Any,
    tgt: o3d.geometry.PointCloud,
    tgt_feat: Any,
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

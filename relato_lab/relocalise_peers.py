"""The peers of ``relato benchmark-relocalise``: ``call(points) -> (T_map_sensor, claimed)``.

* ``fpfh_retrieved``: FPFH + RANSAC + point-to-plane ICP (relato_core.classical, the settings of
  relato_lab.peers.fpfh_ransac, 0.5 m) against the map within 60 m of the keyframe that Scan
  Context retrieves first;
* ``fpfh_map``: the same against the whole map on a 1 m grid (the map's features computed once,
  before the timing, as a map-based method would store them);
* ``kiss_matcher``: KISS-Matcher (PyPI) against the retrieved part of the map;
* ``sc_icp``: Scan Context's first keyframe and yaw, then GICP against the map.

A peer claims its answer when the shared check passes: the share of its scan's points (0.5 m
grid) within ``verify.inlier_distance`` of the map at least ``verify.min_fitness`` and their
RMSE at most ``verify.max_inlier_rmse`` (relato_lab.peers.base), fitness alone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import small_gicp

from relato_core.classical import fpfh_cloud, ransac_fpfh, refine_point_to_plane
from relato_core.config import VerifyConfig
from relato_core.fitness import inlier_fitness, kd_tree
from relato_core.geometry.voxel import voxel_means
from relato_core.localisation import MapData, Relocaliser
from relato_lab.peers.base import as_xyz

__all__ = ['make_peer']

_CROP = 60.0  # m around the retrieved keyframe
Peer = Callable[[np.ndarray], tuple[np.ndarray, bool]]


class _MapCheck:
    """The shared claim check against the whole map."""

    def __init__(self, data: MapData, verify: VerifyConfig) -> None:
        self.map = np.asarray(data.map_points, np.float64)
        self.tree = kd_tree(self.map)
        self.verify = verify

    def __call__(self, scan: np.ndarray, T: np.ndarray) -> bool:
        fit, rmse = inlier_fitness(scan, self.tree, T, self.verify.inlier_distance)
        return bool(fit >= self.verify.min_fitness and rmse <= self.verify.max_inlier_rmse)

    def crop(self, centre: np.ndarray) -> np.ndarray:
        near = np.linalg.norm(self.map[:, :2] - centre[:2], axis=1) < _CROP
        return self.map[near]


def _top(reloc: Relocaliser, scan: np.ndarray) -> tuple[int, np.ndarray]:
    """Scan Context's first keyframe and its yaw guess ``T_kf_sensor``."""
    kf, guess = reloc.retrieve(scan)[0]
    return kf, guess


def _fpfh_retrieved(data: MapData, reloc: Relocaliser, check: _MapCheck) -> Peer:
    def call(points: np.ndarray) -> tuple[np.ndarray, bool]:
        scan = _clean(points)
        kf, _ = _top(reloc, points)
        target = check.crop(data.kf_poses[kf][:3, 3])
        T = _fpfh(scan, target, 0.5, fpfh_cloud(target, 0.5))
        return T, check(voxel_means(scan, 0.5), T)

    return call


def _fpfh_map(data: MapData, reloc: Relocaliser, check: _MapCheck) -> Peer:
    features = fpfh_cloud(check.map, 1.0)  # once, outside the timing

    def call(points: np.ndarray) -> tuple[np.ndarray, bool]:
        scan = _clean(points)
        T = _fpfh(scan, check.map, 1.0, features)
        return T, check(voxel_means(scan, 0.5), T)

    return call


def _kiss_matcher(data: MapData, reloc: Relocaliser, check: _MapCheck) -> Peer | None:
    try:
        import kiss_matcher  # noqa: F401

        from relato_lab.peers.kiss_matcher import KissMatcher
    except ImportError:
        return None
    matcher = KissMatcher()

    def call(points: np.ndarray) -> tuple[np.ndarray, bool]:
        scan = _clean(points)
        kf, _ = _top(reloc, points)
        target = check.crop(data.kf_poses[kf][:3, 3])
        T = matcher._align(scan, target)[0]
        return T, check(voxel_means(scan, 0.5), T)

    return call


def _sc_icp(data: MapData, reloc: Relocaliser, check: _MapCheck) -> Peer:
    cloud = small_gicp.PointCloud(check.map)
    tree = small_gicp.KdTree(cloud)
    small_gicp.estimate_covariances(cloud, tree, 10)

    def call(points: np.ndarray) -> tuple[np.ndarray, bool]:
        scan = voxel_means(_clean(points), 0.5)
        kf, guess = _top(reloc, points)
        T = data.kf_poses[kf] @ guess
        src = small_gicp.PointCloud(np.ascontiguousarray(scan))
        src_tree = small_gicp.KdTree(src)
        small_gicp.estimate_covariances(src, src_tree, 10)
        for dist in (3.0, 1.0):
            res = small_gicp.align(cloud, src, tree, T, 'GICP', max_correspondence_distance=dist)
            T = np.asarray(res.T_target_source)
        return T, check(scan, T)

    return call


def make_peer(name: str, data: MapData, reloc: Relocaliser) -> Peer | None:
    """The peer ``name`` on ``data`` (``None``: its package is not installed)."""
    check = _MapCheck(data, reloc.config.verify)
    makers: dict[str, Callable[..., Any]] = {
        'fpfh_retrieved': _fpfh_retrieved,
        'fpfh_map': _fpfh_map,
        'kiss_matcher': _kiss_matcher,
        'sc_icp': _sc_icp,
    }
    return makers[name](data, reloc, check)


def _clean(points: np.ndarray) -> np.ndarray:
    xyz = as_xyz(points)
    r = np.linalg.norm(xyz, axis=1)
    return xyz[(r > 2.0) & (r < 60.0)]


def _fpfh(scan: np.ndarray, target: np.ndarray, voxel: float, features: Any) -> np.ndarray:
    src, src_f = fpfh_cloud(scan, voxel)
    tgt, tgt_f = features
    T, fit = ransac_fpfh(src, src_f, tgt, tgt_f, voxel)
    if fit > 0.0:
        T = refine_point_to_plane(src, tgt, T, (2.0 * voxel, voxel))
    return T

"""Message assembly of the node: odometry and pose messages, the service's response.

Pure functions of core results and the node config; the node only publishes what they build.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry

from relato_core.config import NodeConfig
from relato_ros.diagnostics import timing
from relato_ros.transforms_msg import (
    make_transform_stamped,
    matrix_to_pose_msg,
    matrix_to_transform_msg,
)

__all__ = ['odometry_msgs', 'fill_register_response']


def odometry_msgs(
    base: Any, stamp: Any, node_cfg: NodeConfig
) -> tuple[Odometry, TransformStamped]:
    """``nav_msgs/Odometry`` and the same pose as a ``TransformStamped`` (odom -> base).

    Args:
        base: the update in the base frame (:func:`relato_core.odometry.to_base_frame`).
        stamp: ``builtin_interfaces/Time`` of the scan.
        node_cfg: ``odom_frame`` and ``base_frame``.
    """
    odom = Odometry()
    odom.header.stamp = stamp
    odom.header.frame_id = node_cfg.odom_frame
    odom.child_frame_id = node_cfg.base_frame
    odom.pose.pose = matrix_to_pose_msg(base.pose)
    odom.pose.covariance = base.covariance.reshape(-1).tolist()
    tw = base.twist
    odom.twist.twist.linear.x, odom.twist.twist.linear.y, odom.twist.twist.linear.z = (
        float(tw[0]), float(tw[1]), float(tw[2]))  # fmt: skip
    odom.twist.twist.angular.x, odom.twist.twist.angular.y, odom.twist.twist.angular.z = (
        float(tw[3]), float(tw[4]), float(tw[5]))  # fmt: skip
    odom.twist.covariance = base.twist_covariance.reshape(-1).tolist()
    pose = make_transform_stamped(base.pose, stamp, node_cfg.odom_frame, node_cfg.base_frame)
    return odom, pose


def fill_register_response(response: Any, result: Any) -> Any:
    """Fills a ``RegisterClouds`` response from a :class:`RegistrationResult`."""
    T = np.asarray(result.transform, dtype=np.float64)
    response.success = bool(result.success) and bool(np.all(np.isfinite(T)))
    response.message = 'ok' if response.success else str(result.message or 'failed')
    if np.all(np.isfinite(T)):
        response.transform.transform = matrix_to_transform_msg(T)
    response.fitness = float(result.fitness)
    response.inlier_rmse = float(result.inlier_rmse)
    cov = np.asarray(result.covariance, dtype=np.float64).reshape(-1)
    if cov.size == 36 and np.all(np.isfinite(cov)):
        response.covariance = cov.tolist()
    timings = getattr(result, 'timings', {})
    response.preprocess_ms = timing(timings, 'preprocess')
    response.network_ms = timing(timings, 'network', 'coarse')
    response.refine_ms = timing(timings, 'refine')
    response.total_ms = timing(timings, 'total')
    return response

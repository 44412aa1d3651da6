"""Message assembly of the node: a scan's outgoing messages, the service's response.

Pure functions of core results and the node config; the node only publishes what they build.
:func:`scan_messages` builds all that one odometry update sends (``odom``, ``transform``, TF,
``relative_transform``) from one base-frame result.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry

from relato_core.config import NodeConfig
from relato_core.odometry import OdometryUpdate, Status, to_base_frame
from relato_core.pointcloud2 import ns_to_stamp
from relato_ros.diagnostics import timing
from relato_ros.transforms_msg import (
    make_transform_stamped,
    matrix_to_pose_msg,
    matrix_to_transform_msg,
)

__all__ = [
    'ScanMessages',
    'fill_register_response',
    'odometry_msgs',
    'odometry_transform',
    'scan_messages',
]


@dataclass
class ScanMessages:
    """What the node publishes for one odometry update.

    Attributes:
        T_odom_base: ``(4, 4)`` the base's pose (the pose of ``odom``).
        odom: ``nav_msgs/Odometry`` for ``odom``.
        pose: the same pose as a ``TransformStamped``, for ``transform``.
        tf: the TF of the odometry (:func:`odometry_transform`); None without
            ``node.publish_tf``.
        relative: the scan in the previous scan's frame, for ``relative_transform``; None unless
            the scan was registered onto a previous one (status ``ok``).
    """

    T_odom_base: np.ndarray
    odom: Odometry
    pose: TransformStamped
    tf: TransformStamped | None
    relative: TransformStamped | None


def scan_messages(
    update: OdometryUpdate, T_base_sensor: np.ndarray, node_cfg: NodeConfig
) -> ScanMessages:
    """The messages of one publishable update, all from its one base-frame expression.

    Args:
        update: from ``TrackingOdometry.process`` (sensor frame, ``publishable``).
        T_base_sensor: ``(4, 4)`` the mounting of the update's frame.
        node_cfg: frames, ``publish_tf``, ``invert_tf``.
    """
    base = to_base_frame(update, T_base_sensor)
    stamp = ns_to_stamp(update.stamp_ns, Time)
    odom, pose = odometry_msgs(base, stamp, node_cfg)
    tf = odometry_transform(base.pose, stamp, node_cfg) if node_cfg.publish_tf else None
    relative = None
    if update.status is Status.OK and update.prev_frame_id is not None:
        relative = make_transform_stamped(
            update.increment, stamp, update.prev_frame_id, update.frame_id
        )
    return ScanMessages(base.pose, odom, pose, tf, relative)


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


def odometry_transform(T_odom_base: np.ndarray, stamp: Any, cfg: NodeConfig) -> Any:
    """The ``TransformStamped`` for TF of one odometry: ``odom -> base``, or its inverse.

    Args:
        T_odom_base: ``(4, 4)`` pose of the base in the odom frame (the pose on ``odom``).
        stamp: ``builtin_interfaces/Time`` of the scan.
        cfg: ``node`` section (frames, ``invert_tf``).
    """
    if cfg.invert_tf:
        T_base_odom = np.linalg.inv(np.asarray(T_odom_base, np.float64))
        return make_transform_stamped(T_base_odom, stamp, cfg.base_frame, cfg.odom_frame)
    return make_transform_stamped(T_odom_base, stamp, cfg.odom_frame, cfg.base_frame)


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

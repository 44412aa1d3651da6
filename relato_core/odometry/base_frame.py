"""A sensor-frame odometry update expressed for the vehicle's base the sensor is mounted on.

Poses are of the sensor (``odom`` is the sensor's frame at the first scan); the ROS node turns
them into poses of the base with :func:`to_base_frame`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relato_core.geometry.se3 import adjoint, rigid_inverse
from relato_core.odometry.covariance import symmetric
from relato_core.odometry.updates import OdometryUpdate

__all__ = ['BaseOdometry', 'to_base_frame']


@dataclass
class BaseOdometry:
    """An update expressed for the vehicle's base frame (see :func:`to_base_frame`).

    Attributes:
        pose: ``(4, 4)`` T_odom_base.
        increment: ``(4, 4)`` T_baseprev_basecurr.
        twist: ``(6,)`` body twist of the base in the base frame.
        covariance: ``(6, 6)`` pose covariance in the base frame.
        twist_covariance: ``(6, 6)`` covariance of ``twist``.
    """

    pose: np.ndarray
    increment: np.ndarray
    twist: np.ndarray
    covariance: np.ndarray
    twist_covariance: np.ndarray


def to_base_frame(update: OdometryUpdate, T_base_sensor: np.ndarray) -> BaseOdometry:
    """Expresses a sensor-frame update for the base the sensor is mounted on.

    The odom frame is the base's frame at the first scan, so with ``E = T_base_sensor``:
    ``T_odom_base = E @ T_odom_sensor @ inv(E)``, the increment likewise, twists and
    covariances through the adjoint of ``E``.

    Args:
        update: from ``TrackingOdometry.process``.
        T_base_sensor: ``(4, 4)`` the sensor's pose in the base frame (mounting).

    Returns:
        The base-frame pose, increment, twist and covariances.
    """
    E = np.asarray(T_base_sensor, dtype=np.float64)
    E_inv = rigid_inverse(E)
    A = adjoint(E)
    cov = A @ update.covariance @ A.T
    twist = A @ update.twist
    dt = update.dt
    twist_cov = cov / (dt * dt) if dt > 0 else cov * 0.0 + np.diag([1e6] * 6)
    return BaseOdometry(
        pose=E @ update.pose @ E_inv,
        increment=E @ update.increment @ E_inv,
        twist=twist,
        covariance=symmetric(cov),
        twist_covariance=symmetric(twist_cov),
    )

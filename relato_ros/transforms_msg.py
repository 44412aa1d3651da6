"""numpy ``(4, 4)`` transforms <-> geometry_msgs (Transform, Pose, TransformStamped).

The geometry_msgs classes are imported lazily, so importing this module needs no ROS.
Quaternions are ROS order ``(x, y, z, w)`` (``relato_core.geometry.transforms``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from relato_core.errors import DataError
from relato_core.geometry.transforms import matrix_from_quaternion, quaternion_from_matrix

__all__ = [
    'matrix_to_transform_msg',
    'matrix_to_pose_msg',
    'transform_msg_to_matrix',
    'make_transform_stamped',
]


def matrix_to_transform_msg(T: np.ndarray) -> Any:
    """A ``geometry_msgs/Transform`` of ``T`` ``(4, 4)``."""
    from geometry_msgs.msg import Quaternion, Transform, Vector3

    T = np.asarray(T, dtype=np.float64)
    x, y, z, w = (float(v) for v in quaternion_from_matrix(T[:3, :3]))
    tx, ty, tz = (float(v) for v in T[:3, 3])
    return Transform(
        translation=Vector3(x=tx, y=ty, z=tz), rotation=Quaternion(x=x, y=y, z=z, w=w)
    )


def matrix_to_pose_msg(T: np.ndarray) -> Any:
    """A ``geometry_msgs/Pose`` of ``T`` ``(4, 4)``."""
    from geometry_msgs.msg import Point, Pose, Quaternion

    T = np.asarray(T, dtype=np.float64)
    x, y, z, w = (float(v) for v in quaternion_from_matrix(T[:3, :3]))
    tx, ty, tz = (float(v) for v in T[:3, 3])
    return Pose(position=Point(x=tx, y=ty, z=tz), orientation=Quaternion(x=x, y=y, z=z, w=w))


def transform_msg_to_matrix(msg: Any, unit_tolerance: float | None = None) -> np.ndarray:
    """``(4, 4)`` float64 of a ``geometry_msgs/Transform`` (or anything with its fields).

    Args:
        msg: the Transform.
        unit_tolerance: when given, a quaternion whose norm differs from 1 by more than this
            is refused (tf2 refuses beyond 0.01); otherwise any non-zero one is normalised.

    Raises:
        DataError: a zero, non-unit (see ``unit_tolerance``) or non-finite quaternion, or a
            non-finite translation.
    """
    t = msg.translation
    q = msg.rotation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    trans = np.array([t.x, t.y, t.z], dtype=np.float64)
    if not (np.all(np.isfinite(quat)) and np.all(np.isfinite(trans))):
        raise DataError('transform has non-finite values')
    norm = float(np.linalg.norm(quat))
    if norm < 1e-9:
        raise DataError('transform has a zero quaternion')
    if unit_tolerance is not None and abs(norm - 1.0) > unit_tolerance:
        raise DataError(f'transform quaternion is not unit (|q| = {norm:.4g})')
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion(quat)
    T[:3, 3] = trans
    return T


def make_transform_stamped(T: np.ndarray, stamp: Any, frame_id: str, child_frame_id: str) -> Any:
    """A ``geometry_msgs/TransformStamped``: ``T`` maps ``child_frame_id`` into ``frame_id``."""
    from geometry_msgs.msg import TransformStamped

    msg = TransformStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    msg.transform = matrix_to_transform_msg(T)
    return msg

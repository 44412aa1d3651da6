"""PointCloud2 <-> numpy for the node: rclpy's classes given to ``relato_core.pointcloud2``.

The conversion itself is ROS-free (``relato_core.pointcloud2``: reading is duck-typed, writing
builds the classes it is given). This module is the ROS side: :func:`ros_types` are rclpy's
classes (imported on first use, so that importing this module loads no ROS package), and
:func:`numpy_to_cloud` / :func:`ns_to_stamp` build rclpy messages with them. The bag side
passes a rosbags typestore's ``types`` to ``relato_core.pointcloud2.numpy_to_cloud`` instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache
from typing import Any

import numpy as np

from relato_core import pointcloud2 as _core
from relato_core.pointcloud2 import (
    DATATYPES,
    INTENSITY_NAMES,
    MAX_FIELDS,
    MAX_POINT_STEP,
    MESSAGE_TYPES,
    TIME_FIELDS,
    Cloud,
    CloudFormatError,
    TimeField,
    cloud_to_numpy,
    stamp_to_ns,
)

__all__ = [
    'DATATYPES',
    'INTENSITY_NAMES',
    'MAX_FIELDS',
    'MAX_POINT_STEP',
    'MESSAGE_TYPES',
    'TIME_FIELDS',
    'Cloud',
    'CloudFormatError',
    'TimeField',
    'cloud_to_numpy',
    'ns_to_stamp',
    'numpy_to_cloud',
    'ros_types',
    'stamp_to_ns',
]


@lru_cache(maxsize=1)
def ros_types() -> Mapping[str, type]:
    """rclpy's PointCloud2, PointField, Header and Time, by ROS type name (``MESSAGE_TYPES``)."""
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    return dict(zip(MESSAGE_TYPES, (PointCloud2, PointField, Header, Time), strict=True))


def ns_to_stamp(ns: int, time_type: type | None = None) -> Any:
    """A ``builtin_interfaces/Time`` of ``ns`` nanoseconds: rclpy's, or of ``time_type``."""
    if time_type is None:
        time_type = ros_types()['builtin_interfaces/msg/Time']
    return _core.ns_to_stamp(ns, time_type)


def numpy_to_cloud(
    xyz: np.ndarray,
    intensity: np.ndarray | None = None,
    *,
    frame_id: str,
    stamp_ns: int,
    types: Mapping[str, type] | None = None,
) -> Any:
    """``relato_core.pointcloud2.numpy_to_cloud`` building rclpy messages unless given ``types``.

    Args:
        xyz: ``(N, 3)`` points.
        intensity: ``(N,)`` or None.
        frame_id: ``header.frame_id``.
        stamp_ns: ``header.stamp`` in nanoseconds.
        types: other message classes by ROS type name (a rosbags typestore's ``types``).

    Raises:
        CloudFormatError: ``xyz`` is not ``(N, 3)`` or ``intensity`` not ``(N,)``.
    """
    return _core.numpy_to_cloud(
        xyz, intensity, frame_id=frame_id, stamp_ns=stamp_ns, types=types or ros_types()
    )

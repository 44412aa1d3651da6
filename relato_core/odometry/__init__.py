"""relato_core.odometry: LiDAR odometry by tracking against a local map (no ROS).

One module per concept:

* :mod:`~relato_core.odometry.tracking`: :class:`TrackingOdometry`, the state machine (predict,
  track, the global path, failures) and its factory :func:`get_odometry`; the input check of
  a scan (:func:`usable_points`);
* :mod:`~relato_core.odometry.local_map`: :class:`LocalMapTracker`, scan-to-local-map VGICP and
  its verification (:func:`get_tracking`), with its adaptive correspondence distance
  (:class:`AdaptiveThreshold`);
* :mod:`~relato_core.odometry.crosscheck`: :class:`CrossChecker`, the global re-check of
  tracked scans off the scan path (:func:`get_crosscheck`);
* :mod:`~relato_core.odometry.updates`: what it answers (:class:`Status`, :class:`Path`,
  :class:`OdometryUpdate`, :class:`TrackedUpdate`, built by :func:`tracked_update`);
* :mod:`~relato_core.odometry.checks`: the registrar's floor of points, trusted registrations;
* :mod:`~relato_core.odometry.covariance`: the origin's, the fallback, cleaning;
* :mod:`~relato_core.odometry.base_frame`: :func:`to_base_frame` (sensor -> vehicle base).

The SE(3) twist algebra it integrates with is :mod:`relato_core.geometry.se3`; each scan is
motion-compensated by the stage of :mod:`relato_core.stages.deskew`.

Example:
    >>> odom = get_odometry(cfg, Registrar(global_config(cfg)), None)  # doctest: +SKIP
    >>> update = odom.process(points, stamp_ns, 'velodyne')  # doctest: +SKIP
    >>> update.status, update.pose[:3, 3]  # doctest: +SKIP
"""

from relato_core.odometry.base_frame import BaseOdometry, to_base_frame
from relato_core.odometry.checks import resolve_min_points, trusted
from relato_core.odometry.crosscheck import (
    CrossCheck,
    CrossChecker,
    crosscheck_config,
    get_crosscheck,
)
from relato_core.odometry.local_map import (
    AdaptiveThreshold,
    LocalMapTracker,
    TrackResult,
    TrackScan,
    get_tracking,
)
from relato_core.odometry.tracking import (
    TrackingOdometry,
    get_odometry,
    global_config,
    usable_points,
)
from relato_core.odometry.updates import OdometryUpdate, Path, Status, TrackedUpdate

__all__ = [
    'AdaptiveThreshold',
    'BaseOdometry',
    'CrossCheck',
    'CrossChecker',
    'LocalMapTracker',
    'OdometryUpdate',
    'Path',
    'Status',
    'TrackResult',
    'TrackScan',
    'TrackedUpdate',
    'TrackingOdometry',
    'crosscheck_config',
    'get_crosscheck',
    'get_odometry',
    'get_tracking',
    'global_config',
    'resolve_min_points',
    'to_base_frame',
    'trusted',
    'usable_points',
]

"""The node's localisation in a saved map (``map.path``): ``map -> odom``, ``pose``, a service.

With a map, the node places its scans in it (relato_core.localisation.Relocaliser: any yaw, no
guess) on a thread of its own, so the odometry never waits for it:

* when it starts (``map.relocalise_on_start``: the latest scan, again and again until one
  verifies), after a ``reset`` and after a tracking loss (the odometry replaced its reference);
* on ``/initialpose`` (RViz's 2D pose estimate, ``PoseWithCovarianceStamped`` of the base in
  ``map.frame``): a hint, tried first and verified as any answer, never taken as it is;
* on the ``relocalise`` service (``relato_interfaces/srv/Relocalise``): an empty cloud places the
  latest scan (and updates ``map -> odom``); a given cloud is placed and answered only.

A verified answer fixes ``T_map_odom = T_map_base @ inv(T_odom_base)`` for the scan it placed;
with each later odometry the node publishes ``map.frame -> node.odom_frame`` on ``/tf`` (REP
105: odom stays continuous, the correction lives in map -> odom) and the base's pose in the map
on ``pose``. ``/diagnostics`` counts ``map_relocalise_tried / _verified / _refused``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup

from relato_core.config import RelatoConfig
from relato_core.errors import RelatoError
from relato_core.odometry import OdometryUpdate, Status
from relato_ros.pointcloud import cloud_to_numpy, ns_to_stamp
from relato_ros.transforms_msg import (
    make_transform_stamped,
    matrix_to_pose_msg,
    transform_msg_to_matrix,
)

__all__ = ['MapLocalisation']


@dataclass
class _Scan:
    xyz: np.ndarray
    T_odom_base: np.ndarray
    T_base_sensor: np.ndarray
    stamp_ns: int
    epoch: int


class MapLocalisation:
    """The map side of the node (nothing happens without ``map.path``).

    Args:
        node: the rclpy node (publishers, service, subscription and TF are made on it).
        config: the node's config.
        network: the registrar's network, shared.
        tf: the node's :class:`~relato_ros.tf.NodeTf`.
        extrinsic: ``frame_id -> T_base_sensor`` (the node's mounting lookup).

    Raises:
        MapError: ``map.path`` is not a readable map (the node does not start without it).
    """

    COUNTS = ('map_relocalise_tried', 'map_relocalise_verified', 'map_relocalise_refused')

    def __init__(
        self,
        node: Any,
        config: RelatoConfig,
        network: Any,
        tf: Any,
        extrinsic: Callable[[str], np.ndarray],
    ) -> None:
        self.counts = dict.fromkeys(self.COUNTS, 0)
        self.enabled = bool(config.map.path)
        self.T_map_odom: np.ndarray | None = None
        if not self.enabled:
            return
        from relato_core.localisation import Relocaliser, load_map
        from relato_interfaces.srv import Relocalise

        self._node, self._cfg, self._tf, self._extrinsic = node, config, tf, extrinsic
        data = load_map(config.map.path)
        self.relocaliser = Relocaliser(data, config, network=network)
        self._cond = threading.Condition()
        self._latest: _Scan | None = None  # the latest odometry scan (the service's default)
        self._tried: _Scan | None = None  # the last scan the thread relocalised
        self._epoch = 0  # a reset moves it on: an answer for an older scan is dropped
        self._wanted = config.map.relocalise_on_start
        self._hint: np.ndarray | None = None
        self._stop = False
        self._pose_pub = node.create_publisher(PoseWithCovarianceStamped, 'pose', 10)
        group = MutuallyExclusiveCallbackGroup()
        node.create_service(Relocalise, 'relocalise', self._on_service, callback_group=group)
        node.create_subscription(
            PoseWithCovarianceStamped, '/initialpose', self._on_initialpose, 10
        )
        self._thread = threading.Thread(target=self._work, name='relato-map', daemon=True)
        self._thread.start()
        node.get_logger().info(
            f'map {config.map.path}: {len(data)} keyframes over {data.path_length():.0f} m; '
            f"'{config.map.frame}' -> '{config.node.odom_frame}' once a scan is placed"
        )

    # -- from the node's worker ----------------------------------------------------------------

    def on_scan(self, xyz: np.ndarray, update: OdometryUpdate, T_base_sensor: np.ndarray,
                T_odom_base: np.ndarray) -> None:  # fmt: skip
        """After each published odometry: ``map -> odom`` and ``pose`` once placed; a lost
        track (the reference replaced) asks for a relocalisation."""
        if not self.enabled:
            return
        with self._cond:
            self._latest = _Scan(xyz, T_odom_base, T_base_sensor, update.stamp_ns, self._epoch)
            if update.reference_replaced or update.status is Status.HELD:
                self._wanted = True
            if self._wanted:
                self._cond.notify()
            T_map_odom = self.T_map_odom
        if T_map_odom is not None:
            self._publish(T_map_odom, T_odom_base, update.stamp_ns, None)

    def on_reset(self) -> None:
        """The odometry was reset (odom starts again): placed again from the next scan."""
        if not self.enabled:
            return
        with self._cond:
            self._epoch += 1
            self.T_map_odom = None
            self._latest = None
            self._wanted = True

    def close(self) -> None:
        if not self.enabled:
            return
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=5.0)

    # -- the relocalising thread ---------------------------------------------------------------

    def _work(self) -> None:
        while True:
            with self._cond:
                while not self._stop and not (
                    self._wanted and self._latest is not None and self._latest is not self._tried
                ):
                    self._cond.wait(timeout=0.5)
                if self._stop:
                    return
                scan, hint = self._latest, self._hint
                self._tried = scan
            try:
                self._place(scan, hint)
            except Exception as err:  # noqa: BLE001 - the thread must survive anything
                self._node.get_logger().error(f'relocalisation raised {type(err).__name__}: {err}')

    def _place(self, scan: _Scan, hint: np.ndarray | None) -> Any:
        """Relocalises one odometry scan; a verified answer fixes ``map -> odom``."""
        hint_sensor = None if hint is None else hint @ scan.T_base_sensor
        res = self.relocaliser.relocalise(scan.xyz, hint=hint_sensor)
        self._count(res.success)
        log = self._node.get_logger()
        if not res.success:
            log.warning(f'relocalisation refused: {res.message}', throttle_duration_sec=5.0)
            return res
        T_map_base = res.transform @ np.linalg.inv(scan.T_base_sensor)
        T_map_odom = T_map_base @ np.linalg.inv(scan.T_odom_base)
        with self._cond:
            if scan.epoch != self._epoch:  # reset meanwhile: odom is not that odom any more
                return res
            self.T_map_odom, self._wanted, self._hint = T_map_odom, False, None
        t = T_map_base[:3, 3]
        where = f'({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) m'
        log.info(f'relocalised in the map at {where}, fitness {res.fitness:.2f}, '
                 f'{res.candidates} candidates, {res.ms["total"]:.0f} ms')  # fmt: skip
        self._publish(T_map_odom, scan.T_odom_base, scan.stamp_ns, res.covariance)
        return res

    def _count(self, success: bool) -> None:
        with self._cond:
            self.counts['map_relocalise_tried'] += 1
            key = 'map_relocalise_verified' if success else 'map_relocalise_refused'
            self.counts[key] += 1

    def _publish(self, T_map_odom: np.ndarray, T_odom_base: np.ndarray, stamp_ns: int,
                 covariance: np.ndarray | None) -> None:  # fmt: skip
        cfg = self._cfg
        stamp = ns_to_stamp(stamp_ns)
        self._tf.send(
            make_transform_stamped(T_map_odom, stamp, cfg.map.frame, cfg.node.odom_frame)
        )
        msg = PoseWithCovarianceStamped()
        msg.header.stamp = stamp
        msg.header.frame_id = cfg.map.frame
        msg.pose.pose = matrix_to_pose_msg(T_map_odom @ T_odom_base)
        if covariance is not None:
            msg.pose.covariance = [float(v) for v in np.asarray(covariance).reshape(-1)]
        self._pose_pub.publish(msg)

    # -- ROS inputs ----------------------------------------------------------------------------

    def _on_initialpose(self, msg: Any) -> None:
        if msg.header.frame_id and msg.header.frame_id != self._cfg.map.frame:
            self._node.get_logger().warning(
                f'/initialpose in {msg.header.frame_id!r}, not the map frame: ignored'
            )
            return
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        hint = transform_msg_to_matrix(_as_transform(p, q))
        with self._cond:
            self._hint, self._wanted = hint, True
            self._cond.notify()
        self._node.get_logger().info(
            f'/initialpose ({p.x:.1f}, {p.y:.1f}): a hint, relocalising (it will be verified)'
        )

    def _on_service(self, request: Any, response: Any) -> Any:
        response.success = False
        try:
            if len(request.cloud.data) == 0:
                with self._cond:
                    scan = self._latest
                if scan is None:
                    response.message = 'no scan yet: send a cloud or wait for the first scan'
                    return response
                res = self._place(scan, None)
                T_base = res.transform @ np.linalg.inv(scan.T_base_sensor)
                stamp, frame = ns_to_stamp(scan.stamp_ns), self._cfg.map.frame
            else:
                cloud = cloud_to_numpy(request.cloud)
                res = self.relocaliser.relocalise(cloud.xyz)
                self._count(res.success)
                T_base = res.transform @ np.linalg.inv(self._extrinsic(cloud.frame_id))
                stamp, frame = request.cloud.header.stamp, self._cfg.map.frame
        except (RelatoError, ValueError, RuntimeError) as err:
            response.message = f'{type(err).__name__}: {err}'
            return response
        response.success, response.message = bool(res.success), res.message
        response.pose.header.stamp, response.pose.header.frame_id = stamp, frame
        response.pose.pose.pose = matrix_to_pose_msg(T_base)
        response.pose.pose.covariance = [float(v) for v in np.asarray(res.covariance).reshape(-1)]
        response.candidates, response.fitness = int(res.candidates), float(res.fitness)
        response.total_ms = float(res.ms.get('total', 0.0))
        return response


def _as_transform(p: Any, q: Any) -> Any:
    from geometry_msgs.msg import Transform

    tf = Transform()
    tf.translation.x, tf.translation.y, tf.translation.z = p.x, p.y, p.z
    tf.rotation = q
    return tf

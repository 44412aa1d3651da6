"""``registration_node``: LiDAR odometry and a registration service over ``relato_core``.

Topics (relative names, remap as usual):

* in ``points`` (sensor_msgs/PointCloud2): SensorDataQoS, or reliable with
  ``node.reliable_qos`` (bag replays); depth ``node.queue_depth``.
* out ``odom`` (nav_msgs/Odometry): ``node.odom_frame`` -> ``node.base_frame``, pose covariance
  of the registration (base frame), twist of the base in the base frame (REP 105).
* out ``transform`` (geometry_msgs/TransformStamped): the same pose.
* out ``relative_transform`` (geometry_msgs/TransformStamped): the current scan in the previous
  scan's frame, stamped with the current scan.
* out ``/diagnostics`` (diagnostic_msgs/DiagnosticArray) every ``node.diagnostics_period``.
* TF ``odom_frame -> base_frame`` on ``/tf`` with each odometry (``node.publish_tf``; the inverse
  with ``node.invert_tf``); the mounting from TF (``/tf_static``): see ``relato_ros.tf``.

Services: ``register_clouds`` (relato_interfaces/srv/RegisterClouds) and ``reset``
(std_srvs/srv/Trigger).

Threads: the executor (a MultiThreadedExecutor) only converts each cloud and puts it into a
one-scan slot; a worker thread takes the newest scan, registers it (``LidarOdometry.process``)
and publishes. A scan still waiting when a newer one arrives is dropped (counted), and a scan
older than ``node.max_scan_age`` (by arrival time, so bag replays with old stamps work) when the
worker picks it up is dropped too. Services and parameter changes stay responsive meanwhile.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from relato_core.config import RelatoConfig
from relato_core.errors import ConfigError, RelatoError
from relato_core.geometry.transforms import xyzrpy_to_transform
from relato_core.odometry import LidarOdometry, OdometryUpdate, Status, to_base_frame
from relato_core.registrar import Registrar
from relato_interfaces.srv import RegisterClouds
from relato_ros.parameters import apply_changes, changed_sections, declare_config_parameters
from relato_ros.pointcloud import CloudFormatError, cloud_to_numpy, ns_to_stamp
from relato_ros.tf import TfLookupError, make_node_tf
from relato_ros.transforms_msg import (
    make_transform_stamped,
    matrix_to_pose_msg,
    matrix_to_transform_msg,
    transform_msg_to_matrix,
)

__all__ = ['RegistrationNode', 'NodeStats', 'build_registrars', 'main']

_REGISTRAR_SECTIONS = {'preprocess', 'model', 'pipeline'}
_LATENCY_WINDOW = 50  # scans, for the median/max latency in diagnostics
_RATE_WINDOW = 20  # arrivals, for the input rate
_THROTTLE_S = 2.0


@dataclass
class _Scan:
    xyz: np.ndarray  # (N, 3) float64
    stamp_ns: int
    frame_id: str
    arrival: float  # time.monotonic() at the callback
    num_raw: int


class NodeStats:
    """Counters and windows behind ``/diagnostics`` (thread-safe)."""

    # received = processed + skipped + failed + dropped_busy + dropped_stale + dropped_reset
    # (held counts the failed scans published as a constant-velocity guess)
    COUNTERS = ('received', 'processed', 'skipped', 'dropped_busy', 'dropped_stale',
                'dropped_reset', 'failed', 'held', 'replaced_reference')  # fmt: skip

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counts = dict.fromkeys(self.COUNTERS, 0)
        self.latencies_ms: collections.deque[float] = collections.deque(maxlen=_LATENCY_WINDOW)
        # the registrar's own time for the same scans (latency minus it: the node's overhead)
        self.registration_ms: collections.deque[float] = collections.deque(maxlen=_LATENCY_WINDOW)
        self.arrivals: collections.deque[float] = collections.deque(maxlen=_RATE_WINDOW)
        self.last_fitness = float('nan')
        self.last_error = ''
        self.last_status = ''
        self.consecutive_failures = 0
        self._reported = dict(self.counts)

    def add(self, counter: str, n: int = 1) -> None:
        with self._lock:
            self.counts[counter] += n

    def arrival(self, t: float) -> None:
        with self._lock:
            self.counts['received'] += 1
            self.arrivals.append(t)

    def error(self, message: str) -> None:
        with self._lock:
            self.last_error = message

    def finished(self, update: OdometryUpdate, latency_ms: float) -> None:
        with self._lock:
            self.latencies_ms.append(latency_ms)
            self.last_status = update.status.value
            self.consecutive_failures = update.consecutive_failures
            if update.result is not None:
                self.last_fitness = float(getattr(update.result, 'fitness', float('nan')))
                total = _timing(getattr(update.result, 'timings', None), 'total')
                self.registration_ms.append(total)
            if update.reference_replaced:
                self.counts['replaced_reference'] += 1
            if update.status in (Status.OK, Status.FIRST):
                self.counts['processed'] += 1
            elif update.status is Status.SKIPPED:
                self.counts['skipped'] += 1
            else:
                self.counts['failed'] += 1
                if update.status is Status.HELD:
                    self.counts['held'] += 1
            if update.status not in (Status.OK, Status.FIRST):
                self.last_error = update.reason

    def snapshot_counts(self) -> dict[str, int]:
        """A copy of the counters (does not reset the ``new_*`` counts of :meth:`snapshot`)."""
        with self._lock:
            return dict(self.counts)

    def snapshot(self) -> dict[str, Any]:
        """A consistent copy, plus ``new_*`` counts since the previous snapshot."""
        with self._lock:
            now = time.monotonic()
            rate = 0.0
            if len(self.arrivals) >= 2 and self.arrivals[-1] > self.arrivals[0]:
                rate = (len(self.arrivals) - 1) / (self.arrivals[-1] - self.arrivals[0])
            last_arrival_age = now - self.arrivals[-1] if self.arrivals else float('inf')
            latencies = list(self.latencies_ms)
            registration = list(self.registration_ms)
            out: dict[str, Any] = dict(self.counts)
            out.update({f'new_{k}': v - self._reported[k] for k, v in self.counts.items()})
            self._reported = dict(self.counts)
            out.update(
                input_rate_hz=rate,
                last_arrival_age_s=last_arrival_age,
                latency_median_ms=float(np.median(latencies)) if latencies else float('nan'),
                latency_max_ms=float(np.max(latencies)) if latencies else float('nan'),
                registration_median_ms=(
                    float(np.median(registration)) if registration else float('nan')
                ),
                last_fitness=self.last_fitness,
                last_error=self.last_error,
                last_status=self.last_status,
                consecutive_failures=self.consecutive_failures,
            )
            return out


def _qos(cfg: RelatoConfig) -> QoSProfile:
    reliability = ReliabilityPolicy.RELIABLE if cfg.node.reliable_qos else (
        ReliabilityPolicy.BEST_EFFORT)  # fmt: skip
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=cfg.node.queue_depth,
        reliability=reliability,
        durability=DurabilityPolicy.VOLATILE,
    )


def _timing(timings: Any, *keys: str) -> float:
    if not isinstance(timings, dict):
        return 0.0
    for key in keys:
        for name in (key, f'{key}_ms'):
            if name in timings:
                try:
                    return float(timings[name])
                except (TypeError, ValueError):
                    return 0.0
    return 0.0


def build_registrars(cfg: RelatoConfig) -> tuple[Registrar, Registrar]:
    """Two registrars for ``cfg`` (odometry, service) sharing one network loaded now.

    Two pipelines, so that ``register_clouds`` calls never make a scan wait (nor evict the
    odometry's cached reference cloud); one set of weights in memory.

    Raises:
        WeightsError: ``pipeline.coarse == 'network'`` and the weights cannot be loaded.
    """
    estimator = None
    if cfg.pipeline.coarse == 'network':
        from relato_core.model.inference import NetworkEstimator

        estimator = NetworkEstimator(cfg)
    return Registrar(cfg, estimator), Registrar(cfg, estimator)


class RegistrationNode(Node):
    """Scan-to-scan LiDAR odometry (``odom``, ``transform``, TF) and ``register_clouds``.

    Args:
        **kwargs: passed to ``rclpy.node.Node`` (e.g. ``parameter_overrides``).

    Raises:
        ConfigError: a parameter override is invalid.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('registration_node', **kwargs)
        self._config = declare_config_parameters(self)
        self._registrar_lock = threading.Lock()  # the worker's registration
        self._service_lock = threading.Lock()  # one register_clouds call at a time
        self._state_lock = threading.Lock()  # odometry state (worker, reset, reconfigure)
        odometry_registrar, self._service_registrar = build_registrars(self._config)
        self._odometry = LidarOdometry(odometry_registrar, self._config.node)
        self._pending: tuple[RelatoConfig, Registrar | None] | None = None
        self.stats = NodeStats()
        self._extrinsics: dict[str, np.ndarray] = {}
        self._qos_changed = False
        self._period_changed = False
        self._reset_requests = 0  # incremented by the reset service
        self._resets_done = 0  # applied by the worker

        self._odom_pub = self.create_publisher(Odometry, 'odom', 10)
        self._transform_pub = self.create_publisher(TransformStamped, 'transform', 10)
        self._relative_pub = self.create_publisher(TransformStamped, 'relative_transform', 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._tf = make_node_tf(self)

        self._input_group = MutuallyExclusiveCallbackGroup()
        self._service_group = MutuallyExclusiveCallbackGroup()
        self._points_sub = self._subscribe()
        self.create_service(
            RegisterClouds, 'register_clouds', self._on_register_clouds,
            callback_group=self._service_group,
        )  # fmt: skip
        self.create_service(
            Trigger, 'reset', self._on_reset, callback_group=MutuallyExclusiveCallbackGroup()
        )
        self._diag_timer = self.create_timer(
            self._config.node.diagnostics_period, self._publish_diagnostics,
            callback_group=MutuallyExclusiveCallbackGroup(),
        )  # fmt: skip
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)

        self._slot: _Scan | None = None
        self._slot_cond = threading.Condition()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._work, name='relato-worker', daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"registration_node ready: 'points' -> 'odom' ({self._config.node.odom_frame} -> "
            f'{self._config.node.base_frame}), coarse={self._config.pipeline.coarse}, '
            f'qos={"reliable" if self._config.node.reliable_qos else "sensor data"}'
        )

    @property
    def config(self) -> RelatoConfig:
        """The config in force (the latest accepted parameters)."""
        return self._config

    # -- wiring -----------------------------------------------------------------------------

    def _subscribe(self) -> Any:
        return self.create_subscription(
            PointCloud2, 'points', self._on_points, _qos(self._config),
            callback_group=self._input_group,
        )  # fmt: skip

    def destroy_node(self) -> None:
        self._stop.set()
        with self._slot_cond:
            self._slot_cond.notify_all()
        if self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout=10.0)
        super().destroy_node()

    # -- input ------------------------------------------------------------------------------

    def _on_points(self, msg: PointCloud2) -> None:
        arrival = time.monotonic()
        self.stats.arrival(arrival)
        try:
            cloud = cloud_to_numpy(msg)
        except CloudFormatError as err:
            self._reject_input(f'bad PointCloud2: {err}')
            return
        except Exception as err:  # noqa: BLE001 - an exception here would stop the executor
            self._reject_input(f'unreadable PointCloud2 ({type(err).__name__}: {err})')
            return
        if len(cloud) == 0:
            self._reject_input(
                f'empty scan: all {cloud.num_raw} points are non-finite or zero'
                if cloud.num_raw else 'empty scan (0 points)'
            )  # fmt: skip
            return
        scan = _Scan(cloud.xyz, cloud.stamp_ns, cloud.frame_id, arrival, cloud.num_raw)
        with self._slot_cond:
            if self._slot is not None:
                self.stats.add('dropped_busy')
            self._slot = scan
            self._slot_cond.notify()

    def _reject_input(self, reason: str) -> None:
        self.stats.add('skipped')
        self.stats.error(reason)
        self.get_logger().warning(f'scan skipped: {reason}', throttle_duration_sec=_THROTTLE_S)

    # -- worker -----------------------------------------------------------------------------

    def _work(self) -> None:
        while not self._stop.is_set():
            with self._slot_cond:
                if self._slot is None:
                    self._slot_cond.wait(timeout=0.2)
                scan, self._slot = self._slot, None
            if scan is None:
                continue
            age = time.monotonic() - scan.arrival
            if age > self._config.node.max_scan_age:
                self.stats.add('dropped_stale')
                self.get_logger().warning(
                    f'scan dropped: waited {age:.3f} s > node.max_scan_age',
                    throttle_duration_sec=_THROTTLE_S,
                )
                continue
            try:
                self._process(scan)
            except Exception as err:  # noqa: BLE001 - the worker must survive anything
                self.stats.add('failed')
                self.stats.error(f'{type(err).__name__}: {err}')
                self.get_logger().error(
                    f'scan processing raised {type(err).__name__}: {err}',
                    throttle_duration_sec=_THROTTLE_S,
                )

    def _process(self, scan: _Scan) -> None:
        with self._state_lock:
            self._apply_pending()
            self._apply_reset()
            epoch = self._reset_requests
            with self._registrar_lock:
                update = self._odometry.process(scan.xyz, scan.stamp_ns, scan.frame_id)
            if self._reset_requests != epoch:  # reset while this scan was registered: drop it
                self._apply_reset()
                self.stats.add('dropped_reset')
                return
            cfg = self._config
            if update.publishable:
                self._publish(update, cfg)
        latency_ms = (time.monotonic() - scan.arrival) * 1e3
        self.stats.finished(update, latency_ms)
        self._log_update(update)

    def _apply_reset(self) -> None:
        requests = self._reset_requests
        if requests != self._resets_done:
            self._odometry.reset()
            self._resets_done = requests

    def _apply_pending(self) -> None:
        if self._pending is None:
            return
        cfg, registrar = self._pending
        self._pending = None
        self._odometry.reconfigure(registrar, cfg.node)
        self._extrinsics.clear()
        self.get_logger().info('parameters applied')

    def _log_update(self, update: OdometryUpdate) -> None:
        log = self.get_logger()
        if update.reference_replaced:
            log.warning(f'reference replaced: {update.reason}')
        elif update.status is Status.HELD:
            log.warning(
                f'registration failed, holding a constant-velocity guess: {update.reason}',
                throttle_duration_sec=_THROTTLE_S,
            )
        elif update.status in (Status.FAILED, Status.SKIPPED):
            log.warning(f'scan {update.status.value}: {update.reason}',
                        throttle_duration_sec=_THROTTLE_S)  # fmt: skip

    # -- output -----------------------------------------------------------------------------

    def _extrinsic(self, frame_id: str, cfg: RelatoConfig) -> np.ndarray:
        """T_base_sensor for a cloud frame: identity, TF, or ``node.sensor_extrinsic``."""
        if frame_id == cfg.node.base_frame:
            return np.eye(4)
        cached = self._extrinsics.get(frame_id)
        if cached is not None:
            return cached
        T = np.asarray(xyzrpy_to_transform(np.asarray(cfg.node.sensor_extrinsic)), np.float64)
        source = 'node.sensor_extrinsic'
        if self._tf.can_lookup and cfg.node.use_tf_extrinsic:
            try:
                T = self._tf.lookup(cfg.node.base_frame, frame_id)
                source = 'TF'
            except TfLookupError as err:
                self.get_logger().warning(
                    f'no TF {cfg.node.base_frame} <- {frame_id} ({err}); using '
                    'node.sensor_extrinsic',
                    throttle_duration_sec=_THROTTLE_S,
                )
                return T  # not cached: TF may appear later
        self.get_logger().info(f'mounting {cfg.node.base_frame} <- {frame_id} from {source}')
        self._extrinsics[frame_id] = T
        return T

    def _publish(self, update: OdometryUpdate, cfg: RelatoConfig) -> None:
        E = self._extrinsic(update.frame_id, cfg)
        base = to_base_frame(update, E)
        stamp = ns_to_stamp(update.stamp_ns)
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = cfg.node.odom_frame
        odom.child_frame_id = cfg.node.base_frame
        odom.pose.pose = matrix_to_pose_msg(base.pose)
        odom.pose.covariance = base.covariance.reshape(-1).tolist()
        tw = base.twist
        odom.twist.twist.linear.x, odom.twist.twist.linear.y, odom.twist.twist.linear.z = (
            float(tw[0]), float(tw[1]), float(tw[2]))  # fmt: skip
        odom.twist.twist.angular.x, odom.twist.twist.angular.y, odom.twist.twist.angular.z = (
            float(tw[3]), float(tw[4]), float(tw[5]))  # fmt: skip
        odom.twist.covariance = base.twist_covariance.reshape(-1).tolist()
        self._odom_pub.publish(odom)
        pose_msg = make_transform_stamped(
            base.pose, stamp, cfg.node.odom_frame, cfg.node.base_frame
        )
        self._transform_pub.publish(pose_msg)
        self._tf.publish_odometry(base.pose, stamp, cfg.node)
        if update.status is Status.OK and update.prev_frame_id is not None:
            self._relative_pub.publish(
                make_transform_stamped(
                    update.increment, stamp, update.prev_frame_id, update.frame_id
                )
            )

    def _publish_diagnostics(self) -> None:
        try:
            self._publish_diagnostics_once()
        except Exception as err:  # noqa: BLE001 - a timer callback must not stop the executor
            self.get_logger().error(f'diagnostics failed: {err}', throttle_duration_sec=10.0)

    def _publish_diagnostics_once(self) -> None:
        s = self.stats.snapshot()
        cfg = self._config
        level, message = DiagnosticStatus.OK, 'ok'
        if s['received'] == 0:
            level, message = DiagnosticStatus.WARN, "no scans received on 'points' yet"
        elif s['last_arrival_age_s'] > max(5.0 * cfg.node.diagnostics_period, 2.0):
            level, message = DiagnosticStatus.WARN, f'no scan for {s["last_arrival_age_s"]:.1f} s'
        if s['new_skipped'] or s['new_dropped_stale'] or s['new_dropped_busy'] or s['new_failed']:
            level = DiagnosticStatus.WARN
            message = (
                f'skipped {s["new_skipped"]}, failed {s["new_failed"]}, dropped '
                f'{s["new_dropped_busy"] + s["new_dropped_stale"]} since last report'
            )
        if s['new_replaced_reference'] or (
            s['consecutive_failures'] >= cfg.node.max_consecutive_failures
        ):
            level, message = DiagnosticStatus.ERROR, 'registration keeps failing'
        status = DiagnosticStatus(
            level=level,
            name=f'{self.get_name()}: lidar odometry',
            message=message,
            hardware_id=self.get_fully_qualified_name(),
        )
        values = {
            'input_rate_hz': f'{s["input_rate_hz"]:.2f}',
            'latency_median_ms': f'{s["latency_median_ms"]:.1f}',
            'latency_max_ms': f'{s["latency_max_ms"]:.1f}',
            'registration_median_ms': f'{s["registration_median_ms"]:.1f}',
            'fitness': f'{s["last_fitness"]:.3f}',
            'last_status': s['last_status'],
            'last_error': s['last_error'],
            'consecutive_failures': str(s['consecutive_failures']),
        }
        values.update({k: str(s[k]) for k in NodeStats.COUNTERS})
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    # -- services ---------------------------------------------------------------------------

    def _on_register_clouds(
        self, request: RegisterClouds.Request, response: RegisterClouds.Response
    ) -> RegisterClouds.Response:
        response.success = False
        try:
            source = cloud_to_numpy(request.source)
            target = cloud_to_numpy(request.target)
            guess = None
            if request.use_initial_guess:
                # as strict as tf2 (TF_DENORMALIZED_QUATERNION): |q| within 0.01 of 1
                guess = transform_msg_to_matrix(request.initial_guess, unit_tolerance=0.01)
            response.transform.header.stamp = request.source.header.stamp
            response.transform.header.frame_id = target.frame_id
            response.transform.child_frame_id = source.frame_id
            response.transform.transform = matrix_to_transform_msg(np.eye(4))
            for name, cloud in (('source', source), ('target', target)):
                if len(cloud) < 3:
                    response.message = f'{name} cloud has {len(cloud)} valid points'
                    return response
            with self._service_lock:
                registrar = self._service_registrar
                result = registrar.register(source.xyz, target.xyz, initial_guess=guess)
        except (RelatoError, ValueError, RuntimeError) as err:
            response.message = f'{type(err).__name__}: {err}'
            return response
        except Exception as err:  # noqa: BLE001 - a service callback must never raise
            response.message = f'unexpected {type(err).__name__}: {err}'
            return response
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
        response.preprocess_ms = _timing(timings, 'preprocess')
        response.network_ms = _timing(timings, 'network', 'coarse')
        response.refine_ms = _timing(timings, 'refine')
        response.total_ms = _timing(timings, 'total')
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        # Answered at once: the worker applies the reset before its next scan, and a scan being
        # registered right now is not published.
        with self._slot_cond:
            if self._slot is not None:
                self.stats.add('dropped_reset')
            self._slot = None
            self._reset_requests += 1
        self.get_logger().info('reset: reference cleared, pose back to identity')
        response.success = True
        response.message = 'odometry reset: the next scan is the origin of odom'
        return response

    # -- parameters -------------------------------------------------------------------------

    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        changes = {p.name: p.value for p in params}
        try:
            new = apply_changes(self._config, changes)
        except ConfigError as err:
            return SetParametersResult(successful=False, reason=str(err))
        sections = changed_sections(self._config, new)
        registrar = None
        if sections & _REGISTRAR_SECTIONS:
            try:
                registrar, service_registrar = build_registrars(new)
            except (RelatoError, OSError, ValueError, RuntimeError) as err:
                return SetParametersResult(
                    successful=False, reason=f'the pipeline cannot be built: {err}'
                )
        old = self._config
        self._config = new
        if registrar is not None:
            self._service_registrar = service_registrar  # at once; odometry's: next scan
        self._pending = (new, registrar)
        self._qos_changed = _qos(old) != _qos(new)
        self._period_changed = old.node.diagnostics_period != new.node.diagnostics_period
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params: list[Any]) -> None:
        if self._qos_changed:
            self._qos_changed = False
            self.destroy_subscription(self._points_sub)
            self._points_sub = self._subscribe()
            self.get_logger().info("'points' subscription re-created with the new QoS")
        if self._period_changed:
            self._period_changed = False
            self._diag_timer.cancel()
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(
                self._config.node.diagnostics_period, self._publish_diagnostics
            )


def main(args: list[str] | None = None) -> None:
    """Entry point of ``registration_node`` (``ros2 run relato_ros registration_node``)."""
    rclpy.init(args=args)
    node = None
    try:
        node = RegistrationNode()
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RelatoError as err:  # invalid parameters, missing weights
        hint = ''
        if 'weights' in str(err):
            hint = ' (to run without the network: -p pipeline.coarse:=fpfh)'
        rclpy.logging.get_logger('registration_node').fatal(f'cannot start: {err}{hint}')
        raise SystemExit(2) from err
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()

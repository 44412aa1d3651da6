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

Threads: the executor (:class:`~relato_ros.executor.PoolExecutor`, a thread pool that hands
each callback over once: rclpy's MultiThreadedExecutor held clouds up to 480 ms on two cores)
only converts each cloud and puts it into a backlog of ``node.backlog`` scans; a worker
thread takes them oldest first, tracks each against the local map or, when tracking cannot be
trusted, registers it globally (``TrackingOdometry.process``), and publishes; a cross-check
thread re-registers some tracked scans globally meanwhile. A full backlog drops its
oldest scan (counted, ``dropped_busy``), and a scan older than ``node.max_scan_age`` (by arrival
time, so bag replays with old stamps work) when the worker picks it up is dropped too.
Services and parameter changes stay responsive meanwhile.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from relato_core.config import RelatoConfig
from relato_core.errors import ConfigError, RelatoError
from relato_core.odometry import (
    OdometryUpdate,
    Status,
    TrackedUpdate,
    get_crosscheck,
)
from relato_core.registrar import Registrar
from relato_core.remote import RemoteRegistrar
from relato_interfaces.srv import RegisterClouds
from relato_ros.diagnostics import FailureRun, NodeStats, diagnostics_msg
from relato_ros.executor import PoolExecutor
from relato_ros.localisation import MapLocalisation
from relato_ros.messages import fill_register_response, scan_messages
from relato_ros.parameters import (
    apply_changes,
    declare_config_parameters,
    run_time_refusal,
    unknown_overrides,
    unknown_reason,
)
from relato_ros.pointcloud import CloudFormatError, cloud_to_numpy
from relato_ros.rebuild import Rebuild, build_odometry, build_registrars, plan_rebuild
from relato_ros.tf import Mounting, make_node_tf
from relato_ros.transforms_msg import matrix_to_transform_msg, transform_msg_to_matrix

__all__ = [
    'RegistrationNode',
    'NodeStats',
    'build_odometry',
    'build_registrars',
    'main',
    'make_executor',
]

_CROSSCHECK_START_S = 60.0  # s, the longest the node waits for its cross-check process
# one per callback group that can be busy at once: clouds, register_clouds, reset, diagnostics
# (parameter services and /tf_static share the default group; a full pool delays, not drops)
_EXECUTOR_THREADS = 4
_THROTTLE_S = 2.0


@dataclass
class _Scan:
    xyz: np.ndarray  # (N, 3) float64
    stamp_ns: int
    frame_id: str
    arrival: float  # time.monotonic() at the callback
    num_raw: int
    times: np.ndarray | None = None  # (N,) s relative to the stamp (deskew), or None


def _qos(cfg: RelatoConfig) -> QoSProfile:
    reliability = ReliabilityPolicy.RELIABLE if cfg.node.reliable_qos else (
        ReliabilityPolicy.BEST_EFFORT)  # fmt: skip
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=cfg.node.queue_depth,
        reliability=reliability,
        durability=DurabilityPolicy.VOLATILE,
    )


class RegistrationNode(Node):
    """Scan-to-scan LiDAR odometry (``odom``, ``transform``, TF) and ``register_clouds``.

    Args:
        **kwargs: passed to ``rclpy.node.Node`` (e.g. ``parameter_overrides``).

    Raises:
        ConfigError: a parameter override is invalid.
    """

    def __init__(self, **kwargs: Any) -> None:
        # undeclared names reach _on_set_parameters, which refuses them with the closest name
        kwargs.setdefault('allow_undeclared_parameters', True)
        super().__init__('registration_node', **kwargs)
        self._config = declare_config_parameters(self)
        self._check_overrides()  # before the seconds the pipeline takes to build
        odometry_registrar, self._service_registrar = build_registrars(self._config)
        self._odometry = build_odometry(self._config, odometry_registrar)  # a child starts
        # once per process (torch's first calls): the first global registration is then not
        # four times slower; a parameter change need not repeat it
        odometry_registrar.warm_up(helper=False)  # its pairs have a cached target
        self._await_crosscheck()
        # accepted by on_set, applied by post_set (config, service registrar) and the worker
        self._accepted: tuple[RelatoConfig, Rebuild, tuple[Registrar, Registrar] | None] | None
        self._accepted = None
        # for the worker: (config, new odometry registrar or None, what to rebuild)
        self._pending: tuple[RelatoConfig, Registrar | None, Rebuild] | None = None
        self._pending_lock = threading.Lock()
        self.stats = NodeStats()
        self._failures = FailureRun(_THROTTLE_S)
        self._reset_requests = 0  # incremented by the reset service
        self._resets_done = 0  # applied by the worker
        self._logged_rings: float | None = None  # the sensor's ring spacing, once logged
        self._create_interfaces()
        # scans waiting for the worker, oldest first (node.backlog; a full one drops its oldest)
        self._slot: collections.deque[_Scan] = collections.deque()
        self._slot_cond = threading.Condition()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._work, name='relato-worker', daemon=True)
        self._worker.start()
        self.get_logger().info(self.ready_line())

    def _check_overrides(self) -> None:
        """Refuses an override (``-p``, a params file, ``parameter_overrides``) that names no
        parameter: rclpy would ignore it and the node run on a default the user did not want.

        Raises:
            ConfigError: one line naming each, with the closest valid name.
        """
        # rclpy keeps the overrides it was given (command line, params files, the keyword) here
        overrides = getattr(self, '_parameter_overrides', {})
        reason = unknown_overrides(overrides, self.list_parameters([], 0).names)
        if reason is not None:
            raise ConfigError(reason)

    def _create_interfaces(self) -> None:
        """Publishers, TF, the subscription, the services, the timer, the parameter hooks."""
        self._odom_pub = self.create_publisher(Odometry, 'odom', 10)
        self._transform_pub = self.create_publisher(TransformStamped, 'transform', 10)
        self._relative_pub = self.create_publisher(TransformStamped, 'relative_transform', 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._tf = make_node_tf(self)
        self._mounting = Mounting(self._tf, self.get_logger(), throttle_s=_THROTTLE_S)
        self._localisation = MapLocalisation(
            self, self._config, self._service_registrar.network, self._tf,
            lambda frame: self._extrinsic(frame, self._config),
        )  # fmt: skip

        self._input_group = MutuallyExclusiveCallbackGroup()
        self._service_group = MutuallyExclusiveCallbackGroup()
        self._points_sub = self._subscribe()
        self._register_srv = self.create_service(
            RegisterClouds, 'register_clouds', self._on_register_clouds,
            callback_group=self._service_group,
        )  # fmt: skip
        self._reset_srv = self.create_service(
            Trigger, 'reset', self._on_reset, callback_group=MutuallyExclusiveCallbackGroup()
        )
        self._diag_timer = self.create_timer(
            self._config.node.diagnostics_period, self._publish_diagnostics,
            callback_group=MutuallyExclusiveCallbackGroup(),
        )  # fmt: skip
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)

    def ready_line(self) -> str:
        """What the node listens to and publishes (names after remapping), its frames and the
        settings a user checks first."""
        cfg = self._config
        registrar = self._odometry.registrar
        coarse = cfg.pipeline.coarse
        if getattr(registrar, 'abilities', None) is not None and registrar.abilities.needs_network:
            coarse += f' ({cfg.model.variant}, {registrar.network().engine_status})'
        tf = 'off'
        if cfg.node.publish_tf:
            tf = (f'{cfg.node.base_frame} -> {cfg.node.odom_frame}' if cfg.node.invert_tf
                  else f'{cfg.node.odom_frame} -> {cfg.node.base_frame}')  # fmt: skip
        deskew = cfg.deskew.source if cfg.deskew.enabled else 'off'
        qos = 'reliable' if cfg.node.reliable_qos else 'sensor data'
        outputs = ', '.join(pub.topic_name for pub in (self._odom_pub, self._transform_pub,
                                                        self._relative_pub))  # fmt: skip
        return (
            f'registration_node ready: {self._points_sub.topic_name} ({qos}, depth '
            f'{cfg.node.queue_depth}) -> {outputs}; frames {cfg.node.odom_frame} -> '
            f'{cfg.node.base_frame}, TF {tf}; coarse={coarse}, refine={cfg.pipeline.refine}, '
            f'tracking={"on" if cfg.tracking.enabled else "off"}, deskew={deskew}, '
            f'on_failure={cfg.node.on_failure}; services '
            f'{self.resolve_service_name(self._register_srv.srv_name)}, '
            f'{self.resolve_service_name(self._reset_srv.srv_name)}'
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
        self._localisation.close()
        self._odometry.close()
        self._service_registrar.close()
        super().destroy_node()

    def _await_crosscheck(self) -> None:
        """Waits (bounded) for a cross-check process to be ready, so that the node is whole
        when it starts listening; one that is not is started again by its first job."""
        checker = self._odometry.checker
        if checker is None or not isinstance(checker.registrar, RemoteRegistrar):
            return  # an in-process cross-check is ready as it is
        if not checker.registrar.wait_ready(_CROSSCHECK_START_S):
            self.get_logger().warning(
                f'cross-check process not ready after {_CROSSCHECK_START_S:.0f} s; '
                'tracked scans are published unchecked until it is'
            )

    # -- input ------------------------------------------------------------------------------

    def _on_points(self, msg: PointCloud2) -> None:
        arrival = time.monotonic()
        self.stats.arrival(arrival)
        deskew = self._config.deskew
        try:
            cloud = self._read_cloud(msg, deskew.enabled and deskew.source != 'azimuth')
        except CloudFormatError as err:
            self._reject_input(f'bad PointCloud2: {err}')
            return
        except Exception as err:  # noqa: BLE001 - an exception here would stop the executor
            self._reject_input(f'unreadable PointCloud2 ({type(err).__name__}: {err})')
            return
        if cloud.xyz.shape[0] == 0:
            self._reject_input(
                f'empty scan: all {cloud.num_raw} points are non-finite or zero'
                if cloud.num_raw else 'empty scan (0 points)'
            )  # fmt: skip
            return
        scan = _Scan(cloud.xyz, cloud.stamp_ns, cloud.frame_id, arrival, cloud.num_raw,
                     cloud.times)  # fmt: skip
        with self._slot_cond:
            while len(self._slot) >= self._config.node.backlog:
                self._slot.popleft()
                self.stats.add('dropped_busy')
            self._slot.append(scan)
            self._slot_cond.notify()

    def _read_cloud(self, msg: PointCloud2, with_times: bool) -> Any:
        """The cloud, with its per-point times when asked; a time field of the wrong datatype
        is logged and the cloud read without it (the scan is then not deskewed)."""
        if with_times:
            try:
                return cloud_to_numpy(msg, with_times=True)
            except CloudFormatError as err:
                cloud = cloud_to_numpy(msg)  # raises again when the fault is not the times
                self.get_logger().warning(
                    f'scan not deskewed: {err}', throttle_duration_sec=_THROTTLE_S
                )
                return cloud
        return cloud_to_numpy(msg)

    def _reject_input(self, reason: str) -> None:
        self.stats.add('skipped')
        self.stats.error(reason)
        self._note_failure(f'scan skipped: {reason}')

    def _note_failure(self, reason: str, level: str = 'warning') -> None:
        """One more scan without odometry: logged with the length of the run (throttled, but
        each line counts the scans since the run began, and a new run is always logged)."""
        line = self._failures.failed(reason, time.monotonic())
        if line is not None:
            getattr(self.get_logger(), level)(line)

    def _note_success(self) -> None:
        line = self._failures.succeeded(time.monotonic())
        if line is not None:
            self.get_logger().info(line)

    # -- worker -----------------------------------------------------------------------------

    def _work(self) -> None:
        while not self._stop.is_set():
            with self._slot_cond:
                if not self._slot:
                    self._slot_cond.wait(timeout=0.2)
                scan = self._slot.popleft() if self._slot else None
            if scan is None:
                self._apply_pending()  # a change made while no scan comes takes effect now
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
                if not self._scan_waiting():  # work the next scan may need, while it is awaited
                    self._odometry.idle(self._scan_waiting)
            except Exception as err:  # noqa: BLE001 - the worker must survive anything
                self.stats.add('failed')
                self.stats.error(f'{type(err).__name__}: {err}')
                self._note_failure(f'scan processing raised {type(err).__name__}: {err}', 'error')

    def _scan_waiting(self) -> bool:
        """Whether a scan waits for the worker (idle work stops between its steps then)."""
        with self._slot_cond:
            return bool(self._slot)

    def _process(self, scan: _Scan) -> None:
        # Only this thread touches the odometry state: parameter changes and resets are
        # handed over (self._pending, self._reset_requests) and applied here, between scans.
        self._apply_pending()
        self._apply_reset()
        epoch = self._reset_requests
        update = self._odometry.process(scan.xyz, scan.stamp_ns, scan.frame_id, scan.times)
        if self._reset_requests != epoch:  # reset while this scan was registered: drop it
            self._log_deskew()
            self._apply_reset()
            self.stats.add('dropped_reset')
            return
        cfg = self._config
        if update.publishable:
            T_odom_base = self._publish(update, cfg)
            extrinsic = self._extrinsic(update.frame_id, cfg)
            self._localisation.on_scan(scan.xyz, update, extrinsic, T_odom_base)
        latency_ms = (time.monotonic() - scan.arrival) * 1e3
        self.stats.finished(update, latency_ms, self._odometry_counts())
        self._log_update(update)

    def _odometry_counts(self) -> dict[str, int]:
        counts = {k: self._odometry.counts[k]
                  for k in ('tracking_rejected', 'deskewed', 'deskew_skipped')}  # fmt: skip
        checker = self._odometry.checker
        if checker is not None:
            counts.update({f'crosscheck_{k}': v for k, v in checker.counts.items()})
        counts.update(self._localisation.counts)
        return counts

    def _apply_reset(self) -> None:
        requests = self._reset_requests
        if requests != self._resets_done:
            self._odometry.reset()
            self._localisation.on_reset()
            self._resets_done = requests

    def _apply_pending(self) -> None:
        """Applies an accepted change (worker thread only: the odometry is its alone)."""
        with self._pending_lock:
            pending, self._pending = self._pending, None
        if pending is None:
            return
        cfg, registrar, plan = pending
        if plan.odometry:  # the tracker reads a changed section: a new map, the pose goes on
            old = self._odometry
            self._odometry = build_odometry(cfg, registrar or old.registrar)
            self._odometry.reset(pose=old.pose)
            # its cross-check may be mid-job (a child process): closed off the scan path
            threading.Thread(target=old.close, name='relato-close', daemon=True).start()
        else:
            crosscheck = None
            if plan.crosscheck and self._odometry.checker is not None:
                crosscheck = get_crosscheck(cfg, (registrar or self._odometry.registrar).network)
            self._odometry.reconfigure(registrar, cfg.node, crosscheck, cfg.deskew)
        self._mounting.clear()
        self.stats.add('parameter_changes')
        self.get_logger().info(
            f'parameters applied ({", ".join(sorted(plan.changed))}): {plan.describe()}'
        )

    def _log_deskew(self) -> None:
        """Why the compensation stage left the last scan as it was, if it did."""
        reason = self._odometry.last_deskew.reason
        if reason:
            self.get_logger().warning(reason, throttle_duration_sec=_THROTTLE_S)

    def _log_update(self, update: OdometryUpdate) -> None:
        """The log lines of one scan's outcome (after its messages are out)."""
        self._log_deskew()
        log = self.get_logger()
        tracker = self._odometry.tracker
        spacing = tracker.ring_spacing
        if spacing is not None and spacing != self._logged_rings:
            self._logged_rings = spacing  # once per reset (the tracker decides then)
            log.info(
                f'sensor rings {spacing:.2f} deg apart: '
                + (f'wide rings (tracking with {tracker.neighbours} covariance neighbours, '
                   f'pair fitness gate {self._config.verify.ring_min_fitness})'
                   if tracker.wide_rings else 'dense')
            )  # fmt: skip
        if isinstance(update, TrackedUpdate) and update.global_reason:
            log.info(f'global path ({update.path}): {update.global_reason}',
                     throttle_duration_sec=_THROTTLE_S)  # fmt: skip
        if update.reference_replaced:
            log.warning(f'reference replaced: {update.reason}')
        if update.status is Status.HELD:
            self._note_failure(f'holding a constant-velocity guess: {update.reason}')
        elif update.status in (Status.FAILED, Status.SKIPPED):
            self._note_failure(f'scan {update.status.value}: {update.reason}')
        else:
            self._note_success()

    # -- output -----------------------------------------------------------------------------

    def _extrinsic(self, frame_id: str, cfg: RelatoConfig) -> np.ndarray:
        """T_base_sensor for a cloud frame: identity, TF, or ``node.sensor_extrinsic``."""
        return self._mounting(frame_id, cfg.node)

    def _publish(self, update: OdometryUpdate, cfg: RelatoConfig) -> np.ndarray:
        out = scan_messages(update, self._extrinsic(update.frame_id, cfg), cfg.node)
        self._odom_pub.publish(out.odom)
        self._transform_pub.publish(out.pose)
        if out.tf is not None:
            self._tf.send(out.tf)
        if out.relative is not None:
            self._relative_pub.publish(out.relative)
        return out.T_odom_base

    def _publish_diagnostics(self) -> None:
        try:
            self._publish_diagnostics_once()
        except Exception as err:  # noqa: BLE001 - a timer callback must not stop the executor
            self.get_logger().error(f'diagnostics failed: {err}', throttle_duration_sec=10.0)

    def _publish_diagnostics_once(self) -> None:
        self.stats.set_counts(self._odometry_counts())  # cross-checks that ended meanwhile
        self._diag_pub.publish(
            diagnostics_msg(
                self.stats.snapshot(), self._config.node, self.get_name(),
                self.get_fully_qualified_name(), self.get_clock().now().to_msg(),
            )
        )  # fmt: skip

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
            # (one call at a time: the service's callback group is mutually exclusive)
            registrar = self._service_registrar
            # the first call starts the helper process of cold pairs; later ones use both cores
            registrar.start_helper()
            result = registrar.register(source.xyz, target.xyz, initial_guess=guess)
        except (RelatoError, ValueError, RuntimeError) as err:
            response.message = f'{type(err).__name__}: {err}'
            return response
        except Exception as err:  # noqa: BLE001 - a service callback must never raise
            response.message = f'unexpected {type(err).__name__}: {err}'
            return response
        return fill_register_response(response, result)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        # Answered at once: the worker applies the reset before its next scan, and a scan being
        # registered right now is not published.
        with self._slot_cond:
            if self._slot:
                self.stats.add('dropped_reset', len(self._slot))
            self._slot.clear()
            self._reset_requests += 1
        self.get_logger().info('reset: reference cleared, pose back to identity')
        response.success = True
        response.message = 'odometry reset: the next scan is the origin of odom'
        return response

    # -- parameters -------------------------------------------------------------------------

    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        """Validates a change (the whole config, and the pipeline it needs); applies nothing."""
        unknown = [p.name for p in params if not self.has_parameter(p.name)]
        if unknown:  # (undeclared names reach here: the node allows them only to say this)
            known = self.list_parameters([], 0).names
            return SetParametersResult(
                successful=False, reason='; '.join(unknown_reason(n, known) for n in unknown)
            )
        try:
            new = apply_changes(self._config, {p.name: p.value for p in params})
        except ConfigError as err:
            return SetParametersResult(successful=False, reason=str(err))
        refusal = run_time_refusal(self._config, new)
        if refusal is not None:
            return SetParametersResult(successful=False, reason=refusal)
        plan = plan_rebuild(self._config, new)
        registrars = None
        if plan.registrars:
            keep = None if plan.network else self._odometry.registrar.network
            try:  # built here: weights that cannot be loaded refuse the change
                registrars = build_registrars(new, keep)
            except Exception as err:  # noqa: BLE001 - any failure refuses, none escapes
                return SetParametersResult(
                    successful=False, reason=f'the pipeline cannot be built: {err}'
                )
        self._accepted = (new, plan, registrars)
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params: list[Any]) -> None:
        """Applies the change :meth:`_on_set_parameters` accepted: the config and the service's
        registrar here, the odometry's part in the worker (between scans, or when idle)."""
        if self._accepted is None:
            return
        new, plan, registrars = self._accepted
        self._accepted = None
        old, self._config = self._config, new
        registrar = None
        if registrars is not None:
            registrar, service_registrar = registrars
            replaced, self._service_registrar = self._service_registrar, service_registrar
            replaced.close()  # its helper process (a call still on it prepares here instead)
        with self._pending_lock:
            if self._pending is not None:  # not applied yet: keep what the earlier one needs
                _, earlier_registrar, earlier = self._pending
                registrar = registrar or earlier_registrar
                plan = earlier | plan
            self._pending = (new, registrar, plan)
        with self._slot_cond:
            self._slot_cond.notify()  # an idle worker applies it now
        self._recreate_ros_interfaces(old, new)

    def _recreate_ros_interfaces(self, old: RelatoConfig, new: RelatoConfig) -> None:
        """The subscription (QoS) and the diagnostics timer (period) of a changed ``node``."""
        if _qos(old) != _qos(new):
            self.destroy_subscription(self._points_sub)
            self._points_sub = self._subscribe()
            self.get_logger().info("'points' subscription re-created with the new QoS")
        if old.node.diagnostics_period != new.node.diagnostics_period:
            self._diag_timer.cancel()
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(
                new.node.diagnostics_period, self._publish_diagnostics
            )


def make_executor(context: Any = None) -> PoolExecutor:
    """The executor ``main()`` spins the node with (tests spinning it in-process use it too)."""
    return PoolExecutor(num_threads=_EXECUTOR_THREADS, context=context)


def main(args: list[str] | None = None) -> None:
    """Entry point of ``registration_node`` (``ros2 run relato_ros registration_node``).

    Exits 2 with one line when it cannot start (an unknown or invalid parameter, missing
    weights), 0 on Ctrl-C at any moment (while starting, running or shutting down).
    """
    code = 0
    try:
        code = _run(args)
    except KeyboardInterrupt:  # a Ctrl-C while shutting down after a first one
        pass
    finally:
        try:
            rclpy.try_shutdown()
        except KeyboardInterrupt:
            pass
    if code:
        raise SystemExit(code)


def _run(args: list[str] | None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        # the executor first: the node logs 'ready' when it is built, and a Ctrl-C right after
        # must not land inside the executor's construction (rclpy then prints a traceback from
        # a half-built guard condition's __del__)
        executor = make_executor()
        node = RegistrationNode()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RelatoError as err:  # invalid parameters, missing weights
        hint = ''
        if 'weights' in str(err):
            hint = ' (to run without the network: -p pipeline.coarse:=fpfh)'
        rclpy.logging.get_logger('registration_node').fatal(f'cannot start: {err}{hint}')
        return 2
    finally:
        if node is not None:
            node.destroy_node()
    return 0


if __name__ == '__main__':
    main()

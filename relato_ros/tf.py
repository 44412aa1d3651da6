"""TF for ``registration_node``: ``odom -> base_link`` on ``/tf``, the mounting from TF.

Three backends, the first that imports wins (:data:`BACKENDS`):

* ``'tf2_ros'`` (a full ROS 2 install): ``tf2_ros.TransformBroadcaster`` for ``/tf`` and a
  ``tf2_ros.Buffer`` + ``TransformListener`` for the mounting lookups.
* ``'tf2_msgs'`` (the PyPI wheels: no tf2_ros; ``tf2_msgs`` is the system's or
  ``third_party/tf2_msgs``, which tools/setup.sh builds where there is none): a
  ``tf2_msgs/TFMessage`` publisher on ``/tf`` with the QoS of tf2_ros's broadcaster (reliable,
  volatile, depth 100), and a :class:`StaticTfBuffer` fed by a ``/tf_static`` subscription with the
  QoS of tf2_ros's static listener (reliable, transient local, depth 100), so a mounting latched
  before the node started arrives too.
* ``'none'``: no TF; the mounting comes from ``node.sensor_extrinsic`` (one INFO line says so).

Per odometry the node publishes one TFMessage with one transform: ``odom_frame -> base_frame``
(REP 105), equal to the pose on ``odom``; with ``node.invert_tf`` (another node owns the base's
parent, e.g. a localizer publishing ``map -> odom`` from a different odometry) its inverse,
``base_frame -> odom_frame``. ``node.publish_tf`` false: nothing. The message itself is built
with the scan's others (:func:`relato_ros.messages.odometry_transform`).

The mounting of each cloud frame (:class:`Mounting`): kept once found; a frame TF does not have
yet gets ``node.sensor_extrinsic`` meanwhile, TF being asked again when ``/tf_static`` brings
something new or :data:`MOUNTING_RETRY_S` passed (not on every scan).

Transforms are ``(4, 4)`` named for what they map: ``T_target_source`` maps ``source`` coordinates
into ``target`` (a TF edge ``parent -> child`` is ``T_parent_child``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from relato_core.config import NodeConfig
from relato_core.errors import DataError, RelatoError
from relato_core.geometry.transforms import xyzrpy_to_transform
from relato_ros.messages import odometry_transform
from relato_ros.transforms_msg import transform_msg_to_matrix

__all__ = [
    'BACKENDS',
    'TF_STATIC_TOPIC',
    'TF_TOPIC',
    'Mounting',
    'NodeTf',
    'StaticTfBuffer',
    'TfLookupError',
    'make_node_tf',
    'odometry_transform',
    'static_listener_qos',
    'tf_broadcaster_qos',
]

TF_TOPIC = '/tf'
TF_STATIC_TOPIC = '/tf_static'
# s between two lookups of a mounting TF did not have (sooner when /tf_static brings any)
MOUNTING_RETRY_S = 1.0


class TfLookupError(RelatoError):
    """No chain of transforms joins the two frames (yet)."""


def tf_broadcaster_qos() -> Any:
    """tf2_ros's ``DynamicBroadcasterQoS``: reliable, volatile, keep last 100."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=100,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def static_listener_qos() -> Any:
    """tf2_ros's ``StaticListenerQoS``: reliable, transient local, keep last 100."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=100,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


class StaticTfBuffer:
    """The static TF tree of the ``TFMessage`` s seen so far, and lookups across it (thread-safe).

    Each child frame has one parent (as in tf2): a later transform for the same child replaces
    the earlier one. Transforms with empty or equal frame names, or a zero / non-finite
    quaternion, are refused (counted in :attr:`rejected`, the reason in :attr:`last_error`).
    :attr:`version` counts the messages that brought a transform.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._parents: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, T_parent_child)
        self.rejected = 0
        self.last_error = ''
        self.version = 0

    def add_message(self, msg: Any) -> int:
        """Adds the transforms of a ``tf2_msgs/TFMessage``; returns how many were accepted."""
        return self.add(msg.transforms)

    def add(self, transforms: Iterable[Any]) -> int:
        """Adds ``geometry_msgs/TransformStamped`` s; returns how many were accepted."""
        accepted = 0
        for tf in transforms:
            parent, child = tf.header.frame_id.lstrip('/'), tf.child_frame_id.lstrip('/')
            try:
                if not parent or not child or parent == child:
                    raise DataError(f'bad frame names {parent!r} -> {child!r}')
                T = transform_msg_to_matrix(tf.transform)
            except DataError as err:
                with self._lock:
                    self.rejected += 1
                    self.last_error = f'{tf.header.frame_id} -> {tf.child_frame_id}: {err}'
                continue
            with self._lock:
                self._parents[child] = (parent, T)
            accepted += 1
        if accepted:
            with self._lock:
                self.version += 1
        return accepted

    def frames(self) -> set[str]:
        with self._lock:
            return set(self._parents) | {p for p, _ in self._parents.values()}

    def _to_root(self, frame: str) -> dict[str, np.ndarray]:
        """``{ancestor: T_ancestor_frame}`` from ``frame`` itself up to its root, in order."""
        chain = {frame: np.eye(4)}
        T, f = np.eye(4), frame
        while f in self._parents:
            parent, T_parent_f = self._parents[f]
            T = T_parent_f @ T
            f = parent
            if f in chain:  # a cycle (bad input): stop at it
                break
            chain[f] = T
        return chain

    def lookup(self, target: str, source: str) -> np.ndarray:
        """``T_target_source`` ``(4, 4)`` float64 (maps ``source`` coordinates into ``target``).

        Raises:
            TfLookupError: the frames are not connected in the tree.
        """
        target, source = target.lstrip('/'), source.lstrip('/')
        with self._lock:
            up_source, up_target = self._to_root(source), self._to_root(target)
        for ancestor, T_ancestor_source in up_source.items():
            if ancestor in up_target:
                return np.linalg.inv(up_target[ancestor]) @ T_ancestor_source
        known = ', '.join(sorted(self.frames())) or 'none'
        raise TfLookupError(
            f'no static transform joins {target!r} and {source!r} (frames on /tf_static: {known})'
        )


class NodeTf:
    """What the node does with TF, whatever the backend (:func:`make_node_tf` builds it).

    Args:
        backend: ``'tf2_ros'``, ``'tf2_msgs'`` or ``'none'``.
        send: publishes one ``TransformStamped`` on ``/tf`` (None: no TF).
        lookup: ``(target, source) -> T_target_source``, raising on failure (None: no TF).
        version: how many times the transforms ``lookup`` reads changed (None: not known).
    """

    def __init__(
        self,
        backend: str,
        send: Callable[[Any], None] | None = None,
        lookup: Callable[[str, str], np.ndarray] | None = None,
        keep: tuple[Any, ...] = (),
        version: Callable[[], int] | None = None,
    ) -> None:
        self.backend = backend
        self._send = send
        self._lookup = lookup
        self._keep = keep  # publishers, subscriptions, listeners: alive as long as this
        self._version = version

    @property
    def version(self) -> int | None:
        """Changes seen by :meth:`lookup` so far (``/tf_static`` messages), or None where the
        backend does not say (tf2_ros: its buffer fills behind the node's back)."""
        return None if self._version is None else self._version()

    @property
    def can_publish(self) -> bool:
        return self._send is not None

    @property
    def can_lookup(self) -> bool:
        return self._lookup is not None

    def send(self, msg: Any) -> bool:
        """Publishes one ``TransformStamped`` on ``/tf`` (the map's ``map -> odom``); whether
        there is a TF to publish on."""
        if self._send is None:
            return False
        self._send(msg)
        return True

    def publish_odometry(self, T_odom_base: np.ndarray, stamp: Any, cfg: NodeConfig) -> Any:
        """Publishes the TF of one odometry (``node.publish_tf``); returns it, or None."""
        if self._send is None or not cfg.publish_tf:
            return None
        msg = odometry_transform(T_odom_base, stamp, cfg)
        self._send(msg)
        return msg

    def lookup(self, target: str, source: str) -> np.ndarray:
        """``T_target_source`` ``(4, 4)`` from TF (the mounting: ``lookup(base, sensor)``).

        Raises:
            TfLookupError: no TF here, or the frames are not (yet) connected.
        """
        if self._lookup is None:
            raise TfLookupError('no TF in this install (neither tf2_ros nor tf2_msgs)')
        try:
            return self._lookup(target, source)
        except TfLookupError:
            raise
        except Exception as err:  # noqa: BLE001 - tf2 raises several unrelated types
            raise TfLookupError(f'{type(err).__name__}: {err}') from err


class Mounting:
    """``T_base_sensor`` of a cloud frame: the identity for the base itself, else from TF
    (``node.use_tf_extrinsic``), else ``node.sensor_extrinsic``.

    A mounting found (in TF, or the parameter where TF is not asked) is kept until
    :meth:`clear` (the node clears it on a parameter change) and logged once at INFO. One that
    TF does not have (yet) is not kept, so that it is used once it appears: until then each
    scan gets the parameter's transform (computed once per value), TF being asked again when
    ``/tf_static`` brought anything new (:attr:`NodeTf.version`) or ``retry_s`` passed.

    Args:
        tf: the node's TF.
        log: the node's logger.
        retry_s: seconds between two lookups of a frame TF did not have.
        throttle_s: the least seconds between two warnings that TF has none.
        clock: monotonic seconds.
    """

    def __init__(
        self,
        tf: NodeTf,
        log: Any,
        retry_s: float = MOUNTING_RETRY_S,
        throttle_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._tf, self._log, self._clock = tf, log, clock
        self._retry_s, self._throttle_s = retry_s, throttle_s
        self._found: dict[str, np.ndarray] = {}
        # frame -> (when TF is asked again, NodeTf.version before the failed lookup)
        self._missing: dict[str, tuple[float, int | None]] = {}
        self._parameter: tuple[tuple[float, ...], np.ndarray] | None = None

    def clear(self) -> None:
        """Forgets every mounting (the frames or the parameters may have changed)."""
        self._found.clear()
        self._missing.clear()

    def __call__(self, frame_id: str, cfg: NodeConfig) -> np.ndarray:
        """``(4, 4)`` T_base_sensor for clouds in ``frame_id`` (``cfg``: the node section)."""
        if frame_id == cfg.base_frame:
            return np.eye(4)
        found = self._found.get(frame_id)
        if found is not None:
            return found
        T = self._from_parameter(cfg)
        if not (self._tf.can_lookup and cfg.use_tf_extrinsic):
            return self._keep(frame_id, T, 'node.sensor_extrinsic', cfg)
        now, version = self._clock(), self._tf.version
        missing = self._missing.get(frame_id)
        if missing is not None and now < missing[0] and (version is None or version == missing[1]):
            return T  # TF had none a moment ago and nothing new came since
        try:
            found = self._tf.lookup(cfg.base_frame, frame_id)
        except TfLookupError as err:
            self._missing[frame_id] = (now + self._retry_s, version)
            self._log.warning(
                f'no TF {cfg.base_frame} <- {frame_id} ({err}); using node.sensor_extrinsic',
                throttle_duration_sec=self._throttle_s,
            )
            return T
        self._missing.pop(frame_id, None)
        return self._keep(frame_id, found, 'TF', cfg)

    def _from_parameter(self, cfg: NodeConfig) -> np.ndarray:
        key = tuple(float(v) for v in cfg.sensor_extrinsic)
        if self._parameter is None or self._parameter[0] != key:
            T = xyzrpy_to_transform(np.asarray(cfg.sensor_extrinsic))
            self._parameter = (key, np.asarray(T, np.float64))
        return self._parameter[1]

    def _keep(self, frame_id: str, T: np.ndarray, source: str, cfg: NodeConfig) -> np.ndarray:
        self._log.info(f'mounting {cfg.base_frame} <- {frame_id} from {source}')
        self._found[frame_id] = T
        return T


def _tf2_ros_backend(node: Any) -> NodeTf:
    import rclpy.time
    import tf2_ros

    broadcaster = tf2_ros.TransformBroadcaster(node)
    buffer = tf2_ros.Buffer()
    listener = tf2_ros.TransformListener(buffer, node)

    def lookup(target: str, source: str) -> np.ndarray:
        tf = buffer.lookup_transform(target, source, rclpy.time.Time())
        return transform_msg_to_matrix(tf.transform)

    return NodeTf('tf2_ros', broadcaster.sendTransform, lookup, (broadcaster, listener))


def _tf2_msgs_backend(node: Any) -> NodeTf:
    from tf2_msgs.msg import TFMessage

    publisher = node.create_publisher(TFMessage, TF_TOPIC, tf_broadcaster_qos())
    static = StaticTfBuffer()

    def on_static(msg: Any) -> None:
        before = static.rejected
        static.add_message(msg)
        if static.rejected != before:
            node.get_logger().warning(f'/tf_static: transform refused: {static.last_error}')

    subscription = node.create_subscription(
        TFMessage, TF_STATIC_TOPIC, on_static, static_listener_qos()
    )

    def send(msg: Any) -> None:
        publisher.publish(TFMessage(transforms=[msg]))

    return NodeTf('tf2_msgs', send, static.lookup, (publisher, subscription, static),
                  lambda: static.version)  # fmt: skip


# tried in this order; the first whose imports succeed is used
BACKENDS: dict[str, Callable[[Any], NodeTf]] = {
    'tf2_ros': _tf2_ros_backend,
    'tf2_msgs': _tf2_msgs_backend,
}


def make_node_tf(node: Any, backends: Iterable[str] | None = None) -> NodeTf:
    """The TF of ``node``: the first of ``backends`` (default: :data:`BACKENDS`) that imports.

    Logs which one at INFO, and what is missing when none does.
    """
    log = node.get_logger()
    for name in backends if backends is not None else BACKENDS:
        try:
            tf = BACKENDS[name](node)
        except ImportError:
            continue
        log.info(
            f'TF via {name}: publishes {TF_TOPIC}; mounting from TF'
            + (f' ({TF_STATIC_TOPIC})' if name == 'tf2_msgs' else '')
        )
        return tf
    log.info(
        'neither tf2_ros nor tf2_msgs is installed: no TF is published and the mounting comes '
        "from 'node.sensor_extrinsic' (the pose is still on 'odom' and 'transform'); "
        'tools/setup.sh builds tf2_msgs'
    )
    return NodeTf('none')

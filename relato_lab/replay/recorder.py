"""The replay's own rclpy node: it publishes the bag's clouds and records what the node says.

Raw (serialized) subscriptions to the node's ``/odom``, ``/tf``, ``/relative_transform`` and
``/diagnostics``: each message is kept as received, with its arrival time and header stamp, to
be written into the output bag at the end (sqlite3 objects stay in the thread that made them).
The ``/diagnostics`` counters say when the node has finished with a scan (:data:`DONE_COUNTERS`).
"""

from __future__ import annotations

import threading
import time
from typing import Any

__all__ = ['DONE_COUNTERS', 'RECORDED_TOPICS', 'Recorder']

# /diagnostics counters of the node whose sum is the number of scans it has finished with
DONE_COUNTERS = (
    'processed',
    'skipped',
    'failed',
    'dropped_busy',
    'dropped_stale',
    'dropped_reset',
)
RECORDED_TOPICS = {
    '/odom': 'nav_msgs/msg/Odometry',
    '/tf': 'tf2_msgs/msg/TFMessage',
    '/relative_transform': 'geometry_msgs/msg/TransformStamped',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}
_NS = 1_000_000_000


class Recorder:
    """The replay's own rclpy node: publisher of clouds, raw subscriptions written to the bag."""

    def __init__(self, context: Any, topic: str, store: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        self.node = Node('relato_replay', context=context)
        reliable = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=100,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
        self.publisher = self.node.create_publisher(PointCloud2, topic, reliable)
        self.tf_static = None
        classes: dict[str, Any] = {'/odom': Odometry, '/relative_transform': TransformStamped}
        classes['/diagnostics'] = DiagnosticArray
        try:
            from tf2_msgs.msg import TFMessage

            from relato_ros.tf import TF_STATIC_TOPIC, tf_broadcaster_qos

            latched = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=1,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL,
            )
            self.tf_static = self.node.create_publisher(TFMessage, TF_STATIC_TOPIC, latched)
            classes['/tf'] = TFMessage
        except ImportError:  # no tf2_msgs (tools/setup.sh builds it): no /tf to record
            pass
        self.store = store
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)
        self.odom_arrival: dict[int, float] = {}
        self.relative_stamps: set[int] = set()
        self.counters: dict[str, int] = {}
        self.diagnostics = 0
        # sqlite3 objects stay in the thread that made them: the bag is written at the end;
        # (topic, monotonic arrival, header stamp ns or None, serialized message)
        self.recorded: list[tuple[str, float, int | None, bytes]] = []
        self.subscriptions = [
            self.node.create_subscription(
                classes[name],
                name,
                self._callback(name),
                tf_broadcaster_qos() if name == '/tf' else reliable,
                raw=True,
            )  # fmt: skip
            for name in RECORDED_TOPICS
            if name in classes
        ]

    def _callback(self, name: str):
        msgtype = RECORDED_TOPICS[name]

        def on_message(raw: bytes) -> None:
            now = time.monotonic()
            msg = self.store.deserialize_cdr(raw, msgtype)
            header = getattr(msg, 'header', None)
            if name == '/tf' and msg.transforms:
                header = msg.transforms[0].header
            stamp = None
            if header is not None and name != '/diagnostics':
                stamp = header.stamp.sec * _NS + header.stamp.nanosec
            with self.changed:
                self.recorded.append((name, now, stamp, raw))
                if name == '/odom':
                    self.odom_arrival.setdefault(stamp, now)
                elif name == '/relative_transform':
                    self.relative_stamps.add(stamp)
                elif name == '/diagnostics':
                    self.diagnostics += 1
                    for status in msg.status:
                        values = {kv.key: kv.value for kv in status.values}
                        if all(k in values for k in ('received', 'processed', 'failed')):
                            self.counters = {
                                k: int(v) for k, v in values.items() if v.lstrip('-').isdigit()
                            }
                self.changed.notify_all()

        return on_message

    def node_done(self) -> int:
        """Scans the node has finished with, by its own counters (lock held by the caller)."""
        return sum(self.counters.get(k, 0) for k in DONE_COUNTERS)

    def subscriber_count(self) -> int:
        return self.publisher.get_subscription_count()

"""What the registration_node tests share: DDS env, a client node that records, KITTI scans.

Not a test module. Every process that moves KITTI-sized clouds must load the big shared-memory
Fast DDS profile, and the tests run on a private ROS domain: both are set here (at import, i.e.
before any rclpy context exists) when the environment does not set them already.
"""

from __future__ import annotations

import os
import random
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(101, 200)))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault(
    'FASTRTPS_DEFAULT_PROFILES_FILE', str(ROOT / 'config' / 'fastdds_big_shm.xml')
)

# FPFH + RANSAC as the global stage: no network weights needed, any yaw, ~1-3 s per pair here.
FAST_PARAMS = {
    'pipeline.coarse': 'fpfh',
    'pipeline.ransac_max_iterations': 20000,
    'preprocess.refine_voxel_size': 0.8,
}


def ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def yawed(seq: Any, frame: int, yaw: float) -> np.ndarray:
    """Scan ``frame`` as seen by the sensor turned by ``yaw`` about z (``Rz(yaw) p``)."""
    from relato_core.geometry.transforms import rot_z

    xyz = seq.scan(frame)[:, :3].astype(np.float64)
    return xyz @ rot_z(yaw)[:3, :3].T


def pose_matrix(pose: Any) -> np.ndarray:
    """(4, 4) of a geometry_msgs/Pose."""
    from relato_core.geometry.transforms import matrix_from_quaternion

    q = pose.orientation
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion(np.array([q.x, q.y, q.z, q.w]))
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T


class Recorder:
    """A client node: publishes on ``points``, records ``odom`` and friends, calls services."""

    def __init__(self, context: Any, namespace: str = '') -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from std_srvs.srv import Trigger

        from relato_interfaces.srv import RegisterClouds

        self.node = Node('relato_test_client', context=context)
        self.lock = threading.Condition()
        self.odom: list[Any] = []
        self.transform: list[Any] = []
        self.relative: list[Any] = []
        self.diagnostics: list[Any] = []
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.points = self.node.create_publisher(PointCloud2, f'{namespace}points', qos)
        for topic, kind, store in (
            ('odom', Odometry, self.odom),
            ('transform', TransformStamped, self.transform),
            ('relative_transform', TransformStamped, self.relative),
            ('/diagnostics', DiagnosticArray, self.diagnostics),
        ):
            name = topic if topic.startswith('/') else f'{namespace}{topic}'
            self.node.create_subscription(kind, name, self._store(store), 10)
        self.register = self.node.create_client(RegisterClouds, f'{namespace}register_clouds')
        self.reset = self.node.create_client(Trigger, f'{namespace}reset')
        self.executor = MultiThreadedExecutor(num_threads=2, context=context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def _store(self, store: list[Any]) -> Callable[[Any], None]:
        def callback(msg: Any) -> None:
            with self.lock:
                store.append(msg)
                self.lock.notify_all()

        return callback

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self.lock:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.lock.wait(left)
        return True

    def wait_for_subscriber(self, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while self.points.get_subscription_count() == 0:
            if time.monotonic() > deadline:
                raise TimeoutError("nobody subscribes to 'points'")
            time.sleep(0.05)

    def publish(self, xyz: np.ndarray, stamp_ns: int, frame_id: str = 'velodyne') -> None:
        from relato_ros.pointcloud import numpy_to_cloud

        self.points.publish(numpy_to_cloud(xyz, frame_id=frame_id, stamp_ns=stamp_ns))

    def publish_and_wait_odom(self, xyz: np.ndarray, stamp_ns: int, timeout: float = 30.0,
                              frame_id: str = 'velodyne') -> Any:  # fmt: skip
        """Publishes one scan and returns the odometry message stamped with it.

        Over a best-effort subscription a 2 MB cloud can be lost in transport; the scan is sent
        again (same stamp: a second copy that does arrive is skipped as a duplicate) when no
        odometry came back within a third of ``timeout``.
        """
        sec, nanosec = divmod(stamp_ns, 10**9)

        def arrived() -> bool:
            return any(
                m.header.stamp.sec == sec and m.header.stamp.nanosec == nanosec for m in self.odom
            )

        for _ in range(3):
            self.publish(xyz, stamp_ns, frame_id)
            if self.wait_for(arrived, timeout / 3.0):
                break
        else:
            raise TimeoutError(f'no odom for the scan stamped {stamp_ns} ns within {timeout} s')
        with self.lock:
            return next(
                m for m in self.odom
                if m.header.stamp.sec == sec and m.header.stamp.nanosec == nanosec
            )  # fmt: skip

    def call(self, client: Any, request: Any, timeout: float = 60.0) -> Any:
        if not client.wait_for_service(timeout_sec=20.0):
            raise TimeoutError(f'service {client.srv_name} not available')
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise TimeoutError(f'{client.srv_name} did not answer within {timeout} s')
            time.sleep(0.02)
        return future.result()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()


def diagnostics_values(msg: Any) -> dict[str, str]:
    (status,) = msg.status
    return {kv.key: kv.value for kv in status.values}

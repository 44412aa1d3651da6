"""What the registration_node tests share: DDS env, a client node that records, KITTI scans,
an in-process node on its own context, waits on the node's counters, and a gate that makes the
node's worker busy by construction.

Not a test module. Every process that moves KITTI-sized clouds must load the big shared-memory
Fast DDS profile, and the tests run on a private ROS domain: both are set here (at import, i.e.
before any rclpy context exists) when the environment does not set them already.

Nothing here waits on a sleep for something to happen: waits are on messages (``Recorder``),
on the node's counters (``wait_counts``, ``settle``) or on events (``WorkerGate``), each with a
generous timeout that only bounds a failure.
"""

from __future__ import annotations

import os
import random
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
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
    'fpfh.ransac_max_iterations': 20000,
    'preprocess.refine_voxel_size': 0.8,
}


# GICP from the constant-velocity guess as the only stage: no network weights, ~0.1-0.5 s a scan.
# Reliable QoS: nothing lost in transport, so every message sent can be accounted for.
GICP_PARAMS = {
    'pipeline.coarse': 'none',
    'pipeline.threads': 1,
    'preprocess.refine_voxel_size': 0.8,
    'node.reliable_qos': True,
}

# The counters that say the node is done with a received scan, one way or another.
DONE = ('processed', 'skipped', 'failed', 'dropped_busy', 'dropped_stale', 'dropped_reset')
# Bounds for waits that normally end in well under a second: long enough for a loaded machine,
# short enough that a hang fails the test instead of the run.
WAIT_S = 60.0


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

    def __init__(self, context: Any, namespace: str = '', depth: int = 10) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from std_srvs.srv import Trigger

        from relato_interfaces.srv import RegisterClouds
        from relato_ros.executor import PoolExecutor

        self.node = Node('relato_test_client', context=context)
        self.sent = 0  # scans published on 'points' (the node has them all once settled)
        self.lock = threading.Condition()
        self.odom: list[Any] = []
        self.transform: list[Any] = []
        self.relative: list[Any] = []
        self.diagnostics: list[Any] = []
        # depth: a reliable KEEP_LAST writer forgets an unacknowledged scan past it
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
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
        self.executor = PoolExecutor(num_threads=2, context=context)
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
        self.sent += 1

    def publish_and_wait_odom(self, xyz: np.ndarray, stamp_ns: int, timeout: float = 30.0,
                              frame_id: str = 'velodyne') -> Any:  # fmt: skip
        """Publishes one scan and returns the odometry message stamped with it.

        Over a best-effort subscription a 2 MB cloud can be lost in transport; the scan is sent
        again (same stamp: a second copy that does arrive is skipped as a duplicate) when no
        odometry came back within a third of ``timeout``.
        """
        sec, nanosec = divmod(stamp_ns, 10**9)
        with self.lock:
            start = len(self.odom)  # only odometry that arrives from now on is this scan's: an
            # earlier test may have published the same stamp (found by a random test order)

        def arrived() -> bool:
            return any(
                m.header.stamp.sec == sec and m.header.stamp.nanosec == nanosec
                for m in self.odom[start:]
            )

        for _ in range(3):
            self.publish(xyz, stamp_ns, frame_id)
            if self.wait_for(arrived, timeout / 3.0):
                break
        else:
            raise TimeoutError(f'no odom for the scan stamped {stamp_ns} ns within {timeout} s')
        with self.lock:
            return next(
                m for m in self.odom[start:]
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


def stamp_of(msg: Any) -> int:
    """The header stamp of ``msg`` in ns."""
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def odom_at(client: Recorder, stamp_ns: int) -> list[Any]:
    """The odometry messages ``client`` received for the scan stamped ``stamp_ns``."""
    with client.lock:
        return [m for m in client.odom if stamp_of(m) == stamp_ns]


def chain(ref: dict, i: int, j: int) -> np.ndarray:
    """``T_i_j`` from consecutive reference pairs ``ref[(k, k + 1)]``."""
    T = np.eye(4)
    for k in range(i, j):
        T = T @ ref[(k, k + 1)]
    return T


def kitti_scans(seq_dir: Path, frames: int = 11) -> tuple[list[np.ndarray], dict]:
    """KITTI 00 frames ``0..frames-1`` (every second point, float64 xyz) and reference pairs."""
    from relato_lab.data.kitti import KittiSequence

    seq = KittiSequence(seq_dir)
    scans = [seq.scan(i)[::2, :3].astype(np.float64) for i in range(frames)]
    ref = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
    return scans, ref


def bag_to_rclpy(layout: Any) -> Any:
    """A fuzzing layout (``test_pointcloud_fuzz``) as an rclpy PointCloud2, through CDR."""
    from rclpy.serialization import deserialize_message
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import PointCloud2
    from test_pointcloud_fuzz import to_bag

    store = get_typestore(Stores.ROS2_JAZZY)
    raw = store.serialize_cdr(to_bag(layout, 'numpy'), 'sensor_msgs/msg/PointCloud2')
    return deserialize_message(bytes(raw), PointCloud2)


@dataclass
class NodeSystem:
    """A registration_node and a ``Recorder`` on one private rclpy context."""

    node: Any
    client: Recorder
    context: Any


@contextmanager
def running_node(params: dict[str, Any], publisher_depth: int = 10) -> Iterator[NodeSystem]:
    """A ``RegistrationNode`` with ``params`` spinning in this process, and a client for it
    (its ``points`` publisher keeps ``publisher_depth`` scans for the reliable delivery)."""
    import rclpy
    from rclpy.parameter import Parameter

    from relato_ros.node import RegistrationNode, make_executor

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    node = RegistrationNode(context=ctx, parameter_overrides=overrides)
    executor = make_executor(ctx)  # as main() spins it
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    client = Recorder(ctx, depth=publisher_depth)
    try:
        client.wait_for_subscriber()
        yield NodeSystem(node, client, ctx)
    finally:
        client.close()
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def finished(counts: dict[str, int]) -> int:
    """How many received scans the node is done with."""
    return sum(counts.get(k, 0) for k in DONE)


def _poll(check: Callable[[], dict[str, int] | None], timeout: float, what: str) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        result = check()
        if result is not None:
            return result
        if time.monotonic() > deadline:
            raise AssertionError(what)
        time.sleep(0.02)  # polling period of a counter, not a wait for something to happen


def wait_counts(node: Any, timeout: float = WAIT_S, **at_least: int) -> dict[str, int]:
    """Waits until every named counter of ``node.stats`` reaches its value; returns them all."""
    last: dict[str, int] = {}

    def check() -> dict[str, int] | None:
        last.update(node.stats.snapshot_counts())
        return dict(last) if all(last[k] >= v for k, v in at_least.items()) else None

    return _poll(check, timeout, f'counts never reached {at_least}: {last}')


def settle(
    node: Any, before: dict[str, int] | None = None, n: int = 0, timeout: float = WAIT_S
) -> dict[str, int]:
    """Waits until ``n`` more scans than in ``before`` arrived and the node is done with all.

    ``settle(node)`` waits until the node is idle (every received scan finished with).
    """
    base = 0 if before is None else before['received']
    last: dict[str, int] = {}

    def check() -> dict[str, int] | None:
        last.update(node.stats.snapshot_counts())
        ok = last['received'] - base >= n and finished(last) == last['received']
        return dict(last) if ok else None

    return _poll(check, timeout, f'node never settled: {last} (before: {before}, {n} more)')


class WorkerGate:
    """The node's real odometry wrapped so that each scan it processes waits for the test.

    ``entered`` is set when the worker is inside ``process`` (blocked); ``open()`` lets every
    scan through from then on, ``allow(k)`` lets ``k`` more through. ``calls`` counts the scans
    that started. Everything else is the wrapped odometry's. Gating the odometry (not its
    registrar) holds the worker whichever path, tracking or global, would answer.
    """

    def __init__(self, inner: Any, timeout: float = WAIT_S) -> None:
        self.inner = inner
        self.timeout = timeout
        self.entered = threading.Event()
        self.calls = 0
        self._tokens = threading.Semaphore(0)
        self._open = threading.Event()
        self._lock = threading.Lock()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def allow(self, k: int = 1) -> None:
        for _ in range(k):
            self._tokens.release()

    def open(self) -> None:
        self._open.set()
        self.allow(1)  # wakes a call waiting now

    def process(self, *args: Any, **kwargs: Any) -> Any:
        with self._lock:
            self.calls += 1
        self.entered.set()
        deadline = time.monotonic() + self.timeout
        while not self._open.is_set():
            if self._tokens.acquire(timeout=0.1):
                break
            if time.monotonic() > deadline:
                raise TimeoutError('WorkerGate: the test never let this scan through')
        return self.inner.process(*args, **kwargs)


def wait_waiting_scan(node: Any, timeout: float = WAIT_S) -> None:
    """Waits until a scan waits in the node's backlog (``received`` is counted before that)."""

    def check() -> dict | None:
        return {} if len(node._slot) else None  # noqa: SLF001 - see gated_worker

    _poll(check, timeout, 'no scan ever waited in the slot')


@contextmanager
def gated_worker(node: Any) -> Iterator[WorkerGate]:
    """Puts a closed ``WorkerGate`` around the node's odometry for the block.

    The one place that reaches into the node's internals. Call it while the worker is idle
    (between scans): the worker takes ``node._odometry`` afresh for every scan.
    """
    inner = node._odometry  # noqa: SLF001 - the seam for a test double around a real part
    gate = WorkerGate(inner)
    node._odometry = gate  # noqa: SLF001
    try:
        yield gate
    finally:
        gate.open()
        if node._odometry is gate:  # noqa: SLF001 - a rebuild inside the block replaced it
            node._odometry = inner  # noqa: SLF001


@contextmanager
def parameters_restored(node: Any) -> Iterator[None]:
    """Whatever the body sets, the node's parameters are as before afterwards (a module-scoped
    node is shared by its tests: one test's ``set_parameters`` must not reach the next)."""
    before = {name: p.value for name, p in node.get_parameters_by_prefix('').items()}
    try:
        yield
    finally:
        from rclpy.parameter import Parameter

        now = node.get_parameters_by_prefix('')
        changed = [Parameter(n, value=v) for n, v in before.items() if now[n].value != v]
        if changed:
            result = node.set_parameters_atomically(changed)
            assert result.successful, f'could not restore {[p.name for p in changed]}: {result}'


def drained(node: Any, client: Recorder, timeout: float = WAIT_S) -> dict[str, int]:
    """Waits until the node has received every scan ``client`` published and is done with
    each: a scan still in transit or waiting for the worker when a test ends would otherwise
    arrive in the next test, after its reset (found by a random test order). Over best-effort
    QoS a lost scan never arrives: then, after ``timeout``, whatever did arrive is settled."""
    try:
        wait_counts(node, timeout, received=client.sent)
    except AssertionError:
        pass  # lost in transport (best effort); settle what arrived
    return settle(node, timeout=timeout)


def shared_node_isolated(request: Any) -> Iterator[None]:
    """The body of an autouse fixture: after each test that used the module's ``system``
    node (tests that do not start none), the scans it published are drained and its
    parameters restored, so no test reaches into the next."""
    if 'system' not in request.fixturenames:
        yield
        return
    node, client = request.getfixturevalue('system')
    with parameters_restored(node):
        yield
        drained(node, client)

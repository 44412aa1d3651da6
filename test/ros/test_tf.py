"""TF with the PyPI wheels alone: tf2_msgs built here, /tf per odometry, /tf_static.

* The ``tf2_msgs`` in use (third_party/tf2_msgs, built by tools/setup.sh where there is none,
  or the system's) has the standard Jazzy type hash of ``tf2_msgs/msg/TFMessage``: rosbags'
  Jazzy type store and the value every ROS 2 Jazzy node announces for ``/tf`` (RIHS01_e369d0f0...).
* :class:`StaticTfBuffer`: chains, inverses, replacement, refused transforms, unknown frames.
* Over real DDS: the installed ``registration_node`` (its own process, private ROS_DOMAIN_ID)
  takes its mounting from a ``/tf_static`` latched before it started (the parameter is left at
  the identity), and a subscriber to ``/tf`` receives one TFMessage per odometry, equal to it;
  with ``node.invert_tf`` set at run time, its inverse ``base_link -> odom``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from node_testing import ns, pose_matrix

rclpy = pytest.importorskip('rclpy')
tf2_msgs_msg = pytest.importorskip(
    'tf2_msgs.msg', reason='tf2_msgs is not built: run tools/setup.sh, source tools/env.sh'
)

from geometry_msgs.msg import TransformStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from relato_core.config import NodeConfig  # noqa: E402
from relato_core.geometry.transforms import rot_z, xyzrpy_to_transform  # noqa: E402
from relato_core.odometry import OdometryUpdate, Status, to_base_frame  # noqa: E402
from relato_lab.data.kitti import KittiSequence  # noqa: E402
from relato_ros.messages import scan_messages  # noqa: E402
from relato_ros.pointcloud import ns_to_stamp, numpy_to_cloud  # noqa: E402
from relato_ros.tf import (  # noqa: E402
    Mounting,
    NodeTf,
    StaticTfBuffer,
    TfLookupError,
    make_node_tf,
    odometry_transform,
    tf_broadcaster_qos,
)
from relato_ros.transforms_msg import make_transform_stamped, transform_msg_to_matrix  # noqa: E402

TFMessage = tf2_msgs_msg.TFMessage
# tf2_msgs/msg/TFMessage of ROS 2 Jazzy (what a full install announces for /tf and /tf_static)
JAZZY_TFMESSAGE_RIHS01 = 'RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087'
MOUNT = [0.3, -0.1, 1.7, 0.0, 0.0, 0.5]  # base_link -> velodyne, turned 0.5 rad


def _stamped(T: np.ndarray, parent: str, child: str, stamp_ns: int = 0) -> TransformStamped:
    return make_transform_stamped(T, ns_to_stamp(stamp_ns), parent, child)


def _mount() -> np.ndarray:
    return np.asarray(xyzrpy_to_transform(np.asarray(MOUNT)), np.float64)


# -- the message package ----------------------------------------------------------------------


def test_tfmessage_type_hash_is_the_standard_jazzy_one():
    from ament_index_python.packages import get_package_share_directory
    from rosbags.typesys import Stores, get_typestore

    share = Path(get_package_share_directory('tf2_msgs'))
    description = json.loads((share / 'msg' / 'TFMessage.json').read_text())
    hashes = {h['type_name']: h['hash_string'] for h in description['type_hashes']}
    assert hashes['tf2_msgs/msg/TFMessage'] == JAZZY_TFMESSAGE_RIHS01
    store = get_typestore(Stores.ROS2_JAZZY)
    assert store.hash_rihs01('tf2_msgs/msg/TFMessage') == JAZZY_TFMESSAGE_RIHS01
    for name, value in hashes.items():  # the nested types too (TransformStamped, Header, ...)
        assert store.hash_rihs01(name) == value, name
    fields = description['type_description_msg']['type_description']['fields']
    assert [(f['name'], f['type']['nested_type_name']) for f in fields] == [
        ('transforms', 'geometry_msgs/msg/TransformStamped')
    ]


# -- the static buffer ------------------------------------------------------------------------


class TestStaticTfBuffer:
    def test_chain_and_inverse(self):
        T_base_lidar = _mount()
        T_lidar_cam = np.asarray(xyzrpy_to_transform(np.array([0.1, 0.2, -0.3, 0.2, -0.1, 1.0])))
        T_base_imu = np.asarray(xyzrpy_to_transform(np.array([-1.0, 0.0, 0.5, 0.0, 0.3, 0.0])))
        buf = StaticTfBuffer()
        msg = TFMessage(
            transforms=[
                _stamped(T_base_lidar, 'base_link', 'velodyne'),
                _stamped(T_lidar_cam, 'velodyne', 'camera_0'),
                _stamped(T_base_imu, '/base_link', 'imu'),  # a leading slash is ignored
            ]
        )
        assert buf.add_message(msg) == 3
        assert np.allclose(buf.lookup('base_link', 'velodyne'), T_base_lidar, atol=1e-12)
        assert np.allclose(buf.lookup('base_link', 'camera_0'), T_base_lidar @ T_lidar_cam)
        assert np.allclose(buf.lookup('velodyne', 'base_link'), np.linalg.inv(T_base_lidar))
        # across branches: imu <- camera through base_link
        expected = np.linalg.inv(T_base_imu) @ T_base_lidar @ T_lidar_cam
        assert np.allclose(buf.lookup('imu', 'camera_0'), expected, atol=1e-12)
        assert np.allclose(buf.lookup('imu', 'imu'), np.eye(4))

    def test_a_later_transform_replaces_the_earlier(self):
        buf = StaticTfBuffer()
        buf.add([_stamped(np.eye(4), 'base_link', 'velodyne')])
        buf.add([_stamped(_mount(), 'base_link', 'velodyne')])
        assert np.allclose(buf.lookup('base_link', 'velodyne'), _mount(), atol=1e-12)

    def test_bad_transforms_are_refused_and_unknown_frames_raise(self):
        buf = StaticTfBuffer()
        zero_q = _stamped(np.eye(4), 'base_link', 'velodyne')
        zero_q.transform.rotation.w = 0.0
        nan_t = _stamped(np.eye(4), 'base_link', 'radar')
        nan_t.transform.translation.x = float('nan')
        same = _stamped(np.eye(4), 'base_link', 'base_link')
        empty = _stamped(np.eye(4), '', 'gps')
        assert buf.add([zero_q, nan_t, same, empty]) == 0
        assert buf.rejected == 4 and 'bad frame names' in buf.last_error
        with pytest.raises(TfLookupError, match="joins 'base_link' and 'velodyne'"):
            buf.lookup('base_link', 'velodyne')
        buf.add([_stamped(_mount(), 'base_link', 'velodyne')])
        with pytest.raises(TfLookupError, match='frames on /tf_static: base_link, velodyne'):
            buf.lookup('map', 'velodyne')


def test_odometry_transform_and_its_inverse():
    T = np.asarray(xyzrpy_to_transform(np.array([3.0, -1.0, 0.2, 0.01, -0.02, 0.7])))
    stamp = ns_to_stamp(ns(12.5))
    fwd = odometry_transform(T, stamp, NodeConfig())
    assert (fwd.header.frame_id, fwd.child_frame_id) == ('odom', 'base_link')
    assert np.allclose(transform_msg_to_matrix(fwd.transform), T, atol=1e-12)
    inv = odometry_transform(T, stamp, NodeConfig(invert_tf=True))
    assert (inv.header.frame_id, inv.child_frame_id) == ('base_link', 'odom')
    assert np.allclose(transform_msg_to_matrix(inv.transform), np.linalg.inv(T), atol=1e-12)
    assert (inv.header.stamp.sec, inv.header.stamp.nanosec) == (12, 500_000_000)


class _Asked:
    """The lookup of a real :class:`StaticTfBuffer`, counting how often TF is asked."""

    def __init__(self, static: StaticTfBuffer) -> None:
        self.static, self.calls = static, 0

    def __call__(self, target: str, source: str) -> np.ndarray:
        self.calls += 1
        return self.static.lookup(target, source)


def test_a_mounting_tf_lacks_is_asked_again_on_news_or_after_the_retry_period():
    static = StaticTfBuffer()
    asked, now = _Asked(static), [100.0]
    tf = NodeTf('tf2_msgs', None, asked, version=lambda: static.version)
    mounting = Mounting(tf, rclpy.logging.get_logger('relato_mounting_test'), retry_s=1.0,
                        clock=lambda: now[0])  # fmt: skip
    cfg = NodeConfig(sensor_extrinsic=[0.1, 0.0, 1.5, 0.0, 0.0, 0.2])
    parameter = np.asarray(xyzrpy_to_transform(np.asarray(cfg.sensor_extrinsic)), np.float64)
    for _ in range(5):  # TF has none: the parameter's, TF asked once, not per scan
        assert np.array_equal(mounting('velodyne', cfg), parameter)
    assert asked.calls == 1
    now[0] += 1.0  # the retry period passed: asked again
    assert np.array_equal(mounting('velodyne', cfg), parameter) and asked.calls == 2
    static.add([_stamped(rot_z(0.1), 'base_link', 'imu')])  # news, not the one: asked, none
    assert np.array_equal(mounting('velodyne', cfg), parameter) and asked.calls == 3
    static.add([_stamped(_mount(), 'base_link', 'velodyne')])  # it appears: used at once
    assert np.allclose(mounting('velodyne', cfg), _mount(), atol=1e-12) and asked.calls == 4
    now[0] += 10.0
    assert np.allclose(mounting('velodyne', cfg), _mount(), atol=1e-12) and asked.calls == 4
    mounting.clear()  # a parameter change: asked again
    assert np.allclose(mounting('velodyne', cfg), _mount(), atol=1e-12) and asked.calls == 5
    assert np.array_equal(mounting('base_link', cfg), np.eye(4)) and asked.calls == 5
    off = NodeConfig(sensor_extrinsic=cfg.sensor_extrinsic, use_tf_extrinsic=False)
    mounting.clear()
    assert np.array_equal(mounting('velodyne', off), parameter) and asked.calls == 5


def test_without_news_from_the_backend_tf_is_asked_again_after_the_retry_period():
    static = StaticTfBuffer()  # as tf2_ros: its buffer fills without telling the node
    asked, now = _Asked(static), [0.0]
    mounting = Mounting(NodeTf('tf2_ros', None, asked), rclpy.logging.get_logger('relato_m2'),
                        retry_s=1.0, clock=lambda: now[0])  # fmt: skip
    cfg = NodeConfig()
    assert np.array_equal(mounting('velodyne', cfg), np.eye(4)) and asked.calls == 1
    static.add([_stamped(_mount(), 'base_link', 'velodyne')])
    now[0] = 0.5
    assert np.array_equal(mounting('velodyne', cfg), np.eye(4)) and asked.calls == 1
    now[0] = 1.0
    assert np.allclose(mounting('velodyne', cfg), _mount(), atol=1e-12) and asked.calls == 2


def _update(status: Status, prev: str | None) -> OdometryUpdate:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    pose = np.asarray(xyzrpy_to_transform(np.array([4.0, 1.0, 0.1, 0.02, -0.01, 0.6])))
    step = np.asarray(xyzrpy_to_transform(np.array([1.5, 0.1, 0.0, 0.0, 0.0, 0.05])))
    return OdometryUpdate(status, 'ok', pose, step, a @ a.T * 1e-4, rng.normal(size=6),
                          ns(7.25), 'velodyne', ns(7.15), prev, dt=0.1)  # fmt: skip


def test_scan_messages_are_all_of_one_base_frame_result():
    update, mount = _update(Status.OK, 'velodyne'), _mount()
    base = to_base_frame(update, mount)
    out = scan_messages(update, mount, NodeConfig())
    assert np.array_equal(out.T_odom_base, base.pose)
    assert np.allclose(pose_matrix(out.odom.pose.pose), base.pose, atol=1e-12)
    assert np.allclose(transform_msg_to_matrix(out.pose.transform), base.pose, atol=1e-12)
    assert np.allclose(transform_msg_to_matrix(out.tf.transform), base.pose, atol=1e-12)
    assert np.array_equal(np.reshape(out.odom.pose.covariance, (6, 6)), base.covariance)
    assert out.odom.twist.twist.angular.z == base.twist[5]
    stamps = {(m.header.stamp.sec, m.header.stamp.nanosec)
              for m in (out.odom, out.pose, out.tf, out.relative)}  # fmt: skip
    assert stamps == {(7, 250_000_000)}
    assert (out.relative.header.frame_id, out.relative.child_frame_id) == ('velodyne',) * 2
    # the relative transform is the scan in the previous scan's frame (sensor frames)
    assert np.allclose(transform_msg_to_matrix(out.relative.transform), update.increment)
    inverted = scan_messages(update, mount, NodeConfig(invert_tf=True)).tf
    assert (inverted.header.frame_id, inverted.child_frame_id) == ('base_link', 'odom')
    assert scan_messages(update, mount, NodeConfig(publish_tf=False)).tf is None
    for status, prev in ((Status.HELD, 'velodyne'), (Status.FIRST, None)):
        assert scan_messages(_update(status, prev), mount, NodeConfig()).relative is None


# -- over DDS ---------------------------------------------------------------------------------


def _latched() -> QoSProfile:
    return QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def test_node_tf_backends_in_process():
    """The tf2_msgs backend takes a mounting latched on /tf_static; no backend: a clear error."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        talker = Node('relato_tf_static_talker', context=ctx)
        static_pub = talker.create_publisher(TFMessage, '/tf_static', _latched())
        static_pub.publish(TFMessage(transforms=[_stamped(_mount(), 'base_link', 'velodyne')]))
        listener = Node('relato_tf_listener', context=ctx)
        tf = make_node_tf(listener, ['tf2_msgs'])
        assert tf.backend == 'tf2_msgs' and tf.can_lookup and tf.can_publish
        executor = SingleThreadedExecutor(context=ctx)
        for n in (talker, listener):
            executor.add_node(n)
        deadline = time.monotonic() + 20.0
        T = None
        while T is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
            try:
                T = tf.lookup('base_link', 'velodyne')
            except TfLookupError:
                pass
        assert T is not None, 'the latched /tf_static never arrived'
        assert np.allclose(T, _mount(), atol=1e-9)
        none = make_node_tf(listener, [])
        assert none.backend == 'none' and not none.can_lookup and not none.can_publish
        assert none.publish_odometry(np.eye(4), ns_to_stamp(0), NodeConfig()) is None
        with pytest.raises(TfLookupError, match='neither tf2_ros nor tf2_msgs'):
            none.lookup('base_link', 'velodyne')
        executor.shutdown(timeout_sec=2.0)
        talker.destroy_node()
        listener.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


class _Client:
    """The test's node: latches /tf_static, publishes scans, records /odom and /tf."""

    def __init__(self, ctx) -> None:
        self.node = Node('relato_tf_test_client', context=ctx)
        self.cond = threading.Condition()
        self.odom: list[Odometry] = []
        self.tf: list[TFMessage] = []
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.static = self.node.create_publisher(TFMessage, '/tf_static', _latched())
        self.points = self.node.create_publisher(PointCloud2, 'points', reliable)
        self.node.create_subscription(Odometry, 'odom', self._store(self.odom), reliable)
        self.node.create_subscription(TFMessage, '/tf', self._store(self.tf), tf_broadcaster_qos())
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _store(self, store: list):
        def callback(msg) -> None:
            with self.cond:
                store.append(msg)
                self.cond.notify_all()

        return callback

    def has(self, stamp: int) -> bool:
        """Both the odometry and the TF of the scan ``stamp`` arrived (lock held)."""
        return any(_stamp_ns(m.header) == stamp for m in self.odom) and any(
            _stamp_ns(t.transforms[0].header) == stamp for t in self.tf
        )

    def wait(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
        return True


def _stamp_ns(header) -> int:
    return header.stamp.sec * 10**9 + header.stamp.nanosec


def _set_parameter(client_node: Node, name: str, value: bool) -> None:
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    cli = client_node.create_client(SetParameters, '/registration_node/set_parameters')
    assert cli.wait_for_service(timeout_sec=20.0), 'no parameter service'
    request = SetParameters.Request(
        parameters=[
            Parameter(
                name=name,
                value=ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value),
            )
        ]
    )
    future = cli.call_async(request)
    deadline = time.monotonic() + 30.0
    while not future.done():
        assert time.monotonic() < deadline, f'set_parameters {name} did not answer'
        time.sleep(0.02)
    assert future.result().results[0].successful, future.result().results[0].reason


@pytest.mark.ros
@pytest.mark.data
def test_live_node_publishes_tf_per_odometry_and_takes_the_mount_from_tf_static(
    kitti00_seq, tmp_path
):
    from relato_lab.replay import find_node_executable

    try:
        exe = find_node_executable()
    except Exception as err:  # noqa: BLE001
        pytest.skip(f'registration_node not installed: {err}')
    seq = KittiSequence(kitti00_seq)
    frames = [0, 1, 2]
    scans = [seq.scan(i)[:, :3].astype(np.float64) for i in frames + [3]]
    stamps = [ns(seq.times[i]) for i in frames + [3]]
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    client = _Client(ctx)
    # the mounting, latched before the node exists: the node must get it (transient local)
    client.static.publish(TFMessage(transforms=[_stamped(_mount(), 'base_link', 'velodyne')]))
    log_path = tmp_path / 'node.log'
    cmd = [str(exe), '--ros-args', '-p', 'node.reliable_qos:=true', '-p', 'pipeline.coarse:=none',
           '-p', 'preprocess.refine_voxel_size:=0.8', '-p', 'pipeline.threads:=1']  # fmt: skip
    with open(log_path, 'wb') as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 120.0
        while client.points.get_subscription_count() == 0:
            assert proc.poll() is None, log_path.read_text()
            assert time.monotonic() < deadline, 'the node never subscribed to points'
            time.sleep(0.05)
        for xyz, stamp in zip(scans[:3], stamps[:3], strict=True):
            client.points.publish(numpy_to_cloud(xyz, frame_id='velodyne', stamp_ns=stamp))
            arrived = client.wait(lambda s=stamp: client.has(s), 60.0)
            assert arrived, f'no odom + tf for {stamp}: {log_path.read_text()[-2000:]}'
        # invert_tf at run time: the next TF is base_link -> odom
        _set_parameter(client.node, 'node.invert_tf', True)
        client.points.publish(numpy_to_cloud(scans[3], frame_id='velodyne', stamp_ns=stamps[3]))
        assert client.wait(lambda: len(client.tf) >= 4 and len(client.odom) >= 4, 60.0)
        types = client.node.get_publishers_info_by_topic('/tf')
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5.0)
        client.executor.shutdown(timeout_sec=2.0)
        client.node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    log = log_path.read_text()
    assert 'TF via ' in log
    assert 'mounting base_link <- velodyne from TF' in log, log[-2000:]
    assert len(client.odom) == 4 and len(client.tf) == 4  # one TFMessage per odometry
    for odom, tf in zip(client.odom[:3], client.tf[:3], strict=True):
        (t,) = tf.transforms
        assert (t.header.frame_id, t.child_frame_id) == ('odom', 'base_link')
        assert (odom.header.frame_id, odom.child_frame_id) == ('odom', 'base_link')
        assert _stamp_ns(t.header) == _stamp_ns(odom.header)
        assert np.allclose(transform_msg_to_matrix(t.transform), pose_matrix(odom.pose.pose),
                           atol=1e-9)  # fmt: skip
    (inv,) = client.tf[3].transforms
    assert (inv.header.frame_id, inv.child_frame_id) == ('base_link', 'odom')
    assert _stamp_ns(inv.header) == _stamp_ns(client.odom[3].header) == stamps[3]
    T_odom_base = pose_matrix(client.odom[3].pose.pose)
    assert np.allclose(transform_msg_to_matrix(inv.transform) @ T_odom_base, np.eye(4), atol=1e-6)
    # the mounting came from /tf_static (the parameter is the identity): the car drives ~0.8 m
    # per scan along the sensor's x, i.e. along +0.5 rad in base_link
    step = pose_matrix(client.odom[2].pose.pose)[:3, 3]
    assert np.linalg.norm(step) > 1.0
    assert abs(np.degrees(np.arctan2(step[1], step[0])) - np.degrees(0.5)) < 3.0
    assert np.allclose(rot_z(0.5)[:3, :3], _mount()[:3, :3], atol=1e-9)
    # the DDS type of /tf is the standard one: what RViz / Foxglove / ros2 topic echo expect
    (pub,) = [p for p in types if p.node_name == 'registration_node']
    assert pub.topic_type == 'tf2_msgs/msg/TFMessage'
    assert JAZZY_TFMESSAGE_RIHS01 in str(pub.topic_type_hash)

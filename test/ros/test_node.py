"""registration_node in-process over real DDS: bad clouds, register_clouds, reset, parameters."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from node_testing import FAST_PARAMS, Recorder, diagnostics_values, ns, pose_matrix, yawed

rclpy = pytest.importorskip('rclpy')

from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from relato_core.geometry.metrics import transform_errors  # noqa: E402
from relato_core.geometry.transforms import rot_z  # noqa: E402
from relato_interfaces.srv import RegisterClouds  # noqa: E402
from relato_lab.data.kitti import KittiSequence  # noqa: E402
from relato_ros.node import RegistrationNode  # noqa: E402
from relato_ros.pointcloud import numpy_to_cloud  # noqa: E402
from relato_ros.transforms_msg import transform_msg_to_matrix  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.data]


@pytest.fixture(scope='module')
def seq(kitti00_seq) -> KittiSequence:
    return KittiSequence(kitti00_seq)


@pytest.fixture(scope='module')
def system():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    # No global stage for the odometry here (consecutive scans, no added yaw: GICP from the
    # constant-velocity guess); the large-rotation cases switch FPFH on where they need it.
    overrides = [Parameter(k, value=v) for k, v in FAST_PARAMS.items()]
    overrides.append(Parameter('pipeline.coarse', value='none'))
    overrides.append(Parameter('node.diagnostics_period', value=0.3))
    overrides.append(Parameter('node.reliable_qos', value=True))  # the e2e test: best effort
    node = RegistrationNode(context=ctx, parameter_overrides=overrides)
    executor = MultiThreadedExecutor(num_threads=3, context=ctx)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    client = Recorder(ctx)
    client.wait_for_subscriber()
    yield node, client
    client.close()
    executor.shutdown(timeout_sec=2.0)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def _wait_counts(node: RegistrationNode, timeout: float = 15.0, **at_least: int) -> None:
    deadline = time.monotonic() + timeout
    while True:
        counts = node.stats.snapshot_counts()
        if all(counts[k] >= v for k, v in at_least.items()):
            return
        if time.monotonic() > deadline:
            raise AssertionError(f'counts {counts} never reached {at_least}')
        time.sleep(0.02)


def _raw_cloud(width: int, data: bytes, fields=('x', 'y', 'z'), height: int = 1) -> PointCloud2:
    msg = PointCloud2()
    msg.header.frame_id = 'velodyne'
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in
                  enumerate(fields)]  # fmt: skip
    msg.point_step = 16
    msg.row_step = 16 * width
    msg.data = data
    return msg


@pytest.mark.skipif(
    os.environ.get('RELATO_INPROCESS_LOAD') != '1',
    reason='flaky on a quiet 2-core host: the in-process publisher shares the GIL with the '
    "node's worker (docs/reliability.md, GIL convoy); bad clouds into the live node are also "
    'covered by test_reliability_node::test_malformed*; RELATO_INPROCESS_LOAD=1 runs it',
)
def test_bad_clouds_are_counted_and_the_node_keeps_publishing(system, seq):
    node, client = system
    t0 = ns(seq.times[0])
    scan0, scan1 = yawed(seq, 0, 0.0), yawed(seq, 1, 0.0)
    client.odom.clear()
    client.call(client.reset, Trigger.Request())
    first = client.publish_and_wait_odom(scan0, t0)
    assert np.allclose(pose_matrix(first.pose.pose), np.eye(4))
    before = node.stats.snapshot_counts()
    good = np.zeros((1000, 4), np.float32).tobytes()  # 1000 valid-looking points (all zero)
    bad = [
        numpy_to_cloud(np.zeros((0, 3)), frame_id='velodyne', stamp_ns=t0 + 1),  # empty
        numpy_to_cloud(np.full((500, 3), np.nan), frame_id='velodyne', stamp_ns=t0 + 2),
        numpy_to_cloud(scan0[:10], frame_id='velodyne', stamp_ns=t0 + 3),  # too few points
        _raw_cloud(1000, good, fields=('x', 'y')),  # no z
        _raw_cloud(1000, good[:5000]),  # truncated data
        _raw_cloud(100_000, good, height=100_000),  # absurd size
    ]
    for msg in bad:
        client.points.publish(msg)
        time.sleep(0.05)
    # bad stamps and a frame change: valid clouds the odometry refuses to integrate
    client.publish(scan0, t0)  # duplicate stamp
    time.sleep(0.5)  # each must reach the worker on its own (the slot keeps only the newest)
    client.publish(scan0, t0 - 10**8)  # backwards
    time.sleep(0.5)
    client.publish(scan0, t0 + 10**7, frame_id='other_lidar')
    _wait_counts(node, skipped=before['skipped'] + len(bad) + 3)
    assert len(client.odom) == 1  # nothing published for any of them
    # the node is alive and still registers good scans (onto scan 0: the reference was kept)
    update = client.publish_and_wait_odom(scan1, ns(seq.times[1]))
    ref = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
    re, te = transform_errors(pose_matrix(update.pose.pose), ref[(0, 1)])
    assert re < 1.0 and te < 0.2
    # /diagnostics carries the counts and a last error
    assert client.wait_for(lambda: len(client.diagnostics) > 0, 5.0)
    values = diagnostics_values(client.diagnostics[-1])
    assert int(values['skipped']) >= len(bad) + 3
    warn = b'\x01'  # diagnostic_msgs/DiagnosticStatus.WARN
    assert client.wait_for(
        lambda: any(m.status[0].level == warn and 'skipped' in m.status[0].message
                    for m in client.diagnostics), 5.0
    )  # fmt: skip
    assert {'input_rate_hz', 'latency_median_ms', 'latency_max_ms', 'fitness', 'failed',
            'dropped_stale', 'dropped_busy', 'received', 'processed'} <= set(values)  # fmt: skip


def test_register_clouds_on_a_rotated_pair_and_on_bad_clouds(system, seq):
    node, client = system
    ref = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
    yaw = np.deg2rad(135.0)
    assert node.set_parameters([Parameter('pipeline.coarse', value='fpfh')])[0].successful
    try:
        _register_checks(client, seq, ref, yaw)
    finally:
        node.set_parameters([Parameter('pipeline.coarse', value='none')])


def _register_checks(client, seq, ref, yaw):
    request = RegisterClouds.Request()
    request.source = numpy_to_cloud(yawed(seq, 1, yaw), frame_id='lidar_b', stamp_ns=5)
    request.target = numpy_to_cloud(yawed(seq, 0, 0.0), frame_id='lidar_a', stamp_ns=4)
    response = client.call(client.register, request)
    assert response.success, response.message
    assert response.transform.header.frame_id == 'lidar_a'
    assert response.transform.child_frame_id == 'lidar_b'
    T = transform_msg_to_matrix(response.transform.transform)
    re, te = transform_errors(T, ref[(0, 1)] @ np.linalg.inv(rot_z(yaw)))
    assert re < 1.0 and te < 0.2
    assert 0.0 < response.fitness <= 1.0 and response.total_ms > 0.0
    assert np.all(np.isfinite(response.covariance))
    # a non-unit quaternion in the guess is refused (as tf2 would), not silently normalised
    request.use_initial_guess = True
    request.initial_guess.rotation.w = 2.0
    response = client.call(client.register, request)
    assert not response.success and 'quaternion' in response.message
    request.use_initial_guess = False
    # bad clouds: success=False with a reason, never an exception
    request.source = _raw_cloud(1000, b'\x00' * 100)
    response = client.call(client.register, request)
    assert not response.success and 'data holds' in response.message
    request.source = numpy_to_cloud(np.zeros((0, 3)), frame_id='lidar_b', stamp_ns=5)
    response = client.call(client.register, request)
    assert not response.success and 'valid points' in response.message


def test_reset_restarts_at_identity(system, seq):
    node, client = system
    client.odom.clear()
    client.call(client.reset, Trigger.Request())
    assert client.publish_and_wait_odom(yawed(seq, 2, 0.0), ns(seq.times[2])) is not None
    response = client.call(client.reset, Trigger.Request())
    assert response.success and 'reset' in response.message
    # the next scan is the origin again, even with an older stamp
    first = client.publish_and_wait_odom(yawed(seq, 5, 1.0), ns(seq.times[1]))
    assert np.allclose(pose_matrix(first.pose.pose), np.eye(4))


def test_parameter_changes_validated_and_applied(system, seq):
    node, client = system
    results = node.set_parameters([Parameter('pipeline.min_fitness', value=5.0)])
    assert not results[0].successful and 'min_fitness' in results[0].reason
    results = node.set_parameters([Parameter('node.base_frame', value='odom')])
    assert not results[0].successful and 'differ' in results[0].reason
    result = node.set_parameters_atomically(
        [Parameter('pipeline.coarse', value='network'),
         Parameter('model.weights', value='/nonexistent/w.pt')]
    )  # fmt: skip
    assert not result.successful and 'pipeline cannot be built' in result.reason
    assert node.config.pipeline.coarse == 'none'  # nothing of it was applied
    # an accepted change is applied between scans
    results = node.set_parameters([Parameter('node.odom_frame', value='odom_b')])
    assert results[0].successful
    client.odom.clear()
    client.call(client.reset, Trigger.Request())
    msg = client.publish_and_wait_odom(yawed(seq, 3, 0.0), ns(seq.times[3]))
    assert msg.header.frame_id == 'odom_b' and msg.child_frame_id == 'base_link'
    node.set_parameters([Parameter('node.odom_frame', value='odom')])


def test_stale_scans_are_dropped(system, seq):
    node, client = system
    before = node.stats.snapshot_counts()
    assert node.set_parameters([Parameter('node.max_scan_age', value=1e-9)])[0].successful
    try:
        client.publish(yawed(seq, 4, 0.0), ns(seq.times[4]))
        _wait_counts(node, dropped_stale=before['dropped_stale'] + 1)
    finally:
        node.set_parameters([Parameter('node.max_scan_age', value=0.5)])


def test_busy_worker_keeps_only_the_newest_scan(system, seq):
    node, client = system
    # FPFH makes each registration take seconds here: long enough for scans to pile up
    node.set_parameters([Parameter('node.max_scan_age', value=60.0),
                         Parameter('pipeline.coarse', value='fpfh')])  # fmt: skip
    try:
        client.call(client.reset, Trigger.Request())
        client.publish_and_wait_odom(yawed(seq, 5, 0.0), ns(seq.times[5]))
        before = node.stats.snapshot_counts()
        n_diag = len(client.diagnostics)
        for frame in (6, 7, 8):  # 6 is being registered while 7 waits and 8 replaces it
            client.publish(yawed(seq, frame, 0.0), ns(seq.times[frame]))
            time.sleep(0.15)
        last = client.publish_and_wait_odom(yawed(seq, 9, 0.0), ns(seq.times[9]), timeout=60.0)
        counts = node.stats.snapshot_counts()
        assert counts['dropped_busy'] - before['dropped_busy'] >= 1
        stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in client.odom}
        assert divmod(ns(seq.times[7]), 10**9) not in stamps  # waited and was replaced
        assert last.child_frame_id == 'base_link'
        # the executor kept serving timers while the worker registered
        assert len(client.diagnostics) - n_diag >= 3
    finally:
        node.set_parameters([Parameter('node.max_scan_age', value=0.5),
                             Parameter('pipeline.coarse', value='none')])  # fmt: skip


def test_constant_velocity_hold_is_published_with_inflated_covariance(system, seq):
    node, client = system
    assert node.set_parameters([Parameter('node.on_failure', value='constant_velocity')])[
        0
    ].successful
    try:
        client.call(client.reset, Trigger.Request())
        client.publish_and_wait_odom(yawed(seq, 0, 0.0), ns(seq.times[0]))
        ok = client.publish_and_wait_odom(yawed(seq, 1, 0.0), ns(seq.times[1]))
        before = node.stats.snapshot_counts()
        # only the ego vehicle in view (inside preprocess.min_range): registration fails
        ego = np.random.default_rng(1).uniform(-1.2, 1.2, size=(3000, 3))
        held = client.publish_and_wait_odom(ego, ns(seq.times[2]))
        cov_ok = np.array(ok.pose.covariance).reshape(6, 6)
        cov_held = np.array(held.pose.covariance).reshape(6, 6)
        assert np.allclose(cov_held, cov_ok * node.config.node.failure_covariance_scale)
        p_ok, p_held = pose_matrix(ok.pose.pose), pose_matrix(held.pose.pose)
        assert 0.3 < np.linalg.norm(p_held[:3, 3] - p_ok[:3, 3]) < 1.5  # moved on at ~7 m/s
        _wait_counts(node, held=before['held'] + 1, failed=before['failed'] + 1)
    finally:
        node.set_parameters([Parameter('node.on_failure', value='skip')])

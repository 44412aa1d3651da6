"""registration_node in-process over real DDS: bad clouds, register_clouds, reset, parameters."""

from __future__ import annotations

import numpy as np
import pytest
from node_testing import (
    FAST_PARAMS,
    diagnostics_values,
    gated_worker,
    ns,
    odom_at,
    pose_matrix,
    running_node,
    settle,
    shared_node_isolated,
    stamp_of,
    wait_counts,
    yawed,
)

rclpy = pytest.importorskip('rclpy')

from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from relato_core.geometry.metrics import transform_errors  # noqa: E402
from relato_core.geometry.transforms import rot_z  # noqa: E402
from relato_interfaces.srv import RegisterClouds  # noqa: E402
from relato_lab.data.kitti import KittiSequence  # noqa: E402
from relato_ros.pointcloud import numpy_to_cloud  # noqa: E402
from relato_ros.transforms_msg import transform_msg_to_matrix  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.data]

# No global stage for the odometry here (consecutive scans, no added yaw: GICP from the
# constant-velocity guess); the large-rotation cases switch FPFH on where they need it.
PARAMS = {
    **FAST_PARAMS,
    'pipeline.coarse': 'none',
    'node.diagnostics_period': 0.3,
    'node.reliable_qos': True,  # the e2e test: best effort
}


@pytest.fixture(scope='module')
def seq(kitti00_seq) -> KittiSequence:
    return KittiSequence(kitti00_seq)


@pytest.fixture(autouse=True)
def _isolated(request):
    """Each test drains the scans it published and gets the node's parameters back."""
    yield from shared_node_isolated(request)


@pytest.fixture(scope='module')
def system():
    with running_node(PARAMS) as sys_:
        yield sys_.node, sys_.client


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
    # bad stamps and a frame change: valid clouds the odometry refuses to integrate
    refused = [
        numpy_to_cloud(scan0, frame_id='velodyne', stamp_ns=t0),  # duplicate stamp
        numpy_to_cloud(scan0, frame_id='velodyne', stamp_ns=t0 - 10**8),  # backwards
        numpy_to_cloud(scan0, frame_id='other_lidar', stamp_ns=t0 + 10**7),
    ]
    for k, msg in enumerate(bad + refused):  # one at a time: the slot keeps only the newest
        client.points.publish(msg)
        settle(node, before, k + 1)
    counts = wait_counts(node, skipped=before['skipped'] + len(bad) + 3)
    assert counts['dropped_busy'] == before['dropped_busy']
    assert len(client.odom) == 1  # nothing published for any of them
    # the node is alive and still registers good scans (onto scan 0: the reference was kept)
    update = client.publish_and_wait_odom(scan1, ns(seq.times[1]))
    ref = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
    re, te = transform_errors(pose_matrix(update.pose.pose), ref[(0, 1)])
    assert re < 1.0 and te < 0.2

    # /diagnostics carries the counts and a last error
    # (a report published before the last skip was counted may arrive first: wait for one after)
    def reported() -> bool:
        return (
            bool(client.diagnostics)
            and int(diagnostics_values(client.diagnostics[-1])['skipped']) >= counts['skipped']
        )

    assert client.wait_for(reported, 30.0), diagnostics_values(client.diagnostics[-1])
    values = diagnostics_values(client.diagnostics[-1])
    warn = b'\x01'  # diagnostic_msgs/DiagnosticStatus.WARN
    assert client.wait_for(
        lambda: any(m.status[0].level == warn and 'skipped' in m.status[0].message
                    for m in client.diagnostics), 30.0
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
    results = node.set_parameters([Parameter('verify.min_fitness', value=5.0)])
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
        wait_counts(node, dropped_stale=before['dropped_stale'] + 1)
    finally:
        node.set_parameters([Parameter('node.max_scan_age', value=0.5)])


def _busy_start(node, client, seq, backlog: int) -> dict:
    """A busy-worker test's start: no stale drops (the test holds the worker as long as it
    wants), ``node.backlog``, a fresh odometry with scan 5 as its origin; the counts then.
    The caller restores ``node.max_scan_age`` in its ``finally``."""
    node.set_parameters(
        [Parameter('node.max_scan_age', value=600.0), Parameter('node.backlog', value=backlog)]
    )
    client.call(client.reset, Trigger.Request())
    # the stamps waited for below are this test's: another test of the module may have sent the
    # same scans (in a random order, an old odometry at scan 8's stamp let scan 9 go early)
    client.odom.clear()
    client.publish_and_wait_odom(yawed(seq, 5, 0.0), ns(seq.times[5]))
    return settle(node)


def test_busy_worker_keeps_only_the_newest_scan(system, seq):
    """``node.backlog: 1``: while the worker registers scan 6, scan 7 waits in the backlog and
    scan 8 replaces it.

    Busy by construction: the node's odometry is gated and the test lets it go.
    """
    node, client = system
    try:
        before = _busy_start(node, client, seq, backlog=1)
        n_diag = len(client.diagnostics)
        with gated_worker(node) as gate:
            client.publish(yawed(seq, 6, 0.0), ns(seq.times[6]))
            assert gate.entered.wait(60.0), 'the worker never started on scan 6'
            client.publish(yawed(seq, 7, 0.0), ns(seq.times[7]))  # waits in the slot
            wait_counts(node, received=before['received'] + 2)
            client.publish(yawed(seq, 8, 0.0), ns(seq.times[8]))  # replaces it
            counts = wait_counts(
                node, received=before['received'] + 3, dropped_busy=before['dropped_busy'] + 1
            )
            assert counts['dropped_busy'] - before['dropped_busy'] == 1
            assert counts['processed'] == before['processed']  # 6 is still being registered
            # the executor keeps serving timers while the worker is busy
            assert client.wait_for(lambda: len(client.diagnostics) - n_diag >= 3, 60.0)
            gate.open()
            # 8 is taken from the slot only after 6 is done: wait for it before sending 9
            assert client.wait_for(lambda: odom_at(client, ns(seq.times[8])), 60.0)
        last = client.publish_and_wait_odom(yawed(seq, 9, 0.0), ns(seq.times[9]), timeout=60.0)
        counts = settle(node, before, 4)
        assert counts['processed'] - before['processed'] == 3, (counts, before)  # 6, 8 and 9
        assert counts['dropped_busy'] - before['dropped_busy'] == 1
        assert gate.calls >= 2  # 6 and 8 went through the gate
        stamps = {stamp_of(m) for m in client.odom}
        assert ns(seq.times[7]) not in stamps  # waited and was replaced
        assert {ns(seq.times[k]) for k in (6, 8, 9)} <= stamps
        assert last.child_frame_id == 'base_link'
    finally:
        node.set_parameters([Parameter('node.max_scan_age', value=0.5)])


def test_busy_worker_registers_its_backlog_in_order(system, seq):
    """``node.backlog: 2``: while the worker registers scan 6, scans 7 and 8 wait; scan 9 pushes
    the oldest (7) out; once free, the worker registers 8, then 9, each onto the one before."""
    node, client = system
    try:
        before = _busy_start(node, client, seq, backlog=2)
        with client.lock:
            n0 = len(client.odom)  # earlier tests published these stamps too
        with gated_worker(node) as gate:
            client.publish(yawed(seq, 6, 0.0), ns(seq.times[6]))
            assert gate.entered.wait(60.0), 'the worker never started on scan 6'
            client.publish(yawed(seq, 7, 0.0), ns(seq.times[7]))
            client.publish(yawed(seq, 8, 0.0), ns(seq.times[8]))
            counts = wait_counts(node, received=before['received'] + 3)
            assert counts['dropped_busy'] == before['dropped_busy']  # both wait
            client.publish(yawed(seq, 9, 0.0), ns(seq.times[9]))  # 7 is pushed out
            counts = wait_counts(
                node, received=before['received'] + 4, dropped_busy=before['dropped_busy'] + 1
            )
            assert counts['processed'] == before['processed']
            gate.open()
            assert client.wait_for(lambda: odom_at(client, ns(seq.times[9])), 60.0)
        counts = settle(node, before, 4)
        assert counts['processed'] - before['processed'] == 3  # 6, 8 and 9
        assert counts['dropped_busy'] - before['dropped_busy'] == 1
        with client.lock:
            stamps = [stamp_of(m) for m in list(client.odom)[n0:]]
        order = [s for s in stamps if s in {ns(seq.times[k]) for k in (6, 7, 8, 9)}]
        assert order == [ns(seq.times[k]) for k in (6, 8, 9)]  # in order, 7 never
    finally:
        node.set_parameters([Parameter('node.max_scan_age', value=0.5)])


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
        wait_counts(node, held=before['held'] + 1, failed=before['failed'] + 1)
    finally:
        node.set_parameters([Parameter('node.on_failure', value='skip')])

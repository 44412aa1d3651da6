"""registration_node under stream faults, over DDS on a private domain.

Fast (in-process node):

* a bag (rosbags, sqlite3) with a gap, a duplicate and an out-of-order stamp, replayed into the
  node message by message: the bad stamps are skipped and counted, the rest registered right;
* a sensor that goes silent for 3 s and comes back: diagnostics say so (WARN), odometry resumes;
* ``reset`` in the middle of a 10 Hz stream: the next pose is the origin, the rest follow it;
* a degenerate scene (a featureless tunnel) in the middle of a drive: never integrated as good
  (``on_failure=skip``: nothing published; ``constant_velocity``: published as held, with an
  inflated covariance), the drive resumes on the last trusted scan.

Slow (``-m slow``; the node of the colcon install in a subprocess, ~15 s per start here):

* the same faulty bag through ``relato replay`` (the user's tool);
* the node killed with SIGKILL mid-stream and started again: it comes back and works.

Registration runs with ``pipeline.coarse='none'`` (no network weights needed).
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from node_testing import (
    GICP_PARAMS,
    WAIT_S,
    Recorder,
    chain,
    diagnostics_values,
    gated_worker,
    kitti_scans,
    ns,
    odom_at,
    pose_matrix,
    running_node,
    settle,
    shared_node_isolated,
    stamp_of,
    wait_waiting_scan,
)

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from relato_core.geometry.metrics import transform_errors  # noqa: E402
from relato_core.geometry.transforms import rot_z  # noqa: E402
from relato_ros.pointcloud import numpy_to_cloud  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.data]

PARAMS = {
    **GICP_PARAMS,
    'node.diagnostics_period': 0.25,
    'node.queue_depth': 10,
    # These tests are about stamps, silence, resets and kills, not about shedding load (a scan
    # that waits behind a slow registration on a loaded machine must not be dropped as stale).
    'node.max_scan_age': 60.0,
}
STEP = np.deg2rad(3.0)  # the turning sensor: 3 degrees per scan
# (frame, stamp s): a gap (3, 4 missing), a duplicate (6), an out-of-order stamp (8 before 7)
FAULTY = [(0, 0.0), (1, 0.1), (2, 0.2), (5, 0.5), (6, 0.6), (6, 0.6), (7, 0.7), (8, 0.65),
          (9, 0.9), (10, 1.0)]  # fmt: skip
FAULTY_GOOD = [0, 1, 2, 3, 4, 6, 8, 9]  # indices into FAULTY that must give odometry
T0 = 1_700_000_000 * 10**9  # ns


@pytest.fixture(scope='module')
def kitti(kitti00_seq):
    return kitti_scans(kitti00_seq, 11)


def tunnel(rng: np.random.Generator, n: int = 20000, radius: float = 5.0) -> np.ndarray:
    """A featureless tube along x with a floor (``(n + n // 3, 3)``): x is unobservable."""
    x = rng.uniform(-80.0, 80.0, n)
    a = rng.uniform(np.deg2rad(-200.0), np.deg2rad(20.0), n)
    wall = np.stack([x, radius * np.cos(a), radius * np.sin(a)], axis=1)
    m = n // 3
    floor = np.stack(
        [rng.uniform(-80.0, 80.0, m), rng.uniform(-4.5, 4.5, m), np.full(m, -1.7)], axis=1
    )
    return np.concatenate([wall, floor]) + rng.normal(0.0, 0.02, (n + m, 3))


def write_bag(path: Path, scans: list[np.ndarray], plan: list[tuple[int, float]]) -> Path:
    """A ROS 2 bag (sqlite3): ``/points`` = ``scans[frame]`` with header stamps ``T0 + stamp``.

    The bag's own (receive) times advance by 0.1 s per message whatever the header stamps say,
    as when a driver's stamps are wrong: a reader yields the messages in this order.
    """
    from rosbags.rosbag2 import Writer

    from relato_lab.data.kitti2bag import typestore

    store = typestore()
    with Writer(path, version=8) as writer:
        conn = writer.add_connection('/points', 'sensor_msgs/msg/PointCloud2', typestore=store)
        for k, (frame, stamp) in enumerate(plan):
            msg = numpy_to_cloud(scans[frame], frame_id='velodyne', stamp_ns=T0 + ns(stamp))
            writer.write(conn, T0 + k * ns(0.1), serialize_message(msg))
    return path


def read_bag(path: Path) -> list[bytes]:
    from rosbags.rosbag2 import Reader

    with Reader(path) as reader:
        return [raw for _, _, raw in reader.messages()]


@pytest.fixture(autouse=True)
def _isolated(request):
    """Each test drains the scans it published and gets the node's parameters back."""
    yield from shared_node_isolated(request)


@pytest.fixture(scope='module')
def system():
    with running_node(PARAMS) as sys_:
        yield sys_.node, sys_.client


def check_faulty_replay(odoms: dict[int, np.ndarray], ref: dict) -> None:
    """The poses of a replay of FAULTY, keyed by stamp (ns): the good scans, right."""
    expected = {T0 + ns(FAULTY[i][1]): FAULTY[i][0] for i in FAULTY_GOOD}
    assert set(odoms) == set(expected), (sorted(odoms), sorted(expected))
    for stamp, frame in expected.items():
        re, te = transform_errors(odoms[stamp], chain(ref, 0, frame))
        assert re < 1.0 and te < 0.2 + 0.05 * frame, (frame, re, te)


def test_bag_with_gap_duplicate_and_out_of_order_stamps(system, kitti, tmp_path):
    node, client = system
    scans, ref = kitti
    bag = write_bag(tmp_path / 'faulty', scans, FAULTY)
    client.call(client.reset, Trigger.Request())
    client.odom.clear()
    before = settle(node)
    for k, raw in enumerate(read_bag(bag)):  # lock-step, as `relato replay --rate fast`
        client.points.publish(raw)
        after = settle(node, before, k + 1)
    last_good = T0 + ns(FAULTY[FAULTY_GOOD[-1]][1])
    assert client.wait_for(lambda: odom_at(client, last_good), WAIT_S)
    with client.lock:
        odoms = {stamp_of(m): pose_matrix(m.pose.pose) for m in client.odom}
    check_faulty_replay(odoms, ref)
    assert after['skipped'] - before['skipped'] == 2  # the duplicate and the out-of-order one
    assert after['processed'] - before['processed'] == len(FAULTY_GOOD)
    assert after['failed'] == before['failed']


def _turning(scans, k: int) -> np.ndarray:
    return scans[0] @ rot_z(k * STEP)[:3, :3].T


def test_silent_sensor_comes_back(system, kitti):
    node, client = system
    scans, _ = kitti
    client.call(client.reset, Trigger.Request())
    client.odom.clear()
    t0 = T0 + ns(100.0)
    for k in range(5):
        client.publish_and_wait_odom(_turning(scans, k), t0 + k * ns(0.1))
    n_diag = len(client.diagnostics)

    def silence_reported() -> bool:
        return any(
            'no scan for' in m.status[0].message and m.status[0].level == DiagnosticStatus.WARN
            for m in client.diagnostics[n_diag:]
        )

    # silence (the sensor keeps turning meanwhile) until the diagnostics say so
    assert client.wait_for(silence_reported, WAIT_S), 'silence never reported'
    with client.lock:
        during = [diagnostics_values(m) for m in client.diagnostics[n_diag:]]
    assert float(during[-1]['input_rate_hz']) >= 0.0
    for k in range(35, 40):  # back, 3 s later in sensor time too
        msg = client.publish_and_wait_odom(_turning(scans, k), t0 + k * ns(0.1))
        re, te = transform_errors(pose_matrix(msg.pose.pose), rot_z(-k * STEP))
        assert re < 0.5 and te < 0.2, (k, re, te)
    # with the sensor streaming again the warning clears: keep it streaming until a report
    # says so (by construction, not by hoping the next report comes within 2 s on a busy host)
    n_diag = len(client.diagnostics)

    def cleared() -> bool:
        with client.lock:
            return any('no scan' not in m.status[0].message for m in client.diagnostics[n_diag:])

    k = 40
    deadline = time.monotonic() + WAIT_S
    while not cleared() and time.monotonic() < deadline:
        client.publish_and_wait_odom(_turning(scans, k), t0 + k * ns(0.1))
        k += 1
    assert cleared(), 'the silence warning did not clear while scans arrived'


def test_reset_mid_stream(system, kitti):
    node, client = system
    scans, _ = kitti
    client.call(client.reset, Trigger.Request())
    client.odom.clear()
    t0 = T0 + ns(200.0)
    stop = threading.Event()
    sent: dict[int, int] = {}

    def stream() -> None:  # 10 Hz until the test has seen what it needs
        k = 0
        while not stop.is_set():
            sent[t0 + k * ns(0.1)] = k
            client.publish(_turning(scans, k), t0 + k * ns(0.1))
            k += 1
            time.sleep(0.1)

    thread = threading.Thread(target=stream, daemon=True)
    thread.start()
    try:
        assert client.wait_for(lambda: len(client.odom) >= 3, WAIT_S)
        n_before = len(client.odom)
        response = client.call(client.reset, Trigger.Request())
        assert response.success
        assert client.wait_for(lambda: len(client.odom) >= n_before + 4, WAIT_S)
    finally:
        stop.set()
        thread.join(timeout=10.0)
    with client.lock:
        odoms = [(sent[stamp_of(m)], pose_matrix(m.pose.pose)) for m in client.odom]
    origin = [i for i, (_, T) in enumerate(odoms) if i > 0 and np.allclose(T, np.eye(4))]
    assert len(origin) == 1, 'exactly one restart at the origin after the reset'
    k0 = odoms[origin[0]][0]
    for k, T in odoms[: origin[0]]:
        re, te = transform_errors(T, rot_z(-k * STEP))
        assert re < 0.5 and te < 0.2
    for k, T in odoms[origin[0] :]:
        re, te = transform_errors(T, rot_z(-(k - k0) * STEP))
        assert re < 0.5 and te < 0.2, (k, k0, re, te)


def test_reset_mid_stream_accounts_for_every_scan(system, kitti):
    """Found here (fixed in 1f6560b, counter dropped_reset): a reset dropped the waiting scan
    and the one being registered without counting either.

    By construction: scan 1 is held inside the (gated) odometry while scan 2 waits in the slot,
    then the reset comes.
    """
    node, client = system
    scans, _ = kitti
    client.call(client.reset, Trigger.Request())
    t0 = T0 + ns(250.0)
    client.publish_and_wait_odom(_turning(scans, 0), t0)
    before = settle(node)
    with gated_worker(node) as gate:
        client.publish(_turning(scans, 1), t0 + ns(0.05))
        assert gate.entered.wait(WAIT_S), 'the worker never started on scan 1'
        client.publish(_turning(scans, 2), t0 + ns(0.1))  # waits in the slot
        wait_waiting_scan(node)  # (received is counted before the scan is put there)
        assert client.call(client.reset, Trigger.Request()).success
    counts = settle(node, before, 2)
    assert counts['dropped_reset'] - before['dropped_reset'] == 2, counts  # both counted
    assert counts['processed'] == before['processed']
    # and the next scan is the origin of a fresh odometry
    first = client.publish_and_wait_odom(_turning(scans, 3), t0 + ns(0.15))
    assert np.allclose(pose_matrix(first.pose.pose), np.eye(4))


@pytest.mark.parametrize('policy', ['skip', 'constant_velocity'])
def test_tunnel_mid_drive_is_never_integrated(system, kitti, policy):
    node, client = system
    scans, ref = kitti
    assert node.set_parameters([Parameter('node.on_failure', value=policy)])[0].successful
    try:
        client.call(client.reset, Trigger.Request())
        client.odom.clear()
        t0 = T0 + ns(300.0)
        for k in range(3):
            ok = client.publish_and_wait_odom(scans[k], t0 + k * ns(0.1))
        before = settle(node)
        rng = np.random.default_rng(5)
        for k in range(3, 6):  # 0.3 s in a featureless tube
            stamp = t0 + k * ns(0.1)
            client.publish(tunnel(rng), stamp)
            after = settle(node, before, k - 2)
            if policy == 'constant_velocity':
                assert client.wait_for(lambda s=stamp: odom_at(client, s), WAIT_S)
                (held,) = odom_at(client, stamp)
                cov_ok = np.diag(np.array(ok.pose.covariance).reshape(6, 6))
                cov = np.diag(np.array(held.pose.covariance).reshape(6, 6))
                assert np.all(cov >= 0.99 * node.config.node.failure_covariance_scale * cov_ok)
        assert after['failed'] - before['failed'] == 3
        assert after['processed'] == before['processed']
        # out of the tunnel: registered onto the last trusted scan (frame 2)
        msg = client.publish_and_wait_odom(scans[6], t0 + 6 * ns(0.1))
        if policy == 'skip':  # (DDS keeps the order: anything for the tunnel came before)
            assert not [m for m in client.odom if t0 + ns(0.25) < stamp_of(m) < t0 + ns(0.55)]
        re, te = transform_errors(pose_matrix(msg.pose.pose), chain(ref, 0, 6))
        assert re < 1.0 and te < 0.4, (re, te)
        assert settle(node, before, 4)['processed'] == before['processed'] + 1
    finally:
        node.set_parameters([Parameter('node.on_failure', value='skip')])


# --- the installed node in a subprocess (slow) ------------------------------------------------

NODE_ARGS = [f'{k}:={str(v).lower() if isinstance(v, bool) else v}' for k, v in PARAMS.items()]


def _start_node(log: Path) -> subprocess.Popen:
    from relato_lab.replay import find_node_executable

    cmd = [str(find_node_executable()), '--ros-args']
    for arg in NODE_ARGS:
        cmd += ['-p', arg]
    with open(log, 'ab') as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)


def _wait_node_up(client: Recorder, proc: subprocess.Popen, log: Path, timeout: float = 90.0):
    deadline = time.monotonic() + timeout
    n = len(client.diagnostics)
    while client.points.get_subscription_count() == 0 or len(client.diagnostics) <= n:
        assert proc.poll() is None, log.read_text(errors='replace')[-2000:]
        assert time.monotonic() < deadline, 'node not up: ' + log.read_text(errors='replace')
        time.sleep(0.1)


@pytest.fixture()
def other_domain(spare_domain: int) -> int:
    """A ROS domain of its own: the module's in-process node (alive until the module ends)
    must not see these scans."""
    return spare_domain


@pytest.fixture()
def ros_client(other_domain):
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    client = Recorder(ctx)
    yield client
    client.close()
    rclpy.try_shutdown(context=ctx)


@pytest.mark.slow
def test_node_killed_and_restarted_mid_stream(kitti, tmp_path, ros_client):
    scans, ref = kitti
    client = ros_client
    log = tmp_path / 'node.log'
    proc = _start_node(log)
    try:
        _wait_node_up(client, proc, log)
        t0 = T0 + ns(400.0)
        for k in range(4):
            client.publish_and_wait_odom(scans[k], t0 + k * ns(0.1))
        os.killpg(proc.pid, signal.SIGKILL)  # mid-stream, no chance to clean up
        assert proc.wait(timeout=10.0) == -signal.SIGKILL
        client.publish(scans[4], t0 + 4 * ns(0.1))  # into the void
        time.sleep(1.0)
        proc = _start_node(log)
        _wait_node_up(client, proc, log)
        first = client.publish_and_wait_odom(scans[5], t0 + 5 * ns(0.1))
        assert np.allclose(pose_matrix(first.pose.pose), np.eye(4))  # a fresh origin
        for k in range(6, 9):
            msg = client.publish_and_wait_odom(scans[k], t0 + k * ns(0.1))
            re, te = transform_errors(pose_matrix(msg.pose.pose), chain(ref, 5, k))
            assert re < 1.0 and te < 0.3, (k, re, te)
        assert not [m for m in client.odom if stamp_of(m) == t0 + 4 * ns(0.1)]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.slow
def test_faulty_bag_through_relato_replay(kitti, tmp_path, other_domain):
    from rosbags.rosbag2 import Reader

    from relato_lab.data.kitti2bag import typestore
    from relato_lab.replay import replay

    scans, ref = kitti
    bag = write_bag(tmp_path / 'faulty', scans, FAULTY)
    params = [a for a in NODE_ARGS if not a.startswith(('node.reliable_qos', 'node.diag'))]
    result = replay(bag, tmp_path / 'run', params=params, timeout_s=30.0, progress=False)
    assert result.published == len(FAULTY) and result.timeouts == 0
    assert result.odometry == len(FAULTY_GOOD)
    # the duplicate and the backwards stamp are never integrated: skipped when the worker takes
    # them, or replaced by the next scan while it is busy (dropped_busy): which, the replay's pace
    # decides, not the node (found on a quiet machine)
    c = result.node_counters
    refused = c.get('skipped', 0) + c.get('dropped_busy', 0) + c.get('dropped_stale', 0)
    assert refused == len(FAULTY) - len(FAULTY_GOOD), c
    store = typestore()
    odoms = {}
    with Reader(result.out_bag) as reader:
        conns = [c for c in reader.connections if c.topic == '/odom']
        for conn, _, raw in reader.messages(connections=conns):
            m = store.deserialize_cdr(raw, conn.msgtype)
            q, p = m.pose.pose.orientation, m.pose.pose.position
            from relato_core.geometry.transforms import matrix_from_quaternion

            T = np.eye(4)
            T[:3, :3] = matrix_from_quaternion(np.array([q.x, q.y, q.z, q.w]))
            T[:3, 3] = [p.x, p.y, p.z]
            odoms[m.header.stamp.sec * 10**9 + m.header.stamp.nanosec] = T
    check_faulty_replay(odoms, ref)

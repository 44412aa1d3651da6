"""The live registration_node under hostile input and overload (issue 8), in-process over DDS.

* Fuzzing: malformed PointCloud2 messages (the strategies of ``test_pointcloud_fuzz``: real
  rclpy messages with wrong in-range values, and random well-formed layouts full of NaN, inf and
  huge values, carried over CDR) published into the running node between good KITTI scans: the
  node never dies or hangs, publishes nothing for them, counts each one in its diagnostics, and
  registers every good scan in between correctly.
* Corrupted real scans (NaN / inf / huge points mixed in, float64 big-endian layout): the good
  points are still registered; a byte-swapped scan (garbage values) is never published as good.
* Load: 20 Hz of KITTI-sized scans for ~10 s, faster than the node registers: every scan is
  accounted for (processed or dropped, counted), latency stays bounded with no upward trend
  (no queue), memory stays flat, every published pose is right.

Registration runs with ``pipeline.coarse='none'`` (GICP from the constant-velocity guess), which
needs no network weights.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from node_testing import Recorder, ns, pose_matrix

rclpy = pytest.importorskip('rclpy')

from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from test_pointcloud_fuzz import layouts, rclpy_messages, to_bag  # noqa: E402

from relato_core.geometry.metrics import transform_errors  # noqa: E402
from relato_core.geometry.transforms import rot_z  # noqa: E402
from relato_lab.data.kitti import KittiSequence  # noqa: E402
from relato_ros.node import RegistrationNode  # noqa: E402
from relato_ros.pointcloud import numpy_to_cloud  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.data]

PARAMS = {
    'pipeline.coarse': 'none',
    'pipeline.threads': 1,
    'preprocess.refine_voxel_size': 0.8,
    'node.diagnostics_period': 0.3,
    'node.reliable_qos': True,  # nothing lost in transport: every message must be accounted for
    'node.queue_depth': 10,
}
DONE = ('processed', 'skipped', 'failed', 'dropped_busy', 'dropped_stale', 'dropped_reset')
FRAMES = 11  # KITTI 00 frames 0..10


def _rss_mb() -> float:
    with open(f'/proc/{os.getpid()}/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    return float('nan')


@pytest.fixture(scope='module')
def kitti(kitti00_seq):
    seq = KittiSequence(kitti00_seq)
    scans = [seq.scan(i)[::2, :3].astype(np.float64) for i in range(FRAMES)]
    ref = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
    return scans, ref


@pytest.fixture(scope='module')
def system():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    overrides = [Parameter(k, value=v) for k, v in PARAMS.items()]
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


def done(counts: dict[str, int]) -> int:
    return sum(counts.get(k, 0) for k in DONE)


def settle(node: RegistrationNode, received: int, timeout: float = 20.0) -> dict[str, int]:
    """Waits until ``received`` scans arrived and the node has finished with all of them."""
    deadline = time.monotonic() + timeout
    while True:
        counts = node.stats.snapshot_counts()
        if counts['received'] >= received and done(counts) == counts['received']:
            return counts
        if time.monotonic() > deadline:
            raise AssertionError(f'node never settled: {counts}, expected {received} received')
        time.sleep(0.02)


def odom_at(client: Recorder, stamp_ns: int) -> list:
    sec, nanosec = divmod(stamp_ns, 10**9)
    with client.lock:
        return [
            m
            for m in client.odom
            if (m.header.stamp.sec, m.header.stamp.nanosec) == (sec, nanosec)
        ]


def chain(ref: dict, i: int, j: int) -> np.ndarray:
    T = np.eye(4)
    for k in range(i, j):
        T = T @ ref[(k, k + 1)]
    return T


# --- fuzzing the live node ------------------------------------------------------------------


def _bag_to_rclpy(layout) -> PointCloud2:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    raw = store.serialize_cdr(to_bag(layout, 'numpy'), 'sensor_msgs/msg/PointCloud2')
    return deserialize_message(bytes(raw), PointCloud2)


malformed = st.one_of(rclpy_messages(), layouts().map(_bag_to_rclpy))


class _Stream:
    """Good KITTI scans 0, 1, ..., 10 with advancing stamps; restarts after a reset."""

    def __init__(self) -> None:
        self.frame = -1
        self.stamp_ns = ns(1000.0)


@settings(
    max_examples=12,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                           HealthCheck.data_too_large],
)  # fmt: skip
@given(bad=st.lists(malformed, min_size=1, max_size=4))
def test_malformed_clouds_between_good_scans(system, kitti, stream, bad):
    node, client = system
    scans, ref = kitti
    if stream.frame in (-1, FRAMES - 1):  # (re)start the sequence at frame 0
        client.call(client.reset, Trigger.Request())
        stream.frame = 0
        stream.stamp_ns += ns(1.0)
        client.publish_and_wait_odom(scans[0], stream.stamp_ns)
    before = settle(node, node.stats.snapshot_counts()['received'])
    n_odom = len(client.odom)
    for msg in bad:
        msg.header.stamp.sec = min(max(msg.header.stamp.sec, 0), 2**31 - 1)
        client.points.publish(msg)
        time.sleep(0.03)
    after_bad = settle(node, before['received'] + len(bad))
    assert after_bad['received'] == before['received'] + len(bad)
    assert after_bad['processed'] == before['processed'], 'a malformed cloud was integrated'
    skipped = after_bad['skipped'] - before['skipped'] + after_bad['failed'] - before['failed']
    assert skipped + after_bad['dropped_busy'] - before['dropped_busy'] == len(bad)
    assert len(client.odom) == n_odom, 'odometry was published for a malformed cloud'
    assert node.stats.last_error, 'no reason recorded for the diagnostics'
    assert node._worker.is_alive()  # noqa: SLF001
    # the good scan after them: registered onto the previous good one, correctly
    stream.frame += 1
    stream.stamp_ns += ns(0.1)
    msg = client.publish_and_wait_odom(scans[stream.frame], stream.stamp_ns, timeout=30.0)
    re, te = transform_errors(pose_matrix(msg.pose.pose), chain(ref, 0, stream.frame))
    assert re < 1.0 and te < 0.05 * stream.frame + 0.2, (re, te, stream.frame)
    counts = settle(node, after_bad['received'] + 1)  # (counted just after publishing)
    assert counts['processed'] == before['processed'] + 1


@pytest.fixture(scope='module')
def stream() -> _Stream:
    return _Stream()


def _flip_endianness(msg: PointCloud2) -> PointCloud2:
    msg.is_bigendian = not msg.is_bigendian
    return msg


def test_corrupted_real_scans(system, kitti):
    """NaN/inf/huge points mixed into real scans: the rest is registered; garbage never is."""
    node, client = system
    scans, ref = kitti
    rng = np.random.default_rng(0)
    client.call(client.reset, Trigger.Request())
    t0 = ns(5000.0)
    client.publish_and_wait_odom(scans[0], t0)
    dirty = scans[1].copy()
    rows = rng.choice(len(dirty), size=len(dirty) // 5, replace=False)
    dirty[rows[0::4]] = np.nan
    dirty[rows[1::4], 0] = np.inf
    dirty[rows[2::4], 1] = -np.inf
    dirty[rows[3::4]] = 1e30  # finite, absurd: the range crop removes it
    msg = client.publish_and_wait_odom(dirty, t0 + ns(0.1))
    re, te = transform_errors(pose_matrix(msg.pose.pose), ref[(0, 1)])
    assert re < 1.0 and te < 0.3
    # the same scan as float64, big-endian: a valid layout, the same points
    from relato_ros.pointcloud import cloud_to_numpy

    big = numpy_to_cloud(scans[2], frame_id='velodyne', stamp_ns=t0 + ns(0.2))
    xyz = np.ascontiguousarray(scans[2], dtype='>f8')
    big.fields = [type(big.fields[0])(name=a, offset=8 * i, datatype=8, count=1)
                  for i, a in enumerate('xyz')]  # fmt: skip
    big.is_bigendian, big.point_step = True, 24
    big.row_step = 24 * len(xyz)
    big.data = xyz.tobytes()
    assert np.allclose(cloud_to_numpy(big).xyz, scans[2])
    client.points.publish(big)
    assert client.wait_for(lambda: odom_at(client, t0 + ns(0.2)), 30.0)
    re, te = transform_errors(pose_matrix(odom_at(client, t0 + ns(0.2))[0].pose.pose),
                              chain(ref, 0, 2))  # fmt: skip
    assert re < 1.0 and te < 0.5
    # byte-swapped (garbage values, well-formed): never published as good
    before = settle(node, node.stats.snapshot_counts()['received'])
    swapped = _flip_endianness(numpy_to_cloud(scans[3], frame_id='velodyne',
                                              stamp_ns=t0 + ns(0.3)))  # fmt: skip
    client.points.publish(swapped)
    counts = settle(node, before['received'] + 1)
    assert counts['processed'] == before['processed']
    assert not odom_at(client, t0 + ns(0.3))


# --- load -----------------------------------------------------------------------------------


@pytest.mark.skipif(
    os.environ.get('RELATO_INPROCESS_LOAD') != '1',
    reason='in-process 20 Hz publisher and node share one GIL: on a quiet 2-core host the '
    'publishing thread starves the worker (GIL convoy, seen 2026-12-13), so this measures the '
    'test, not the node; tools/load_test.py measures load across processes; '
    'RELATO_INPROCESS_LOAD=1 runs it',
)
def test_overload_at_20_hz_stays_bounded(system, kitti):
    """Scans at 20 Hz for ~10 s; the node registers one in ~0.3-1 s here: it must shed load."""
    node, client = system
    scans, _ = kitti
    rng = np.random.default_rng(1)
    client.call(client.reset, Trigger.Request())
    time.sleep(0.3)
    before = settle(node, node.stats.snapshot_counts()['received'])
    client.odom.clear()
    # the sensor turns 2 degrees per scan over frame 0 resampled: the truth of scan k is
    # Rz(-2k) whatever the node drops; a random half of the points each time (no copy twice)
    step = np.deg2rad(2.0)
    base = scans[0]
    t0 = ns(9000.0)
    sent: dict[int, tuple[int, float]] = {}
    seen: dict[int, float] = {}

    def on_odom(m) -> None:
        seen.setdefault(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, time.monotonic())

    from nav_msgs.msg import Odometry

    sub = client.node.create_subscription(Odometry, 'odom', on_odom, 10)
    time.sleep(0.5)
    rss: list[tuple[float, float]] = []
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < 10.0:
        pick = rng.random(len(base)) < 0.5
        xyz = base[pick] @ rot_z(k * step)[:3, :3].T
        stamp = t0 + k * ns(0.05)
        sent[stamp] = (k, time.monotonic())
        client.publish(xyz, stamp)
        if k % 10 == 0:
            rss.append((time.monotonic() - start, _rss_mb()))
        k += 1
        time.sleep(max(0.0, start + k * 0.05 - time.monotonic()))
    counts = settle(node, before['received'] + k, timeout=30.0)
    time.sleep(0.3)
    client.node.destroy_subscription(sub)
    new = {key: counts[key] - before[key] for key in counts}
    assert new['received'] == k
    assert new['processed'] + new['dropped_busy'] + new['dropped_stale'] + new['skipped'] + (
        new['failed']) == k  # fmt: skip
    assert new['dropped_busy'] + new['dropped_stale'] > k // 3, new  # it did shed load
    with client.lock:
        odoms = list(client.odom)
    for m in odoms:
        stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        index, _ = sent[stamp]
        re, te = transform_errors(pose_matrix(m.pose.pose), rot_z(-index * step))
        assert re < 0.5 and te < 0.2, f'scan {index}: {re:.2f} deg {te:.2f} m'
    # latency publish -> odometry received, in publishing order: bounded, no upward trend
    stamps = [st for st in sorted(seen) if st in sent]
    latencies = np.array([1e3 * (seen[st] - sent[st][1]) for st in stamps])
    when = np.array([sent[st][1] - start for st in stamps])
    assert len(latencies) >= 8, f'only {len(latencies)} scans registered in 10 s'
    # bounded: waiting is capped by node.max_scan_age, the rest is one registration (~0.3-0.8 s
    # on this loaded machine); a queue would grow by ~0.9 s per second of stream instead
    assert latencies.max() < 1e3 * node.config.node.max_scan_age + 2500.0, latencies
    slope = float(np.polyfit(when, latencies, 1)[0])  # ms per s of stream
    assert slope < 100.0, f'latency grows {slope:.0f} ms/s: {np.round(latencies)}'
    growth = rss[-1][1] - min(r for _, r in rss[len(rss) // 3 :])
    assert growth < 60.0, f'RSS grew {growth:.0f} MB: {rss}'
    print(f'\n20 Hz x {k} scans: processed {new["processed"]}, dropped busy '
          f'{new["dropped_busy"]}, stale {new["dropped_stale"]}; latency median '
          f'{np.median(latencies):.0f} ms, max {latencies.max():.0f} ms, trend {slope:.0f} ms/s; '
          f'RSS {rss[0][1]:.0f} -> {rss[-1][1]:.0f} MB')  # fmt: skip

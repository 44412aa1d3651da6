"""The live registration_node under hostile input and overload, in-process over DDS.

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
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from node_testing import (
    GICP_PARAMS,
    bag_to_rclpy,
    chain,
    gated_worker,
    kitti_scans,
    ns,
    odom_at,
    pose_matrix,
    running_node,
    settle,
    shared_node_isolated,
    stamp_of,
)

rclpy = pytest.importorskip('rclpy')

from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from test_pointcloud_fuzz import layouts, rclpy_messages  # noqa: E402

from relato_core.geometry.metrics import transform_errors  # noqa: E402
from relato_core.geometry.transforms import rot_z  # noqa: E402
from relato_ros.pointcloud import numpy_to_cloud  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.data]

_DEPTH = 256
PARAMS = {
    **GICP_PARAMS,
    'node.diagnostics_period': 0.3,
    # Every scan the 20 Hz test publishes (at most 201) must reach the node, however far its
    # executor falls behind on a loaded machine: reliable KEEP_LAST histories (the client's
    # writer, the node's reader) drop an unread scan past their depth, so both hold them all.
    'node.queue_depth': _DEPTH,
}
FRAMES = 11  # KITTI 00 frames 0..10
SCANS_AT_20HZ = 200  # 10 s of a 20 Hz sensor: a fixed count, whatever the machine


def _rss_mb() -> float:
    with open(f'/proc/{os.getpid()}/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    return float('nan')


@pytest.fixture(scope='module')
def kitti(kitti00_seq):
    return kitti_scans(kitti00_seq, FRAMES)


@pytest.fixture(autouse=True)
def _isolated(request):
    """Each test drains the scans it published and gets the node's parameters back."""
    yield from shared_node_isolated(request)


@pytest.fixture(scope='module')
def system():
    with running_node(PARAMS, publisher_depth=_DEPTH) as sys_:
        yield sys_.node, sys_.client


# --- fuzzing the live node ------------------------------------------------------------------


malformed = st.one_of(rclpy_messages(), layouts().map(bag_to_rclpy))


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
    before = settle(node)
    n_odom = len(client.odom)
    for msg in bad:
        msg.header.stamp.sec = min(max(msg.header.stamp.sec, 0), 2**31 - 1)
        client.points.publish(msg)
    after_bad = settle(node, before, len(bad))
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
    counts = settle(node, after_bad, 1)  # (counted just after publishing)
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
    assert client.wait_for(lambda: odom_at(client, t0 + ns(0.2)), 60.0)
    re, te = transform_errors(pose_matrix(odom_at(client, t0 + ns(0.2))[0].pose.pose),
                              chain(ref, 0, 2))  # fmt: skip
    assert re < 1.0 and te < 0.5
    # byte-swapped (garbage values, well-formed): never published as good
    before = settle(node)
    swapped = _flip_endianness(numpy_to_cloud(scans[3], frame_id='velodyne',
                                              stamp_ns=t0 + ns(0.3)))  # fmt: skip
    client.points.publish(swapped)
    counts = settle(node, before, 1)
    assert counts['processed'] == before['processed']
    # DDS keeps a publisher's order: once the next scan's odometry is here, none is coming
    client.publish_and_wait_odom(scans[4], t0 + ns(0.4))
    assert not odom_at(client, t0 + ns(0.3))


# --- load -----------------------------------------------------------------------------------


def test_overload_at_20_hz_stays_bounded(system, kitti):
    """Scans at 20 Hz for ~10 s while the worker may register only one in five: it must shed
    load (count every scan, register the newest, queue no more than ``node.backlog``) and stay
    right and flat in memory.

    The overload is by construction: the node's odometry is gated and the test lets one
    scan through per five scans published, however fast this machine is. Latency is
    printed, not asserted (it measures the machine).
    """
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter

    node, client = system
    scans, _ = kitti
    rng = np.random.default_rng(1)
    # stale-dropping is another test's subject: here every shed scan is a busy drop
    assert node.set_parameters([Parameter('node.max_scan_age', value=600.0)])[0].successful
    client.call(client.reset, Trigger.Request())
    before = settle(node)
    client.odom.clear()
    # the sensor turns 2 degrees per scan over frame 0 resampled: the truth of scan k is
    # Rz(-2k) whatever the node drops; a random half of the points each time (no copy twice)
    step = np.deg2rad(2.0)
    base = scans[0]
    t0 = ns(9000.0)
    sent: dict[int, tuple[int, float]] = {}
    seen: dict[int, float] = {}

    def on_odom(m) -> None:
        seen.setdefault(stamp_of(m), time.monotonic())

    sub = client.node.create_subscription(Odometry, 'odom', on_odom, 10)
    rss: list[tuple[float, float]] = []
    tokens = 0
    try:
        with gated_worker(node) as gate:
            start = time.monotonic()
            k = 0
            while k < SCANS_AT_20HZ:  # the stimulus: 200 scans at 20 Hz, on any machine
                pick = rng.random(len(base)) < 0.5
                xyz = base[pick] @ rot_z(k * step)[:3, :3].T
                stamp = t0 + k * ns(0.05)
                sent[stamp] = (k, time.monotonic())
                client.publish(xyz, stamp)
                if k % 5 == 4:
                    gate.allow(1)
                    tokens += 1
                if k % 10 == 0:
                    rss.append((time.monotonic() - start, _rss_mb()))
                k += 1
                time.sleep(max(0.0, start + k * 0.05 - time.monotonic()))
            gate.open()  # the stream has ended: the newest scan must still be registered
            counts = settle(node, before, k)
            last = t0 + (k - 1) * ns(0.05)
            assert client.wait_for(lambda: odom_at(client, last), 60.0), 'newest never registered'
    finally:
        client.node.destroy_subscription(sub)
        node.set_parameters([Parameter('node.max_scan_age', value=0.5)])
    new = {key: counts[key] - before[key] for key in counts}
    assert new['received'] == k
    assert new['processed'] + new['dropped_busy'] + new['dropped_stale'] + new['skipped'] + (
        new['failed']) == k  # fmt: skip
    # one registration per token, plus the first scan (nothing to register), the one in the gate
    # and the backlog when it opened: the rest was shed, counted as busy drops, not queued
    backlog = node.get_parameter('node.backlog').value
    assert new['processed'] <= tokens + 2 + backlog, new
    assert new['dropped_busy'] >= k - tokens - 2 - backlog, new
    assert new['failed'] == 0 and new['skipped'] == 0, new
    with client.lock:
        odoms = list(client.odom)
    indices = [sent[stamp_of(m)][0] for m in odoms]
    assert indices == sorted(indices) and len(set(indices)) == len(indices)  # newest first, once
    for m, index in zip(odoms, indices, strict=True):
        re, te = transform_errors(pose_matrix(m.pose.pose), rot_z(-index * step))
        assert re < 0.5 and te < 0.2, f'scan {index}: {re:.2f} deg {te:.2f} m'
    # Memory stays flat: over the last two thirds of the stream the process grows by less
    # than half of what holding the scans shed then would take (their xyz alone: had the
    # node kept them, RSS would grow by at least that). Tied to the stimulus, not to an
    # allocator's figure: the heap is kept (pipeline.keep_heap), so the first third (the
    # warm-up's peak) is left out, and a leak of a scan's worth per scan fails by 2x.
    # (tools/soak.py measures RSS over 2,000 scans.)
    growth = rss[-1][1] - min(r for _, r in rss[len(rss) // 3 :])
    shed = sum(1 for _, (index, _) in sent.items() if index >= k // 3) - tokens * 2 // 3
    held_mb = shed * 0.5 * len(base) * 3 * 8 / 2**20  # half of base's points, float64 xyz
    assert growth < 0.5 * held_mb, f'RSS +{growth:.0f} MB over the last two thirds ({held_mb:.0f})'
    stamps = [st for st in sorted(seen) if st in sent]
    latencies = np.array([1e3 * (seen[st] - sent[st][1]) for st in stamps])
    print(f'\n20 Hz x {k} scans, {tokens} registrations let through: processed '
          f'{new["processed"]}, dropped busy {new["dropped_busy"]}; latency median '
          f'{np.median(latencies):.0f} ms, max {latencies.max():.0f} ms; '
          f'RSS {rss[0][1]:.0f} -> {rss[-1][1]:.0f} MB (last two thirds +{growth:.0f} MB, '
          f'bound {0.5 * held_mb:.0f} MB)')  # fmt: skip

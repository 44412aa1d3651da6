"""Bad per-point times sent to a live registration_node (real rclpy, DDS, in-process).

A simulated rolling VLP-16 turning at 74 deg/s at 15 m/s (exact poses): every scan is sent with
its ``time`` field broken in one way. What each must give:

* NaN among the times, a wrong unit (ms or ns where Velodyne writes s), times seconds outside the
  scan: the times are refused (``deskew_skipped`` counted, the reason logged and kept), the scan
  is registered as it is: the same poses as with deskewing off, nothing skipped or failed.
* The points in another order than their firing (with their times): deskewed as usual, the same
  poses as in firing order.
* Ouster's ``t`` in microseconds where it holds nanoseconds (a 0.1 ms sweep), or one time for
  every point: too short for a full turn of bearings, refused the same way.

After each, the node is still up: the next case's scans (and a last good drive) are registered.
"""

from __future__ import annotations

import numpy as np
import pytest
from node_testing import GICP_PARAMS, odom_at, pose_matrix, running_node, settle

rclpy = pytest.importorskip('rclpy')

from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from relato_core.geometry import transform_errors  # noqa: E402
from relato_lab.data.sensors import sensor_model  # noqa: E402
from relato_lab.data.synth import SceneSimulator  # noqa: E402
from relato_ros.pointcloud import ns_to_stamp  # noqa: E402

pytestmark = [pytest.mark.ros]

_FRAMES = 4
_T0 = 1_710_000_000 * 10**9
_DATATYPES = {'<f4': 7, '<f8': 8, '<u4': 6}


@pytest.fixture(scope='module')
def drive():
    sim = SceneSimulator(1, 'drive', _FRAMES, 10.0, 15.0, 0.0, sensor_model('vlp16'),
                         rolling=True)  # fmt: skip
    return [sim.scan_with_times(k) for k in range(_FRAMES)], sim.poses


@pytest.fixture(scope='module')
def system():
    with running_node({**GICP_PARAMS, 'node.base_frame': 'velodyne'}) as sys_:
        yield sys_.node, sys_.client


def _cloud(xyz, values, stamp_ns: int, field: str, dtype: str) -> PointCloud2:
    layout = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), (field, dtype)])
    packed = np.zeros(len(xyz), layout)
    for axis, name in enumerate('xyz'):
        packed[name] = xyz[:, axis]
    packed[field] = values
    msg = PointCloud2()
    msg.header.frame_id = 'velodyne'
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.height, msg.width = 1, len(xyz)
    msg.fields = [PointField(name=n, offset=4 * k, datatype=7, count=1)
                  for k, n in enumerate('xyz')]  # fmt: skip
    msg.fields.append(PointField(name=field, offset=12, datatype=_DATATYPES[dtype], count=1))
    msg.point_step = layout.itemsize
    msg.row_step = layout.itemsize * len(xyz)
    msg.data = packed.tobytes()
    return msg


def _send(node, client, clouds) -> list[np.ndarray]:
    """Resets the node, sends the clouds of one drive, returns the poses published for them."""
    client.call(client.reset, Trigger.Request())
    poses = []
    for k, make in enumerate(clouds):
        stamp = _T0 + k * 10**8
        client.points.publish(make(stamp))
        assert client.wait_for(lambda s=stamp: bool(odom_at(client, s)), 60.0), k
        poses.append(pose_matrix(odom_at(client, stamp)[-1].pose.pose))
        client.odom.clear()
    return poses


def _velodyne(scans, change=lambda xyz, t: (xyz, t), dtype='<f4'):
    def make(xyz, t):
        xyz, t = change(xyz[:, :3], t.astype(np.float64))
        return lambda stamp: _cloud(xyz, t, stamp, 'time', dtype)

    return [make(xyz, t) for xyz, t in scans]


def _errors(poses, truth) -> np.ndarray:
    return np.array([
        transform_errors(np.linalg.inv(poses[k - 1]) @ poses[k],
                         np.linalg.inv(truth[k - 1]) @ truth[k])[1]
        for k in range(1, len(poses))
    ])  # fmt: skip


@pytest.fixture(scope='module')
def references(system, drive):
    """The poses with good times, and with deskewing off."""
    node, client = system
    scans, _ = drive
    good = _send(node, client, _velodyne(scans))
    node.set_parameters([Parameter('deskew.enabled', value=False)])
    try:
        off = _send(node, client, _velodyne(scans))
    finally:
        node.set_parameters([Parameter('deskew.enabled', value=True)])
    return good, off


def _nan(xyz, t):
    t = t.copy()
    t[::97] = np.nan
    return xyz, t


REFUSED = {
    'nan': (_nan, '<f4', 'non-finite times'),
    'ms-as-s': (lambda xyz, t: (xyz, t * 1e3), '<f4', 'wrong unit'),
    'ns-as-s': (lambda xyz, t: (xyz, t * 1e9), '<f8', 'wrong unit'),
    'one-time': (lambda xyz, t: (xyz, np.zeros_like(t)), '<f4', 'a full turn'),
    'seconds-after': (lambda xyz, t: (xyz, t + 3.0), '<f4', 'outside'),
    'seconds-before': (lambda xyz, t: (xyz, t - 2.0), '<f4', 'outside'),
}


@pytest.mark.parametrize('case', sorted(REFUSED))
def test_refused_times_leave_the_scan_as_it_is(system, drive, references, case) -> None:
    change, dtype, why = REFUSED[case]
    _check_refused(system, drive, references, lambda scans: _velodyne(scans, change, dtype), why)


def test_ouster_microseconds_as_nanoseconds_are_refused(system, drive, references) -> None:
    def clouds(scans):
        return [
            (lambda s, xyz=xyz, t=t: _cloud(xyz[:, :3], np.round(t * 1e6), s, 't', '<u4'))
            for xyz, t in scans
        ]

    _check_refused(system, drive, references, clouds, 'a full turn')


def _check_refused(system, drive, references, clouds, why) -> None:
    node, client = system
    scans, truth = drive
    before, odometry = settle(node), dict(node._odometry.counts)
    poses = _send(node, client, clouds(scans))
    after = settle(node, before, _FRAMES)
    new = {k: after[k] - before[k] for k in after}
    assert new['received'] == new['processed'] == _FRAMES
    assert new['skipped'] == new['failed'] == 0, new
    counts = {k: node._odometry.counts[k] - odometry[k] for k in odometry}
    assert counts['deskewed'] == 0, counts
    assert counts['deskew_skipped'] == _FRAMES - 1, counts  # the first scan: no motion yet
    reason = node._odometry.last_deskew.reason  # what the node logs as its warning
    assert 'not deskewed' in reason and why in reason, reason
    _, off = references
    for got, want in zip(poses, off, strict=True):  # registered undeskewed: as with it off
        np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-4)
    assert _errors(poses, truth).max() < 0.5  # and not lost: the turn bends them by ~0.05 m


def test_points_out_of_firing_order_are_deskewed_alike(system, drive, references) -> None:
    node, client = system
    scans, truth = drive
    rng = np.random.default_rng(0)

    def shuffle(xyz, t):
        order = rng.permutation(len(t))
        return xyz[order], t[order]

    before = dict(node._odometry.counts)
    poses = _send(node, client, _velodyne(scans, shuffle))
    assert node._odometry.counts['deskewed'] - before['deskewed'] == _FRAMES - 1
    assert node._odometry.counts['deskew_skipped'] == before['deskew_skipped']
    good, off = references
    for got, want in zip(poses, good, strict=True):  # a voxel grid's sums in another order
        assert transform_errors(got, want)[1] < 0.005
    assert _errors(poses, truth).mean() < 0.75 * _errors(off, truth).mean()


def test_the_node_is_still_registering(system, drive, references) -> None:
    node, client = system
    scans, truth = drive
    good, _ = references
    poses = _send(node, client, _velodyne(scans))
    for got, want in zip(poses, good, strict=True):
        assert transform_errors(got, want)[1] < 1e-3
    assert settle(node)['failed'] == 0

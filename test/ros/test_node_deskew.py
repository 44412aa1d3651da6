"""registration_node deskews clouds that carry a per-point time field."""

from __future__ import annotations

import numpy as np
import pytest
from node_testing import GICP_PARAMS, odom_at, pose_matrix, running_node

rclpy = pytest.importorskip('rclpy')

from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from relato_core.geometry import transform_errors  # noqa: E402
from relato_lab.data.sensors import sensor_model  # noqa: E402
from relato_lab.data.synth import SceneSimulator  # noqa: E402
from relato_ros.pointcloud import ns_to_stamp  # noqa: E402

pytestmark = [pytest.mark.ros]

_FRAMES = 6
_T0 = 1_700_000_000 * 10**9


@pytest.fixture(scope='module')
def drive():
    """A rolling VLP-16 at 15 m/s in a -74 deg/s turn (seed 1), Velodyne ``time`` field."""
    sim = SceneSimulator(1, 'drive', _FRAMES, 10.0, 15.0, 0.0, sensor_model('vlp16'),
                         rolling=True)  # fmt: skip
    scans = [sim.scan_with_times(k) for k in range(_FRAMES)]
    return scans, sim.poses


@pytest.fixture(scope='module')
def system():
    with running_node({**GICP_PARAMS, 'node.base_frame': 'velodyne'}) as sys_:
        yield sys_.node, sys_.client


def _cloud(xyz: np.ndarray, times: np.ndarray, stamp_ns: int, dtype: str = '<f4') -> PointCloud2:
    """x, y, z FLOAT32 and ``time`` (FLOAT32 as Velodyne writes it, or another ``dtype``)."""
    layout = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('time', dtype)])
    packed = np.zeros(len(xyz), layout)
    for axis, name in enumerate('xyz'):
        packed[name] = xyz[:, axis]
    packed['time'] = times
    msg = PointCloud2()
    msg.header.frame_id = 'velodyne'
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.height, msg.width = 1, len(xyz)
    datatype = {'<f4': 7, '<f8': 8, '<u4': 6}[dtype]
    msg.fields = [PointField(name=n, offset=4 * k, datatype=7 if k < 3 else datatype, count=1)
                  for k, n in enumerate(('x', 'y', 'z', 'time'))]  # fmt: skip
    msg.point_step = layout.itemsize
    msg.row_step = layout.itemsize * len(xyz)
    msg.data = packed.tobytes()
    return msg


def _drive(node, client, scans, dtype='<f4') -> list[np.ndarray]:
    client.odom.clear()
    client.call(client.reset, Trigger.Request())
    poses = []
    for k, (scan, times) in enumerate(scans):
        stamp = _T0 + k * 10**8
        client.points.publish(_cloud(scan[:, :3], times, stamp, dtype))
        assert client.wait_for(lambda s=stamp: bool(odom_at(client, s)), 60.0), k
        poses.append(pose_matrix(odom_at(client, stamp)[-1].pose.pose))
    return poses


def _mean_te(poses, truth) -> float:
    errors = []
    for k in range(1, len(poses)):
        gt = np.linalg.inv(truth[k - 1]) @ truth[k]
        errors.append(transform_errors(np.linalg.inv(poses[k - 1]) @ poses[k], gt)[1])
    return float(np.mean(errors))


def test_a_time_field_is_read_and_the_scans_deskewed(system, drive) -> None:
    node, client = system
    scans, truth = drive
    before = dict(node._odometry.counts)
    on = _drive(node, client, scans)
    counts = node._odometry.counts
    assert counts['deskewed'] - before['deskewed'] == _FRAMES - 1
    assert counts['deskew_skipped'] == before['deskew_skipped']

    node.set_parameters([Parameter('deskew.enabled', value=False)])
    try:
        off = _drive(node, client, scans)
    finally:
        node.set_parameters([Parameter('deskew.enabled', value=True)])
    assert node._odometry.counts['deskewed'] == counts['deskewed']  # none while off
    # measured: 0.012 m a scan deskewed, 0.040 m not (the scans bend in the turn)
    assert _mean_te(on, truth) < 0.75 * _mean_te(off, truth)


@pytest.mark.parametrize(
    ('dtype', 'scale', 'noted'),
    [('<u4', 1e9, 0), ('<f8', 1e9, 2)],
    ids=['uint32-time', 'nanoseconds-as-seconds'],
)
def test_bad_times_are_not_a_failure(system, drive, dtype, scale, noted) -> None:
    """A ``time`` field of no driver's datatype (read without it) or in the wrong unit (a span
    of 1e8 s: counted, logged): the scans are registered undeskewed, nothing skipped."""
    node, client = system
    scans, _ = drive
    before = dict(node._odometry.counts)
    skipped = node.stats.snapshot_counts()['skipped']
    bad = [(scan, times * scale) for scan, times in scans[:3]]
    poses = _drive(node, client, bad, dtype=dtype)
    assert len(poses) == 3
    counts = node._odometry.counts
    assert counts['deskewed'] == before['deskewed']
    assert counts['deskew_skipped'] - before['deskew_skipped'] == noted
    assert node.stats.snapshot_counts()['skipped'] == skipped

"""``relato replay --storage mcap``: the run as MCAP that Foxglove opens, read back with ``mcap``.

Real KITTI scans (../shared/data) -> ``relato kitti2bag`` (a mount turned 0.5 rad on
/tf_static) -> ``relato replay --storage mcap`` through the installed registration_node over
DDS (private ROS_DOMAIN_ID). The MCAP is read with the ``mcap`` library and decoded with
``mcap-ros2-support`` (what Foxglove does): ros2msg schemas, cdr, every topic of the run, one
TFMessage per odometry equal to it, the clouds in the sensor frame, one timeline in order.
The run also wrote the map (PLY + PNG), the scores, and it re-scores from the MCAP alone.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from relato_lab.cli import main as cli_main
from relato_lab.data.kitti2bag import convert
from relato_lab.replay import find_node_executable
from relato_lab.replay.map import read_ply
from relato_lab.scoring import score_bags

pytestmark = [pytest.mark.ros, pytest.mark.data]
mcap_reader = pytest.importorskip('mcap.reader')
mcap_ros2_decoder = pytest.importorskip('mcap_ros2.decoder')

MOUNT = [0.3, 0.0, 1.7, 0.0, 0.0, 0.5]
TOPICS = {
    '/points': 'sensor_msgs/msg/PointCloud2',
    '/odom': 'nav_msgs/msg/Odometry',
    '/tf': 'tf2_msgs/msg/TFMessage',
    '/tf_static': 'tf2_msgs/msg/TFMessage',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    '/ground_truth': 'nav_msgs/msg/Odometry',
    '/relative_transform': 'geometry_msgs/msg/TransformStamped',
}


def _matrix(translation, rotation) -> np.ndarray:
    from relato_core.geometry.transforms import matrix_from_quaternion

    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion(np.array([rotation.x, rotation.y, rotation.z, rotation.w]))
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


def _stamp(header) -> int:
    return header.stamp.sec * 10**9 + header.stamp.nanosec


@pytest.fixture(autouse=True)
def private_domain(spare_domain: int) -> None:
    try:
        find_node_executable()
    except Exception as err:  # noqa: BLE001
        pytest.skip(f'registration_node not installed: {err}')


@pytest.mark.slow
def test_replay_records_an_mcap_that_foxglove_reads(
    kitti00_seq: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    bag = tmp_path / 'seq00'
    convert(kitti00_seq, bag, end=5, ground_truth='reference', mount=MOUNT, progress=False)
    out = tmp_path / 'run'
    argv = ['replay', str(bag), '--out', str(out), '--storage', 'mcap', '--no-progress']
    argv += ['--compare-kiss']  # the output bag is rewritten with /kiss_icp/odom: still MCAP
    argv += ['--param', 'pipeline.coarse:=none', '--param', 'preprocess.refine_voxel_size:=0.8']
    assert cli_main(argv) == 0
    printed = capsys.readouterr().out
    assert 'published 6 scans, odometry for 6' in printed
    (mcap_path,) = sorted((out / 'bag').glob('*.mcap'))
    assert f'MCAP for Foxglove (clouds, /tf, /odom, ground truth): {mcap_path}' in printed

    messages = defaultdict(list)
    log_times = []
    with open(mcap_path, 'rb') as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[mcap_ros2_decoder.DecoderFactory()])
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(TOPICS) <= set(channels)
        for topic, msgtype in TOPICS.items():
            channel = channels[topic]
            schema = summary.schemas[channel.schema_id]
            assert (channel.message_encoding, schema.encoding, schema.name) == (
                'cdr', 'ros2msg', msgtype
            )  # fmt: skip
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
            log_time_order=False
        ):
            messages[channel.topic].append(decoded)
            log_times.append(message.log_time)
    assert log_times == sorted(log_times), 'the MCAP is not written in log-time order'
    assert {t: len(messages[t]) for t in ('/points', '/odom', '/tf', '/ground_truth')} == {
        '/points': 6, '/odom': 6, '/tf': 6, '/ground_truth': 6
    }  # fmt: skip
    assert len(messages['/tf_static']) == 1 and len(messages['/diagnostics']) >= 1
    assert len(messages['/kiss_icp/odom']) == 6
    # the clouds as published: the sensor frame, full scans
    assert {m.header.frame_id for m in messages['/points']} == {'velodyne'}
    assert all(m.width * m.height > 50_000 for m in messages['/points'])
    # one TFMessage per odometry, equal to it
    for odom, tf in zip(messages['/odom'], messages['/tf'], strict=True):
        (t,) = tf.transforms
        assert (t.header.frame_id, t.child_frame_id) == ('odom', 'base_link')
        assert _stamp(t.header) == _stamp(odom.header)
        pose = odom.pose.pose
        assert np.allclose(_matrix(t.transform.translation, t.transform.rotation),
                           _matrix(pose.position, pose.orientation), atol=1e-9)  # fmt: skip
    # the static tree connects base_link and the clouds' frame (Foxglove shows them in odom)
    static = {(t.header.frame_id, t.child_frame_id) for t in messages['/tf_static'][0].transforms}
    assert ('base_link', 'velodyne') in static
    # the node took the mounting from /tf_static: the car drives along +0.5 rad in base_link
    last = messages['/odom'][-1].pose.pose.position
    assert abs(np.degrees(np.arctan2(last.y, last.x)) - np.degrees(0.5)) < 3.0
    assert 'mounting base_link <- velodyne from TF' in (out / 'node.log').read_text()

    # the map and the scores; the MCAP alone re-scores (rosbags reads it)
    ply, png = out / 'map.ply', out / 'map.png'
    points = read_ply(ply)
    assert len(points) > 20_000 and png.stat().st_size > 50_000
    assert f'{ply}, {png}' in printed
    scores = json.loads((out / 'score.json').read_text())['relato']
    assert scores['num_pairs'] == 5 and scores['success_rate'] == 1.0
    (s,) = [s for s in score_bags(out / 'bag', out / 'bag')[0] if s.name == 'relato']
    assert s.num_success == 5 and s.te_median_m < 0.15

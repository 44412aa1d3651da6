"""The node in a saved map over DDS: a simulated drive mapped (``relato map build``'s builder),
a bag of a later part of it (kitti2bag) played into a node started with ``map.path`` at that
unknown pose. It places itself within its first 3 scans, then tracks; ``/tf`` carries
``map -> odom`` and ``odom -> base_link``; the pose in the map is right; ``reset`` places it
again; the ``relocalise`` service answers; ``/diagnostics`` counts the tries."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from node_testing import diagnostics_values, pose_matrix, running_node, stamp_of

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from tf2_msgs.msg import TFMessage  # noqa: E402

from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.geometry import transform_errors  # noqa: E402
from relato_core.pointcloud2 import cloud_to_numpy  # noqa: E402
from relato_interfaces.srv import Relocalise  # noqa: E402
from relato_lab.data.kitti import KittiSequence  # noqa: E402
from relato_lab.replay.bag import bag_clouds  # noqa: E402
from relato_ros.transforms_msg import transform_msg_to_matrix  # noqa: E402

pytestmark = [pytest.mark.ros]

FIRST, LAST = 60, 80  # the bag's frames (the map holds frames 0..99)


@pytest.fixture(scope='module')
def world(tmp_path_factory):
    from relato_core.localisation import save_map
    from relato_lab.data.kitti2bag import convert
    from relato_lab.data.synth import simulate_sequence
    from relato_lab.map_cli import build_map, kitti_scans

    tmp = tmp_path_factory.mktemp('map_node')
    seq_dir = simulate_sequence(tmp / 'sim', frames=100, seed=4, trajectory='drive',
                                progress=False)  # fmt: skip
    path = save_map(tmp / 'map.npz', build_map(kitti_scans(seq_dir), RelatoConfig()))
    bag = tmp / 'bag'
    convert(seq_dir, bag, start=FIRST, end=LAST, every=2, progress=False)
    scans = [cloud_to_numpy(m) for m in bag_clouds(bag)]
    return KittiSequence(seq_dir), path, scans


class _Listener:
    def __init__(self, client) -> None:
        self.lock = threading.Lock()
        self.poses: list = []
        self.tf: list = []
        node = client.node
        node.create_subscription(PoseWithCovarianceStamped, 'pose', self._add(self.poses), 10)
        node.create_subscription(TFMessage, '/tf', self._add_tf, 100)
        self.relocalise = node.create_client(Relocalise, 'relocalise')

    def _add(self, store):
        def callback(msg) -> None:
            with self.lock:
                store.append(msg)

        return callback

    def _add_tf(self, msg) -> None:
        with self.lock:
            self.tf.extend(msg.transforms)

    def wait_pose(self, after: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.poses) > after:
                    return True
            time.sleep(0.05)
        return False


def _play_until_placed(client, listener, scans, stamps, start: int) -> int:
    """Plays scans from ``start``; after each the node has a while to place it (by construction
    of the test, not a timing assumption: it waits). Returns how many scans it took."""
    before = len(listener.poses)
    for n, (cloud, stamp) in enumerate(zip(scans[start:], stamps[start:], strict=True), 1):
        client.publish_and_wait_odom(cloud.xyz, stamp, timeout=90.0, frame_id=cloud.frame_id)
        if listener.wait_pose(before, timeout=60.0):
            return n
    return 10**6


def test_node_relocalises_tracks_and_relocalises_after_reset(world):
    seq, path, scans = world
    params = {'map.path': str(path), 'node.reliable_qos': True, 'node.diagnostics_period': 0.3}
    frames = list(range(FIRST, LAST + 1, 2))
    stamps = [int(round(seq.times[f] * 1e9)) + 10**18 for f in frames]
    with running_node(params) as system:
        client = system.client
        listener = _Listener(client)
        took = _play_until_placed(client, listener, scans, stamps, 0)
        assert took <= 3, 'not placed within the first 3 scans'
        for cloud, stamp in zip(scans[took : took + 3], stamps[took : took + 3], strict=True):
            client.publish_and_wait_odom(cloud.xyz, stamp, timeout=90.0, frame_id=cloud.frame_id)
        assert listener.wait_pose(took + 2, 30.0)  # a pose with each tracked scan
        with listener.lock:
            pose_msg = listener.poses[-1]
            children = {(t.header.frame_id, t.child_frame_id) for t in listener.tf}
        assert ('map', 'odom') in children and ('odom', 'base_link') in children
        # the base is the sensor here (no mounting in the bag's TF: identity)
        k = frames[stamps.index(stamp_of(pose_msg))]
        rot, trans = transform_errors(pose_matrix(pose_msg.pose.pose), seq.pose_velo(k))
        assert rot < 1.0 and trans < 0.3, (rot, trans)
        with listener.lock:
            odom_tf = [t for t in listener.tf if t.child_frame_id == 'base_link']
        assert len(odom_tf) >= took + 3  # odom -> base_link went on throughout

        assert client.call(client.reset, Trigger.Request()).success
        again = _play_until_placed(client, listener, scans, stamps, took + 3)
        assert again <= 3, 'not placed again after the reset'

        reply = client.call(listener.relocalise, Relocalise.Request(), timeout=120.0)
        assert reply.success, reply.message
        assert reply.pose.header.frame_id == 'map' and reply.candidates >= 1
        last = frames[stamps.index(stamp_of(reply.pose))]
        rot, trans = transform_errors(pose_matrix(reply.pose.pose.pose), seq.pose_velo(last))
        assert rot < 1.0 and trans < 0.3
        with listener.lock:
            map_odom = [t for t in listener.tf if t.child_frame_id == 'odom']
        T = transform_msg_to_matrix(map_odom[-1].transform)
        assert np.all(np.isfinite(T))

        def counted() -> bool:
            with client.lock:
                if not client.diagnostics:
                    return False
                values = diagnostics_values(client.diagnostics[-1])
            return int(values.get('map_relocalise_verified', 0)) >= 3

        assert client.wait_for(counted, 20.0)
        values = diagnostics_values(client.diagnostics[-1])
        tried = int(values['map_relocalise_tried'])
        assert tried == int(values['map_relocalise_verified']) + int(
            values['map_relocalise_refused']
        )

"""registration_node with its default pipeline (the ReLaTo network) on a +180 degree turn.

Skipped where the shipped weights are absent (``relato_core/weights/relato_<variant>.pt``).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from node_testing import Recorder, ns, pose_matrix, yawed

rclpy = pytest.importorskip('rclpy')

from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.geometry.metrics import transform_errors  # noqa: E402
from relato_core.geometry.transforms import rot_z  # noqa: E402
from relato_core.model.inference import default_weights_path  # noqa: E402
from relato_lab.data.kitti import KittiSequence  # noqa: E402
from relato_ros.node import RegistrationNode  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.data]


def test_default_network_pipeline_on_a_half_turn(kitti00_seq):
    weights = default_weights_path(RelatoConfig().model.variant)
    if not weights.is_file():
        pytest.skip(f'no shipped weights at {weights}')
    seq = KittiSequence(kitti00_seq)
    ref = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = RegistrationNode(
        context=ctx, parameter_overrides=[Parameter('node.reliable_qos', value=True)]
    )
    executor = MultiThreadedExecutor(num_threads=3, context=ctx)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    client = Recorder(ctx)
    try:
        assert node.config.pipeline.coarse == 'network'
        client.wait_for_subscriber()
        client.publish_and_wait_odom(yawed(seq, 0, 0.0), ns(seq.times[0]))
        msg = client.publish_and_wait_odom(yawed(seq, 1, np.pi), ns(seq.times[1]), timeout=60.0)
        gt = ref[(0, 1)] @ np.linalg.inv(rot_z(np.pi))
        re, te = transform_errors(pose_matrix(msg.pose.pose), gt)
        assert re < 1.0 and te < 0.2, (re, te)
    finally:
        client.close()
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)

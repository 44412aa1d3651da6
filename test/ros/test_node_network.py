"""registration_node with its default pipeline (the ReLaTo network) on a +180 degree turn.

Skipped where the shipped weights are absent (``relato_core/weights/relato_<variant>.pt``).
"""

from __future__ import annotations

import numpy as np
import pytest
from node_testing import ns, pose_matrix, running_node, yawed

rclpy = pytest.importorskip('rclpy')

from relato_core.config import RelatoConfig  # noqa: E402
from relato_core.geometry.metrics import transform_errors  # noqa: E402
from relato_core.geometry.transforms import rot_z  # noqa: E402
from relato_core.model.inference import default_weights_path  # noqa: E402
from relato_lab.data.kitti import KittiSequence  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.data]


def test_default_network_pipeline_on_a_half_turn(kitti00_seq):
    weights = default_weights_path(RelatoConfig().model.variant)
    if not weights.is_file():
        pytest.skip(f'no shipped weights at {weights}')
    seq = KittiSequence(kitti00_seq)
    ref = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
    with running_node({'node.reliable_qos': True}) as sys_:
        node, client = sys_.node, sys_.client
        assert node.config.pipeline.coarse == 'network'
        client.publish_and_wait_odom(yawed(seq, 0, 0.0), ns(seq.times[0]))
        msg = client.publish_and_wait_odom(yawed(seq, 1, np.pi), ns(seq.times[1]), timeout=60.0)
    gt = ref[(0, 1)] @ np.linalg.inv(rot_z(np.pi))
    re, te = transform_errors(pose_matrix(msg.pose.pose), gt)
    assert re < 1.0 and te < 0.2, (re, te)


def test_simulated_drive_is_tracked_and_the_paths_are_counted():
    """The live node with its defaults on a simulated 10 Hz drive, then a +90 degree jump:
    every scan gets odometry; tracking answers the drive, the global path the jump, and the
    node's counters (and /diagnostics) say so."""
    from node_testing import diagnostics_values

    from relato_lab.data.synth import SceneSimulator

    weights = default_weights_path(RelatoConfig().model.variant)
    if not weights.is_file():
        pytest.skip(f'no shipped weights at {weights}')
    sim = SceneSimulator(seed=4, trajectory='drive', frames=12, hz=10.0, speed=10.0)
    params = {'node.reliable_qos': True, 'node.diagnostics_period': 0.2}
    with running_node(params) as sys_:
        node, client = sys_.node, sys_.client
        poses = []
        for k in range(len(sim)):  # lock-step: each scan waits for its odometry
            msg = client.publish_and_wait_odom(sim.scan(k)[:, :3], ns(0.1 * k), timeout=60.0)
            poses.append(pose_matrix(msg.pose.pose))
        for k in range(1, len(sim)):
            re, te = transform_errors(
                np.linalg.inv(poses[k - 1]) @ poses[k], sim.relative(k - 1, k)
            )
            assert re < 0.5 and te < 0.1, (k, re, te)
        jump = sim.scan(len(sim) - 1)[:, :3] @ rot_z(np.pi / 2)[:3, :3].T  # the sensor turns
        client.publish_and_wait_odom(jump, ns(0.1 * len(sim)), timeout=60.0)
        # counted right after publication: wait for the count, not for time
        assert client.wait_for(
            lambda: node.stats.snapshot_counts()['processed'] == len(sim) + 1, timeout=10.0
        )
        counts = node.stats.snapshot_counts()
        assert counts['path_tracking'] >= len(sim) - 2
        assert counts['path_global'] + counts['path_fallback'] >= 1
        assert counts['path_tracking'] + counts['path_global'] + counts['path_fallback'] == len(
            sim
        )
        assert client.wait_for(lambda: any(
            diagnostics_values(m).get('path_tracking') == str(counts['path_tracking'])
            for m in client.diagnostics), timeout=10.0)  # fmt: skip


def test_the_cross_check_runs_in_a_child_process_that_ends_with_the_node():
    """Defaults: the cross-check registrar is a separate, niced interpreter (no GIL shared with
    the scan path); it answers the node's checks, and destroying the node ends it."""
    import os

    from relato_core.remote import RemoteRegistrar
    from relato_lab.data.synth import SceneSimulator

    weights = default_weights_path(RelatoConfig().model.variant)
    if not weights.is_file():
        pytest.skip(f'no shipped weights at {weights}')
    sim = SceneSimulator(seed=5, trajectory='drive', frames=4, hz=10.0, speed=8.0)
    with running_node({'node.reliable_qos': True}) as sys_:
        node, client = sys_.node, sys_.client
        remote = node._odometry.checker.registrar
        assert isinstance(remote, RemoteRegistrar) and remote.alive  # ready before listening
        pid = remote.pid
        assert pid != os.getpid() and os.getpriority(os.PRIO_PROCESS, pid) >= 10
        for k in range(len(sim)):
            client.publish_and_wait_odom(sim.scan(k)[:, :3], ns(0.1 * k), timeout=60.0)
        # the first tracked scan is checked at once; wait for the check, not for time
        assert node._odometry.checker.wait_idle(120.0)
        client.publish_and_wait_odom(sim.scan(len(sim) - 1)[:, :3], ns(0.1 * len(sim)), 60.0)
        counts = node._odometry.checker.counts
        assert counts['runs'] >= 1 and counts['agreed'] >= 1 and counts['disagreed'] == 0
    with pytest.raises(ProcessLookupError):  # reaped: close() waited for it
        os.kill(pid, 0)

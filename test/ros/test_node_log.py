"""The node's log says what happens: the ready line after remapping, runs of failed scans."""

from __future__ import annotations

import threading

import numpy as np
import pytest

pytest.importorskip('rclpy')

from node_testing import WAIT_S, Recorder, settle, wait_counts  # noqa: E402

from relato_ros.diagnostics import FailureRun  # noqa: E402


def test_a_run_of_failures_is_counted_and_its_end_said():
    run = FailureRun(throttle_s=2.0)
    assert run.failed('scan failed: degenerate geometry', 10.0) == (
        'no odometry for 1 scan (0.0 s): scan failed: degenerate geometry'
    )
    assert run.failed('scan failed: degenerate geometry', 10.5) is None  # throttled...
    assert run.failed('scan failed: degenerate geometry', 11.0) is None
    # ...but the next line counts every scan of the run
    assert run.failed('scan failed: too few points', 12.1) == (
        'no odometry for 4 scans (2.1 s): scan failed: too few points'
    )
    assert run.succeeded(12.5) == 'odometry again after 4 scans without (2.5 s)'
    assert run.succeeded(12.6) is None
    # a new run is said at once, however soon after the last line
    assert run.failed('scan skipped: empty scan', 12.7).startswith('no odometry for 1 scan')


def test_a_short_run_inside_the_throttle_is_still_counted():
    run = FailureRun(throttle_s=2.0)
    lines = [run.failed('bad', t) for t in (0.0, 0.1, 0.2)]
    assert lines[0] is not None and lines[1:] == [None, None]
    assert run.succeeded(0.3) == 'odometry again after 3 scans without (0.3 s)'


@pytest.fixture
def remapped():
    """A node whose topics are remapped on the command line, and a client on the same
    context (the remaps apply to it too)."""
    import rclpy
    from rclpy.parameter import Parameter

    from relato_ros.node import RegistrationNode, make_executor

    ctx = rclpy.Context()
    rclpy.init(
        context=ctx,
        args=['--ros-args', '-r', 'points:=/velodyne_points', '-r', 'odom:=/lidar/odom'],
    )
    params = {'pipeline.coarse': 'none', 'node.reliable_qos': True, 'node.odom_frame': 'world'}
    node = RegistrationNode(
        context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]
    )
    executor = make_executor(ctx)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    client = Recorder(ctx)
    try:
        client.wait_for_subscriber()
        yield node, client
    finally:
        client.close()
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_the_ready_line_names_the_topics_after_remapping_and_the_settings(remapped):
    node, _ = remapped
    line = node.ready_line()
    assert '/velodyne_points (reliable, depth 5) -> /lidar/odom, /transform' in line
    assert 'frames world -> base_link, TF world -> base_link' in line
    assert 'coarse=none' in line and 'refine=gicp' in line and 'deskew=auto' in line
    assert 'services /register_clouds, /reset' in line and "'points'" not in line


def test_failed_scans_in_a_row_are_logged_with_their_count(remapped, capfd):
    node, client = remapped
    rng = np.random.default_rng(0)
    for i in range(3):
        client.publish(np.zeros((0, 3)), (i + 1) * 100_000_000)  # empty scans: no odometry
    wait_counts(node, skipped=3)
    before = node.stats.snapshot_counts()
    xyz = rng.uniform(-20, 20, (4000, 3))
    client.publish(xyz, 400_000_000)
    settle(node, before, n=1, timeout=WAIT_S)
    err = capfd.readouterr().err
    assert 'no odometry for 1 scan (' in err and 'scan skipped: empty scan' in err, err
    assert 'odometry again after 3 scans without' in err, err

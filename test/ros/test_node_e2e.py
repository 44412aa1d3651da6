"""End to end: the installed ``registration_node`` executable in its own process, over DDS.

Real KITTI scans with large added yaw between them (+90 then +180 degrees), a sensor mounted
off the base (non-identity ``node.sensor_extrinsic``), parameters from a YAML file; the published
odometry of the base is checked against the reference poses; then a parameter change that
would break the pipeline is refused over the parameter service, ``reset``, and a clean SIGINT.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time

import numpy as np
import pytest
from node_testing import ROOT, Recorder, ns, pose_matrix, yawed

rclpy = pytest.importorskip('rclpy')

from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from relato_core.geometry.metrics import transform_errors  # noqa: E402
from relato_core.geometry.se3 import adjoint, se3_log  # noqa: E402
from relato_core.geometry.transforms import rot_z, xyzrpy_to_transform  # noqa: E402
from relato_lab.data.kitti import KittiSequence  # noqa: E402
from relato_ros.transforms_msg import transform_msg_to_matrix  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.data]

EXECUTABLE = ROOT / 'install' / 'relato_ros' / 'lib' / 'relato_ros' / 'registration_node'
EXTRINSIC = [1.1, -0.2, 1.73, 0.0, 0.04, np.pi / 2]  # sensor in the base frame
PARAMS = f"""\
registration_node:
  ros__parameters:
    node:
      odom_frame: odom_e2e
      base_frame: vehicle
      sensor_extrinsic: {EXTRINSIC}
      diagnostics_period: 0.5
    pipeline: {{coarse: fpfh}}
    fpfh: {{ransac_max_iterations: 20000}}
    preprocess: {{refine_voxel_size: 0.8}}
"""


@pytest.fixture(scope='module')
def node_process(tmp_path_factory):
    if not EXECUTABLE.exists():
        pytest.skip(f'{EXECUTABLE} is not built (run tools/setup.sh)')
    tmp = tmp_path_factory.mktemp('e2e')
    params = tmp / 'params.yaml'
    params.write_text(PARAMS)
    log = (tmp / 'node.log').open('w')
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get('OMP_NUM_THREADS', '1'))
    proc = subprocess.Popen(
        [str(EXECUTABLE), '--ros-args', '--params-file', str(params)],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    yield proc, tmp / 'node.log'
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    log.close()


@pytest.fixture(scope='module')
def client(node_process):
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    recorder = Recorder(ctx)
    try:
        recorder.wait_for_subscriber(timeout=40.0)
    except TimeoutError:
        proc, log = node_process
        pytest.fail(f'node did not come up (rc={proc.poll()}):\n{log.read_text()[-3000:]}')
    yield recorder
    recorder.close()
    rclpy.try_shutdown(context=ctx)


def test_installed_node_end_to_end(node_process, client, kitti00_seq):
    proc, log = node_process
    seq = KittiSequence(kitti00_seq)
    ref = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
    E = xyzrpy_to_transform(np.array(EXTRINSIC))
    E_inv = np.linalg.inv(E)
    frames = [0, 1, 2]
    yaws = np.deg2rad([0.0, 90.0, 270.0])  # steps of +90 and +180 degrees
    T_0_k = np.eye(4)
    for n, (frame, yaw) in enumerate(zip(frames, yaws, strict=True)):
        stamp = ns(seq.times[frame])
        msg = client.publish_and_wait_odom(yawed(seq, frame, yaw), stamp, timeout=40.0)
        assert msg.header.frame_id == 'odom_e2e' and msg.child_frame_id == 'vehicle'
        cov = np.array(msg.pose.covariance).reshape(6, 6)
        assert np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0)
        base = pose_matrix(msg.pose.pose)
        if n == 0:
            assert np.allclose(base, np.eye(4), atol=1e-9)
            continue
        inc_sensor = rot_z(yaws[n - 1]) @ ref[(frames[n - 1], frame)] @ np.linalg.inv(rot_z(yaw))
        T_0_k = T_0_k @ ref[(frames[n - 1], frame)]
        gt_sensor = rot_z(yaws[0]) @ T_0_k @ np.linalg.inv(rot_z(yaw))
        gt_base = E @ gt_sensor @ E_inv  # the odometry of the base, not of the sensor
        re, te = transform_errors(base, gt_base)
        assert re < 1.0 and te < 0.25, (frame, re, te)
        # twist of the base in the base frame, from the increment and the stamps
        dt = seq.times[frame] - seq.times[frames[n - 1]]
        gt_twist = adjoint(E) @ se3_log(inc_sensor) / dt
        tw = msg.twist.twist
        twist = np.array([tw.linear.x, tw.linear.y, tw.linear.z,
                          tw.angular.x, tw.angular.y, tw.angular.z])  # fmt: skip
        assert np.allclose(twist[3:], gt_twist[3:], atol=0.2), (twist, gt_twist)
        assert np.allclose(twist[:3], gt_twist[:3], atol=1.5), (twist, gt_twist)
        # relative_transform: this scan in the previous scan's (sensor) frame
        assert client.wait_for(lambda n=n: len(client.relative) >= n, 5.0)
        rel = client.relative[n - 1]
        assert rel.header.frame_id == 'velodyne' and rel.child_frame_id == 'velodyne'
        assert (rel.header.stamp.sec, rel.header.stamp.nanosec) == divmod(stamp, 10**9)
        re, te = transform_errors(transform_msg_to_matrix(rel.transform), inc_sensor)
        assert re < 1.0 and te < 0.2
    # transform carries the same pose as odom
    assert client.wait_for(lambda: len(client.transform) >= len(frames), 5.0)
    last = client.transform[-1]
    assert last.header.frame_id == 'odom_e2e' and last.child_frame_id == 'vehicle'
    assert np.allclose(transform_msg_to_matrix(last.transform), base, atol=1e-6)

    # a breaking parameter change is refused, with the reason, over the parameter service
    set_params = client.node.create_client(SetParameters, '/registration_node/set_parameters')
    request = SetParameters.Request(
        parameters=[Parameter('verify.min_fitness', value=5.0).to_parameter_msg()]
    )
    (result,) = client.call(set_params, request).results
    assert not result.successful and 'min_fitness' in result.reason

    # reset: the next scan is the origin again
    assert client.call(client.reset, Trigger.Request()).success
    msg = client.publish_and_wait_odom(yawed(seq, 4, 0.3), ns(seq.times[4]), timeout=40.0)
    assert np.allclose(pose_matrix(msg.pose.pose), np.eye(4), atol=1e-9)

    # diagnostics from the other process
    assert client.wait_for(lambda: len(client.diagnostics) > 0, 5.0)
    assert proc.poll() is None, log.read_text()[-3000:]
    proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 15.0
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert proc.returncode == 0, log.read_text()[-3000:]

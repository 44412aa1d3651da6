"""``register_clouds`` under malformed requests and concurrent clients, over DDS.

* Malformed requests: clouds from the fuzzing strategies of ``test_pointcloud_fuzz``, empty,
  all-NaN and too-small clouds, non-finite / zero / non-unit quaternions and non-finite
  translations in the initial guess, clouds of unrelated places: every request is answered, with
  ``success=False`` and a message, and the node keeps working.
* Concurrency: four clients call ``register_clouds`` at once while scans stream into the
  odometry at 10 Hz: every call is answered and correct, and the odometry stays correct.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from node_testing import (
    GICP_PARAMS,
    WAIT_S,
    bag_to_rclpy,
    kitti_scans,
    ns,
    pose_matrix,
    running_node,
    stamp_of,
)

rclpy = pytest.importorskip('rclpy')

from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from test_pointcloud_fuzz import layouts, rclpy_messages  # noqa: E402

from relato_core.geometry.metrics import transform_errors  # noqa: E402
from relato_core.geometry.transforms import rot_z  # noqa: E402
from relato_interfaces.srv import RegisterClouds  # noqa: E402
from relato_ros.executor import PoolExecutor  # noqa: E402
from relato_ros.pointcloud import numpy_to_cloud  # noqa: E402
from relato_ros.transforms_msg import matrix_to_transform_msg, transform_msg_to_matrix  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.data]

PARAMS = {
    **GICP_PARAMS,
    'node.diagnostics_period': 0.5,
}


@pytest.fixture(scope='module')
def kitti(kitti00_seq):
    return kitti_scans(kitti00_seq, 11)


@pytest.fixture(scope='module')
def system():
    with running_node(PARAMS) as sys_:
        yield sys_.node, sys_.client, sys_.context


def request(source, target, guess=None) -> RegisterClouds.Request:
    req = RegisterClouds.Request()
    req.source = (
        source
        if isinstance(source, PointCloud2)
        else numpy_to_cloud(source, frame_id='a', stamp_ns=1)
    )
    req.target = (
        target
        if isinstance(target, PointCloud2)
        else numpy_to_cloud(target, frame_id='b', stamp_ns=0)
    )
    if guess is not None:
        req.use_initial_guess = True
        if isinstance(guess, np.ndarray):
            req.initial_guess = matrix_to_transform_msg(guess)
        else:
            req.initial_guess = guess
    return req


def assert_refused(response, *words: str) -> None:
    assert not response.success, response.message
    assert response.message and response.message != 'ok'
    text = response.message.lower()
    assert not words or any(w in text for w in words), response.message


def assert_correct(response, T_true: np.ndarray, re_max: float = 1.0, te_max: float = 0.3):
    assert response.success, response.message
    re, te = transform_errors(transform_msg_to_matrix(response.transform.transform), T_true)
    assert re < re_max and te < te_max, (re, te)


# --- malformed requests -----------------------------------------------------------------------


malformed = st.one_of(rclpy_messages(), layouts().map(bag_to_rclpy))


@settings(
    max_examples=15,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                           HealthCheck.data_too_large],
)  # fmt: skip
@given(bad=malformed, which=st.sampled_from(['source', 'target', 'both']))
def test_fuzzed_clouds_are_refused(system, kitti, bad, which):
    node, client, _ = system
    scans, _ = kitti
    good = numpy_to_cloud(scans[0], frame_id='velodyne', stamp_ns=7)
    bad.header.stamp.sec = min(max(bad.header.stamp.sec, 0), 2**31 - 1)
    source = bad if which in ('source', 'both') else good
    target = bad if which in ('target', 'both') else good
    response = client.call(client.register, request(source, target), timeout=30.0)
    assert_refused(response)


def _transform(t=(0.0, 0.0, 0.0), q=(0.0, 0.0, 0.0, 1.0)):
    from geometry_msgs.msg import Transform

    msg = Transform()
    msg.translation.x, msg.translation.y, msg.translation.z = map(float, t)
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = map(float, q)
    return msg


NAN, INF = float('nan'), float('inf')
BAD_GUESSES = {
    'nan_translation': _transform(t=(NAN, 0, 0)),
    'inf_translation': _transform(t=(0, INF, 0)),
    'huge_translation': _transform(t=(1e300, 0, 0)),
    'nan_quaternion': _transform(q=(NAN, 0, 0, 1)),
    'inf_quaternion': _transform(q=(0, 0, INF, 1)),
    'zero_quaternion': _transform(q=(0, 0, 0, 0)),
    'tiny_quaternion': _transform(q=(0, 0, 0, 1e-12)),
    'huge_quaternion': _transform(q=(1e300, 1e300, 0, 1e300)),
}


@pytest.mark.parametrize('name', list(BAD_GUESSES))
def test_bad_initial_guesses_never_give_a_wrong_answer(system, kitti, name):
    """An unusable guess: refused with a reason, or ignored (the answer is still right)."""
    node, client, _ = system
    scans, ref = kitti
    response = client.call(client.register, request(scans[1], scans[0], BAD_GUESSES[name]))
    assert response.message
    if response.success:
        assert_correct(response, ref[(0, 1)])
    else:
        assert np.all(np.isfinite(transform_msg_to_matrix(response.transform.transform)))


@pytest.mark.parametrize('norm', [0.5, 2.0])
def test_non_unit_quaternion_in_the_guess_is_refused(system, kitti, norm):
    """Found here: it was normalised and used; refused since eba9daf (as tf2, |q| within 0.01)."""
    node, client, _ = system
    scans, _ = kitti
    guess = _transform(q=(0.0, 0.0, 0.0, norm))
    response = client.call(client.register, request(scans[1], scans[0], guess))
    assert_refused(response, 'quaternion')


@pytest.mark.parametrize(
    'source',
    [np.zeros((0, 3)), np.full((2000, 3), np.nan), np.ones((2, 3)), np.zeros((2000, 3)),
     np.full((2000, 3), 1e30)],
    ids=['empty', 'all_nan', 'two_points', 'all_zero', 'all_out_of_range'],
)  # fmt: skip
def test_unusable_clouds_are_refused(system, kitti, source):
    node, client, _ = system
    scans, _ = kitti
    for src, tgt in ((source, scans[0]), (scans[0], source)):
        response = client.call(client.register, request(src, tgt))
        assert_refused(response)


def test_frames_are_echoed_and_unrelated_places_refused(system, kitti):
    node, client, _ = system
    scans, ref = kitti
    # the same place in two differently named frames is a valid request (any two clouds)
    req = request(
        numpy_to_cloud(scans[1], frame_id='lidar_left', stamp_ns=3),
        numpy_to_cloud(scans[0], frame_id='map', stamp_ns=2),
    )
    response = client.call(client.register, req)
    assert_correct(response, ref[(0, 1)])
    assert response.transform.header.frame_id == 'map'
    assert response.transform.child_frame_id == 'lidar_left'
    # two unrelated places: a street and the same street 300 m away
    response = client.call(client.register, request(scans[5] + [300.0, 0.0, 0.0], scans[0]))
    assert_refused(response)
    # a street and an empty field (flat ground): degenerate
    rng = np.random.default_rng(0)
    r, a = 40.0 * np.sqrt(rng.uniform(0.01, 1, 20000)), rng.uniform(0, 2 * np.pi, 20000)
    field = np.stack([r * np.cos(a), r * np.sin(a), np.full_like(r, -1.73)], axis=1)
    response = client.call(client.register, request(field, field + [1.0, 0.0, 0.0]))
    assert_refused(response)


# --- concurrency ------------------------------------------------------------------------------


def test_concurrent_clients_while_streaming(system, kitti):
    node, client, ctx = system
    scans, ref = kitti
    client.call(client.reset, Trigger.Request())
    clients = [Node(f'relato_test_caller_{i}', context=ctx) for i in range(4)]
    services = [n.create_client(RegisterClouds, 'register_clouds') for n in clients]
    executor = PoolExecutor(num_threads=4, context=ctx)  # not rclpy's: rclpy#1452
    for n in clients:
        executor.add_node(n)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    for s in services:
        assert s.wait_for_service(timeout_sec=20.0)

    stop = threading.Event()
    t0, step = ns(7000.0), np.deg2rad(3.0)
    published: dict[int, int] = {}

    def stream() -> None:  # the sensor turns 3 degrees per scan, 10 Hz
        k = 0
        while not stop.is_set():
            stamp = t0 + k * ns(0.1)
            published[stamp] = k
            client.publish(scans[0] @ rot_z(k * step)[:3, :3].T, stamp)
            k += 1
            time.sleep(0.1)

    streamer = threading.Thread(target=stream, daemon=True)
    streamer.start()
    rng = np.random.default_rng(3)
    jobs = []  # (future, T_true, issued)
    try:
        for round_ in range(3):
            for c, service in enumerate(services):
                i = (round_ * 4 + c) % 10
                yaw = float(rng.uniform(-np.pi, np.pi))
                T_true = ref[(i, i + 1)] @ np.linalg.inv(rot_z(yaw))
                guess = T_true @ rot_z(np.deg2rad(4.0))  # a rough prior: 4 degrees off
                guess[:3, 3] += [0.3, -0.2, 0.0]
                src = scans[i + 1] @ rot_z(yaw)[:3, :3].T
                req = request(
                    numpy_to_cloud(src, frame_id=f'src{c}', stamp_ns=1),
                    numpy_to_cloud(scans[i], frame_id='t', stamp_ns=0),
                    guess,
                )
                jobs.append((service.call_async(req), T_true, time.monotonic()))
            time.sleep(0.2)
        deadline = time.monotonic() + 3 * WAIT_S
        while not all(f.done() for f, _, _ in jobs):
            assert time.monotonic() < deadline, 'a register_clouds call was never answered'
            time.sleep(0.05)  # polling the futures
        # the odometry keeps running beside the service: three poses of the stream at least
        assert client.wait_for(
            lambda: sum(stamp_of(m) in published for m in client.odom) >= 3, WAIT_S
        ), f'{len(client.odom)} odometry messages'
    finally:
        stop.set()
        streamer.join(timeout=5.0)
        executor.shutdown(timeout_sec=2.0)
        for n in clients:
            n.destroy_node()
    for future, T_true, _ in jobs:
        assert_correct(future.result(), T_true)
    # every pose the odometry published meanwhile is right
    with client.lock:
        odoms = [m for m in client.odom if stamp_of(m) in published]
    for m in odoms:
        k = published[stamp_of(m)]
        re, te = transform_errors(pose_matrix(m.pose.pose), rot_z(-k * step))
        assert re < 0.5 and te < 0.2, (k, re, te)

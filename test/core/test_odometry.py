"""Scan-to-scan odometry (TrackingOdometry, tracking off) on real KITTI scans with added yaw;
failure policy; base-frame conjugation."""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.config import NodeConfig, RelatoConfig, TrackingConfig
from relato_core.geometry.metrics import transform_errors
from relato_core.geometry.se3 import adjoint, se3_exp, se3_log
from relato_core.geometry.transforms import rot_z, xyzrpy_to_transform
from relato_core.odometry import OdometryUpdate, Status, TrackingOdometry, to_base_frame
from relato_core.protocol import ClosableRegistration, OdometryRegistration
from relato_core.registrar import Registrar
from relato_core.remote import RemoteRegistrar
from relato_lab.data.kitti import KittiSequence

# FPFH + RANSAC as the global stage: no network weights needed, still any yaw.
FAST = {
    'pipeline': {'coarse': 'fpfh'},
    'fpfh': {'ransac_max_iterations': 20000},
    'preprocess': {'refine_voxel_size': 0.8},
}


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def _scan_to_scan(registrar: Registrar, node_cfg: NodeConfig) -> TrackingOdometry:
    """The node's odometry with tracking off: every scan registered onto the previous one."""
    return TrackingOdometry(registrar, node_cfg, config=TrackingConfig(enabled=False))


@pytest.fixture(scope='module')
def registrar() -> Registrar:
    return Registrar(RelatoConfig.from_dict(FAST))


@pytest.fixture(scope='module')
def local_registrar() -> Registrar:
    """No global stage (GICP from the guess): enough for consecutive scans without added yaw."""
    return Registrar(RelatoConfig.from_dict({'pipeline': {'coarse': 'none'}}))


@pytest.fixture(scope='module')
def seq(kitti00_seq) -> KittiSequence:
    return KittiSequence(kitti00_seq)


def _reference(seq: KittiSequence) -> dict[tuple[int, int], np.ndarray]:
    return {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}


def _yawed(seq: KittiSequence, frame: int, yaw: float) -> np.ndarray:
    """Scan ``frame`` seen by a sensor turned by ``yaw``: points in frame k' = Rz(yaw) p."""
    xyz = seq.scan(frame)[:, :3].astype(np.float64)
    return xyz @ rot_z(yaw)[:3, :3].T


def test_registrars_declare_what_the_odometry_needs(registrar) -> None:
    assert isinstance(registrar, OdometryRegistration)  # the global path: min_points, prime
    assert isinstance(registrar, ClosableRegistration)
    remote = RemoteRegistrar(registrar.config, start=False)  # the cross-check's (no child yet)
    try:
        assert isinstance(remote, ClosableRegistration)
    finally:
        remote.close()


class TestLie:
    @pytest.mark.parametrize('angle', [0.0, 1e-10, 0.4, np.pi / 2, 3.0, np.pi - 1e-3, np.pi])
    def test_log_exp_round_trip(self, angle):
        rng = np.random.default_rng(3)
        axis = rng.normal(size=3)
        xi = np.concatenate([rng.normal(size=3), axis / np.linalg.norm(axis) * angle])
        T = se3_exp(xi)
        assert np.allclose(se3_exp(se3_log(T)), T, atol=1e-6)
        assert np.linalg.norm(se3_log(T)[3:]) == pytest.approx(angle, abs=1e-6)

    def test_adjoint_conjugates(self):
        rng = np.random.default_rng(4)
        E = se3_exp(rng.normal(size=6))
        xi = rng.normal(size=6) * 0.3
        assert np.allclose(E @ se3_exp(xi) @ np.linalg.inv(E), se3_exp(adjoint(E) @ xi))


class TestBaseFrame:
    def test_conjugation_with_a_mounted_sensor(self):
        # The base drives a known arc; the sensor sits 1.2 m ahead, 1.7 m up, turned 90 deg and
        # tilted. Sensor odometry (relative to the first sensor pose) must map back to the base.
        E = xyzrpy_to_transform(np.array([1.2, -0.3, 1.7, 0.05, -0.1, np.pi / 2]))
        twist_base = np.array([5.0, 0.0, 0.0, 0.0, 0.0, 0.6])  # 5 m/s, 0.6 rad/s, body frame
        dt = 0.1
        B_prev = np.eye(4)
        for k in range(1, 6):
            B = B_prev @ se3_exp(twist_base * dt)
            P = np.linalg.inv(E) @ B @ E  # T_odom_sensor as the odometry reports it
            P_prev = np.linalg.inv(E) @ B_prev @ E
            inc = np.linalg.inv(P_prev) @ P
            cov = np.diag([1e-4, 2e-4, 3e-4, 1e-6, 2e-6, 3e-6])
            update = OdometryUpdate(
                status=Status.OK,
                reason='ok',
                pose=P,
                increment=inc,
                covariance=cov,
                twist=se3_log(inc) / dt,
                stamp_ns=_ns(k * dt),
                frame_id='velodyne',
                dt=dt,
            )
            base = to_base_frame(update, E)
            assert np.allclose(base.pose, B, atol=1e-9)
            assert np.allclose(base.increment, np.linalg.inv(B_prev) @ B, atol=1e-9)
            assert np.allclose(base.twist, twist_base, atol=1e-9)
            A = adjoint(E)
            assert np.allclose(base.covariance, A @ cov @ A.T)
            assert np.allclose(base.twist_covariance, A @ cov @ A.T / dt**2)
            B_prev = B

    def test_identity_mounting_changes_nothing(self):
        P = xyzrpy_to_transform(np.array([3.0, 1.0, 0.0, 0.0, 0.0, 2.0]))
        u = OdometryUpdate(Status.OK, 'ok', P, P, np.eye(6), np.ones(6), 1, 'b', dt=1.0)
        base = to_base_frame(u, np.eye(4))
        assert np.allclose(base.pose, P) and np.allclose(base.twist, np.ones(6))


class TestRealScans:
    def test_large_yaw_sequence_against_ground_truth(self, seq, registrar):
        ref = _reference(seq)
        frames = [0, 1, 2, 3]
        yaws = [0.0, np.pi / 2, np.pi / 2 + np.pi, np.pi / 2 + np.pi + 0.5]  # +90, +180, +29
        odom = _scan_to_scan(registrar, NodeConfig())
        T_0_k = np.eye(4)
        for n, (frame, yaw) in enumerate(zip(frames, yaws, strict=True)):
            update = odom.process(_yawed(seq, frame, yaw), _ns(seq.times[frame]), 'velodyne')
            if n == 0:
                assert update.status is Status.FIRST
                assert np.allclose(update.pose, np.eye(4))
                continue
            assert update.status is Status.OK, update.reason
            T_0_k = T_0_k @ ref[(frames[n - 1], frame)]
            gt_pose = rot_z(yaws[0]) @ T_0_k @ np.linalg.inv(rot_z(yaw))
            re, te = transform_errors(update.pose, gt_pose)
            assert re < 1.0 and te < 0.2, (frame, re, te)
            gt_inc = rot_z(yaws[n - 1]) @ ref[(frames[n - 1], frame)] @ np.linalg.inv(rot_z(yaw))
            re, te = transform_errors(update.increment, gt_inc)
            assert re < 1.0 and te < 0.2
            dt = seq.times[frame] - seq.times[frames[n - 1]]
            assert update.dt == pytest.approx(dt)
            # the twist integrates back to the increment
            assert np.allclose(se3_exp(update.twist * dt), update.increment, atol=1e-9)
            assert update.covariance.shape == (6, 6)
            assert np.all(np.isfinite(update.covariance))
            assert update.prev_frame_id == 'velodyne' and update.result.success

    def test_bad_input_is_skipped_and_never_integrated(self, seq, local_registrar):
        cfg = NodeConfig(max_consecutive_failures=3)
        odom = _scan_to_scan(local_registrar, cfg)
        scan0 = _yawed(seq, 0, 0.0)
        t0 = _ns(seq.times[0])
        assert odom.process(scan0, t0, 'velodyne').status is Status.FIRST
        nan = np.full((5000, 3), np.nan)
        bad = [
            (np.zeros((0, 3)), 'empty'),
            (nan, 'empty'),
            (scan0[:10], 'too few points'),
            (np.ones((100, 2)), r'\(N, 3\+\)'),
            (np.array(['a', 'b']), r'\(N, 3\+\)'),
        ]
        for k, (points, reason) in enumerate(bad):
            update = odom.process(points, t0 + (k + 1) * 1000, 'velodyne')
            assert update.status is Status.SKIPPED
            assert pytest.approx(0) == np.abs(update.pose - np.eye(4)).max()
            import re

            assert re.search(reason, update.reason), update.reason
        assert odom.consecutive_failures == 0  # unusable input does not count
        # duplicate and backwards stamps: skipped, counted toward a re-anchor
        last = t0 + len(bad) * 1000
        assert odom.process(scan0, t0, 'velodyne').reason.startswith('duplicate')
        backwards = odom.process(scan0, t0 - 10, 'velodyne')
        assert backwards.status is Status.SKIPPED and 'non-monotonic' in backwards.reason
        assert odom.consecutive_failures == 2
        # a new frame_id: skipped; the third consecutive rejection re-anchors on the scan
        changed = odom.process(scan0, last + 10**8, 'lidar_top')
        assert changed.status is Status.SKIPPED and changed.reference_replaced
        assert 'frame_id changed' in changed.reason and 'reference replaced' in changed.reason
        assert odom.consecutive_failures == 0 and np.allclose(odom.pose, np.eye(4))
        # from then on the new frame is the reference frame
        scan1 = _yawed(seq, 1, 0.0)
        update = odom.process(scan1, last + 2 * 10**8, 'lidar_top')
        assert update.status is Status.OK, update.reason

    def test_failure_policies_and_reset(self, seq, local_registrar):
        rng = np.random.default_rng(0)
        # A scan that only sees the ego vehicle (all points inside preprocess.min_range): a
        # usable array the registrar cannot register (it says why), at no RANSAC cost.
        noise = rng.uniform(-1.2, 1.2, size=(3000, 3))
        scan0, scan1, scan2 = (_yawed(seq, f, 0.0) for f in (0, 1, 2))
        t = [_ns(seq.times[f]) for f in range(4)]
        for policy in ('skip', 'constant_velocity'):
            cfg = NodeConfig(on_failure=policy, max_consecutive_failures=2)
            odom = _scan_to_scan(local_registrar, cfg)
            odom.process(scan0, t[0], 'velodyne')
            ok = odom.process(scan1, t[1], 'velodyne')
            assert ok.status is Status.OK, ok.reason
            failed = odom.process(noise, t[2], 'velodyne')
            if policy == 'skip':
                assert failed.status is Status.FAILED
                assert not failed.publishable
                assert np.allclose(failed.pose, ok.pose)
            else:
                assert failed.status is Status.HELD and failed.publishable
                dt = (t[2] - t[1]) * 1e-9
                assert np.allclose(failed.pose, ok.pose @ se3_exp(ok.twist * dt))
                assert np.allclose(failed.covariance, ok.covariance * cfg.failure_covariance_scale)
            assert 'registration' in failed.reason
            assert failed.consecutive_failures == 1 and not failed.reference_replaced
            assert np.allclose(odom.pose, ok.pose)  # the failed scan was not integrated
            if policy == 'skip':  # the next good scan registers onto the kept reference
                good = odom.process(scan2, t[3], 'velodyne')
                assert good.status is Status.OK, good.reason
                assert good.prev_stamp_ns == t[1]
            # two failures in a row replace the reference (with a warning reason)
            # max_consecutive_failures failures in a row replace the reference (with a reason)
            for k in range(cfg.max_consecutive_failures - odom.consecutive_failures):
                last = odom.process(noise, t[3] + (k + 1) * 10**8, 'velodyne')
            assert last.reference_replaced and 'reference replaced' in last.reason
            assert odom.consecutive_failures == 0
            odom.reset()
            assert not odom.has_reference and np.allclose(odom.pose, np.eye(4))
            first = odom.process(scan0, t[0], 'velodyne')  # old stamps are fine after a reset
            assert first.status is Status.FIRST and np.allclose(first.pose, np.eye(4))

    def test_after_a_gap_the_guess_is_retried_without_extrapolation(self, seq, local_registrar):
        # 0, 1, 2 at 10 Hz, then scan 3 after 3 s of silence (the vehicle had stopped): the
        # constant-velocity guess (~21 m ahead) fails; the retry from identity does not.
        ref = _reference(seq)
        odom = _scan_to_scan(local_registrar, NodeConfig())
        for f in (0, 1, 2):
            assert odom.process(_yawed(seq, f, 0.0), _ns(f * 0.1), 'velodyne').publishable
        update = odom.process(_yawed(seq, 3, 0.0), _ns(3.2), 'velodyne')
        assert update.status is Status.OK, update.reason
        gt = ref[(0, 1)] @ ref[(1, 2)] @ ref[(2, 3)]
        re, te = transform_errors(update.pose, gt)
        assert re < 1.0 and te < 0.2

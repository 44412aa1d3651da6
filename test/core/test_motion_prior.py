"""The motion prior: how far the prediction may be off, for the global path's alias search.

On real KITTI scans through the odometry's global path (a real registrar, recording only what
it was asked): while moving steadily the registrar is told the prior's radius; after a gap (the
extrapolated motion is the least reliable part) and at a start it is told none, so the answer
gets the full alias check.
"""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.config import NodeConfig, RelatoConfig, TrackingConfig
from relato_core.geometry import rot_z, transform_errors
from relato_core.odometry import Path, Status, TrackingOdometry
from relato_core.odometry.prior import MotionPrior, get_prior
from relato_core.registrar import Registrar
from relato_core.stages.verify import get_alias_settings
from relato_lab.data.kitti import KittiSequence


def test_the_radius_is_three_rms_errors_never_below_the_floors() -> None:
    prior = MotionPrior(5.0, 1.0)
    assert prior.radius() == (5.0, 1.0)
    moved = np.eye(4)
    moved[:3, 3] = [0.1, 0.0, 0.0]
    prior.update({'body': np.eye(4)}, moved)  # 0.1 m, 0 deg: below both floors
    assert prior.radius() == (5.0, 1.0)
    turned = rot_z(np.radians(10.0))
    turned[:3, 3] = [0.5, 0.0, 0.0]
    prior.update({'body': np.eye(4)}, turned)  # a hand-held swing: 10 deg, 0.5 m
    deg, metres = prior.radius()
    assert deg == pytest.approx(3.0 * np.sqrt((0.0 + 100.0) / 2.0), rel=1e-6)
    assert metres == pytest.approx(max(1.0, 3.0 * np.sqrt((0.01 + 0.25) / 2.0)), rel=1e-6)
    prior.reset()
    assert prior.count == 0 and prior.radius() == (5.0, 1.0)


def test_the_floors_are_the_verify_sections() -> None:
    cfg = RelatoConfig().replace('verify', ambiguity_guess_deg=7.0, ambiguity_guess_radius=0.5)
    assert get_prior(cfg.verify).radius() == (7.0, 0.5)


class _Recording(Registrar):
    """The real registrar; remembers the guess radius of each call."""

    def __init__(self, config: RelatoConfig) -> None:
        super().__init__(config)
        self.radii: list[tuple[float, float] | None] = []

    def register(self, source, target, initial_guess=None, guess_radius=None):  # noqa: D102
        self.radii.append(None if initial_guess is None else guess_radius)
        return super().register(source, target, initial_guess, guess_radius)


def test_the_global_path_is_told_the_prior_and_none_after_a_gap(kitti00_seq) -> None:
    seq = KittiSequence(kitti00_seq)
    cfg = RelatoConfig().replace('pipeline', threads=1)
    registrar = _Recording(cfg)
    odo = TrackingOdometry(registrar, NodeConfig(), config=TrackingConfig(enabled=False),
                           prior=get_prior(cfg.verify))  # fmt: skip
    frames = [0, 1, 2, 3, 6]  # 10 Hz, then a gap of 0.3 s
    updates = [odo.process(seq.scan(f), f * 100_000_000, 'velodyne') for f in frames]
    assert all(u.status is Status.OK for u in updates[1:]), [u.reason for u in updates]
    radii = registrar.radii
    # no motion yet: no guess; then the floors (no error measured yet); then the measured
    # errors (a car at 10 Hz: below the floors); after the gap: none
    assert radii[0] is None
    assert radii[1] == (5.0, 1.0) and radii[2] == (5.0, 1.0)
    assert odo.prior.count == 2
    assert radii[3] == (0.0, 0.0)  # (a retry without the guess may follow)


def _spin_increments(turn_deg: float, step: float, n: int) -> list[np.ndarray]:
    """Increments of a sensor that travels straight along odom x by ``step`` m a scan while it
    turns by ``turn_deg`` a scan about its own vertical."""
    poses = []
    for k in range(n + 1):
        T = rot_z(np.radians(k * turn_deg))
        T[0, 3] = k * step
        poses.append(T)
    return [np.linalg.inv(a) @ b for a, b in zip(poses, poses[1:], strict=False)], poses


def test_a_steady_spin_is_predicted_by_the_velocity_held_in_odom() -> None:
    from relato_core.geometry.se3 import se3_log
    from relato_core.odometry.prior import hypotheses

    increments, poses = _spin_increments(90.0, 1.5, 3)
    twist = se3_log(increments[0]) / 0.5  # the last increment over 0.5 s
    velocity = (poses[1][:3, 3] - poses[0][:3, 3]) / 0.5
    predicted = hypotheses(twist, velocity, poses[1][:3, :3], 0.5)
    re, te = transform_errors(predicted['odom'], increments[1])
    assert re < 1e-6 and te < 1e-6
    re, te = transform_errors(predicted['body'], increments[1])
    assert te > 1.5  # the body twist turns the translation with the spin
    assert np.allclose(predicted['still'], np.eye(4))


def test_the_models_are_ordered_by_their_errors_and_a_steady_one_is_said_so() -> None:
    from relato_core.geometry.se3 import se3_log
    from relato_core.odometry.prior import MODELS, hypotheses

    prior = MotionPrior(5.0, 1.0)
    assert prior.order() == list(MODELS) and not prior.steady(5.0, 1.5)
    increments, poses = _spin_increments(90.0, 1.5, 5)
    for k in range(1, 5):
        twist = se3_log(increments[k - 1]) / 0.5
        velocity = (poses[k][:3, 3] - poses[k - 1][:3, 3]) / 0.5
        prior.update(hypotheses(twist, velocity, poses[k][:3, :3], 0.5), increments[k])
        assert prior.order()[0] == 'odom'
        assert prior.steady(5.0, 1.5) == (k >= 3), k  # three scans measured first
    assert prior.radius() == (5.0, 1.0)  # exact: the floors


def test_a_steady_spin_is_tracked_once_its_motion_has_been_predicted(kitti00_seq) -> None:
    """10 Hz with +90 deg per scan about the sensor: beyond a constant body twist's reach, and
    the global path answers the first scans; once the velocity held in odom has predicted three
    of them within the tracker's reach, the rest are tracked, as accurately."""
    from relato_lab.data.kitti import read_reference_pairs

    seq = KittiSequence(kitti00_seq)
    refs = {(i, j): T for i, j, T, _, _ in read_reference_pairs(seq.reference_pairs_path())}
    cfg = RelatoConfig().replace('pipeline', threads=1)
    odo = TrackingOdometry(Registrar(cfg), NodeConfig(), prior=get_prior(cfg.verify))
    yaw = np.pi / 2
    paths = []
    for f in range(11):
        pts = seq.scan(f)[:, :3] @ rot_z(f * yaw)[:3, :3].T
        u = odo.process(pts, f * 100_000_000, 'velodyne')
        if f == 0:
            continue
        assert u.status is Status.OK, (f, u.reason)
        gt = rot_z((f - 1) * yaw) @ refs[(f - 1, f)] @ np.linalg.inv(rot_z(f * yaw))
        re, te = transform_errors(u.increment, gt)
        assert re < 0.5 and te < 0.1, (f, re, te, u.path)
        paths.append(u.path)
    assert all(p is not Path.TRACKING for p in paths[:3]), paths
    assert all(p is Path.TRACKING for p in paths[5:]), paths


def test_a_start_in_the_buildings_corridor_is_not_trusted_by_tracking() -> None:
    """The benchmark's hand-held walk (building-os0-32@5, 2 Hz): the first scans are refused
    (aliased), so at its 6th scan there is still no motion model, and the tracker, free to
    correct no motion by metres (start_correction), lands 3.8 m along the corridor from the
    truth: a confident-wrong pose without the alias check, refused with it."""
    from relato_lab.data.sensors import sensor_model
    from relato_lab.data.synth import SceneSimulator

    sim = SceneSimulator(0, None, 300, 10.0, 8.0, 0.0, sensor_model('os0-32', threads=1),
                         rolling=True, scene='building')  # fmt: skip
    frames = [0, 5, 10, 15, 20, 25]
    scans = [sim.scan_with_times(k) for k in frames]
    truth = np.linalg.inv(sim.poses[0]) @ sim.poses[25]  # the reference: scan 0, the only one
    cfg = RelatoConfig().replace('pipeline', threads=1)
    answers = {}
    for aliases in (get_alias_settings(cfg), None):
        odo = TrackingOdometry(Registrar(cfg), NodeConfig(), prior=get_prior(cfg.verify),
                               aliases=aliases)  # fmt: skip
        for k, (points, times) in zip(frames, scans, strict=True):
            u = odo.process(points, k * 100_000_000, 'os0', times)
        answers[aliases is None] = u
    checked, unchecked = answers[False], answers[True]
    assert unchecked.path is Path.TRACKING, 'no wrong track to catch: the test tests nothing'
    _, te = transform_errors(unchecked.increment, truth)
    assert te > 2.0, te
    assert checked.track is not None and 'aliased' in checked.track.reasons
    assert checked.path is not Path.TRACKING
    if checked.status is Status.OK:
        re, te = transform_errors(checked.increment, truth)
        assert re < 5.0 and te < 0.6, (re, te, checked.reason)

"""Tracking-first odometry on real KITTI scans: paths, accuracy, cross-check, re-localisation."""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.config import NodeConfig, RelatoConfig, TrackingConfig
from relato_core.geometry import rot_z, transform_errors
from relato_core.model.inference import NetworkEstimator
from relato_core.odometry import Path, Status, TrackingOdometry
from relato_core.registrar import Registrar
from relato_lab.data.kitti import KittiSequence

_WAIT_S = 120.0  # generous: the cross-check runs on a loaded 2-core host


@pytest.fixture(scope='module')
def seq(kitti00_seq) -> KittiSequence:
    return KittiSequence(kitti00_seq)


@pytest.fixture(scope='module')
def refs(seq) -> dict[tuple[int, int], np.ndarray]:
    return {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}


@pytest.fixture(scope='module')
def registrars() -> tuple[Registrar, Registrar]:
    cfg = RelatoConfig()
    est = NetworkEstimator(cfg)
    return Registrar(cfg, network=est), Registrar(cfg, network=est)


def _odometry(registrars, **tracking) -> TrackingOdometry:
    main, check = registrars
    return TrackingOdometry(main, NodeConfig(), config=TrackingConfig(**tracking),
                            crosscheck_registrar=check)  # fmt: skip


def _stamp(frame: int) -> int:
    return frame * 100_000_000  # 10 Hz


def test_every_scan_is_tracked_at_ten_hz(seq, refs, registrars) -> None:
    odo = _odometry(registrars)
    try:
        updates = [odo.process(seq.scan(f), _stamp(f), 'velodyne') for f in range(11)]
        assert updates[0].status is Status.FIRST and updates[0].path is Path.FIRST
        for k, u in enumerate(updates[1:], 1):
            assert u.status is Status.OK and u.path is Path.TRACKING, (k, u.reason)
            re, te = transform_errors(u.increment, refs[(k - 1, k)])
            assert re < 0.3 and te < 0.05, (k, re, te)
        assert odo.counts['tracking'] == 10 and odo.counts['global'] == 0
        # the first tracked scan (no motion model yet) is cross-checked, then every 10th
        assert updates[1].crosscheck
        assert odo.checker.wait_idle(_WAIT_S)
        odo.process(seq.scan(15), _stamp(15), 'velodyne')  # collects the checks' outcomes
        assert odo.checker.counts['disagreed'] == 0
        assert odo.checker.counts['agreed'] >= 1
    finally:
        odo.close()


def test_large_turns_take_the_global_path(seq, refs, registrars) -> None:
    """2 Hz with +90 deg per scan: beyond tracking's reach, the global path answers each."""
    odo = _odometry(registrars)
    frames, yaw = [0, 5, 10, 15], np.pi / 2
    try:
        for k, f in enumerate(frames):
            pts = seq.scan(f)[:, :3] @ rot_z(k * yaw)[:3, :3].T
            u = odo.process(pts, f * 100_000_000, 'velodyne')
            if k == 0:
                continue
            assert u.status is Status.OK and u.path in (Path.GLOBAL, Path.FALLBACK), u.reason
            gt = rot_z((k - 1) * yaw) @ refs[(frames[k - 1], f)] @ np.linalg.inv(rot_z(k * yaw))
            re, te = transform_errors(u.increment, gt)
            assert re < 1.0 and te < 0.2, (f, re, te)
            # a global answer: the next pair's target (this scan) is primed while it is awaited
            assert odo.idle() and not odo.idle()
        assert odo.counts['global'] + odo.counts['fallback'] == 3
    finally:
        odo.close()


def test_confidently_wrong_tracking_is_caught_by_the_cross_check(seq, refs, registrars) -> None:
    """By construction: the map (and its verification scan) is moved 0.8 m sideways, so the next
    scan tracks onto it with a good score but a wrong increment; the cross-check's global
    answer disagrees, the trajectory is corrected and the next scan is re-localised."""
    odo = _odometry(registrars, crosscheck_every=1)
    try:
        for f in range(4):
            odo.process(seq.scan(f), _stamp(f), 'velodyne')
        assert odo.checker.wait_idle(_WAIT_S)
        odo.process(seq.scan(4), _stamp(4), 'velodyne')  # collect, then start clean
        assert odo.checker.wait_idle(_WAIT_S)
        ref = odo._reference
        shift = np.eye(4)
        shift[:3, 3] = [0.0, 0.8, 0.0]
        odo.tracker.re_anchor([(ref.scan, shift @ ref.pose)])  # the corrupted map
        wrong = odo.process(seq.scan(5), _stamp(5), 'velodyne')
        assert wrong.status is Status.OK and wrong.path is Path.TRACKING, wrong.reason
        assert wrong.crosscheck
        _, te = transform_errors(wrong.increment, refs[(4, 5)])
        assert te > 0.5  # confidently wrong, as constructed
        assert odo.checker.wait_idle(_WAIT_S)
        fixed = odo.process(seq.scan(6), _stamp(6), 'velodyne')
        assert odo.checker.counts['disagreed'] == 1
        assert fixed.relocalised and fixed.path in (Path.GLOBAL, Path.FALLBACK), fixed.reason
        assert 'cross-check disagreed' in fixed.global_reason
        assert odo.counts['relocalised'] == 1
        # the corrected trajectory: scan 6 relative to scan 4 is right again
        T46 = refs[(4, 5)] @ refs[(5, 6)]
        pose4 = odo._history[-3].pose
        re, te = transform_errors(np.linalg.inv(pose4) @ fixed.pose, T46)
        assert re < 0.5 and te < 0.1, (re, te)
        after = odo.process(seq.scan(7), _stamp(7), 'velodyne')
        assert after.path is Path.TRACKING  # back on the map
    finally:
        odo.close()


def test_tracking_disabled_is_scan_to_scan_global(seq, refs, registrars) -> None:
    odo = _odometry(registrars, enabled=False)
    try:
        odo.process(seq.scan(0), _stamp(0), 'velodyne')
        u = odo.process(seq.scan(1), _stamp(1), 'velodyne')
        assert u.path in (Path.GLOBAL, Path.FALLBACK) and u.global_reason == 'tracking disabled'
    finally:
        odo.close()


def test_bad_input_and_reset(seq, registrars) -> None:
    odo = _odometry(registrars)
    try:
        assert odo.process(np.zeros((0, 3)), 0, 'velodyne').status is Status.SKIPPED
        assert odo.process(seq.scan(0), _stamp(0), 'velodyne').status is Status.FIRST
        assert odo.process(seq.scan(1), _stamp(0), 'velodyne').status is Status.SKIPPED
        assert odo.process(seq.scan(1), _stamp(1), 'other').status is Status.SKIPPED
        odo.reset()
        assert odo.process(seq.scan(1), _stamp(1), 'velodyne').status is Status.FIRST
        assert odo.tracker.insertions == 1
    finally:
        odo.close()


def test_simulated_drive_every_scan_gets_odometry(registrars) -> None:
    """A simulated 10 Hz drive with turns: every scan is posed, by tracking after the start."""
    from relato_lab.data.synth import SceneSimulator

    sim = SceneSimulator(seed=4, trajectory='drive', frames=30, hz=10.0, speed=10.0)
    odo = _odometry(registrars)
    try:
        updates = [odo.process(sim.scan(k), _stamp(k), 'velodyne') for k in range(len(sim))]
        assert all(u.status in (Status.FIRST, Status.OK) for u in updates)
        paths = [u.path for u in updates]
        assert paths[0] is Path.FIRST and paths.count(Path.TRACKING) >= len(sim) - 3
        assert sum(odo.counts[k] for k in ('tracking', 'global', 'fallback')) == len(sim) - 1
        errors = [transform_errors(u.increment, sim.relative(k - 1, k))
                  for k, u in enumerate(updates) if k]  # fmt: skip
        assert max(e[0] for e in errors) < 0.5 and max(e[1] for e in errors) < 0.1
    finally:
        odo.close()


def test_idle_work_stops_between_its_steps_once_a_scan_has_arrived(seq, refs, registrars) -> None:
    """A 10 Hz scan that arrives while the first scan is primed waits for one step at most: the
    preparation done, the encoding and covariances left to the pair, which still answers."""
    odo = _odometry(registrars)
    main = registrars[0]
    main.clear_cache()
    main.network().clear_cache()
    asked = []

    def pending() -> bool:
        asked.append(True)
        return True

    try:
        odo.process(seq.scan(0), _stamp(0), 'velodyne')
        ref = odo._reference.points
        assert not odo.idle(pending)  # stopped after its first step
        assert len(asked) == 1 and main.prepare.cached(ref)
        assert not main.network().encoded(main.prepare(ref).prepared)
        assert main.prepare(ref)._gicp is None
        u = odo.process(seq.scan(1), _stamp(1), 'velodyne')
        assert u.status is Status.OK
        re, te = transform_errors(u.increment, refs[(0, 1)])
        assert re < 0.3 and te < 0.05
    finally:
        odo.close()


def test_the_first_scan_is_prepared_for_the_global_path_while_the_second_is_awaited(
    seq, refs, registrars
) -> None:
    """``idle()`` after a first scan: the registrar prepares and encodes it (the first pair's
    target) and builds its covariances, once; the pair then finds it ready and still answers
    right; a tracked or rejected scan primes nothing."""
    odo = _odometry(registrars)
    main = registrars[0]
    main.clear_cache()
    main.network().clear_cache()
    try:
        assert not odo.idle()  # nothing yet
        odo.process(seq.scan(0), _stamp(0), 'velodyne')
        ref = odo._reference.points  # what the first pair registers onto
        assert not main.prepare.cached(ref)
        assert odo.idle() and not odo.idle()  # the work once
        assert main.prepare.cached(ref) and main.network().encoded(main.prepare(ref).prepared)
        assert main.prepare(ref)._gicp is not None  # the refiner's side of a target too
        u = odo.process(seq.scan(1), _stamp(1), 'velodyne')
        assert u.status is Status.OK and u.path is Path.TRACKING
        re, te = transform_errors(u.increment, refs[(0, 1)])
        assert re < 0.3 and te < 0.05
        assert not odo.idle()  # a tracked scan: the next pair will likely track too
        odo.process(seq.scan(1), _stamp(1), 'velodyne')  # a duplicate stamp: rejected
        assert not odo.idle()
        odo.reset()
        assert not odo.idle()  # a reset forgets it (the next first scan primes anew)
    finally:
        odo.close()

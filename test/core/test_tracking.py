"""Scan-to-local-map tracking on real KITTI scans: accuracy, verification, the map's state."""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.config import RelatoConfig, TrackingConfig
from relato_core.errors import ConfigError, DataError
from relato_core.geometry import rot_z, transform_errors
from relato_core.odometry import AdaptiveThreshold, LocalMapTracker, get_tracking
from relato_lab.data.kitti import KittiSequence, read_reference_pairs


@pytest.fixture(scope='module')
def seq00(kitti00_seq):
    seq = KittiSequence(kitti00_seq)
    pairs = {(i, j): T for i, j, T, _, _ in read_reference_pairs(seq.reference_pairs_path())}
    return seq, pairs


def _track(seq, pairs, frames, start_delta=None):
    """Tracks ``frames`` with constant velocity; returns per-scan results and increments."""
    tracker = get_tracking(RelatoConfig())
    pose, delta = np.eye(4), np.eye(4) if start_delta is None else start_delta
    results, increments = [], []
    for k, f in enumerate(frames):
        scan = tracker.prepare(seq.scan(f))
        if k == 0:
            tracker.integrate(scan, pose)
            continue
        prediction = pose @ delta
        res = tracker.track(scan, prediction)
        results.append(res)
        assert res.success, res.message
        tracker.integrate(scan, res.transform, prediction)
        delta = np.linalg.inv(pose) @ res.transform
        increments.append(delta)
        pose = res.transform
    return tracker, results, increments


def test_tracks_ten_hz_within_centimetres(seq00) -> None:
    seq, pairs = seq00
    tracker, results, increments = _track(seq, pairs, list(range(11)))
    for k, inc in enumerate(increments):
        re, te = transform_errors(inc, pairs[(k, k + 1)])
        assert re < 0.3 and te < 0.05, (k, re, te)
    assert all(r.fitness > 0.6 and r.degeneracy > 0.01 for r in results)
    assert tracker.map_size > 0 and tracker.insertions == 11
    # the adaptive threshold has learnt the model error: far below its 2 m start
    assert tracker.threshold.sigma < 1.0


def test_two_hz_tracks_once_the_motion_is_known(seq00) -> None:
    seq, pairs = seq00
    # the first increment comes from elsewhere (the global path); then constant velocity
    _, _, increments = _track(seq, pairs, [0, 5, 10, 15], start_delta=pairs[(0, 5)])
    for (i, j), inc in zip([(0, 5), (5, 10), (10, 15)], increments, strict=True):
        re, te = transform_errors(inc, pairs[(i, j)])
        assert re < 0.5 and te < 0.1, (i, j, re, te)


def test_a_wrong_prediction_is_not_trusted(seq00) -> None:
    """Tracking from 90 degrees off lands somewhere, and verification says it is not right."""
    seq, pairs = seq00
    tracker = get_tracking(RelatoConfig())
    tracker.integrate(tracker.prepare(seq.scan(0)), np.eye(4))
    scan = tracker.prepare(seq.scan(1))
    res = tracker.track(scan, pairs[(0, 1)] @ rot_z(np.pi / 2))
    assert not res.success
    assert set(res.reasons) & {'low_fitness', 'large_correction', 'high_rmse'}
    good = tracker.track(scan, pairs[(0, 1)])
    assert good.success and good.margin > 0.0


def test_a_corrupted_map_is_not_trusted(seq00) -> None:
    """A map built at a wrong pose (a confidently wrong past) makes tracking fail its checks."""
    seq, pairs = seq00
    tracker = get_tracking(RelatoConfig())
    first = tracker.prepare(seq.scan(0))
    wrong = rot_z(np.radians(40.0))
    wrong[:3, 3] = [3.0, -2.0, 0.0]
    tracker.re_anchor([(first, wrong)])
    res = tracker.track(tracker.prepare(seq.scan(1)), pairs[(0, 1)])
    assert not res.success


def test_empty_map_and_bad_scans() -> None:
    tracker = get_tracking(RelatoConfig())
    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, (5000, 3))
    scan = tracker.prepare(pts)
    res = tracker.track(scan, np.eye(4))
    assert not res.success and res.reasons == ['empty_map']
    with pytest.raises(DataError, match='too few points'):
        tracker.prepare(np.zeros((3, 3)))
    with pytest.raises(DataError, match='too few points'):
        tracker.prepare(np.full((100, 3), np.nan))
    shared = {'neighbours': 10, 'inlier_distance': 0.3, 'max_degeneracy': 1e-2, 'threads': 1}
    with pytest.raises(ConfigError, match='max_range'):
        LocalMapTracker(TrackingConfig(max_range=5.0), min_range=10.0, **shared)
    with pytest.raises(ConfigError, match='voxel_size'):  # the section's own checks
        LocalMapTracker(TrackingConfig(voxel_size=0.0), min_range=2.0, **shared)


def test_adaptive_threshold_as_kiss_icp() -> None:
    th = AdaptiveThreshold(initial=2.0, min_motion=0.1, max_range=100.0)
    assert th.sigma == 2.0
    small = np.eye(4)
    small[0, 3] = 0.05  # below min_motion: not counted
    th.update(small)
    assert th.sigma == 2.0
    for dx in (0.3, 0.4):
        T = np.eye(4)
        T[0, 3] = dx
        th.update(T)
    assert th.sigma == pytest.approx(np.sqrt((0.3**2 + 0.4**2) / 2))
    turn = rot_z(np.radians(1.0))  # 1 degree at 100 m: 2 * 100 * sin(0.5 deg) = 1.745 m
    th.reset()
    th.update(turn)
    assert th.sigma == pytest.approx(200.0 * np.sin(np.radians(0.5)))


def test_the_tracker_takes_its_section_and_the_pair_pipelines_values() -> None:
    cfg = RelatoConfig().replace('refine', neighbours=12).replace('tracking', voxel_size=0.8)
    tracker = get_tracking(cfg)
    assert tracker.config == cfg.tracking and tracker.config.voxel_size == 0.8
    assert tracker.neighbours == 12 and tracker.min_range == cfg.preprocess.min_range
    assert tracker.inlier_distance == cfg.verify.inlier_distance
    assert tracker.max_degeneracy == cfg.verify.max_degeneracy
    assert tracker.threads == cfg.pipeline.threads


def _ring_scan(beams: int, fov_deg: float, rng: np.random.Generator) -> np.ndarray:
    """A spinning sensor in a room of 30 x 30 x 8 m: each beam's returns all round."""
    az = np.linspace(0.0, 2 * np.pi, 1800, endpoint=False)
    el = np.radians(np.linspace(-fov_deg / 2, fov_deg / 2, beams))
    a, e = np.meshgrid(az, el)
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    # distance to the walls (|x|, |y| = 15 m), floor (z = -1.7 m) or ceiling (z = 6.3 m)
    with np.errstate(divide='ignore'):
        walls = np.minimum(15 / np.abs(d[:, 0]), 15 / np.abs(d[:, 1]))
        t = np.minimum(walls, np.where(d[:, 2] < 0, -1.7 / d[:, 2], 6.3 / d[:, 2]))
    return d * (t + rng.normal(0.0, 0.02, len(t)))[:, None]


def test_wide_rings_get_more_covariance_neighbours_until_a_reset() -> None:
    cfg = RelatoConfig()
    rng = np.random.default_rng(3)
    tracker = get_tracking(cfg)
    assert tracker.ring_spacing is None and tracker.neighbours == cfg.refine.neighbours
    tracker.prepare(_ring_scan(16, 30.0, rng)[::300])  # too few points to tell: undecided
    assert tracker.ring_spacing is None and tracker.neighbours == cfg.refine.neighbours
    tracker.prepare(_ring_scan(16, 30.0, rng))  # a VLP-16: 2 deg between rings
    assert tracker.ring_spacing == pytest.approx(2.0, abs=0.15) and tracker.wide_rings
    assert tracker.neighbours == cfg.tracking.wide_ring_neighbours
    tracker.prepare(_ring_scan(64, 26.9, rng))  # the sensor is decided once per reset
    assert tracker.neighbours == cfg.tracking.wide_ring_neighbours
    tracker.reset()
    tracker.prepare(_ring_scan(64, 26.9, rng))  # an HDL-64E: 0.43 deg
    assert tracker.ring_spacing < 1.0 and tracker.neighbours == cfg.refine.neighbours
    assert not tracker.wide_rings
    off = get_tracking(cfg.replace('tracking', wide_ring_neighbours=0))
    off.prepare(_ring_scan(16, 30.0, rng))
    assert off.neighbours == cfg.refine.neighbours


def test_a_prediction_out_of_reach_is_refused_before_refining() -> None:
    """The tracker says what it reaches: no map yet, or a predicted motion beyond the section's
    ``max_predicted_*``; given the prediction, ``track`` refuses such a start unrefined."""
    cfg = RelatoConfig().replace(
        'tracking', max_predicted_translation=2.0, max_predicted_rotation_deg=10.0
    )
    tracker = get_tracking(cfg)
    scan = tracker.prepare(np.random.default_rng(1).uniform(-30, 30, (5000, 3)))
    assert tracker.reach(np.eye(4)) == 'no local map'
    refused = tracker.track(scan, np.eye(4), None, np.eye(4))
    assert refused.reasons == ['out_of_reach'] and refused.message == 'no local map'
    tracker.integrate(scan, np.eye(4))
    assert tracker.reach(np.eye(4)) == ''
    far = np.eye(4)
    far[:3, 3] = [2.5, 0.0, 0.0]
    for predicted in (far, rot_z(np.radians(12.0))):
        why = tracker.reach(predicted)
        assert 'beyond local refinement' in why and '(2.0 m / 10.0 deg)' in why
        res = tracker.track(scan, predicted, None, predicted)
        assert res.reasons == ['out_of_reach'] and res.message == why and not res.success
        np.testing.assert_array_equal(res.transform, predicted)  # not refined
        assert not res.timings
    near = np.eye(4)
    near[:3, 3] = [1.5, 0.0, 0.0]
    assert tracker.reach(near) == ''
    assert 'out_of_reach' not in tracker.track(scan, near, None, near).reasons


def test_a_refinement_out_of_iterations_is_converged_only_where_it_settled(seq00) -> None:
    """The voxel map's correspondences can flip between two sets at the minimum: the pose then
    cycles by millimetres and small_gicp never reports convergence. A few more iterations from
    where it stopped tell a settled pose from one still on its way."""
    seq, pairs = seq00
    tracker = get_tracking(RelatoConfig())
    tracker.integrate(tracker.prepare(seq.scan(0)), np.eye(4))
    scan = tracker.prepare(seq.scan(1))
    res = tracker.track(scan, pairs[(0, 1)])
    assert res.success, res.message
    distance = 3.0 * tracker.threshold.sigma
    assert tracker._settled(scan, res.transform, distance)
    away = res.transform.copy()
    away[:3, 3] += [0.5, 0.3, 0.0]  # metres from the minimum: three iterations still move it
    assert not tracker._settled(scan, away, distance)

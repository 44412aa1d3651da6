"""The mean signed per-scan error (along / across travel) and the path length ratio."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from relato_core.errors import DataError
from relato_lab import odometry_benchmark as bench
from relato_lab.data.kitti import KittiSequence
from relato_lab.data.kitti2bag import rot_z_deg
from relato_lab.scoring import Trajectory, bias, format_table, score_trajectory, signed_step_error

_NS = 10**9


def _increments(n: int, step: float, yaw_deg: float, pitch_deg: float = 0.0) -> list[np.ndarray]:
    """Planar-ish increments ``T_prev_cur``: ``step`` m forward, a turn, an optional slope."""
    out = []
    for k in range(n - 1):
        inc = rot_z_deg(yaw_deg * math.sin(0.3 * k))
        c, s = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
        inc = inc @ np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])
        inc[:3, 3] = [step, 0.02 * math.cos(0.2 * k), 0.0]
        out.append(inc)
    return out


def _chain(incs: list[np.ndarray]) -> Trajectory:
    poses = [np.eye(4)]
    for inc in incs:
        poses.append(poses[-1] @ inc)
    stamps = 1_300_000_000 * _NS + np.arange(len(poses)) * (_NS // 10)
    return Trajectory.from_poses(stamps, np.stack(poses), 'world', 'velodyne')


@pytest.mark.parametrize('pitch_deg', [0.0, 3.0])
def test_one_percent_short_is_minus_one_percent_along_and_nothing_across(
    pitch_deg: float,
) -> None:
    incs = _increments(60, 1.2, 2.0, pitch_deg)
    short = []
    for inc in incs:
        s = inc.copy()
        s[:3, 3] *= 0.99
        short.append(s)
    gt, est = _chain(incs), _chain(short)
    score = score_trajectory('short', est, gt)
    steps = np.array([np.linalg.norm(inc[:3, 3]) for inc in incs])
    assert score.along_mean_mm == pytest.approx(-10.0 * steps.mean(), rel=1e-6)
    assert score.across_mean_mm == pytest.approx(0.0, abs=1e-6)
    assert score.path_ratio == pytest.approx(0.99, rel=1e-9)
    # the perfect estimate has no bias
    same = score_trajectory('same', gt, gt)
    assert (same.along_mean_mm, same.across_mean_mm) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert same.path_ratio == pytest.approx(1.0, rel=1e-12)


def _shifted_left(incs: list[np.ndarray], offsets_m: Any) -> list[np.ndarray]:
    """Each increment moved ``offsets_m[k]`` m to the left of its true travel, in the true
    increment's frame."""
    out = []
    for inc, offset in zip(incs, offsets_m, strict=True):
        travel = inc[:3, :3].T @ inc[:3, 3]
        left = np.array([-travel[1], travel[0], 0.0]) / np.linalg.norm(travel[:2])
        d = inc.copy()
        d[:3, 3] = inc[:3, 3] + inc[:3, :3] @ (offset * left)
        out.append(d)
    return out


def test_a_drift_to_the_left_is_positive_across() -> None:
    incs = _increments(40, 0.8, 3.0)
    drifted = _shifted_left(incs, [0.002] * len(incs))  # 2 mm to the left every scan
    score = score_trajectory('left', _chain(drifted), _chain(incs))
    assert score.across_mean_mm == pytest.approx(2.0, rel=1e-6)
    assert score.along_mean_mm == pytest.approx(0.0, abs=1e-6)
    # a lateral drift lengthens the path by second order only
    assert score.path_ratio == pytest.approx(1.0, abs=1e-5)
    assert 'mean signed error along / across (mm, ± standard error)' in format_table([score])
    assert '0.00 ± 0.00 / 2.00 ± 0.00' in format_table([score])  # a constant error: no spread


def test_the_standard_error_says_when_a_mean_is_noise() -> None:
    """Zero-mean noise of 5 mm across on 300 scans: its mean is a fraction of a mm, and the
    standard error (std / sqrt(n), ~0.29 mm) says that fraction is within noise."""
    rng = np.random.default_rng(3)
    incs = _increments(300, 0.8, 3.0)
    noisy = _shifted_left(incs, rng.normal(0.0, 0.005, len(incs)))
    score = score_trajectory('noise', _chain(noisy), _chain(incs))
    assert score.across_se_mm == pytest.approx(5.0 / np.sqrt(300), rel=0.15)
    assert abs(score.across_mean_mm) < 2.5 * score.across_se_mm
    assert score.along_se_mm < 0.05  # no noise along


def test_signed_step_error_frames_and_no_direction() -> None:
    # the true increment turns 90 deg left while going 1 m along x of the reference
    T_gt = rot_z_deg(90.0)
    T_gt[:3, 3] = [1.0, 0.0, 0.0]
    T_est = T_gt.copy()
    T_est[:3, 3] = [1.003, 0.001, 0.0]  # 3 mm further, 1 mm left of the travel
    along, across, est_step, gt_step = signed_step_error(T_est, T_gt)
    assert along == pytest.approx(0.003, abs=1e-12)
    assert across == pytest.approx(0.001, abs=1e-12)
    assert gt_step == pytest.approx(1.0) and est_step == pytest.approx(math.hypot(1.003, 0.001))
    # standing still (or a purely vertical step): no direction of travel
    still = np.eye(4)
    assert all(math.isnan(v) for v in signed_step_error(still, still)[:2])
    up = np.eye(4)
    up[2, 3] = 1.0
    assert all(math.isnan(v) for v in signed_step_error(up, up)[:2])


def test_failed_and_missing_pairs_are_left_out() -> None:
    incs = _increments(20, 1.0, 0.0)
    gt = _chain(incs)
    est_poses = gt.poses.copy()
    est_poses[10:] = est_poses[10:] @ np.array(  # one 1 m jump forward: a failed pair
        [[1, 0, 0, 1.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]
    )
    keep = [k for k in range(20) if k != 15]  # and one missing scan
    est = Trajectory(gt.stamps_ns[keep], est_poses[keep])
    score = score_trajectory('jump', est, gt)
    assert score.num_success == 17  # 19 pairs less the jump and the missing scan
    assert score.along_mean_mm == pytest.approx(0.0, abs=1e-6)
    assert score.path_ratio == pytest.approx(1.0, rel=1e-9)
    assert all(math.isnan(v) for v in bias([]))


def test_long_drive_cases_are_named_like_the_others() -> None:
    cases = bench.parse_cases('sim00-hdl64@1,sim00-vlp16@5,sim00-hdl64-norolling@1,raw@2')
    assert [c.name for c in cases] == [
        'sim00-hdl64@1', 'sim00-vlp16@5', 'sim00-hdl64-norolling@1', 'raw@2',
    ]  # fmt: skip
    assert bench._sim_sensor('sim00-os1-128') == ('os1-128', True)
    assert bench._sim_sensor('sim00-vlp16-norolling') == ('vlp16', False)
    assert bench._sim_sensor('sim00-vlp17') is None and bench._sim_sensor('kitti00') is None
    with pytest.raises(DataError, match='SENSOR'):
        bench.parse_cases('sim00-vlp17@1')
    # along any of the KITTI trajectories in ../shared: 00 from frame SIM_START, others from 0
    assert bench._sim_parts('sim05-os0-32-norolling') == ('05', 'os0-32', False)
    assert bench._sim_parts('sim5-vlp16') is None and bench._sim_parts('simxx-vlp16') is None
    assert (bench.sim_start('00'), bench.sim_start('08')) == (bench.SIM_START, 0)
    assert 'sim00' not in bench.DEFAULT_CASES  # slow: asked for by name only


def test_simulated_drive_follows_the_kitti_stretch_and_is_cached(
    kitti00: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(bench, 'SIM_FRAMES', 4)  # a short stretch of the same drive
    seq_dir = bench.simulated_drive('sim00-vlp16-norolling', kitti00.parent, tmp_path)
    seq = KittiSequence(seq_dir)
    assert len(sorted((seq_dir / 'velodyne').glob('*.bin'))) == 4
    info = json.loads((seq_dir / 'sensor.json').read_text())
    assert info['sensor'] == 'vlp16' and info['rolling'] is False
    # the simulator's truth is the KITTI trajectory from SIM_START (velodyne frame)
    cam = np.loadtxt(kitti00 / 'poses' / '00.txt').reshape(-1, 3, 4)
    first, second = np.eye(4), np.eye(4)
    first[:3], second[:3] = cam[bench.SIM_START], cam[bench.SIM_START + 1]
    step_true = np.linalg.norm((np.linalg.inv(first) @ second)[:3, 3])
    gt = seq.poses_cam  # the same camera-0 convention as the file
    assert gt is not None and len(gt) == 4
    assert np.linalg.norm((np.linalg.inv(gt[0]) @ gt[1])[:3, 3]) == pytest.approx(
        step_true, rel=1e-5
    )
    stamp = (seq_dir / 'velodyne' / '000000.bin').stat().st_mtime_ns
    assert bench.simulated_drive('sim00-vlp16-norolling', kitti00.parent, tmp_path) == seq_dir
    assert (seq_dir / 'velodyne' / '000000.bin').stat().st_mtime_ns == stamp  # not rebuilt

"""Trajectory scoring: per-scan RE/TE, success, ATE (evo), KITTI metrics, bags, CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Writer

from relato_core.errors import DataError
from relato_lab.cli import main as cli_main
from relato_lab.data.kitti2bag import convert, rot_z_deg, typestore
from relato_lab.scoring import (
    RE_THRESHOLD_DEG,
    REPLAY_METADATA_KEY,
    TE_THRESHOLD_M,
    Trajectory,
    format_table,
    kitti_errors,
    read_odometry,
    relative_errors,
    score_bags,
    score_trajectory,
)

_NS = 10**9


def _drive(n: int, step: float = 1.0, yaw_step_deg: float = 2.0) -> Trajectory:
    """A planar drive: ``step`` m forward and ``yaw_step_deg`` of turn per scan."""
    poses = [np.eye(4)]
    inc = rot_z_deg(yaw_step_deg)
    inc[0, 3] = step
    for _ in range(n - 1):
        poses.append(poses[-1] @ inc)
    stamps = 1_300_000_000 * _NS + np.arange(n) * (_NS // 10)
    return Trajectory.from_poses(stamps, np.stack(poses), 'world', 'velodyne')


def test_perfect_estimate() -> None:
    gt = _drive(20)
    s = score_trajectory('same', gt, gt)
    assert (s.num_pairs, s.num_estimated, s.num_success, s.success_rate) == (19, 19, 19, 1.0)
    assert s.re_max_deg == pytest.approx(0, abs=1e-5) and s.te_max_m == pytest.approx(0, abs=1e-9)
    assert s.ate_rmse_m == pytest.approx(0, abs=1e-9)
    assert s.kitti_t_pct is None and s.kitti_note.startswith('n/a: too short (19.0 m')
    assert s.path_length_m == pytest.approx(19.0)


def test_known_errors_missing_scans_and_reference_chaining() -> None:
    gt = _drive(6)
    est = Trajectory(gt.stamps_ns.copy(), gt.poses.copy())
    # scan 2 is off by 0.5 m sideways (success), scan 3 is missing (the node skipped it),
    # scan 4 is registered to scan 2 (its reference) with a 10 degree error.
    est.poses[2] = est.poses[2] @ _offset(0.0, 0.5, 0.0)
    keep = [0, 1, 2, 4, 5]
    rel_gt_24 = np.linalg.inv(gt.poses[2]) @ gt.poses[4]
    rel = Trajectory.from_poses(
        [gt.stamps_ns[4]], [rel_gt_24 @ rot_z_deg(10.0)], 'velodyne', 'velodyne'
    )
    est = Trajectory(est.stamps_ns[keep], est.poses[keep])
    rows = relative_errors(est, gt, rel)
    assert [r['status'] for r in rows] == ['ok', 'ok', 'missing', 'failed', 'ok']
    assert rows[1]['te_m'] == pytest.approx(0.5)
    assert rows[3]['ref_stamp_ns'] == gt.stamps_ns[2]
    assert rows[3]['re_deg'] == pytest.approx(10.0)
    assert rows[4]['te_m'] == pytest.approx(0.0, abs=1e-9)  # from the poses: exact
    s = score_trajectory('x', est, gt, relative=rel)
    assert (s.num_pairs, s.num_estimated, s.num_success) == (5, 4, 3)
    assert s.success_rate == pytest.approx(0.6)
    assert 'x' in format_table([s])


def _offset(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def test_thresholds() -> None:
    assert (RE_THRESHOLD_DEG, TE_THRESHOLD_M) == (5.0, 0.6)
    gt = _drive(3)
    for yaw, ok in ((4.9, True), (5.1, False)):
        est = Trajectory(gt.stamps_ns, gt.poses.copy())
        est.poses[2] = est.poses[1] @ (np.linalg.inv(gt.poses[1]) @ gt.poses[2]) @ rot_z_deg(yaw)
        assert relative_errors(est, gt)[1]['success'] is ok


def test_ate_alignment_removes_a_global_rotation() -> None:
    gt = _drive(30)
    # The whole path turned 37 deg about its first pose (a heading error at the start): scoring
    # expresses both from their first pose, which does not undo this; the alignment must.
    R = rot_z_deg(37.0)
    turned = Trajectory(gt.stamps_ns, R @ gt.poses @ np.linalg.inv(R))
    # the same relative motion, but the estimate drifts: 1 degree per scan more turn
    drift = _drive(30, yaw_step_deg=3.0)
    s_same = score_trajectory('same', turned, gt)
    s_drift = score_trajectory('drift', Trajectory(gt.stamps_ns, drift.poses), gt)
    assert s_same.ate_rmse_unaligned_m > 3.0  # the frames really differ...
    assert s_same.ate_rmse_m == pytest.approx(0, abs=1e-6)  # ...and alignment removes it
    assert s_drift.ate_rmse_m > 0.5 and s_drift.ate_rmse_unaligned_m >= s_drift.ate_rmse_m
    assert s_drift.success_rate == 1.0  # 1 degree per scan is within the thresholds


def test_kitti_metrics_on_a_scale_drift() -> None:
    gt = _drive(600, step=1.0, yaw_step_deg=0.0)  # 599 m straight (chord = path)
    est = gt.poses.copy()
    est[:, :3, 3] *= 1.01  # 1 % too long everywhere
    t_pct, r, note = kitti_errors(est, gt.poses)
    assert t_pct == pytest.approx(1.0, rel=1e-3)
    assert r == pytest.approx(0.0, abs=1e-4)
    assert '100, 200, 300, 400, 500' in note and '600' not in note
    yawed = np.stack([P @ rot_z_deg(0.01 * k) for k, P in enumerate(gt.poses)])
    _, r_yaw, _ = kitti_errors(yawed, gt.poses)  # 0.01 deg per metre = 1 deg / 100 m
    assert r_yaw == pytest.approx(1.0, rel=1e-3)


def test_errors() -> None:
    gt = _drive(3)
    with pytest.raises(DataError, match='at least 2'):
        score_trajectory('x', gt, Trajectory.from_poses([0], np.eye(4)[None]))
    with pytest.raises(DataError, match='stamps for'):
        Trajectory.from_poses([0, 1], np.eye(4)[None])
    empty = Trajectory.from_poses([], np.zeros((0, 4, 4)))
    s = score_trajectory('nothing', empty, gt)
    assert s.success_rate == 0.0 and s.num_estimated == 0 and math.isnan(s.ate_rmse_m)


def _write_estimate_bag(path: Path, traj: Trajectory, replay_info: dict) -> None:
    store = typestore()
    t = store.types
    with Writer(path, version=8) as writer:
        conn = writer.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=store)
        from relato_core.geometry.transforms import quaternion_from_matrix

        for stamp, T in zip(traj.stamps_ns, traj.poses, strict=True):
            q = np.asarray(quaternion_from_matrix(T[:3, :3]))
            msg = t['nav_msgs/msg/Odometry'](
                header=t['std_msgs/msg/Header'](
                    stamp=t['builtin_interfaces/msg/Time'](
                        sec=int(stamp) // _NS, nanosec=int(stamp) % _NS
                    ),
                    frame_id='odom',
                ),
                child_frame_id='base_link',
                pose=t['geometry_msgs/msg/PoseWithCovariance'](
                    pose=t['geometry_msgs/msg/Pose'](
                        position=t['geometry_msgs/msg/Point'](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                        orientation=t['geometry_msgs/msg/Quaternion'](
                            x=q[0], y=q[1], z=q[2], w=q[3]
                        ),
                    ),
                    covariance=np.zeros(36),
                ),
                twist=t['geometry_msgs/msg/TwistWithCovariance'](
                    twist=t['geometry_msgs/msg/Twist'](
                        linear=t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0),
                        angular=t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0),
                    ),
                    covariance=np.zeros(36),
                ),
            )
            writer.write(conn, int(stamp), store.serialize_cdr(msg, 'nav_msgs/msg/Odometry'))
        writer.set_custom_data(REPLAY_METADATA_KEY, json.dumps(replay_info))


def test_score_bags_and_cli(kitti00_seq: Path, tmp_path: Path, capsys) -> None:
    gt_bag = tmp_path / 'gt'
    convert(kitti00_seq, gt_bag, end=6, progress=False)
    gt = read_odometry(gt_bag, '/ground_truth')
    est = Trajectory(gt.stamps_ns, gt.poses @ _offset(0.0, 0.0, 0.0))
    est.poses[3:] = est.poses[3:] @ _offset(0.2, 0.0, 0.0)  # one 0.2 m jump at scan 3
    out_bag = tmp_path / 'out'
    _write_estimate_bag(out_bag, est, {'relato': {'latencies_ms': [10.0, 20.0, 30.0]}})
    scores, _, trajs = score_bags(out_bag, gt_bag)
    (s,) = scores
    assert s.name == 'relato' and s.success_rate == 1.0
    assert s.te_max_m == pytest.approx(0.2, abs=1e-6)
    assert s.latency_median_ms == pytest.approx(20.0)
    assert 'relato' in trajs
    json_path, png_path = tmp_path / 'r' / 'score.json', tmp_path / 'r' / 'traj.png'
    argv = ['score', str(out_bag), '--gt', str(gt_bag), '--json', str(json_path)]
    assert cli_main([*argv, '--png', str(png_path)]) == 0
    out = capsys.readouterr().out
    assert 'success (RE<5deg, TE<0.6m)' in out and '6/6 (100.0%)' in out
    data = json.loads(json_path.read_text())
    assert data['relato']['num_success'] == 6 and len(data['relato']['per_scan']) == 6
    assert png_path.stat().st_size > 10_000
    assert cli_main(['score', str(gt_bag)]) == 2  # no estimate in a ground-truth bag
    assert 'no estimate' in capsys.readouterr().err  # one line on stderr


def test_a_bag_without_clouds_gives_no_clouds(tmp_path: Path) -> None:
    """rosbags reads every connection when asked for none: an odometry-only bag must give no
    clouds, not its odometry messages."""
    from relato_lab.replay.bag import bag_clouds

    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    _write_estimate_bag(tmp_path / 'odom_only', Trajectory.from_poses([1, 2, 3], poses), {})
    assert list(bag_clouds(tmp_path / 'odom_only')) == []

"""relato kitti2bag: KITTI folder -> bag -> read back with rosbags (real and hand-made data)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from relato_core.errors import DataError
from relato_lab.cli import main as cli_main
from relato_lab.data.kitti import KittiSequence, write_poses
from relato_lab.data.kitti2bag import (
    GT_TOPIC,
    TF_STATIC_TOPIC,
    convert,
    ground_truth_poses,
    orthonormalize,
    read_summary,
    rot_z_deg,
    select_frames,
    typestore,
)
from relato_lab.odometry_benchmark import _has_point_times
from relato_lab.scoring import read_odometry
from relato_ros.pointcloud import cloud_to_numpy


def _read_back(bag: Path, topic: str = '/points'):
    """(stamps, clouds (N, 4) float32) of the PointCloud2 topic, and the message types seen."""
    store = typestore()
    stamps, clouds, types = [], [], {}
    with Reader(bag) as reader:
        for conn in reader.connections:
            types[conn.topic] = conn.msgtype
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, t, raw in reader.messages(connections=conns):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            cloud = cloud_to_numpy(msg, drop_invalid=False)
            assert msg.point_step == 16 and msg.header.frame_id == 'velodyne'
            assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'intensity']
            assert t == cloud.stamp_ns
            stamps.append(cloud.stamp_ns)
            clouds.append(np.column_stack([cloud.xyz, cloud.intensity]).astype(np.float32))
    return stamps, clouds, types


def _fake_sequence(root: Path, frames: int = 6, seed: int = 0) -> Path:
    """A small KITTI-layout sequence written by hand: random clouds, a turning drive."""
    rng = np.random.default_rng(seed)
    seq = root / 'sequences' / '07'
    (seq / 'velodyne').mkdir(parents=True)
    poses = []
    for k in range(frames):
        pts = rng.uniform(-30, 30, size=(500 + 10 * k, 4)).astype(np.float32)
        pts.tofile(seq / 'velodyne' / f'{k:06d}.bin')
        yaw = 0.2 * k
        P = np.eye(4)
        P[:3, :3] = [
            [math.cos(yaw), 0, math.sin(yaw)],
            [0, 1, 0],
            [-math.sin(yaw), 0, math.cos(yaw)],
        ]
        P[:3, 3] = [0.3 * k, 0.01 * k, 1.5 * k]  # camera frame: z forward, y down
        poses.append(P)
    write_poses(seq / 'poses.txt', np.stack(poses))
    Tr = '0 -1 0 0.1 0 0 -1 -0.05 1 0 0 -0.3'  # velodyne -> camera 0 (x fwd -> z fwd)
    P0 = ' '.join(['700', '0', '600', '0', '0', '700', '180', '0', '0', '0', '1', '0'])
    (seq / 'calib.txt').write_text(f'P0: {P0}\nTr: {Tr}\n')
    (seq / 'times.txt').write_text(''.join(f'{0.5 * k:.6e}\n' for k in range(frames)))
    return seq


def _check_round_trip(seq_dir: Path, bag: Path, **options) -> None:
    seq = KittiSequence(seq_dir)
    summary = convert(seq_dir, bag, progress=False, **options)
    stamps, clouds, types = _read_back(bag)
    assert types == {
        '/points': 'sensor_msgs/msg/PointCloud2',
        GT_TOPIC: 'nav_msgs/msg/Odometry',
        TF_STATIC_TOPIC: 'tf2_msgs/msg/TFMessage',
    }
    assert stamps == summary.stamps_ns
    yaw = options.get('yaw_per_scan_deg', 0.0)
    for k, (frame, cloud) in enumerate(zip(summary.frames, clouds, strict=True)):
        original = seq.scan(frame)
        expected = original.copy()
        if yaw:
            R = rot_z_deg(k * yaw)[:3, :3]
            expected[:, :3] = original[:, :3].astype(np.float64) @ R.T
        np.testing.assert_array_equal(cloud, expected)
    gt = read_odometry(bag, GT_TOPIC)
    assert gt.frame_id == 'world' and gt.child_frame_id == 'velodyne'
    assert list(gt.stamps_ns) == summary.stamps_ns
    np.testing.assert_allclose(gt.poses, ground_truth_poses(seq, summary.frames, yaw), atol=1e-9)
    # against KITTI's own relative motion (rotation rounded in Tr: ~1e-6)
    f0 = summary.frames[0]
    for k, frame in enumerate(summary.frames):
        expected = seq.relative(f0, frame) @ rot_z_deg(-k * yaw)
        np.testing.assert_allclose(gt.poses[k], expected, atol=1e-5)
    if len(summary.frames) > 1:  # consecutive ground truth follows the spin
        i, j = summary.frames[0], summary.frames[1]
        T01 = np.linalg.inv(gt.poses[0]) @ gt.poses[1]
        expected = orthonormalize(seq.relative(i, j)) @ rot_z_deg(-yaw)
        np.testing.assert_allclose(T01, expected, atol=1e-9)
    assert read_summary(bag)['frames'] == summary.frames


def test_round_trip_real(kitti00_seq: Path, tmp_path: Path) -> None:
    summary = convert(kitti00_seq, tmp_path / 'bag', progress=False, end=3)
    assert summary.frames == [0, 1, 2, 3] and summary.missing == []
    _check_round_trip(kitti00_seq, tmp_path / 'full', start=8)


def test_round_trip_real_missing_frames_every_and_yaw(kitti00_seq: Path, tmp_path: Path) -> None:
    _check_round_trip(kitti00_seq, tmp_path / 'a', start=9, end=15, yaw_per_scan_deg=90.0)
    summary = read_summary(tmp_path / 'a')
    assert summary['frames'] == [9, 10, 15] and summary['missing'] == [11, 12, 13, 14]
    _check_round_trip(kitti00_seq, tmp_path / 'b', every=5, storage='mcap')
    assert read_summary(tmp_path / 'b')['frames'] == [0, 5, 10, 15]


def test_round_trip_handmade_sequence(tmp_path: Path) -> None:
    seq = _fake_sequence(tmp_path)
    _check_round_trip(seq, tmp_path / 'plain')
    _check_round_trip(seq, tmp_path / 'spin', yaw_per_scan_deg=-37.5, every=2, storage='mcap')
    stamps = read_summary(tmp_path / 'plain')['stamps_ns']
    assert np.allclose(np.diff(stamps), 0.5e9)
    # no time field: benchmark-odometry runs no deskewing KISS-ICP on it
    assert not _has_point_times(tmp_path / 'plain')


def test_round_trip_simulated_sequence(tmp_path: Path) -> None:
    from relato_lab.data.synth import make_trajectory, simulate_sequence

    seq_dir = simulate_sequence(tmp_path / 'sim', 3, seed=2, trajectory='turns', hz=1.0,
                                progress=False)  # fmt: skip
    _check_round_trip(seq_dir, tmp_path / 'bag', yaw_per_scan_deg=45.0)
    # the bag's ground truth is the simulator's sensor motion (plus the added spin)
    sensor, _vehicle = make_trajectory('turns', 3, hz=1.0, seed=2)
    gt = read_odometry(tmp_path / 'bag', GT_TOPIC)
    for k in range(3):
        expected = np.linalg.inv(sensor[0]) @ sensor[k] @ rot_z_deg(-45.0 * k)
        np.testing.assert_allclose(gt.poses[k], expected, atol=1e-6)
    assert np.allclose(np.diff(read_summary(tmp_path / 'bag')['stamps_ns']), 1e9)


def test_reference_ground_truth(kitti00_seq: Path, tmp_path: Path) -> None:
    seq = KittiSequence(kitti00_seq)
    pairs = {(i, j): T for i, j, T, _f, _r in seq.reference_pairs()}
    summary = convert(kitti00_seq, tmp_path / 'ref', every=5, ground_truth='reference',
                      yaw_per_scan_deg=90.0, progress=False)  # fmt: skip
    assert summary.ground_truth == 'reference'
    gt = read_odometry(tmp_path / 'ref', GT_TOPIC)
    for k, (i, j) in enumerate(zip(summary.frames, summary.frames[1:], strict=False)):
        T = np.linalg.inv(gt.poses[k]) @ gt.poses[k + 1]
        expected = rot_z_deg(90.0 * k) @ orthonormalize(pairs[(i, j)]) @ rot_z_deg(-90.0 * (k + 1))
        np.testing.assert_allclose(T, expected, atol=1e-9)
    # 0 -> 5 by dense ICP is 3.57 m; KITTI's poses say 4.3 m there
    assert np.linalg.norm(gt.poses[1][:3, 3]) == pytest.approx(3.57, abs=0.01)
    with pytest.raises(DataError, match=r'no reference pair \(10, 12\)'):
        ground_truth_poses(seq, [10, 12], source='reference')  # 11 absent: nothing to chain
    every2 = ground_truth_poses(seq, [0, 2], source='reference')  # 5 Hz: 0-1 and 1-2 chained
    np.testing.assert_allclose(
        every2[1], orthonormalize(orthonormalize(pairs[(0, 1)]) @ pairs[(1, 2)]), atol=1e-3
    )
    with pytest.raises(DataError, match='--ground-truth'):
        ground_truth_poses(seq, [0, 1], source='gps')


def test_stamps_and_tf_static(tmp_path: Path) -> None:
    seq = _fake_sequence(tmp_path, frames=3)
    bag = tmp_path / 'bag'
    convert(seq, bag, progress=False, epoch_s=1000.0, mount=[0.5, 0, 1.7, 0, 0, 0.1])
    store = typestore()
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == TF_STATIC_TOPIC]
        (qos,) = conns[0].ext.offered_qos_profiles
        assert qos.durability.name == 'TRANSIENT_LOCAL'
        (msg,) = [store.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages(conns)]
        assert reader.start_time == 1000 * 10**9
    base, cam = msg.transforms
    assert (base.header.frame_id, base.child_frame_id) == ('base_link', 'velodyne')
    assert base.transform.translation.z == pytest.approx(1.7)
    assert base.transform.rotation.z == pytest.approx(math.sin(0.05))
    assert (cam.header.frame_id, cam.child_frame_id) == ('velodyne', 'camera_0')
    # camera_0 origin in velodyne coordinates = -R^T t of Tr
    Tr = KittiSequence(seq).Tr
    expected = -Tr[:3, :3].T @ Tr[:3, 3]
    got = [cam.transform.translation.x, cam.transform.translation.y, cam.transform.translation.z]
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_frame_selection_and_errors(tmp_path: Path) -> None:
    seq_dir = _fake_sequence(tmp_path, frames=5)
    seq = KittiSequence(seq_dir)
    assert select_frames(seq, 1, 4, 2) == ([1, 3], [])
    (seq_dir / 'velodyne' / '000002.bin').unlink()
    assert select_frames(KittiSequence(seq_dir), None, None, 1) == ([0, 1, 3, 4], [2])
    with pytest.raises(DataError, match='--every'):
        select_frames(seq, every=0)
    with pytest.raises(DataError, match='empty frame range'):
        select_frames(seq, 4, 1)
    convert(seq_dir, tmp_path / 'bag', progress=False)
    with pytest.raises(DataError, match='exists already'):
        convert(seq_dir, tmp_path / 'bag', progress=False)
    with pytest.raises(DataError, match='--storage'):
        convert(seq_dir, tmp_path / 'x', storage='bag', progress=False)
    with pytest.raises(DataError, match='no velodyne'):
        convert(tmp_path / 'sequences', tmp_path / 'y', progress=False)
    assert convert(tmp_path, tmp_path / 'z', progress=False).frames == [0, 1, 3, 4]  # the root


def test_raw_drive_without_poses(raw22: Path, tmp_path: Path) -> None:
    bag = tmp_path / 'raw'
    summary = convert(raw22, bag, progress=False, end=2)
    assert not summary.has_ground_truth
    stamps, clouds, types = _read_back(bag)
    assert GT_TOPIC not in types and len(clouds) == 3
    assert np.allclose(np.diff(stamps), 0.1e9)


def test_cli(kitti00_seq: Path, tmp_path: Path, capsys) -> None:
    bag = tmp_path / 'cli'
    argv = ['kitti2bag', str(kitti00_seq), str(bag), '--start', '9', '--every', '1']
    assert cli_main([*argv, '--yaw-per-scan', '90', '--no-progress']) == 0
    out = capsys.readouterr().out
    assert 'skipped 4 missing frame(s): [11, 12, 13, 14]' in out
    assert 'k * 90 deg' in out
    assert cli_main([*argv, '--no-progress']) == 2  # exists already
    assert 'exists already' in capsys.readouterr().err  # one line on stderr


def _raw_points(msg) -> np.ndarray:
    """The message's points as a structured array, read from its own field table."""
    codes = {6: '<u4', 7: '<f4'}
    dtype = np.dtype(
        {
            'names': [f.name for f in msg.fields],
            'formats': [codes[f.datatype] for f in msg.fields],
            'offsets': [f.offset for f in msg.fields],
            'itemsize': msg.point_step,
        }
    )
    return np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype=dtype)


@pytest.mark.parametrize(
    ('sensor', 'field', 'datatype'), [('vlp16', 'time', 7), ('os0-32', 't', 6)]
)
def test_simulated_rolling_scans_carry_the_drivers_time_field(
    tmp_path: Path, sensor: str, field: str, datatype: int
) -> None:
    from relato_core.pointcloud2 import cloud_to_numpy
    from relato_lab.data.synth import sensor_model, simulate_sequence

    model = sensor_model(sensor, azimuth_steps=400, threads=1)
    seq_dir = simulate_sequence(tmp_path / 'sim', 3, seed=1, trajectory='turns', speed=15.0,
                                sensor=model, rolling=True, progress=False)  # fmt: skip
    seq = KittiSequence(seq_dir)
    # the dataset root as relato synth writes it: its one sequence
    summary = convert(tmp_path / 'sim', tmp_path / 'bag', progress=False, yaw_per_scan_deg=10.0)
    assert summary.sequence == str(seq_dir.resolve())
    assert summary.time_field == field and read_summary(tmp_path / 'bag')['time_field'] == field
    store = typestore()
    with Reader(tmp_path / 'bag') as reader:
        conns = [c for c in reader.connections if c.topic == '/points']
        msgs = [store.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages(conns)]
    assert len(msgs) == 3
    for k, msg in enumerate(msgs):
        assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'intensity', field]
        assert [f.datatype for f in msg.fields] == [7, 7, 7, 7, datatype]
        assert msg.fields[4].offset == 16 and msg.point_step == 20 and msg.is_dense
        points, times = seq.scan(k), seq.point_times(k)
        raw = _raw_points(msg)
        assert len(raw) == len(points) == len(times)
        np.testing.assert_array_equal(raw['intensity'], points[:, 3])
        np.testing.assert_allclose(raw['z'], points[:, 2])  # the spin turns x, y only
        if field == 't':  # Ouster: uint32 ns since the scan's start (the stamp)
            np.testing.assert_array_equal(raw['t'], np.round(times.astype(float) * 1e9))
            assert raw['t'].max() < 100_000_000
        else:  # Velodyne: float32 s relative to the stamp
            np.testing.assert_array_equal(raw['time'], times)
        # the project's reader gets the same times back
        cloud = cloud_to_numpy(msg, with_times=True, drop_invalid=False)
        assert cloud.time_field == field
        np.testing.assert_allclose(cloud.times, times, rtol=0, atol=1e-8)
    assert _has_point_times(tmp_path / 'bag')  # benchmark-odometry's kiss-icp+deskew runs


def test_time_sidecars_must_be_on_every_scan(tmp_path: Path) -> None:
    seq = _fake_sequence(tmp_path, frames=3)
    (tmp_path / 'sequences' / '08' / 'velodyne').mkdir(parents=True)
    with pytest.raises(DataError, match=r"2 sequences \['07', '08'\]"):
        convert(tmp_path, tmp_path / 'bag0', progress=False)
    (seq / 'point_times').mkdir()
    np.save(seq / 'point_times' / '000000.npy', np.zeros(500, np.float32))
    with pytest.raises(DataError, match='per-point times, others not'):
        convert(seq, tmp_path / 'bag', progress=False)
    (seq / 'sensor.json').write_text('{"time_field": "stamp_offset"}')
    with pytest.raises(DataError, match="time_field 'stamp_offset'"):
        convert(seq, tmp_path / 'bag2', progress=False)

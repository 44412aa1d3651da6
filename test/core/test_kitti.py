"""KittiSequence and the KITTI file helpers, on the real data and on files in tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from relato_core.errors import DataError
from relato_lab.data.kitti import (
    KittiSequence,
    load_cloud,
    read_calib,
    read_poses,
    read_reference_pairs,
    write_poses,
)


def _errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    dR = T_a[:3, :3].T @ T_b[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return float(angle), float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))


class TestRealOdometry:
    def test_frames_and_shapes(self, kitti00_seq: Path) -> None:
        seq = KittiSequence(kitti00_seq)
        assert seq.frames == [*range(11), 15]
        assert seq.has_poses
        assert seq.poses_cam.shape == (16, 4, 4)
        assert seq.times.shape == (4541,)
        assert seq.Tr.shape == (4, 4)
        assert not np.allclose(seq.Tr, np.eye(4))
        scan = seq.scan(15)
        assert scan.dtype == np.float32 and scan.ndim == 2 and scan.shape[1] == 4
        assert 100_000 < len(scan) < 135_000
        assert seq.name == '00'

    def test_pose_velo_frame0_is_identity(self, kitti00_seq: Path) -> None:
        seq = KittiSequence(kitti00_seq)
        np.testing.assert_allclose(seq.pose_velo(0), np.eye(4), atol=1e-9)
        T = np.linalg.inv(seq.pose_velo(3)) @ seq.pose_velo(7)
        np.testing.assert_allclose(T, seq.relative(3, 7), atol=1e-9)

    def test_relative_matches_icp_reference(self, kitti00_seq: Path) -> None:
        seq = KittiSequence(kitti00_seq)
        pairs = {(i, j): T for i, j, T, _, _ in seq.reference_pairs()}
        assert (10, 15) in pairs
        # the forward motion is along velodyne x (KITTI's vehicle moves forward)
        T_gt = seq.relative(10, 15)
        assert T_gt[0, 3] > 3.5
        # GT of frames 0-13 is good to ~0.2 m / 0.2 deg per frame only (README caveat)
        re_deg, te = _errors(T_gt, pairs[(10, 15)])
        assert te < 0.3 and re_deg < 0.5
        # a single step: the ICP reference moves 0.81 m, the GT 0.86 m
        re_deg, te = _errors(seq.relative(9, 10), pairs[(9, 10)])
        assert te < 0.15 and re_deg < 0.3

    def test_reference_pairs_fields(self, kitti00_seq: Path) -> None:
        pairs = KittiSequence(kitti00_seq).reference_pairs()
        assert len(pairs) > 10
        i, j, T, fitness, rmse = pairs[0]
        assert (i, j) == (0, 1)
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        assert 0 < fitness <= 1 and 0 < rmse < 0.2
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)

    def test_missing_frame(self, kitti00_seq: Path) -> None:
        seq = KittiSequence(kitti00_seq)
        with pytest.raises(DataError, match='no scan for frame 12'):
            seq.scan(12)
        with pytest.raises(DataError, match='no pose for frame 99'):
            seq.pose_velo(99)


class TestRawDrive:
    def test_raw_drive(self, raw22: Path) -> None:
        seq = KittiSequence(raw22)
        assert seq.frames == list(range(22))
        assert not seq.has_poses and seq.times is None
        np.testing.assert_array_equal(seq.Tr, np.eye(4))
        scan = seq.scan(0)
        assert np.all(np.isfinite(scan))
        assert np.any(np.all(scan[:, :3] == 0, axis=1))  # the recorded all-zero point
        assert len(seq.reference_pairs()) > 20
        with pytest.raises(DataError, match='no poses'):
            seq.relative(0, 1)


class TestFiles:
    def test_pose_round_trip(self, tmp_path: Path) -> None:
        rng = np.random.default_rng(0)
        poses = np.tile(np.eye(4), (5, 1, 1))
        poses[:, :3, 3] = rng.normal(size=(5, 3))
        write_poses(tmp_path / 'p' / 'poses.txt', poses)
        np.testing.assert_allclose(read_poses(tmp_path / 'p' / 'poses.txt'), poses, atol=1e-11)
        with pytest.raises(DataError, match='expected 12'):
            (tmp_path / 'bad.txt').write_text('1 2 3\n')
            read_poses(tmp_path / 'bad.txt')
        with pytest.raises(DataError, match='must be'):
            write_poses(tmp_path / 'x.txt', np.zeros((2, 3, 3)))

    def test_calib(self, kitti00_seq: Path, tmp_path: Path) -> None:
        calib = read_calib(kitti00_seq / 'calib.txt')
        assert set(calib) == {'P0', 'P1', 'P2', 'P3', 'Tr'}
        (tmp_path / 'calib.txt').write_text('Tr 1 2 3\n')
        with pytest.raises(DataError, match='KEY: numbers'):
            read_calib(tmp_path / 'calib.txt')

    def test_load_cloud_formats(self, tmp_path: Path) -> None:
        import open3d as o3d

        rng = np.random.default_rng(1)
        points = rng.normal(size=(100, 4)).astype(np.float32)
        points.tofile(tmp_path / 'a.bin')
        np.testing.assert_array_equal(load_cloud(tmp_path / 'a.bin'), points)
        np.save(tmp_path / 'a.npy', points[:, :3].astype(np.float64))
        assert load_cloud(tmp_path / 'a.npy').dtype == np.float32
        pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(points[:, :3]))
        pcd.point.intensity = o3d.core.Tensor(points[:, 3:])
        o3d.t.io.write_point_cloud(str(tmp_path / 'a.pcd'), pcd)
        loaded = load_cloud(tmp_path / 'a.pcd')
        assert loaded.shape == (100, 4)
        np.testing.assert_allclose(loaded, points, atol=1e-6)
        o3d.t.io.write_point_cloud(str(tmp_path / 'a.ply'), pcd)
        assert load_cloud(tmp_path / 'a.ply').shape[0] == 100

    def test_load_cloud_errors(self, tmp_path: Path) -> None:
        (tmp_path / 'bad.bin').write_bytes(b'\0' * 17)
        with pytest.raises(DataError, match='multiple of 16'):
            load_cloud(tmp_path / 'bad.bin')
        with pytest.raises(DataError, match='not found'):
            load_cloud(tmp_path / 'missing.bin')
        with pytest.raises(DataError, match='unsupported'):
            load_cloud(tmp_path / 'a.xyz')
        (tmp_path / 'bad.pcd').write_text('garbage\n')
        with pytest.raises(DataError):
            load_cloud(tmp_path / 'bad.pcd')

    def test_sequence_errors(self, tmp_path: Path) -> None:
        with pytest.raises(DataError, match='no velodyne'):
            KittiSequence(tmp_path)
        (tmp_path / 'velodyne').mkdir()
        with pytest.raises(DataError, match='no NNNNNN.bin'):
            KittiSequence(tmp_path)
        (tmp_path / 'velodyne' / '000003.bin').write_bytes(b'\0' * 20)
        seq = KittiSequence(tmp_path)
        assert seq.frames == [3]
        with pytest.raises(DataError, match='multiple of 16'):
            seq.scan(3)

    def test_reference_pairs_malformed(self, tmp_path: Path) -> None:
        (tmp_path / 'r.txt').write_text('0 1 2 3\n')
        with pytest.raises(DataError, match='12 numbers'):
            read_reference_pairs(tmp_path / 'r.txt')

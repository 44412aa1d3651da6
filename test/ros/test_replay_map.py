"""The replay's map (relato_lab.replay.map): voxels, accumulation, PLY, PNG; crisp vs smeared.

The map's voxels are relato_core's ``voxel_downsample`` (no copy of its own): checked here for
what the map needs of them, against a plain numpy grid and centroids worked out by hand.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from relato_core.errors import DataError
from relato_core.geometry.neighbours import voxel_downsample
from relato_core.geometry.transforms import rot_z, xyzrpy_to_transform
from relato_lab.replay.bag import ScanClock
from relato_lab.replay.map import accumulate, height_colors, read_ply, write_map, write_ply


class TestVoxelDownsample:
    def test_the_map_is_one_centroid_per_cell(self):
        """Against the plain numpy grid (cells ``floor(p / size)``, their points' mean)."""
        xyz = np.random.default_rng(5).uniform(-30, 30, size=(5000, 3))
        points, used = accumulate([(xyz, np.eye(4))], voxel=1.5, max_range=1e9)
        keys, cell = np.unique(np.floor(xyz / 1.5), axis=0, return_inverse=True)
        cell = cell.reshape(-1)
        want = np.stack([np.bincount(cell, xyz[:, k]) / np.bincount(cell) for k in range(3)], 1)
        assert used == 1 and points.shape == want.shape
        got = points[np.lexsort(np.floor(points / 1.5).T[::-1])]  # into the order of the keys
        np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-9)
        np.testing.assert_array_equal(np.floor(got / 1.5), keys)  # each centroid in its cell

    def test_centroid_per_voxel(self):
        xyz = np.array([[0.1, 0.1, 0.1], [0.3, 0.1, 0.1], [1.5, 0.0, 0.0], [1.7, 0.2, 0.0]])
        out = voxel_downsample(xyz, 1.0)
        assert np.allclose(out, [[0.2, 0.1, 0.1], [1.6, 0.1, 0.0]])

    def test_no_voxel_and_empty(self):
        xyz = np.random.default_rng(0).normal(size=(50, 3))
        assert np.array_equal(voxel_downsample(xyz, 0.0), xyz)
        assert voxel_downsample(np.zeros((0, 3)), 0.5).shape == (0, 3)

    def test_every_voxel_keeps_one_point(self):
        xyz = np.random.default_rng(1).uniform(-10, 10, size=(20_000, 3))
        out = voxel_downsample(xyz, 2.0)
        keys = np.unique(np.floor(out / 2.0), axis=0)
        assert len(keys) == len(out) == len(np.unique(np.floor(xyz / 2.0), axis=0))


def test_accumulate_puts_each_scan_through_its_pose():
    rng = np.random.default_rng(2)
    world = rng.uniform(-20, 20, size=(5000, 3))
    poses = [np.asarray(xyzrpy_to_transform(np.array([x, 0.5 * x, 0.0, 0.0, 0.0, 0.3 * x])))
             for x in (0.0, 2.0, 4.0)]  # fmt: skip
    # each scan is the world seen from its pose: p_sensor = T^-1 p_world
    scans = [((world - T[:3, 3]) @ T[:3, :3], T) for T in poses]
    points, used = accumulate(scans, voxel=0.0, max_range=1e9)
    assert used == 3 and points.shape == (15_000, 3)
    assert np.allclose(points.reshape(3, -1, 3), world[None], atol=1e-9)
    crisp, _ = accumulate(scans, voxel=0.5, max_range=1e9)
    assert len(crisp) == len(voxel_downsample(world, 0.5))  # three copies fall into one map
    with_range, _ = accumulate(scans[:1], voxel=0.0, max_range=10.0)
    assert np.all(np.linalg.norm(with_range - poses[0][:3, 3], axis=1) <= 10.0)


def test_ply_round_trip_and_open3d_reads_it(tmp_path: Path):
    xyz = np.random.default_rng(3).normal(size=(1000, 3)) * 10
    rgb = height_colors(xyz[:, 2])
    path = write_ply(tmp_path / 'm.ply', xyz, rgb)
    assert np.allclose(read_ply(path), xyz, atol=1e-4)
    o3d = pytest.importorskip('open3d')
    cloud = o3d.io.read_point_cloud(str(path))
    assert np.allclose(np.asarray(cloud.points), xyz, atol=1e-4)
    assert np.allclose(np.asarray(cloud.colors), rgb / 255.0, atol=1e-6)
    (tmp_path / 'bad.ply').write_bytes(b'not a ply')
    with pytest.raises(DataError, match='not a PLY'):
        read_ply(tmp_path / 'bad.ply')


def test_write_map_files_and_an_empty_map(tmp_path: Path):
    rng = np.random.default_rng(4)
    scans = [(rng.uniform(-30, 30, size=(3000, 3)), np.eye(4)) for _ in range(2)]
    result = write_map(tmp_path, iter(scans), np.zeros((2, 2)), np.zeros((2, 2)), voxel=0.5)
    assert result.num_scans == 2 and len(read_ply(result.ply)) == result.num_points > 1000
    assert result.png.stat().st_size > 20_000
    with pytest.raises(DataError, match='no registered scan'):
        write_map(tmp_path / 'empty', iter([]), np.zeros((0, 2)))


def test_scan_clock_maps_arrival_onto_the_stamps():
    clock = ScanClock({1_000_000_000: 10.0, 2_000_000_000: 20.0, 3_000_000_000: 22.0})
    assert clock(10.0) == 1_000_000_000
    assert clock(15.0) == 1_500_000_000  # halfway between two published scans
    assert clock(21.0) == 2_500_000_000
    assert clock(9.0) == 0  # before the first: the wall clock's pace
    assert clock(23.5) == 4_500_000_000


@pytest.mark.data
def test_a_drifting_odometry_gives_a_smeared_map(kitti00_seq: Path):
    """The crisp map of the reference poses has fewer occupied voxels than a drifting one."""
    from relato_lab.data.kitti import KittiSequence

    seq = KittiSequence(kitti00_seq)
    pairs = {(i, j): T for i, j, T, _f, _r in seq.reference_pairs()}
    poses = [np.eye(4)]
    for k in range(1, 5):
        poses.append(poses[-1] @ pairs[(k - 1, k)])
    scans = [seq.scan(k)[:, :3] for k in range(5)]
    crisp, _ = accumulate(zip(scans, poses, strict=True), voxel=0.2)
    drift = [T @ rot_z(np.radians(1.0) * k) for k, T in enumerate(poses)]  # 1 deg/scan of yaw
    for k, T in enumerate(drift):
        T[0, 3] += 0.15 * k  # and 15 cm per scan
    smeared, _ = accumulate(zip(scans, drift, strict=True), voxel=0.2)
    assert len(smeared) > 1.1 * len(crisp), (len(smeared), len(crisp))

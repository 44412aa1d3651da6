"""The simulator: sensor pattern, determinism, pose/scan agreement, KITTI layout, CLI, rolling
acquisition."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from relato_core.errors import DataError
from relato_lab.cli import main as relato_main
from relato_lab.data.kitti import KittiSequence
from relato_lab.data.synth import (
    HDL64E,
    SENSORS,
    SceneSimulator,
    make_trajectory,
    simulate_sequence,
)


def _errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    dR = T_a[:3, :3].T @ T_b[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return float(angle), float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))


@pytest.fixture(scope='module')
def sim() -> SceneSimulator:
    return SceneSimulator(seed=7, trajectory='drive', frames=30, speed=8.0)


@pytest.fixture(scope='module')
def sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp('synth')
    return simulate_sequence(out, frames=3, seed=11, trajectory='straight', progress=False)


class TestSensor:
    def test_point_count_and_beam_pattern(self, sim: SceneSimulator) -> None:
        scan = sim.scan(5)
        assert scan.dtype == np.float32 and scan.shape[1] == 4
        assert 100_000 <= len(scan) <= 135_000
        r = np.linalg.norm(scan[:, :3], axis=1)
        assert r.min() >= sim.sensor.min_range - 0.1 and r.max() <= sim.sensor.max_range + 0.1
        elevation = np.degrees(np.arcsin(scan[:, 2] / r))
        rings = np.unique(np.round(elevation, 2))
        assert len(rings) == 64
        assert rings.max() == pytest.approx(2.0, abs=0.02)
        assert rings.min() == pytest.approx(-24.9, abs=0.02)
        spacing = -np.diff(np.sort(rings)[::-1])
        assert spacing[:30].mean() < spacing[34:].mean()  # denser upper block, like KITTI
        assert 0.0 <= scan[:, 3].min() and scan[:, 3].max() <= 1.0
        assert 0.1 < np.median(scan[:, 3]) < 0.5
        # ground 1.73 m below the sensor
        assert np.median(scan[r < 12, 2]) == pytest.approx(-1.73, abs=0.25)

    def test_sensor_validation(self) -> None:
        with pytest.raises(DataError, match='dropout'):
            HDL64E(dropout=1.5)
        assert HDL64E(azimuth_steps=4000).num_rays == 256_000


class TestTrajectories:
    def test_generated(self) -> None:
        poses, _ = make_trajectory('straight', 11, hz=10, speed=8.0, seed=1)
        step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        np.testing.assert_allclose(step, 0.8, atol=0.01)
        poses, _ = make_trajectory('straight', 11, hz=2, speed=8.0, seed=1)
        assert np.linalg.norm(poses[1, :3, 3] - poses[0, :3, 3]) == pytest.approx(4.0, abs=0.05)
        spin, vehicle = make_trajectory('spin', 5, hz=10, seed=1, yaw_per_scan=10.0)
        T = np.linalg.inv(spin[0]) @ spin[1]
        assert np.linalg.norm(T[:3, 3]) < 1e-9
        yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
        assert yaw == pytest.approx(3.6 + 10.0, abs=1e-2)  # terrain pitch
        assert np.allclose(vehicle[:, :3, 3], spin[:, :3, 3])
        for kind in ('turns', 'drive'):
            poses, _ = make_trajectory(kind, 50, seed=3)
            np.testing.assert_allclose(
                poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1),
                np.tile(np.eye(3), (50, 1, 1)),
                atol=1e-9,
            )
        with pytest.raises(DataError, match='unknown trajectory'):
            make_trajectory('zigzag', 5)

    @staticmethod
    def _yaw_rate_and_curvature(kind: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Yaw rate (rad/s) and curvature (1/m, where moving) of a generated path, sampled at
        100 Hz through the same pose function the scans are taken along."""
        from relato_lab.data.synth import _vehicle_path

        vehicle_at = _vehicle_path(kind, 301, 10.0, 8.0, seed, 36.0, 1.73)
        times = np.arange(0.0, 30.0, 0.01)
        poses = vehicle_at(times)
        yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
        rate = np.diff(yaw) / 0.01
        speed = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1) / 0.01
        moving = speed > 2.0
        return rate, np.where(moving, rate / np.maximum(speed, 1e-9), np.nan)

    @pytest.mark.parametrize('seed', [0, 4, 9])
    def test_steered_like_a_vehicle(self, seed: int) -> None:
        from relato_lab.data.synth import MAX_YAW_ACCEL

        for kind in ('drive', 'turns'):
            rate, curvature = self._yaw_rate_and_curvature(kind, seed)
            accel = np.abs(np.diff(rate)) / 0.01
            assert accel.max() <= MAX_YAW_ACCEL * 1.05  # (the terrain tilts the heading a bit)
            jumps = np.abs(np.diff(curvature))
            assert np.nanmax(jumps) < 0.003  # 1/m per 10 ms: continuous
            assert np.abs(rate).max() > 0.1  # it does turn
        # the stress case keeps the jumps of yaw rate a steered vehicle cannot make
        rate, curvature = self._yaw_rate_and_curvature('drive-step', seed)
        assert (np.abs(np.diff(rate)) / 0.01).max() > 10 * MAX_YAW_ACCEL
        assert np.nanmax(np.abs(np.diff(curvature))) > 0.01

    @pytest.mark.parametrize('frames', [30, 60])
    def test_turns_turn_within_the_frames(self, frames: int) -> None:
        for seed in range(4):
            poses, _ = make_trajectory('turns', frames, hz=10, speed=8.0, seed=seed)
            heading = np.degrees(np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0])))
            assert np.abs(heading - heading[0]).max() > 45.0
        poses, _ = make_trajectory('turns-step', 30, hz=10, speed=8.0, seed=0)
        assert np.abs(np.arctan2(poses[:, 1, 0], poses[:, 0, 0])).max() < np.radians(1)

    def test_replayed_kitti_poses(self, kitti00: Path, kitti00_seq: Path) -> None:
        poses, _ = make_trajectory(str(kitti00 / 'poses' / '00.txt'), 16, hz=10)
        real = KittiSequence(kitti00_seq)
        for i, j in ((0, 1), (10, 15)):
            T = np.linalg.inv(poses[i]) @ poses[j]
            np.testing.assert_allclose(T, real.relative(i, j), atol=1e-9)
        slow, _ = make_trajectory(str(kitti00 / 'poses' / '00.txt'), 3, hz=2)
        np.testing.assert_allclose(slow[1], poses[5], atol=1e-6)
        with pytest.raises(DataError, match='requested'):
            make_trajectory(str(kitti00 / 'poses' / '00.txt'), 10, hz=0.001)


class TestSequence:
    def test_loader_reads_it_unchanged(self, sequence: Path) -> None:
        seq = KittiSequence(sequence)
        assert seq.frames == [0, 1, 2]
        assert seq.has_poses and seq.times.shape == (3,)
        np.testing.assert_allclose(seq.times, [0.0, 0.1, 0.2])
        assert not np.allclose(seq.Tr, np.eye(4))
        np.testing.assert_allclose(seq.pose_velo(0), np.eye(4), atol=1e-9)
        sim = SceneSimulator(seed=11, trajectory='straight', frames=3)
        np.testing.assert_array_equal(seq.scan(2), sim.scan(2))
        re_deg, te = _errors(seq.relative(0, 2), sim.relative(0, 2))
        assert te < 1e-6 and re_deg < 1e-5
        assert seq.relative(0, 2)[0, 3] == pytest.approx(1.6, abs=0.01)

    def test_same_seed_same_bytes(self, sequence: Path, tmp_path: Path) -> None:
        again = simulate_sequence(
            tmp_path / 'a', 3, seed=11, trajectory='straight', progress=False
        )
        other = simulate_sequence(
            tmp_path / 'b', 1, seed=12, trajectory='straight', progress=False
        )
        for name in ('velodyne/000000.bin', 'velodyne/000002.bin', 'poses.txt', 'calib.txt'):
            assert (again / name).read_bytes() == (sequence / name).read_bytes()
        assert (other / 'velodyne/000000.bin').read_bytes() != (
            sequence / 'velodyne/000000.bin'
        ).read_bytes()

    def test_icp_recovers_written_motion(self, sim: SceneSimulator) -> None:
        import open3d as o3d

        i, j = 10, 11
        T_true = sim.relative(i, j)
        assert np.linalg.norm(T_true[:3, 3]) > 0.3

        def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3]))
            pcd = pcd.voxel_down_sample(0.1)
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.5, max_nn=20))
            return pcd

        target, source = cloud(sim.scan(i)), cloud(sim.scan(j))
        T = np.eye(4)
        for dist in (1.0, 0.4, 0.15):
            T = o3d.pipelines.registration.registration_icp(
                source,
                target,
                dist,
                T,
                o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50),
            ).transformation
        re_deg, te = _errors(T, T_true)
        assert te < 0.05 and re_deg < 0.2, (te, re_deg)

    def test_random_pairs(self, sim: SceneSimulator) -> None:
        rng = np.random.default_rng(0)
        scan_i, scan_j, T = next(sim.random_pairs(rng, max_gap=5, max_yaw_deg=90.0))
        assert scan_i.shape[1] == scan_j.shape[1] == 4 and T.shape == (4, 4)
        assert len(scan_i) > 50_000 and len(scan_j) > 50_000
        _, turned, T = sim.pair(3, 4, yaw_deg=90.0)
        c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
        Rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        np.testing.assert_allclose(T, sim.relative(3, 4) @ Rz, atol=1e-12)
        np.testing.assert_array_equal(turned, sim.pair(3, 4, yaw_deg=90.0)[1])


class TestCli:
    def test_cli_end_to_end(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        code = relato_main(
            [
                'synth',
                str(tmp_path),
                '--frames',
                '2',
                '--seed',
                '3',
                '--trajectory',
                'spin',
                '--hz',
                '5',
                '--yaw-per-scan',
                '20',
                '--sequence',
                '07',
                '--azimuth-steps',
                '500',
                '--quiet',
            ]
        )
        assert code == 0
        assert 'wrote 2 scans' in capsys.readouterr().out
        seq = KittiSequence(tmp_path / 'sequences' / '07')
        assert seq.frames == [0, 1]
        T = seq.relative(0, 1)
        assert np.degrees(np.arctan2(T[1, 0], T[0, 0])) == pytest.approx(36.0 / 5 + 20.0, abs=1e-2)
        assert 20_000 < len(seq.scan(1)) < 35_000

    def test_cli_rejects_bad_trajectory(
        self, tmp_path: Path, capsys: pytest.CaptureFixture
    ) -> None:
        assert relato_main(['synth', str(tmp_path), '--trajectory', 'nope.txt']) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith('relato synth: error:') and 'neither' in err[0]


class TestRolling:
    """Rolling acquisition: each column at its own time, the sensor moving meanwhile."""

    def test_sequence_layout_times_and_ground_truth(self, tmp_path: Path) -> None:
        import json

        from relato_lab.data.synth import sensor_model

        vlp = sensor_model('vlp16', azimuth_steps=600, threads=1)
        options = dict(frames=3, seed=4, trajectory='turns', speed=15.0, progress=False)
        rolling = simulate_sequence(tmp_path / 'r', sensor=vlp, rolling=True, **options)
        static = simulate_sequence(tmp_path / 's', sensor=vlp, **options)
        # the ground truth is the poses at the stamps either way
        assert (rolling / 'poses.txt').read_bytes() == (static / 'poses.txt').read_bytes()
        assert not (static / 'point_times').exists()
        info = json.loads((rolling / 'sensor.json').read_text())
        assert info['sensor'] == 'vlp16' and info['rolling'] and info['time_field'] == 'time'
        assert info['stamp'] == 'scan start' and info['beams'] == 16
        seq = KittiSequence(rolling)
        assert seq.sensor_info == info and KittiSequence(static).point_times(0) is None
        for k in range(3):
            times = seq.point_times(k)
            assert times is not None and times.dtype == np.float32
            assert times.shape == (len(seq.scan(k)),)
            assert 0.0 <= times.min() and times.max() < 0.1 and np.ptp(times) > 0.099
            assert seq.scan(k).tobytes() != KittiSequence(static).scan(k).tobytes()
        # 15 m/s: the scan's last columns are 1.5 m ahead of its first (x forward)
        sim = SceneSimulator(4, 'turns', 3, speed=15.0, sensor=vlp, rolling=True)
        np.testing.assert_array_equal(sim.scan(1), seq.scan(1))
        M = sim.motion_during(1, np.array([0.0, 0.05, 0.0999]))
        np.testing.assert_allclose(M[0], np.eye(4), atol=1e-9)
        assert np.linalg.norm(M[2, :3, 3]) == pytest.approx(1.5, abs=0.02)
        (rolling / 'point_times' / '000001.npy').write_bytes(b'garbage')
        with pytest.raises(DataError, match='cannot read'):
            seq.point_times(1)
        np.save(rolling / 'point_times' / '000001.npy', np.zeros(3, np.float32))
        with pytest.raises(DataError, match='float times'):
            seq.point_times(1)

    def test_static_mode_and_pairs(self) -> None:
        from relato_lab.data.synth import sensor_model

        os0 = sensor_model('os0-32', azimuth_steps=256, threads=1)
        sim = SceneSimulator(2, 'spin', 4, hz=10, sensor=os0, rolling=True, yaw_per_scan=10.0)
        still = SceneSimulator(2, 'spin', 4, hz=10, sensor=os0, yaw_per_scan=10.0)
        np.testing.assert_array_equal(still.poses, sim.poses)
        points, times = still.scan_with_times(1)
        assert not times.any() and np.array_equal(points, still.scan(1))
        points, times = sim.scan_with_times(1)
        assert times.max() > 0.09
        # turning at 36 + 100 deg/s: the scan's last column 13.6 deg on
        M = sim.motion_during(1, np.array([0.1]))[0]
        assert np.degrees(np.arctan2(M[1, 0], M[0, 0])) == pytest.approx(13.6, abs=0.05)
        scan_i, scan_j, T = sim.pair(0, 2, yaw_deg=30.0)
        assert len(scan_i) > 1000 and len(scan_j) > 1000
        np.testing.assert_array_equal(scan_j, sim.pair(0, 2, yaw_deg=30.0)[1])
        scan_i, scan_j, T = next(sim.random_pairs(np.random.default_rng(0), max_yaw_deg=45.0))
        assert len(scan_i) > 1000 and T.shape == (4, 4)

    def test_rolling_needs_the_trajectory_past_the_last_stamp(
        self, kitti00: Path, tmp_path: Path
    ) -> None:
        poses = tmp_path / 'poses.txt'
        poses.write_text(''.join((kitti00 / 'poses' / '00.txt').read_text().splitlines(True)[:5]))
        SceneSimulator(0, poses, frames=5, sensor=HDL64E(azimuth_steps=64))
        with pytest.raises(DataError, match='rolling'):
            SceneSimulator(0, poses, frames=5, sensor=HDL64E(azimuth_steps=64), rolling=True)
        SceneSimulator(0, poses, frames=4, sensor=HDL64E(azimuth_steps=64), rolling=True)

    def test_cli_sensor_and_rolling(self, tmp_path: Path) -> None:
        from relato_lab.data.synth import sensor_model

        common = ['--frames', '2', '--seed', '1', '--azimuth-steps', '300', '--quiet']
        assert relato_main(['synth', str(tmp_path / 'a'), '--sensor', 'vlp16', *common]) == 0
        seq = KittiSequence(tmp_path / 'a' / 'sequences' / '00')
        assert seq.sensor_info['sensor'] == 'vlp16' and seq.point_times(1) is not None
        r = np.linalg.norm(seq.scan(1)[:, :3], axis=1)
        elevation = np.degrees(np.arcsin(seq.scan(1)[:, 2] / r))
        assert elevation.max() == pytest.approx(15.0, abs=0.01)
        args = ['synth', str(tmp_path / 'b'), '--sensor', 'vlp16', '--no-rolling', *common]
        assert relato_main(args) == 0
        seq_b = KittiSequence(tmp_path / 'b' / 'sequences' / '00')
        assert seq_b.point_times(1) is None and not seq_b.sensor_info['rolling']
        vlp = sensor_model('vlp16', azimuth_steps=300)
        assert vlp.elevations_deg == SENSORS['vlp16'].elevations_deg
        np.testing.assert_array_equal(
            seq_b.scan(1), SceneSimulator(1, 'drive', 2, sensor=vlp).scan(1)
        )


class TestTrainingSpecs:
    """``synth:`` training specs name the sensor models and rolling acquisition."""

    def test_sensors_alternate_scene_by_scene(self) -> None:
        from relato_core.config import PreprocessConfig
        from relato_lab.data.pairs import build_cache

        spec = 'synth:6:sensor=vlp16+os0-32:rolling=1:frames=4:steps=1'
        cache = build_cache([spec], [1], PreprocessConfig(), 1, 0.0, 3)
        scenes = sorted({name.rsplit(':', 1)[0] for name in cache.names})
        assert [s.rsplit('.', 1)[1] for s in scenes] == ['vlp16', 'os0-32']
        assert len(cache) == 6 and cache.clouds.shape == (8, 1, 1024, 3)

    def test_building_scenes_walk_from_an_offset(self) -> None:
        from relato_core.config import PreprocessConfig
        from relato_lab.data.pairs import build_cache
        from relato_lab.data.sensors import sensor_model

        spec = 'synth:2:scene=building:sensor=os0-32:hz=2:frames=3:steps=2:offset=30'
        cache = build_cache([spec], [1], PreprocessConfig(), 1, 0.0, 3)
        names = sorted(set(cache.names))
        assert len(names) == 6 and all('.building.os0-32:' in n for n in names)
        scene, frame = cache.names[0].rsplit(':', 1)
        seed, k = (int(v) for v in scene.removeprefix('synth').split('.')[:2])
        skip = int(frame)
        assert 0 < skip <= 30  # the scans start inside the walk, not at its start
        sim = SceneSimulator(
            seed * 1000 + k, frames=skip + 3, hz=2.0, scene='building',
            sensor=sensor_model('os0-32'),
        )  # fmt: skip
        np.testing.assert_allclose(cache.transforms[0], sim.relative(skip, skip + 2))
        walked = np.linalg.norm(cache.transforms[:, :3, 3], axis=1)
        assert np.all((walked > 0.3) & (walked < 1.6))  # 1 s of walking at 1-1.5 m/s or less

    @pytest.mark.parametrize('opt', ['sensor=hdl65', 'rolling=2', 'sensor=', 'scene=house'])
    def test_bad_options_are_data_errors(self, opt: str) -> None:
        from relato_core.config import PreprocessConfig
        from relato_core.errors import DataError
        from relato_lab.data.pairs import build_cache

        with pytest.raises(DataError):
            build_cache([f'synth:4:frames=3:{opt}'], [1], PreprocessConfig(), 1, 0.0, 3)

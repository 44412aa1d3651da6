"""relato_core.deskew: driver time conventions, azimuth times, constant-velocity deskewing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from relato_core.deskew import (
    CONVENTIONS,
    FIELD_CONVENTIONS,
    TimeConventionError,
    deskew,
    motion_twist,
    pose_at,
    relative_times,
    times_from_azimuth,
)
from relato_core.errors import DataError

STAMP_NS = 1_700_000_123_456_789_012


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(rotvec))
    K = np.array(
        [[0, -rotvec[2], rotvec[1]], [rotvec[2], 0, -rotvec[0]], [-rotvec[1], rotvec[0], 0]]
    )
    if theta < 1e-12:
        return np.eye(3) + K
    K /= theta
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _transform(rotvec, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rotation(np.asarray(rotvec, dtype=np.float64))
    T[:3, 3] = translation
    return T


def _expm(twist: np.ndarray) -> np.ndarray:
    """exp of the 4x4 twist matrix by its power series (independent of the module's formulas)."""
    X = np.zeros((4, 4))
    w, v = twist[3:], twist[:3]
    X[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    X[:3, 3] = v
    # scaling and squaring: exp(X) = exp(X / 2^s)^(2^s)
    s = max(0, int(np.ceil(np.log2(max(np.abs(X).max(), 1e-300)))) + 4)
    Y = X / 2**s
    out, term = np.eye(4), np.eye(4)
    for n in range(1, 30):
        term = term @ Y / n
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


class TestTimeConventions:
    def test_each_driver(self) -> None:
        ns = np.array([0, 25_000_000, 99_990_000], dtype=np.uint32)
        np.testing.assert_allclose(relative_times(ns, 'ouster'), [0.0, 0.025, 0.09999], rtol=0)
        np.testing.assert_array_equal(relative_times(ns, 't'), relative_times(ns, 'ouster'))
        np.testing.assert_array_equal(relative_times(ns, 'offset_time'), ns / 1e9)
        velodyne = np.array([-0.1, -0.05, 0.0], dtype=np.float32)
        np.testing.assert_array_equal(relative_times(velodyne, 'time'), velodyne.astype(float))
        # Hesai: absolute float64 seconds; the stamp's whole seconds go first (exact to ~0.2 us)
        absolute = STAMP_NS / 1e9 + np.array([0.0, 0.05, 0.1])
        got = relative_times(absolute, 'hesai', stamp_ns=STAMP_NS)
        np.testing.assert_allclose(got, [0.0, 0.05, 0.1], atol=5e-7)
        assert got.dtype == np.float64
        assert set(FIELD_CONVENTIONS) == {'t', 'time', 'timestamp', 'offset_time'}
        assert {c.driver for c in CONVENTIONS.values()} == {'Ouster', 'Velodyne', 'Hesai', 'Livox'}
        assert relative_times(np.zeros(0, np.uint32), 't').shape == (0,)

    def test_a_wrong_convention_is_a_clear_error(self) -> None:
        ns = np.array([0, 50_000_000, 99_000_000], dtype=np.uint32)
        seconds = np.array([0.0, 0.05, 0.099], dtype=np.float32)
        with pytest.raises(TimeConventionError, match=r"Ouster 't' is uint32 ns.*float32"):
            relative_times(seconds, 'ouster')  # Velodyne seconds read as Ouster t
        with pytest.raises(TimeConventionError, match=r'Velodyne .*dtype uint32'):
            relative_times(ns, 'velodyne')  # Ouster ns read as Velodyne time
        with pytest.raises(TimeConventionError, match='look like nanoseconds'):
            relative_times(ns.astype(np.float64), 'velodyne')  # ns stored as floats
        absolute = STAMP_NS / 1e9 + seconds.astype(np.float64)
        with pytest.raises(TimeConventionError, match='seconds since the epoch'):
            relative_times(absolute, 'time')  # Hesai timestamps read as relative
        with pytest.raises(TimeConventionError, match='give stamp_ns'):
            relative_times(absolute, 'hesai')
        with pytest.raises(TimeConventionError, match='spread over more than'):
            relative_times(np.array([-0.9, 0.9]), 'time')  # two scans' worth
        with pytest.raises(TimeConventionError, match='unknown time convention'):
            relative_times(seconds, 'sick')
        with pytest.raises(TimeConventionError, match='non-finite'):
            relative_times(np.array([0.0, np.nan]), 'time')
        assert issubclass(TimeConventionError, DataError)


class TestTimesFromAzimuth:
    def test_spin_direction_and_start(self) -> None:
        az = np.radians([179.999, 90.0, 0.0, -90.0, -179.999])
        cw = times_from_azimuth(az, 0.1)  # clockwise from behind (Ouster, Velodyne)
        np.testing.assert_allclose(cw, [0.0, 0.025, 0.05, 0.075, 0.1], atol=1e-6)
        ccw = times_from_azimuth(az, 0.1, clockwise=False, start_azimuth=0.0)
        np.testing.assert_allclose(ccw, [0.05, 0.025, 0.0, 0.075, 0.05], atol=1e-6)
        points = np.stack([np.cos(az), np.sin(az), np.zeros(5)], axis=1) * 7.0
        np.testing.assert_allclose(times_from_azimuth(points, 0.1), cw, atol=1e-12)
        assert (cw >= 0).all() and (cw <= 0.1).all()
        with pytest.raises(DataError, match='period'):
            times_from_azimuth(az, 0.0)
        with pytest.raises(DataError, match='shape'):
            times_from_azimuth(np.zeros((3, 1)), 0.1)


class TestDeskew:
    def test_zero_motion_is_identity(self) -> None:
        rng = np.random.default_rng(0)
        points = rng.normal(size=(500, 4)) * 30
        times = rng.uniform(0, 0.1, 500)
        np.testing.assert_array_equal(deskew(points, times, np.zeros(6)), points[:, :3])
        np.testing.assert_array_equal(deskew(points, times, np.eye(4), period=0.1), points[:, :3])
        # no time spread: nothing moves either, whatever the motion
        T = _transform([0.0, 0.0, 0.3], [1.5, 0.1, 0.0])
        np.testing.assert_array_equal(deskew(points, np.zeros(500), T, period=0.1), points[:, :3])

    @settings(max_examples=60, deadline=None)
    @given(
        st.lists(st.floats(-3, 3), min_size=3, max_size=3),
        st.lists(st.floats(-30, 30), min_size=3, max_size=3),
        st.floats(0.02, 0.2),
        st.floats(-0.1, 0.2),
        st.integers(0, 2**31),
    )
    def test_undoes_constant_velocity_distortion(self, w, v, period, ref, seed) -> None:
        """Points measured by a sensor moving at a constant twist come back to the stamp frame."""
        twist = np.concatenate([v, w]).astype(np.float64)  # up to 30 m/s, 170 deg/s
        rng = np.random.default_rng(seed)
        world = rng.uniform(-60, 60, size=(200, 3))  # in the sensor frame at the stamp
        times = rng.uniform(0, period, 200)
        raw = np.empty_like(world)
        for i, t in enumerate(times):  # the sensor at t sees the point in its own frame then
            T = _expm(twist * t)
            raw[i] = T[:3, :3].T @ (world[i] - T[:3, 3])
        got = deskew(raw, times, twist)
        np.testing.assert_allclose(got, world, rtol=0, atol=1e-9)
        # the same motion as a 4x4 over the period, and another reference time
        T_period = _expm(twist * period)
        np.testing.assert_allclose(deskew(raw, times, T_period, period=period), world, atol=1e-9)
        at_ref = deskew(raw, times, twist, reference_time=ref)
        T_ref = _expm(twist * ref)
        np.testing.assert_allclose(at_ref, (world - T_ref[:3, 3]) @ T_ref[:3, :3], atol=1e-9)
        # float32 input (what a driver writes): float32 rounding, nothing more
        got32 = deskew(raw.astype(np.float32), times, twist)
        np.testing.assert_allclose(got32, world, rtol=0, atol=6e-7 * 120 * 4)

    @settings(max_examples=80, deadline=None)
    @given(
        st.lists(st.floats(-1, 1), min_size=3, max_size=3),
        st.floats(0, np.pi),
        st.lists(st.floats(-20, 20), min_size=3, max_size=3),
    )
    def test_log_exp_round_trip(self, axis, angle, translation) -> None:
        axis = np.asarray(axis)
        if np.linalg.norm(axis) < 1e-3:
            axis = np.array([0.0, 0.0, 1.0])
        T = _transform(axis / np.linalg.norm(axis) * angle, translation)
        twist = motion_twist(T, 0.1)
        np.testing.assert_allclose(pose_at(twist, 0.1), T, atol=1e-12)
        np.testing.assert_allclose(pose_at(T, [0.1], period=0.1)[0], T, atol=1e-12)
        np.testing.assert_allclose(_expm(twist * 0.1), T, atol=1e-10)
        half = pose_at(T, 0.05, period=0.1)
        np.testing.assert_allclose(half @ half, T, atol=1e-12)

    def test_rejects_bad_input(self) -> None:
        points = np.zeros((4, 3))
        with pytest.raises(DataError, match='period'):
            deskew(points, np.zeros(4), np.eye(4))
        skewed = np.eye(4)
        skewed[0, 1] = 0.1
        with pytest.raises(DataError, match='rigid'):
            deskew(points, np.zeros(4), skewed, period=0.1)
        with pytest.raises(DataError, match=r'times must be \(4,\)'):
            deskew(points, np.zeros(3), np.zeros(6))
        with pytest.raises(DataError, match='finite'):
            deskew(points, np.full(4, np.nan), np.zeros(6))
        with pytest.raises(DataError, match='twist'):
            deskew(points, np.zeros(4), np.zeros(5))
        with pytest.raises(DataError, match=r'\(N, 3\+\)'):
            deskew(np.zeros((4, 2)), np.zeros(4), np.zeros(6))


@pytest.fixture(scope='module')
def straight_vlp16(tmp_path_factory: pytest.TempPathFactory):
    """A VLP-16 driving straight at 15 m/s (a constant twist), rolling: a pose file trajectory."""
    from relato_lab.data.kitti import write_poses
    from relato_lab.data.synth import KITTI_TR, SceneSimulator, sensor_model

    # camera-0 poses at 10 Hz of a sensor going straight ahead (velodyne x) 1.5 m per scan
    velo = np.tile(np.eye(4), (8, 1, 1))
    velo[:, 0, 3] = 1.5 * np.arange(8)
    path = tmp_path_factory.mktemp('poses') / 'straight.txt'
    write_poses(path, KITTI_TR @ velo @ np.linalg.inv(KITTI_TR))
    sensor = sensor_model('vlp16', threads=1)
    return SceneSimulator(seed=3, trajectory=path, frames=6, sensor=sensor, rolling=True)


def test_deskewing_a_simulated_rolling_scan_with_its_true_motion(straight_vlp16) -> None:
    """The simulator's rolling scan, deskewed with its true motion, is the scan a sensor frozen
    at the stamp would give of the same surface points; it lies on the surfaces it sees."""
    from scipy.spatial import cKDTree

    sim, k = straight_vlp16, 2
    raw, times = sim.scan_with_times(k)
    assert times.dtype == np.float32 and times.shape == (len(raw),)
    assert 0.0 <= times.min() and times.max() < sim.sensor.period
    # the sidecar time is the azimuth's (clockwise from behind): a driver without times agrees
    from_azimuth = times_from_azimuth(raw, sim.sensor.period)
    gap = np.abs(from_azimuth - times)
    assert np.mean(np.minimum(gap, sim.sensor.period - gap) < 1e-6) == 1.0
    motion = sim.relative(k, k + 1)  # 1.5 m straight ahead in 0.1 s
    np.testing.assert_allclose(motion[:3, 3], [1.5, 0, 0], atol=1e-6)
    truth_poses = sim.motion_during(k, times.astype(np.float64))
    truth = np.einsum('nij,nj->ni', truth_poses[:, :3, :3], raw[:, :3].astype(np.float64))
    truth += truth_poses[:, :3, 3]
    distortion = np.linalg.norm(raw[:, :3] - truth, axis=1)
    assert 0.5 < distortion.mean() < 1.0 and distortion.max() > 1.4  # up to 1.5 m at 15 m/s
    fixed = deskew(raw, times, motion, period=sim.sensor.period)
    # float32 rounding of the times (<= 4e-9 s: 6e-8 m) and of the poses: nothing else
    np.testing.assert_allclose(fixed, truth, rtol=0, atol=2e-6)

    # against the surfaces as a dense noise-free sensor frozen at the stamp sees them (points
    # seen past occluders only from later poses stay off them: the 99th percentile is not used)
    from relato_lab.data.sensors import LidarModel

    dense = LidarModel(
        elevations_deg=tuple(np.linspace(16, -16, 161).tolist()),
        azimuth_steps=3600,
        range_noise=0.0,
        dropout=0.0,
        min_range=0.3,
        threads=1,
        name='dense',
    )
    reference = sim.scene.scan(sim.poses[k], dense, np.random.default_rng(0))
    tree = cKDTree(reference[:, :3])
    before = tree.query(raw[:, :3])[0]
    after = tree.query(fixed)[0]
    static = tree.query(sim.scan_at(sim.poses[k], key=k)[:, :3])[0]  # same noise, no motion
    assert np.percentile(before, 90) > 0.5  # facades across the road, poles, cars: shifted
    assert np.percentile(after, 90) < 0.25 * np.percentile(before, 90)
    assert np.percentile(after, 90) < 2 * np.percentile(static, 90)
    assert np.median(after) < 2 * np.median(static)

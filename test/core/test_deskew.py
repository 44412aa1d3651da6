"""Driver time conventions (relato_core.point_times), azimuth times, constant-velocity deskewing
(relato_core.stages.deskew)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from relato_core.errors import DataError
from relato_core.geometry.se3 import se3_exp, se3_log
from relato_core.point_times import (
    CONVENTIONS,
    TIME_FIELDS,
    field_of,
    times_from_azimuth,
    to_field,
    to_seconds,
)
from relato_core.stages.deskew import deskew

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
    def test_each_driver_reads_and_writes_its_field(self) -> None:
        ns = np.array([0, 25_000_000, 99_990_000], dtype=np.uint32)
        np.testing.assert_allclose(to_seconds(ns, 't'), [0.0, 0.025, 0.09999], rtol=0)
        np.testing.assert_array_equal(to_seconds(ns, 't'), to_seconds(ns, 'ouster'))
        np.testing.assert_array_equal(to_seconds(ns, 'offset_time'), ns / 1e9)
        velodyne = np.array([-0.1, -0.05, 0.0], dtype=np.float32)
        np.testing.assert_array_equal(to_seconds(velodyne, 'time'), velodyne.astype(float))
        # Hesai: absolute float64 seconds; the stamp's whole seconds go first (exact to ~0.2 us)
        absolute = STAMP_NS / 1e9 + np.array([0.0, 0.05, 0.1])
        got = to_seconds(absolute, 'timestamp', STAMP_NS)
        np.testing.assert_allclose(got, [0.0, 0.05, 0.1], atol=5e-7)
        assert got.dtype == np.float64
        assert list(TIME_FIELDS) == ['t', 'time', 'timestamp', 'offset_time']
        assert {c.driver for c in CONVENTIONS.values()} == {'Ouster', 'Velodyne', 'Hesai', 'Livox'}
        assert to_seconds(np.zeros(0, np.uint32), 't').shape == (0,)
        times = np.linspace(0.0, 0.0999, 7)
        for driver, conv in CONVENTIONS.items():
            assert field_of(driver) == conv.field
            raw = to_field(times, conv.field, STAMP_NS)
            assert raw.dtype.kind in conv.kinds and raw.dtype.str == conv.dtype
            tol = {'t': 5e-10, 'offset_time': 5e-10, 'time': 1e-8, 'timestamp': 5e-7}
            np.testing.assert_allclose(
                to_seconds(raw, conv.field, STAMP_NS), times, atol=tol[conv.field], rtol=0
            )

    def test_what_a_field_cannot_hold_is_refused(self) -> None:
        with pytest.raises(DataError, match=r'Ouster t counts .*\[0, 4.29\) s'):
            to_field(np.array([-0.01, 0.05]), 't')  # before the scan start
        with pytest.raises(DataError, match='unknown time field'):
            to_seconds(np.zeros(3), 'sick')
        with pytest.raises(DataError, match='unknown driver'):
            field_of('sick')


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
        # no time spread: nothing moves either, whatever the motion
        twist = se3_log(_transform([0.0, 0.0, 0.3], [1.5, 0.1, 0.0])) / 0.1
        np.testing.assert_array_equal(deskew(points, np.zeros(500), twist), points[:, :3])

    @settings(max_examples=60, deadline=None)
    @given(
        st.lists(st.floats(-3, 3), min_size=3, max_size=3),
        st.lists(st.floats(-30, 30), min_size=3, max_size=3),
        st.floats(0.02, 0.2),
        st.integers(0, 2**31),
    )
    def test_undoes_constant_velocity_distortion(self, w, v, period, seed) -> None:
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
        # the same motion as the log of the 4x4 over the period (at most 1.04 rad: no wrap)
        from_pose = se3_log(_expm(twist * period)) / period
        np.testing.assert_allclose(deskew(raw, times, from_pose), world, atol=1e-9)
        # float32 input (what a driver writes): float32 rounding, nothing more
        got32 = deskew(raw.astype(np.float32), times, twist)
        np.testing.assert_allclose(got32, world, rtol=0, atol=6e-7 * 120 * 4)

    @settings(max_examples=80, deadline=None)
    @given(
        st.lists(st.floats(-1, 1), min_size=3, max_size=3),
        st.floats(0, 3.1),
        st.lists(st.floats(-20, 20), min_size=3, max_size=3),
        st.floats(0.0, 0.1),
    )
    def test_points_move_as_the_pose_exp_gives(self, axis, angle, translation, t) -> None:
        """se3_exp_points (per point, with its series) is se3_exp applied to each point."""
        axis = np.asarray(axis)
        if np.linalg.norm(axis) < 1e-3:
            axis = np.array([0.0, 0.0, 1.0])
        T = _transform(axis / np.linalg.norm(axis) * angle, translation)
        twist = se3_log(T) / 0.1
        np.testing.assert_allclose(se3_exp(twist * 0.1), T, atol=1e-10)
        np.testing.assert_allclose(_expm(twist * 0.1), T, atol=1e-10)
        points = np.random.default_rng(0).normal(size=(50, 3)) * 20
        times = np.full(50, t)
        pose = se3_exp(twist * t)
        want = points @ pose[:3, :3].T + pose[:3, 3]
        np.testing.assert_allclose(deskew(points, times, twist), want, atol=1e-9)

    @pytest.mark.parametrize(
        'angle', [0.0, 1e-12, 1e-9, 1e-8, 1.5e-8, 1e-7, 1e-5, 1e-3, 0.1, 1.0, 3.1]
    )
    def test_log_and_exp_are_inverse_to_rounding_at_every_angle(self, angle: float) -> None:
        """Below ~1e-5 rad the arccos of the trace and the closed forms' cancellations left
        exp(log(T)) 1e-9..1e-7 m off (a hypothesis case found it at 1e-8 rad)."""
        rng = np.random.default_rng(3)
        for _ in range(20):
            axis = rng.normal(size=3)
            T = _transform(axis / np.linalg.norm(axis) * angle, rng.uniform(-20, 20, 3))
            np.testing.assert_allclose(se3_exp(se3_log(T)), T, rtol=0, atol=1e-13)

    def test_rejects_bad_input(self) -> None:
        points = np.zeros((4, 3))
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
    fixed = deskew(raw, times, se3_log(motion) / sim.sensor.period)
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


class TestCompensator:
    """The motion compensation stage as the odometry uses it (relato_core.stages.deskew)."""

    def _scan(self, n: int = 1000) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(1)
        return rng.uniform(-30, 30, size=(n, 3)), np.sort(rng.uniform(0.0, 0.1, n))

    def test_chosen_by_config_and_declares_its_section(self) -> None:
        from relato_core.config import RelatoConfig
        from relato_core.stages import COMPENSATORS, get_compensator

        on = get_compensator(RelatoConfig())
        off = get_compensator(RelatoConfig().replace('deskew', enabled=False))
        assert type(on) is COMPENSATORS['constant_velocity']
        assert type(off) is COMPENSATORS['none']
        assert on.sections == off.sections == ('deskew',)
        points, times = self._scan()
        twist = np.array([15.0, 0.0, 0.0, 0.0, 0.0, 0.5])
        moved = on.first(points, times, twist)
        assert moved.deskewed and moved.twist is twist and moved.raw.points is points
        np.testing.assert_array_equal(moved.points, deskew(points, times, twist))
        kept = off.first(points, times, twist)
        assert not kept.deskewed and kept.points is points and not kept.reason
        assert on.counts == {'deskewed': 1, 'deskew_skipped': 0}
        assert off.counts == {'deskewed': 0, 'deskew_skipped': 0}
        # no motion known: nothing to do, nothing to warn about
        assert not on.first(points, times, None).deskewed and not on.last.reason

    def test_bad_times_are_refused_and_counted_once_per_scan(self) -> None:
        from relato_core.config import DeskewConfig
        from relato_core.stages.deskew import ConstantVelocity

        comp = ConstantVelocity(DeskewConfig())
        points, times = self._scan()
        twist = np.array([15.0, 0.0, 0.0, 0.0, 0.0, 0.5])
        out = comp.first(points, times * 1e9, twist)  # nanoseconds read as seconds
        assert not out.deskewed and 'wrong unit' in out.reason and out.points is points
        calls = []
        again = comp(out.raw, twist)  # the odometry's second attempt: refused again
        assert not again.deskewed
        assert comp.converge(out.raw, again, None, lambda p, w: calls.append(p), 10) is None
        assert calls == [] and comp.counts == {'deskewed': 0, 'deskew_skipped': 1}

    @pytest.mark.parametrize('scale', [1e-3, 0.0])
    def test_times_too_short_for_a_turn_are_refused(self, scale: float) -> None:
        """Microseconds in a nanosecond field (a 0.1 ms sweep) or one time for every point:
        compensating would change nothing and count the scan as deskewed."""
        from relato_core.config import DeskewConfig
        from relato_core.stages.deskew import ConstantVelocity

        comp = ConstantVelocity(DeskewConfig())
        points, times = self._scan()
        twist = np.array([15.0, 0.0, 0.0, 0.0, 0.0, 0.5])
        out = comp.first(points, times * scale, twist)
        assert not out.deskewed and 'a full turn' in out.reason and out.points is points
        assert comp.counts == {'deskewed': 0, 'deskew_skipped': 1}
        # the same short span over a sector (a solid-state or cropped scan) is taken as it is
        sector = points[np.abs(np.arctan2(points[:, 1], points[:, 0])) < 1.0]
        short = np.linspace(0.0, 1e-4, len(sector))
        assert ConstantVelocity(DeskewConfig()).first(sector, short, twist).deskewed

    def test_a_large_scan_with_times_is_thinned_alike_in_every_ring(self) -> None:
        from relato_core.config import DeskewConfig
        from relato_core.stages.deskew import ConstantVelocity

        points, times = self._scan(1000)
        out = ConstantVelocity(DeskewConfig(max_points=300)).first(points, times, None)
        np.testing.assert_array_equal(out.raw.points, points[::4])
        np.testing.assert_array_equal(out.raw.times, times[::4])
        untouched = ConstantVelocity(DeskewConfig(max_points=300)).first(points, None, None)
        assert untouched.raw.points is points

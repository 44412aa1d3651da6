"""Deskewing against the exact truth of a simulated rolling drive that turns, brakes and speeds
up, with a bound tight enough that a half-right deskew fails it.

The simulator writes every point in the sensor frame at its own firing time and knows the sensor
pose at that time (``SceneSimulator.motion_during``), so the exact deskewed scan is
``motion_during(k, t_i) @ p_i``, point by point. Two levels:

* ``relato_core.stages.deskew.deskew`` with the true motion over the scan (as a twist: the
  SE(3) log of the sweep's motion over its period): all that is left is the
  constant-velocity model's own error (the drive accelerates at 1.5 m/s^2 and turns at up to
  76 deg/s): under 1 mm per metre of range (measured 0.39 mm/m at most).
* The tracker (``TrackingOdometry``, the facade the node drives) with the motion it estimates
  itself: median under 3 cm, 95th percentile under 10 cm per scan (measured at most 2.1 cm and
  7 cm, in the first scans; then 0.3-1 cm and 1.5-2.5 cm).

Each bound is then shown to have power: half the motion, the motion spread over twice the
interval, times off by half a sweep, the motion reversed, and the tracker run with the azimuth's
period doubled all fail the same bound (by 10x and more), as does no deskew at all.
"""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.config import DeskewConfig, RelatoConfig
from relato_core.geometry.se3 import se3_log
from relato_core.odometry import Status, TrackingOdometry, global_config
from relato_core.registrar import Registrar
from relato_core.stages.deskew import deskew
from relato_lab.data.sensors import sensor_model
from relato_lab.data.synth import SceneSimulator

_HZ = 10.0
_PERIOD = 0.1  # s: one revolution of the simulated VLP-16
# Seed 1 at 15 m/s: frames 0-11 turn at -76..-67 deg/s while braking at 1.5 m/s^2, frames 13-19
# turn at -21 deg/s while speeding up at 1.5 m/s^2 (frame 12 changes its turn rate mid-sweep:
# no constant velocity describes it, it is left out).
_TURN_BRAKING, _TURN_SPEEDING = 3, 16
_TRACKED = 10  # frames 0..9 through the tracker

# The bounds, metres (see the module docstring for what was measured).
_PER_METRE = 1e-3  # the deskew function with the true motion: error / range
_MEDIAN, _P95 = 0.03, 0.10  # the tracker


def motion_twist(T: np.ndarray, period: float) -> np.ndarray:
    """The constant body twist that moves by ``T`` in ``period`` s."""
    return se3_log(T) / period


@pytest.fixture(scope='module')
def sim() -> SceneSimulator:
    return SceneSimulator(1, 'drive', 20, _HZ, 15.0, 0.0, sensor_model('vlp16'), rolling=True)


def exact(sim: SceneSimulator, k: int, xyz: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Every point of scan ``k`` in the sensor frame at its stamp, from the true poses."""
    M = sim.motion_during(k, times.astype(np.float64))
    return np.einsum('nij,nj->ni', M[:, :3, :3], xyz) + M[:, :3, 3]


def per_metre(points: np.ndarray, truth: np.ndarray) -> float:
    """The largest error per metre of range (rotation errors grow with range)."""
    err = np.linalg.norm(points - truth, axis=1)
    return float((err / np.maximum(np.linalg.norm(truth, axis=1), 1.0)).max())


def tracker_errors(points: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    err = np.linalg.norm(points - truth, axis=1)
    return float(np.median(err)), float(np.percentile(err, 95))


@pytest.fixture(scope='module', params=[_TURN_BRAKING, _TURN_SPEEDING], ids=['brake', 'speed'])
def scan(request, sim) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scan ``k`` (xyz, times), its exact deskewed points and the true motion over the sweep."""
    k = request.param
    raw, times = sim.scan_with_times(k)
    xyz = raw[:, :3].astype(np.float64)
    return (
        xyz,
        times.astype(np.float64),
        exact(sim, k, xyz, times),
        sim.motion_during(k, np.array([_PERIOD]))[0],
    )


def test_the_true_motion_deskews_to_the_truth(scan) -> None:
    xyz, times, truth, T = scan
    assert per_metre(deskew(xyz, times, motion_twist(T, _PERIOD)), truth) < _PER_METRE


@pytest.mark.parametrize(
    'wrong',
    [
        lambda x, t, T: deskew(x, t, 0.5 * motion_twist(T, _PERIOD)),  # half strength
        lambda x, t, T: deskew(x, t, motion_twist(T, 2 * _PERIOD)),  # over twice the time
        lambda x, t, T: deskew(x, t - 0.5 * _PERIOD, motion_twist(T, _PERIOD)),  # times off
        lambda x, t, T: deskew(x, t, -motion_twist(T, _PERIOD)),  # the wrong way round
        lambda x, t, T: x,  # no deskew
    ],
    ids=['half', 'twice-the-interval', 'shifted-times', 'reversed', 'none'],
)
def test_a_half_right_deskew_fails_the_bound(scan, wrong) -> None:
    xyz, times, truth, T = scan
    assert per_metre(wrong(xyz, times, T), truth) > 10 * _PER_METRE


def _track(sim: SceneSimulator, deskew_cfg: DeskewConfig, with_times: bool) -> list:
    """Per tracked scan after the first: (median, p95) of the tracker's deskewed points."""
    registrar = Registrar(global_config(RelatoConfig().replace('pipeline', coarse='fpfh')))
    cfg = RelatoConfig()
    odo = TrackingOdometry(registrar, cfg.node, config=cfg.tracking, deskew=deskew_cfg)
    out = []
    try:
        for k in range(_TRACKED):
            raw, times = sim.scan_with_times(k)
            update = odo.process(
                raw, int(k * 1e9 / _HZ), 'velodyne', times if with_times else None
            )
            assert update.status in (Status.FIRST, Status.OK), update.reason
            if k == 0:
                continue
            done = odo.last_deskew
            assert done.deskewed and len(done.points) == len(raw), done.reason
            out.append(tracker_errors(done.points, exact(sim, k, raw[:, :3], times)))
    finally:
        odo.close()
    return out


def test_the_tracker_deskews_to_the_truth(sim) -> None:
    errors = _track(sim, DeskewConfig(), with_times=True)
    for k, (median, p95) in enumerate(errors, 1):
        assert median < _MEDIAN and p95 < _P95, (k, median, p95)
    for k in (1, _TRACKED // 2, _TRACKED - 1):  # the same bound's power: half the true motion
        raw, times = sim.scan_with_times(k)
        half = 0.5 * motion_twist(sim.motion_during(k, np.array([_PERIOD]))[0], _PERIOD)
        xyz = raw[:, :3].astype(np.float64)
        median, _ = tracker_errors(deskew(xyz, times, half), exact(sim, k, xyz, times))
        assert median > 3 * _MEDIAN, (k, median)


def test_the_tracker_with_a_wrong_sweep_period_fails_the_bound(sim) -> None:
    """Times from the azimuth over twice the real period: every point's time doubled."""
    errors = _track(sim, DeskewConfig(source='azimuth', azimuth_period=2 * _PERIOD), False)
    assert all(median > 3 * _MEDIAN for median, _ in errors), errors
    # the right period, the same source, passes (the azimuth is not what fails)
    right = _track(sim, DeskewConfig(source='azimuth', azimuth_period=_PERIOD), False)
    assert all(m < _MEDIAN and p < _P95 for m, p in right), right

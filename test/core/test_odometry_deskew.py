"""Deskewing in the odometry on a simulated rolling VLP-16 drive (exact poses at the stamps)."""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.config import DeskewConfig, RelatoConfig
from relato_core.geometry import transform_errors
from relato_core.odometry import Status, TrackingOdometry, global_config
from relato_core.registrar import Registrar
from relato_lab.data.sensors import sensor_model
from relato_lab.data.synth import SceneSimulator

_FRAMES = 12
_HZ = 10.0


@pytest.fixture(scope='module')
def drive() -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """A 15 m/s drive with a turn (-130 deg over 3 s at seed 1), rolling VLP-16 scans."""
    sim = SceneSimulator(1, 'drive', _FRAMES, _HZ, 15.0, 0.0, sensor_model('vlp16'),
                         rolling=True)  # fmt: skip
    scans, times = zip(*(sim.scan_with_times(k) for k in range(_FRAMES)), strict=True)
    return list(scans), list(times), sim.poses


@pytest.fixture(scope='module')
def registrar() -> Registrar:
    return Registrar(global_config(RelatoConfig().replace('pipeline', coarse='fpfh')))


def _run(registrar, scans, times, deskew: DeskewConfig) -> tuple[list, TrackingOdometry]:
    cfg = RelatoConfig()
    odo = TrackingOdometry(registrar, cfg.node, config=cfg.tracking, deskew=deskew)
    try:
        updates = [odo.process(s, int(k * 1e9 / _HZ), 'velodyne', t)
                   for k, (s, t) in enumerate(zip(scans, times, strict=True))]  # fmt: skip
    finally:
        odo.close()
    return updates, odo


def _per_scan_te(updates, poses) -> np.ndarray:
    out = []
    for k in range(1, len(updates)):
        gt = np.linalg.inv(poses[k - 1]) @ poses[k]
        est = np.linalg.inv(updates[k - 1].pose) @ updates[k].pose
        out.append(transform_errors(est, gt)[1])
    return np.array(out)


def test_deskew_on_beats_off_against_the_exact_poses(drive, registrar) -> None:
    scans, times, poses = drive
    on, odo_on = _run(registrar, scans, times, DeskewConfig())
    off, odo_off = _run(registrar, scans, times, DeskewConfig(enabled=False))
    for u in (*on, *off):
        assert u.status in (Status.FIRST, Status.OK), u.reason
    assert odo_on.counts['deskewed'] == _FRAMES - 1  # all but the first (deskewed later)
    assert odo_off.counts['deskewed'] == 0
    te_on, te_off = _per_scan_te(on, poses), _per_scan_te(off, poses)
    # measured: mean 0.015 m on, 0.030 m off (the undeskewed scans bend in the turn)
    assert te_on.mean() < 0.75 * te_off.mean(), (te_on, te_off)


def test_without_times_or_off_nothing_changes(drive, registrar) -> None:
    scans, _, _ = drive
    none = [None] * 5
    plain, odo = _run(registrar, scans[:5], none, DeskewConfig())
    off, _ = _run(registrar, scans[:5], none, DeskewConfig(enabled=False))
    assert odo.counts['deskewed'] == 0 and odo.counts['deskew_skipped'] == 0
    for a, b in zip(plain, off, strict=True):
        assert a.status is b.status
        # to float rounding (7e-9 seen): the registrar's stages take one or two threads by the
        # host's load, as in test_bad_times_leave_the_scan_as_it_is
        np.testing.assert_allclose(a.pose, b.pose, rtol=0.0, atol=1e-6)


@pytest.mark.parametrize(
    'bad',
    [
        lambda t: np.where(np.arange(len(t)) == 7, np.nan, t),  # a NaN
        lambda t: t * 1e9,  # nanoseconds read as seconds: a span of 1e8 s
        lambda t: t[:-1],  # one time short
        lambda t: t + 5.0,  # 5 s after the stamp
    ],
    ids=['nan', 'unit', 'length', 'offset'],
)
def test_bad_times_leave_the_scan_as_it_is(drive, registrar, bad) -> None:
    scans, times, _ = drive
    n = 4
    broken = [bad(t.astype(np.float64)) for t in times[:n]]
    got, odo = _run(registrar, scans[:n], broken, DeskewConfig())
    ref, _ = _run(registrar, scans[:n], [None] * n, DeskewConfig())
    assert odo.counts['deskewed'] == 0
    assert odo.counts['deskew_skipped'] == n - 1  # the first scan has no motion to use
    assert 'not deskewed' in odo.last_deskew.reason
    for a, b in zip(got, ref, strict=True):
        assert a.status is b.status
        # to float rounding: the registrar's stages take one or two threads by the host's load
        np.testing.assert_allclose(a.pose, b.pose, rtol=0.0, atol=1e-6)


def test_source_field_says_when_the_cloud_has_no_times(drive, registrar) -> None:
    scans, _, _ = drive
    _, odo = _run(registrar, scans[:3], [None] * 3, DeskewConfig(source='field'))
    assert odo.counts['deskew_skipped'] == 2
    assert 'no per-point time field' in odo.last_deskew.reason


def test_azimuth_times_deskew_a_cloud_without_a_field(drive, registrar) -> None:
    scans, times, poses = drive
    # the simulated VLP-16 starts its revolution behind the sensor and turns clockwise
    az, odo = _run(registrar, scans, [None] * _FRAMES, DeskewConfig(source='azimuth'))
    field, _ = _run(registrar, scans, times, DeskewConfig())
    assert odo.counts['deskewed'] == _FRAMES - 1
    te_az, te_field = _per_scan_te(az, poses), _per_scan_te(field, poses)
    assert abs(te_az.mean() - te_field.mean()) < 0.2 * te_field.mean(), (te_az, te_field)

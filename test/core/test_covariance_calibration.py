"""The published covariance is consistent on a simulated drive (exact ground truth).

NEES ``e^T C^-1 e`` of the relative poses (``e = log(T_true^-1 T_est)``, the source-frame
perturbation the covariance is for) has mean 6 for a consistent 6-DOF estimate. The factor
``verify.covariance_scale`` comes from ``tools/calibrate_covariance.py`` on the seed-0 and -1
drives; this checks it at 10 Hz (the most over-confident rate) on another scene (seed 2), with a
generous band: the raw ``s^2 H^-1`` (over-confident ~5-10x) fails it.
"""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.config import RelatoConfig
from relato_core.registrar import Registrar
from relato_lab.consistency import CHI2_6_BAND, CHI2_6_MEDIAN, nees


@pytest.fixture(scope='module')
def drive() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    from relato_lab.data.synth import SceneSimulator

    sim = SceneSimulator(seed=2, trajectory='drive', frames=12, hz=10.0)
    scans = [sim.scan(k)[:, :3].astype(np.float64) for k in range(12)]
    return [(scans[k + 1], scans[k], sim.relative(k, k + 1)) for k in range(11)]


def _nees(drive, scale: float | None) -> np.ndarray:
    cfg = RelatoConfig().replace('pipeline', coarse='none', threads=1)  # GICP from identity
    if scale is not None:
        cfg = cfg.replace('verify', covariance_scale=scale)
    registrar = Registrar(cfg)
    values = []
    for source, target, T_true in drive:
        result = registrar.register(source, target)
        assert result.success, result.message
        values.append(nees(result.transform, T_true, result.covariance))
    return np.array(values)


def test_nees_of_a_known_error():
    """One translation error of 2 sigma along x: NEES 4; a rotation the same way."""
    C = np.diag([0.01**2] * 3 + [0.001**2] * 3)
    T = np.eye(4)
    T[0, 3] = 0.02
    assert np.isclose(nees(T, np.eye(4), C), 4.0)
    from relato_core.geometry.transforms import rot_z

    assert np.isclose(nees(rot_z(0.003), np.eye(4), C), 9.0)
    assert CHI2_6_BAND[0] < CHI2_6_MEDIAN < 6.0 < CHI2_6_BAND[1]


@pytest.mark.slow  # ~15 s: a simulated street and 11 registrations
def test_nees_on_a_simulated_drive_is_consistent(drive):
    """The factor is the 10 Hz median of the seed-0 and -1 drives; scenes spread around it (this
    one, seed 2, sits ~3x under it since the refiner ends at 0.5 m), so the band is 6/4 .. 6x3
    and the check's power is shown on covariances an order of magnitude off either way."""
    shipped = _nees(drive, None)
    band = (6.0 / 4.0, 6.0 * 3.0)
    assert band[0] < shipped.mean() < band[1], np.round(shipped, 1)
    inside = (shipped >= CHI2_6_BAND[0]) & (shipped <= CHI2_6_BAND[1])
    assert inside.mean() >= 0.6, np.round(shipped, 1)
    assert (shipped * 10.0).mean() > band[1], 'a 10x over-confident covariance passes too'
    assert (shipped / 10.0).mean() < band[0], 'a 10x under-confident covariance passes too'

"""The simulator's sensor models: datasheet tables, timing, the rings a simulated scan shows."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from relato_core.errors import DataError
from relato_lab.data.sensors import (
    HDL32E_ELEVATIONS_BY_LASER,
    HDL64E,
    SENSORS,
    VLP16_ELEVATIONS_BY_LASER,
    LidarModel,
    ouster_elevations,
    sensor_model,
)

SHARED = Path(os.environ.get('RELATO_DATA', Path(__file__).parents[3] / 'shared' / 'data'))
OUSTER_SAMPLES = SHARED / 'ouster_samples'

# name -> (beams, top deg, bottom deg, columns, vendor)
EXPECTED = {
    'hdl64': (64, 2.0, -24.9, 2083, 'velodyne'),
    'hdl32': (32, 10.67, -30.67, 2170, 'velodyne'),
    'vlp16': (16, 15.0, -15.0, 1800, 'velodyne'),
    'os0-32': (32, 45.0, -45.0, 1024, 'ouster'),
    'os1-64': (64, 22.5, -22.5, 1024, 'ouster'),
    'os1-128': (128, 22.5, -22.5, 1024, 'ouster'),
    'os2-128': (128, 11.25, -11.25, 1024, 'ouster'),
    'os1-64-gen1': (64, 16.6, -16.6, 1024, 'ouster'),
}


def test_the_table() -> None:
    assert set(EXPECTED) <= set(SENSORS)
    for name, (beams, top, bottom, columns, vendor) in EXPECTED.items():
        model = SENSORS[name]
        elev = np.asarray(model.elevations_deg)
        assert model.name == name and len(elev) == beams, name
        assert elev[0] == pytest.approx(top) and elev[-1] == pytest.approx(bottom), name
        assert (np.diff(elev) < 0).all(), name  # top first, one ring per beam
        assert model.azimuth_steps == columns and model.vendor == vendor, name
        assert 0 < model.min_range < model.max_range and model.source, name
        assert model.time_field == {'velodyne': 'time', 'ouster': 't'}[vendor]
        assert model.period == pytest.approx(0.1)
        if vendor == 'ouster':  # uniform spacing over the field of view
            np.testing.assert_allclose(np.diff(elev), (bottom - top) / (beams - 1), atol=1e-9)
    # Velodyne's per-laser tables: HDL-32E 1.33 deg apart, VLP-16 2 deg, interleaved order
    np.testing.assert_allclose(np.diff(SENSORS['hdl32'].elevations_deg), -4 / 3, atol=0.01)
    np.testing.assert_allclose(np.diff(SENSORS['vlp16'].elevations_deg), -2.0)
    assert VLP16_ELEVATIONS_BY_LASER[:4] == (-15.0, 1.0, -13.0, 3.0)
    assert HDL32E_ELEVATIONS_BY_LASER[:2] == (-30.67, -9.33)
    assert 360 / SENSORS['vlp16'].azimuth_steps == pytest.approx(0.2)  # at 10 Hz
    # today's simulator sensor is the default, unchanged
    assert SENSORS['hdl64'] == HDL64E() and isinstance(HDL64E(), LidarModel)
    assert HDL64E().num_rays == 64 * 2083


def test_lookup_overrides_and_validation() -> None:
    model = sensor_model('os1-64', azimuth_steps=2048, threads=1)
    assert model.num_rays == 64 * 2048 and model.name == 'os1-64' and model.threads == 1
    assert sensor_model('vlp16') is SENSORS['vlp16']
    with pytest.raises(DataError, match='unknown sensor'):
        sensor_model('hdl128')
    with pytest.raises(DataError, match='do not exist'):
        sensor_model('vlp16', beams=32)
    with pytest.raises(DataError, match='min_range'):
        sensor_model('vlp16', min_range=200.0)
    with pytest.raises(DataError, match='vendor'):
        sensor_model('vlp16', vendor='sick')
    below = ouster_elevations(32, 45.0, 'below-horizon')
    assert below[0] == 0.0 and below[-1] == -22.5 and len(below) == 32
    with pytest.raises(DataError, match='spacing'):
        ouster_elevations(32, 45.0, 'gradient')


def test_columns_fire_clockwise_from_behind() -> None:
    model = sensor_model('os0-32')
    phase = 0.001
    times = model.column_times(phase)
    azimuth = np.degrees(model.azimuths(phase))
    assert times.shape == (1024,) and 0 <= times.min() and times.max() < model.period
    # the column pointing backwards fires first, the one pointing forwards half a turn later
    below, above = np.flatnonzero(azimuth < 180)[-1], np.flatnonzero(azimuth > 180)[0]
    assert times[below] < 1e-3 and times[above] > model.period - 1e-3  # the scan's seam
    assert times[np.argmin(np.abs(azimuth))] == pytest.approx(0.05, abs=1e-3)
    left, right = np.argmin(np.abs(azimuth - 90)), np.argmin(np.abs(azimuth - 270))
    assert times[left] == pytest.approx(0.025, abs=1e-3)  # clockwise: left before right
    assert times[right] == pytest.approx(0.075, abs=1e-3)


@pytest.fixture(scope='module')
def simulator():
    from relato_lab.data.synth import SceneSimulator

    return SceneSimulator(seed=5, trajectory='straight', frames=3, speed=8.0)


@pytest.mark.parametrize('name', ['hdl32', 'vlp16', 'os0-32', 'os1-128', 'os2-128'])
def test_a_simulated_scan_shows_the_models_rings(simulator, name: str) -> None:
    model = sensor_model(name, azimuth_steps=512, threads=1)
    scan = simulator.scene.scan(simulator.poses[1], model, np.random.default_rng(0))
    r = np.linalg.norm(scan[:, :3], axis=1)
    assert r.min() > model.min_range and r.max() < model.max_range
    elevation = np.degrees(np.arcsin(scan[:, 2] / r))
    table = np.asarray(model.elevations_deg)
    nearest = np.abs(elevation[:, None] - table[None, :]).min(axis=1)
    assert nearest.max() < 0.01  # every point on one of the model's beams
    rings = np.unique(np.abs(elevation[:, None] - table[None, :]).argmin(axis=1))
    assert len(rings) >= 0.75 * len(table)  # the street fills most beams
    assert rings.max() == len(table) - 1  # the lowest beam sees the ground
    azimuth_step = 2 * np.pi / model.azimuth_steps
    columns = np.unique(np.round(np.arctan2(scan[:, 1], scan[:, 0]) / azimuth_step, 0))
    assert len(columns) <= model.azimuth_steps + 1


def test_models_match_the_real_ouster_samples() -> None:
    """The real scans' beam count, columns and vertical field of view (sensors.json)."""
    info_path = OUSTER_SAMPLES / 'sensors.json'
    if not info_path.is_file():
        pytest.skip(f'no Ouster samples at {OUSTER_SAMPLES}')
    info = json.loads(info_path.read_text())
    for sample, name in (
        ('OS-0-32-U1_v2.2.0_1024x10', 'os0-32'),
        ('OS-1-64_1024x10_fw20', 'os1-64-gen1'),
    ):
        real, model = info[sample], SENSORS[name]
        assert real['beams'] == len(model.elevations_deg)
        assert real['columns'] == model.azimuth_steps
        # The model is the datasheet's (uniform beams, centred on 0); a real unit's beams sit
        # off it by its calibration. What the simulator needs: beam k of the model is beam k of
        # the sensor, i.e. each real beam (uniform from alt_max to alt_min, as Ouster spaces
        # them) is nearer its own model beam than half the spacing, where the neighbour begins.
        # A tolerance from the geometry, not from these two units' offsets.
        table = np.asarray(model.elevations_deg)
        spacing = float(np.mean(-np.diff(table)))
        beams = np.linspace(real['alt_max'], real['alt_min'], real['beams'])
        assert np.abs(beams - table).max() < 0.5 * spacing, (sample, beams - table)
        assert real['vfov_deg'] == pytest.approx(table[0] - table[-1], rel=0.02)

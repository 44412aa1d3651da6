"""A real 8-beam pair: every 8th ring of real HDL-64E KITTI scans, registered at a known yaw.

KITTI's ``.bin`` scans keep the driver's order: ring after ring, each one revolution, so a ring
ends where the azimuth jumps back by a full turn (``tools/bench_sparse.py`` and the simulator
thin a model the same way: every 8th of its beams). Rings 0, 8, ..., 56 of 64 leave 8 beams
~3.3 deg apart (~15k points a scan), as sparse as the sparse sensors the verify gates are for.

The pair is registered by ``Registrar()`` with its defaults (the shipped network), the source
turned by 90 and 180 deg about z; truth: the dense ICP reference (``reference_pairs_icp.txt``,
good to a few cm and ~0.1 deg) composed with the turn. Measured: 0.2-0.34 deg, 2-4 cm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from relato_core.config import RelatoConfig
from relato_core.geometry import transform_errors
from relato_core.geometry.transforms import rot_z
from relato_core.registrar import Registrar
from relato_lab.data.kitti import KittiSequence

_MIN_RING = 200  # points: an azimuth jump sooner than this is jitter at the seam, not a new ring


def rings(xyz: np.ndarray) -> np.ndarray:
    """``(N,)`` ring index of each point of a KITTI scan, from its order (0: the top ring)."""
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    jumps = np.nonzero(np.diff(azimuth) < -np.pi)[0] + 1
    starts = [0]
    for j in jumps:
        if j - starts[-1] >= _MIN_RING:
            starts.append(int(j))
    ring = np.zeros(len(xyz), dtype=np.int64)
    ring[starts[1:]] = 1
    return np.cumsum(ring)


def eight_beams(xyz: np.ndarray) -> np.ndarray:
    ring = rings(xyz)
    return xyz[(ring % 8 == 0) & (ring < 64)]


@pytest.fixture(scope='module')
def seq(kitti00_seq: Path) -> KittiSequence:
    return KittiSequence(kitti00_seq)


def test_the_rings_of_a_real_scan(seq) -> None:
    """64 rings (and the first ring's tail after the seam), elevation falling ring by ring."""
    xyz = seq.scan(0)[:, :3].astype(np.float64)
    ring = rings(xyz)
    assert ring.max() + 1 in (64, 65)
    elevation = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    median = np.array([np.median(elevation[ring == r]) for r in range(64)])
    assert (np.diff(median) < 0.05).all(), median  # top to bottom (0.1 deg rounding noise)
    assert median[0] > 1.5 and median[-1] < -22.0  # HDL-64E: +2 .. -24.9 deg
    kept = np.unique(np.round(median[::8]))
    assert len(kept) == 8 and np.diff(median[::8]).max() < -2.0  # 8 beams, > 2 deg apart


@pytest.mark.parametrize(('i', 'j'), [(0, 5), (5, 10)])
@pytest.mark.parametrize('yaw_deg', [90.0, 180.0])
def test_an_8_beam_pair_registers_at_a_known_yaw(seq, i: int, j: int, yaw_deg: float) -> None:
    ref = {(a, b): T for a, b, T, _, _ in seq.reference_pairs()}
    target = eight_beams(seq.scan(i)[:, :3].astype(np.float64))
    source = eight_beams(seq.scan(j)[:, :3].astype(np.float64))
    assert 10_000 < len(source) < 25_000 and 10_000 < len(target) < 25_000
    turn = rot_z(np.radians(yaw_deg))
    result = Registrar(RelatoConfig()).register(source @ turn[:3, :3].T, target)
    truth = ref[(i, j)] @ np.linalg.inv(turn)  # the source turned: Rz(yaw) p
    re, te = transform_errors(result.transform, truth)
    assert result.success, result.message
    assert re < 1.0 and te < 0.2, (re, te)

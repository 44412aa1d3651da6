"""The peers: each one registers a real KITTI pair behind the shared interface."""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.errors import ConfigError, DataError
from relato_core.geometry import rot_z, transform_errors, voxel_downsample
from relato_core.protocol import RegistrationResult
from relato_lab.data.kitti import KittiSequence
from relato_lab.methods import PEERS, make_method
from relato_lab.peers import inlier_score


@pytest.fixture(scope='module')
def pair(kitti00_seq):
    """Scans 0 and 1 on a 0.2 m grid within 40 m (fast), with the reference ``T_0_1``."""
    seq = KittiSequence(kitti00_seq)
    ref = {(i, j): T for i, j, T, _f, _r in seq.reference_pairs()}
    clouds = []
    for frame in (1, 0):
        xyz = seq.scan(frame)[:, :3]
        xyz = xyz[np.linalg.norm(xyz, axis=1) < 40.0]
        clouds.append(voxel_downsample(xyz, 0.2))
    return clouds[0], clouds[1], ref[(0, 1)]


@pytest.mark.data
@pytest.mark.parametrize('name', PEERS)
def test_peer_registers_a_real_pair(name, pair):
    source, target, gt = pair
    res = make_method(name).register(source, target)
    assert isinstance(res, RegistrationResult)
    assert res.transform.shape == (4, 4) and res.transform.dtype == np.float64
    re, te = transform_errors(res.transform, gt)
    assert re < 1.0 and te < 0.3, (name, re, te)
    assert res.success and res.fitness > 0.5 and res.inlier_rmse < 0.25
    assert res.timings['total'] > 0.0


@pytest.mark.data
@pytest.mark.parametrize('name', ['fpfh_ransac'])
def test_global_peer_survives_a_large_yaw(name, pair):
    source, target, gt = pair
    R = rot_z(np.deg2rad(135.0))
    rotated = source @ R[:3, :3].T
    res = make_method(name).register(rotated, target)
    re, te = transform_errors(res.transform, gt @ np.linalg.inv(R))
    assert re < 1.0 and te < 0.3


def test_inlier_score_counts_within_distance():
    target = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    source = np.array([[0.1, 0.0, 0.0], [5.0, 0.0, 0.0]])
    fit, rmse = inlier_score(source, target, np.eye(4), 0.3)
    assert fit == pytest.approx(0.5) and rmse == pytest.approx(0.1)
    assert inlier_score(source, target, np.eye(4), 0.01) == (0.0, float('inf'))


def test_unknown_peer_and_bad_clouds_raise():
    with pytest.raises(ConfigError, match='unknown method'):
        make_method('teaser')
    with pytest.raises(DataError, match=r'\(N, 3\+\)'):
        make_method('icp').register(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(DataError, match='at least 3 valid points'):
        make_method('icp').register(np.full((5, 3), np.nan), np.ones((5, 3)))

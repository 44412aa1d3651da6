"""The ground plane under the sensor and the network's ground-free input (preprocess.ground)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from relato_core.config import PreprocessConfig, RelatoConfig
from relato_core.errors import ConfigError
from relato_core.geometry.ground import ground_mask, ground_plane
from relato_core.preprocess import preprocess


def street(
    seed: int = 0, height: float = 1.73, tilt_deg: float = 0.0, walls: bool = True
) -> np.ndarray:
    """Ground rings under a sensor ``height`` up (the ground tilted about y by ``tilt_deg``)
    and, with ``walls``, two building fronts along x and some poles."""
    rng = np.random.default_rng(seed)
    parts = []
    for elev in np.radians(np.linspace(-24.0, -2.0, 40)):
        r = height / math.tan(-elev)
        if r > 60.0:
            continue
        a = rng.uniform(-math.pi, math.pi, 900)
        parts.append(np.c_[r * np.cos(a), r * np.sin(a), np.full(900, -height)])
    ground = np.concatenate(parts)
    t = math.radians(tilt_deg)
    ground[:, 2] += ground[:, 0] * math.tan(t)
    pts = [ground]
    if walls:
        for y in (-8.0, 9.0):
            x = rng.uniform(-40.0, 40.0, 6000)
            pts.append(np.c_[x, np.full(6000, y), rng.uniform(-height + 0.3, 6.0, 6000)])
        for px, py in rng.uniform(-25.0, 25.0, (12, 2)):
            z = rng.uniform(-height + 0.3, 4.0, 300)
            pts.append(np.c_[np.full(300, px), np.full(300, py), z])
    cloud = np.concatenate(pts) + rng.normal(0.0, 0.02, (sum(len(p) for p in pts), 3))
    return cloud.astype(np.float32)


class TestGroundPlane:
    def test_level_ground_is_found_and_only_it_marked(self) -> None:
        xyz = street()
        plane = ground_plane(xyz, np.random.default_rng(0))
        assert plane is not None
        a, b, c = plane
        assert abs(a) < 0.01 and abs(b) < 0.01 and c == pytest.approx(-1.73, abs=0.03)
        mask = ground_mask(xyz, plane)
        on_ground = np.abs(xyz[:, 2] + 1.73) < 0.1
        assert mask[on_ground].mean() > 0.99
        assert mask[xyz[:, 2] > -1.0].sum() == 0  # walls and poles above 0.73 m stay

    def test_tilted_ground_within_the_limit(self) -> None:
        xyz = street(tilt_deg=8.0)
        plane = ground_plane(xyz, np.random.default_rng(1))
        assert plane is not None
        assert plane[0] == pytest.approx(math.tan(math.radians(8.0)), abs=0.01)

    def test_steep_plane_is_not_ground(self) -> None:
        # a hand-held sensor pitched 40 deg: what is under it is no level floor
        xyz = street(tilt_deg=40.0, walls=False)
        assert ground_plane(xyz, np.random.default_rng(2)) is None
        # and the network's input, ground removal on, marks none of the points as ground (a
        # plane found there would mark about half: the tilted floor is most of the cloud)
        removed = preprocess(xyz, PreprocessConfig(ground='remove'), 0)
        assert removed.ground_share == 0.0
        assert preprocess(street(tilt_deg=8.0), PreprocessConfig(ground='remove'), 0).ground_share

    def test_plane_above_the_sensor_is_not_ground(self) -> None:
        # only a ceiling 2 m up (the floor out of view): its points are the lower half
        rng = np.random.default_rng(3)
        xy = rng.uniform(-10.0, 10.0, (5000, 2))
        ceiling = np.c_[xy, np.full(5000, 2.0)].astype(np.float32)
        assert ground_plane(ceiling, np.random.default_rng(3)) is None

    def test_too_few_points(self) -> None:
        assert ground_plane(np.zeros((10, 3), np.float32), np.random.default_rng(0)) is None
        assert ground_plane(np.zeros((0, 3), np.float32), np.random.default_rng(0)) is None

    def test_deterministic(self) -> None:
        xyz = street(seed=5)
        one = ground_plane(xyz, np.random.default_rng(7))
        two = ground_plane(xyz, np.random.default_rng(7))
        assert one == two

    def test_real_kitti_scan(self, kitti00_seq: Path) -> None:
        scan = np.fromfile(kitti00_seq / 'velodyne' / '000005.bin', np.float32).reshape(-1, 4)
        plane = ground_plane(scan[:, :3], np.random.default_rng(0))
        assert plane is not None
        assert plane[2] == pytest.approx(-1.73, abs=0.15)  # KITTI's HDL-64E: 1.73 m up
        share = ground_mask(scan[:, :3], plane).mean()
        assert 0.2 < share < 0.8


class TestGroundFreeInput:
    def test_network_input_leaves_out_the_ground(self) -> None:
        xyz = street()
        kept = preprocess(xyz, PreprocessConfig(ground='keep'), 0)
        removed = preprocess(xyz, PreprocessConfig(ground='remove'), 0)
        assert kept.ground_share == 0.0 and 0.2 < removed.ground_share < 0.9
        low = lambda p: float(np.mean(p.net_points[:, 2] < -1.73 + 0.2))  # noqa: E731
        assert low(kept) > 0.2 and low(removed) < 0.02
        assert removed.net_points.shape == kept.net_points.shape
        # the refiner's cloud keeps the ground either way (it holds z, roll and pitch)
        np.testing.assert_array_equal(kept.refine_points, removed.refine_points)

    def test_open_field_fills_up_with_ground(self) -> None:
        # nothing but ground: the input is still full-size, made of ground points
        xyz = street(walls=False)
        cfg = PreprocessConfig(ground='remove')
        out = preprocess(xyz, cfg, 0)
        assert out.net_points.shape == (cfg.num_points, 3)
        assert np.isfinite(out.net_points).all()
        assert len(np.unique(out.net_points, axis=0)) > 0.9 * cfg.num_points

    def test_config(self) -> None:
        with pytest.raises(ConfigError, match='preprocess.ground'):
            RelatoConfig.from_dict({'preprocess': {'ground': 'drop'}})
        with pytest.raises(ConfigError, match='ground_above'):
            RelatoConfig.from_dict({'preprocess': {'ground_above': 0.0}})
        assert RelatoConfig().preprocess.ground == 'remove'

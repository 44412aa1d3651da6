"""Pre-processing: filters, sizes, determinism; pairs cache and augmentation round trips."""

from __future__ import annotations

import numpy as np
import pytest

from relato_core.config import PreprocessConfig
from relato_core.errors import DataError
from relato_core.preprocess import PreparedCloud, preprocess, valid_points
from relato_lab.data.augment import augment_pair, random_rotation, recentre
from relato_lab.data.kitti import KittiSequence
from relato_lab.data.pairs import PairCache, cache_sequence, sample_batch


def cloud(n: int = 20000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.5, 80.0, n)
    a = rng.uniform(-np.pi, np.pi, n)
    pts = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-2, 3, n), rng.random(n)]
    return pts.astype(np.float32)


class TestPreprocess:
    def test_sizes_and_ranges(self) -> None:
        cfg = PreprocessConfig()
        out = preprocess(cloud(), cfg, 0)
        assert isinstance(out, PreparedCloud)
        assert out.net_points.shape == (cfg.num_points, 3)
        assert out.net_points.dtype == np.float32
        r = np.linalg.norm(out.net_points, axis=1)
        # the adaptive minimum range may be below cfg.min_range; a cell's centroid lies inside
        # the sphere its points are on by at most the sagitta of its diagonal (~0.03 m here)
        assert out.min_range <= cfg.min_range
        assert r.min() >= out.min_range - 0.05 and r.max() <= cfg.max_range + 1e-3
        assert out.refine_points.shape[1] == 3 and len(out.refine_points) > cfg.num_points
        assert 0 < out.num_valid < 20000

    def test_deterministic_per_rng(self) -> None:
        cfg = PreprocessConfig()
        pts = cloud()
        a, b = preprocess(pts, cfg, 5), preprocess(pts, cfg, 5)
        np.testing.assert_array_equal(a.net_points, b.net_points)
        c = preprocess(pts, cfg, 6)
        assert not np.array_equal(a.net_points, c.net_points)

    def test_drops_non_finite_and_zero_points(self) -> None:
        pts = cloud(3000)
        pts[:10, 0] = np.nan
        pts[10:20, :3] = 0.0
        pts[20:30, 1] = np.inf
        kept = valid_points(pts, 0.0, 100.0)
        assert np.isfinite(kept).all() and (np.abs(kept).sum(axis=1) > 0).all()
        assert len(kept) == 3000 - 30

    def test_pads_small_clouds(self) -> None:
        cfg = PreprocessConfig(voxel_size=0.0)
        out = preprocess(cloud(500), cfg, 0)
        assert out.net_points.shape == (cfg.num_points, 3)
        assert out.num_valid < cfg.num_points

    def test_rejects_empty_and_malformed(self) -> None:
        cfg = PreprocessConfig()
        with pytest.raises(DataError, match='valid points'):
            preprocess(np.zeros((100, 4), np.float32), cfg)
        with pytest.raises(DataError, match=r'\(N, 3\+\)'):
            preprocess(np.zeros((100, 2), np.float32), cfg)

    def test_real_scan(self, kitti00_seq) -> None:
        scan = KittiSequence(kitti00_seq).scan(0)
        out = preprocess(scan, PreprocessConfig(), 0)
        assert out.net_points.shape == (1024, 3) and out.num_valid > 50000


class TestAugment:
    def test_ground_truth_follows_the_augmentation(self) -> None:
        rng = np.random.default_rng(0)
        tgt = cloud(200)[:, :3]
        T = random_rotation(rng, 30.0, 0.0)
        T[:3, 3] = [2.0, -1.0, 0.1]
        Ti = np.linalg.inv(T)
        src = (tgt @ Ti[:3, :3].T + Ti[:3, 3]).astype(np.float32)
        s2, t2, T2 = augment_pair(src, tgt, T, rng, 180.0, 2.0, 0.0)
        np.testing.assert_allclose(s2 @ T2[:3, :3].T + T2[:3, 3], t2, atol=1e-3)

    @pytest.mark.parametrize('share', [0.3, 1.0, 1.6])
    def test_recentre_keeps_the_truth_and_may_pass_the_target(self, share: float) -> None:
        rng = np.random.default_rng(1)
        tgt = cloud(200)[:, :3]
        T = random_rotation(rng, 60.0, 0.0)
        T[:3, 3] = [3.0, 0.5, 0.0]
        Ti = np.linalg.inv(T)
        src = (tgt @ Ti[:3, :3].T + Ti[:3, 3]).astype(np.float32)
        s2, T2 = recentre(src, T, share)
        np.testing.assert_allclose(s2 @ T2[:3, :3].T + T2[:3, 3], tgt, atol=1e-4)
        # what is left of the motion: (1 - share) of it, backwards once past the target
        np.testing.assert_allclose(T2[:3, 3], (1.0 - share) * T[:3, 3], atol=1e-9)

    def test_cache_round_trip_and_batches(self, raw22, tmp_path) -> None:
        cfg = PreprocessConfig(num_random=2048, num_points=256)
        rng = np.random.default_rng(0)
        cache = cache_sequence(raw22, [10], cfg, 2, 0.1, rng)
        assert cache.clouds.shape[1:] == (2, 256, 3) and len(cache) > 0
        cache.save(tmp_path / 'c.npz')
        back = PairCache.load(tmp_path / 'c.npz')
        np.testing.assert_array_equal(back.clouds, cache.clouds)
        np.testing.assert_array_equal(back.transforms, cache.transforms)
        src, tgt, T = sample_batch(back, 3, rng, 180.0, 2.0, 0.01)
        assert src.shape == tgt.shape == (3, 256, 3) and T.shape == (3, 4, 4)
        # every source re-centred 1.5 of the way: what is left is half a pair's motion
        moved = sample_batch(
            back, 8, rng, 0.0, 0.0, 0.0, recentre_share=1.0, recentre_range=(1.5, 1.5)
        )[2]
        whole = np.linalg.norm(back.transforms[:, :3, 3], axis=1)
        for t in np.linalg.norm(moved[:, :3, 3], axis=1):
            assert np.min(np.abs(2.0 * t - whole)) < 1e-4

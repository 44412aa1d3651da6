"""Tests of relato_core.geometry.neighbours: knn, ball query, gather and point filters."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from relato_core.errors import ConfigError, DataError
from relato_core.geometry import ball_query, finite_mask, gather, knn, range_mask, voxel_downsample


def _cloud(batch: int, n: int, seed: int) -> torch.Tensor:
    return torch.rand(batch, n, 3, generator=torch.Generator().manual_seed(seed)) * 10


class TestKnn:
    def test_kd_tree_path_equals_the_dense_path(self) -> None:
        # without gradients a CPU query goes through the KD-tree; with them, the dense cdist
        q, r = _cloud(2, 500, 3), _cloud(2, 1024, 4)
        d_tree, i_tree = knn(q, r, 16)
        rg = r.clone().requires_grad_(True)
        d_dense, i_dense = knn(q, rg, 16)
        assert d_dense.requires_grad and not d_tree.requires_grad
        assert torch.equal(i_tree, i_dense)
        torch.testing.assert_close(d_tree, d_dense.detach(), atol=1e-5, rtol=0)
        with torch.inference_mode():
            idx, mask = ball_query(q, r, 0.8, 16)
        idx_d, mask_d = ball_query(q, rg, 0.8, 16)
        assert torch.equal(idx, idx_d) and torch.equal(mask, mask_d)

    @pytest.mark.parametrize('batch', [1, 3])
    def test_matches_brute_force(self, batch: int) -> None:
        q, r = _cloud(batch, 70, 0), _cloud(batch, 300, 1)
        dist, idx = knn(q, r, 5)
        assert dist.shape == idx.shape == (batch, 70, 5)
        brute = ((q[:, :, None].double() - r[:, None].double()) ** 2).sum(-1).sqrt()
        ref_d, ref_i = brute.topk(5, dim=-1, largest=False)
        torch.testing.assert_close(dist.double(), ref_d, atol=1e-5, rtol=0)
        assert torch.equal(idx, ref_i)
        assert bool((dist[..., 1:] >= dist[..., :-1]).all())

    def test_chunking_is_invisible(self) -> None:
        q, r = _cloud(2, 101, 2), _cloud(2, 50, 3)
        a = knn(q, r, 3)
        b = knn(q, r, 3, chunk=7)
        assert torch.equal(a[1], b[1]) and torch.equal(a[0], b[0])

    def test_fast_mode_and_gradient(self) -> None:
        q, r = _cloud(1, 30, 8), _cloud(1, 60, 9)
        d_exact, i_exact = knn(q, r, 3)
        d_fast, _ = knn(q, r, 3, exact=False)
        torch.testing.assert_close(d_fast, d_exact, atol=1e-3, rtol=0)
        qd = q.double().requires_grad_()
        assert torch.autograd.gradcheck(lambda x: knn(x, r.double(), 3)[0], (qd,))

    def test_batch_equals_loop_and_unbatched(self) -> None:
        q, r = _cloud(3, 20, 4), _cloud(3, 40, 5)
        d, i = knn(q, r, 4)
        for b in range(3):
            d1, i1 = knn(q[b], r[b], 4)
            assert d1.shape == (20, 4) and torch.equal(i[b], i1)

    def test_numpy_in_numpy_out(self) -> None:
        r = np.random.default_rng(0).normal(size=(30, 3))
        d, i = knn(r, r, 1)
        assert isinstance(i, np.ndarray) and np.array_equal(i[:, 0], np.arange(30))
        assert np.allclose(d, 0.0)

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='exceeds'):
            knn(_cloud(1, 5, 0), _cloud(1, 3, 0), 4)
        with pytest.raises(ConfigError, match='k must be'):
            knn(_cloud(1, 5, 0), _cloud(1, 3, 0), 0)
        with pytest.raises(DataError, match='expected query'):
            knn(_cloud(1, 5, 0), _cloud(2, 3, 0), 1)


class TestBallQuery:
    def test_within_radius_and_padding(self) -> None:
        q, r = _cloud(2, 40, 6), _cloud(2, 500, 7)
        radius = 1.0
        idx, mask = ball_query(q, r, radius, 16)
        assert idx.shape == mask.shape == (2, 40, 16) and mask.dtype == torch.bool
        d_all = torch.cdist(q.double(), r.double())
        n_true = (d_all <= radius).sum(-1).clamp(max=16)
        assert torch.equal(mask.sum(-1), torch.maximum(n_true, torch.ones_like(n_true)))
        d_sel = torch.gather(d_all, 2, idx)
        assert bool(((d_sel <= radius + 1e-5) | ~mask | (torch.arange(16) == 0)).all())
        nearest = d_all.argmin(-1)
        assert torch.equal(idx[..., 0], nearest)
        assert torch.equal(torch.where(mask, idx, nearest[..., None]), idx)  # padded with nearest

    def test_nearest_kept_beyond_radius(self) -> None:
        q = torch.zeros(1, 1, 3)
        r = torch.tensor([[[5.0, 0, 0], [6.0, 0, 0]]])
        idx, mask = ball_query(q, r, 1.0, 4)
        assert idx.tolist() == [[[0, 0, 0, 0]]]
        assert mask.tolist() == [[[True, False, False, False]]]

    def test_exception(self) -> None:
        with pytest.raises(ConfigError, match='radius'):
            ball_query(_cloud(1, 3, 0), _cloud(1, 3, 0), 0.0, 2)


class TestGather:
    def test_matches_indexing(self) -> None:
        x = torch.randn(2, 10, 5, requires_grad=True)
        idx = torch.randint(0, 10, (2, 4, 3))
        out = gather(x, idx)
        assert out.shape == (2, 4, 3, 5)
        for b in range(2):
            torch.testing.assert_close(out[b], x[b][idx[b]])
        assert gather(x, idx[..., 0]).shape == (2, 4, 5)
        out.sum().backward()
        assert x.grad is not None

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='gather'):
            gather(torch.zeros(2, 3), torch.zeros(2, 1, dtype=torch.long))


class TestVoxelDownsample:
    def test_centroids_and_bounds(self) -> None:
        rng = np.random.default_rng(0)
        p = np.concatenate([rng.uniform(-20, 20, (5000, 3)), rng.uniform(0, 1, (5000, 1))], 1)
        p = p.astype(np.float32)
        voxel = 2.0
        out, inv = voxel_downsample(p, voxel, return_inverse=True)
        assert out.dtype == np.float32 and out.shape[1] == 4
        keys = np.floor(p[:, :3] / voxel)
        assert len(out) == len(np.unique(keys, axis=0))
        # each centroid lies inside its voxel; one point per voxel at most
        out_keys = np.floor(out[:, :3].astype(np.float64) / voxel + 1e-9)
        assert len(np.unique(out_keys, axis=0)) == len(out)
        np.testing.assert_allclose(out[inv][:, :3] // voxel, keys, atol=0)
        # centroid of voxel 0 by hand (all columns, intensity included)
        np.testing.assert_allclose(out[0], p[inv == 0].mean(0), rtol=1e-5)
        assert out[:, 3].min() >= 0 and out[:, 3].max() <= 1

    def test_drops_non_finite_and_zero_voxel(self) -> None:
        p = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [np.nan, 0, 0], [5, 5, 5]])
        np.testing.assert_allclose(voxel_downsample(p, 1.0), [[0.15, 0.15, 0.15], [5, 5, 5]])
        assert voxel_downsample(p, 0.0).shape == (3, 3)

    def test_large_cloud_is_vectorised(self, profile_events) -> None:
        """No Python work per point or per voxel: the profiler's event count of a 120k-point
        cloud (~100k voxels) stays that of a handful of numpy calls."""
        p = np.random.default_rng(1).uniform(-80, 80, (120000, 4)).astype(np.float32)
        out, events = profile_events(voxel_downsample, p, 0.3)
        assert len(out) <= len(p) and len(out) > 50000
        assert events < 1000, events

    def test_exception(self) -> None:
        with pytest.raises(ConfigError, match='voxel must be'):
            voxel_downsample(np.zeros((3, 3)), -1.0)
        with pytest.raises(DataError, match='expected'):
            voxel_downsample(np.zeros((3, 2)), 1.0)


class TestMasks:
    def test_range_mask_numpy_and_torch(self) -> None:
        p = np.array([[1.0, 0, 0, 9], [0, 3, 4, 9], [0, 0, 100, 9], [np.nan, 0, 0, 9]])
        assert range_mask(p, 2.0, 50.0).tolist() == [False, True, False, False]
        assert range_mask(torch.from_numpy(p), 0.5, 200.0).tolist() == [True, True, True, False]

    def test_finite_mask(self) -> None:
        p = np.array([[1.0, 0, 0, np.nan], [np.inf, 0, 0, 1], [0, 0, 0, 1]])
        assert finite_mask(p).tolist() == [False, False, True]
        assert finite_mask(p, xyz_only=True).tolist() == [True, False, True]
        assert finite_mask(torch.from_numpy(p)[None]).tolist() == [[False, False, True]]

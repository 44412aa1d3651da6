"""Tests of relato_core.geometry.sampling: farthest point sampling and random subsets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from relato_core.errors import ConfigError, DataError
from relato_core.geometry import farthest_point_sampling, random_subsample


def _min_pairwise(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    d[np.diag_indices(len(p))] = np.inf
    return float(d.min())


def _fps_reference(p: np.ndarray, n: int, start: int = 0) -> list[int]:
    """Plain-loop FPS in float64, the definition the fast paths must follow."""
    chosen = [start]
    dist = np.full(len(p), np.inf)
    for _ in range(n - 1):
        dist = np.minimum(dist, ((p - p[chosen[-1]]) ** 2).sum(1))
        dist[chosen] = -1.0
        chosen.append(int(dist.argmax()))
    return chosen


def _assert_fps_sequence(p: np.ndarray, idx: np.ndarray, start: int | None = None) -> float:
    """``idx`` is a farthest-point sequence of ``p``: each pick is (to float32 rounding) the
    point farthest from those before it. Exact index equality between two implementations
    holds only without near-ties, and which way a near-tie breaks depends on the arithmetic's
    order (FMA or not, the CPU's vector units); this property does not. Returns the final
    covering radius (m)."""
    q = np.asarray(p, np.float64)[:, :3]
    idx = np.asarray(idx)
    assert len(np.unique(idx)) == len(idx)
    if start is not None:
        assert idx[0] == start
    dist = ((q - q[idx[0]]) ** 2).sum(1)
    for k in idx[1:]:
        # a float32 squared distance of a <= 80 m cloud rounds by <= ~1e-3 m^2 (6e-8 relative)
        assert dist[k] >= dist.max() * (1 - 1e-5) - 1e-6, (int(k), dist[k], dist.max())
        dist = np.minimum(dist, ((q - q[k]) ** 2).sum(1))
    return float(np.sqrt(dist.max()))


class TestFarthestPointSampling:
    def test_smoke_numpy(self) -> None:
        p = np.random.default_rng(0).uniform(-30, 30, (3000, 4)).astype(np.float32)
        idx = farthest_point_sampling(p, 128)
        assert idx.shape == (128,) and idx.dtype == np.int64 and idx[0] == 0
        assert len(np.unique(idx)) == 128

    def test_matches_reference_definition(self) -> None:
        p = np.random.default_rng(1).normal(size=(500, 3))
        ref = _fps_reference(p, 64)
        _assert_fps_sequence(p, np.array(ref), start=0)  # the checker agrees with the definition
        # float64 end to end: the same picks as the definition
        assert farthest_point_sampling(p, 64, dtype=np.float64).tolist() == ref
        pt = torch.from_numpy(p)
        for got in (
            farthest_point_sampling(pt, 64),
            farthest_point_sampling(pt, 64, backend='torch'),
        ):
            _assert_fps_sequence(p, np.asarray(got), start=0)
        # and the checker can fail: a random subset is no FPS sequence
        with pytest.raises(AssertionError):
            _assert_fps_sequence(p, np.random.default_rng(2).permutation(500)[:64])

    def test_spread_over_cloud(self) -> None:
        p = np.random.default_rng(2).uniform(0, 50, (20000, 3))
        idx = farthest_point_sampling(p, 256)
        rand = np.random.default_rng(3).choice(len(p), 256, replace=False)
        # FPS keeps samples apart: its closest pair is far larger than a random subset's.
        assert _min_pairwise(p[idx]) > 5.0 * _min_pairwise(p[rand])
        # and covers the cloud: no point is farther from the samples than the samples are
        # from each other (the FPS covering property)
        cover = np.min(np.linalg.norm(p[:, None] - p[idx][None], axis=-1), axis=1).max()
        assert cover <= _min_pairwise(p[idx]) * (1 + 1e-5)

    def test_open3d_backend_same_set(self) -> None:
        p = np.random.default_rng(4).normal(size=(2000, 3)) * 10
        a = farthest_point_sampling(p, 100)
        b = farthest_point_sampling(p, 100, backend='open3d')
        assert len(np.unique(b)) == 100 and set(a.tolist()) == set(b.tolist())

    def test_quick_is_exact_fps_from_its_own_start(self) -> None:
        p = np.random.default_rng(8).uniform(-40, 40, (7168, 3)).astype(np.float32)
        q = farthest_point_sampling(p, 1024, backend='quick')
        assert q.dtype == np.int64 and len(np.unique(q)) == 1024
        exact = farthest_point_sampling(p, 1024, start=int(q[0]), backend='native')
        r_quick = _assert_fps_sequence(p, q)
        r_exact = _assert_fps_sequence(p, exact, start=int(q[0]))
        assert r_quick == pytest.approx(r_exact, rel=1e-3)  # the same covering
        assert np.array_equal(q, farthest_point_sampling(p, 1024, backend='quick'))  # fixed

    def test_native_equals_numpy_loop(self) -> None:
        p = np.random.default_rng(7).uniform(-40, 40, (7168, 3)).astype(np.float32)
        for start in (0, 5, 7167):
            a = farthest_point_sampling(p, 1024, start=start, backend='native')
            assert a[0] == start and a.dtype == np.int64
            b = farthest_point_sampling(p, 1024, start=start, backend='numpy')
            r_a = _assert_fps_sequence(p, a, start=start)
            assert r_a == pytest.approx(_assert_fps_sequence(p, b, start=start), rel=1e-3)

    @pytest.mark.parametrize('compiled', [True, False], ids=['numba', 'fpsample'])
    def test_native_gives_the_reference_indices(self, monkeypatch, compiled: bool) -> None:
        from relato_core.geometry import sampling

        if compiled and not sampling.HAVE_NUMBA:
            pytest.skip('numba is not installed')
        monkeypatch.setattr(sampling, 'HAVE_NUMBA', compiled)
        rng = np.random.default_rng(12)
        p = (rng.standard_normal((1024, 3)) * [15.0, 15.0, 1.0]).astype(np.float32)
        dup = np.repeat(p[:200], 2, axis=0)  # exact copies
        for cloud, n in ((p, 512), (p[:256], 128), (dup, 300)):
            for start in (0, 7):
                got = farthest_point_sampling(cloud, n, start=start, backend='native')
                want = farthest_point_sampling(cloud, n, start=start, backend='numpy')
                if compiled or cloud is not dup:  # numba's is the reference loop itself
                    assert np.array_equal(got, want)
                else:  # fpsample may take another copy of a location (an exact tie)
                    assert np.array_equal(cloud[got[:200]], cloud[want[:200]])

    def test_native_is_one_call_not_a_loop(self) -> None:
        """No Python-level work per sample on the default path (the GIL convoy's cause)."""
        import sys

        p = np.random.default_rng(8).uniform(-40, 40, (5000, 3)).astype(np.float32)
        pt = torch.from_numpy(p)[None]
        calls = [0]

        def count(frame: object, event: str, arg: object) -> None:
            calls[0] += 1

        for backend, points in (('auto', p), ('auto', pt), ('numpy', p)):
            calls[0] = 0
            sys.setprofile(count)
            try:
                farthest_point_sampling(points, 512, backend=backend)
            finally:
                sys.setprofile(None)
            if backend == 'numpy':
                assert calls[0] > 512  # the loop: several numpy calls per sample
            else:
                assert calls[0] < 300, calls[0]

    def test_native_repeats_are_fixed_like_the_reference(self) -> None:
        """fpsample repeats an index once every location is taken (its issue #2)."""
        import fpsample

        base = np.random.default_rng(9).normal(size=(10, 3)).astype(np.float32)
        p = np.repeat(base, 3, axis=0)
        raw = fpsample.fps_sampling(p, 30, start_idx=0)
        assert len(np.unique(raw)) < 30  # the library's behaviour this guards against
        idx = farthest_point_sampling(p, 30, backend='native')
        ref = farthest_point_sampling(p, 30, backend='numpy')
        assert sorted(idx.tolist()) == list(range(30))
        # the same locations in the same order (exact ties may pick another copy) ...
        assert np.array_equal(p[idx[:10]], p[ref[:10]])
        # ... then the unselected copies in ascending order, as the reference loop does
        assert idx[10:].tolist() == sorted(idx[10:].tolist())

    @pytest.mark.parametrize('backend', ['native', 'numpy', 'open3d', 'quick'])
    def test_duplicates_give_unique_indices(self, backend: str) -> None:
        base = np.random.default_rng(5).normal(size=(10, 3))
        p = np.repeat(base, 3, axis=0)  # every point three times
        idx = farthest_point_sampling(p, 30, backend=backend)
        assert sorted(idx.tolist()) == list(range(30))
        first = farthest_point_sampling(p, 10, backend=backend)
        assert len({tuple(x) for x in p[first]}) == 10  # distinct locations first

    def test_start(self) -> None:
        p = np.random.default_rng(6).normal(size=(100, 3))
        assert farthest_point_sampling(p, 5, start=42)[0] == 42
        pt = torch.from_numpy(p)[None].expand(2, -1, -1)
        idx = farthest_point_sampling(pt, 5, start=torch.tensor([3, 7]))
        assert idx[:, 0].tolist() == [3, 7]

    @pytest.mark.parametrize('backend', ['auto', 'torch'])
    @pytest.mark.parametrize('batch', [1, 2, 4])
    def test_torch_batch_equals_loop(self, batch: int, backend: str) -> None:
        p = torch.randn(batch, 400, 3, generator=torch.Generator().manual_seed(batch))
        idx = farthest_point_sampling(p, 32, backend=backend)
        assert idx.shape == (batch, 32) and idx.dtype == torch.long and idx.device == p.device
        for b in range(batch):
            assert torch.equal(idx[b], farthest_point_sampling(p[b], 32, backend=backend))
            assert len(set(idx[b].tolist())) == 32

    def test_torch_backends_agree(self) -> None:
        p = torch.randn(3, 300, 3, dtype=torch.float64)
        a = farthest_point_sampling(p, 50, backend='numpy', start=torch.tensor([0, 5, 9]))
        b = farthest_point_sampling(p, 50, backend='torch', start=torch.tensor([0, 5, 9]))
        assert torch.equal(a, b)

    @pytest.mark.parametrize('backend', ['auto', 'torch'])
    def test_torch_duplicates_unique(self, backend: str) -> None:
        p = torch.randn(2, 8, 3).repeat_interleave(4, dim=1)  # (2, 32, 3), each point 4 times
        idx = farthest_point_sampling(p, 32, backend=backend)
        assert all(sorted(row) == list(range(32)) for row in idx.tolist())

    def test_torch_no_grad_needed(self) -> None:
        p = torch.randn(1, 50, 3, requires_grad=True)
        assert farthest_point_sampling(p, 10).shape == (1, 10)

    def test_exception(self) -> None:
        p = np.zeros((10, 3))
        with pytest.raises(DataError, match='cannot draw 11 distinct'):
            farthest_point_sampling(p, 11)
        with pytest.raises(ConfigError, match='n must be >= 1'):
            farthest_point_sampling(p, 0)
        with pytest.raises(DataError, match='expected'):
            farthest_point_sampling(np.zeros((10, 2)), 3)
        with pytest.raises(DataError, match='start'):
            farthest_point_sampling(p, 3, start=10)
        with pytest.raises(ConfigError, match='unknown backend'):
            farthest_point_sampling(p, 3, backend='cuda')
        with pytest.raises(ConfigError, match='unknown backend'):
            farthest_point_sampling(torch.zeros(1, 5, 3), 3, backend='open3d')
        with pytest.raises(DataError, match='start'):
            farthest_point_sampling(torch.zeros(2, 5, 3), 3, start=torch.tensor([0, 5]))


class TestRandomSubsample:
    def test_without_replacement(self) -> None:
        idx = random_subsample(100, 40, np.random.default_rng(0))
        assert idx.shape == (40,) and idx.dtype == np.int64 and len(np.unique(idx)) == 40
        assert idx.min() >= 0 and idx.max() < 100

    def test_fills_up_with_replacement(self) -> None:
        idx = random_subsample(7, 20, 1)
        assert idx.shape == (20,) and set(idx.tolist()) == set(range(7))

    def test_reproducible(self) -> None:
        assert np.array_equal(random_subsample(1000, 10, 5), random_subsample(1000, 10, 5))

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='no points'):
            random_subsample(0, 3, 0)
        with pytest.raises(ConfigError, match='n must be >= 0'):
            random_subsample(3, -1, 0)
        assert random_subsample(0, 0, 0).shape == (0,)

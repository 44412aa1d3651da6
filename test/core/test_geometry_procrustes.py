"""Tests of relato_core.geometry.procrustes: recovery, outliers, reflections, degeneracy, grads."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from relato_core.errors import DataError
from relato_core.geometry import (
    WeightedProcrustes,
    apply_transform,
    transform_errors,
    weighted_procrustes,
    xyzrpy_to_transform,
)


def _problem(batch: int, n: int, noise: float, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    v = np.concatenate(
        [rng.normal(0, 10, (batch, 3)), rng.uniform(-math.pi, math.pi, (batch, 3))], -1
    )
    v[:, 4] = rng.uniform(-1.5, 1.5, batch)
    T = torch.from_numpy(xyzrpy_to_transform(v)).to(dtype)
    src = (torch.rand(batch, n, 3, generator=g, dtype=torch.float64) * 40 - 20).to(dtype)
    tgt = apply_transform(src, T) + noise * torch.randn(batch, n, 3, generator=g).to(dtype)
    return src, tgt, T


class TestWeightedProcrustes:
    def test_smoke(self) -> None:
        src, tgt, T = _problem(2, 50, 0.0, 0)
        T_est, valid = weighted_procrustes(src, tgt)
        assert T_est.shape == (2, 4, 4) and valid.shape == (2,) and valid.dtype == torch.bool
        assert bool(valid.all())
        torch.testing.assert_close(T_est, T, atol=1e-10, rtol=0)

    @pytest.mark.parametrize('batch', [1, 2, 8])
    def test_recovers_known_transform_from_noise(self, batch: int) -> None:
        # 500 correspondences over 40 m, 5 cm Gaussian noise: RE < 0.05 deg, TE < 2 cm.
        src, tgt, T = _problem(batch, 500, 0.05, batch)
        T_est, valid = weighted_procrustes(src, tgt)
        re, te = transform_errors(T_est, T)
        assert bool(valid.all())
        assert float(re.max()) < 0.05 and float(te.max()) < 0.02

    def test_float32_in_float32_out(self) -> None:
        src, tgt, T = _problem(3, 200, 0.01, 3, dtype=torch.float32)
        T_est, valid = weighted_procrustes(src, tgt, torch.ones(3, 200))
        assert T_est.dtype == torch.float32 and bool(valid.all())
        re, te = transform_errors(T_est, T)
        assert float(re.max()) < 0.05 and float(te.max()) < 0.02

    def test_zero_weight_outliers_ignored_exactly(self) -> None:
        src, tgt, _ = _problem(2, 60, 0.01, 4)
        w = torch.rand(2, 60, dtype=torch.float64) + 0.1
        inlier = torch.ones(2, 60, dtype=torch.bool)
        inlier[:, ::3] = False
        w_out = torch.where(inlier, w, torch.zeros_like(w))
        tgt_out = tgt.clone()
        tgt_out[~inlier] = torch.randn(int((~inlier).sum()), 3, dtype=torch.float64) * 1e3
        T_all, _ = weighted_procrustes(src, tgt_out, w_out)
        for b in range(2):
            keep = inlier[b]
            T_in, _ = weighted_procrustes(src[b, keep][None], tgt[b, keep][None], w[b, keep][None])
            # float64 sums over 60 vs 40 points (other groupings): measured <= 7e-15 over 20
            # seeds, any ATEN_CPU_CAPABILITY; a non-zero weight on a 1e3 m outlier moves T by m
            torch.testing.assert_close(T_all[b], T_in[0], atol=1e-10, rtol=0)

    def test_scale_invariance_of_weights(self) -> None:
        src, tgt, _ = _problem(1, 40, 0.1, 5)
        w = torch.rand(1, 40, dtype=torch.float64)
        torch.testing.assert_close(
            weighted_procrustes(src, tgt, w)[0], weighted_procrustes(src, tgt, 1e6 * w)[0]
        )

    def test_reflection_gives_proper_rotation(self) -> None:
        src, _, _ = _problem(2, 100, 0.0, 6)
        tgt = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # mirror image
        T_est, valid = weighted_procrustes(src, tgt)
        R = T_est[:, :3, :3]
        torch.testing.assert_close(torch.linalg.det(R), torch.ones(2, dtype=torch.float64))
        torch.testing.assert_close(
            R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
        )
        assert bool(torch.isfinite(T_est).all())

    def test_planar_points(self) -> None:
        src, tgt, T = _problem(2, 80, 0.0, 7)
        src[..., 2] = 0.0
        tgt = apply_transform(src, T)
        T_est, valid = weighted_procrustes(src, tgt)
        assert bool(valid.all())
        torch.testing.assert_close(T_est, T, atol=1e-9, rtol=0)

    @pytest.mark.parametrize('batch', [1, 3])
    def test_batch_equals_loop(self, batch: int) -> None:
        src, tgt, _ = _problem(batch, 30, 0.2, 8 + batch)
        w = torch.rand(batch, 30, dtype=torch.float64)
        T_b, v_b = weighted_procrustes(src, tgt, w)
        for b in range(batch):
            T_1, v_1 = weighted_procrustes(src[b], tgt[b], w[b])  # unbatched form
            assert T_1.shape == (4, 4)
            # the same sums batched or not: measured equal; 1e-10 allows another grouping
            torch.testing.assert_close(T_b[b], T_1, atol=1e-10, rtol=0)
            assert bool(v_b[b]) == bool(v_1)

    def test_degenerate_inputs_are_flagged_and_finite(self) -> None:
        src, tgt, _ = _problem(7, 20, 0.0, 9)
        w = torch.rand(7, 20, dtype=torch.float64) + 0.1
        w[0] = 0.0  # all zero
        w[1] = -1.0  # all negative
        w[2] = float('nan')  # all NaN
        w[3, 2:] = 0.0  # two points only
        line = torch.linspace(0, 1, 20, dtype=torch.float64)[:, None] * torch.tensor(
            [1.0, 2.0, 3.0], dtype=torch.float64
        )
        src[4] = line  # collinear source
        tgt[4] = line + 1.0
        src[5] = 1.0  # all points coincide
        w[6, 0] = float('inf')  # one bad weight: ignored, still valid
        T_est, valid = weighted_procrustes(src, tgt, w)
        assert valid.tolist() == [False, False, False, False, False, False, True]
        assert bool(torch.isfinite(T_est).all())
        eye = torch.eye(3, dtype=torch.float64)
        for b in range(6):
            torch.testing.assert_close(T_est[b, :3, :3], eye)
        torch.testing.assert_close(T_est[0], torch.eye(4, dtype=torch.float64))
        torch.testing.assert_close(
            T_est[4, :3, 3], torch.ones(3, dtype=torch.float64)
        )  # mean shift

    def test_non_finite_points_are_ignored(self) -> None:
        src, tgt, T = _problem(1, 50, 0.0, 10)
        src[0, 3] = float('nan')
        tgt[0, 7] = float('inf')
        T_est, valid = weighted_procrustes(src, tgt)
        assert bool(valid.all())
        torch.testing.assert_close(T_est, T, atol=1e-10, rtol=0)

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='must both be'):
            weighted_procrustes(torch.zeros(1, 5, 3), torch.zeros(1, 6, 3))
        with pytest.raises(DataError, match='weights must be'):
            weighted_procrustes(torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), torch.ones(5))

    def test_gradcheck(self) -> None:
        src, tgt, _ = _problem(2, 12, 0.3, 11)
        w = torch.rand(2, 12, dtype=torch.float64) + 0.2
        inputs = tuple(x.clone().requires_grad_() for x in (src, tgt, w))
        assert torch.autograd.gradcheck(lambda a, b, c: weighted_procrustes(a, b, c)[0], inputs)

    def test_gradcheck_near_reflection(self) -> None:
        # det(H) < 0 branch: noisy mirror image still has a well-defined proper rotation
        src, _, _ = _problem(1, 12, 0.0, 12)
        tgt = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
        src[..., 2] *= 0.1  # make the flip direction clearly the weakest
        inputs = (src.clone().requires_grad_(), tgt.clone().requires_grad_())
        assert torch.autograd.gradcheck(lambda a, b: weighted_procrustes(a, b)[0], inputs)

    def test_gradients_finite_on_degenerate(self) -> None:
        # identical isotropic clouds (repeated singular values), collinear, all-zero weights
        base = torch.tensor(
            [[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
            dtype=torch.float64,
        )
        line = torch.linspace(0, 1, 6, dtype=torch.float64)[:, None].expand(6, 3)
        src = torch.stack([base, line, base]).requires_grad_()
        tgt = torch.stack([base, line + 0.5, base]).clone().requires_grad_()
        w = torch.ones(3, 6, dtype=torch.float64)
        w[2] = 0.0
        w.requires_grad_()
        T, valid = weighted_procrustes(src, tgt, w)
        assert valid.tolist() == [True, False, False]
        (T * torch.randn_like(T)).sum().backward()
        for x in (src, tgt, w):
            assert bool(torch.isfinite(x.grad).all())


class TestWeightedProcrustesModule:
    def test_matches_function_and_threshold(self) -> None:
        src, tgt, _ = _problem(2, 40, 0.05, 13)
        w = torch.rand(2, 40, dtype=torch.float64)
        module = WeightedProcrustes(weight_thresh=0.5)
        T_mod, v_mod = module(src, tgt, w)
        T_fun, v_fun = weighted_procrustes(src, tgt, torch.where(w > 0.5, w, 0.0))
        torch.testing.assert_close(T_mod, T_fun)
        assert torch.equal(v_mod, v_fun)
        assert len(list(module.parameters())) == 0


class TestProcrustesProperties:
    @settings(max_examples=40, deadline=None)
    @given(
        seed=st.integers(0, 2**31 - 1),
        n=st.integers(4, 64),
        angles=st.tuples(*[st.floats(-math.pi, math.pi) for _ in range(3)]),
        shift=st.tuples(*[st.floats(-100, 100) for _ in range(3)]),
    )
    def test_recovers_any_transform(self, seed, n, angles, shift) -> None:
        T = torch.from_numpy(xyzrpy_to_transform(np.array([*shift, *angles])))[None]
        rng = np.random.default_rng(seed)
        src = torch.from_numpy(rng.uniform(-10, 10, (1, n, 3)))
        w = torch.from_numpy(rng.uniform(0.1, 1.0, (1, n)))
        T_est, valid = weighted_procrustes(src, apply_transform(src, T), w)
        assert bool(valid.all())
        re, te = transform_errors(T_est, T)
        assert float(re) < 1e-5 and float(te) < 1e-6
        R = T_est[0, :3, :3]
        assert abs(float(torch.linalg.det(R)) - 1.0) < 1e-12

    @settings(max_examples=40, deadline=None)
    @given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 30), zeros=st.integers(0, 30))
    def test_never_nan(self, seed, n, zeros) -> None:
        rng = np.random.default_rng(seed)
        src = torch.from_numpy(rng.normal(size=(1, n, 3)))
        if n > 1 and seed % 3 == 0:
            src[:, :, 1:] = src[:, :, :1]  # collinear
        tgt = src + torch.from_numpy(rng.normal(size=(1, n, 3)))
        w = torch.from_numpy(rng.uniform(0, 1, (1, n)))
        w[:, : min(zeros, n)] = 0.0
        T, valid = weighted_procrustes(src, tgt, w)
        assert bool(torch.isfinite(T).all())
        if not bool(valid):
            torch.testing.assert_close(T[0, :3, :3], torch.eye(3, dtype=torch.float64))

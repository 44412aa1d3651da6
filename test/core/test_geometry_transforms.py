"""Tests of relato_core.geometry.transforms (numpy and torch, batched)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from relato_core.errors import DataError
from relato_core.geometry import (
    apply_transform,
    compose,
    inverse_transform,
    make_transform,
    matrix_from_quaternion,
    quaternion_from_matrix,
    rot_z,
    transform_to_xyzrpy,
    xyzrpy_to_transform,
)


def _random_T(rng: np.random.Generator, *batch: int) -> np.ndarray:
    v = np.concatenate(
        [rng.normal(0, 5, (*batch, 3)), rng.uniform(-math.pi, math.pi, (*batch, 3))], -1
    )
    v[..., 4] = rng.uniform(-math.pi / 2, math.pi / 2, batch)
    return xyzrpy_to_transform(v)


def _is_rotation(R: np.ndarray) -> bool:
    eye = np.eye(3)
    ortho = np.allclose(R @ np.swapaxes(R, -1, -2), eye, atol=1e-12)
    return bool(ortho and np.allclose(np.linalg.det(R), 1.0, atol=1e-12))


class TestMakeTransform:
    def test_smoke(self) -> None:
        T = make_transform(np.eye(3, dtype=np.float32), np.array([1, 2, 3], dtype=np.float32))
        assert T.shape == (4, 4) and T.dtype == np.float64
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        np.testing.assert_array_equal(T[:3, 3], [1, 2, 3])

    @pytest.mark.parametrize('batch', [1, 2, 5])
    def test_torch_batch_keeps_dtype(self, batch: int) -> None:
        R = torch.eye(3, dtype=torch.float32).expand(batch, 3, 3)
        T = make_transform(R, torch.zeros(batch, 3, dtype=torch.float32))
        assert T.shape == (batch, 4, 4) and T.dtype == torch.float32

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='R must have shape'):
            make_transform(np.eye(4), np.zeros(3))


class TestApplyTransform:
    def test_matches_definition(self) -> None:
        rng = np.random.default_rng(0)
        T = _random_T(rng)
        p = rng.normal(size=(50, 3)).astype(np.float32)
        q = apply_transform(p, T)
        assert q.dtype == np.float64
        np.testing.assert_allclose(q, p @ T[:3, :3].T + T[:3, 3], atol=1e-6)

    def test_extra_columns_pass_through(self) -> None:
        p = np.arange(12.0).reshape(3, 4)
        q = apply_transform(p, rot_z(0.5))
        np.testing.assert_array_equal(q[:, 3], p[:, 3])

    @pytest.mark.parametrize('batch', [1, 3])
    def test_batch_equals_loop(self, batch: int) -> None:
        rng = np.random.default_rng(batch)
        T = torch.from_numpy(_random_T(rng, batch)).float()
        p = torch.randn(batch, 20, 3)
        q = apply_transform(p, T)
        assert q.dtype == torch.float32
        for b in range(batch):
            torch.testing.assert_close(q[b], apply_transform(p[b], T[b]))

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='points must have shape'):
            apply_transform(np.zeros((5, 2)), np.eye(4))


class TestInverseCompose:
    @pytest.mark.parametrize('batch', [1, 4])
    def test_inverse_round_trip(self, batch: int) -> None:
        T = _random_T(np.random.default_rng(1), batch)
        np.testing.assert_allclose(
            compose(inverse_transform(T), T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12
        )
        np.testing.assert_allclose(
            compose(T, inverse_transform(T)), np.broadcast_to(np.eye(4), T.shape), atol=1e-12
        )

    def test_torch_keeps_device_dtype(self) -> None:
        T = torch.from_numpy(_random_T(np.random.default_rng(2), 3)).float()
        Ti = inverse_transform(T)
        assert Ti.dtype == torch.float32 and Ti.device == T.device
        torch.testing.assert_close(compose(T, Ti), torch.eye(4).expand(3, 4, 4), atol=1e-5, rtol=0)

    def test_compose_order(self) -> None:
        T_ab = xyzrpy_to_transform(np.array([1.0, 0, 0, 0, 0, math.pi / 2]))
        T_bc = xyzrpy_to_transform(np.array([0.0, 2.0, 0, 0, 0, 0]))
        p_c = np.zeros((1, 3))
        np.testing.assert_allclose(
            apply_transform(p_c, compose(T_ab, T_bc)),
            apply_transform(apply_transform(p_c, T_bc), T_ab),
            atol=1e-12,
        )

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='T must have shape'):
            inverse_transform(np.eye(3))


class TestRotZ:
    def test_smoke(self) -> None:
        T = rot_z(math.pi / 2)
        assert T.shape == (4, 4) and T.dtype == np.float64
        np.testing.assert_allclose(
            apply_transform(np.array([[1.0, 0, 0]]), T), [[0, 1, 0]], atol=1e-15
        )

    def test_torch_batch(self) -> None:
        a = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float32)
        T = rot_z(a)
        assert T.shape == (3, 4, 4) and T.dtype == torch.float32
        torch.testing.assert_close(T[1], torch.from_numpy(rot_z(1.0)).float())


class TestXyzrpy:
    def test_ros_convention(self) -> None:
        r, p, y = 0.3, -0.4, 1.1
        T = xyzrpy_to_transform(np.array([1.0, 2.0, 3.0, r, p, y]))

        def rx(a):
            c, s = math.cos(a), math.sin(a)
            return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

        def ry(a):
            c, s = math.cos(a), math.sin(a)
            return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

        np.testing.assert_allclose(T[:3, :3], rot_z(y)[:3, :3] @ ry(p) @ rx(r), atol=1e-15)
        np.testing.assert_allclose(transform_to_xyzrpy(T), [1, 2, 3, r, p, y], atol=1e-12)

    @pytest.mark.parametrize('batch', [1, 7])
    def test_round_trip(self, batch: int) -> None:
        T = _random_T(np.random.default_rng(batch), batch)
        np.testing.assert_allclose(xyzrpy_to_transform(transform_to_xyzrpy(T)), T, atol=1e-12)

    @pytest.mark.parametrize(
        'pitch', [math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-7, -math.pi / 2 + 1e-10]
    )
    def test_gimbal_lock(self, pitch: float) -> None:
        T = xyzrpy_to_transform(np.array([0.0, 0, 0, 0.7, pitch, -2.0]))
        v = transform_to_xyzrpy(T)
        assert np.all(np.isfinite(v))
        np.testing.assert_allclose(xyzrpy_to_transform(v), T, atol=1e-9)

    def test_torch(self) -> None:
        v = torch.tensor([[1.0, 2, 3, 0.1, 0.2, 0.3]], dtype=torch.float64)
        torch.testing.assert_close(transform_to_xyzrpy(xyzrpy_to_transform(v)), v)

    def test_exception(self) -> None:
        with pytest.raises(DataError, match=r'v must have shape \(\.\.\., 6\)'):
            xyzrpy_to_transform(np.zeros(5))


class TestQuaternion:
    def test_identity_and_order(self) -> None:
        np.testing.assert_allclose(quaternion_from_matrix(np.eye(3)), [0, 0, 0, 1])
        q = quaternion_from_matrix(rot_z(math.pi / 2))  # accepts 4x4
        np.testing.assert_allclose(
            q, [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)], atol=1e-15
        )

    @pytest.mark.parametrize('batch', [1, 16])
    def test_round_trip(self, batch: int) -> None:
        R = _random_T(np.random.default_rng(batch), batch)[..., :3, :3]
        q = quaternion_from_matrix(R)
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
        assert np.all(q[..., 3] >= 0)
        np.testing.assert_allclose(matrix_from_quaternion(q), R, atol=1e-12)

    @pytest.mark.parametrize('axis', [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
    @pytest.mark.parametrize('angle', [math.pi, math.pi - 1e-9, math.pi - 1e-4])
    def test_near_180(self, axis: list[float], angle: float) -> None:
        u = np.array(axis, float) / np.linalg.norm(axis)
        q_true = np.array([*(u * math.sin(angle / 2)), math.cos(angle / 2)])
        R = matrix_from_quaternion(q_true)
        q = quaternion_from_matrix(R)
        assert _is_rotation(matrix_from_quaternion(q))
        np.testing.assert_allclose(matrix_from_quaternion(q), R, atol=1e-12)
        assert min(np.abs(q - q_true).max(), np.abs(q + q_true).max()) < 1e-9

    def test_torch_keeps_dtype(self) -> None:
        q = torch.tensor([[0.1, 0.2, 0.3, 0.9]], dtype=torch.float32)
        R = matrix_from_quaternion(q)
        assert R.dtype == torch.float32
        q2 = quaternion_from_matrix(R)
        torch.testing.assert_close(q2, q / q.norm(dim=-1, keepdim=True))

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='zero quaternion'):
            matrix_from_quaternion(np.zeros(4))

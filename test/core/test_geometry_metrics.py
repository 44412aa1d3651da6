"""Tests of relato_core.geometry.metrics: the paper's RE (degrees) and TE (metres)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from relato_core.errors import DataError
from relato_core.geometry import (
    rot_z,
    rotation_error_deg,
    transform_errors,
    translation_error,
    xyzrpy_to_transform,
)


class TestRotationError:
    @pytest.mark.parametrize('deg', [0.0, 1e-3, 30.0, 90.0, 179.0, 180.0])
    def test_known_angles(self, deg: float) -> None:
        re = rotation_error_deg(rot_z(math.radians(deg)), np.eye(4))
        assert abs(float(re) - deg) < 1e-3  # arccos resolution near 0 is ~1e-6 deg

    def test_torch_batch_and_symmetry(self) -> None:
        a = torch.tensor([0.1, 1.0, 3.0], dtype=torch.float64)
        R = rot_z(a)[:, :3, :3]
        re = rotation_error_deg(R, torch.eye(3, dtype=torch.float64))
        torch.testing.assert_close(re, torch.rad2deg(a))
        torch.testing.assert_close(re, rotation_error_deg(torch.eye(3, dtype=torch.float64), R))

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='R_pred'):
            rotation_error_deg(np.eye(2), np.eye(3))


class TestTranslationError:
    def test_vectors_and_transforms(self) -> None:
        assert float(translation_error(np.array([3.0, 4, 0]), np.zeros(3))) == 5.0
        T = xyzrpy_to_transform(np.array([1.0, 2, 2, 0.3, 0, 0]))
        assert abs(float(translation_error(T, np.eye(4))) - 3.0) < 1e-12


class TestTransformErrors:
    @pytest.mark.parametrize('batch', [1, 4])
    def test_batch_equals_loop(self, batch: int) -> None:
        rng = np.random.default_rng(batch)
        Ta = xyzrpy_to_transform(rng.normal(size=(batch, 6)))
        Tb = xyzrpy_to_transform(rng.normal(size=(batch, 6)))
        re, te = transform_errors(Ta, Tb)
        assert re.shape == te.shape == (batch,)
        for b in range(batch):
            r1, t1 = transform_errors(Ta[b], Tb[b])
            # float64 (measured equal; 1e-9 deg / m allows another summation grouping)
            assert abs(float(r1) - re[b]) < 1e-9 and abs(float(t1) - te[b]) < 1e-9
        re_t, te_t = transform_errors(torch.from_numpy(Ta), torch.from_numpy(Tb))
        np.testing.assert_allclose(re_t.numpy(), re)
        np.testing.assert_allclose(te_t.numpy(), te)

    def test_exception(self) -> None:
        with pytest.raises(DataError, match='transforms must be'):
            transform_errors(np.eye(3), np.eye(3))

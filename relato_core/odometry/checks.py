"""What the odometry checks before it integrates: a usable scan, a trusted registration.

A scan is usable when it is a numeric ``(N, 3+)`` array with at least ``min_points`` finite
rows (:func:`usable_points`, the floor from :func:`resolve_min_points`); a registration is
trusted when the registrar says so and its transform is rigid (:func:`trusted`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from relato_core.errors import DataError
from relato_core.geometry import finite_mask
from relato_core.geometry.se3 import is_rigid
from relato_core.protocol import OdometryRegistration, RegistrationResult

__all__ = ['resolve_min_points', 'trusted', 'usable_points']


def trusted(result: RegistrationResult) -> bool:
    """``result.success`` and a rigid ``(4, 4)`` ``result.transform``."""
    return bool(result.success) and is_rigid(result.transform)


def resolve_min_points(registrar: OdometryRegistration, min_points: int | None) -> int:
    """The least number of finite points a scan needs: ``min_points`` when given, else the
    registrar's ``min_points``, never below 3."""
    if min_points is not None:
        return max(int(min_points), 3)
    return max(int(registrar.min_points), 3)


def usable_points(points: Any, min_points: int) -> np.ndarray:
    """The finite xyz rows ``(M, 3)`` of a scan ``(N, 3+)``, the input checks every odometry
    shares.

    Raises:
        DataError: not a numeric ``(N, 3+)`` array, no finite point, or fewer than
            ``min_points``.
    """
    try:
        arr = np.asarray(points)
    except (TypeError, ValueError) as err:
        raise DataError(f'points are not an array: {err}') from err
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataError(f'points must be (N, 3+), got shape {arr.shape}')
    if arr.dtype.kind not in 'fiu':
        raise DataError(f'points must be numeric, got dtype {arr.dtype}')
    xyz = arr[:, :3]
    if not np.isfinite(xyz.sum()):  # some row is not finite (or the sum overflowed): the mask
        xyz = xyz[finite_mask(xyz)]
    n = xyz.shape[0]
    if n == 0:
        raise DataError('empty scan (no finite points)')
    if n < min_points:
        raise DataError(f'too few points: {n} finite, need {min_points}')
    return xyz

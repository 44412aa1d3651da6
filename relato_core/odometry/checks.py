"""What the odometry checks of its registrar: the floor of a usable scan, a trusted registration.

A scan is usable when it is a numeric ``(N, 3+)`` array with at least ``min_points`` finite
rows (:func:`~relato_core.odometry.tracking.usable_points`, the floor from
:func:`resolve_min_points`); a registration is trusted when the registrar says so and its
transform is rigid (:func:`trusted`).
"""

from __future__ import annotations

from relato_core.geometry.se3 import is_rigid
from relato_core.protocol import OdometryRegistration, RegistrationResult

__all__ = ['resolve_min_points', 'trusted']


def trusted(result: RegistrationResult) -> bool:
    """``result.success`` and a rigid ``(4, 4)`` ``result.transform``."""
    return bool(result.success) and is_rigid(result.transform)


def resolve_min_points(registrar: OdometryRegistration, min_points: int | None) -> int:
    """The least number of finite points a scan needs: ``min_points`` when given, else the
    registrar's ``min_points``, never below 3."""
    if min_points is not None:
        return max(int(min_points), 3)
    return max(int(registrar.min_points), 3)

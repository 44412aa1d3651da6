"""What LiDAR odometry produces, and the policy it follows (no ROS).

The odometry itself is :class:`~relato_core.tracking_odometry.TrackingOdometry` (tracking
against a local map; ``tracking.enabled: false`` makes it scan-to-scan). This module holds what
it answers (:class:`OdometryUpdate`, :class:`Status`), the body-twist algebra (``se3_log``,
``se3_exp``, ``adjoint``), the base-frame conjugation and the input checks.

Each scan is registered (as the source) onto the previous trusted scan or the map (the target,
called the *reference*); the pose of the new scan is ``T_odom_curr = T_odom_ref @ T_ref_curr``.
Poses are of the sensor: ``odom`` is the sensor's frame at the first scan (after a reset). The
ROS node turns them into poses of the vehicle's base with :func:`to_base_frame`.

What is never integrated: a scan whose input is unusable (empty, non-finite, too few points,
a stamp that does not advance, a different ``frame_id``) and a registration the registrar does
not trust (``success=False``). On a failed registration ``node.on_failure`` chooses

* ``skip``: nothing is published; the reference stays, so the next scan is registered onto it;
* ``constant_velocity``: a pose predicted from the last trusted body twist is returned with
  status ``held`` and the covariance inflated by ``node.failure_covariance_scale``; it is not
  used as a reference either.

After ``node.max_consecutive_failures`` consecutive rejections of usable scans the reference is
replaced by the current scan (its pose is the constant-velocity prediction), so that odometry
recovers from a scene change, a new ``frame_id`` or a bag that loops back in time.

Example:
    >>> odom = TrackingOdometry(Registrar(cfg), cfg.node)  # doctest: +SKIP
    >>> update = odom.process(points, stamp_ns, 'velodyne')  # doctest: +SKIP
    >>> update.status, update.pose[:3, 3]  # doctest: +SKIP
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from relato_core.errors import DataError
from relato_core.geometry import inverse_transform

__all__ = [
    'Status',
    'OdometryUpdate',
    'BaseOdometry',
    'RegistrarLike',
    'se3_log',
    'se3_exp',
    'adjoint',
    'to_base_frame',
    'resolve_min_points',
    'usable_points',
]

_NS = 1e-9
# Covariance of the first pose (the origin of odom, exact by definition): tiny, not zero, since
# filters such as robot_localization reject an all-zero covariance.
_ORIGIN_VARIANCE = 1e-9
# A scan later than this many times the last trusted interval is after a gap: the constant-
# velocity guess is then also retried without (see TrackingOdometry._global).
_GAP_FACTOR = 1.5
# Covariance used when the registrar gives none (or a non-finite one): 5 cm, ~0.6 degrees.
_FALLBACK_VARIANCE = np.array([0.05**2] * 3 + [0.01**2] * 3)


class RegistrarLike(Protocol):
    """What the odometry needs of a registrar (``relato_core.registrar.Registrar``)."""

    def register(self, source: np.ndarray, target: np.ndarray, initial_guess: Any = None) -> Any:
        """Returns a result with ``transform`` (T_target_source), ``covariance``, ``success``."""


class Status(enum.StrEnum):
    """What happened to one scan."""

    FIRST = 'first'  # the first scan (after a reset): the origin of odom
    OK = 'ok'  # registered and trusted: pose integrated, scan became the reference
    HELD = 'held'  # registration failed; constant-velocity guess returned (not integrated)
    FAILED = 'failed'  # registration failed (on_failure=skip): nothing to publish
    SKIPPED = 'skipped'  # unusable input (empty, stamps, frame): not registered

    @property
    def publishable(self) -> bool:
        """True when the update carries a pose worth publishing."""
        return self in (Status.FIRST, Status.OK, Status.HELD)


@dataclass
class OdometryUpdate:
    """The outcome of ``TrackingOdometry.process`` for one scan (sensor frame).

    Attributes:
        status: see :class:`Status`.
        reason: why (``'ok'`` when nothing went wrong).
        pose: ``(4, 4)`` T_odom_sensor of this scan (for ``failed``/``skipped``: the last
            trusted pose, i.e. the reference's).
        increment: ``(4, 4)`` T_prev_curr, this scan in the reference scan's frame (identity for
            ``first``/``failed``/``skipped``).
        covariance: ``(6, 6)`` covariance of the increment, ``(x, y, z, roll, pitch, yaw)``
            perturbations in the current scan's frame; inflated for ``held``.
        twist: ``(6,)`` body twist ``(vx, vy, vz, wx, wy, wz)`` of the sensor in its own frame
            (m/s, rad/s), from the increment and the stamps.
        stamp_ns: this scan's stamp.
        frame_id: this scan's frame.
        prev_stamp_ns: the reference's stamp (None for ``first``).
        prev_frame_id: the reference's frame (None for ``first``).
        result: the registrar's result (None when no registration ran).
        consecutive_failures: consecutive rejections of usable scans, this one included.
        reference_replaced: the reference was replaced by this scan after too many failures.
        dt: seconds between the reference and this scan (0 for ``first``).
    """

    status: Status
    reason: str
    pose: np.ndarray
    increment: np.ndarray
    covariance: np.ndarray
    twist: np.ndarray
    stamp_ns: int
    frame_id: str
    prev_stamp_ns: int | None = None
    prev_frame_id: str | None = None
    result: Any = None
    consecutive_failures: int = 0
    reference_replaced: bool = False
    dt: float = 0.0

    @property
    def publishable(self) -> bool:
        return self.status.publishable


@dataclass
class BaseOdometry:
    """An update expressed for the vehicle's base frame (see :func:`to_base_frame`).

    Attributes:
        pose: ``(4, 4)`` T_odom_base.
        increment: ``(4, 4)`` T_baseprev_basecurr.
        twist: ``(6,)`` body twist of the base in the base frame.
        covariance: ``(6, 6)`` pose covariance in the base frame.
        twist_covariance: ``(6, 6)`` covariance of ``twist``.
    """

    pose: np.ndarray
    increment: np.ndarray
    twist: np.ndarray
    covariance: np.ndarray
    twist_covariance: np.ndarray


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def se3_log(T: np.ndarray) -> np.ndarray:
    """The twist ``(v, w)`` with ``exp(twist) = T`` (rotation angle in ``[0, pi]``).

    Args:
        T: ``(4, 4)`` rigid transform.

    Returns:
        ``(6,)`` float64 ``(vx, vy, vz, wx, wy, wz)``.
    """
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos))
    if theta < 1e-8:
        w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    elif np.pi - theta < 1e-4:
        # near 180 degrees the antisymmetric part vanishes: the axis from R + I
        M = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(M)))
        axis = M[:, k] / np.sqrt(max(M[k, k], 1e-12))
        axis /= np.linalg.norm(axis)
        w_s = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        if np.dot(axis, w_s) < 0:
            axis = -axis
        w = axis * theta
    else:
        w_s = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        w = w_s * theta / (2.0 * np.sin(theta))
    W = _hat(w)
    if theta < 1e-8:
        V_inv = np.eye(3) - 0.5 * W
    else:
        half = theta / 2.0
        coef = (1.0 - half * np.cos(half) / np.sin(half)) / theta**2
        V_inv = np.eye(3) - 0.5 * W + coef * (W @ W)
    return np.concatenate([V_inv @ t, w])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """The transform of a twist ``(v, w)`` (inverse of :func:`se3_log`).

    Args:
        xi: ``(6,)``.

    Returns:
        ``(4, 4)`` float64.
    """
    xi = np.asarray(xi, dtype=np.float64)
    v, w = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    W = _hat(w)
    if theta < 1e-8:
        R = np.eye(3) + W
        V = np.eye(3) + 0.5 * W
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta**2
        c = (theta - np.sin(theta)) / theta**3
        R = np.eye(3) + a * W + b * (W @ W)
        V = np.eye(3) + b * W + c * (W @ W)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ v
    return T


def adjoint(T: np.ndarray) -> np.ndarray:
    """The ``(6, 6)`` adjoint of ``T`` for twists ordered ``(v, w)``.

    ``T @ exp(xi) @ inv(T) = exp(adjoint(T) @ xi)``.
    """
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = _hat(t) @ R
    A[3:, 3:] = R
    return A


def to_base_frame(update: OdometryUpdate, T_base_sensor: np.ndarray) -> BaseOdometry:
    """Expresses a sensor-frame update for the base the sensor is mounted on.

    The odom frame is the base's frame at the first scan, so with ``E = T_base_sensor``:
    ``T_odom_base = E @ T_odom_sensor @ inv(E)``, the increment likewise, twists and
    covariances through the adjoint of ``E``.

    Args:
        update: from ``TrackingOdometry.process``.
        T_base_sensor: ``(4, 4)`` the sensor's pose in the base frame (mounting).

    Returns:
        The base-frame pose, increment, twist and covariances.
    """
    E = np.asarray(T_base_sensor, dtype=np.float64)
    E_inv = inverse_transform(E)
    A = adjoint(E)
    cov = A @ update.covariance @ A.T
    twist = A @ update.twist
    dt = update.dt
    twist_cov = cov / (dt * dt) if dt > 0 else cov * 0.0 + np.diag([1e6] * 6)
    return BaseOdometry(
        pose=E @ update.pose @ E_inv,
        increment=E @ update.increment @ E_inv,
        twist=twist,
        covariance=_symmetric(cov),
        twist_covariance=_symmetric(twist_cov),
    )


def _symmetric(C: np.ndarray) -> np.ndarray:
    return 0.5 * (C + C.T)


def _trusted(result: Any) -> bool:
    return bool(getattr(result, 'success', False)) and _valid_transform(
        getattr(result, 'transform', None)
    )


def _valid_transform(T: Any) -> bool:
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0.0)


def _clean_covariance(C: Any) -> np.ndarray:
    try:
        C = np.asarray(C, dtype=np.float64)
    except (TypeError, ValueError):
        return np.diag(_FALLBACK_VARIANCE)
    if C.shape != (6, 6) or not np.all(np.isfinite(C)) or np.any(np.diag(C) < 0.0):
        return np.diag(_FALLBACK_VARIANCE)
    return _symmetric(C)


def resolve_min_points(registrar: Any, min_points: int | None) -> int:
    """The least number of finite points a scan needs: ``min_points`` when given, else the
    registrar's ``min_points`` when it has one, never below 3."""
    if min_points is not None:
        return max(int(min_points), 3)
    return max(int(getattr(registrar, 'min_points', 3)), 3)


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
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        xyz = xyz[finite]
    n = xyz.shape[0]
    if n == 0:
        raise DataError('empty scan (no finite points)')
    if n < min_points:
        raise DataError(f'too few points: {n} finite, need {min_points}')
    return xyz

"""SE(3) in numpy float64: the body-twist algebra and rigid-transform checks of the odometry.

Twists are ordered ``(v, w)``: ``(vx, vy, vz, wx, wy, wz)``. Transforms are ``(4, 4)``. These are
the exact, single-transform forms the odometry integrates with (``relato_core.geometry.
transforms`` holds the batched torch ones).

Example:
    >>> xi = se3_log(T)  # doctest: +SKIP
    >>> np.allclose(se3_exp(xi), T)  # doctest: +SKIP
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    'hat',
    'se3_log',
    'se3_exp',
    'se3_exp_points',
    'adjoint',
    'rigid_inverse',
    'body_twist',
    'orthonormalize',
    'is_rigid',
]

_SMALL_ANGLE = 0.1  # rad; below it se3_exp_points' coefficients use their Taylor series
_LOG_SERIES = 1e-3  # rad; below it se3_log's coefficients do (three terms: exact there)


def hat(w: np.ndarray) -> np.ndarray:
    """The ``(3, 3)`` skew matrix of ``w`` ``(3,)``: ``hat(w) @ x = cross(w, x)``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def se3_log(T: np.ndarray) -> np.ndarray:
    """The twist ``(v, w)`` with ``exp(twist) = T`` (rotation angle in ``[0, pi]``).

    The angle is ``atan2`` of the rotation's sine and cosine parts (``arccos`` of the trace
    alone resolves no angle below ~1e-8 rad and few digits below ~1e-5), and below
    :data:`_LOG_SERIES` the coefficients are their series: exact to float64 rounding at every
    angle, where the closed forms cancel (``exp(log(T))`` was off by 5e-9 m at 1e-8 rad).

    Args:
        T: ``(4, 4)`` rigid transform.

    Returns:
        ``(6,)`` float64 ``(vx, vy, vz, wx, wy, wz)``.
    """
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    w_s = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(theta) axis
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arctan2(np.linalg.norm(w_s) / 2.0, cos))
    t2 = theta * theta
    if np.pi - theta < 1e-4:
        # near 180 degrees the antisymmetric part vanishes: the axis from R + I
        M = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(M)))
        axis = M[:, k] / np.sqrt(max(M[k, k], 1e-12))
        axis /= np.linalg.norm(axis)
        if np.dot(axis, w_s) < 0:
            axis = -axis
        w = axis * theta
    elif theta < _LOG_SERIES:  # theta / sin(theta), its series
        w = w_s / 2.0 * (1.0 + t2 / 6.0 * (1.0 + t2 * 7.0 / 60.0 * (1.0 + t2 * 31.0 / 294.0)))
    else:
        w = w_s * theta / (2.0 * np.sin(theta))
    W = hat(w)
    if theta < _LOG_SERIES:  # (1 - (theta/2) cot(theta/2)) / theta^2, its series
        coef = (1.0 + t2 / 60.0 * (1.0 + t2 / 42.0 * (1.0 + t2 / 40.0))) / 12.0
    else:
        half = theta / 2.0
        coef = (1.0 - half * np.cos(half) / np.sin(half)) / theta**2
    V_inv = np.eye(3) - 0.5 * W + coef * (W @ W)
    return np.concatenate([V_inv @ t, w])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """The transform of a twist ``(v, w)`` (inverse of :func:`se3_log`; the coefficients of
    :func:`_coefficients`, series below :data:`_SMALL_ANGLE`).

    Args:
        xi: ``(6,)``.

    Returns:
        ``(4, 4)`` float64.
    """
    xi = np.asarray(xi, dtype=np.float64)
    v, w = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    W = hat(w)
    a, b, c = (float(k[0]) for k in _coefficients(np.array([theta])))
    WW = W @ W
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + a * W + b * WW
    T[:3, 3] = (np.eye(3) + b * W + c * WW) @ v
    return T


def _coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``sin(t)/t``, ``(1 - cos(t))/t^2``, ``(t - sin(t))/t^3``, Taylor series near 0.

    The series (through ``t^8``, in Horner form: the first term left out is below 3e-16,
    relative, at ``t = 0.1``) are evaluated alone when every angle is small, which is every
    deskew of a sweep (``|w| * 0.1 s`` stays below 0.1 rad up to 57 deg/s): the closed forms,
    with their ``sin``, ``cos`` and divisions, only where an angle needs them.
    """
    theta = np.asarray(theta, dtype=np.float64)
    t2 = theta * theta
    a = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72)))
    b = 0.5 * (1 - t2 / 12 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90))))
    c = (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110)))) / 6
    large = theta >= _SMALL_ANGLE
    if large.any():
        t = theta[large]
        a[large] = np.sin(t) / t
        b[large] = (1 - np.cos(t)) / (t * t)
        c[large] = (t - np.sin(t)) / (t * t * t)
    return a, b, c


def se3_exp_points(twist: np.ndarray, dt: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``se3_exp(dt_i * twist) @ p_i`` for every point: one twist ``(6,)``, ``(N,)`` times,
    ``(N, 3)`` points; ``(N, 3)`` float64 out.

    The twist is one for all points, so with ``phi_i = dt_i w`` and ``rho_i = dt_i v``:
    ``phi_i x p = dt_i (w x p)`` and ``phi_i x (phi_i x p) = dt_i^2 w x (w x p)`` (two
    ``(N, 3) @ (3, 3)`` products with the one ``[w]x`` for the whole cloud), and the
    translation part is ``dt_i v + b_i dt_i^2 (w x v) + c_i dt_i^3 w x (w x v)`` (constant
    vectors): the same closed form as applying each point's own ``exp``, equal to float64
    rounding.
    """
    v, w = twist[:3], twist[3:]
    a, b, c = _coefficients(np.abs(dt) * float(np.linalg.norm(w)))
    W = hat(w)
    wp = points @ W.T  # W p
    wwp = wp @ W.T  # W^2 p
    wv = W @ v
    wwv = W @ wv
    dt2 = dt * dt
    bd = b * dt2
    out = points + (a * dt)[:, None] * wp
    wwp += wv
    out += bd[:, None] * wwp
    out += np.stack([dt, c * dt2 * dt], axis=1) @ np.stack([v, wwv])
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    """The ``(6, 6)`` adjoint of ``T`` ``(4, 4)`` for twists ordered ``(v, w)``.

    ``T @ exp(xi) @ inv(T) = exp(adjoint(T) @ xi)``.
    """
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = hat(t) @ R
    A[3:, 3:] = R
    return A


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """``inv(T)`` of a ``(4, 4)`` rigid transform, as ``(R^T, -R^T t)`` (float64)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def body_twist(T_from: np.ndarray, T_to: np.ndarray, dt: float) -> np.ndarray:
    """The constant body twist ``(6,)`` that moves ``T_from`` to ``T_to`` (``(4, 4)`` each) in
    ``dt`` s: ``se3_log(inv(T_from) @ T_to) / dt``."""
    return se3_log(rigid_inverse(T_from) @ T_to) / dt


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """``T`` ``(4, 4)`` with its rotation block projected onto SO(3) (the nearest rotation,
    by SVD); the translation is kept."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = T.copy()
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


def is_rigid(T: Any, atol: float = 1e-4) -> bool:
    """Whether ``T`` is a finite ``(4, 4)`` transform whose rotation block is a proper rotation
    (orthonormal within ``atol``, determinant > 0)."""
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and np.linalg.det(R) > 0.0)

"""The 6x6 uncertainty of a registration, and how observable it is, from the refiner's Hessian.

Both refiners solve a Gauss-Newton problem around ``T_target_source`` with a perturbation
``T exp(delta)`` in the SOURCE frame. Their Hessian ``H = sum J^T W J`` at the solution is the
information matrix of the estimate: ``cov = s^2 H^-1`` with ``s^2`` the residual variance per
degree of freedom. Everything here uses the order ``x, y, z, roll, pitch, yaw`` (translation in
metres, then small rotations in radians), as ``nav_msgs/Odometry`` does.

Degeneracy: a flat plane leaves x, y and yaw unobservable, a tunnel its axis. The rotation block
is rescaled by a characteristic length ``L`` (the RMS range of the source points) so that all six
directions are in metres; the ratio of the smallest to the largest eigenvalue of that scaled
Hessian is near 0 exactly when some direction is unconstrained.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    'from_small_gicp',
    'point_to_plane',
    'point_to_plane_hessian',
    'covariance_from_hessian',
    'degeneracy',
    'UNKNOWN_COVARIANCE',
]

UNKNOWN_COVARIANCE = 1e6  # variance (m^2, rad^2) on the diagonal when nothing is known

# small_gicp orders its tangent space [rx, ry, rz, tx, ty, tz]; ours is [tx, ty, tz, rx, ry, rz].
_FROM_SMALL_GICP = np.array([3, 4, 5, 0, 1, 2])


def from_small_gicp(H: np.ndarray) -> np.ndarray:
    """small_gicp's ``RegistrationResult.H`` (rotation first) in ``x, y, z, roll, pitch, yaw``.

    Args:
        H: ``(6, 6)`` Hessian, order ``rx, ry, rz, tx, ty, tz``.

    Returns:
        ``(6, 6)`` float64 Hessian, order ``x, y, z, roll, pitch, yaw``.
    """
    H = np.asarray(H, dtype=np.float64).reshape(6, 6)
    return H[np.ix_(_FROM_SMALL_GICP, _FROM_SMALL_GICP)]


def point_to_plane_hessian(
    source: np.ndarray, normals: np.ndarray, transform: np.ndarray
) -> np.ndarray:
    """Gauss-Newton Hessian of point-to-plane residuals at ``transform``.

    Residual ``r = n . (R p + t - q)`` with ``n`` the target normal at ``p``'s correspondence;
    for ``T exp(delta)`` in the source frame ``dr/d(t, w) = [R^T n, p x R^T n]``.

    Args:
        source: ``(N, 3)`` inlier source points (source frame).
        normals: ``(N, 3)`` unit normals of their target correspondences (target frame).
        transform: ``(4, 4)`` ``T_target_source``.

    Returns:
        ``(6, 6)`` float64, order ``x, y, z, roll, pitch, yaw``.
    """
    n_src = np.asarray(normals, dtype=np.float64) @ transform[:3, :3]  # rows: R^T n
    J = np.concatenate([n_src, np.cross(np.asarray(source, np.float64), n_src)], axis=1)
    return J.T @ J


def point_to_plane(
    source: np.ndarray,
    normals: np.ndarray,
    transform: np.ndarray,
    residuals: np.ndarray,
    length: float,
) -> tuple[np.ndarray, float]:
    """The covariance and the degeneracy of a point-to-plane fit, from its inliers.

    Args:
        source: ``(N, 3)`` inlier source points (source frame), ``N > 6``.
        normals: ``(N, 3)`` unit normals of their target correspondences (target frame).
        transform: ``(4, 4)`` ``T_target_source``.
        residuals: ``(N,)`` point-to-plane residuals (m); their variance per degree of freedom
            scales the covariance.
        length: characteristic length (m) of the source (see :func:`degeneracy`).

    Returns:
        ``(covariance, ratio)``: :func:`covariance_from_hessian` of
        :func:`point_to_plane_hessian`, and :func:`degeneracy`'s ratio of the same Hessian.
    """
    H = point_to_plane_hessian(source, normals, transform)
    variance = float(np.sum(residuals**2) / (len(residuals) - 6))
    return covariance_from_hessian(H, variance), degeneracy(H, length)[0]


def covariance_from_hessian(H: np.ndarray, residual_variance: float) -> np.ndarray:
    """``residual_variance * H^-1``, robust to a singular ``H``.

    Eigenvalues of ``H`` below ``1e-9`` of the largest are floored there, so an unobservable
    direction gets a huge (not infinite, not NaN) variance.

    Args:
        H: ``(6, 6)`` information matrix (any consistent order).
        residual_variance: scale ``s^2`` (units of the residual squared).

    Returns:
        ``(6, 6)`` symmetric positive definite covariance.
    """
    H = 0.5 * (np.asarray(H, np.float64) + np.asarray(H, np.float64).T)
    w, V = np.linalg.eigh(H)
    top = max(float(w.max()), 1e-12)
    w = np.maximum(w, 1e-9 * top)
    cov = (V / w) @ V.T * float(residual_variance)
    cov = 0.5 * (cov + cov.T)
    return np.minimum(cov, UNKNOWN_COVARIANCE) if np.all(np.isfinite(cov)) else _unknown()


def degeneracy(H: np.ndarray, length: float) -> tuple[float, np.ndarray]:
    """How well-constrained the weakest direction is, relative to the strongest.

    Args:
        H: ``(6, 6)`` Hessian, order ``x, y, z, roll, pitch, yaw``.
        length: characteristic length (m) that turns radians into metres.

    Returns:
        ``(ratio, direction)``: the smallest over the largest eigenvalue of the scaled Hessian
        (1: isotropic, ~0: some direction is unobservable) and that weakest direction
        ``(6,)`` (unit, in the scaled coordinates).
    """
    d = np.array([1.0, 1.0, 1.0, 1.0 / length, 1.0 / length, 1.0 / length])
    Hs = d[:, None] * np.asarray(H, np.float64) * d[None, :]
    w, V = np.linalg.eigh(0.5 * (Hs + Hs.T))
    if not np.all(np.isfinite(w)) or w[-1] <= 0.0:
        return 0.0, np.eye(6)[0]
    return float(max(w[0], 0.0) / w[-1]), V[:, 0]


def _unknown() -> np.ndarray:
    return np.eye(6) * UNKNOWN_COVARIANCE

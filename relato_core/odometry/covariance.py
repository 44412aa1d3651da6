"""The odometry's covariances: the origin's, the fallback when a registrar gives none, cleaning.

Covariances are ``(6, 6)`` in ``(x, y, z, roll, pitch, yaw)`` perturbations of the sensor frame
(m, rad). A failed scan's is the reference's inflated by ``node.failure_covariance_scale``
(:class:`~relato_core.odometry.tracking.TrackingOdometry`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ['FALLBACK_VARIANCE', 'ORIGIN_VARIANCE', 'clean_covariance', 'fallback_covariance',
           'symmetric']  # fmt: skip

# Covariance of the first pose (the origin of odom, exact by definition): tiny, not zero, since
# filters such as robot_localization reject an all-zero covariance.
ORIGIN_VARIANCE = 1e-9
# Covariance used when the registrar gives none (or a non-finite one): 5 cm, ~0.6 degrees.
FALLBACK_VARIANCE = np.array([0.05**2] * 3 + [0.01**2] * 3)


def symmetric(C: np.ndarray) -> np.ndarray:
    """``(C + C^T) / 2``."""
    return 0.5 * (C + C.T)


def fallback_covariance() -> np.ndarray:
    """``(6, 6)`` diagonal of :data:`FALLBACK_VARIANCE` (a new array)."""
    return np.diag(FALLBACK_VARIANCE)


def clean_covariance(C: Any) -> np.ndarray:
    """``C`` symmetrised when it is a finite ``(6, 6)`` with a non-negative diagonal, else
    :func:`fallback_covariance` (a new array either way)."""
    try:
        C = np.asarray(C, dtype=np.float64)
    except (TypeError, ValueError):
        return fallback_covariance()
    if C.shape != (6, 6) or not np.all(np.isfinite(C)) or np.any(np.diag(C) < 0.0):
        return fallback_covariance()
    return symmetric(C)

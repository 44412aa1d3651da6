"""Consistency of an estimate's covariance against ground truth: NEES and the chi-square band.

``NEES = e^T C^-1 e`` with ``e = log(T_true^-1 T_est)`` (``x, y, z, roll, pitch, yaw``: the
source-frame perturbation ``T exp(e)`` the registrar's covariance is for). For a consistent
6-DOF estimate NEES follows chi-square(6): mean 6, median 5.35, 95 % of the values within
:data:`CHI2_6_BAND`. Used by ``tools/calibrate_covariance.py`` and its test.
"""

from __future__ import annotations

import numpy as np

from relato_core.geometry.se3 import se3_log

__all__ = ['CHI2_6_BAND', 'CHI2_6_MEDIAN', 'nees']

CHI2_6_BAND = (1.2373, 14.4494)  # chi-square(6): the 2.5 % and 97.5 % quantiles
CHI2_6_MEDIAN = 5.3481


def nees(T_est: np.ndarray, T_true: np.ndarray, covariance: np.ndarray) -> float:
    """``e^T C^-1 e`` of one estimate.

    Args:
        T_est: ``(4, 4)`` estimated ``T_target_source``.
        T_true: ``(4, 4)`` its ground truth.
        covariance: ``(6, 6)`` the estimate's covariance, ``x, y, z, roll, pitch, yaw``.

    Returns:
        The normalised estimation error squared (dimensionless, >= 0).
    """
    e = se3_log(np.linalg.inv(T_true) @ np.asarray(T_est, np.float64))
    return float(e @ np.linalg.solve(np.asarray(covariance, np.float64), e))

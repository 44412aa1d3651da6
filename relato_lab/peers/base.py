"""What every peer shares: input cleaning, timing and the one honest score.

A peer takes two raw clouds ``(N, 3+)`` in metres and answers like the pipeline does, with a
:class:`~relato_core.protocol.RegistrationResult`. The base class cleans the input (non-finite
and all-zero points), times the method's own work, and scores the answer with the pipeline's
fitness (:func:`relato_core.fitness.inlier_fitness`) on 0.5 m voxel grids of both clouds, with
the pipeline's thresholds (the ``verify`` section: ``inlier_distance``, ``min_fitness``,
``max_inlier_rmse``), so that ``success`` means the same thing for every method.

Example:
    >>> reg = make_method('icp')  # doctest: +SKIP
    >>> res = reg.register(source, target)  # doctest: +SKIP
    >>> res.transform.shape, res.success  # doctest: +SKIP
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod

import numpy as np

from relato_core.config import VerifyConfig
from relato_core.covariance import UNKNOWN_COVARIANCE
from relato_core.errors import DataError
from relato_core.fitness import inlier_fitness, kd_tree
from relato_core.geometry import voxel_downsample
from relato_core.protocol import RegistrationResult

__all__ = ['PairRegistrar', 'as_xyz', 'inlier_score', 'SCORE_VOXEL']

SCORE_VOXEL = 0.5  # m; both clouds are voxelised before scoring (same as the pipeline's refiner)


def as_xyz(points: np.ndarray, min_points: int = 3) -> np.ndarray:
    """Finite, non-zero ``(N, 3)`` float64 coordinates of an ``(N, 3+)`` cloud.

    Args:
        points: ``(N, 3+)`` array (extra columns such as reflectance are dropped).
        min_points: fewer valid points than this is an error.

    Returns:
        ``(M, 3)`` float64.

    Raises:
        DataError: not an ``(N, 3+)`` array, or fewer than ``min_points`` valid points.
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataError(f'a cloud must be (N, 3+), got shape {arr.shape}')
    xyz = arr[:, :3].astype(np.float64, copy=False)
    keep = np.all(np.isfinite(xyz), axis=1) & np.any(xyz != 0.0, axis=1)
    xyz = np.ascontiguousarray(xyz[keep])
    if len(xyz) < min_points:
        raise DataError(f'a cloud needs at least {min_points} valid points, got {len(xyz)}')
    return xyz


def inlier_score(
    source: np.ndarray, target: np.ndarray, transform: np.ndarray, distance: float
) -> tuple[float, float]:
    """Fitness and inlier RMSE of ``source (N, 3)`` mapped by ``transform`` onto ``target``.

    Returns:
        ``(fitness, rmse)``: the share of source points within ``distance`` of a target point,
        and the RMSE of those distances (``inf`` when there is none).
    """
    if len(source) == 0:
        return 0.0, float('inf')
    target = np.asarray(target)[:, :3]
    return inlier_fitness(np.asarray(source)[:, :3], kd_tree(target), transform, distance)


class PairRegistrar(ABC):
    """A registration method for one pair of clouds, from no prior (identity or global).

    Subclasses implement :meth:`_align` on clean ``(N, 3)`` float64 clouds and may report their
    own convergence; the base class times it and scores the answer.

    Args:
        verify: the pipeline's ``verify`` section (default: its defaults), whose thresholds
            say whether an answer succeeded.
    """

    name: str = 'base'

    def __init__(self, verify: VerifyConfig | None = None) -> None:
        self.verify = verify or VerifyConfig()

    @abstractmethod
    def _align(self, source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        """``(T_target_source (4, 4), converged)`` for clean ``(N, 3)`` clouds."""

    def register(
        self, source: np.ndarray, target: np.ndarray, initial_guess: np.ndarray | None = None
    ) -> RegistrationResult:
        """Registers ``source`` onto ``target`` (peers start from their own prior).

        Args:
            source: ``(N, 3+)`` cloud (m).
            target: ``(M, 3+)`` cloud (m).
            initial_guess: accepted for the protocol; the peers run from no prior, as in the
                benchmark.

        Returns:
            The result; ``success`` is ``False`` when the method did not converge or the score
            is below the shared thresholds. ``timings['total']``: the method's own wall time
            (input cleaning and scoring excluded).

        Raises:
            DataError: a cloud is malformed or has fewer than 3 valid points.
        """
        src = as_xyz(source)
        tgt = as_xyz(target)
        t0 = time.perf_counter()
        T, converged = self._align(src, tgt)
        elapsed = (time.perf_counter() - t0) * 1e3
        T = np.asarray(T, dtype=np.float64).reshape(4, 4)
        if not np.all(np.isfinite(T)):
            T, converged = np.eye(4), False
        fitness, rmse = inlier_score(
            voxel_downsample(src, SCORE_VOXEL),
            voxel_downsample(tgt, SCORE_VOXEL),
            T,
            self.verify.inlier_distance,
        )
        v = self.verify
        ok = bool(converged and fitness >= v.min_fitness and rmse <= v.max_inlier_rmse)
        return RegistrationResult(
            transform=T,
            network_transform=None,
            coarse_transform=None,
            fitness=fitness,
            inlier_rmse=rmse,
            covariance=np.eye(6) * UNKNOWN_COVARIANCE,
            success=ok,
            message='ok' if ok else 'low fitness, high RMSE or not converged',
            timings={'total': elapsed},
        )

"""The inference facade: ``Registrar().register(source, target)`` -> a transform you can trust.

Example:
    >>> from relato_core.registrar import Registrar
    >>> res = Registrar().register(source, target)  # doctest: +SKIP
    >>> res.transform, res.success, res.message  # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.covariance import UNKNOWN_COVARIANCE
from relato_core.pipeline import Pipeline, ensure_points

__all__ = ['Registrar', 'RegistrationResult']


@dataclass
class RegistrationResult:
    """The answer for one pair (transforms are ``(4, 4)`` float64 ``T_target_source``).

    Attributes:
        transform: the pipeline's answer.
        network_transform: the network's refined estimate before classical refinement
            (``None`` unless ``pipeline.coarse == 'network'``).
        coarse_transform: the global stage's coarse estimate (``None`` when there is none).
        fitness: share of source points within ``pipeline.inlier_distance`` of the target.
        inlier_rmse: RMSE (m) of those inliers.
        covariance: ``(6, 6)`` in ``x, y, z, roll, pitch, yaw`` (source frame, m and rad).
        success: whether the answer can be trusted.
        message: ``'ok'``, or why not.
        timings: milliseconds: ``preprocess, network, refine, verify, total`` (and
            ``fallback`` when the classical global stage had to step in).
        hypotheses: ``(T, fitness, rmse)`` of every refined hypothesis, best first.
    """

    transform: np.ndarray
    network_transform: np.ndarray | None
    coarse_transform: np.ndarray | None
    fitness: float
    inlier_rmse: float
    covariance: np.ndarray
    success: bool
    message: str
    timings: dict[str, float] = field(default_factory=dict)
    hypotheses: list[tuple[np.ndarray, float, float]] = field(default_factory=list)


class Registrar:
    """Registers pairs of LiDAR scans with the configured pipeline.

    Args:
        config: the configuration (default: the shipped defaults).
        estimator: an already built network estimator to share (optional).
    """

    def __init__(self, config: RelatoConfig | None = None, estimator: Any = None) -> None:
        self.config = (config or RelatoConfig()).validate()
        self.pipeline = Pipeline(self.config, estimator)

    def register(
        self, source: np.ndarray, target: np.ndarray, initial_guess: np.ndarray | None = None
    ) -> RegistrationResult:
        """Estimates ``T_target_source``.

        Args:
            source: ``(N, 3+)`` float array (m).
            target: ``(M, 3+)`` float array (m).
            initial_guess: optional ``(4, 4)`` ``T_target_source`` tried as one more hypothesis.

        Returns:
            The :class:`RegistrationResult` (``success=False`` with a reason rather than a
            confident wrong pose).

        Raises:
            DataError: a cloud is not an ``(N, 3+)`` array.
        """
        ms: dict[str, float] = {}
        start = time.perf_counter()
        with _timed(ms, 'preprocess'):
            src = self.pipeline.prepare(ensure_points(source))
            tgt = self.pipeline.prepare(ensure_points(target))
        reason = self.pipeline.too_few(src, tgt)
        if reason is not None:
            guess = np.eye(4) if initial_guess is None else np.asarray(initial_guess, float)
            return _failure(guess, reason, ms, start)
        with _timed(ms, 'network'):
            coarse = self.pipeline.coarse(src, tgt)
        with _timed(ms, 'refine'):
            hyps = self.pipeline.hypotheses(coarse, initial_guess)
            refined = self.pipeline.refine(hyps, src, tgt)
        with _timed(ms, 'verify'):
            verdict = self.pipeline.verify(refined, src, tgt)
        if self.pipeline.wants_fallback(verdict):
            with _timed(ms, 'fallback'):
                refined += self.pipeline.refine(self.pipeline.fallback(src, tgt), src, tgt)
                verdict = self.pipeline.verify(refined, src, tgt)
        ms['total'] = (time.perf_counter() - start) * 1e3
        ranked = sorted(refined, key=lambda h: (-h.fitness, h.rmse))
        network = coarse.refined if self.config.pipeline.coarse == 'network' else None
        return RegistrationResult(
            transform=verdict.best.transform.copy(),
            network_transform=network,
            coarse_transform=coarse.coarse,
            fitness=verdict.best.fitness,
            inlier_rmse=verdict.best.rmse,
            covariance=verdict.covariance,
            success=verdict.success,
            message=verdict.message,
            timings=ms,
            hypotheses=[(h.transform.copy(), h.fitness, h.rmse) for h in ranked],
        )


@contextmanager
def _timed(ms: dict[str, float], key: str) -> Iterator[None]:
    t0 = time.perf_counter()
    try:
        yield
    finally:
        ms[key] = (time.perf_counter() - t0) * 1e3


def _failure(
    transform: np.ndarray, reason: str, ms: dict[str, float], start: float
) -> RegistrationResult:
    for key in ('network', 'refine', 'verify'):
        ms.setdefault(key, 0.0)
    ms['total'] = (time.perf_counter() - start) * 1e3
    return RegistrationResult(
        transform=transform.reshape(4, 4).copy(),
        network_transform=None,
        coarse_transform=None,
        fitness=0.0,
        inlier_rmse=float('inf'),
        covariance=np.eye(6) * UNKNOWN_COVARIANCE,
        success=False,
        message=reason,
        timings=ms,
    )

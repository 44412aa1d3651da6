"""Stage 5, verify: pick the best-scoring hypothesis and say whether it can be trusted.

The reasons not to trust it: too few points (:meth:`Verify.too_few`), low fitness, high inlier
RMSE, an equally good distinct rival (ambiguous), degenerate geometry (the covariance stage's
Hessian has a nearly unobservable direction).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from relato_core import covariance as cov
from relato_core.config import RelatoConfig
from relato_core.stages.hypotheses import Distinct, Hypothesis, get_distinct
from relato_core.stages.prepare import Cloud

__all__ = ['Verdict', 'Verify', 'get_verify']

_AXES = ('x', 'y', 'z', 'roll', 'pitch', 'yaw')


@dataclass
class Verdict:
    """The chosen hypothesis and whether to trust it."""

    best: Hypothesis
    covariance: np.ndarray
    success: bool
    message: str
    reasons: list[str] = field(default_factory=list)  # low_fitness high_rmse ambiguous degenerate


class Verify:
    """The trust checks of one configuration (``enabled=False``: every answer passes)."""

    def __init__(
        self,
        covariance: Callable[[Hypothesis, Cloud, Cloud], np.ndarray],
        distinct: Distinct,
        enabled: bool,
        min_points: int,
        min_fitness: float,
        max_inlier_rmse: float,
        min_margin: float,
        max_degeneracy: float,
    ) -> None:
        self.covariance = covariance
        self.distinct = distinct
        self.enabled = enabled
        self.min_points = min_points
        self.min_fitness = min_fitness
        self.max_inlier_rmse = max_inlier_rmse
        self.min_margin = min_margin
        self.max_degeneracy = max_degeneracy

    def too_few(self, src: Cloud, tgt: Cloud) -> str | None:
        """The reason registration cannot be attempted, or ``None``."""
        for name, c in (('source', src), ('target', tgt)):
            if c.num_valid < self.min_points or c.tree is None:
                return (
                    f'too few points: {name} has {c.num_valid} valid points (< {self.min_points})'
                )
        return None

    def __call__(self, refined: list[Hypothesis], src: Cloud, tgt: Cloud) -> Verdict:
        ranked = sorted(refined, key=lambda h: (-h.fitness, h.rmse))
        best = ranked[0]
        covariance = self.covariance(best, src, tgt)
        if not self.enabled:
            return Verdict(best, covariance, True, 'ok (verification off)')
        reasons: dict[str, str] = {}
        if best.fitness < self.min_fitness:
            reasons['low_fitness'] = f'low fitness {best.fitness:.3f} < {self.min_fitness}'
        if best.rmse > self.max_inlier_rmse:
            reasons['high_rmse'] = f'high inlier RMSE {best.rmse:.3f} m > {self.max_inlier_rmse}'
        for rival in ranked[1:]:
            if self.distinct.same(rival.transform, best.transform):
                continue
            if rival.fitness > best.fitness - self.min_margin:
                reasons['ambiguous'] = (
                    f'ambiguous: {rival.label} scores {rival.fitness:.3f} vs '
                    f'{best.label} {best.fitness:.3f}'
                )
                break
        if best.hessian is not None and self.max_degeneracy > 0.0:
            ratio, weak = cov.degeneracy(best.hessian, src.length)
            if ratio < self.max_degeneracy:
                axis = _AXES[int(np.argmax(np.abs(weak)))]
                reasons['degenerate'] = (
                    f'degenerate geometry: weakest direction ~{axis} ({ratio:.1e})'
                )
        message = '; '.join(reasons.values()) or 'ok'
        return Verdict(best, covariance, not reasons, message, list(reasons))


def get_verify(
    config: RelatoConfig, covariance: Callable[[Hypothesis, Cloud, Cloud], np.ndarray]
) -> Verify:
    """The verify stage of ``config`` around a covariance stage."""
    p = config.pipeline
    return Verify(
        covariance,
        get_distinct(config),
        p.verify,
        p.min_points,
        p.min_fitness,
        p.max_inlier_rmse,
        p.min_hypothesis_margin,
        p.max_degeneracy,
    )

"""Stage 7, fallback: a classical global estimate when the network's answer is not clearly right.

Asked when the answer failed for a poor or ambiguous score, and when it passed but is not
clearly right: fitness below ``confident_fitness``, or refinement moved the network's estimate
farther than ``max_correction``/``max_correction_deg`` (the estimate was outside the refiner's
basin, so a wrong local minimum is possible). Degenerate geometry stays a failure: another
start cannot make it observable. Chosen by ``pipeline.fallback`` from :data:`FALLBACKS`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from relato_core.config import RelatoConfig
from relato_core.geometry import transform_errors
from relato_core.stages.coarse import FpfhCoarse, get_fpfh
from relato_core.stages.hypotheses import Hypothesis
from relato_core.stages.prepare import Cloud
from relato_core.stages.verify import Verdict

__all__ = ['FALLBACKS', 'FpfhFallback', 'get_fallback']


class FpfhFallback:
    """FPFH + RANSAC (the coarse stage's own implementation) as one more hypothesis."""

    def __init__(
        self,
        fpfh: FpfhCoarse,
        confident_fitness: float,
        max_correction: float,
        max_correction_deg: float,
    ) -> None:
        self.fpfh = fpfh
        self.confident_fitness = confident_fitness
        self.max_correction = max_correction
        self.max_correction_deg = max_correction_deg

    def wanted(self, verdict: Verdict) -> bool:
        """Whether the classical global stage should check ``verdict``."""
        if not verdict.success:
            return bool({'low_fitness', 'high_rmse', 'ambiguous'} & set(verdict.reasons))
        best = verdict.best
        if best.fitness < self.confident_fitness:
            return True
        re, te = transform_errors(best.transform, best.init)
        return bool(re > self.max_correction_deg or te > self.max_correction)

    def __call__(self, src: Cloud, tgt: Cloud) -> list[Hypothesis]:
        T = self.fpfh(src, tgt).coarse
        return [Hypothesis('fallback', T.copy(), T.copy())]


def _fpfh(config: RelatoConfig) -> FpfhFallback | None:
    p = config.pipeline
    if p.coarse != 'network':  # only the network's answer is checked
        return None
    fpfh = get_fpfh(config)
    return FpfhFallback(fpfh, p.confident_fitness, p.max_correction, p.max_correction_deg)


def _none(config: RelatoConfig) -> None:
    return None


# pipeline.fallback -> factory(config) of a fallback (None: no fallback)
FALLBACKS: dict[str, Callable[[RelatoConfig], Any]] = {'fpfh': _fpfh, 'none': _none}


def get_fallback(config: RelatoConfig) -> Any:
    """The fallback named by ``pipeline.fallback`` (``None`` when there is none)."""
    return FALLBACKS[config.pipeline.fallback](config)

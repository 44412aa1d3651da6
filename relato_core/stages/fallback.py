"""Stage 7, fallback: a classical global estimate when the network's answer is not clearly right.

Asked when the answer failed for a poor or ambiguous score, and when it passed but is not
clearly right: fitness below ``verify.confident_fitness``, or refinement moved the network's
estimate farther than ``verify.max_correction``/``max_correction_deg`` (the estimate was outside
the refiner's basin, so a wrong local minimum is possible). Degenerate geometry stays a failure:
another start cannot make it observable. Chosen by ``pipeline.fallback`` from :data:`FALLBACKS`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from relato_core.config import RelatoConfig, VerifyConfig
from relato_core.stage_registry import coarse_abilities, reads
from relato_core.stages.coarse import FpfhCoarse, get_fpfh
from relato_core.stages.hypotheses import Hypothesis
from relato_core.stages.prepare import Cloud
from relato_core.stages.verify import Verdict, not_clearly_right

__all__ = ['FALLBACKS', 'FallbackStage', 'FpfhFallback', 'get_fallback']


class FallbackStage(Protocol):
    """A fallback: whether a verdict needs it, and its hypotheses."""

    def wanted(self, verdict: Verdict) -> bool: ...

    def __call__(self, src: Cloud, tgt: Cloud) -> list[Hypothesis]: ...


class FpfhFallback:
    """FPFH + RANSAC (the coarse stage's own implementation) as one more hypothesis, asked as
    the ``verify`` section's ``confident_fitness`` / ``max_correction*`` say."""

    def __init__(self, fpfh: FpfhCoarse, verify: VerifyConfig) -> None:
        self.fpfh = fpfh
        self.verify = verify

    def wanted(self, verdict: Verdict) -> bool:
        """Whether the classical global stage should check ``verdict``."""
        return not_clearly_right(verdict, self.verify)

    def __call__(self, src: Cloud, tgt: Cloud) -> list[Hypothesis]:
        T = self.fpfh(src, tgt).coarse
        return [Hypothesis('fallback', T.copy(), T.copy())]


@reads('pipeline', 'verify', get_fpfh)
def _fpfh(config: RelatoConfig) -> FallbackStage | None:
    if not coarse_abilities(config.pipeline.coarse).checked_by_fallback:
        return None
    return FpfhFallback(get_fpfh(config), config.verify)


@reads()
def _none(config: RelatoConfig) -> FallbackStage | None:
    return None


# pipeline.fallback -> factory(config) of a fallback (None: no fallback); names: stage_registry
FALLBACKS: dict[str, Callable[[RelatoConfig], FallbackStage | None]] = {
    'fpfh': _fpfh,
    'none': _none,
}


@reads('pipeline', *FALLBACKS.values())
def get_fallback(config: RelatoConfig) -> FallbackStage | None:
    """The fallback named by ``pipeline.fallback`` (``None`` when there is none)."""
    return FALLBACKS[config.pipeline.fallback](config)

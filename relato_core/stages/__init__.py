"""relato_core.stages: one file per registration stage, each built by ``get_X(config)``.

``prepare -> coarse -> hypotheses -> refine -> verify (covariance) -> fallback``; the
:class:`~relato_core.registrar.Registrar` composes them (the odometry's scan-to-local-map
tracking is :mod:`relato_core.odometry`'s; before it, each scan's motion compensation is
:mod:`~relato_core.stages.deskew`'s). The switchable ones are chosen by name from a registry
dict (:data:`COARSE`, :data:`REFINERS`, :data:`FALLBACKS`, :data:`COMPENSATORS`) keyed by the names
of :mod:`relato_core.stage_registry`, which config validation reads (without importing a
stage) and which says what each coarse stage can do (:class:`CoarseStage` declares it).
"""

from relato_core.stages.coarse import COARSE, Coarse, CoarseStage, get_coarse
from relato_core.stages.covariance import get_covariance
from relato_core.stages.deskew import COMPENSATORS, Compensation, Compensator, get_compensator
from relato_core.stages.fallback import FALLBACKS, FallbackStage, get_fallback
from relato_core.stages.hypotheses import Hypothesis, get_hypotheses
from relato_core.stages.prepare import Cloud, ensure_points, get_preparer
from relato_core.stages.refine import REFINERS, SCORE_POINTS, LocalRefiner, get_refine
from relato_core.stages.verify import Verdict, get_verify

__all__ = [
    'COARSE',
    'COMPENSATORS',
    'FALLBACKS',
    'REFINERS',
    'SCORE_POINTS',
    'Cloud',
    'Coarse',
    'CoarseStage',
    'Compensation',
    'Compensator',
    'FallbackStage',
    'Hypothesis',
    'LocalRefiner',
    'Verdict',
    'ensure_points',
    'get_coarse',
    'get_compensator',
    'get_covariance',
    'get_fallback',
    'get_hypotheses',
    'get_preparer',
    'get_refine',
    'get_verify',
]

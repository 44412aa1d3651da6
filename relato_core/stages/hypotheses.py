"""Stage 3, hypotheses: the distinct transforms worth refining, most trusted first.

The coarse stage's lead (refined) estimate, its other (coarse) one, the 180-degree flip of the
lead about the source's z axis, the network's candidates and the initial guess; two closer than
``hypotheses.distinct_rotation_deg`` and ``distinct_translation`` are one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relato_core.config import HypothesesConfig, RelatoConfig
from relato_core.geometry import rot_z, transform_errors
from relato_core.stage_registry import reads
from relato_core.stages.coarse import Coarse

__all__ = ['Hypothesis', 'Hypotheses', 'Distinct', 'get_hypotheses']

_FLIP = rot_z(np.pi)


@dataclass
class Hypothesis:
    """One transform tried: where it started, where refinement took it, how well it scores."""

    label: str
    init: np.ndarray
    transform: np.ndarray
    prescore: float = 0.0
    fitness: float = 0.0
    rmse: float = float('inf')
    hessian: np.ndarray | None = None  # (6, 6) x, y, z, roll, pitch, yaw
    residual_variance: float = 1.0


class Distinct:
    """Whether two transforms are the same hypothesis (closer than both thresholds of the
    ``hypotheses`` section)."""

    def __init__(self, config: HypothesesConfig) -> None:
        self.rotation_deg = config.distinct_rotation_deg
        self.translation = config.distinct_translation

    def same(self, A: np.ndarray, B: np.ndarray) -> bool:
        re, te = transform_errors(A, B)
        return bool(re < self.rotation_deg and te < self.translation)


class Hypotheses:
    """Builds the hypotheses of one call."""

    def __init__(self, config: HypothesesConfig) -> None:
        self.all = config.alternatives
        self.use_refined = config.use_refined
        self.distinct = Distinct(config)

    def __call__(self, coarse: Coarse, initial_guess: np.ndarray | None) -> list[Hypothesis]:
        lead, other = coarse.refined, coarse.coarse
        lead_label, other_label = coarse.labels
        if not self.use_refined:
            lead, other = other, lead
            lead_label, other_label = other_label, lead_label
        items: list[tuple[str, np.ndarray | None]] = [(lead_label, lead)]
        if self.all:
            items.append((other_label, other))
            if lead is not None:
                items.append(('flip', lead @ _FLIP))
            items += [(f'candidate{i}', T) for i, T in enumerate(coarse.candidates)]
        if initial_guess is not None:
            items.append(('guess', np.asarray(initial_guess, np.float64).reshape(4, 4)))
        if all(T is None for _, T in items):
            items.append(('identity', np.eye(4)))
        out: list[Hypothesis] = []
        for label, T in items:
            if T is None or not np.all(np.isfinite(T)):
                continue
            if any(self.distinct.same(T, h.init) for h in out):
                continue
            out.append(Hypothesis(label, T.copy(), T.copy()))
        return out


@reads('hypotheses')
def get_hypotheses(config: RelatoConfig) -> Hypotheses:
    """The hypotheses stage of the ``hypotheses`` section."""
    return Hypotheses(config.hypotheses)

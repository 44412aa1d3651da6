"""Stage 5, verify: pick the best-scoring hypothesis and say whether it can be trusted.

The reasons not to trust it: too few points (:meth:`Verify.too_few`), low fitness, high inlier
RMSE, an equally good distinct rival (ambiguous), degenerate geometry (the covariance stage's
Hessian has a nearly unobservable direction), a start no global stage produced (the
caller's guess, or identity) that refinement moved out of its capture range to an unconvincing
fit (unconfirmed), and a world that repeats (aliased): an answer that passes everything else is
searched for aliases, distinct poses with nearly its discriminating support (a corridor's next
door, a symmetric hall's half turn: :mod:`relato_core.ambiguity`, ``verify.ambiguity*``); an
aliased answer is refused, its covariance widened by the aliases' spread. An answer near the
caller's guess (tracking's prediction) ignores aliases far from the guess: the prior tells
them apart. A hypothesis that tilts the source's vertical by more than ``max_tilt_deg`` is no
motion of a sensor between two scans (a room turned upside down fits its walls): it is no
answer and no rival (tilted, when every hypothesis is).

Sparse clouds (``verify.adaptive``; fewer than ``sparse_points`` valid points in either scan, an
8- or 16-beam sensor) get gates scaled to them: their few rings make the ground a set of circles
that constrain yaw hardly at all, so the degeneracy gate is ``sparse_max_degeneracy``, and a
point far from the rings of the other scan's beams is no inlier, so the fitness gate is
``sparse_min_fitness``; and those rings, which travel with the sensor, fit themselves at zero
motion, so a network answer that refinement moved farther than ``max_slide`` (to the rings'
alignment, the distance driven away) is refused as ``slid``.

Wide rings (either scan's rings ``sparse_ring_spacing`` degrees apart or more, read from its
points: a VLP-16's 2 deg, an OS0-32's 2.9 deg, whatever the point count of its spin) get the
fitness gate ``ring_min_fitness`` only: a point of one scan lies up to half that spacing (times
its range) from the other's rings, so fewer points of a right answer are inliers (at ~8 m, right
VLP-16 and OS0-32 answers scored 0.25-0.30 against the dense gate's 0.3, wrong ones up to 0.22),
while their refinement still converges from afar (the ``slid`` check refused 13 right answers of
320 there, from candidates it had moved 1.6-8.9 m onto them).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from relato_core import covariance as cov
from relato_core.ambiguity import (
    Ambiguity,
    AmbiguitySettings,
    AmbiguityTarget,
    alias_covariance,
    ambiguity,
)
from relato_core.config import RelatoConfig, VerifyConfig
from relato_core.geometry import transform_errors
from relato_core.stage_registry import reads
from relato_core.stages.hypotheses import Distinct, Hypothesis
from relato_core.stages.prepare import Cloud

__all__ = ['Verdict', 'Verify', 'get_alias_settings', 'get_verify', 'not_clearly_right']

_AXES = ('x', 'y', 'z', 'roll', 'pitch', 'yaw')
# The classical fallback's answer overrules a distinct answer of the network only by this many
# times min_hypothesis_margin (else: ambiguous). Found on a simulated 32-beam street 8 m apart:
# FPFH + RANSAC landed one period of the facades along (7.7 m off) and fitted 0.428 against the
# network's right answer's 0.371, past the plain margin; a repeated scene fits either.
_OVERRULE_FACTOR = 2.0


@dataclass
class Verdict:
    """The chosen hypothesis and whether to trust it."""

    best: Hypothesis
    covariance: np.ndarray
    success: bool
    message: str
    # low_fitness high_rmse ambiguous aliased degenerate unconfirmed slid tilted
    reasons: list[str] = field(default_factory=list)
    ambiguity: Ambiguity | None = None  # the search for aliases (None: not run)


class Verify:
    """The trust checks of the ``verify`` section (``enabled: false``: every answer passes).

    Args:
        covariance: the covariance stage.
        distinct: when a rival is another answer (the ``hypotheses`` section's).
        config: the ``verify`` section.
        threads: KD-tree threads of the search for aliases.
    """

    def __init__(
        self,
        covariance: Callable[[Hypothesis, Cloud, Cloud], np.ndarray],
        distinct: Distinct,
        config: VerifyConfig,
        threads: int = 1,
    ) -> None:
        self.covariance = covariance
        self.distinct = distinct
        self.config = config
        self.aliases = _alias_settings(config, distinct, threads)

    @property
    def min_points(self) -> int:
        """Scans with fewer valid points are not registered."""
        return self.config.min_points

    def too_few(self, src: Cloud, tgt: Cloud) -> str | None:
        """The reason registration cannot be attempted, or ``None``."""
        for name, c in (('source', src), ('target', tgt)):
            if c.num_valid < self.min_points or not c.usable:
                return (
                    f'too few points: {name} has {c.num_valid} valid points (< {self.min_points})'
                )
        return None

    def sparse(self, src: Cloud, tgt: Cloud) -> bool:
        """Whether the pair gets the sparse-cloud gates (``adaptive`` and either scan has fewer
        than ``sparse_points`` valid points)."""
        c = self.config
        return c.adaptive and min(src.num_valid, tgt.num_valid) < c.sparse_points

    def wide_rings(self, src: Cloud, tgt: Cloud) -> bool:
        """Whether either scan's rings are ``sparse_ring_spacing`` degrees apart or more
        (``adaptive``; a VLP-16, an OS0-32; an HDL-32E's 1.33 deg is not)."""
        c = self.config
        spacing = max(src.ring_spacing, tgt.ring_spacing)
        return c.adaptive and c.sparse_ring_spacing > 0.0 and spacing >= c.sparse_ring_spacing

    def __call__(
        self,
        refined: list[Hypothesis],
        src: Cloud,
        tgt: Cloud,
        guess: np.ndarray | None = None,
        radius: tuple[float, float] | None = None,
    ) -> Verdict:
        """The verdict on the best of ``refined`` (``guess``: the caller's initial guess; an
        answer near it is not refused for aliases far from it; ``radius``: ``(deg, m)``, how far
        the caller's guess may be off, default ``ambiguity_guess_deg`` / ``_radius``)."""
        ranked = sorted(refined, key=lambda h: (-h.fitness, h.rmse))
        c = self.config
        reasons: dict[str, str] = {}
        upright = [h for h in ranked if _tilt_deg(h.transform) <= c.max_tilt_deg]
        if c.enabled and upright:
            ranked = upright  # a rival the sensor cannot have moved to is no rival either
        elif c.enabled:
            tilt = _tilt_deg(ranked[0].transform)
            reasons['tilted'] = (
                f'tilted: the answer turns the vertical by {tilt:.0f} deg (> max_tilt_deg '
                f'{c.max_tilt_deg}: a room turned upside down fits its walls, a sensor does not '
                'move so)'
            )
        best = ranked[0]
        covariance = self.covariance(best, src, tgt)
        if not c.enabled:
            return Verdict(best, covariance, True, 'ok (verification off)')
        sparse = self.sparse(src, tgt)
        if sparse:
            min_fitness = c.sparse_min_fitness
        elif self.wide_rings(src, tgt):
            min_fitness = c.ring_min_fitness
        else:
            min_fitness = c.min_fitness
        if best.fitness < min_fitness:
            reasons['low_fitness'] = f'low fitness {best.fitness:.3f} < {min_fitness}'
        if best.rmse > c.max_inlier_rmse:
            reasons['high_rmse'] = f'high inlier RMSE {best.rmse:.3f} m > {c.max_inlier_rmse}'
        for rival in ranked[1:]:
            if self.distinct.same(rival.transform, best.transform):
                continue
            margin = c.min_hypothesis_margin
            if best.label == 'fallback' and rival.label != 'fallback':
                margin *= _OVERRULE_FACTOR
            if rival.fitness > best.fitness - margin:
                reasons['ambiguous'] = (
                    f'ambiguous: {rival.label} scores {rival.fitness:.3f} vs '
                    f'{best.label} {best.fitness:.3f}'
                )
                break
        unbacked = self._unbacked_correction(best)
        if unbacked:
            reasons['unconfirmed'] = unbacked
        if sparse and best.label not in ('guess', 'identity'):
            _, slide = transform_errors(best.transform, best.init)
            if slide > c.max_slide:
                reasons['slid'] = (
                    f'slid: refinement moved the {best.label} {slide:.1f} m (> max_slide '
                    f'{c.max_slide} m, a sparse cloud: its rings fit themselves)'
                )
        max_degeneracy = c.sparse_max_degeneracy if sparse else c.max_degeneracy
        if best.hessian is not None and max_degeneracy > 0.0:
            ratio, weak = cov.degeneracy(best.hessian, src.length)
            if ratio < max_degeneracy:
                axis = _AXES[int(np.argmax(np.abs(weak)))]
                reasons['degenerate'] = (
                    f'degenerate geometry: weakest direction ~{axis} ({ratio:.1e})'
                )
        found = None
        if not reasons and c.ambiguity:
            found = self.search_aliases(best, ranked[1:], src, tgt, guess, radius)
            if found is not None and found.ambiguous:
                reasons['aliased'] = found.message()
                spread = alias_covariance(best.transform, found.aliases, c.ambiguity_ratio)
                covariance = covariance + spread  # the pose may be any of them
        message = '; '.join(reasons.values()) or 'ok'
        return Verdict(best, covariance, not reasons, message, list(reasons), found)

    def search_aliases(
        self,
        best: Hypothesis,
        rivals: list[Hypothesis],
        src: Cloud,
        tgt: Cloud,
        guess: np.ndarray | None = None,
        radius: tuple[float, float] | None = None,
    ) -> Ambiguity | None:
        """The search for aliases of ``best`` (:func:`relato_core.ambiguity.ambiguity`), the
        distinct ``rivals`` compared too; aliases farther than twice ``radius`` from ``guess``
        are dropped when ``best`` is within it. ``None``: the target has no normals (too few
        points)."""
        if not tgt.usable or len(src.points) == 0:
            return None
        target = AmbiguityTarget(tgt.points, tgt.gicp.normals()[:, :3], tgt.gicp, tgt.tree)
        others = [(h.label, h.transform) for h in rivals]
        found = ambiguity(src.points, target, best.transform, self.aliases, others)
        near = self._near_guess(guess, radius)
        if near is not None and near(best.transform):
            found.keep(
                [a for a in found.aliases if near(a.transform, 2.0)], self.aliases.max_ratio
            )
        return found

    def _near_guess(
        self, guess: np.ndarray | None, radius: tuple[float, float] | None = None
    ) -> Callable[..., bool] | None:
        """Whether a transform is within ``radius`` (``(deg, m)``; default
        ``ambiguity_guess_deg`` / ``_radius``; times a factor) of the guess; ``None`` without a
        guess or with a translation radius 0."""
        c = self.config
        fixed = (c.ambiguity_guess_deg, c.ambiguity_guess_radius)
        deg, metres = fixed if radius is None else radius
        if guess is None or metres <= 0.0:
            return None
        G = np.asarray(guess, np.float64).reshape(4, 4)

        def near(T: np.ndarray, factor: float = 1.0) -> bool:
            re, te = transform_errors(T, G)
            return bool(te <= factor * metres and re <= factor * deg)

        return near

    def _unbacked_correction(self, best: Hypothesis) -> str | None:
        """Why a local start's answer is not trusted, or ``None``.

        A start that no global stage produced (the caller's guess, or identity) is refined by
        GICP alone; when refinement had to move it farther than ``max_correction`` /
        ``max_correction_deg`` it left the refiner's capture range and may have slid into
        another local minimum (along a street the ground and the facades fit any shift), so
        only a confident fitness (``confident_fitness``) lets it pass. The network's answer
        gets the same test from the fallback stage.
        """
        c = self.config
        if best.label not in ('guess', 'identity') or best.fitness >= c.confident_fitness:
            return None
        re, te = transform_errors(best.transform, best.init)
        if re <= c.max_correction_deg and te <= c.max_correction:
            return None
        return (
            f'unconfirmed: refinement moved the {best.label} {te:.1f} m, {re:.1f} deg (beyond '
            f'max_correction) to a fitness of only {best.fitness:.3f} < {c.confident_fitness}'
        )


def _tilt_deg(T: np.ndarray) -> float:
    """Degrees between the source's vertical moved by ``T`` and the target's."""
    return float(np.degrees(np.arccos(np.clip(T[2, 2], -1.0, 1.0))))


def _alias_settings(
    config: VerifyConfig, distinct: Distinct | None, threads: int
) -> AmbiguitySettings:
    """The search for aliases of the ``verify`` section; an alias nearer than ``distinct``
    (None: :class:`AmbiguitySettings`' 1 m / 5 deg) is the pose itself."""
    near = {} if distinct is None else {'min_separation': distinct.translation,
                                        'min_turn_deg': distinct.rotation_deg}  # fmt: skip
    return AmbiguitySettings(
        max_ratio=config.ambiguity_ratio,
        search_range=config.ambiguity_range,
        inlier_distance=config.inlier_distance,
        half_turn=config.ambiguity_half_turn,
        threads=threads,
        **near,
    )


@reads('verify', 'pipeline')
def get_alias_settings(config: RelatoConfig) -> AmbiguitySettings | None:
    """The search for aliases of the ``verify`` section (None: ``ambiguity`` off) for a caller
    that verifies without the pipeline's hypotheses (the odometry's start): an alias nearer
    than 1 m / 5 deg is the pose itself (the ``hypotheses`` section's default distinctness)."""
    if not config.verify.ambiguity:
        return None
    return _alias_settings(config.verify, None, config.pipeline.threads)


@reads('hypotheses', 'verify', 'pipeline')
def get_verify(
    config: RelatoConfig, covariance: Callable[[Hypothesis, Cloud, Cloud], np.ndarray]
) -> Verify:
    """The verify stage of ``config`` around a covariance stage."""
    return Verify(covariance, Distinct(config.hypotheses), config.verify, config.pipeline.threads)


def not_clearly_right(verdict: Verdict, config: VerifyConfig) -> bool:
    """Whether another start could still do better than ``verdict``: it failed for a poor or
    ambiguous score, or it passed but not clearly (fitness below ``confident_fitness``, or the
    refiner moved its start farther than ``max_correction``/``max_correction_deg``: the start
    was outside the refiner's basin, so a wrong local minimum is possible). Degenerate
    geometry is not: no other start makes it observable. The network's further passes and
    the classical fallback are asked on this."""
    if not verdict.success:
        retry = {'low_fitness', 'high_rmse', 'ambiguous', 'unconfirmed', 'tilted'}
        return bool(retry & set(verdict.reasons))
    best = verdict.best
    if best.fitness < config.confident_fitness:
        return True
    re, te = transform_errors(best.transform, best.init)
    return bool(re > config.max_correction_deg or te > config.max_correction)

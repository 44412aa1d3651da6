"""The motion prediction: several motion models, and how far each has been off.

A constant body twist (KISS-ICP's model) predicts a car well: its translation turns with the
heading. It predicts a sensor that spins while it travels straight badly: a steady +90 deg per
scan at 2 Hz turns the predicted translation by 45 deg (2.3 m off on the drive 0005 at 1.7 m a
scan), where the motion itself is as steady as a car's. :func:`hypotheses` gives the models
that a tracker tries in turn:

* ``body``: the last increment's body twist, repeated;
* ``odom``: its turn rate, with the last velocity held in ``odom`` (a spin, a swing of a
  hand-held sensor while the walk goes on);
* ``still``: no motion at all (a stop, a turn rate that reversed).

:class:`MotionPrior` remembers each model's recent errors (rotation and translation apart: a
hand-held sensor's prediction errs by tens of degrees and a few decimetres, a car's by a fraction
of a degree and centimetres), orders the models by them, and says how far the best one may be
off: ``3 x`` its RMS error, never below the ``verify`` section's ``ambiguity_guess_deg`` /
``ambiguity_guess_radius``. The global path's alias search judges by that radius: an alias
farther from the prediction than the prediction can be wrong is no contender, one within it is.

There is no prior without a motion model: at a start, after a reset, after a gap (the
extrapolated motion is the least reliable part then) and after the reference was replaced, the
odometry passes none and the answer gets the full alias check.

Example:
    >>> prior = MotionPrior(5.0, 1.0)
    >>> prior.radius()  # (deg, m): nothing measured yet, the floors
    (5.0, 1.0)
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from relato_core.config import VerifyConfig
from relato_core.geometry import transform_errors
from relato_core.geometry.se3 import se3_exp

__all__ = ['MODELS', 'MotionPrior', 'Prediction', 'get_prior', 'hypotheses']

# The motion models, in the order tried before any error is known.
MODELS = ('body', 'odom', 'still')
# Prediction errors remembered (trusted scans): a few seconds at 2 Hz, a second at 10 Hz.
_WINDOW = 8
# The radius in RMS errors: a prediction error beyond it is a 3-sigma event.
_SIGMAS = 3.0
# Errors measured before a model's prediction counts as steady (MotionPrior.steady), and the
# RMS errors that must be within a refinement's reach.
_STEADY = 3
_REACH = 2.0


def hypotheses(
    twist: np.ndarray, velocity: np.ndarray, rotation: np.ndarray, dt: float
) -> dict[str, np.ndarray]:
    """Each model's ``(4, 4)`` increment ``T_ref_curr`` over ``dt`` seconds.

    Args:
        twist: ``(6,)`` the last body twist (translation first).
        velocity: ``(3,)`` m/s, the last velocity in ``odom``.
        rotation: ``(3, 3)`` the reference scan's orientation in ``odom``.
        dt: seconds from the reference scan.
    """
    body = se3_exp(np.asarray(twist, np.float64) * dt)
    odom = body.copy()
    odom[:3, 3] = np.asarray(rotation).T @ np.asarray(velocity, np.float64) * dt
    return {'body': body, 'odom': odom, 'still': np.eye(4)}


@dataclass
class Prediction:
    """One scan's prediction (:meth:`MotionPrior.predict`).

    Attributes:
        models: each model's ``(4, 4)`` increment ``T_ref_curr`` (empty: no motion known).
        starts: the increments to track from, the best model's first (identity alone when no
            motion is known).
        steady: the best model has been steady (:meth:`MotionPrior.steady`).
    """

    models: dict[str, np.ndarray] = field(default_factory=dict)
    starts: list[np.ndarray] = field(default_factory=lambda: [np.eye(4)])
    steady: bool = False


class MotionPrior:
    """Each motion model's recent errors, and the radius about the best one's prediction.

    Args:
        floor_deg: the radius's rotation never below this (degrees).
        floor_m: the radius's translation never below this (m).
    """

    def __init__(self, floor_deg: float, floor_m: float) -> None:
        self.floor = (float(floor_deg), float(floor_m))
        self._errors = {m: collections.deque[tuple[float, float]](maxlen=_WINDOW) for m in MODELS}

    def reset(self) -> None:
        """Forgets the errors (a reset, a replaced reference: the motion is unknown again)."""
        for errors in self._errors.values():
            errors.clear()

    def update(self, predicted: dict[str, np.ndarray], found: np.ndarray) -> None:
        """Counts one scan: each model's ``(4, 4)`` predicted increment and the trusted one."""
        for model, T in predicted.items():
            re, te = transform_errors(found, T)
            self._errors[model].append((float(re), float(te)))

    @property
    def count(self) -> int:
        """Scans counted (since the last reset, at most ``_WINDOW``)."""
        return len(self._errors['body'])

    def _rms(self, model: str) -> np.ndarray | None:
        errors = self._errors[model]
        return np.sqrt(np.mean(np.square(np.asarray(errors)), axis=0)) if errors else None

    def order(self) -> list[str]:
        """The models, best first: by their RMS errors as shares of the floors (degrees and
        metres made comparable), summed; :data:`MODELS`' order while nothing is measured."""

        def cost(model: str) -> tuple[bool, float]:
            rms = self._rms(model)
            if rms is None:  # after every measured one
                return True, float(MODELS.index(model))
            return False, float(rms[0] / self.floor[0] + rms[1] / self.floor[1])

        return sorted(MODELS, key=cost)

    def steady(self, deg: float, metres: float) -> bool:
        """Whether the best model has been right to within ``deg`` / ``metres`` (``2 x`` its
        RMS, unfloored: most of its predictions are) on at least ``_STEADY`` scans: a large
        motion predicted so well is within a local refinement's reach however large it is (a
        steady spin). The refinement checks its own correction; this only spares it starts
        that would mostly fail."""
        if self.count < _STEADY:
            return False
        rms = self._rms(self.order()[0])
        return bool(rms is not None and _REACH * rms[0] <= deg and _REACH * rms[1] <= metres)

    def predict(
        self,
        motion: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None,
        reach: tuple[float, float],
    ) -> Prediction:
        """A scan's :class:`Prediction`: every model's increment
        (:func:`hypotheses` of ``motion``, ``(twist, velocity, rotation, dt)``; ``None``: no
        motion known), the starts best first, and whether the best model is steady within
        ``reach`` (``(deg, m)``, the refinement's correction bounds)."""
        if motion is None:
            return Prediction()
        models = hypotheses(*motion)
        starts = [models[m] for m in self.order()]
        return Prediction(models, starts, self.steady(*reach))

    def radius(self) -> tuple[float, float]:
        """``(deg, m)``: how far the best model's next prediction may be off (``3 x`` its RMS,
        floored)."""
        rms = self._rms(self.order()[0])
        if rms is None:
            return self.floor
        return (max(self.floor[0], _SIGMAS * float(rms[0])),
                max(self.floor[1], _SIGMAS * float(rms[1])))  # fmt: skip


def get_prior(verify: VerifyConfig) -> MotionPrior:
    """The prior of the ``verify`` section's floors (``ambiguity_guess_deg`` / ``_radius``)."""
    return MotionPrior(verify.ambiguity_guess_deg, verify.ambiguity_guess_radius)

"""The one registration protocol: every method, ours and the peers, answers the same way.

A method is anything with ``register(source, target, initial_guess=None)`` returning a
:class:`RegistrationResult`; the benchmark, the ``relato register`` command, the node's service
and the odometry use nothing else. What the odometry needs beyond that is declared here too:
:class:`ClosableRegistration` (a registrar holding a process or a helper, such as the
cross-check's) and :class:`OdometryRegistration` (the global path's: its input floor and
priming).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from relato_core.covariance import UNKNOWN_COVARIANCE

__all__ = [
    'ClosableRegistration',
    'OdometryRegistration',
    'Registration',
    'RegistrationResult',
    'failure',
]


@dataclass
class RegistrationResult:
    """The answer for one pair (transforms are ``(4, 4)`` float64 ``T_target_source``).

    Attributes:
        transform: the method's answer.
        network_transform: the network's refined estimate before classical refinement
            (``None`` unless the coarse stage is the network).
        coarse_transform: the global stage's coarse estimate (``None`` when there is none).
        fitness: share of source points within the inlier distance of the target.
        inlier_rmse: RMSE (m) of those inliers.
        covariance: ``(6, 6)`` in ``x, y, z, roll, pitch, yaw`` (source frame, m and rad).
        success: whether the answer can be trusted.
        message: ``'ok'``, or why not.
        timings: milliseconds; always ``total`` (the pipeline adds ``preprocess, network,
            refine, verify`` and ``fallback`` when the classical global stage stepped in).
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


@runtime_checkable
class Registration(Protocol):
    """A pair registration method."""

    def register(
        self, source: np.ndarray, target: np.ndarray, initial_guess: np.ndarray | None = None
    ) -> RegistrationResult:
        """``T_target_source`` for two ``(N, 3+)`` clouds (m)."""
        ...


@runtime_checkable
class ClosableRegistration(Registration, Protocol):
    """A registration method that holds resources (a child process, a helper) until closed.

    ``relato_core.registrar.Registrar`` and ``relato_core.remote.RemoteRegistrar`` are.
    """

    def close(self) -> None:
        """Releases them; a later ``register`` may start them again."""
        ...


@runtime_checkable
class OdometryRegistration(Registration, Protocol):
    """What the odometry's global path needs of a registrar (``Registrar``)."""

    def register(
        self,
        source: np.ndarray,
        target: np.ndarray,
        initial_guess: np.ndarray | None = None,
        guess_radius: tuple[float, float] | None = None,
    ) -> RegistrationResult:
        """``T_target_source``; ``guess_radius`` ``(deg, m)``: how far the guess may be off
        (an answer within it is not refused for aliases beyond twice it)."""
        ...

    @property
    def min_points(self) -> int:
        """Scans with fewer valid points are not registered."""
        ...

    def prime(self, points: np.ndarray, pending: Callable[[], bool] | None = None) -> bool:
        """Prepares ``(N, 3+)`` points now, so that a later pair with them as its target finds
        that work done (the odometry calls it while the next scan is awaited); stops between
        its steps once ``pending()`` is True. Returns whether it did every step.

        Raises:
            DataError: not an ``(N, 3+)`` array.
        """
        ...


def failure(transform: np.ndarray, message: str, timings: dict[str, float]) -> RegistrationResult:
    """A result that must not be trusted: ``transform`` held, covariance unknown."""
    return RegistrationResult(
        transform=np.asarray(transform, np.float64).reshape(4, 4).copy(),
        network_transform=None,
        coarse_transform=None,
        fitness=0.0,
        inlier_rmse=float('inf'),
        covariance=np.eye(6) * UNKNOWN_COVARIANCE,
        success=False,
        message=message,
        timings=timings,
    )

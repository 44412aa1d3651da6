"""The inference facade: ``Registrar().register(source, target)`` -> a transform you can trust.

It composes the stages of :mod:`relato_core.stages`, each built by its factory from the config,
and owns the network (loaded on first use, shareable with another registrar).

Example:
    >>> from relato_core.registrar import Registrar
    >>> res = Registrar().register(source, target)  # doctest: +SKIP
    >>> res.transform, res.success, res.message  # doctest: +SKIP
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.protocol import RegistrationResult, failure
from relato_core.stages import (
    get_coarse,
    get_covariance,
    get_fallback,
    get_hypotheses,
    get_preparer,
    get_refine,
    get_verify,
)

__all__ = ['Network', 'Registrar', 'RegistrationResult']


class Network:
    """The network estimator of one config, built once on first use (thread-safe).

    Args:
        config: the ``model`` and ``preprocess`` sections are used.
        estimator: an already built estimator (tests, or one loaded elsewhere).
    """

    def __init__(self, config: RelatoConfig, estimator: Any = None) -> None:
        self.config = config
        self._estimator = estimator
        self._lock = threading.Lock()

    def __call__(self) -> Any:
        """The loaded :class:`~relato_core.model.inference.NetworkEstimator`.

        Raises:
            WeightsError: the weights cannot be loaded.
        """
        with self._lock:
            if self._estimator is None:
                from relato_core.model.inference import NetworkEstimator

                self._estimator = NetworkEstimator(self.config)
            return self._estimator


class Registrar:
    """Registers pairs of LiDAR scans with the configured stages.

    Args:
        config: the configuration (default: the shipped defaults).
        network: a :class:`Network` to share (or a ready estimator); default: its own.
    """

    def __init__(self, config: RelatoConfig | None = None, network: Any = None) -> None:
        self.config = (config or RelatoConfig()).validate()
        self.network = network if isinstance(network, Network) else Network(self.config, network)
        self.prepare = get_preparer(self.config)
        self.coarse = get_coarse(self.config, self.network)
        self.hypotheses = get_hypotheses(self.config)
        self.refine = get_refine(self.config)
        self.verify = get_verify(self.config, get_covariance(self.config))
        self.fallback = get_fallback(self.config)
        self._pool: ThreadPoolExecutor | None = None  # the second preparation thread
        self._pool_lock = threading.Lock()

    @property
    def min_points(self) -> int:
        """Scans with fewer valid points are not registered."""
        return self.config.pipeline.min_points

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
            src, tgt = self._prepare_pair(source, target)
        reason = self.verify.too_few(src, tgt)
        if reason is not None:
            guess = np.eye(4) if initial_guess is None else np.asarray(initial_guess, float)
            for key in ('network', 'refine', 'verify'):
                ms.setdefault(key, 0.0)
            ms['total'] = (time.perf_counter() - start) * 1e3
            return failure(guess, reason, ms)
        with _timed(ms, 'network'):
            coarse = self.coarse(src, tgt)
        with _timed(ms, 'refine'):
            refined = self.refine(self.hypotheses(coarse, initial_guess), src, tgt)
        with _timed(ms, 'verify'):
            verdict = self.verify(refined, src, tgt)
        if self.fallback is not None and self.fallback.wanted(verdict):
            with _timed(ms, 'fallback'):
                refined += self.refine(self.fallback(src, tgt), src, tgt)
                verdict = self.verify(refined, src, tgt)
        ms['total'] = (time.perf_counter() - start) * 1e3
        ranked = sorted(refined, key=lambda h: (-h.fitness, h.rmse))
        return RegistrationResult(
            transform=verdict.best.transform.copy(),
            network_transform=coarse.refined if self.config.pipeline.coarse == 'network' else None,
            coarse_transform=coarse.coarse,
            fitness=verdict.best.fitness,
            inlier_rmse=verdict.best.rmse,
            covariance=verdict.covariance,
            success=verdict.success,
            message=verdict.message,
            timings=ms,
            hypotheses=[(h.transform.copy(), h.fitness, h.rmse) for h in ranked],
        )

    def clear_cache(self) -> None:
        """Forgets the prepared clouds (cold timings)."""
        self.prepare.clear()

    def warm_up(self) -> None:
        """Loads the network and pays torch's first-call costs now (~4x a later call), so that
        the first registration a user or a benchmark times is not the slow one."""
        if self.config.pipeline.coarse == 'network':
            self.network().warm_up()

    def close(self) -> None:
        """Stops the preparation thread (a later call starts it again)."""
        with self._pool_lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    def _prepare_pair(self, source: np.ndarray, target: np.ndarray) -> tuple[Any, Any]:
        """Both clouds prepared; a pair of new clouds on two threads, each also encoded.

        The target first: in odometry it is the previous call's source, still cached (and
        then there is only one cloud to prepare). A cold pair (the service, the benchmark's
        pairs) is prepared and encoded on two threads. The gain is small (~10-15 % measured,
        docs/notes/issue12.md): most of the native calls (voxel grids, FPS, covariances) and
        the encoder's many small torch calls do not run in parallel under the GIL.
        """
        parallel = (
            self.config.pipeline.parallel_prepare
            and not self.prepare.cached(target)
            and not self.prepare.cached(source)
        )
        if not parallel:
            tgt = self.prepare(target)
            return self.prepare(source), tgt
        future = self._executor().submit(self._prepared, target, True)
        try:
            src = self._prepared(source, True)
        finally:
            tgt = future.result()
        return src, tgt

    def _prepared(self, points: np.ndarray, encode: bool) -> Any:
        cloud = self.prepare(points)
        if encode and hasattr(self.coarse, 'encode') and len(cloud.points):
            self.coarse.encode(cloud)
        return cloud

    def _executor(self) -> ThreadPoolExecutor:
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix='relato-prepare')
            return self._pool


@contextmanager
def _timed(ms: dict[str, float], key: str) -> Iterator[None]:
    t0 = time.perf_counter()
    try:
        yield
    finally:
        ms[key] = (time.perf_counter() - t0) * 1e3

"""The inference facade: ``Registrar().register(source, target)`` -> a transform you can trust.

It composes the stages of :mod:`relato_core.stages`, each built by its factory from the config,
and owns the network (loaded on first use, shareable with another registrar); the helper
process of cold pairs is scheduled by :mod:`relato_core.prepare_helper`.

Example:
    >>> from relato_core.registrar import Registrar
    >>> res = Registrar().register(source, target)  # doctest: +SKIP
    >>> res.transform, res.success, res.message  # doctest: +SKIP
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.errors import DataError
from relato_core.geometry import transform_errors
from relato_core.prepare_helper import PrepareHelper
from relato_core.preprocess import warm_up as preprocess_warm_up
from relato_core.protocol import RegistrationResult, failure
from relato_core.runtime import tune_process
from relato_core.stage_registry import reads
from relato_core.stages import (
    Cloud,
    get_coarse,
    get_covariance,
    get_fallback,
    get_hypotheses,
    get_preparer,
    get_refine,
    get_verify,
)
from relato_core.stages.verify import not_clearly_right

if TYPE_CHECKING:
    from relato_core.model.inference import NetworkEstimate, NetworkEstimator
    from relato_core.remote import RemotePreparer

__all__ = ['Network', 'Registrar', 'RegistrationResult']


@reads('model', 'preprocess', 'pipeline', 'architecture')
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

    def __call__(self) -> NetworkEstimator:
        """The loaded :class:`~relato_core.model.inference.NetworkEstimator`.

        Raises:
            WeightsError: the weights cannot be loaded.
        """
        with self._lock:
            if self._estimator is None:
                from relato_core.model.inference import NetworkEstimator

                self._estimator = NetworkEstimator(self.config)
            return self._estimator


@reads(
    'pipeline',
    'hypotheses',
    Network,
    get_preparer,
    get_coarse,
    get_hypotheses,
    get_refine,
    get_verify,
    get_covariance,
    get_fallback,
)  # the sections a change of which needs a new registrar (its stages are built once)
class Registrar:
    """Registers pairs of LiDAR scans with the configured stages.

    Args:
        config: the configuration (default: the shipped defaults).
        network: a :class:`Network` to share (or a ready estimator); default: its own.
    """

    def __init__(self, config: RelatoConfig | None = None, network: Any = None) -> None:
        self.config = (config or RelatoConfig()).validate()
        p = self.config.pipeline
        tune_process(p.keep_heap, p.blas_threads)  # process-wide (relato_core/runtime.py)
        self.network = network if isinstance(network, Network) else Network(self.config, network)
        self.prepare = get_preparer(self.config)
        self.coarse = get_coarse(self.config, self.network)
        self.hypotheses = get_hypotheses(self.config)
        self.refine = get_refine(self.config)
        self.verify = get_verify(self.config, get_covariance(self.config))
        self.fallback = get_fallback(self.config)
        self.abilities = self.coarse.abilities  # declared by the stage (stage_registry)
        self._lazy = self.config.hypotheses.lazy_passes and self.abilities.stops_early
        # refine and verify of a cold pair whose source the helper prepared (start_helper)
        wide = self.config.replace('pipeline', threads=max(p.threads, p.cold_pair_threads))
        self._wide = (get_refine(wide), get_verify(wide, get_covariance(wide)))
        self.helper = PrepareHelper(self.config)  # of cold pairs (start_helper)

    @property
    def min_points(self) -> int:
        """Scans with fewer valid points are not registered."""
        return self.verify.min_points

    def register(
        self,
        source: np.ndarray,
        target: np.ndarray,
        initial_guess: np.ndarray | None = None,
        guess_radius: tuple[float, float] | None = None,
    ) -> RegistrationResult:
        """Estimates ``T_target_source``.

        Args:
            source: ``(N, 3+)`` float array (m).
            target: ``(M, 3+)`` float array (m).
            initial_guess: optional ``(4, 4)`` ``T_target_source`` tried as one more hypothesis.
            guess_radius: ``(deg, m)``, how far the guess may be off (the odometry's motion
                prior): an answer within it is not refused for aliases beyond twice it
                (default ``verify.ambiguity_guess_deg`` / ``_radius``; ``(0, 0)``: none is).

        Returns:
            The :class:`RegistrationResult` (``success=False`` with a reason rather than a
            confident wrong pose).

        Raises:
            DataError: a cloud is not an ``(N, 3+)`` array, or the guess not a ``(4, 4)`` one.
        """
        ms: dict[str, float] = {}
        start = time.perf_counter()
        # the helper serves one call from its first job (the source) to its last (the match):
        # a concurrent call (another thread on this registrar) prepares its pair here
        seed = self._seed(initial_guess)  # before the helper is claimed: a bad guess raises
        with self.helper.claimed() as helper:
            with _timed(ms, 'preprocess'):
                src, tgt, quiet = self._prepare_pair(source, target, ms, helper, seed)
            reason = self.verify.too_few(src, tgt)
            if reason is not None:
                guess = np.eye(4) if initial_guess is None else np.asarray(initial_guess, float)
                for key in ('network', 'refine', 'verify'):
                    ms.setdefault(key, 0.0)
                ms['total'] = (time.perf_counter() - start) * 1e3
                return failure(guess, reason, ms)
            # both cores are this pair's when the helper prepared its source (it is idle now),
            # unless another process has taken one (quiet: see PrepareHelper.prepare_pair)
            used = 'helper_cpu' in ms
            refine, verify = self._wide if used and quiet else (self.refine, self.verify)
            # lazy: the first pass only, the rest when its refined answer is not clearly right
            passes = 1 if self._lazy else None
            with _timed(ms, 'network'):
                if used and self.abilities.can_encode:
                    coarse = PrepareHelper.coarse(helper, self, src, tgt, refine, ms, seed, passes)
                else:
                    coarse = self.coarse(src, tgt, seed=seed, passes=passes)
        with _timed(ms, 'refine'):
            refined = refine(self.hypotheses(coarse, initial_guess), src, tgt)
        with _timed(ms, 'verify'):
            verdict = verify(refined, src, tgt, initial_guess, guess_radius)
        if coarse.unfinished and not_clearly_right(verdict, self.config.verify):
            # the network's passes left (its encodings are cached); their hypotheses replace
            # the first pass's, so what is verified is what the eager pipeline verifies (more
            # candidates would be more chances for a wrong one to fit best)
            with _timed(ms, 'passes'):
                coarse = self.coarse(src, tgt, seed=seed)
                refined = refine(self.hypotheses(coarse, initial_guess), src, tgt)
                verdict = verify(refined, src, tgt, initial_guess, guess_radius)
        if self.fallback is not None and self.fallback.wanted(verdict):
            with _timed(ms, 'fallback'):
                refined += refine(self.fallback(src, tgt), src, tgt)
                verdict = verify(refined, src, tgt, initial_guess, guess_radius)
        ms['total'] = (time.perf_counter() - start) * 1e3
        ranked = sorted(refined, key=lambda h: (-h.fitness, h.rmse))
        return RegistrationResult(
            transform=verdict.best.transform.copy(),
            network_transform=coarse.refined if self.abilities.needs_network else None,
            coarse_transform=coarse.coarse,
            fitness=verdict.best.fitness,
            inlier_rmse=verdict.best.rmse,
            covariance=verdict.covariance,
            success=verdict.success,
            message=verdict.message,
            timings=ms,
            hypotheses=[(h.transform.copy(), h.fitness, h.rmse) for h in ranked],
        )

    def network_estimate(self, source: np.ndarray, target: np.ndarray) -> NetworkEstimate | None:
        """The network alone on a pair, with all its passes (``model.iterations``): what a
        network-only evaluation reports. ``register`` may have stopped the network after its
        first pass (``hypotheses.lazy_passes``: that pass, refined, was clearly right), so its
        ``network_transform`` is the answer the pipeline used, not always the network's best.
        Prepared clouds and encodings are reused from the cache where they are there.

        Returns:
            The estimate; ``None`` when the coarse stage runs no network.

        Raises:
            DataError: see :meth:`register`.
        """
        if not self.abilities.needs_network:
            return None
        src, tgt = self.prepare(source), self.prepare(target)  # the preparer checks them
        return self.network().estimate(src.prepared, tgt.prepared)

    def prime(self, points: np.ndarray, pending: Callable[[], bool] | None = None) -> bool:
        """Prepares ``points`` now as a target (for the network, encoded; for the refiner, its
        covariances and KD-tree), so that a later call with them as its target finds that
        work done: the odometry primes its first scan while the second is awaited.

        Args:
            points: ``(N, 3+)`` metres.
            pending: asked between the steps (prepare ~20 ms, encode ~35 ms, covariances
                ~10 ms); True stops there (a scan has arrived: the pair does the rest if it
                needs it), so that a scan waits for one step at most.

        Returns:
            Whether every step was done.

        Raises:
            DataError: not an ``(N, 3+)`` array.
        """
        stop = pending or (lambda: False)
        cloud = self.prepare(points)  # the preparer checks the array
        if stop():
            return False
        if self._encoded(cloud) and stop():
            return False
        cloud.build()
        return True

    def clear_cache(self) -> None:
        """Forgets the prepared clouds (cold timings)."""
        self.prepare.clear()

    def warm_up(self, helper: bool = True) -> None:
        """Loads the network and pays torch's first-call costs now (~4x a later call), so that
        the first registration a user or a benchmark times is not the slow one; with ``helper``
        (and ``pipeline.parallel_prepare``) also starts the preparation process of cold pairs
        and waits for it (:meth:`start_helper`). The preparation's compiled kernels are loaded
        with or without a network (the network's warm-up loads them too)."""
        if self.abilities.needs_network:
            self.network().warm_up()
        else:
            preprocess_warm_up(self.config.preprocess)
        if helper:
            self.start_helper(wait=True)

    def start_helper(self, wait: bool = False) -> bool:
        """Starts the process that prepares one cloud of a cold pair (``parallel_prepare``).

        A pair of two new clouds is then prepared on both cores: the source in the helper, the
        target here. Until the helper is ready (a few seconds: a fresh interpreter loads torch
        and the weights) pairs are prepared here, one cloud after the other.

        Args:
            wait: block until it is ready (bounded by its start timeout).

        Returns:
            Whether the helper is ready (False also without ``parallel_prepare``).
        """
        return self.helper.start(wait)

    def close(self) -> None:
        """Ends the preparation helper (a later :meth:`start_helper` starts another)."""
        self.helper.close()

    def _seed(self, initial_guess: np.ndarray | None) -> np.ndarray | None:
        """The network's first start: the initial guess (``hypotheses.seed_network``) where the
        coarse stage accepts a seed and uses it (``first_start``: it moves the source far
        enough), else ``None``. Not a guess that turns by more than
        ``hypotheses.seed_max_rotation_deg``: an
        extrapolated turn that large swings the direction of its translation with any error in
        the turn rate (a scan that spun +90 deg about the sensor while driving straight is
        predicted metres off), and a start metres off costs the network a pass; the guess is
        then a hypothesis only, as without seeding."""
        if initial_guess is None:
            return None
        T = np.asarray(initial_guess, np.float64)
        if T.size != 16:
            raise DataError(f'initial_guess must be a (4, 4) matrix, got shape {T.shape}')
        T = T.reshape(4, 4)
        h = self.config.hypotheses
        if not (h.seed_network and self.abilities.accepts_seed):
            return None
        seed = self.coarse.first_start(T)  # None if not finite
        if seed is None or transform_errors(seed, np.eye(4))[0] > h.seed_max_rotation_deg:
            return None
        return seed

    def _target_ready(self, target: np.ndarray, seed: np.ndarray | None) -> bool:
        """Whether the target needs no work here: prepared (cached) and, for a seeded pair,
        encoded as it is. The source of a seeded pair is encoded at its seed only, so the next
        pair's target (odometry: that source) is prepared but not encoded: with a seed of its
        own that pair has work on both sides and goes to the helper too. An unseeded pair
        encodes a cached target here, as before (splitting it would re-encode every odometry
        target on the other core)."""
        if not self.prepare.cached(target):
            return False
        return seed is None or self.coarse.encoded(self.prepare(target))

    def _prepare_pair(
        self,
        source: np.ndarray,
        target: np.ndarray,
        ms: dict[str, float],
        helper: RemotePreparer | None,
        seed: np.ndarray | None = None,
    ) -> tuple[Cloud, Cloud, bool]:
        """Both clouds prepared (and encoded); a pair of two new clouds on both cores.

        The target first: in odometry it is the previous call's source, still cached (and
        then there is only one cloud to prepare and encode). A pair with work on both sides (a
        cold pair: the service, the benchmark's pairs; or a seeded pair whose target is not
        encoded, :meth:`_target_ready`) with a ready helper (:meth:`start_helper`): the source is
        prepared and encoded (at ``seed``) in the helper process while this one does the
        target (:class:`~relato_core.prepare_helper.PrepareHelper`; the helper then matches the
        pair). ``ms['helper_cpu']``: the helper's CPU time for this pair (ms), when it took part.

        Returns:
            ``(source, target, quiet)``; ``quiet``: this thread had its core to itself while it
            prepared the target beside the helper.
        """
        if (
            helper is None
            or self._target_ready(target, seed)
            or self.prepare.cached(source)
            or not helper.ready()
            or not PrepareHelper.submitted(helper, source, seed)
        ):
            tgt = self.prepare(target)
            return self.prepare(source), tgt, False
        return PrepareHelper.prepare_pair(helper, self, source, target, ms)

    def prepared(self, points: np.ndarray) -> Cloud:
        """One cloud prepared and, for a stage that encodes ahead (the network), encoded."""
        cloud = self.prepare(points)
        self._encoded(cloud)
        return cloud

    def _encoded(self, cloud: Cloud) -> bool:
        """Encodes a prepared cloud for a stage that encodes ahead (the network); whether it
        did (nothing to encode otherwise)."""
        if not (self.abilities.can_encode and len(cloud.points)):
            return False
        self.coarse.encode(cloud)
        return True


@contextmanager
def _timed(ms: dict[str, float], key: str) -> Iterator[None]:
    t0 = time.perf_counter()
    try:
        yield
    finally:
        ms[key] = (time.perf_counter() - t0) * 1e3

"""The cross-check: tracked scans registered globally on a worker thread, never in the way.

Every ``tracking.crosscheck_every``-th tracked scan, the first after a start or gap, and any
tracked scan whose verification margin is below ``tracking.crosscheck_margin`` is registered
globally on a worker thread (the idle core, while the next scan is awaited; the network's torch
ops release the GIL) or in a niced child process (``tracking.crosscheck_process``). A trusted
answer farther than ``crosscheck_rotation_deg`` / ``crosscheck_translation`` from the tracked
increment disagrees (:class:`~relato_core.odometry.tracking.TrackingOdometry` then corrects the
trajectory once and re-localises the next scan).

Example:
    >>> checker = CrossChecker(get_crosscheck(cfg), 2.0, 0.5)  # doctest: +SKIP
    >>> checker.submit(source, target, T_target_source, stamp_ns, epoch=1)  # doctest: +SKIP
    >>> checker.results(1)  # doctest: +SKIP
"""

from __future__ import annotations

import collections
import os
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.geometry import transform_errors
from relato_core.odometry.checks import trusted
from relato_core.protocol import ClosableRegistration
from relato_core.stage_registry import coarse_abilities, reads

__all__ = ['CrossCheck', 'CrossChecker', 'close_quietly', 'crosscheck_config', 'get_crosscheck']


@dataclass
class CrossCheck:
    """One finished cross-check: the global answer against the tracked increment."""

    stamp_ns: int
    agreed: bool | None  # None: the global answer was not trusted (inconclusive)
    increment: np.ndarray  # (4, 4) tracked T_prev_curr
    answer: np.ndarray | None  # (4, 4) the global T_prev_curr
    errors: tuple[float, float] = (0.0, 0.0)  # deg, m between them
    message: str = ''


@dataclass
class _Job:
    source: np.ndarray
    target: np.ndarray
    increment: np.ndarray
    stamp_ns: int
    epoch: int


def close_quietly(registrar: ClosableRegistration) -> None:
    """``registrar.close()``; an error there is swallowed (closing must not take a worker or
    a reconfiguration down)."""
    try:
        registrar.close()
    except Exception:  # noqa: BLE001 - closing must not take the worker down
        pass


class CrossChecker:
    """Registers tracked scans globally on a worker thread; one job pending at most.

    Args:
        registrar: its own registrar (pipelines cache clouds; the network may be shared).
        rotation_deg: disagreement threshold (deg).
        translation: disagreement threshold (m).
        nice: niceness of the worker thread (Linux; 0 leaves it).
    """

    def __init__(
        self,
        registrar: ClosableRegistration,
        rotation_deg: float,
        translation: float,
        nice: int = 10,
    ) -> None:
        self._registrar = registrar
        # replaced registrars, closed by the worker when idle
        self._retired: list[ClosableRegistration] = []
        self.nice = nice
        self.rotation_deg, self.translation = rotation_deg, translation
        self._cond = threading.Condition()
        self._job: _Job | None = None
        self._busy = False
        self._done: collections.deque[tuple[int, CrossCheck]] = collections.deque()
        self._stop = False
        self.counts = dict.fromkeys(('runs', 'agreed', 'disagreed', 'inconclusive', 'replaced'), 0)
        self._thread = threading.Thread(target=self._work, name='relato-crosscheck', daemon=True)
        self._thread.start()

    @property
    def registrar(self) -> ClosableRegistration:
        return self._registrar

    @registrar.setter
    def registrar(self, registrar: ClosableRegistration) -> None:
        """Swaps the registrar (read once per job); the old one is closed off the caller's
        thread, once no job uses it (a child process may be mid-check)."""
        with self._cond:
            if registrar is not self._registrar:
                self._retired.append(self._registrar)
                self._registrar = registrar
                self._cond.notify_all()

    def submit(self, source: np.ndarray, target: np.ndarray, increment: np.ndarray,
               stamp_ns: int, epoch: int) -> None:  # fmt: skip
        """Queues a check of ``increment`` (T_target_source); replaces a job not yet started."""
        with self._cond:
            if self._job is not None:
                self.counts['replaced'] += 1
            self._job = _Job(source, target, increment.copy(), stamp_ns, epoch)
            self._cond.notify_all()

    def results(self, epoch: int) -> list[CrossCheck]:
        """The finished checks of ``epoch`` (older epochs are dropped), oldest first."""
        with self._cond:
            out = [c for e, c in self._done if e == epoch]
            self._done.clear()
        return out

    def wait_idle(self, timeout: float) -> bool:
        """Blocks until no job is pending or running (tests, benchmarks); False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._job is None and not self._busy, timeout)

    def close(self) -> None:
        """Stops the worker and closes its registrars (a child process)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=10.0)
        with self._cond:
            owned, self._retired = [*self._retired, self._registrar], []
        for registrar in owned:
            close_quietly(registrar)

    def _work(self) -> None:
        if self.nice > 0:
            try:  # Linux: a thread is a task; the publication path keeps the CPU first
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.nice)
            except (AttributeError, OSError):
                pass
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._stop or self._job is not None or self._retired)
                if self._stop:
                    return
                retired, self._retired = self._retired, []
                job, self._job = self._job, None
                self._busy = job is not None
            for registrar in retired:
                close_quietly(registrar)
            if job is None:
                continue
            try:
                check = self._check(job)
            except Exception as err:  # noqa: BLE001 - the worker must survive anything
                check = CrossCheck(job.stamp_ns, None, job.increment, None,
                                   message=f'{type(err).__name__}: {err}')  # fmt: skip
            with self._cond:
                self.counts['runs'] += 1
                key = {True: 'agreed', False: 'disagreed', None: 'inconclusive'}[check.agreed]
                self.counts[key] += 1
                self._done.append((job.epoch, check))
                self._busy = False
                self._cond.notify_all()

    def _check(self, job: _Job) -> CrossCheck:
        result = self._registrar.register(job.source, job.target, initial_guess=None)
        if not trusted(result):
            msg = f'global answer not trusted: {result.message}'
            return CrossCheck(job.stamp_ns, None, job.increment, None, message=msg)
        T = np.asarray(result.transform, np.float64)
        re, te = transform_errors(T, job.increment)
        agreed = bool(re <= self.rotation_deg and te <= self.translation)
        msg = 'agreed' if agreed else f'disagreed by {re:.2f} deg / {te:.2f} m'
        return CrossCheck(job.stamp_ns, agreed, job.increment, T, (re, te), msg)


@reads('pipeline')
def crosscheck_config(config: RelatoConfig) -> RelatoConfig:
    """The cross-check's registrar config: the global path without the classical fallback
    (an answer the network is not sure of is inconclusive, not a second opinion worth 1 s), on
    one thread (it runs beside the scan path)."""
    return config.replace('pipeline', fallback='none', parallel_prepare=False)


@reads('tracking', 'pipeline', 'model', crosscheck_config, 'relato_core.registrar:Registrar')
def get_crosscheck(config: RelatoConfig, network: Any = None) -> ClosableRegistration | None:
    """The cross-check's registrar for ``config`` (``None``: no cross-check).

    None without tracking or without a global stage (a coarse stage that makes no estimate of
    its own, ``pipeline.coarse: none``). With
    ``tracking.crosscheck_process`` a :class:`~relato_core.remote.RemoteRegistrar` (its own
    niced process and network copy: the cross-check shares no GIL with the scan path), else a
    :class:`~relato_core.registrar.Registrar` on the caller's ``network`` (a thread).

    Args:
        config: the odometry's config.
        network: a ``relato_core.registrar.Network`` to share (the thread's case).
    """
    if not config.tracking.enabled or not coarse_abilities(config.pipeline.coarse).estimates:
        return None
    cfg = crosscheck_config(config)
    if config.tracking.crosscheck_process:
        from relato_core.remote import RemoteRegistrar

        return RemoteRegistrar(cfg, threads=max(1, config.model.threads))
    from relato_core.registrar import Registrar

    return Registrar(cfg, network=network)

"""The registrar's helper process for cold pairs: when a pair goes there, and what comes back.

A pair of two new clouds (a cold pair: the service, a benchmark's pairs; or a seeded pair whose
target is not encoded) is prepared on both cores: the source (prepared and encoded) in a
:class:`~relato_core.remote.RemotePreparer` child while this process does the target, and the
network then matches the pair in the child while this process builds the refiner's side of
both clouds. Threads would not do: the voxel grids, covariances and the encoder's many small
torch calls hold the GIL (two threads were measured no faster than one,
docs/notes/2026-12-16-every-scan-at-10hz.md). A helper that fails is restarted by a later call;
the pair is then
done here. The :class:`~relato_core.registrar.Registrar` composes the stages; this module only
schedules their work between the processes (``pipeline.parallel_prepare``).

Example:
    >>> helper = PrepareHelper(config)  # doctest: +SKIP
    >>> helper.start(wait=True)  # doctest: +SKIP
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from relato_core.config import RelatoConfig
from relato_core.remote import RemoteError, RemotePreparer
from relato_core.stages import Cloud, Coarse, ensure_points
from relato_core.stages.coarse import network_coarse

__all__ = ['PrepareHelper']

_HELPER_TIMEOUT_S = 120.0  # the helper's start (a fresh interpreter importing torch) and jobs
# A cold pair's refine and verify run on ``pipeline.cold_pair_threads`` only when this thread had
# its core while it prepared and encoded the target (its CPU time over that wall time): with the
# other core taken by another process, a 2-thread OpenMP region waits for its descheduled
# thread (one CPU-bound process beside the benchmark: refine + verify 12-62 ms on 2 threads, 9-12
# on 1; quiet: 2 threads ~4 ms faster). Measured per cold pair: quiet 0.86-1.0 (most 1.0), with
# one such process 0.50-0.79 (docs/notes/2026-12-16-every-scan-at-10hz.md).
_QUIET_CPU_SHARE = 0.8


class PrepareHelper:
    """The preparation process of one registrar's cold pairs (started on demand).

    Args:
        config: the registrar's configuration (the child's preparation and network).
    """

    def __init__(self, config: RelatoConfig) -> None:
        self.config = config
        self._helper: RemotePreparer | None = None
        self._lock = threading.Lock()
        self._busy = threading.Lock()  # held by the call the helper serves

    @property
    def process(self) -> RemotePreparer | None:
        """The child, once started."""
        return self._helper

    @property
    def busy(self) -> bool:
        """Whether a call holds the child (:meth:`claimed`)."""
        return self._busy.locked()

    def start(self, wait: bool = False) -> bool:
        """Starts the child (once); whether it is ready (``wait``: block until it is, bounded
        by its start timeout). False without ``pipeline.parallel_prepare``."""
        if not self.config.pipeline.parallel_prepare:
            return False
        with self._lock:
            if self._helper is None:
                self._helper = RemotePreparer(self.config, timeout=_HELPER_TIMEOUT_S)
            helper = self._helper
        return helper.wait_ready() if wait else helper.ready()

    def close(self) -> None:
        """Ends the child (a later :meth:`start` starts another)."""
        with self._lock:
            helper, self._helper = self._helper, None
        if helper is not None:
            helper.close()

    @contextmanager
    def claimed(self) -> Iterator[RemotePreparer | None]:
        """The child for one call, from its first job (the source) to its last (the match);
        None when another call holds it (that call prepares its pair here) or none started."""
        claimed = self._busy.acquire(blocking=False)
        try:
            yield self._helper if claimed else None
        finally:
            if claimed:
                self._busy.release()

    @staticmethod
    def submitted(helper: RemotePreparer, points: np.ndarray, seed: np.ndarray | None) -> bool:
        """Whether the child took ``points`` to prepare (and encode at ``seed``; False: it
        failed, prepare them here)."""
        try:
            helper.submit(ensure_points(points), seed)
        except RemoteError:
            return False
        return True

    @staticmethod
    def prepare_pair(
        helper: RemotePreparer, registrar: Any, source: np.ndarray, target: np.ndarray,
        ms: dict[str, float],
    ) -> tuple[Cloud, Cloud, bool]:  # fmt: skip
        """The target prepared (and encoded) here while the child, which took the source
        (:meth:`submitted`), prepares it; ``ms['helper_cpu']``: the child's CPU time (ms).

        Returns:
            ``(source, target, quiet)``; ``quiet``: this thread had its core to itself while it
            prepared the target beside the child (:data:`_QUIET_CPU_SHARE`).
        """
        wall, cpu = time.perf_counter(), time.thread_time()
        tgt = registrar.prepared(target)
        wall, cpu = time.perf_counter() - wall, time.thread_time() - cpu
        quiet = cpu >= _QUIET_CPU_SHARE * wall
        try:
            payload = helper.collect()
        except RemoteError:
            return registrar.prepare(source), tgt, False
        ms['helper_cpu'] = float(payload.get('cpu_ms', 0.0))
        return registrar.prepare.adopt(source, payload), tgt, quiet

    @staticmethod
    def coarse(
        helper: RemotePreparer, registrar: Any, src: Cloud, tgt: Cloud, refine: Any,
        ms: dict[str, float], seed: np.ndarray | None = None, passes: int | None = None,
    ) -> Coarse:  # fmt: skip
        """The network's estimate (at most ``passes`` passes) of a helper-prepared pair,
        computed in the child (it holds the source's encoding and gets the target's) while
        this process builds the refiner's side of both clouds (the target's covariances,
        GICP's source subset): the match and those run on the two cores. Computed here
        instead when the child fails."""
        encoding = registrar.coarse.encode(tgt)  # cached: made by prepare_pair
        if encoding is None:
            return registrar.coarse(src, tgt, seed=seed, passes=passes)
        try:
            helper.submit_estimate(tgt.prepared, encoding.to_numpy(match_only=True), seed, passes)
            tgt.build()  # one thread each: the child's core is busy with the match
            refine.prepare_source(src, threads=1)
            reply = helper.collect()
        except RemoteError:
            return registrar.coarse(src, tgt, seed=seed, passes=passes)
        ms['helper_cpu'] = ms.get('helper_cpu', 0.0) + float(reply.get('cpu_ms', 0.0))
        return network_coarse(reply)

"""The node's counters and its ``/diagnostics`` message (no node state of its own).

:class:`NodeStats` is fed by the executor's callbacks and the worker (thread-safe);
:func:`diagnostics_msg` turns one snapshot into a ``DiagnosticArray``; :class:`FailureRun`
words the log of scans in a row without odometry.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from relato_core.config import NodeConfig
from relato_core.odometry import OdometryUpdate, Status, TrackedUpdate

__all__ = ['FailureRun', 'NodeStats', 'diagnostics_msg', 'timing']

_LATENCY_WINDOW = 50  # scans, for the median/max latency in diagnostics
_RATE_WINDOW = 20  # arrivals, for the input rate


class NodeStats:
    """Counters and windows behind ``/diagnostics`` (thread-safe)."""

    # received = processed + skipped + failed + dropped_busy + dropped_stale + dropped_reset
    # (held counts the failed scans published as a constant-velocity guess)
    # processed = path_tracking + path_global + path_fallback + the first scans;
    # crosscheck_runs = crosscheck_agreed + crosscheck_disagreed + crosscheck_inconclusive
    COUNTERS = ('received', 'processed', 'skipped', 'dropped_busy', 'dropped_stale',
                'dropped_reset', 'failed', 'held', 'replaced_reference', 'path_tracking',
                'path_global', 'path_fallback', 'tracking_rejected', 'crosscheck_runs',
                'crosscheck_agreed', 'crosscheck_disagreed', 'crosscheck_inconclusive',
                'relocalised', 'deskewed', 'deskew_skipped', 'parameter_changes',
                'map_relocalise_tried', 'map_relocalise_verified',
                'map_relocalise_refused')  # fmt: skip
    # map_relocalise_tried = verified + refused (relocalisation in map.path, localisation.py)
    # counted by the odometry itself (its cross-check thread), copied in by set_counts
    EXTERNAL = ('tracking_rejected', 'crosscheck_runs', 'crosscheck_agreed',
                'crosscheck_disagreed', 'crosscheck_inconclusive', 'deskewed',
                'deskew_skipped', 'map_relocalise_tried', 'map_relocalise_verified',
                'map_relocalise_refused')  # fmt: skip

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counts = dict.fromkeys(self.COUNTERS, 0)
        self.latencies_ms: collections.deque[float] = collections.deque(maxlen=_LATENCY_WINDOW)
        # the registrar's own time for the same scans (latency minus it: the node's overhead)
        self.registration_ms: collections.deque[float] = collections.deque(maxlen=_LATENCY_WINDOW)
        self.arrivals: collections.deque[float] = collections.deque(maxlen=_RATE_WINDOW)
        self.last_fitness = float('nan')
        self.last_error = ''
        self.last_status = ''
        self.consecutive_failures = 0
        self._reported = dict(self.counts)

    def add(self, counter: str, n: int = 1) -> None:
        with self._lock:
            self.counts[counter] += n

    def arrival(self, t: float) -> None:
        with self._lock:
            self.counts['received'] += 1
            self.arrivals.append(t)

    def error(self, message: str) -> None:
        with self._lock:
            self.last_error = message

    def finished(
        self, update: OdometryUpdate, latency_ms: float, counts: dict[str, int] | None = None
    ) -> None:
        """Counts one scan the worker is done with; ``counts``: those kept elsewhere, copied in
        with it (see :meth:`set_counts`)."""
        with self._lock:
            if counts is not None:
                self._copy(counts)
            self.latencies_ms.append(latency_ms)
            self.last_status = update.status.value
            self.consecutive_failures = update.consecutive_failures
            if update.result is not None:
                self.last_fitness = float(update.result.fitness)
                total = timing(update.result.timings, 'total')
                self.registration_ms.append(total)
            if update.reference_replaced:
                self.counts['replaced_reference'] += 1
            if isinstance(update, TrackedUpdate):  # the tracking odometry's: its path
                path = f'path_{update.path.value}' if update.path.value else ''
                if update.status is Status.OK and path in self.counts:
                    self.counts[path] += 1
                if update.relocalised:
                    self.counts['relocalised'] += 1
            if update.status in (Status.OK, Status.FIRST):
                self.counts['processed'] += 1
            elif update.status is Status.SKIPPED:
                self.counts['skipped'] += 1
            else:
                self.counts['failed'] += 1
                if update.status is Status.HELD:
                    self.counts['held'] += 1
            if update.status not in (Status.OK, Status.FIRST):
                self.last_error = update.reason

    def set_counts(self, counts: dict[str, int]) -> None:
        """Copies counters kept elsewhere (see :attr:`EXTERNAL`)."""
        with self._lock:
            self._copy(counts)

    def _copy(self, counts: dict[str, int]) -> None:  # (lock held)
        for key in self.EXTERNAL:
            if key in counts:
                self.counts[key] = int(counts[key])

    def snapshot_counts(self) -> dict[str, int]:
        """A copy of the counters (does not reset the ``new_*`` counts of :meth:`snapshot`)."""
        with self._lock:
            return dict(self.counts)

    def snapshot(self) -> dict[str, Any]:
        """A consistent copy, plus ``new_*`` counts since the previous snapshot."""
        with self._lock:
            now = time.monotonic()
            rate = 0.0
            if len(self.arrivals) >= 2 and self.arrivals[-1] > self.arrivals[0]:
                rate = (len(self.arrivals) - 1) / (self.arrivals[-1] - self.arrivals[0])
            last_arrival_age = now - self.arrivals[-1] if self.arrivals else float('inf')
            latencies = list(self.latencies_ms)
            registration = list(self.registration_ms)
            out: dict[str, Any] = dict(self.counts)
            out.update({f'new_{k}': v - self._reported[k] for k, v in self.counts.items()})
            self._reported = dict(self.counts)
            out.update(
                input_rate_hz=rate,
                last_arrival_age_s=last_arrival_age,
                latency_median_ms=float(np.median(latencies)) if latencies else float('nan'),
                latency_max_ms=float(np.max(latencies)) if latencies else float('nan'),
                registration_median_ms=(
                    float(np.median(registration)) if registration else float('nan')
                ),
                last_fitness=self.last_fitness,
                last_error=self.last_error,
                last_status=self.last_status,
                consecutive_failures=self.consecutive_failures,
            )
            return out


class FailureRun:
    """Scans in a row without odometry, as log lines that never hide the run.

    The first failure of a run is always a line; later ones at most one per ``throttle_s``,
    each saying how many scans and seconds the run has lasted and the latest reason; the end
    of a run (a scan with odometry again) is always a line. Thread-safe (the executor rejects
    unreadable clouds, the worker the rest).

    Example:
        >>> run = FailureRun(2.0)
        >>> run.failed('scan failed: degenerate geometry', 0.0)
        'no odometry for 1 scan (0.0 s): scan failed: degenerate geometry'
    """

    def __init__(self, throttle_s: float) -> None:
        self.throttle_s = throttle_s
        self.count = 0  # scans without odometry since the last one with
        self._started = 0.0
        self._logged = -float('inf')
        self._lock = threading.Lock()

    def failed(self, reason: str, now: float) -> str | None:
        """One more scan without odometry at ``now`` (s): the line to log, or ``None``."""
        with self._lock:
            if self.count == 0:
                self._started = now
            self.count += 1
            if self.count > 1 and now - self._logged < self.throttle_s:
                return None
            self._logged = now
            return self._line(reason, now)

    def succeeded(self, now: float) -> str | None:
        """A scan with odometry: the line that ends a run (``None`` when there was none)."""
        with self._lock:
            if self.count == 0:
                return None
            count, self.count = self.count, 0
            self._logged = -float('inf')
            return (
                f'odometry again after {count} scan{"s" if count > 1 else ""} without '
                f'({now - self._started:.1f} s)'
            )

    def _line(self, reason: str, now: float) -> str:
        scans = f'{self.count} scan{"s" if self.count > 1 else ""}'
        return f'no odometry for {scans} ({now - self._started:.1f} s): {reason}'


def timing(timings: Any, *keys: str) -> float:
    """``timings[key]`` (ms) for the first key present, else 0."""
    if not isinstance(timings, dict):
        return 0.0
    for key in keys:
        for name in (key, f'{key}_ms'):
            if name in timings:
                try:
                    return float(timings[name])
                except (TypeError, ValueError):
                    return 0.0
    return 0.0


def diagnostics_msg(
    s: dict[str, Any], node_cfg: NodeConfig, name: str, hardware_id: str, stamp: Any
) -> DiagnosticArray:
    """The ``/diagnostics`` message of one :meth:`NodeStats.snapshot`."""
    level, message = DiagnosticStatus.OK, 'ok'
    if s['received'] == 0:
        level, message = DiagnosticStatus.WARN, "no scans received on 'points' yet"
    elif s['last_arrival_age_s'] > max(5.0 * node_cfg.diagnostics_period, 2.0):
        level, message = DiagnosticStatus.WARN, f'no scan for {s["last_arrival_age_s"]:.1f} s'
    if s['new_skipped'] or s['new_dropped_stale'] or s['new_dropped_busy'] or s['new_failed']:
        level = DiagnosticStatus.WARN
        message = (
            f'skipped {s["new_skipped"]}, failed {s["new_failed"]}, dropped '
            f'{s["new_dropped_busy"] + s["new_dropped_stale"]} since last report'
        )
    if s['new_replaced_reference'] or (
        s['consecutive_failures'] >= node_cfg.max_consecutive_failures
    ):
        level, message = DiagnosticStatus.ERROR, 'registration keeps failing'
    status = DiagnosticStatus(
        level=level, name=f'{name}: lidar odometry', message=message, hardware_id=hardware_id
    )
    values = {
        'input_rate_hz': f'{s["input_rate_hz"]:.2f}',
        'latency_median_ms': f'{s["latency_median_ms"]:.1f}',
        'latency_max_ms': f'{s["latency_max_ms"]:.1f}',
        'registration_median_ms': f'{s["registration_median_ms"]:.1f}',
        'fitness': f'{s["last_fitness"]:.3f}',
        'last_status': s['last_status'],
        'last_error': s['last_error'],
        'consecutive_failures': str(s['consecutive_failures']),
    }
    values.update({k: str(s[k]) for k in NodeStats.COUNTERS})
    status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = stamp
    return msg

"""Motion compensation (deskewing): per-point times and a motion in, a compensated cloud out.

A spinning lidar takes a scan over one revolution (0.1 s at 10 Hz) while it moves; the driver
writes each point in the sensor frame *at the time it was measured*. Deskewing moves every point
into the sensor frame at the scan's stamp with the sensor's motion during the scan, taken as
constant velocity (one body twist; the pose ``t`` s after the stamp is ``se3_exp(t * twist)``),
so the pose the odometry answers is the pose at the stamp (REP 105). Where the times come from
is the ``deskew`` section's ``source`` (:class:`~relato_core.config.DeskewConfig`): the cloud's
time field (``auto``, ``field``; read by :mod:`relato_core.point_times`) or the azimuth
(``azimuth``).

The compensator (:func:`get_compensator`, :data:`COMPENSATORS`) is the odometry's one entry:

* :meth:`ConstantVelocity.first`: the scan as given (thinned for the repeated tracking: its
  ``raw``) compensated with the last motion it knows (its own estimate of the last sweep,
  else the motion between the stamps);
* :meth:`ConstantVelocity.__call__`: compensated with one given motion (the odometry asks it
  once per registration attempt: with the motion the scan was just registered with);
* :meth:`ConstantVelocity.converge`: given that attempt and its registration, it calls the
  registration back as often as it decides (twice more when the sweep's own yaw rate differs,
  measured from its two halves) and keeps the outcome.

Nothing here raises for bad times: they leave the scan as it is, and the
:class:`Compensation` says why (for the node to log). :class:`NoCompensation` (``deskew.enabled:
false``) leaves every scan as it is.

Example:
    >>> comp = get_compensator(RelatoConfig())  # doctest: +SKIP
    >>> out = comp.first(points, times, twist)  # doctest: +SKIP
    >>> out.points, out.deskewed, out.reason, out.twist, out.raw  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from relato_core.config import DeskewConfig, RelatoConfig
from relato_core.errors import DataError
from relato_core.geometry import finite_mask
from relato_core.geometry.se3 import body_twist, se3_exp_points
from relato_core.point_times import times_from_azimuth

__all__ = [
    'COMPENSATORS',
    'Compensation',
    'Compensator',
    'ConstantVelocity',
    'NoCompensation',
    'RawScan',
    'deskew',
    'get_compensator',
]

# The sweep's own motion (from its two halves) is used when it moves the scan by more than this
# over its span (deg, m) against the stamp-to-stamp motion; at most this many times per scan.
_SWEEP_MIN = (0.3, 0.03)
_SWEEP_ITERATIONS = 2


@dataclass(frozen=True)
class RawScan:
    """A scan as given, kept to be compensated again: ``(N, 3+)`` points, ``(N,)`` times or
    None."""

    points: np.ndarray
    times: np.ndarray | None


@dataclass(frozen=True)
class Compensation:
    """What the compensator did to one scan.

    Attributes:
        points: the scan to register: ``(N, 3)`` float64 deskewed, or the input as it was.
        deskewed: the points were moved.
        reason: why not, when that is worth a warning (bad times, a missing field asked for);
            ``''`` when deskewed or when there was nothing to do (off, no motion yet, ``auto``
            without a time field).
        times: ``(N,)`` float64 s of each point relative to the stamp, as used (checked, or
            from the azimuth), when deskewed; else None.
        twist: the motion it assumed, ``(6,)`` body twist, or None (none known).
        raw: the scan as given (thinned), to compensate again (:meth:`ConstantVelocity.first`
            only).
    """

    points: np.ndarray
    deskewed: bool
    reason: str = ''
    times: np.ndarray | None = None
    twist: np.ndarray | None = None
    raw: RawScan | None = None


Register = Callable[[np.ndarray, bool], tuple[Any, Any] | None]
"""The caller's registration of a compensated cloud: ``(points, whole)`` -> ``(scan, result)``
or None when it failed; ``result.transform`` is the pose found; ``whole``: the whole scan (else
a part of it, registered as it is)."""


def deskew(points: np.ndarray, times: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Moves every point into the sensor frame at the stamp (constant velocity).

    Point ``i`` was measured in the sensor frame at ``times[i]``; the sensor's pose then, in
    the frame at the stamp, is ``se3_exp(times[i] * twist)``, so the point becomes
    ``se3_exp(times[i] * twist) @ p_i``.

    Args:
        points: ``(N, 3+)`` (only x, y, z are used).
        times: ``(N,)`` seconds relative to the stamp.
        twist: ``(6,)`` body twist ``(vx, vy, vz, wx, wy, wz)`` in m/s and rad/s.

    Returns:
        ``(N, 3)`` float64. Zero motion returns the points unchanged.

    Raises:
        DataError: shapes that do not match, non-finite times or twist.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f'points must be (N, 3+), got shape {pts.shape}')
    t = np.asarray(times, dtype=np.float64)
    if t.shape != (len(pts),):
        raise DataError(f'times must be ({len(pts)},), got shape {t.shape}')
    if not np.isfinite(t).all():
        raise DataError('times must be finite')
    twist = np.asarray(twist, dtype=np.float64)
    if twist.shape != (6,) or not np.isfinite(twist).all():
        raise DataError(f'twist must be a finite (6,), got shape {twist.shape}')
    return se3_exp_points(twist, t, np.ascontiguousarray(pts[:, :3]))


# A spinning sensor takes 25-200 ms for a turn; times spread over less than this across a full turn
# of bearings are in a unit the field's convention does not say (microseconds read as nanoseconds
# give 0.1 ms), or are all one value: compensating with them would change nothing and claim it had.
_MIN_TURN_S = 2e-3
_TURN_DEG = 300.0  # bearings this wide count as a full turn (a scan cropped behind keeps ~300)


def _covers_a_turn(points: np.ndarray) -> bool:
    """Whether the points' bearings about z span at least :data:`_TURN_DEG` (the widest gap
    between sorted bearings is at most 360 - that)."""
    xy = np.asarray(points[:, :2], np.float64)
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) < 16:
        return False
    bearings = np.sort(np.degrees(np.arctan2(xy[:, 1], xy[:, 0])))
    gaps = np.diff(np.concatenate([bearings, bearings[:1] + 360.0]))
    return float(gaps.max()) <= 360.0 - _TURN_DEG


def _checked_times(
    times: np.ndarray, n: int, max_span: float, points: np.ndarray | None = None
) -> np.ndarray:
    t = np.asarray(times)
    if t.shape != (n,):
        raise DataError(f'{t.shape} times for {n} points')
    if t.dtype.kind not in 'fiu':
        raise DataError(f'times of dtype {t.dtype}')
    t = t.astype(np.float64, copy=False)
    finite = np.isfinite(t)
    if not finite.all():
        raise DataError(f'{n - int(np.count_nonzero(finite))} non-finite times')
    if n == 0:
        return t
    lo, hi = float(t.min()), float(t.max())
    if lo < -max_span or hi > max_span or hi - lo > max_span:
        raise DataError(
            f'times {lo:.6g} .. {hi:.6g} s from the stamp, outside +/- {max_span} s or spread '
            'wider (a wrong unit?)'
        )
    if points is not None and hi - lo < _MIN_TURN_S and _covers_a_turn(points):
        raise DataError(
            f'times spread over {(hi - lo) * 1e3:.3g} ms across a full turn of bearings (a turn '
            'takes 25-200 ms): a wrong unit (e.g. microseconds in a nanosecond field) or one '
            'time for every point'
        )
    return t


class Compensator(Protocol):
    """What the odometry asks of a motion compensation stage."""

    sections: tuple[str, ...]
    config: DeskewConfig
    counts: dict[str, int]
    last: Compensation

    def first(
        self, points: np.ndarray, times: np.ndarray | None, twist: np.ndarray | None
    ) -> Compensation: ...

    def converge(
        self,
        raw: RawScan,
        out: Compensation,
        got: tuple[Any, Any] | None,
        register: Register,
        min_points: int,
    ) -> tuple[Any, Any] | None: ...

    def __call__(self, raw: RawScan, twist: np.ndarray | None) -> Compensation: ...

    def note(self, out: Compensation) -> None: ...

    def with_config(self, config: DeskewConfig) -> Compensator: ...

    def reset(self) -> None: ...


class ConstantVelocity:
    """Deskewing with a constant body twist (``deskew.enabled``), and its bookkeeping.

    Attributes:
        sections: the config sections it reads.
        counts: ``deskewed`` (scans moved) and ``deskew_skipped`` (scans whose times could not
            be used), at most one each per scan.
        last: the last scan's outcome (``last.reason``: what the node logs).
    """

    sections: tuple[str, ...] = ('deskew',)

    def __init__(self, config: DeskewConfig) -> None:
        config.validate()
        self.config = config
        self.counts = {'deskewed': 0, 'deskew_skipped': 0}
        self.last = Compensation(np.zeros((0, 3)), False)
        self._sweep: np.ndarray | None = None  # the last scan's own motion, when measured

    def reset(self) -> None:
        """Forgets the last sweep's own motion (a new reference, a reset)."""
        self._sweep = None

    def _input(self, points: np.ndarray, times: np.ndarray | None) -> RawScan:
        """The scan as given; every k-th point (and time) of one with times and more than
        ``deskew.max_points``: it is tracked 3-5 times (own motion, the sweep's halves), which
        on a 120k-point HDL-64E scan cost ~150 ms a scan against a 100 ms period. The points
        come in firing order, so a stride thins every ring alike. Scans without times (or with
        times that do not match, refused when compensated) are not touched."""
        cap = self.config.max_points
        if times is None or cap <= 0 or len(points) <= cap or np.shape(times) != (len(points),):
            return RawScan(points, times)
        k = -(-len(points) // cap)
        return RawScan(points[::k], np.asarray(times)[::k])

    def first(
        self, points: np.ndarray, times: np.ndarray | None, twist: np.ndarray | None
    ) -> Compensation:
        """The scan (``(N, 3+)`` points, ``(N,)`` s relative to the stamp or None) compensated
        with the last sweep's own motion, else ``twist`` (the motion between the last stamps;
        None: no motion known, the scan is left as it is); the outcome's ``raw`` is the
        scan as given, for :meth:`converge` and :meth:`__call__`."""
        raw = self._input(points, times)
        if twist is not None and self._sweep is not None:
            twist = self._sweep
        out = dataclasses.replace(self(raw, twist), raw=raw)
        self.last = out
        if out.deskewed:
            self.counts['deskewed'] += 1
        elif out.reason:
            self.counts['deskew_skipped'] += 1
        return out

    def __call__(self, raw: RawScan, twist: np.ndarray | None) -> Compensation:
        """The scan compensated with ``twist`` (not counted: see :meth:`note`)."""
        return self._compensate(raw, twist)

    def with_config(self, config: DeskewConfig) -> ConstantVelocity:
        """The compensator of a changed ``deskew`` section, with this one's counts, last
        outcome and sweep motion."""
        new = COMPENSATORS['constant_velocity' if config.enabled else 'none'](config)
        new.counts, new.last, new._sweep = self.counts, self.last, self._sweep
        return new

    def converge(
        self,
        raw: RawScan,
        out: Compensation,
        got: tuple[Any, Any] | None,
        register: Register,
        min_points: int,
    ) -> tuple[Any, Any] | None:
        """After the scan was compensated with the motion it was just registered with
        (``out = self(raw, twist)``) and registered again (``got``: ``register(out.points,
        True)``, None when that failed or ``out`` was not deskewed): when its sweep turned at a
        rate of its own, compensated with that and registered again (``min_points``: the least
        points of a scan that ``register`` takes); the outcome is kept for the next scan.

        Compensated with the previous increment's twist alone, an error in that twist shifts
        this scan's pose by half of it, which the next twist carries on (an oscillation that
        does not die out); the scan's own increment closes that loop.

        Returns:
            ``register``'s last ``(scan, result)``, or None (nothing better: keep the first).
        """
        if not out.deskewed:
            self.note(out)
            return None
        if got is None:
            return None
        twist = out.twist
        assert twist is not None  # a deskewed outcome has its motion
        before = self.last.twist
        for _ in range(_SWEEP_ITERATIONS if self._yaw_rate_changed(twist, before, out) else 0):
            better = self._sweep_corrected(raw, out, twist, register, min_points)
            if better is None:
                break
            out, twist, got = better
        self._sweep = twist
        self.note(out)
        return got

    # -- internals --------------------------------------------------------------------------

    def _compensate(self, raw: RawScan, twist: np.ndarray | None) -> Compensation:
        points, times, config = raw.points, raw.times, self.config
        if twist is None:
            return Compensation(points, False)
        try:
            arr = np.asarray(points)
            if arr.ndim != 2 or arr.shape[1] < 3 or arr.dtype.kind not in 'fiu':
                return Compensation(points, False, twist=twist)  # the input checks reject it
            if config.source == 'azimuth':
                with np.errstate(invalid='ignore'):
                    t = times_from_azimuth(arr[:, :2], config.azimuth_period)
                t = np.nan_to_num(t)  # non-finite points: any time, they stay non-finite
            elif times is None:
                why = 'no per-point time field (deskew.source: field)'
                why = why if config.source == 'field' else ''
                return Compensation(points, False, why, twist=twist)
            else:
                t = _checked_times(times, len(arr), config.max_span, arr)
            with np.errstate(invalid='ignore', over='ignore'):
                out = deskew(arr, t, np.asarray(twist, np.float64))
        except (DataError, ValueError, TypeError, FloatingPointError) as err:
            return Compensation(points, False, f'scan not deskewed: {err}', twist=twist)
        return Compensation(out, True, times=t, twist=twist)

    def note(self, out: Compensation) -> None:
        """Counts ``out`` as this scan's outcome, once: a later success replaces a first
        failure; bad times found once a motion is known are counted once."""
        if out.deskewed:
            if not self.last.deskewed:
                self.counts['deskewed'] += 1
            self.last = out
        elif out.reason and not self.last.reason:
            self.last = out
            self.counts['deskew_skipped'] += 1

    @staticmethod
    def _yaw_rate_changed(twist: np.ndarray, before: np.ndarray | None, out: Compensation) -> bool:
        """Whether this scan's own yaw rate (``twist``, stamp to stamp) differs from the one
        it was first compensated with (``before``, the last sweep's) by enough to matter over
        its span (``_SWEEP_MIN``): only then can its sweep have turned at a rate of its own,
        which the two halves measure (two more registrations). A rate that held over the last
        two intervals is taken to have held during the sweep too; a turn that starts or stops
        shows as a change here, in the scan it happens in."""
        if before is None or out.times is None:
            return True
        t = np.asarray(out.times)
        span = float(np.nanmax(t) - np.nanmin(t)) if len(t) else 0.0
        change = np.degrees(abs(float(twist[5]) - float(before[5]))) * span
        return change >= _SWEEP_MIN[0]

    def _sweep_corrected(
        self,
        raw: RawScan,
        out: Compensation,
        twist: np.ndarray,
        register: Register,
        min_points: int,
    ) -> tuple[Compensation, np.ndarray, tuple[Any, Any]] | None:
        """The sweep's own motion, from its two halves (in time), when it differs from
        ``twist`` (the motion between the stamps) by more than ``_SWEEP_MIN``: the scan
        compensated with it and registered again; None when not.

        Compensated with ``twist`` where the sensor moved with ``twist + dw``, a point taken
        ``t`` s after the stamp appears moved by ``exp(-dw t)`` (first order): the half taken
        around ``t1`` is registered at ``P exp(dw t1)``, the other at ``P exp(dw t2)``, so
        ``dw = log(P1^-1 P2) / (t2 - t1)``. This is what the stamp-to-stamp motion cannot
        see: a turn that starts or stops within the last sweep.
        """
        dw = self._halves_yaw_rate(out, register, min_points)
        if dw is None:
            return None
        new = twist + dw
        again = self(raw, new)
        if not again.deskewed:
            return None
        got = register(again.points, True)
        return None if got is None else (again, new, got)

    @staticmethod
    def _halves_yaw_rate(
        out: Compensation, register: Register, min_points: int
    ) -> np.ndarray | None:
        """The yaw-rate correction ``(6,)`` the two halves of the compensated scan measure,
        or None (fewer than ``2 * min_points`` points, a half failed, or it moves the scan less
        than ``_SWEEP_MIN``)."""
        if out.times is None:
            return None
        pts = np.asarray(out.points)[:, :3]
        finite = finite_mask(pts)
        t = out.times[finite]
        pts = pts[finite]
        if len(t) < 2 * min_points:
            return None
        mid = float(np.median(t))
        halves = []
        for part in (t < mid, t >= mid):
            got = register(pts[part], False)
            if got is None:
                return None
            halves.append((got[1].transform, float(t[part].mean())))
        (p1, t1), (p2, t2) = halves
        if t2 - t1 <= 0.0:
            return None
        # the yaw rate only: half a sweep constrains the rest too little (measured on VLP-16:
        # +/- 1 m/s, +/- 0.2 rad/s roll/pitch rate noise against +/- 0.02 rad/s in yaw)
        dw = np.zeros(6)
        dw[5] = body_twist(p1, p2, t2 - t1)[5]
        span = float(t.max() - t.min())
        moved = 0.0, np.degrees(abs(dw[5]) * span)
        if moved[0] < _SWEEP_MIN[1] and moved[1] < _SWEEP_MIN[0]:
            return None
        return dw


class NoCompensation(ConstantVelocity):
    """Every scan registered as it arrives (``deskew.enabled: false``)."""

    def _input(self, points: np.ndarray, times: np.ndarray | None) -> RawScan:
        return RawScan(points, times)

    def _compensate(self, raw: RawScan, twist: np.ndarray | None) -> Compensation:
        return Compensation(raw.points, False)

    def converge(
        self,
        raw: RawScan,
        out: Compensation,
        got: tuple[Any, Any] | None,
        register: Register,
        min_points: int,
    ) -> tuple[Any, Any] | None:
        return None


# deskew.enabled -> the compensator's class
COMPENSATORS: dict[str, type[ConstantVelocity]] = {
    'constant_velocity': ConstantVelocity,
    'none': NoCompensation,
}


def get_compensator(config: RelatoConfig) -> ConstantVelocity:
    """The motion compensation of ``config`` (its ``deskew`` section)."""
    name = 'constant_velocity' if config.deskew.enabled else 'none'
    return COMPENSATORS[name](config.deskew)

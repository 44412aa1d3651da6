"""Motion compensation of one scan in the odometry: its per-point times checked, then deskewed.

The odometry deskews each scan with its constant-velocity motion (the body twist of the last
trusted increment over its time span, as KISS-ICP does) before tracking or the global path:
every point is moved into the sensor frame at the scan's stamp
(:func:`relato_core.deskew.deskew`), so the pose the odometry answers is the pose at the stamp
(REP 105). Where the times come from is the ``deskew`` section's ``source``
(:class:`~relato_core.config.DeskewConfig`): the cloud's time field (``auto``, ``field``) or
the azimuth (``azimuth``).

:func:`compensate` never raises: times that cannot be this scan's (a wrong length, NaN, outside
``+/- deskew.max_span`` of the stamp or spread wider: a wrong unit) leave the scan as it is,
and the outcome says why (:class:`Compensation`), for the node to log.

Example:
    >>> out = compensate(points, times, twist, DeskewConfig())  # doctest: +SKIP
    >>> out.points, out.deskewed, out.reason  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relato_core.config import DeskewConfig
from relato_core.deskew import deskew, times_from_azimuth
from relato_core.errors import DataError

__all__ = ['Compensation', 'compensate']


@dataclass(frozen=True)
class Compensation:
    """What :func:`compensate` did to one scan.

    Attributes:
        points: the scan to register: ``(N, 3)`` float64 deskewed, or the input as it was.
        deskewed: the points were moved.
        reason: why not, when that is worth a warning (bad times, a missing field asked for);
            ``''`` when deskewed or when there was nothing to do (off, no motion yet, ``auto``
            without a time field).
        times: ``(N,)`` float64 s of each point relative to the stamp, as used (checked, or
            from the azimuth), when deskewed; else None.
    """

    points: np.ndarray
    deskewed: bool
    reason: str = ''
    times: np.ndarray | None = None


def _checked_times(times: np.ndarray, n: int, max_span: float) -> np.ndarray:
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
    return t


def compensate(
    points: np.ndarray,
    times: np.ndarray | None,
    twist: np.ndarray | None,
    config: DeskewConfig,
) -> Compensation:
    """The scan deskewed to its stamp with ``twist``, when the section and the times allow.

    Args:
        points: ``(N, 3+)`` sensor frame (rows with non-finite coordinates stay non-finite).
        times: ``(N,)`` seconds of each point relative to the stamp (the cloud's time field),
            or None when the cloud has none.
        twist: ``(6,)`` body twist ``(vx, vy, vz, wx, wy, wz)`` (m/s, rad/s) in the sensor frame,
            or None when no motion is known yet (the first scan, after a reset).
        config: the ``deskew`` section.

    Returns:
        The outcome (never raises).
    """
    if not config.enabled or twist is None:
        return Compensation(points, False)
    try:
        arr = np.asarray(points)
        if arr.ndim != 2 or arr.shape[1] < 3 or arr.dtype.kind not in 'fiu':
            return Compensation(points, False)  # the odometry's input checks reject it
        if config.source == 'azimuth':
            with np.errstate(invalid='ignore'):
                t = times_from_azimuth(arr[:, :2], config.azimuth_period)
            t = np.nan_to_num(t)  # non-finite points: any time, they stay non-finite
        elif times is None:
            why = 'no per-point time field (deskew.source: field)'
            return Compensation(points, False, why if config.source == 'field' else '')
        else:
            t = _checked_times(times, len(arr), config.max_span)
        with np.errstate(invalid='ignore', over='ignore'):
            out = deskew(arr, t, np.asarray(twist, np.float64))
    except (DataError, ValueError, TypeError, FloatingPointError) as err:
        return Compensation(points, False, f'scan not deskewed: {err}')
    return Compensation(out, True, times=t)

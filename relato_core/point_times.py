"""Per-point times of spinning-lidar scans: every driver's convention, read and written here.

A driver writes the time at which each point was measured into a PointCloud2 field of its own
(:data:`CONVENTIONS`: Ouster ``t``, uint32 ns since the scan's start, which is the stamp;
Velodyne ``time``, float32 s relative to the stamp; Hesai ``timestamp``, float64 s since the
epoch; Livox ``offset_time``, uint32 ns since the frame's start, its stamp). This module is the
one owner of those facts (field, type, unit, origin): the PointCloud2 reader
(:mod:`relato_core.pointcloud2`) reads with :func:`to_seconds`, the bag writer and the
simulator (``relato_lab``) write with :func:`to_field` and name fields by vendor with
:func:`field_of`. Clouds without a time field get the azimuth's (:func:`times_from_azimuth`).

Times are float64 seconds relative to the scan's stamp (negative before it).

Example:
    >>> raw = to_field(np.array([0.0, 0.05]), 't')
    >>> raw.dtype.str, to_seconds(raw, 't').tolist()
    ('<u4', [0.0, 0.05])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from relato_core.errors import DataError

__all__ = [
    'CONVENTIONS',
    'TIME_FIELDS',
    'TimeConvention',
    'field_of',
    'times_from_azimuth',
    'to_field',
    'to_seconds',
]

_NS = 1_000_000_000
# sensor_msgs/PointField datatype codes of the time fields -> little-endian numpy dtypes
_UINT32, _FLOAT32, _FLOAT64 = 6, 7, 8
_DTYPES = {_UINT32: '<u4', _FLOAT32: '<f4', _FLOAT64: '<f8'}


@dataclass(frozen=True)
class TimeConvention:
    """How one driver writes the per-point time into its PointCloud2.

    Attributes:
        driver: whose convention it is.
        field: the PointCloud2 field name.
        datatypes: the PointField datatype codes accepted for it (the first is written).
        per_second: units of the field per second (1e9 for nanoseconds; divided by, so that
            whole nanoseconds become the nearest float64 seconds).
        absolute: the field is seconds since the epoch (relative to the header stamp
            otherwise).
        meaning: one line for messages.
    """

    driver: str
    field: str
    datatypes: tuple[int, ...]
    per_second: float
    absolute: bool
    meaning: str

    @property
    def kinds(self) -> str:
        """The numpy dtype kinds of :attr:`datatypes` (``'u'`` unsigned, ``'f'`` float...)."""
        return ''.join(sorted({_DTYPES[d][1] for d in self.datatypes}))

    @property
    def dtype(self) -> str:
        """The numpy dtype written (:attr:`datatypes`' first, little-endian)."""
        return _DTYPES[self.datatypes[0]]


# Per-point time conventions by driver, in order of preference (the first field present is
# read). Relative ones are taken as relative to the header stamp: the drivers stamp the scan
# (Ouster, Livox: its start; Velodyne: the stamp its ``time`` is relative to).
CONVENTIONS: dict[str, TimeConvention] = {
    'ouster': TimeConvention(
        'Ouster', 't', (_UINT32,), 1e9, False, 'uint32 ns since the scan start'
    ),
    'velodyne': TimeConvention(
        'Velodyne', 'time', (_FLOAT32, _FLOAT64), 1.0, False, 'float32 s relative to the stamp'
    ),
    'hesai': TimeConvention(
        'Hesai', 'timestamp', (_FLOAT64,), 1.0, True, 'float64 s since the epoch'
    ),
    'livox': TimeConvention(
        'Livox', 'offset_time', (_UINT32,), 1e9, False, 'uint32 ns since the frame start'
    ),
}
"""Driver name -> convention."""

TIME_FIELDS: dict[str, TimeConvention] = {c.field: c for c in CONVENTIONS.values()}
"""PointCloud2 field name -> convention (the same objects as :data:`CONVENTIONS`), in order of
preference."""


def _convention(name: str) -> TimeConvention:
    conv = TIME_FIELDS.get(name) or CONVENTIONS.get(name)
    if conv is None:
        raise DataError(
            f'unknown time field {name!r}: one of {sorted(TIME_FIELDS)} or a driver of '
            f'{sorted(CONVENTIONS)}'
        )
    return conv


def field_of(driver: str) -> str:
    """The time field ``driver`` (a key of :data:`CONVENTIONS`) writes.

    Raises:
        DataError: an unknown driver.
    """
    if driver not in CONVENTIONS:
        raise DataError(f'unknown driver {driver!r}: one of {sorted(CONVENTIONS)}')
    return CONVENTIONS[driver].field


def to_seconds(values: np.ndarray, field: str, stamp_ns: int = 0) -> np.ndarray:
    """A time field's raw values as float64 seconds relative to the stamp (unchecked: values
    that overflow or are not finite stay so).

    Args:
        values: ``(N,)`` the field's values as read.
        field: the field (or driver) name.
        stamp_ns: the header stamp (used by absolute conventions only).
    """
    convention = _convention(field)
    with np.errstate(over='ignore', invalid='ignore'):
        seconds = np.asarray(values).astype(np.float64)
        if convention.per_second != 1.0:
            seconds /= convention.per_second
        if convention.absolute:  # whole seconds first: the difference of close doubles is exact
            sec, nanosec = divmod(int(stamp_ns), _NS)
            seconds = (seconds - float(sec)) - nanosec * 1e-9
    return seconds


def to_field(times: np.ndarray, field: str, stamp_ns: int = 0) -> np.ndarray:
    """Seconds relative to the stamp as the raw values the driver of ``field`` writes (its
    :attr:`TimeConvention.dtype`): the inverse of :func:`to_seconds`.

    Raises:
        DataError: an unknown field, or times an unsigned count since the scan start cannot
            hold (before the stamp, or beyond its range).
    """
    convention = _convention(field)
    times = np.asarray(times, dtype=np.float64)
    if convention.dtype == '<u4':
        if times.size and (times.min() < 0 or times.max() * convention.per_second >= 2**32):
            limit = 2**32 / convention.per_second
            raise DataError(
                f'{convention.driver} {convention.field} counts {convention.meaning}: times '
                f'must be in [0, {limit:.3g}) s'
            )
        return np.round(times * convention.per_second).astype(np.uint32)
    if convention.absolute:
        sec, nanosec = divmod(int(stamp_ns), _NS)
        return ((times + nanosec * 1e-9) + float(sec)).astype(convention.dtype)
    with np.errstate(over='ignore', invalid='ignore'):
        return (times * convention.per_second).astype(convention.dtype)


def times_from_azimuth(
    points: np.ndarray,
    period: float,
    *,
    clockwise: bool = True,
    start_azimuth: float = math.pi,
) -> np.ndarray:
    """Per-point times from the azimuth, for clouds without a time field.

    The head points at ``start_azimuth`` when the scan starts (its stamp) and turns through
    360 deg in ``period``; azimuth is counted counter-clockwise from +x (x forward, y left).

    Args:
        points: ``(N, 2+)`` points (x, y used) or ``(N,)`` azimuths in radians.
        period: seconds per revolution.
        clockwise: the head turns clockwise seen from above (Velodyne, Ouster).
        start_azimuth: radians; ``pi`` (behind the sensor) is Ouster's frame split.

    Returns:
        ``(N,)`` float64 seconds in ``[0, period]`` after the stamp.

    Raises:
        DataError: bad shape or a non-positive period.
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1:
        azimuth = arr
    elif arr.ndim == 2 and arr.shape[1] >= 2:
        azimuth = np.arctan2(arr[:, 1], arr[:, 0])
    else:
        raise DataError(f'points must be (N, 2+) or azimuths (N,), got shape {arr.shape}')
    if not period > 0:
        raise DataError(f'period must be > 0, got {period}')
    turned = (start_azimuth - azimuth) if clockwise else (azimuth - start_azimuth)
    return np.mod(turned, 2 * np.pi) * (period / (2 * np.pi))

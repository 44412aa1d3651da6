"""Motion compensation of spinning-lidar scans (pure numpy): per-point times and deskewing.

A spinning lidar takes a scan over one revolution (0.1 s at 10 Hz) while it moves; the driver
writes each point in the sensor frame *at the time it was measured*. Deskewing moves every point
into the sensor frame at one reference time, the scan's stamp, with the sensor's motion during
the scan, taken as constant velocity (one body twist; the pose at time ``t`` after the stamp is
``exp(t * twist)``, the SE(3) exponential).

Three steps, three functions:

1. ``relative_times(values, convention, stamp_ns=...)``: a driver's per-point time field as
   float64 seconds relative to the stamp (``CONVENTIONS``: Ouster ``t``, uint32 ns since the
   scan's start, which is the stamp; Velodyne ``time``, float32 s relative to the stamp; Hesai
   ``timestamp``, float64 s since the epoch; Livox ``offset_time``, uint32 ns since the frame's
   start, its stamp). Values that cannot be times of one scan relative to its stamp (out of
   ``+/- max_abs_s``, spread over more than ``max_span_s``, the wrong datatype) raise
   ``TimeConventionError``, which says what the values look like instead.
2. ``times_from_azimuth(points, period)`` when a cloud has no time field: the time at which the
   head pointed at each point (spin direction and scan start angle as parameters).
3. ``deskew(points, times, motion)``: ``motion`` is either the ``(4, 4)`` motion over one scan
   period (``T_prev_cur`` of the last odometry step, the pose of the sensor one period later in
   the frame at the stamp, with ``period``) or a ``(6,)`` body twist ``(vx, vy, vz, wx, wy, wz)``
   in m/s and rad/s in the sensor frame.

Example (the node, per scan, with its last odometry increment ``T_prev_cur`` over ``dt`` s):
    >>> times = relative_times(cloud_t_field, 't', stamp_ns=stamp)  # doctest: +SKIP
    >>> xyz = deskew(xyz, times, T_prev_cur, period=dt)  # doctest: +SKIP
"""

from __future__ import annotations

import math

import numpy as np

from relato_core.errors import DataError
from relato_core.pointcloud2 import CONVENTIONS, TimeConvention

__all__ = [
    'CONVENTIONS',
    'FIELD_CONVENTIONS',
    'TimeConvention',
    'TimeConventionError',
    'deskew',
    'motion_twist',
    'pose_at',
    'relative_times',
    'times_from_azimuth',
]

_NS = 1_000_000_000
_SMALL_ANGLE = 0.1  # rad; below it the exp/log coefficients use their Taylor series


class TimeConventionError(DataError):
    """Per-point times that do not fit the convention they were read with."""


# The conventions (CONVENTIONS, TimeConvention) are defined once, in relato_core.pointcloud2.
FIELD_CONVENTIONS: dict[str, str] = {c.field: name for name, c in CONVENTIONS.items()}
"""PointCloud2 field name -> driver name (``'t'`` -> ``'ouster'``, ...)."""


def _convention(name: str) -> TimeConvention:
    key = FIELD_CONVENTIONS.get(name, name)
    try:
        return CONVENTIONS[key]
    except KeyError as err:
        known = sorted(CONVENTIONS) + sorted(FIELD_CONVENTIONS)
        raise TimeConventionError(
            f'unknown time convention {name!r}; use a driver or field name: {known}'
        ) from err


def _looks_like(seconds: np.ndarray) -> str:
    big = float(np.nanmax(np.abs(seconds))) if seconds.size else 0.0
    if big > 1e8:
        return 'they look like seconds since the epoch (Hesai timestamp)'
    if big > 1e4:
        return 'they look like nanoseconds (Ouster t, Livox offset_time)'
    if big > 10:
        return 'they look like milli- or microseconds'
    return 'a scan spans one revolution, about 0.05-0.2 s'


def relative_times(
    values: np.ndarray,
    convention: str,
    *,
    stamp_ns: int | None = None,
    max_abs_s: float = 1.0,
    max_span_s: float = 1.0,
) -> np.ndarray:
    """A driver's per-point time field as float64 seconds relative to the scan's stamp.

    Args:
        values: ``(N,)`` the field's raw values (their numpy dtype is checked).
        convention: a driver (``'ouster'``, ``'velodyne'``, ``'hesai'``, ``'livox'``) or a
            field name (``'t'``, ``'time'``, ``'timestamp'``, ``'offset_time'``).
        stamp_ns: the header stamp, ns since the epoch (needed for absolute conventions).
        max_abs_s: every time must lie within ``+/- max_abs_s`` of the stamp.
        max_span_s: the times may spread over at most this many seconds.

    Returns:
        ``(N,)`` float64 seconds, negative before the stamp.

    Raises:
        TimeConventionError: unknown convention, wrong datatype, a missing stamp, non-finite
            values, or values out of the bounds (the message says what they look like).
    """
    conv = _convention(convention)
    raw = np.asarray(values)
    if raw.ndim != 1:
        raise TimeConventionError(f'{conv.field}: times must be (N,), got shape {raw.shape}')
    if raw.dtype.kind not in conv.kinds:
        raise TimeConventionError(
            f'{conv.driver} {conv.field!r} is {conv.meaning}; got dtype {raw.dtype} '
            f"(another driver's field read as {conv.driver}'s?)"
        )
    seconds = raw.astype(np.float64)
    if conv.per_second != 1.0:
        seconds /= conv.per_second
    if conv.absolute:
        if stamp_ns is None:
            raise TimeConventionError(f'{conv.driver} {conv.field!r} is absolute: give stamp_ns')
        sec, nanosec = divmod(int(stamp_ns), _NS)
        seconds = (seconds - float(sec)) - nanosec * 1e-9  # whole seconds first: exact
    if raw.size == 0:
        return seconds
    if not np.isfinite(seconds).all():
        bad = np.count_nonzero(~np.isfinite(seconds))
        raise TimeConventionError(f'{conv.field}: {bad} non-finite times')
    lo, hi = float(seconds.min()), float(seconds.max())
    if lo < -max_abs_s or hi > max_abs_s or hi - lo > max_span_s:
        raise TimeConventionError(
            f'{conv.field} read as {conv.driver} ({conv.meaning}) gives times {lo:.6g} .. '
            f'{hi:.6g} s from the stamp, outside +/- {max_abs_s} s or spread over more than '
            f'{max_span_s} s: {_looks_like(seconds)}'
        )
    return seconds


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


# ---------------------------------------------------------------------------------------------
# SE(3): body twists (v, w), the pose after time t is exp(t * twist).


def _rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector ``(3,)`` of ``R`` (angle in [0, pi]), from its quaternion (Shepperd)."""
    tr = np.trace(R)
    diag = np.diag(R)
    k = int(np.argmax([tr, *diag]))
    if k == 0:
        w = math.sqrt(max(1.0 + tr, 0.0)) / 2
        q = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (4 * w)
    else:
        i = k - 1
        j, m = (i + 1) % 3, (i + 2) % 3
        q = np.empty(3)
        q[i] = math.sqrt(max(1.0 + 2 * R[i, i] - tr, 0.0)) / 2
        q[j] = (R[j, i] + R[i, j]) / (4 * q[i])
        q[m] = (R[m, i] + R[i, m]) / (4 * q[i])
        w = (R[m, j] - R[j, m]) / (4 * q[i])
    if w < 0:
        q, w = -q, -w
    n = float(np.linalg.norm(q))
    if n < 1e-300:
        return np.zeros(3)
    theta = 2 * math.atan2(n, w)
    return q * (theta / n)


def _coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``sin(t)/t``, ``(1 - cos(t))/t^2``, ``(t - sin(t))/t^3``, Taylor series near 0.

    The series (through ``t^8``, in Horner form: the first term left out is below 3e-16,
    relative, at ``t = 0.1``) are evaluated alone when every angle is small, which is every
    deskew of a sweep (``|w| * 0.1 s`` stays below 0.1 rad up to 57 deg/s): the closed forms,
    with their ``sin``, ``cos`` and divisions, only where an angle needs them.
    """
    theta = np.asarray(theta, dtype=np.float64)
    t2 = theta * theta
    a = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72)))
    b = 0.5 * (1 - t2 / 12 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90))))
    c = (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110)))) / 6
    large = theta >= _SMALL_ANGLE
    if large.any():
        t = theta[large]
        a[large] = np.sin(t) / t
        b[large] = (1 - np.cos(t)) / (t * t)
        c[large] = (t - np.sin(t)) / (t * t * t)
    return a, b, c


def _check_rigid(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise DataError(f'motion must be a finite (4, 4) transform, got shape {T.shape}')
    R = T[:3, :3]
    if (
        np.abs(R.T @ R - np.eye(3)).max() > 1e-6
        or np.linalg.det(R) <= 0
        or np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-12
    ):
        raise DataError('motion is not a rigid transform (rotation not orthonormal)')
    return T


def motion_twist(T: np.ndarray, period: float) -> np.ndarray:
    """The constant body twist that moves the sensor by ``T`` in ``period`` seconds.

    Args:
        T: ``(4, 4)`` rigid: the sensor's pose ``period`` s later in its frame now
            (``T_prev_cur`` of consecutive scans ``period`` s apart).
        period: seconds.

    Returns:
        ``(6,)`` float64 ``(vx, vy, vz, wx, wy, wz)``, m/s and rad/s: ``log(T) / period``.

    Raises:
        DataError: not a rigid transform, or ``period <= 0``.
    """
    T = _check_rigid(T)
    if not period > 0:
        raise DataError(f'period must be > 0, got {period}')
    w = _rotation_log(T[:3, :3])
    theta = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < _SMALL_ANGLE:
        coef = 1 / 12 + theta**2 / 720 + theta**4 / 30240 + theta**6 / 1209600
    else:
        coef = (1 - theta * math.sin(theta) / (2 * (1 - math.cos(theta)))) / theta**2
    V_inv = np.eye(3) - 0.5 * W + coef * (W @ W)
    return np.concatenate([V_inv @ T[:3, 3], w]) / period


def _twist(motion: np.ndarray, period: float | None) -> np.ndarray:
    motion = np.asarray(motion, dtype=np.float64)
    if motion.shape == (4, 4):
        if period is None:
            raise DataError('a (4, 4) motion needs its period (seconds it took)')
        return motion_twist(motion, period)
    if motion.shape == (6,):
        if not np.isfinite(motion).all():
            raise DataError('twist must be finite')
        return motion
    raise DataError(f'motion must be a (4, 4) transform or a (6,) twist, got {motion.shape}')


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _exp_apply(twist: np.ndarray, dt: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``exp(dt_i * twist) @ p_i`` for every point: ``(N,)`` times, ``(N, 3)`` points.

    The twist is one for all points, so with ``phi_i = dt_i w`` and ``rho_i = dt_i v``:
    ``phi_i x p = dt_i (w x p)`` and ``phi_i x (phi_i x p) = dt_i^2 w x (w x p)`` (two
    ``(N, 3) @ (3, 3)`` products with the one ``[w]x`` for the whole cloud), and the
    translation part is ``dt_i v + b_i dt_i^2 (w x v) + c_i dt_i^3 w x (w x v)`` (constant
    vectors): the same closed form as applying each point's own ``exp``, equal to float64
    rounding.
    """
    v, w = twist[:3], twist[3:]
    a, b, c = _coefficients(np.abs(dt) * float(np.linalg.norm(w)))
    W = _hat(w)
    wp = points @ W.T  # W p
    wwp = wp @ W.T  # W^2 p
    wv = W @ v
    wwv = W @ wv
    dt2 = dt * dt
    bd = b * dt2
    out = points + (a * dt)[:, None] * wp
    wwp += wv
    out += bd[:, None] * wwp
    out += np.stack([dt, c * dt2 * dt], axis=1) @ np.stack([v, wwv])
    return out


def pose_at(
    motion: np.ndarray, times: np.ndarray | float, period: float | None = None
) -> np.ndarray:
    """Sensor poses at ``times`` (s after the stamp) under constant velocity, in its frame then.

    Args:
        motion: ``(4, 4)`` motion over ``period`` s, or a ``(6,)`` body twist.
        times: ``(K,)`` or a scalar.
        period: seconds of a ``(4, 4)`` motion.

    Returns:
        ``(K, 4, 4)`` float64 (``(4, 4)`` for a scalar): ``exp(t * twist)``.
    """
    twist = _twist(motion, period)
    t = np.atleast_1d(np.asarray(times, dtype=np.float64))
    phi = t[:, None] * twist[3:]
    rho = t[:, None] * twist[:3]
    a, b, c = _coefficients(np.abs(t) * float(np.linalg.norm(twist[3:])))
    hat = np.zeros((len(t), 3, 3))
    hat[:, 0, 1], hat[:, 0, 2], hat[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    hat = hat - hat.transpose(0, 2, 1)
    hat2 = hat @ hat
    eye = np.eye(3)
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = eye + a[:, None, None] * hat + b[:, None, None] * hat2
    V = eye + b[:, None, None] * hat + c[:, None, None] * hat2
    out[:, :3, 3] = np.einsum('kij,kj->ki', V, rho)
    return out[0] if np.ndim(times) == 0 else out


def deskew(
    points: np.ndarray,
    times: np.ndarray,
    motion: np.ndarray,
    *,
    period: float | None = None,
    reference_time: float = 0.0,
) -> np.ndarray:
    """Moves every point into the sensor frame at ``reference_time`` (constant velocity).

    Point ``i`` was measured in the sensor frame at ``times[i]``; the sensor's pose then, in
    the frame at the reference time, is ``exp((times[i] - reference_time) * twist)``, so the
    point becomes ``exp((times[i] - reference_time) * twist) @ p_i``.

    Args:
        points: ``(N, 3+)`` (only x, y, z are used).
        times: ``(N,)`` seconds relative to the stamp (``relative_times`` or
            ``times_from_azimuth``).
        motion: ``(4, 4)`` rigid motion over ``period`` seconds (``T_prev_cur`` of the last
            odometry step: the pose one period later in the frame now), or a ``(6,)`` body twist
            ``(vx, vy, vz, wx, wy, wz)`` in m/s and rad/s.
        period: seconds ``motion`` took (a ``(4, 4)`` motion only).
        reference_time: seconds relative to the stamp of the output frame (0: the stamp).

    Returns:
        ``(N, 3)`` float64. Zero motion returns the points unchanged.

    Raises:
        DataError: shapes that do not match, non-finite times, a non-rigid motion.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f'points must be (N, 3+), got shape {pts.shape}')
    t = np.asarray(times, dtype=np.float64)
    if t.shape != (len(pts),):
        raise DataError(f'times must be ({len(pts)},), got shape {t.shape}')
    if not np.isfinite(t).all():
        raise DataError('times must be finite')
    twist = _twist(motion, period)
    return _exp_apply(twist, t - float(reference_time), np.ascontiguousarray(pts[:, :3]))

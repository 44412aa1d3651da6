"""What the odometry answers for one scan: its status, its path, and the update itself.

:class:`OdometryUpdate` is what any odometry answers; :class:`TrackedUpdate` adds which path
(:class:`Path`) produced the pose and the tracking state. :func:`tracked_update` is the one
builder of a :class:`TrackedUpdate`: every outcome of
:meth:`~relato_core.odometry.tracking.TrackingOdometry.process` goes through it.

Example:
    >>> update = tracked_update(Status.FIRST, 'first scan', scan, None, pose=np.eye(4),
    ...                         twist=np.zeros(6), path=Path.FIRST)  # doctest: +SKIP
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from relato_core.odometry.covariance import ORIGIN_VARIANCE

if TYPE_CHECKING:
    from relato_core.odometry.local_map import TrackResult
    from relato_core.protocol import RegistrationResult

__all__ = ['OdometryUpdate', 'Path', 'Stamped', 'Status', 'TrackedUpdate', 'tracked_update']


class Status(enum.StrEnum):
    """What happened to one scan."""

    FIRST = 'first'  # the first scan (after a reset): the origin of odom
    OK = 'ok'  # registered and trusted: pose integrated, scan became the reference
    HELD = 'held'  # registration failed; constant-velocity guess returned (not integrated)
    FAILED = 'failed'  # registration failed (on_failure=skip): nothing to publish
    SKIPPED = 'skipped'  # unusable input (empty, stamps, frame): not registered

    @property
    def publishable(self) -> bool:
        """True when the update carries a pose worth publishing."""
        return self in (Status.FIRST, Status.OK, Status.HELD)


class Path(enum.StrEnum):
    """Which path produced a scan's pose."""

    FIRST = 'first'
    TRACKING = 'tracking'
    GLOBAL = 'global'
    FALLBACK = 'fallback'  # the global path, answered by the classical fallback
    NONE = ''  # no pose (skipped / failed / held)


@dataclass
class OdometryUpdate:
    """The outcome of ``TrackingOdometry.process`` for one scan (sensor frame).

    Attributes:
        status: see :class:`Status`.
        reason: why (``'ok'`` when nothing went wrong).
        pose: ``(4, 4)`` T_odom_sensor of this scan (for ``failed``/``skipped``: the last
            trusted pose, i.e. the reference's).
        increment: ``(4, 4)`` T_prev_curr, this scan in the reference scan's frame (identity for
            ``first``/``failed``/``skipped``).
        covariance: ``(6, 6)`` covariance of the increment, ``(x, y, z, roll, pitch, yaw)``
            perturbations in the current scan's frame; inflated for ``held``.
        twist: ``(6,)`` body twist ``(vx, vy, vz, wx, wy, wz)`` of the sensor in its own frame
            (m/s, rad/s), from the increment and the stamps.
        stamp_ns: this scan's stamp.
        frame_id: this scan's frame.
        prev_stamp_ns: the reference's stamp (None for ``first``).
        prev_frame_id: the reference's frame (None for ``first``).
        result: the registrar's result, or the tracker's for a tracked scan (None when no
            registration ran).
        consecutive_failures: consecutive rejections of usable scans, this one included.
        reference_replaced: the reference was replaced by this scan after too many failures.
        dt: seconds between the reference and this scan (0 for ``first``).
    """

    status: Status
    reason: str
    pose: np.ndarray
    increment: np.ndarray
    covariance: np.ndarray
    twist: np.ndarray
    stamp_ns: int
    frame_id: str
    prev_stamp_ns: int | None = None
    prev_frame_id: str | None = None
    result: RegistrationResult | TrackResult | None = None
    consecutive_failures: int = 0
    reference_replaced: bool = False
    dt: float = 0.0

    @property
    def publishable(self) -> bool:
        return self.status.publishable


@dataclass
class TrackedUpdate(OdometryUpdate):
    """:class:`OdometryUpdate` plus the path and the tracking state.

    Attributes:
        path: see :class:`Path`.
        track: the tracker's result (None when it did not run).
        crosscheck: whether a cross-check of this scan was requested.
        relocalised: this scan was re-localised after a cross-check disagreed.
        global_reason: why the global path ran (``''`` for tracking).
    """

    path: Path = Path.NONE
    track: TrackResult | None = None
    crosscheck: bool = False
    relocalised: bool = False
    global_reason: str = ''


class Stamped(Protocol):
    """A scan's stamp and frame (the current scan, or the reference it is registered onto)."""

    stamp_ns: int
    frame_id: str


def tracked_update(
    status: Status,
    reason: str,
    scan: Stamped,
    reference: Stamped | None,
    *,
    pose: np.ndarray,
    twist: np.ndarray,
    increment: np.ndarray | None = None,
    covariance: np.ndarray | None = None,
    dt: float = 0.0,
    result: RegistrationResult | TrackResult | None = None,
    track: TrackResult | None = None,
    path: Path = Path.NONE,
    crosscheck: bool = False,
    relocalised: bool = False,
    global_reason: str = '',
    consecutive_failures: int = 0,
    reference_replaced: bool = False,
) -> TrackedUpdate:
    """The update of ``scan`` registered (or not) onto ``reference``; arrays are copied.

    Args:
        status, reason: see :class:`OdometryUpdate`.
        scan: this scan's stamp and frame.
        reference: the reference's (None before the first scan).
        pose: ``(4, 4)`` T_odom_sensor.
        twist: ``(6,)`` body twist.
        increment: ``(4, 4)`` T_prev_curr (None: identity, nothing was integrated).
        covariance: ``(6, 6)`` (None: the origin's, a scan that moved nothing).
        dt, result, track, path, crosscheck, relocalised, global_reason,
            consecutive_failures, reference_replaced: see :class:`OdometryUpdate` and
            :class:`TrackedUpdate`.
    """
    return TrackedUpdate(
        status=status,
        reason=reason,
        pose=pose.copy(),
        increment=np.eye(4) if increment is None else increment.copy(),
        covariance=np.eye(6) * ORIGIN_VARIANCE if covariance is None else covariance.copy(),
        twist=twist.copy(),
        stamp_ns=scan.stamp_ns,
        frame_id=scan.frame_id,
        prev_stamp_ns=reference.stamp_ns if reference is not None else None,
        prev_frame_id=reference.frame_id if reference is not None else None,
        result=result,
        consecutive_failures=consecutive_failures,
        reference_replaced=reference_replaced,
        dt=dt,
        path=path,
        track=track,
        crosscheck=crosscheck,
        relocalised=relocalised,
        global_reason=global_reason,
    )

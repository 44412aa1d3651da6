"""Odometry that tracks against a local map and calls the global registrar when it must.

Each scan is registered (as the source) onto the previous trusted scan or the map (the target,
called the *reference*); the pose of the new scan is ``T_odom_curr = T_odom_ref @ T_ref_curr``.
Poses are of the sensor: ``odom`` is the sensor's frame at the first scan (after a reset); the
ROS node turns them into poses of the vehicle's base
(:func:`~relato_core.odometry.base_frame.to_base_frame`).

Per scan:

0. **Compensate** (the motion compensation stage, :mod:`~relato_core.stages.deskew`): with
   per-point times and a known motion the scan is moved into the sensor frame at its stamp;
   the pose answered is the pose at the stamp. Once a path has registered the scan, the stage
   compensates it again with the motion found (as often as it decides). Times that cannot be
   the scan's leave it as it is (``deskew_skipped``, the reason in ``last_deskew``).
1. **Predict** ``T_odom_curr`` with the constant-velocity (body twist) model.
2. **Track** (the default path): refine the prediction against the local voxel map of recent
   trusted scans (:class:`~relato_core.odometry.local_map.LocalMapTracker`) and verify it
   (fitness, RMSE, degeneracy, size of the correction). A pass is published at once.
3. **Global** path, when tracking fails its checks, after a cross-check disagreed, or when the
   predicted motion is beyond what local refinement reaches (``max_predicted_*``): the registrar
   (network + hypotheses + FPFH fallback) registers the scan onto the previous trusted scan, the
   answer is refined against the local map, and the map is re-anchored on these two scans.
   At start (no motion model yet) and after a gap the scan is tracked from the extrapolated
   prediction first: only a pass is kept, and it is cross-checked by the network at once.
4. **Cross-check** (:mod:`relato_core.odometry.crosscheck`): every ``crosscheck_every``-th
   tracked scan, the first after a start or gap, and any tracked scan whose verification margin
   is below ``crosscheck_margin`` is registered globally off the scan path. When its trusted
   answer disagrees with the tracked increment, the trajectory after that scan is corrected once
   and the next scan is re-localised through the global path (counted: ``relocalised``).
5. **Idle** (``idle()``, called by the node while the next scan is awaited): after a first scan
   or a global answer the registrar prepares and encodes that scan as it is (and builds its
   covariances), the target of the next pair, which then likely takes the global path too; it
   stops between those steps when a scan arrives.

``tracking.enabled: false`` gives scan-to-scan global odometry (every scan through step 3).

What is never integrated: a scan whose input is unusable (empty, non-finite, too few points,
a stamp that does not advance, a different ``frame_id``) and a registration that is not
trusted. On a failed registration ``node.on_failure`` chooses

* ``skip``: nothing is published; the reference stays, so the next scan is registered onto it;
* ``constant_velocity``: a pose predicted from the last trusted body twist is returned with
  status ``held`` and the covariance inflated by ``node.failure_covariance_scale``; it is not
  used as a reference either.

After ``node.max_consecutive_failures`` consecutive rejections of usable scans the reference is
replaced by the current scan (its pose is the constant-velocity prediction), so that odometry
recovers from a scene change, a new ``frame_id`` or a bag that loops back in time.

Example:
    >>> odom = get_odometry(cfg, Registrar(global_config(cfg)), None)  # doctest: +SKIP
    >>> update = odom.process(points, stamp_ns, 'velodyne')  # doctest: +SKIP
    >>> update.status, update.path  # 'ok', 'tracking'  # doctest: +SKIP
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relato_core.ambiguity import AmbiguitySettings
from relato_core.config import (
    DeskewConfig,
    NodeConfig,
    RelatoConfig,
    TrackingConfig,
    VerifyConfig,
)
from relato_core.errors import DataError, RelatoError
from relato_core.geometry import finite_mask, transform_errors
from relato_core.geometry.se3 import (
    body_twist,
    is_rigid,
    orthonormalize,
    rigid_inverse,
    se3_exp,
    se3_log,
)
from relato_core.odometry.checks import resolve_min_points, trusted
from relato_core.odometry.covariance import clean_covariance, fallback_covariance
from relato_core.odometry.crosscheck import CrossCheck, CrossChecker, close_quietly
from relato_core.odometry.local_map import LocalMapTracker, TrackResult, TrackScan, get_tracking
from relato_core.odometry.prior import MotionPrior, Prediction, get_prior
from relato_core.odometry.start_check import start_alias
from relato_core.odometry.updates import Path, Status, TrackedUpdate, tracked_update
from relato_core.protocol import ClosableRegistration, OdometryRegistration, RegistrationResult
from relato_core.stage_registry import reads
from relato_core.stages.deskew import Compensation, Compensator, RawScan, get_compensator
from relato_core.stages.verify import get_alias_settings

__all__ = ['TrackingOdometry', 'get_odometry', 'global_config', 'usable_points']

_NS = 1e-9
# A scan later than this many times the last trusted interval is after a gap: the constant-
# velocity guess is then also retried without (see TrackingOdometry._global).
_GAP_FACTOR = 1.5
# Trusted scans remembered for re-anchoring and cross-check corrections.
_HISTORY = 8
# A motion hypothesis this close to one already tracked from is not tried (deg, m).
_SAME_START = (1.0, 0.1)
# The global answer refined against the local map is kept when it stays this close (deg, m).
_REFINED_BASIN = (2.0, 0.5)
# What a registrar may raise for a scan that it cannot register (the scan is then rejected).
_REGISTRATION_ERRORS = (RelatoError, np.linalg.LinAlgError, ValueError, RuntimeError)


@dataclass(frozen=True)
class _Stamp:
    stamp_ns: int
    frame_id: str


@dataclass
class _Scan:
    """The scan being processed."""

    points: np.ndarray  # (N, 3) finite, sensor frame
    prepared: TrackScan | None  # for the tracker (None: too sparse to track)
    stamp_ns: int
    frame_id: str


@dataclass
class _Trusted:
    """A trusted scan: the reference, or one remembered in the history."""

    points: np.ndarray  # (N, 3) sensor frame
    scan: TrackScan | None
    stamp_ns: int
    frame_id: str
    pose: np.ndarray  # (4, 4) T_odom_sensor
    covariance: np.ndarray = field(default_factory=fallback_covariance)


@dataclass
class _Answer:
    """A trusted increment of the current scan, from one path."""

    increment: np.ndarray  # (4, 4) T_ref_curr
    covariance: np.ndarray  # (6, 6) clean: the tracker's, or the registrar's cleaned
    path: Path  # TRACKING; GLOBAL or FALLBACK (these re-anchor the map)
    track: TrackResult | None  # the tracker's result, when it ran
    result: RegistrationResult | None = None  # the global path's
    predicted: np.ndarray | None = None  # tracking: the predicted T_odom_curr (for sigma)
    force_check: bool = False  # tracking: cross-check this scan whatever the count
    relocalised: bool = False  # global: after a cross-check disagreed
    global_reason: str = ''


class TrackingOdometry:
    """Tracking-first odometry over a local map, with a global registrar and a cross-check.

    Args:
        registrar: the global path (``relato_core.registrar.Registrar``).
        node_cfg: ``on_failure``, ``failure_covariance_scale``, ``max_consecutive_failures``.
        tracker: the local-map tracker (default: :func:`get_tracking` of ``config`` and the
            other sections' defaults); its ``tracking`` section bounds the predicted motion it
            refines (``max_predicted_*``).
        config: the ``tracking`` section (default: its defaults); validated here.
        crosscheck_registrar: a second registrar for the cross-check thread (None: no
            cross-check).
        min_points: see :func:`~relato_core.odometry.checks.resolve_min_points`.
        deskew: the ``deskew`` section of the motion compensation stage (default: its
            defaults); validated here.
        prior: how far the prediction may be off, for the global path's alias search
            (default: :func:`~relato_core.odometry.prior.get_prior` of the ``verify``
            defaults).
        aliases: the search for aliases of a scan tracked without a motion model
            (:mod:`~relato_core.odometry.start_check`; default: its defaults; None: none).
    """

    def __init__(
        self,
        registrar: OdometryRegistration,
        node_cfg: NodeConfig,
        tracker: LocalMapTracker | None = None,
        config: TrackingConfig | None = None,
        crosscheck_registrar: ClosableRegistration | None = None,
        min_points: int | None = None,
        deskew: DeskewConfig | None = None,
        prior: MotionPrior | None = None,
        aliases: AmbiguitySettings | None = AmbiguitySettings(),  # noqa: B008 (frozen)
    ) -> None:
        self.aliases = aliases
        self.prior = prior if prior is not None else get_prior(VerifyConfig())
        self._prediction = Prediction()  # the scan being processed's (:meth:`_predict`)
        self.config = config if config is not None else TrackingConfig()
        self.config.validate()
        deskew = deskew if deskew is not None else DeskewConfig()
        self.compensator: Compensator = get_compensator(RelatoConfig(deskew=deskew))
        self._registrar = registrar
        self._cfg = node_cfg
        self.tracker = tracker or get_tracking(RelatoConfig(tracking=self.config))
        self._min_points = resolve_min_points(registrar, min_points)
        self.checker = (
            CrossChecker(
                crosscheck_registrar,
                self.config.crosscheck_rotation_deg,
                self.config.crosscheck_translation,
            )
            if crosscheck_registrar is not None
            else None
        )
        self._counts = dict.fromkeys(
            ('tracking', 'global', 'fallback', 'tracking_rejected', 'relocalised'), 0
        )
        self._epoch = 0
        self.reset()

    # -- state ------------------------------------------------------------------------------

    def reset(self, pose: np.ndarray | None = None) -> None:
        """Forgets the map, the reference, the velocity; the next scan is ``first``."""
        self._epoch += 1  # cross-checks still running belong to the past
        self._reference: _Trusted | None = None
        self._history: collections.deque[_Trusted] = collections.deque(maxlen=_HISTORY)
        self._pose0 = np.eye(4) if pose is None else np.asarray(pose, np.float64).copy()
        self._twist = np.zeros(6)
        self._velocity = np.zeros(3)  # m/s in odom, of the last trusted increment
        self._has_motion = False  # a trusted increment exists (the motion model is known)
        self._last_dt = 0.0
        self._last_stamp_ns: int | None = None
        self._failures = 0
        self._tracked_since_check = 0
        self._relocalise = ''  # why the next scan must take the global path
        self._prime: np.ndarray | None = None  # the next pair's target, to prime (idle())
        self._first_raw: RawScan | None = None  # the first scan as given (compensated later)
        self._raw: RawScan | None = None  # this scan as given (compensated again)
        self.compensator.reset()
        self.tracker.reset()
        self.prior.reset()

    @reads('node', 'deskew')  # the sections it takes in place (the rest: a new odometry)
    def reconfigure(
        self,
        registrar: OdometryRegistration | None,
        node_cfg: NodeConfig,
        crosscheck: ClosableRegistration | None = None,
        deskew: DeskewConfig | None = None,
    ) -> None:
        """Swaps the global registrar (and the cross-check's) and/or the node and deskew
        settings, keeping the map and the pose."""
        if deskew is not None:
            self.compensator = self.compensator.with_config(deskew)
        if crosscheck is not None and self.checker is not None:
            self.checker.registrar = crosscheck  # read once per job
        elif crosscheck is not None:  # no cross-check to give it to: end its child process
            close_quietly(crosscheck)
        if registrar is not None:
            self._registrar = registrar
            self._min_points = resolve_min_points(registrar, None)
        self._cfg = node_cfg

    def close(self) -> None:
        """Stops the cross-check thread."""
        if self.checker is not None:
            self.checker.close()

    @property
    def counts(self) -> dict[str, int]:
        """Scans by path (``tracking``, ``global``, ``fallback``), ``tracking_rejected``,
        ``relocalised``, and the compensation stage's ``deskewed``, ``deskew_skipped``."""
        return {**self._counts, **self.compensator.counts}

    @property
    def last_deskew(self) -> Compensation:
        """What the compensation stage did to the last scan (``reason``: for the log)."""
        return self.compensator.last

    @property
    def deskew(self) -> DeskewConfig:
        """The compensation stage's ``deskew`` section."""
        return self.compensator.config

    @property
    def registrar(self) -> OdometryRegistration:
        return self._registrar

    @property
    def has_reference(self) -> bool:
        return self._reference is not None

    @property
    def pose(self) -> np.ndarray:
        return (self._reference.pose if self._reference else self._pose0).copy()

    @property
    def twist(self) -> np.ndarray:
        return self._twist.copy()

    @property
    def consecutive_failures(self) -> int:
        return self._failures

    def predict(self, stamp_ns: int) -> np.ndarray:
        """Constant-velocity T_ref_curr at ``stamp_ns`` (identity without a reference)."""
        if self._reference is None:
            return np.eye(4)
        dt = (int(stamp_ns) - self._reference.stamp_ns) * _NS
        return se3_exp(self._twist * dt) if dt > 0.0 else np.eye(4)

    # -- one scan ---------------------------------------------------------------------------

    def process(
        self,
        points: np.ndarray,
        stamp_ns: int,
        frame_id: str,
        times: np.ndarray | None = None,
    ) -> TrackedUpdate:
        """One scan: deskew, track, else the global path; see the module docstring.

        Args:
            points: ``(N, 3+)`` sensor frame, metres, each point where it was measured.
            stamp_ns: the scan's stamp.
            frame_id: the scan's frame.
            times: ``(N,)`` seconds of each point relative to the stamp (the cloud's time
                field), or None.

        Never raises for bad input (see :class:`~relato_core.odometry.updates.Status`); bad
        times only leave the scan undeskewed (``last_deskew.reason``).
        """
        stamp_ns = int(stamp_ns)
        self._collect_crosschecks()
        known = self._twist if self._moving(stamp_ns, frame_id) else None
        out = self.compensator.first(points, times, known)
        self._raw = out.raw  # the scan as given: compensated again once registered
        if self._reference is None:  # the first scan: compensated once its motion is known
            self._first_raw = self._raw
        try:
            scan = self._scan(out.points, stamp_ns, frame_id)
        except DataError as err:
            return self._skip(str(err), stamp_ns, frame_id)
        ref = self._reference
        if ref is None:
            return self._first(scan)
        if self._last_stamp_ns is not None and stamp_ns <= self._last_stamp_ns:
            kind = 'duplicate' if stamp_ns == self._last_stamp_ns else 'non-monotonic'
            reason = f'{kind} stamp {stamp_ns} ns (last {self._last_stamp_ns} ns)'
            return self._reject(reason, scan, registration_failed=False)
        if frame_id != ref.frame_id:
            self._last_stamp_ns = stamp_ns
            reason = f'frame_id changed from {ref.frame_id!r} to {frame_id!r}'
            return self._reject(reason, scan, registration_failed=False)
        self._last_stamp_ns = stamp_ns
        dt = (stamp_ns - ref.stamp_ns) * _NS
        prediction = self._predict(stamp_ns)  # T_ref_curr of each motion model, best first
        starts, predicted = prediction.starts, prediction.starts[0]
        gap = self._has_motion and dt > _GAP_FACTOR * self._last_dt
        reason = self._global_reason()
        track = None
        if not reason and scan.prepared is None:
            reason = self.tracker.reach(predicted)
        elif not reason:  # the tracker refuses a prediction out of its reach (out_of_reach)
            track, answer = self._track(scan, starts, dt, gap)
            if track.reasons == ['out_of_reach']:
                return self._global(scan, predicted, track.message, None)
            if answer is not None:
                return self._accept(answer[0], answer[1])
            self._counts['tracking_rejected'] += 1
            reason = f'tracking not trusted: {track.message}'
        return self._global(scan, predicted, reason, track)

    def _check_start(self, scan: _Scan, track: TrackResult) -> None:
        """Marks a scan tracked without a motion model untrusted when its answer is aliased
        (:func:`~relato_core.odometry.start_check.start_alias`)."""
        ref = self._reference
        if self.aliases is None or ref is None or ref.scan is None or scan.prepared is None:
            return
        increment = rigid_inverse(ref.pose) @ track.transform
        why = start_alias(scan.prepared, ref.scan, increment, self.aliases)
        if why:
            track.success = False
            track.reasons.append('aliased')
            track.message = f'no motion model and {why}'

    def _predict(self, stamp_ns: int) -> Prediction:
        """Each motion model's ``T_ref_curr`` at ``stamp_ns`` and the starts they give, the best
        of recent scans first (:mod:`relato_core.odometry.prior`); kept for :meth:`_accept`."""
        ref = self._reference
        motion = None
        if ref is not None and self._has_motion:
            dt = max((int(stamp_ns) - ref.stamp_ns) * _NS, 0.0)
            motion = (self._twist, self._velocity, ref.pose[:3, :3], dt)
        reach = (self.config.max_correction_deg, self.config.max_correction)
        self._prediction = self.prior.predict(motion, reach)
        return self._prediction

    def _track(
        self, scan: _Scan, starts: list[np.ndarray], dt: float, gap: bool
    ) -> tuple[TrackResult, tuple[_Scan, _Answer] | None]:
        """Tracks from each start in turn (one close to a start already tried is skipped)
        until one passes; ``(the first start's result, (scan, answer) or None)``. A pass from
        any start but the first is cross-checked (its model was not the best one)."""
        ref = self._reference
        assert ref is not None
        bound = None if self._has_motion else self.config.start_correction
        # a motion beyond the tracker's reach, but predicted within it by a steady model
        steady = not gap and self._prediction.steady
        first: TrackResult | None = None
        tried: list[np.ndarray] = []
        for k, start in enumerate(starts):
            if any(_close(start, t) for t in tried):
                continue
            tried.append(start)
            reach = None if steady else start
            track = self.tracker.track(scan.prepared, ref.pose @ start, bound, reach)
            if track.reasons == ['out_of_reach'] and k == 0:
                return track, None  # the best prediction is out of reach: the global path
            if track.reasons == ['out_of_reach']:
                continue
            first = first or track
            if track.success and not self._has_motion:
                self._check_start(scan, track)
            if not track.success:
                continue
            scan, track = self._converged(scan, track, dt, bound)
            low = track.margin < self.config.crosscheck_margin
            check = gap or not self._has_motion or low or k > 0
            answer = _Answer(rigid_inverse(ref.pose) @ track.transform, track.covariance,
                             Path.TRACKING, track, predicted=ref.pose @ start,
                             force_check=check)  # fmt: skip
            return first, (scan, answer)
        assert first is not None
        return first, None

    def idle(self, pending: Callable[[], bool] | None = None) -> bool:
        """Work the next scan may need, done while it is awaited (the node calls this when no
        scan is waiting). After a first scan (start, reset) or a global answer the registrar
        prepares and encodes the scan as it is and builds its covariances: it is the target of
        the next pair, which then likely takes the global path too (no velocity known yet; a
        low rate, a fast turn), and finds that work done (~65 ms; nothing to do where the pair
        already did it).

        Args:
            pending: whether a scan has arrived (the node's queue), asked between the steps: a
                10 Hz scan then waits for one step (~35 ms at most), not for all of them; the
                pair does what is left if it takes the global path.

        Returns:
            Whether a scan was primed, every step of it. Never raises: a failure leaves the
            work to the pair.
        """
        points, self._prime = self._prime, None
        if points is None:
            return False
        try:
            return self._registrar.prime(points, pending)
        except _REGISTRATION_ERRORS:
            return False

    def _moving(self, stamp_ns: int, frame_id: str) -> bool:
        """Whether the motion of the last increment applies to this scan (compensated with
        it): a motion is known and the scan follows its reference in the same frame."""
        ref = self._reference
        return (
            self._has_motion
            and ref is not None
            and frame_id == ref.frame_id
            and stamp_ns > ref.stamp_ns
        )

    def _converged(
        self, scan: _Scan, track: TrackResult, dt: float, bound: float | None
    ) -> tuple[_Scan, TrackResult]:
        """The scan compensated again with the motion it was just tracked with and tracked
        again; the compensation stage then asks for more (``register``) when its sweep turned
        at a rate of its own. ``(scan, track)`` when that gives nothing."""
        ref = self._reference
        if ref is None or dt <= 0.0 or self._raw is None:
            return scan, track
        twist = body_twist(ref.pose, track.transform, dt)
        start = [track.transform]  # each registration starts at the last whole one's answer

        def register(points: np.ndarray, whole: bool) -> tuple[_Scan, TrackResult] | None:
            if whole:  # the scan compensated: usable, prepared, tracked
                again = self._scan_or_none(points, scan)
                if again is None:
                    return None
                prepared = again.prepared
                self._deskew_first(ref, twist)  # the first motion: the map's origin scan too
            else:  # a part of it (its half in time), prepared as it is
                again, prepared = scan, self._prepare(points)
                if prepared is None:
                    return None
            result = self.tracker.track(prepared, start[0], bound)
            if not result.success:
                return None
            if whole:
                start[0] = result.transform
            return again, result

        out = self.compensator(self._raw, twist)  # this attempt's cloud
        got = register(out.points, True) if out.deskewed else None
        got = self.compensator.converge(self._raw, out, got, register, self._min_points)
        return got if got is not None else (scan, track)

    def _scan(self, points: np.ndarray, stamp_ns: int, frame_id: str) -> _Scan:
        """The scan's usable points, prepared for the tracker (None: too sparse to track).

        Raises:
            DataError: unusable (:func:`usable_points`).
        """
        xyz = usable_points(points, self._min_points)
        return _Scan(xyz, self._prepare(xyz), stamp_ns, frame_id)

    def _scan_or_none(self, points: np.ndarray, like: _Scan | _Trusted) -> _Scan | None:
        """:meth:`_scan` of a compensated cloud of ``like``; None when it cannot be tracked."""
        try:
            scan = self._scan(points, like.stamp_ns, like.frame_id)
        except DataError:
            return None
        return scan if scan.prepared is not None else None

    def _deskewed_with(self, scan: _Scan, twist: np.ndarray, keep: bool = False) -> _Scan:
        """The scan as given compensated with ``twist`` (``scan`` itself when that fails);
        ``keep``: the scan as given stays for a later call (else this is the last one)."""
        raw = self._raw
        if not keep:
            self._raw = None
        if raw is None:
            return scan
        out = self.compensator(raw, twist)
        again = self._scan_or_none(out.points, scan) if out.deskewed else None
        if again is not None or not out.deskewed:
            self.compensator.note(out)
        return again or scan

    def _deskew_first(self, ref: _Trusted, twist: np.ndarray) -> None:
        """The first scan (the map's origin), taken before any motion was known, compensated
        with the first increment's twist and put into the map again in place of itself."""
        first, self._first_raw = self._first_raw, None
        if first is None or len(self._history) != 1 or self._history[0] is not ref:
            return
        out = self.compensator(first, twist)
        again = self._scan_or_none(out.points, ref) if out.deskewed else None
        if again is None:
            return
        ref.points, ref.scan = again.points, again.prepared
        self.tracker.re_anchor([(again.prepared, ref.pose)])

    # -- paths ------------------------------------------------------------------------------

    def _global_reason(self) -> str:
        """Why the scan takes the global path whatever the prediction (``''``: it may track;
        the tracker says whether the prediction is within its reach)."""
        if not self.config.enabled:
            return 'tracking disabled'
        return self._relocalise

    def _global(
        self, scan: _Scan, predicted: np.ndarray, reason: str, track: TrackResult | None
    ) -> TrackedUpdate:
        ref = self._reference
        assert ref is not None
        relocalised = bool(self._relocalise)
        guess = predicted if self._has_motion else None
        dt = (scan.stamp_ns - ref.stamp_ns) * _NS
        gap = dt > _GAP_FACTOR * self._last_dt
        # how far the prediction may be off: aliases beyond twice that do not refuse an answer
        # within it; none after a gap or a disagreement (the full alias check)
        radius = (0.0, 0.0) if gap or relocalised else self.prior.radius()
        try:
            # the constant-velocity prediction is one more hypothesis for the registrar
            result = self._registrar.register(scan.points, ref.points, initial_guess=guess,
                                              guess_radius=radius)  # fmt: skip
            if guess is not None and not trusted(result) and gap:
                # After a gap the extrapolated guess is the least reliable part (the vehicle may
                # have stopped): without a global stage it would be the only start. Once more
                # without it before calling the scan a failure.
                retry = self._registrar.register(scan.points, ref.points, initial_guess=None)
                if trusted(retry):
                    result = retry
        except _REGISTRATION_ERRORS as err:
            why = f'{reason}; global registration raised {type(err).__name__}: {err}'
            return self._reject(why, scan, True, track=track)
        if not result.success:
            why = f'{reason}; global registration not trusted: {result.message}'
            return self._reject(why, scan, True, result, track)
        increment = np.asarray(result.transform, np.float64)
        if not is_rigid(increment):
            why = f'{reason}; the registrar returned an invalid transform'
            return self._reject(why, scan, True, result, track)
        covariance = clean_covariance(result.covariance)
        if scan.prepared is not None and not relocalised and not self.tracker.empty:
            # the global answer refined against the local map, kept when it verifies and stays
            # within the global answer's basin; the scan deskewed with the answer's own motion
            # first: the global path runs because the motion surprised the prediction, so the
            # twist the scan was deskewed with for the registration is the one that was wrong
            own = scan  # _deskewed_with: the scan itself when compensating fails
            if dt > 0.0:
                own = self._deskewed_with(scan, se3_log(increment) / dt, keep=True)
            refined = self.tracker.refine(own.prepared, ref.pose @ increment)
            inc = rigid_inverse(ref.pose) @ refined.transform
            re, te = transform_errors(inc, increment)
            if refined.success and re < _REFINED_BASIN[0] and te < _REFINED_BASIN[1]:
                increment, covariance = inc, refined.covariance
        path = Path.FALLBACK if 'fallback' in result.timings else Path.GLOBAL
        if relocalised:
            self._counts['relocalised'] += 1
        answer = _Answer(increment, covariance, path, track, result=result,
                         relocalised=relocalised, global_reason=reason)  # fmt: skip
        return self._accept(scan, answer)

    def _first(self, scan: _Scan) -> TrackedUpdate:
        self._reference = _Trusted(
            scan.points, scan.prepared, scan.stamp_ns, scan.frame_id, self._pose0.copy()
        )
        self._prime = scan.points  # the first pair's target (idle())
        self._history.append(self._reference)
        if scan.prepared is not None:
            self.tracker.integrate(scan.prepared, self._pose0)
        self._last_stamp_ns = scan.stamp_ns
        self._failures = 0
        return tracked_update(Status.FIRST, 'first scan: origin of odom', scan, None,
                              pose=self._pose0, twist=np.zeros(6), path=Path.FIRST)  # fmt: skip

    def _accept(self, scan: _Scan, answer: _Answer) -> TrackedUpdate:
        """Integrates a trusted answer: the scan becomes the reference (and enters the map)."""
        ref = self._reference
        assert ref is not None
        dt = (scan.stamp_ns - ref.stamp_ns) * _NS
        # projected back onto SE(3): the increment is taken with a rigid inverse, and rounding
        # in a non-orthonormal pose would compound through it (x3 per scan, measured)
        pose = orthonormalize(ref.pose @ answer.increment)
        increment = rigid_inverse(ref.pose) @ pose
        covariance = answer.covariance.copy()
        if self._has_motion and dt <= _GAP_FACTOR * self._last_dt and not answer.relocalised:
            self.prior.update(self._prediction.models, increment)  # this scan's (process)
        self._twist = se3_log(increment) / dt
        self._velocity = (pose[:3, 3] - ref.pose[:3, 3]) / dt
        self._deskew_first(ref, self._twist)
        if answer.path is not Path.TRACKING:  # the map and the reference get the scan
            scan = self._deskewed_with(scan, self._twist)  # compensated with its own motion
            self.compensator.reset()
        self._has_motion = True
        self._last_dt = dt
        self._failures = 0
        self._relocalise = ''
        new = _Trusted(scan.points, scan.prepared, scan.stamp_ns, scan.frame_id, pose, covariance)
        re_anchor = answer.path is not Path.TRACKING  # a global answer
        if scan.prepared is not None:
            if re_anchor:  # the map may hold what made tracking fail: rebuild it on the answer
                pairs = [(ref.scan, ref.pose)] if ref.scan is not None else []
                self.tracker.re_anchor(pairs)
                self.tracker.integrate(scan.prepared, pose)
            else:
                self.tracker.integrate(scan.prepared, pose, answer.predicted)
        self._reference = new
        # after a global answer the next pair is likely global too (a low rate, a fast turn):
        # its target, this scan, is primed while that pair is awaited (a seeded pair encoded
        # this scan at its seed only)
        self._prime = scan.points if re_anchor else None
        self._history.append(new)
        self._counts[answer.path.value] += 1
        check = False
        if answer.path is Path.TRACKING and self.checker is not None:
            self._tracked_since_check += 1
            every = self.config.crosscheck_every
            if answer.force_check or (every > 0 and self._tracked_since_check >= every):
                self.checker.submit(scan.points, ref.points, increment, scan.stamp_ns, self._epoch)
                self._tracked_since_check = 0
                check = True
        return tracked_update(
            Status.OK,
            'ok',
            scan,
            ref,
            pose=pose,
            twist=self._twist,
            increment=increment,
            covariance=covariance,
            dt=dt,
            result=answer.result if answer.result is not None else answer.track,
            track=answer.track,
            path=answer.path,
            crosscheck=check,
            relocalised=answer.relocalised,
            global_reason=answer.global_reason,
        )

    # -- cross-check outcomes ---------------------------------------------------------------

    def _collect_crosschecks(self) -> None:
        if self.checker is None:
            return
        for check in self.checker.results(self._epoch):
            if check.agreed is False:
                self._apply_disagreement(check)

    def _apply_disagreement(self, check: CrossCheck) -> None:
        """Corrects the trajectory after the checked scan; the next scan goes global."""
        history = list(self._history)
        idx = next((i for i, t in enumerate(history) if t.stamp_ns == check.stamp_ns), None)
        if idx is not None and idx > 0 and check.answer is not None:
            prev, checked = history[idx - 1], history[idx]
            correction = (prev.pose @ check.answer) @ rigid_inverse(checked.pose)
            for t in history[idx:]:
                t.pose = orthonormalize(correction @ t.pose)
        self._relocalise = f'cross-check disagreed ({check.message})'
        ref = self._reference
        if ref is not None and ref.scan is not None:
            self.tracker.re_anchor([(ref.scan, ref.pose)])

    # -- failures ---------------------------------------------------------------------------

    def _prepare(self, xyz: np.ndarray) -> TrackScan | None:
        try:
            return self.tracker.prepare(xyz)
        except DataError:
            return None  # too sparse to track: the global path decides

    def _skip(self, reason: str, stamp_ns: int, frame_id: str) -> TrackedUpdate:
        return tracked_update(Status.SKIPPED, reason, _Stamp(stamp_ns, frame_id),
                              self._reference, pose=self.pose, twist=self._twist,
                              consecutive_failures=self._failures)  # fmt: skip

    def _reject(
        self,
        reason: str,
        scan: _Scan,
        registration_failed: bool,
        result: RegistrationResult | None = None,
        track: TrackResult | None = None,
    ) -> TrackedUpdate:
        """A usable scan not integrated: counted toward replacing the reference."""
        ref = self._reference
        assert ref is not None
        self._failures += 1
        failures = self._failures
        dt = (scan.stamp_ns - ref.stamp_ns) * _NS
        predicted = self.predict(scan.stamp_ns)
        held_pose = ref.pose @ predicted
        inflated = ref.covariance * self._cfg.failure_covariance_scale
        replaced = failures >= self._cfg.max_consecutive_failures
        if replaced:
            self._reference = _Trusted(
                scan.points, scan.prepared, scan.stamp_ns, scan.frame_id, held_pose, inflated
            )
            self._history.append(self._reference)
            self.tracker.re_anchor(
                [(scan.prepared, held_pose)] if scan.prepared is not None else []
            )
            self._has_motion = False  # the velocity is unknown again
            self._twist = np.zeros(6)
            self._velocity = np.zeros(3)
            self.prior.reset()
            self.compensator.reset()
            self._last_stamp_ns = scan.stamp_ns
            self._failures = 0
            reason = (
                f'{reason}; {failures} consecutive failures: reference replaced by this scan '
                '(pose held at the constant-velocity prediction)'
            )
        if registration_failed and self._cfg.on_failure == 'constant_velocity':
            status, pose, increment = Status.HELD, held_pose, predicted
        else:
            status = Status.FAILED if registration_failed else Status.SKIPPED
            pose, increment = ref.pose, np.eye(4)
        return tracked_update(status, reason, scan, ref, pose=pose, twist=self._twist,
                              increment=increment, covariance=inflated, dt=dt, result=result,
                              track=track, consecutive_failures=failures,
                              reference_replaced=replaced)  # fmt: skip


def usable_points(points: Any, min_points: int) -> np.ndarray:
    """The finite xyz rows ``(M, 3)`` of a scan ``(N, 3+)``: the odometry's input check (the
    floor ``min_points`` from :func:`~relato_core.odometry.checks.resolve_min_points`).

    Raises:
        DataError: not a numeric ``(N, 3+)`` array, no finite point, or fewer than
            ``min_points``.
    """
    try:
        arr = np.asarray(points)
    except (TypeError, ValueError) as err:
        raise DataError(f'points are not an array: {err}') from err
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataError(f'points must be (N, 3+), got shape {arr.shape}')
    if arr.dtype.kind not in 'fiu':
        raise DataError(f'points must be numeric, got dtype {arr.dtype}')
    xyz = arr[:, :3]
    if not np.isfinite(xyz.sum()):  # some row is not finite (or the sum overflowed): the mask
        xyz = xyz[finite_mask(xyz)]
    n = xyz.shape[0]
    if n == 0:
        raise DataError('empty scan (no finite points)')
    if n < min_points:
        raise DataError(f'too few points: {n} finite, need {min_points}')
    return xyz


@reads('tracking')
def global_config(config: RelatoConfig) -> RelatoConfig:
    """The odometry's global-path registrar config: the fallback checks a passing answer only
    below ``tracking.confident_fitness`` (the answer is verified again against the local map
    and the previous scan; ``verify.confident_fitness`` stays the pair service's)."""
    return config.replace('verify', confident_fitness=config.tracking.confident_fitness)


@reads('node', 'tracking', 'deskew', 'verify', get_tracking, get_alias_settings)
def get_odometry(
    config: RelatoConfig,
    registrar: OdometryRegistration,
    crosscheck: ClosableRegistration | None,
) -> TrackingOdometry:
    """The odometry of ``config`` (``tracking``, ``deskew`` and ``node`` sections) over
    ``registrar``."""
    return TrackingOdometry(registrar, config.node, get_tracking(config), config.tracking,
                            crosscheck, deskew=config.deskew, prior=get_prior(config.verify),
                            aliases=get_alias_settings(config))  # fmt: skip


def _close(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two starts are within ``_SAME_START`` of each other (they converge alike)."""
    re, te = transform_errors(a, b)
    return bool(re < _SAME_START[0] and te < _SAME_START[1])

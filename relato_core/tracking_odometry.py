"""Odometry that tracks against a local map and calls the global registrar when it must.

Per scan (sensor frame; ``odom`` is the sensor at the first scan):

1. **Predict** ``T_odom_curr`` with the constant-velocity (body twist) model.
2. **Track** (the default path): refine the prediction against the local voxel map of recent
   trusted scans (:class:`~relato_core.tracking.LocalMapTracker`) and verify it (fitness, RMSE,
   degeneracy, size of the correction). A pass is published at once.
3. **Global** path, when tracking fails its checks, after a cross-check disagreed, or when the
   predicted motion is beyond what local refinement reaches (``max_predicted_*``): the registrar
   (network + hypotheses + FPFH fallback) registers the scan onto the previous trusted scan, the
   answer is refined against the local map, and the map is re-anchored on these two scans.
   At start (no motion model yet) and after a gap the scan is tracked from the extrapolated
   prediction first: only a pass is kept, and it is cross-checked by the network at once.
4. **Cross-check**: every ``crosscheck_every``-th tracked scan, the first after a start or gap,
   and any tracked scan whose verification margin is below ``crosscheck_margin`` is registered
   globally on a worker thread (the idle core, while the next scan is awaited; the network's
   torch ops release the GIL), never delaying publication. When its trusted answer disagrees
   with the tracked increment, the trajectory after that scan is corrected once and the next
   scan is re-localised through the global path (counted: ``crosscheck_disagreed``).

5. **Idle** (``idle()``, called by the node while the next scan is awaited): after a first scan
   or a global answer the registrar prepares and encodes that scan as it is, the target of the
   next pair, which then likely takes the global path too.

``tracking.enabled: false`` gives scan-to-scan global odometry (every scan through step 3).
Failures follow the policy of :mod:`relato_core.odometry` (``skip`` or ``constant_velocity``,
reference replaced after ``max_consecutive_failures``).

Example:
    >>> odom = TrackingOdometry(Registrar(cfg), cfg.node)  # doctest: +SKIP
    >>> update = odom.process(points, stamp_ns, 'velodyne')  # doctest: +SKIP
    >>> update.path  # 'tracking', 'global', 'fallback', 'first' or ''  # doctest: +SKIP
"""

from __future__ import annotations

import collections
import enum
import os
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relato_core.config import NodeConfig, RelatoConfig
from relato_core.errors import DataError, RelatoError
from relato_core.geometry import transform_errors
from relato_core.odometry import (
    _FALLBACK_VARIANCE,
    _GAP_FACTOR,
    _NS,
    _ORIGIN_VARIANCE,
    OdometryUpdate,
    RegistrarLike,
    Status,
    _clean_covariance,
    _trusted,
    _valid_transform,
    resolve_min_points,
    se3_exp,
    se3_log,
    usable_points,
)
from relato_core.stages.tracking import LocalMapTracker, TrackResult, TrackScan, get_tracking

__all__ = ['CrossCheck', 'CrossChecker', 'Path', 'TrackedUpdate', 'TrackingOdometry',
           'TrackingSettings', 'crosscheck_config', 'get_crosscheck', 'get_odometry',
           'global_config']  # fmt: skip


class Path(enum.StrEnum):
    """Which path produced a scan's pose."""

    FIRST = 'first'
    TRACKING = 'tracking'
    GLOBAL = 'global'
    FALLBACK = 'fallback'  # the global path, answered by the classical fallback
    NONE = ''  # no pose (skipped / failed / held)


@dataclass
class TrackingSettings:
    """The knobs of :class:`TrackingOdometry` (plain values; a config factory fills them).

    Attributes:
        enabled: False: every scan takes the global path (scan-to-scan, as before).
        max_predicted_translation: m per scan; a larger predicted motion goes global.
        max_predicted_rotation_deg: deg per scan; likewise.
        crosscheck_every: every N-th tracked scan is cross-checked (0: only on thin margins).
        crosscheck_margin: a tracked scan with a smaller verification margin is cross-checked.
        crosscheck_rotation_deg: a trusted global answer farther than this ...
        crosscheck_translation: ... or this (m) from the tracked increment disagrees.
        history: trusted scans remembered for re-anchoring and cross-check corrections.
        start_correction: m; tracking's correction bound while there is no motion model.
    """

    enabled: bool = True
    max_predicted_translation: float = 5.0
    max_predicted_rotation_deg: float = 30.0
    crosscheck_every: int = 10
    crosscheck_margin: float = 0.1
    crosscheck_rotation_deg: float = 2.0
    crosscheck_translation: float = 0.5
    history: int = 8
    start_correction: float = 5.0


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


class CrossChecker:
    """Registers tracked scans globally on a worker thread; one job pending at most.

    Args:
        registrar: its own registrar (pipelines cache clouds; the network may be shared).
        rotation_deg: disagreement threshold (deg).
        translation: disagreement threshold (m).
        nice: niceness of the worker thread (Linux; 0 leaves it).
    """

    def __init__(
        self, registrar: RegistrarLike, rotation_deg: float, translation: float, nice: int = 10
    ) -> None:
        self._registrar = registrar
        self._retired: list[Any] = []  # replaced registrars, closed by the worker when idle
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
    def registrar(self) -> RegistrarLike:
        return self._registrar

    @registrar.setter
    def registrar(self, registrar: RegistrarLike) -> None:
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
        """Stops the worker and closes the registrars that can be (a child process)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=10.0)
        with self._cond:
            owned, self._retired = [*self._retired, self._registrar], []
        for registrar in owned:
            _close(registrar)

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
                _close(registrar)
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
        T = np.asarray(getattr(result, 'transform', np.eye(4)), np.float64)
        if not bool(getattr(result, 'success', False)) or not _valid_transform(T):
            msg = f'global answer not trusted: {getattr(result, "message", "")}'
            return CrossCheck(job.stamp_ns, None, job.increment, None, message=msg)
        re, te = transform_errors(T, job.increment)
        agreed = bool(re <= self.rotation_deg and te <= self.translation)
        msg = 'agreed' if agreed else f'disagreed by {re:.2f} deg / {te:.2f} m'
        return CrossCheck(job.stamp_ns, agreed, job.increment, T, (re, te), msg)


def _close(registrar: Any) -> None:
    close = getattr(registrar, 'close', None)
    if callable(close):
        try:
            close()
        except Exception:  # noqa: BLE001 - closing must not take the worker down
            pass


@dataclass
class _Trusted:
    points: np.ndarray  # (N, 3) sensor frame
    scan: TrackScan | None
    stamp_ns: int
    frame_id: str
    pose: np.ndarray  # (4, 4) T_odom_sensor
    covariance: np.ndarray = field(default_factory=lambda: np.diag(_FALLBACK_VARIANCE))


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _orthonormal(T: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = T.copy()
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


class TrackingOdometry:
    """Tracking-first odometry over a local map, with a global registrar and a cross-check.

    Args:
        registrar: the global path (``relato_core.registrar.Registrar``).
        node_cfg: ``on_failure``, ``failure_covariance_scale``, ``max_consecutive_failures``.
        tracker: the local-map tracker (default: :class:`LocalMapTracker` defaults).
        settings: see :class:`TrackingSettings`.
        crosscheck_registrar: a second registrar for the cross-check thread (None: no
            cross-check).
        min_points: see :func:`~relato_core.odometry.resolve_min_points`.
    """

    def __init__(
        self,
        registrar: RegistrarLike,
        node_cfg: NodeConfig,
        tracker: LocalMapTracker | None = None,
        settings: TrackingSettings | None = None,
        crosscheck_registrar: RegistrarLike | None = None,
        min_points: int | None = None,
    ) -> None:
        self._registrar = registrar
        self._cfg = node_cfg
        self.tracker = tracker or LocalMapTracker()
        self.settings = settings or TrackingSettings()
        self._min_points = resolve_min_points(registrar, min_points)
        self.checker = (
            CrossChecker(
                crosscheck_registrar,
                self.settings.crosscheck_rotation_deg,
                self.settings.crosscheck_translation,
            )
            if crosscheck_registrar is not None
            else None
        )
        self.counts = dict.fromkeys(
            ('tracking', 'global', 'fallback', 'tracking_rejected', 'relocalised'), 0
        )
        self._epoch = 0
        self.reset()

    # -- state ------------------------------------------------------------------------------

    def reset(self, pose: np.ndarray | None = None) -> None:
        """Forgets the map, the reference, the velocity; the next scan is ``first``."""
        self._epoch += 1  # cross-checks still running belong to the past
        self._reference: _Trusted | None = None
        self._history: collections.deque[_Trusted] = collections.deque(
            maxlen=max(2, self.settings.history)
        )
        self._pose0 = np.eye(4) if pose is None else np.asarray(pose, np.float64).copy()
        self._twist = np.zeros(6)
        self._has_motion = False  # a trusted increment exists (the motion model is known)
        self._last_dt = 0.0
        self._last_stamp_ns: int | None = None
        self._failures = 0
        self._tracked_since_check = 0
        self._relocalise = ''  # why the next scan must take the global path
        self._prime: np.ndarray | None = None  # the next pair's target, to prime (idle())
        self.tracker.reset()

    def reconfigure(
        self,
        registrar: RegistrarLike | None,
        node_cfg: NodeConfig,
        crosscheck: RegistrarLike | None = None,
    ) -> None:
        """Swaps the global registrar (and the cross-check's) and/or the node settings, keeping
        the map and the pose."""
        if crosscheck is not None and self.checker is not None:
            self.checker.registrar = crosscheck  # read once per job
        elif crosscheck is not None:  # no cross-check to give it to: end its child process
            _close(crosscheck)
        if registrar is not None:
            self._registrar = registrar
            self._min_points = resolve_min_points(registrar, None)
        self._cfg = node_cfg

    def close(self) -> None:
        """Stops the cross-check thread."""
        if self.checker is not None:
            self.checker.close()

    @property
    def registrar(self) -> RegistrarLike:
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

    def process(self, points: np.ndarray, stamp_ns: int, frame_id: str) -> TrackedUpdate:
        """One scan: track, else the global path; see the module docstring.

        Never raises for bad input (see :class:`~relato_core.odometry.Status`).
        """
        stamp_ns = int(stamp_ns)
        self._collect_crosschecks()
        try:
            xyz = usable_points(points, self._min_points)
        except DataError as err:
            return self._skip(str(err), stamp_ns, frame_id)
        scan = self._prepare(xyz)
        ref = self._reference
        if ref is None:
            return self._first(xyz, scan, stamp_ns, frame_id)
        if self._last_stamp_ns is not None and stamp_ns <= self._last_stamp_ns:
            kind = 'duplicate' if stamp_ns == self._last_stamp_ns else 'non-monotonic'
            reason = f'{kind} stamp {stamp_ns} ns (last {self._last_stamp_ns} ns)'
            return self._reject(reason, xyz, scan, stamp_ns, frame_id, registration_failed=False)
        if frame_id != ref.frame_id:
            self._last_stamp_ns = stamp_ns
            reason = f'frame_id changed from {ref.frame_id!r} to {frame_id!r}'
            return self._reject(reason, xyz, scan, stamp_ns, frame_id, registration_failed=False)
        self._last_stamp_ns = stamp_ns
        dt = (stamp_ns - ref.stamp_ns) * _NS
        predicted = self.predict(stamp_ns)  # T_ref_curr
        gap = self._has_motion and dt > _GAP_FACTOR * self._last_dt
        reason = self._global_reason(predicted)
        track = None
        if not reason and scan is not None:
            bound = None if self._has_motion else self.settings.start_correction
            track = self.tracker.track(scan, ref.pose @ predicted, bound)
            if track.success:
                check = (
                    gap or not self._has_motion or track.margin < self.settings.crosscheck_margin
                )
                return self._accept(xyz, scan, stamp_ns, frame_id, _rigid_inverse(ref.pose)
                                    @ track.transform, track.covariance, Path.TRACKING, track,
                                    predicted=ref.pose @ predicted, force_check=check)  # fmt: skip
            self.counts['tracking_rejected'] += 1
            reason = f'tracking not trusted: {track.message}'
        return self._global(xyz, scan, stamp_ns, frame_id, predicted, reason, track)

    def idle(self) -> bool:
        """Work the next scan may need, done while it is awaited (the node calls this when no
        scan is waiting). After a first scan (start, reset) or a global answer the registrar
        prepares and encodes the scan as it is: it is the target of the next pair, which then
        likely takes the global path too (no velocity known yet; a low rate, a fast turn), and
        finds that work done (~40 ms; nothing to do where the pair already encoded it).

        Returns:
            Whether a scan was primed. Never raises: a failure leaves the work to the pair.
        """
        points, self._prime = self._prime, None
        prime = getattr(self._registrar, 'prime', None)
        if points is None or prime is None:
            return False
        try:
            prime(points)
        except (RelatoError, np.linalg.LinAlgError, ValueError, RuntimeError):
            return False
        return True

    # -- paths ------------------------------------------------------------------------------

    def _global_reason(self, predicted: np.ndarray) -> str:
        if not self.settings.enabled:
            return 'tracking disabled'
        if self._relocalise:
            return self._relocalise
        if self.tracker.empty:
            return 'no local map'
        re, te = transform_errors(predicted, np.eye(4))
        s = self.settings
        if re > s.max_predicted_rotation_deg or te > s.max_predicted_translation:
            return (
                f'predicted motion {te:.2f} m / {re:.1f} deg is beyond local refinement '
                f'({s.max_predicted_translation} m / {s.max_predicted_rotation_deg} deg)'
            )
        return ''

    def _global(
        self,
        xyz: np.ndarray,
        scan: TrackScan | None,
        stamp_ns: int,
        frame_id: str,
        predicted: np.ndarray,
        reason: str,
        track: TrackResult | None,
    ) -> TrackedUpdate:
        ref = self._reference
        assert ref is not None
        relocalised = bool(self._relocalise)
        guess = predicted if self._has_motion else None
        try:
            # the constant-velocity prediction is one more hypothesis for the registrar
            result = self._registrar.register(xyz, ref.points, initial_guess=guess)
            dt = (stamp_ns - ref.stamp_ns) * _NS
            if guess is not None and not _trusted(result) and dt > _GAP_FACTOR * self._last_dt:
                # After a gap the extrapolated guess is the least reliable part (the vehicle may
                # have stopped): without a global stage it would be the only start. Once more
                # without it before calling the scan a failure.
                retry = self._registrar.register(xyz, ref.points, initial_guess=None)
                if _trusted(retry):
                    result = retry
        except (RelatoError, np.linalg.LinAlgError, ValueError, RuntimeError) as err:
            why = f'{reason}; global registration raised {type(err).__name__}: {err}'
            return self._reject(why, xyz, scan, stamp_ns, frame_id, True, track=track)
        if not bool(getattr(result, 'success', False)):
            why = f'{reason}; global registration not trusted: {getattr(result, "message", "")}'
            return self._reject(why, xyz, scan, stamp_ns, frame_id, True, result, track)
        increment = np.asarray(result.transform, np.float64)
        if not _valid_transform(increment):
            why = f'{reason}; the registrar returned an invalid transform'
            return self._reject(why, xyz, scan, stamp_ns, frame_id, True, result, track)
        covariance = _clean_covariance(getattr(result, 'covariance', None))
        if scan is not None and not relocalised and not self.tracker.empty:
            # the global answer refined against the local map, kept when it verifies and stays
            # within the global answer's basin
            refined = self.tracker.refine(scan, ref.pose @ increment)
            inc = _rigid_inverse(ref.pose) @ refined.transform
            re, te = transform_errors(inc, increment)
            if refined.success and re < 2.0 and te < 0.5:
                increment, covariance = inc, refined.covariance
        path = (
            Path.FALLBACK if 'fallback' in (getattr(result, 'timings', {}) or {}) else Path.GLOBAL
        )
        update = self._accept(xyz, scan, stamp_ns, frame_id, increment, covariance, path, track,
                              result=result, re_anchor=True)  # fmt: skip
        update.global_reason = reason
        update.relocalised = relocalised
        if relocalised:
            self.counts['relocalised'] += 1
        return update

    def _first(self, xyz: np.ndarray, scan: TrackScan | None, stamp_ns: int,
               frame_id: str) -> TrackedUpdate:  # fmt: skip
        self._reference = _Trusted(xyz, scan, stamp_ns, frame_id, self._pose0.copy())
        self._prime = xyz  # the first pair's target (idle())
        self._history.append(self._reference)
        if scan is not None:
            self.tracker.integrate(scan, self._pose0)
        self._last_stamp_ns = stamp_ns
        self._failures = 0
        return TrackedUpdate(
            status=Status.FIRST,
            reason='first scan: origin of odom',
            pose=self._pose0.copy(),
            increment=np.eye(4),
            covariance=np.eye(6) * _ORIGIN_VARIANCE,
            twist=np.zeros(6),
            stamp_ns=stamp_ns,
            frame_id=frame_id,
            path=Path.FIRST,
        )

    def _accept(
        self,
        xyz: np.ndarray,
        scan: TrackScan | None,
        stamp_ns: int,
        frame_id: str,
        increment: np.ndarray,
        covariance: np.ndarray,
        path: Path,
        track: TrackResult | None,
        result: Any = None,
        predicted: np.ndarray | None = None,
        force_check: bool = False,
        re_anchor: bool = False,
    ) -> TrackedUpdate:
        ref = self._reference
        assert ref is not None
        dt = (stamp_ns - ref.stamp_ns) * _NS
        # projected back onto SE(3): the increment is taken with a rigid inverse, and rounding
        # in a non-orthonormal pose would compound through it (x3 per scan, measured)
        pose = _orthonormal(ref.pose @ increment)
        increment = _rigid_inverse(ref.pose) @ pose
        covariance = _clean_covariance(covariance)
        self._twist = se3_log(increment) / dt
        self._has_motion = True
        self._last_dt = dt
        self._failures = 0
        self._relocalise = ''
        new = _Trusted(xyz, scan, stamp_ns, frame_id, pose, covariance)
        if scan is not None:
            if re_anchor:  # the map may hold what made tracking fail: rebuild it on the answer
                pairs = [(ref.scan, ref.pose)] if ref.scan is not None else []
                self.tracker.re_anchor(pairs)
                self.tracker.integrate(scan, pose)
            else:
                self.tracker.integrate(scan, pose, predicted)
        self._reference = new
        # after a global answer the next pair is likely global too (a low rate, a fast turn):
        # its target, this scan, is primed while that pair is awaited (a seeded pair encoded
        # this scan at its seed only)
        self._prime = xyz if re_anchor else None
        self._history.append(new)
        self.counts[path.value] += 1
        check = False
        if path is Path.TRACKING and self.checker is not None:
            self._tracked_since_check += 1
            every = self.settings.crosscheck_every
            if force_check or (every > 0 and self._tracked_since_check >= every):
                self.checker.submit(xyz, ref.points, increment, stamp_ns, self._epoch)
                self._tracked_since_check = 0
                check = True
        return TrackedUpdate(
            status=Status.OK,
            reason='ok',
            pose=pose.copy(),
            increment=increment.copy(),
            covariance=covariance,
            twist=self._twist.copy(),
            stamp_ns=stamp_ns,
            frame_id=frame_id,
            prev_stamp_ns=ref.stamp_ns,
            prev_frame_id=ref.frame_id,
            result=result if result is not None else track,
            dt=dt,
            path=path,
            track=track,
            crosscheck=check,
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
            correction = (prev.pose @ check.answer) @ _rigid_inverse(checked.pose)
            for t in history[idx:]:
                t.pose = _orthonormal(correction @ t.pose)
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
        ref = self._reference
        return TrackedUpdate(
            status=Status.SKIPPED,
            reason=reason,
            pose=self.pose,
            increment=np.eye(4),
            covariance=np.eye(6) * _ORIGIN_VARIANCE,
            twist=self._twist.copy(),
            stamp_ns=stamp_ns,
            frame_id=frame_id,
            prev_stamp_ns=ref.stamp_ns if ref else None,
            prev_frame_id=ref.frame_id if ref else None,
            consecutive_failures=self._failures,
        )

    def _reject(
        self,
        reason: str,
        xyz: np.ndarray,
        scan: TrackScan | None,
        stamp_ns: int,
        frame_id: str,
        registration_failed: bool,
        result: Any = None,
        track: TrackResult | None = None,
    ) -> TrackedUpdate:
        ref = self._reference
        assert ref is not None
        self._failures += 1
        failures = self._failures
        dt = (stamp_ns - ref.stamp_ns) * _NS
        predicted = self.predict(stamp_ns)
        held_pose = ref.pose @ predicted
        inflated = ref.covariance * self._cfg.failure_covariance_scale
        replaced = failures >= self._cfg.max_consecutive_failures
        if replaced:
            self._reference = _Trusted(xyz, scan, stamp_ns, frame_id, held_pose, inflated)
            self._history.append(self._reference)
            self.tracker.re_anchor([(scan, held_pose)] if scan is not None else [])
            self._has_motion = False  # the velocity is unknown again
            self._twist = np.zeros(6)
            self._last_stamp_ns = stamp_ns
            self._failures = 0
            reason = (
                f'{reason}; {failures} consecutive failures: reference replaced by this scan '
                '(pose held at the constant-velocity prediction)'
            )
        if registration_failed and self._cfg.on_failure == 'constant_velocity':
            status, pose, increment = Status.HELD, held_pose, predicted
        else:
            status = Status.FAILED if registration_failed else Status.SKIPPED
            pose, increment = ref.pose.copy(), np.eye(4)
        return TrackedUpdate(
            status=status,
            reason=reason,
            pose=pose,
            increment=increment,
            covariance=inflated,
            twist=self._twist.copy(),
            stamp_ns=stamp_ns,
            frame_id=frame_id,
            prev_stamp_ns=ref.stamp_ns,
            prev_frame_id=ref.frame_id,
            result=result,
            consecutive_failures=failures,
            reference_replaced=replaced,
            dt=dt,
            track=track,
        )


def global_config(config: RelatoConfig) -> RelatoConfig:
    """The odometry's global-path registrar config: the fallback checks a passing answer only
    below ``tracking.confident_fitness`` (the answer is verified again against the local map
    and the previous scan; ``pipeline.confident_fitness`` stays the pair service's)."""
    return config.replace('pipeline', confident_fitness=config.tracking.confident_fitness)


def crosscheck_config(config: RelatoConfig) -> RelatoConfig:
    """The cross-check's registrar config: the global path without the classical fallback
    (an answer the network is not sure of is inconclusive, not a second opinion worth 1 s), on
    one thread (it runs beside the scan path)."""
    return config.replace('pipeline', fallback='none', parallel_prepare=False)


def get_crosscheck(config: RelatoConfig, network: Any = None) -> RegistrarLike | None:
    """The cross-check's registrar for ``config`` (``None``: no cross-check).

    None without tracking or without a global stage (``pipeline.coarse: none``). With
    ``tracking.crosscheck_process`` a :class:`~relato_core.remote.RemoteRegistrar` (its own
    niced process and network copy: the cross-check shares no GIL with the scan path), else a
    :class:`~relato_core.registrar.Registrar` on the caller's ``network`` (a thread).
    """
    if not config.tracking.enabled or config.pipeline.coarse == 'none':
        return None
    cfg = crosscheck_config(config)
    if config.tracking.crosscheck_process:
        from relato_core.remote import RemoteRegistrar

        return RemoteRegistrar(cfg, threads=max(1, config.model.threads))
    from relato_core.registrar import Registrar

    return Registrar(cfg, network=network)


def get_odometry(
    config: RelatoConfig, registrar: RegistrarLike, crosscheck: RegistrarLike | None
) -> TrackingOdometry:
    """The odometry of ``config`` (``tracking`` and ``node`` sections) over ``registrar``."""
    t = config.tracking
    settings = TrackingSettings(
        enabled=t.enabled,
        max_predicted_translation=t.max_predicted_translation,
        max_predicted_rotation_deg=t.max_predicted_rotation_deg,
        crosscheck_every=t.crosscheck_every,
        crosscheck_margin=t.crosscheck_margin,
        crosscheck_rotation_deg=t.crosscheck_rotation_deg,
        crosscheck_translation=t.crosscheck_translation,
        start_correction=t.start_correction,
    )
    return TrackingOdometry(registrar, config.node, get_tracking(config), settings, crosscheck)
